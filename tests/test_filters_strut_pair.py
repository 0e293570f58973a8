"""The strut's two filters together (freesn_agent.filters.strut_pair) and the localisation error
model of arrays near the localizer's separation limit (covariance.ContactError)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from freesn_agent import quat
from freesn_agent.filters.covariance import (
    LOCALIZER_SIGMA,
    PULL_ONSET,
    PULL_SLOPE,
    ContactError,
    contact_error,
    yaw_variance,
)
from freesn_agent.filters.strut_pair import SideInput, StrutFilters
from freesn_agent.ids import Side

G = 9.80665
DEG = math.pi / 180.0
LEVEL = (1.0, 0.0, 0.0, 0.0)


def _t3(v: np.ndarray) -> tuple[float, float, float]:
    return float(v[0]), float(v[1]), float(v[2])


def _horizontal_strut(psi: float) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
    """A strut lying along x of the lower node's H between two level nodes whose H frames differ
    by ``psi`` (q_hf_hc = yaw ψ): its accelerometer, the lower and the upper array's p_n."""
    q_h_s = quat.from_axis_angle([0.0, 1.0, 0.0], math.pi / 2)  # S's z along H's x
    accel = G * quat.rotate(quat.conj(q_h_s), [0.0, 0.0, 1.0])
    z_f = np.array([1.0, 0.0, 0.0])
    z_c = quat.rotate(quat.conj(quat.yaw_quat(psi)), z_f)
    return _t3(accel), _t3(z_f), _t3(-z_c)  # upper: z_meas = −p_n


def _sides(
    p_lo: tuple[float, ...], p_up: tuple[float, ...], age: float, w_up: float
) -> dict[Side, SideInput | None]:
    return {
        Side.LOWER: SideInput(1, LEVEL, (0.0, 0.0, 0.0), p_lo, age),  # type: ignore[arg-type]
        Side.UPPER: SideInput(2, LEVEL, (0.0, 0.0, w_up), p_up, age),  # type: ignore[arg-type]
    }


def test_psi_predicted_from_the_nodes_vertical_rates() -> None:
    """Eq. 17: with no new localisation ψ follows the upper node turning about the vertical
    (it stood still before: u was 0 whatever the nodes did)."""
    accel, p_lo, p_up = _horizontal_strut(0.3)
    f = StrutFilters(yaw_measurement_noise=(0.5 * DEG) ** 2)
    wheels = ((0.0, 0.0), (0.0, 0.0))
    f.update((0.0, 0.0, 0.0), accel, wheels, _sides(p_lo, p_up, 0.0, 0.0), 0.01)
    assert f.yaw_diff == pytest.approx(0.3, abs=1e-6)
    rate = 0.2  # rad/s, the upper node's gyro (level node: all about the vertical)
    for k in range(100):
        f.update((0.0, 0.0, 0.0), accel, wheels, _sides(p_lo, p_up, 0.01 * (k + 1), rate), 0.01)
    assert f.yaw_diff == pytest.approx(0.3 + rate * 1.0, abs=2e-3)


def test_one_localisation_corrects_psi_once() -> None:
    """Five IMU steps that share one report (100 Hz IMU, 20 Hz reports) add one measurement's
    information to P, not five: four reports leave P ≈ R/4 (it was R/20)."""
    accel, p_lo, p_up = _horizontal_strut(-0.4)
    wheels = ((0.0, 0.0), (0.0, 0.0))
    f = StrutFilters()
    for _report in range(4):
        for k in range(5):
            f.update((0.0, 0.0, 0.0), accel, wheels, _sides(p_lo, p_up, 0.01 * k, 0.0), 0.01)
    r = f.yaw.measurement_noise
    assert f.yaw_var is not None
    assert r / 4.3 < f.yaw_var < r / 3.7
    assert f.yaw_diff == pytest.approx(-0.4, abs=1e-6)


def test_contact_error_grows_towards_a_close_neighbour() -> None:
    p = np.array([1.0, 0.0, 0.0])
    far = quat.rotate(quat.from_axis_angle([0, 0, 1], 100 * DEG), p)
    near = quat.rotate(quat.from_axis_angle([0, 0, 1], 57 * DEG), p)  # towards +y
    iso = contact_error(p, [far], LEVEL)
    assert iso.sigma_toward == pytest.approx(LOCALIZER_SIGMA)
    ce = contact_error(p, [far, near], LEVEL)
    want = math.hypot(LOCALIZER_SIGMA, PULL_SLOPE * (PULL_ONSET - 57 * DEG))
    assert ce.sigma_toward == pytest.approx(want)
    assert ce.toward == pytest.approx((0.0, 1.0, 0.0), abs=1e-12)
    assert ce.variance_along((0.0, 1.0, 0.0)) == pytest.approx(want**2)
    assert ce.variance_along((0.0, 0.0, 1.0)) == pytest.approx(LOCALIZER_SIGMA**2)
    # the node's q_h_n carries the direction into H: a node yawed 90° about z sees +y as −x
    q = quat.from_axis_angle([0, 0, 1], math.pi / 2)
    assert contact_error(p, [near], q).toward == pytest.approx((-1.0, 0.0, 0.0), abs=1e-12)
    assert contact_error(p, [], LEVEL) == ContactError()


def test_yaw_variance_from_the_azimuth_component_of_the_pull() -> None:
    z = (1.0, 0.0, 0.0)  # horizontal axis: the azimuth turns along ±y
    sig = math.radians(2.0)
    along = ContactError(LOCALIZER_SIGMA, (0.0, 1.0, 0.0), sig)
    across = ContactError(LOCALIZER_SIGMA, (0.0, 0.0, 1.0), sig)
    plain = ContactError()
    v_along = yaw_variance(0.0, z, contacts=((along, z), (plain, z)))
    v_across = yaw_variance(0.0, z, contacts=((across, z), (plain, z)))
    assert v_along == pytest.approx(sig**2 + LOCALIZER_SIGMA**2)
    assert v_across == pytest.approx(2 * LOCALIZER_SIGMA**2)
    # the isotropic contacts give the old figure
    assert yaw_variance(1e-5, z, contacts=((plain, z), (plain, z))) == pytest.approx(
        yaw_variance(1e-5, z)
    )


@pytest.mark.parametrize("elevation_deg", [80.0, 89.0, 89.99])
def test_paper_covariance_near_vertical_stays_psd_and_on_the_wire(elevation_deg: float) -> None:
    """Eq. 12's covariance (``paper_attitude_covariance``) of a near-vertical strut whose
    reference array is pulled by a neighbour 20° away: the pseudo-inverse amplifies the heading
    part as 1/cos² of the elevation; every principal variance is capped at MAX_VAR, so the matrix
    stays PSD and a StrutReport carrying it encodes (|entry| ≤ 10 rad² on the wire) — it once
    reached 22.9 rad² and the strut's tick loop died on the encode."""
    from freesn_agent.filters.covariance import MAX_VAR, paper_attitude_covariance, upper_triangle
    from protocol import messages as pm
    from protocol.codec import encode_payload

    e = math.radians(elevation_deg)
    z_h = (math.cos(e), 0.0, math.sin(e))
    p_n = (0.0, 0.0, 1.0)
    other = (math.sin(20 * DEG), 0.0, math.cos(20 * DEG))
    ce = contact_error(p_n, [other], LEVEL)
    assert ce.sigma_toward == pytest.approx(math.hypot(LOCALIZER_SIGMA, PULL_SLOPE * 40 * DEG))
    p = np.array(paper_attitude_covariance(z_h, 0.02, contact=ce))
    lam = np.linalg.eigvalsh(p)
    assert lam.min() >= -1e-12 and lam.max() <= MAX_VAR * (1 + 1e-12)
    assert np.allclose(p, p.T)
    if elevation_deg < 85.0:  # far from vertical nothing is capped: the tilts are as given
        assert p[0, 0] == pytest.approx(0.02**2, rel=1e-6) or p[1, 1] == pytest.approx(
            0.02**2, rel=1e-6
        )
    msg = pm.StrutReport(
        stamp_ns=1, ref_node=1, q_h_s=LEVEL, flags=0, magnet_height=(0.0, 0.0), yaw_diff=0.0,
        attached=(1, 2), wheel_speed=(0.0, 0.0, 0.0, 0.0), done=(),
        q_h_s_cov=upper_triangle(tuple(tuple(float(x) for x in r) for r in p)), yaw_var=None,
    )  # fmt: skip
    assert encode_payload(msg)
