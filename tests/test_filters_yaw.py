"""Yaw-difference Kalman filter (Eq. 16–19)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from freesn_agent import quat
from freesn_agent.angles import wrap_angle as wrap
from freesn_agent.filters import Status, YawFilter, yaw_measurement, yaw_rate_input


def _axes(psi: float, colat: float, az: float) -> tuple[np.ndarray, np.ndarray]:
    """A strut axis at colatitude/azimuth in H_f and the same axis seen in H_c, with
    q_hf_hc = yaw(psi)."""
    z_f = np.array(
        [math.sin(colat) * math.cos(az), math.sin(colat) * math.sin(az), math.cos(colat)]
    )
    z_c = quat.rotate(quat.conj(quat.yaw_quat(psi)), z_f)
    return z_f, z_c


def test_measurement_recovers_the_yaw_difference(rng: np.random.Generator) -> None:
    for _ in range(50):
        psi = rng.uniform(-math.pi, math.pi)
        z_f, z_c = _axes(psi, rng.uniform(0.3, 2.8), rng.uniform(-math.pi, math.pi))
        zt, nf, nc = yaw_measurement(z_f, z_c)
        assert wrap(zt - psi) == pytest.approx(0.0, abs=1e-12)
        assert nf == pytest.approx(nc)


def test_converges_and_tracks_with_noise(rng: np.random.Generator) -> None:
    f = YawFilter(process_noise=1e-5, measurement_noise=math.radians(3.0) ** 2)
    psi = 2.9  # near the wrap point on purpose
    dt = 0.01
    errs = []
    for k in range(3000):
        u = 0.05 * math.sin(0.01 * k)
        psi = wrap(psi + u * dt)
        z_f, z_c = _axes(psi, 1.0, 0.3 + 0.001 * k)
        z_f = quat.normalize(z_f + rng.normal(0.0, 0.03, 3))
        z_c = quat.normalize(z_c + rng.normal(0.0, 0.03, 3))
        e = f.update(u, dt, z_f, z_c)
        assert e.status is Status.OK
        errs.append(abs(wrap(e.yaw_diff - psi)))
    assert math.degrees(max(errs[-1000:])) < 1.0
    assert -math.pi < e.yaw_diff <= math.pi
    q = e.q_hf_hc
    assert math.degrees(float(quat.geodesic_angle(np.array(q), quat.yaw_quat(psi)))) < 1.0


def test_updates_skipped_below_the_projection_threshold() -> None:
    f = YawFilter(psi0=0.5, var0=0.01, proj_threshold=math.sin(math.radians(20.0)))
    # a strut axis 10° from vertical: projection norm sin 10° < threshold -> prediction only
    z_f, z_c = _axes(-1.0, math.radians(10.0), 0.4)
    e = f.update(0.2, 0.1, z_f, z_c)
    assert e.status is Status.PREDICT_ONLY
    assert e.yaw_diff == pytest.approx(0.52)
    assert e.variance == pytest.approx(0.01 + f.process_noise * 0.1)
    # 30° from vertical passes the gate and pulls ψ towards −1
    z_f, z_c = _axes(-1.0, math.radians(30.0), 0.4)
    e = f.update(0.0, 0.1, z_f, z_c)
    assert e.status is Status.OK
    assert e.yaw_diff < 0.0
    # no measurement at all: prediction only
    assert f.update(0.0, 0.1).status is Status.PREDICT_ONLY
    # an uninitialised filter stays uninitialised under gated-out measurements
    g = YawFilter()
    z_f, z_c = _axes(1.0, math.radians(5.0), 0.0)
    assert g.update(0.0, 0.1, z_f, z_c).status is Status.UNINITIALISED


def test_rejects_bad_samples() -> None:
    f = YawFilter(psi0=0.3, var0=0.02)
    z_f, z_c = _axes(0.3, 1.0, 0.0)
    for args in [(math.nan, 0.1), (0.0, -0.1), (0.0, math.inf)]:
        assert f.update(*args, z_f, z_c).status is Status.REJECTED
    assert f.psi == pytest.approx(0.3, abs=1e-15) and f.var == 0.02
    # a bad magnetic sample costs only the correction: the Eq. 16 prediction still runs
    bad = np.array([math.nan, 0.0, 1.0])
    e = f.update(0.5, 0.1, bad, z_c)
    assert e.status is Status.PREDICT_ONLY
    assert f.psi == pytest.approx(0.35, abs=1e-12) and f.var == pytest.approx(0.02 + 1e-5)


def test_rate_input_eq17() -> None:
    """u = vertical component of the difference of the two gyrodometry rates (Eq. 17)."""
    q = quat.from_axis_angle([1.0, 0.0, 0.0], 0.4)  # strut tilted 0.4 rad about x
    up_s = quat.rotate(quat.conj(q), [0.0, 0.0, 1.0])
    w_lo = 0.3 * up_s + np.array([0.1, 0.0, 0.0])
    w_up = 0.1 * up_s
    assert yaw_rate_input(q, w_lo, w_up) == pytest.approx(0.2 + 0.1 * up_s[0])
