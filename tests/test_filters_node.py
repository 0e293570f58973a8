"""Node orientation filter (Sec. IV-B-1): ahrs reference, convergence, yaw zeroing, rejection."""

from __future__ import annotations

import math

import numpy as np
from ahrs.filters import Madgwick

from freesn_agent import quat
from freesn_agent.filters import NodeFilter, Status

G = 9.80665


def _tilt_deg(q_est: np.ndarray, q_true: np.ndarray) -> float:
    """Inclination error: angle between the estimated and true up direction in N."""
    u1 = quat.rotate(quat.conj(q_est), [0.0, 0.0, 1.0])
    u2 = quat.rotate(quat.conj(q_true), [0.0, 0.0, 1.0])
    return float(np.degrees(quat.central_angle(u1, u2)))


def test_equals_ahrs_madgwick_without_zeroing(rng: np.random.Generator) -> None:
    n = 1500
    gyr = rng.normal(0.0, 0.6, (n, 3))
    acc = rng.normal(0.0, 1.0, (n, 3)) + np.array([0.0, 0.0, G])
    q0 = quat.normalize(rng.normal(size=4))
    for gain, freq in ((0.033, 100.0), (0.1, 250.0)):
        ref = Madgwick(gyr=gyr, acc=acc, q0=q0, gain=gain, frequency=freq).Q
        f = NodeFilter(gain=gain, zero_yaw_rate=False, q0=q0)
        out = [q0]
        for t in range(1, n):
            e = f.update(gyr[t], acc[t], 1.0 / freq)
            assert e.status is Status.OK
            out.append(np.array(e.q_h_n))
        assert np.max(np.abs(np.array(out) - ref)) < 1e-9


def _motion(n: int, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact node motion: body rates (N) with a strong yaw component, true q_e_n, accelerometer."""
    t = np.arange(n) * dt
    w = np.stack(
        [0.1 * np.sin(0.7 * t), 0.08 * np.cos(0.45 * t), 0.3 * np.sin(0.2 * t) + 0.1], axis=1
    )
    q = np.empty((n, 4))
    q[0] = quat.from_axis_angle([1.0, 0.0, 0.0], 0.3)
    for k in range(1, n):
        q[k] = quat.normalize(quat.mul(q[k - 1], quat.from_rotvec(w[k] * dt)))
    acc = quat.rotate(quat.conj(q), [0.0, 0.0, G])
    return w, q, acc


def test_converges_from_90_degrees_noise_free() -> None:
    """Moving node (rates up to 0.4 rad/s, 400 Hz), 90° initial tilt error: ≤ 0.1° over the last
    2.5 s.  (Madgwick's normalised step chatters by ~β·dt and lags by ~ω·dt: it uses the prior
    orientation with the new accelerometer sample, exactly as ahrs does.)"""
    dt = 0.0025
    w, q, acc = _motion(12000, dt)
    for zero in (True, False):
        err = quat.from_axis_angle([0.0, 1.0, 0.0], math.pi / 2)
        f = NodeFilter(gain=0.1, zero_yaw_rate=zero, q0=quat.mul(err, q[0]))
        worst = 0.0
        for k in range(1, len(q)):
            e = f.update(w[k], acc[k], dt)
            if k == 10:
                assert _tilt_deg(np.array(e.q_h_n), q[k]) > 80.0
            if k >= len(q) - 1000:
                worst = max(worst, _tilt_deg(np.array(e.q_h_n), q[k]))
        assert worst <= 0.1


def test_zeroing_keeps_the_estimate_free_of_yaw_motion() -> None:
    """With zeroing the estimate is the tilt only: q_h_n's yaw (about H's z) stays put while the
    node spins about the vertical, and the tilt matches."""
    dt = 0.01
    n = 3000
    q_e_n = quat.from_axis_angle([1.0, 0.0, 0.0], 0.4)
    w_e = np.array([0.0, 0.0, 1.0])  # spin about the world vertical
    f = NodeFilter(gain=0.033, zero_yaw_rate=True, q0=[1.0, 0.0, 0.0, 0.0])
    f0 = NodeFilter(gain=0.033, zero_yaw_rate=True)
    for _ in range(n):
        q_e_n = quat.normalize(quat.mul(quat.from_rotvec(w_e * dt), q_e_n))
        w_n = quat.rotate(quat.conj(q_e_n), w_e)
        a_n = quat.rotate(quat.conj(q_e_n), [0.0, 0.0, G])
        e = f.update(w_n, a_n, dt)
        f0.update(w_n, a_n, dt)
    assert _tilt_deg(np.array(e.q_h_n), q_e_n) < 0.1
    # the H frame followed the spin: the estimate equals the shortest-arc tilt (zero yaw)
    assert f0.q is not None
    up = quat.rotate(quat.conj(q_e_n), [0.0, 0.0, 1.0])
    q_tilt = quat.from_two_vectors(up, [0.0, 0.0, 1.0])
    assert math.degrees(float(quat.geodesic_angle(np.array(f0.q), q_tilt))) < 0.2


def test_bad_samples_are_rejected_without_touching_the_state() -> None:
    f = NodeFilter(q0=[0.9, 0.1, 0.2, 0.3])
    q = f.q
    bad = [
        ([math.nan, 0.0, 0.0], [0.0, 0.0, G], 0.01),
        ([0.0, 0.0, 0.0], [0.0, math.inf, G], 0.01),
        ([100.0, 0.0, 0.0], [0.0, 0.0, G], 0.01),  # beyond ±2000 °/s
        ([0.0, 0.0, 0.1], [0.0, 0.0, 500.0], 0.01),  # beyond ±16 g
        ([0.0, 0.0, 0.1], [0.0, 0.0, G], -0.01),
        ([0.0, 0.0, 0.1], [0.0, 0.0, G], math.nan),
        ([0.0, 0.0, 0.1], [0.0, 0.0, G], 5.0),
    ]
    for g, a, dt in bad:
        e = f.update(g, a, dt)
        assert e.status is Status.REJECTED
        assert f.q == q
    assert f.update([0.0, 0.0, 0.1], [0.0, 0.0, 0.0], 0.01).status is Status.GYRO_ONLY
    assert NodeFilter().update([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0.01).status is (
        Status.UNINITIALISED
    )
    # initialisation from the accelerometer gives the tilt
    f2 = NodeFilter()
    e = f2.update([0.0, 0.0, 0.0], [0.0, G * math.sin(0.2), G * math.cos(0.2)], 0.01)
    assert e.status is Status.OK
    assert e.up_n[1] == pytest_approx(math.sin(0.2))


def pytest_approx(x: float) -> object:
    import pytest

    return pytest.approx(x, abs=1e-12)
