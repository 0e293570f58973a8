"""Gyro bias at rest (:class:`freesn_agent.filters.bias.RestGyroBias`): converges on a still
period, holds through motion, follows a bias walk."""

from __future__ import annotations

import math

import numpy as np

from freesn_agent.filters.bias import RestGyroBias

G = np.array([0.0, 0.0, 9.80665])
DEG = math.pi / 180.0


def test_converges_on_a_synthetic_still_period(rng: np.random.Generator) -> None:
    bias = np.array([0.4, -0.7, 0.25]) * DEG  # rad/s, ~1σ of the MPU6050 residue
    est = RestGyroBias()
    dt = 0.01
    for _ in range(int(3.0 / dt)):  # 3 s at rest, gyro noise 0.005°/s/√Hz at 44 Hz
        g = bias + 0.005 * DEG * math.sqrt(44.0) * rng.standard_normal(3)
        a = G + 0.004 * rng.standard_normal(3)
        b = est.update(dt, g, a)
    assert est.settled
    assert np.linalg.norm(np.asarray(b) - bias) < 0.02 * DEG  # 2 % of 1°/s after 2 s of rest


def test_ignores_motion_and_keeps_the_estimate(rng: np.random.Generator) -> None:
    bias = np.array([0.3, 0.1, -0.2]) * DEG
    est = RestGyroBias()
    for _ in range(300):
        est.update(0.01, bias + 1e-4 * rng.standard_normal(3), G)
    before = np.asarray(est.bias)
    # rotating at 10°/s about x (gravity turns in the module frame): no update
    n = est.samples
    for k in range(300):
        ang = 10.0 * DEG * k * 0.01
        a = np.array([0.0, 9.80665 * math.sin(ang), 9.80665 * math.cos(ang)])
        est.update(0.01, bias + np.array([10.0 * DEG, 0.0, 0.0]), a)
    assert est.samples == n and np.allclose(est.bias, before)
    # a slow yaw (2°/s, invisible to the accelerometer) is above gyro_max: no update either
    for _ in range(300):
        est.update(0.01, bias + np.array([0.0, 0.0, 2.0 * DEG]), G)
    assert est.samples == n
    # the caller says the wheels turn: no update
    for _ in range(300):
        est.update(0.01, bias, G, still=False)
    assert est.samples == n


def test_rejects_bad_samples_and_parameters() -> None:
    est = RestGyroBias()
    assert est.update(0.01, [math.nan, 0.0, 0.0], G) == (0.0, 0.0, 0.0)
    assert est.update(-0.01, [0.0, 0.0, 0.0], G) == (0.0, 0.0, 0.0)
    try:
        RestGyroBias(tau=0.0)
    except ValueError:
        pass
    else:
        raise AssertionError("tau=0 accepted")


def test_a_bias_above_the_rest_threshold_is_still_found(rng: np.random.Generator) -> None:
    """|b| = 2.6°/s (beyond gyro_max, within gyro_max_first): the first rest finds it."""
    bias = np.array([1.5, -1.5, 1.5]) * DEG
    est = RestGyroBias()
    for _ in range(300):
        est.update(0.01, bias + 0.03 * DEG * rng.standard_normal(3), G)
    assert est.settled and np.linalg.norm(np.asarray(est.bias) - bias) < 0.05 * DEG
