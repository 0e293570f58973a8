"""Heading-only localisation correction of the strut filter, online accelerometer bias, and the
near-vertical (degenerate) strut axis where odometry carries the heading."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from freesn_agent import quat
from freesn_agent.filters import Status, StrutFilter, z_meas_h
from freesn_agent.filters.bias import AccelNormBias
from freesn_agent.filters.strut import Correction
from freesn_agent.ids import Side
from freesn_lab.filters.plant import KinematicPlant

from .test_filters_strut import _drive

G = 9.80665
LEVEL = (1.0, 0.0, 0.0, 0.0)


def _up_s(q: tuple[float, ...]) -> np.ndarray:
    """The vertical expressed in S for ``q_h_s``."""
    return np.asarray(quat.rotate(quat.conj(np.asarray(q)), [0.0, 0.0, 1.0]))


def test_localisation_moves_only_the_heading() -> None:
    """A localisation vector whose elevation disagrees with gravity changes the heading, never the
    tilt: the vertical in S equals that of the same steps without the measurement (to 1e-9);
    Eq. 12 (PAPER) instead tilts the estimate towards it."""
    qt = quat.from_axis_angle([0.3, 1.0, 0.0], 0.7)
    acc = quat.rotate(quat.conj(qt), [0.0, 0.0, G])
    z_true = np.asarray(quat.rotate(qt, [0.0, 0.0, 1.0]))
    off = quat.from_axis_angle(np.cross(z_true, [0.0, 0.0, 1.0]), math.radians(3.0))
    z_bad = quat.rotate(off, z_true)  # 3° too steep, azimuth right
    z_bad = quat.rotate(quat.yaw_quat(math.radians(2.0)), z_bad)  # and 2° of azimuth
    # start 2° off in tilt, so that gravity's normalised step has a direction (at an exact tilt
    # Madgwick's step direction is round-off)
    q0 = quat.mul(qt, quat.from_axis_angle([1.0, 0.0, 0.0], math.radians(2.0)))
    tilt_moved = {}
    for corr in (Correction.HEADING, Correction.PAPER):
        kw = {"q0": q0, "correction": corr, "z_timeout": 10.0, "heading_gain": 0.5}
        f, ref = StrutFilter(**kw), StrutFilter(**kw)  # type: ignore[arg-type]
        for _ in range(50):
            e = f.update([0.0] * 3, acc, (0.0, 0.0), LEVEL, [0.0] * 3, z_bad, 0.01)
            r = ref.update([0.0] * 3, acc, (0.0, 0.0), LEVEL, [0.0] * 3, None, 0.01)
        assert e.status is Status.OK and e.z_used
        tilt_moved[corr] = quat.central_angle(_up_s(e.q_h_s), _up_s(r.q_h_s))
        assert quat.geodesic_angle(np.asarray(e.q_h_s), qt) > 1e-4  # the heading moved
    assert tilt_moved[Correction.HEADING] < 1e-9
    assert tilt_moved[Correction.PAPER] > 1e-4


def test_heading_converges_to_the_measured_azimuth() -> None:
    """From a 10° heading error with exact measurements the estimate converges (k_ψ = 0.5/s at a
    strut 40° from vertical: h² = 0.41, τ ≈ 5 s) and keeps the tilt exact."""
    qt = quat.from_axis_angle([1.0, 0.4, 0.0], math.radians(40.0))
    acc = quat.rotate(quat.conj(qt), [0.0, 0.0, G])
    zh = quat.rotate(qt, [0.0, 0.0, 1.0])
    f = StrutFilter(q0=quat.mul(quat.yaw_quat(math.radians(10.0)), qt), heading_gain=0.5)
    errs = []
    for k in range(4000):  # 40 s at 100 Hz, localisation at 20 Hz
        e = f.update([0.0] * 3, acc, (0.0, 0.0), LEVEL, [0.0] * 3, zh if k % 5 == 0 else None, 0.01)
        errs.append(math.degrees(float(quat.geodesic_angle(np.asarray(e.q_h_s), qt))))
    assert errs[0] > 9.5
    assert errs[1000] < 10.0 * math.exp(-10.0 / 5.0) * 1.3  # τ ≈ 5 s (first-order)
    assert errs[-1] < 0.02


def test_noisy_elevation_leaves_the_tilt_to_gravity(rng: np.random.Generator) -> None:
    """Localisation noise (1° per axis, white) on a still strut: with the heading correction the
    tilt error is the accelerometer's alone; Eq. 12 lets the noise through into the tilt."""
    qt = quat.from_axis_angle([0.2, 1.0, 0.0], math.radians(50.0))
    zh = np.asarray(quat.rotate(qt, [0.0, 0.0, 1.0]))
    acc_true = np.asarray(quat.rotate(quat.conj(qt), [0.0, 0.0, G]))
    tilt = {}
    for corr in ("heading", "paper"):
        r = np.random.default_rng(7)
        f = StrutFilter(q0=qt, correction=corr, gain=0.02)
        e2 = []
        for k in range(6000):
            a = acc_true + 0.03 * r.standard_normal(3)
            z = None
            if k % 5 == 0:
                z = quat.normalize(zh + math.radians(1.0) * r.standard_normal(3))
            e = f.update([0.0] * 3, a, (0.0, 0.0), LEVEL, [0.0] * 3, z, 0.01)
            if k > 1000:
                e2.append(quat.central_angle(_up_s(e.q_h_s), _up_s(tuple(qt))) ** 2)
        tilt[corr] = math.degrees(math.sqrt(float(np.mean(e2))))
    assert tilt["heading"] < 0.5 * tilt["paper"], tilt


def test_near_vertical_axis_odometry_carries_the_heading() -> None:
    """Paper's degenerate case: the strut axis 5° from vertical, where ``z_meas_h`` carries no
    heading.  The filter reports DEGRADED_6AXIS, takes no heading step from the localisation, and
    the steering turns of the odometry (Eq. 13–15)
    carry the heading: after 12 s of turning on the spot (≈3.4 rad) the error stays < 0.3°."""
    q_e_n = quat.from_axis_angle([1.0, 0.0, 0.0], math.radians(3.0))
    plant = KinematicPlant(q_e_n, [(quat.normalize([0.05, 0.06, 1.0]), 0.0)])
    f = StrutFilter(q0=plant.q_h_s(0), vertical_threshold=math.radians(10.0))
    segs = [(4.0, 0.0, 0.3), (4.0, 0.0, -0.2), (4.0, 0.0, 0.35)]
    res = _drive(plant, f, segs, 0.005, z_every=4)
    assert max(e for e, _ in res) < 0.3
    z = z_meas_h(plant.p_n(0), Side.LOWER, tuple(plant.q_h_n()))
    e = f.update([0.0] * 3, plant.specific_force_s(0), (0.0, 0.0), tuple(plant.q_h_n()),
                 [0.0] * 3, z, 0.005)  # fmt: skip
    assert e.status is Status.DEGRADED_6AXIS


def _random_attitudes(rng: np.random.Generator, n: int, spread: float) -> list[np.ndarray]:
    """``n`` orientations within ``spread`` rad of a tilted mean (a strut driving over its node)."""
    base = quat.from_axis_angle([1.0, 0.3, 0.0], 0.4)
    return [quat.mul(quat.from_axis_angle(rng.normal(size=3), spread * rng.random()), base)
            for _ in range(n)]  # fmt: skip


@pytest.mark.parametrize("spread_deg", [40.0, 90.0])
def test_accel_norm_bias_converges_while_the_module_turns(
    rng: np.random.Generator, spread_deg: float
) -> None:
    """2 mg-scale bias (after calibration), noise 3 mg per sample, gravity wandering over a
    ±spread cone: the bias converges to within 0.3 mg (40°) / 0.15 mg (90°) in 300 s at 100 Hz;
    its stated σ covers the error."""
    b_true = np.array([0.018, -0.012, 0.02])  # m/s² (≈1.8, 1.2, 2 mg)
    est = AccelNormBias()
    atts = _random_attitudes(rng, 300, math.radians(spread_deg))
    for q in atts:  # 1 s in each attitude
        up = np.asarray(quat.rotate(quat.conj(q), [0.0, 0.0, G]))
        for _ in range(100):
            est.update(0.01, [0.0, 0.0, 0.0], up + b_true + 0.03 * rng.standard_normal(3))
    err = np.abs(np.asarray(est.bias) - b_true)
    tol = 0.003 if spread_deg < 60 else 0.0015
    assert np.all(err < tol), err
    assert np.all(err < 4.0 * np.asarray(est.sigma_bias) + 1e-4)


def test_accel_norm_bias_ignores_fast_rotation_and_moving(rng: np.random.Generator) -> None:
    est = AccelNormBias()
    for _ in range(500):  # rotating at 1 rad/s: not used
        est.update(0.01, [1.0, 0.0, 0.0], [0.0, 0.5, G + 0.1])
    assert est.samples == 0 and est.bias == (0.0, 0.0, 0.0)
    for _ in range(500):  # accelerating (norm 0.5 m/s² off): not used
        est.update(0.01, [0.0, 0.0, 0.0], [0.0, 0.0, G + 0.5])
    assert est.samples == 0
    for _ in range(500):  # still and level with a z bias of 0.02 m/s²: learned along z only
        est.update(0.01, [0.0, 0.0, 0.0], [0.0, 0.0, G + 0.02] + 0.01 * rng.standard_normal(3))
    assert est.bias[2] == pytest.approx(0.02, abs=0.003)
    assert abs(est.bias[0]) < 0.003 and abs(est.bias[1]) < 0.003


@pytest.mark.slow
def test_hard_helix_heading_correction_keeps_gravitys_tilt() -> None:
    """The harder evaluation's helix (tilting node, odometry errors, slip, 2 mg accelerometer
    drift; truth+noise localisation at 2.4° raw), 40 s, same seed for both corrections: with the
    heading correction and the online accelerometer bias the tilt error is gravity's (≤ 0.3°)
    and under half of Eq. 12's, whose f_z step pulls it with the localisation's error; the
    whole-orientation error is smaller too."""
    from freesn_lab.filters.evaluate import HARD, LoopConfig, _scenario, run_world
    from freesn_lab.filters.measure import truth_noise_measure

    out = {}
    for corr, online in (("heading", True), ("paper", False)):
        rng = np.random.default_rng(3)
        sc, world = _scenario("single-strut", 3)
        m = sc.motions[0]
        rec: dict[int, list[Any]] = {}
        cfg = LoopConfig(correction=corr, accel_bias_online=online)
        run_world(
            world, m.node, [m.strut], {m.strut: m.waypoints}, {m.strut: m.dwell_s},
            truth_noise_measure(rng), rng, cfg, max_time_s=40.0, case=HARD, record=rec,
        )  # fmt: skip
        d = rec[m.strut][int(cfg.settle_s / cfg.dt) + 100 :]
        tilt = [quat.central_angle(_up_s(x[2]), _up_s(x[3])) for x in d]
        geo = [float(quat.geodesic_angle(np.asarray(x[2]), x[3])) for x in d]
        out[corr] = (
            math.degrees(math.sqrt(float(np.mean(np.square(tilt))))),
            math.degrees(math.sqrt(float(np.mean(np.square(geo))))),
        )
    assert out["heading"][0] < 0.3 and out["heading"][0] < 0.5 * out["paper"][0], out
    assert out["heading"][1] < out["paper"][1], out
