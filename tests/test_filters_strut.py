"""Strut orientation filter (Eq. 8–15, 27–30): gradient, convergence, gyrodometry, degradation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from freesn_agent import quat
from freesn_agent.control.kinematics import body_to_wheel
from freesn_agent.filters import (
    OmegaSource,
    Status,
    StrutFilter,
    select_reference,
    z_meas_h,
)
from freesn_agent.ids import Side
from freesn_lab.filters.plant import KinematicPlant

G = 9.80665


def _objective(q: np.ndarray, a: np.ndarray, z: np.ndarray) -> float:
    """½‖f‖² of Eq. 9 with the simplified f_g (Eq. 27) and f_z (Eq. 28), which Eq. 29/30
    differentiate."""
    w, x, y, zz = q
    fg = np.array([2 * (x * zz - w * y), 2 * (y * zz + w * x), 1 - 2 * x * x - 2 * y * y]) - a
    fz = np.array([2 * (x * zz + w * y), 2 * (y * zz - w * x), 1 - 2 * x * x - 2 * y * y]) - z
    return 0.5 * float(fg @ fg + fz @ fz)


def test_simplified_gradient_matches_eq12_numerically(rng: np.random.Generator) -> None:
    """The filter's correction is −β∇f/‖∇f‖ with ∇f of Eq. 12 (Jacobians Eq. 29/30): compare the
    step it takes (zero rates, tiny dt) with a finite-difference gradient of ½‖f‖², on the
    tangent space of the unit sphere (the update is normalised)."""
    for _ in range(20):
        q = quat.random(1, rng)[0]
        a = quat.normalize(rng.normal(size=3))
        z = quat.normalize(rng.normal(size=3))
        num = np.zeros(4)
        h = 1e-7
        for i in range(4):
            d = np.zeros(4)
            d[i] = h
            num[i] = (_objective(q + d, a, z) - _objective(q - d, a, z)) / (2 * h)
        dt = 1e-6
        f = StrutFilter(gain=1.0, q0=q, vertical_threshold=0.0, correction="paper")
        f.update([0.0, 0.0, 0.0], a, (0.0, 0.0), (1.0, 0.0, 0.0, 0.0), [0.0] * 3, z, dt)
        assert f.q is not None
        expected = -num / np.linalg.norm(num)
        expected -= (expected @ q) * q
        got = (np.array(f.q) - q) / dt
        assert np.allclose(got, expected, atol=1e-4), (got, expected)


@pytest.mark.parametrize("correction", ["paper", "heading"])
def test_converges_from_90_degrees_static(rng: np.random.Generator, correction: str) -> None:
    for _ in range(4):
        qt = quat.random(1, rng)[0]
        zh = quat.rotate(qt, [0.0, 0.0, 1.0])
        if abs(zh[2]) > 0.95:
            continue
        err = quat.from_axis_angle(rng.normal(size=3), math.pi / 2)
        f = StrutFilter(gain=0.1, q0=quat.mul(err, qt), correction=correction, heading_gain=5.0)
        acc = quat.rotate(quat.conj(qt), [0.0, 0.0, G])
        for _ in range(6000):
            e = f.update([0.0] * 3, acc, (0.0, 0.0), (1.0, 0.0, 0.0, 0.0), [0.0] * 3, zh, 0.005)
        assert math.degrees(float(quat.geodesic_angle(np.array(e.q_h_s), qt))) <= 0.1


def _drive(
    plant: KinematicPlant,
    f: StrutFilter,
    wheels_cmd: list[tuple[float, float, float]],
    dt: float,
    z_every: int = 5,
) -> list[tuple[float, OmegaSource]]:
    """Run the plant with (duration, ω_f, ω_s) segments, exact sensors; returns errors (deg)."""
    out = []
    k = 0
    q_h_n = tuple(float(c) for c in plant.q_h_n())
    for dur, wf, ws in wheels_cmd:
        wl, wr = body_to_wheel(wf, ws)
        duty = (wl / plant.spec.wheel_speed_max, wr / plant.spec.wheel_speed_max)
        for _ in range(round(dur / dt)):
            v = plant.vehicles[0]
            a0 = v.wheel_angle.copy()
            plant.step([duty], dt)
            k += 1
            wheels = tuple((v.wheel_angle - a0) / dt)
            z = None
            if k % z_every == 0:
                z = z_meas_h(plant.p_n(0), Side.LOWER, q_h_n)
            e = f.update(v.omega_rel_s, plant.specific_force_s(0), wheels, q_h_n, [0.0] * 3, z, dt)
            err = math.degrees(float(quat.geodesic_angle(np.array(e.q_h_s), plant.q_h_s(0))))
            out.append((err, e.omega_source))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("correction", ["paper", "heading"])
def test_converges_from_90_degrees_while_driving(correction: str) -> None:
    q_e_n = quat.from_axis_angle([1.0, 0.2, 0.0], math.radians(5.0))
    plant = KinematicPlant(q_e_n, [(quat.normalize([0.5, 0.2, 0.8]), 0.4)])
    err = quat.from_axis_angle([0.3, -1.0, 0.2], math.pi / 2)
    f = StrutFilter(
        gain=0.1, q0=quat.mul(err, plant.q_h_s(0)), correction=correction, heading_gain=5.0
    )
    segs = [(4.0, 0.05, 0.0), (3.0, 0.0, 0.3), (4.0, 0.05, 0.05), (3.0, 0.0, -0.2)] * 2
    # from 90° the heading correction converges slower (its yaw step waits for gravity's tilt:
    # ≈20 s at β = 0.1 rad/s against ≈6 s for Eq. 12): it gets 5 s more standing still
    segs += [(5.0, 0.0, 0.0)] * (1 if correction == "paper" else 2)
    res = _drive(plant, f, segs, 0.005, z_every=2)
    assert res[5][0] > 80.0
    assert max(e for e, _ in res[-1000:]) <= 0.1
    assert all(s is OmegaSource.ODOMETRY for _, s in res[-1000:])


def test_gyrodometry_switches_to_gyro_when_wheels_slip() -> None:
    """Slip: the body turns with an extra yaw rate the encoders do not see.  Gyrodometry must
    take the gyro for those steps; with Ω_th = ∞ (odometry only) the yaw error grows instead."""
    q_e_n = quat.from_axis_angle([1.0, 0.2, 0.0], math.radians(5.0))
    errs = {}
    for th in (0.02, math.inf):
        plant = KinematicPlant(q_e_n, [(quat.normalize([0.5, 0.2, 0.8]), 0.4)])
        f = StrutFilter(gain=0.005, omega_th=th, q0=plant.q_h_s(0))
        res = _drive(plant, f, [(2.0, 0.05, 0.0)], 0.01)
        plant.vehicles[0].extra_yaw_rate = 0.2  # slipping: 0.2 rad/s unseen by the encoders
        slip = _drive(plant, f, [(3.0, 0.05, 0.0)], 0.01)
        plant.vehicles[0].extra_yaw_rate = 0.0
        after = _drive(plant, f, [(1.0, 0.05, 0.0)], 0.01)
        if th == 0.02:
            assert all(s is OmegaSource.ODOMETRY for _, s in res)
            assert sum(s is OmegaSource.GYRO for _, s in slip) >= 0.98 * len(slip)
            assert all(s is OmegaSource.ODOMETRY for _, s in after[1:])
        errs[th] = max(e for e, _ in slip)
    assert errs[0.02] < 0.2
    assert errs[math.inf] > 10.0 * errs[0.02]


def test_near_vertical_axis_degrades_to_6_axis() -> None:
    qt = quat.from_axis_angle([1.0, 0.0, 0.0], math.radians(4.0))
    f = StrutFilter(q0=qt, vertical_threshold=math.radians(10.0))
    zh = quat.rotate(qt, [0.0, 0.0, 1.0])
    acc = quat.rotate(quat.conj(qt), [0.0, 0.0, G])
    e = f.update([0.0] * 3, acc, (0.0, 0.0), (1.0, 0.0, 0.0, 0.0), [0.0] * 3, zh, 0.01)
    assert e.status is Status.DEGRADED_6AXIS and e.degraded
    q2 = quat.from_axis_angle([1.0, 0.0, 0.0], math.radians(30.0))
    f2 = StrutFilter(q0=q2)
    e2 = f2.update(
        [0.0] * 3,
        quat.rotate(quat.conj(q2), [0.0, 0.0, G]),
        (0.0, 0.0),
        (1.0, 0.0, 0.0, 0.0),
        [0.0] * 3,
        quat.rotate(q2, [0.0, 0.0, 1.0]),
        0.01,
    )
    assert e2.status is Status.OK and not e2.degraded


def test_reference_selection_and_measurement_sign() -> None:
    assert select_reference(True, True) is Side.LOWER
    assert select_reference(False, True) is Side.UPPER
    assert select_reference(True, False) is Side.LOWER
    assert select_reference(False, False) is None
    q_h_n = quat.from_axis_angle([0.0, 1.0, 0.0], 0.3)
    p = np.array([0.0, 0.6, 0.8])
    lo = np.array(z_meas_h(p, Side.LOWER, q_h_n))
    up = np.array(z_meas_h(p, Side.UPPER, q_h_n))
    assert np.allclose(lo, quat.rotate(q_h_n, p))
    assert np.allclose(up, -lo)


def test_bad_samples_rejected_and_reference_change_reinitialises() -> None:
    qt = quat.from_axis_angle([1.0, 0.0, 0.0], 0.6)
    zh = tuple(quat.rotate(qt, [0.0, 0.0, 1.0]))
    acc = tuple(quat.rotate(quat.conj(qt), [0.0, 0.0, G]))
    ok = {
        "gyro_s": [0.0, 0.0, 0.01],
        "accel_s": acc,
        "wheels": (0.1, 0.1),
        "q_h_n": (1.0, 0.0, 0.0, 0.0),
        "gyro_n": [0.0] * 3,
        "z_h": zh,
        "dt": 0.01,
    }
    f = StrutFilter(q0=qt)
    q = f.q
    bads: list[dict[str, object]] = [
        {"gyro_s": [math.nan, 0.0, 0.0]},
        {"accel_s": [0.0, 0.0, 0.0]},
        {"accel_s": [0.0, 0.0, 1e4]},
        {"wheels": (math.inf, 0.0)},
        {"q_h_n": (2.0, 0.0, 0.0, 0.0)},
        {"dt": 0.0},
        {"dt": 10.0},
        {"gyro_n": [1e3, 0.0, 0.0]},
    ]
    for bad in bads:
        e = f.update(**{**ok, **bad})  # type: ignore[arg-type]
        assert e.status is Status.REJECTED, bad
        assert f.q == q
    assert f.update(**ok).status is Status.OK  # type: ignore[arg-type]
    # the other connector becomes the reference: H is another node's, start over
    e = f.update(**ok, side=Side.UPPER)  # type: ignore[arg-type]
    assert e.status is Status.UNINITIALISED and e.reference is Side.UPPER
    # without a magnetic measurement a fresh filter waits
    g = StrutFilter()
    assert g.update(**{**ok, "z_h": None}).status is Status.UNINITIALISED  # type: ignore[arg-type]
    e = g.update(**ok)  # type: ignore[arg-type]
    assert math.degrees(float(quat.geodesic_angle(np.array(e.q_h_s), qt))) < 1e-6


@pytest.mark.parametrize("correction", ["paper", "heading"])
def test_bad_magnetic_sample_gives_a_gyro_only_step(correction: str) -> None:
    """A NaN or non-unit z_meas_h drops only the f_z correction: the step integrates the gyro /
    odometry and steps on gravity exactly as a step without localisation, status GYRO_ONLY."""
    qt = quat.from_axis_angle([1.0, 0.0, 0.0], 0.6)
    zh = tuple(quat.rotate(qt, [0.0, 0.0, 1.0]))
    acc = tuple(quat.rotate(quat.conj(qt), [0.0, 0.0, G]))
    args = {
        "gyro_s": [0.02, -0.01, 0.05], "accel_s": acc, "wheels": (0.0, 0.0),
        "q_h_n": (1.0, 0.0, 0.0, 0.0), "gyro_n": [0.0] * 3, "dt": 0.01,
    }  # fmt: skip
    for bad in [(math.nan, 0.0, 1.0), (0.0, 0.0, 3.0), (math.inf, 0.0, 0.0)]:
        # β = 0: the "turned" check below sees the gyro integral alone (the gravity step, every
        # IMU step in the heading correction, is covered by the equality with ``ref``)
        kw = {"q0": qt, "z_timeout": 10.0, "correction": correction, "gain": 0.0}
        f, ref = StrutFilter(**kw), StrutFilter(**kw)  # type: ignore[arg-type]
        f.update(z_h=zh, **args)  # type: ignore[arg-type]
        ref.update(z_h=zh, **args)  # type: ignore[arg-type]
        q_before = f.q
        e = f.update(z_h=bad, **args)  # type: ignore[arg-type]
        r = ref.update(z_h=None, **args)  # type: ignore[arg-type]
        assert e.status is Status.GYRO_ONLY and not e.z_used
        assert f.q == r.q_h_s  # identical to the step without a measurement
        assert q_before is not None and f.q is not None
        # the gyro was integrated: 0.05 rad/s about z for 10 ms moved the estimate
        turned = float(quat.geodesic_angle(np.array(f.q), np.array(q_before)))
        assert turned == pytest.approx(0.01 * math.hypot(0.02, 0.01, 0.05), rel=0.05)


def test_odometry_parameters_estimated_online() -> None:
    """Plant wheels 4 % larger and interval 5 % wider than nominal: the filter's fit of Eq. 7's
    rows (gyro relative rate against odometry on trusted steps) finds the true scales to 0.5 %."""
    from freesn_agent.spec import SPEC

    r_n, l_w = SPEC.node_radius, SPEC.wheel_interval
    s_nom, s_true = math.sqrt(4 * r_n**2 - l_w**2), math.sqrt(4 * r_n**2 - (1.05 * l_w) ** 2)
    true_f, true_s = 1.04 * s_nom / s_true, 1.04 / 1.05
    p = KinematicPlant(
        [1.0, 0.0, 0.0, 0.0], [([0.3, 0.2, 0.93], 0.4)],
        wheel_radius_scale=(1.04, 1.04), interval_scale=1.05,
    )  # fmt: skip
    f = StrutFilter(q0=p.q_h_s(0), odometry_memory=60.0, omega_th=0.05)
    dt = 0.01
    for k in range(3000):
        duty = (0.5, 0.7) if (k // 400) % 2 == 0 else (-0.6, 0.6)
        p.step([duty], dt)
        w = tuple(p.vehicles[0].wheel_speed)
        z = tuple(p.p_n(0)) if k % 5 == 0 else None
        f.update(p.vehicles[0].omega_rel_s, p.specific_force_s(0), w, p.q_h_n(), [0.0] * 3, z, dt)
    cf, cs = f.odometry_scale
    assert cf == pytest.approx(true_f, rel=5e-3)
    assert cs == pytest.approx(true_s, rel=5e-3)


@pytest.mark.parametrize("side", [Side.LOWER, Side.UPPER])
def test_odometry_sign_by_side(side: Side) -> None:
    """The go rate reported for pure odometry is Eq. 13 for the given side."""
    qt = quat.from_axis_angle([1.0, 0.0, 0.0], 0.6)
    f = StrutFilter(q0=qt, omega_th=1e9)
    f.reset(qt, side)
    acc = quat.rotate(quat.conj(qt), [0.0, 0.0, G])
    e = f.update([0.0] * 3, acc, (0.5, 1.5), (1.0, 0.0, 0.0, 0.0), [0.0] * 3, None, 0.01, side)
    from freesn_agent.control.kinematics import odometry_omega

    assert e.omega_go_s == pytest.approx(odometry_omega(0.5, 1.5, side))
