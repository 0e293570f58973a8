"""IMU calibration (freesn_agent.calibrate_imu): gyro bias at rest, six-position accelerometer."""

from __future__ import annotations

import math

import numpy as np
import pytest

from freesn_agent import quat
from freesn_agent.calibrate_imu import (
    G0,
    ImuCalibration,
    calibrate,
    gyro_bias_at_rest,
    six_position,
)
from freesn_agent.errors import ConfigError
from freesn_sim.sensors import Mpu6050Model


def test_gyro_bias_converges_on_a_still_period() -> None:
    """A simulated MPU6050 at rest: 2 s at 100 Hz give its bias within 0.01 °/s (white noise
    0.033 °/s a sample → 0.0023 °/s 1σ on the mean); a module that turns is refused."""
    rng = np.random.default_rng(4)
    imu = Mpu6050Model(rng)
    g, truth = [], []
    for _ in range(200):
        g.append(imu.read(np.zeros(3), [0.0, 0.0, G0], 0.01)[0])
        truth.append(imu.gyro_bias)  # the bias walks: compare with its mean over the period
    est, std = gyro_bias_at_rest(g)
    assert np.max(np.abs(est - np.mean(truth, axis=0))) < math.radians(0.01)
    assert 0.0 < std < math.radians(0.1)
    turning = np.array([imu.read([0.0, 0.0, 0.3], [0.0, 0.0, G0], 0.01)[0] for _ in range(200)])
    turning[100:] *= -1.0
    with pytest.raises(ConfigError):
        gyro_bias_at_rest(turning)


def test_six_position_fit_recovers_bias_and_scale_from_rough_poses() -> None:
    """Poses placed only roughly (up to 8° off each axis), bias (40, −30, 70) mg, scales ±2 %:
    the fit gets the bias within 0.2 mg and the scales within 2e-4 from noisy pose means."""
    rng = np.random.default_rng(7)
    b = np.array([0.040, -0.030, 0.070]) * G0
    s = np.array([1.02, 0.985, 1.01])
    means = []
    for k in range(6):
        up = np.zeros(3)
        up[k // 2] = 1.0 if k % 2 == 0 else -1.0
        tilt = quat.from_rotvec(rng.normal(0.0, math.radians(5.0), 3))
        f = G0 * quat.rotate(tilt, up)
        means.append(s * f + b + rng.normal(0.0, 2e-5 * G0, 3))
    # two extra rough poses make the fit over-determined
    for v in ([1.0, 1.0, 0.0], [0.0, -1.0, 1.0]):
        means.append(s * G0 * np.asarray(v) / math.sqrt(2.0) + b)
    bias, scale, res = six_position(means)
    assert np.max(np.abs(bias - b)) < 2e-4 * G0
    assert np.max(np.abs(scale - s)) < 2e-4
    assert res < 1e-3
    with pytest.raises(ConfigError):
        six_position(means[:4] + means[:2])  # the z axis never pointed up and down


def test_calibrate_a_simulated_mpu6050_and_round_trip(tmp_path: object) -> None:
    """The whole procedure on the simulator's MPU6050 (bias 1σ 20 mg): corrected specific force
    within 0.5 mg of the truth in every pose; the file round-trips."""
    from pathlib import Path

    rng = np.random.default_rng(11)
    imu = Mpu6050Model(rng)
    still, poses, gb = None, [], np.zeros(3)
    for k in range(6):
        sf = np.zeros(3)
        sf[k // 2] = G0 * (1.0 if k % 2 == 0 else -1.0)
        r = [imu.read(np.zeros(3), sf, 0.01) for _ in range(200)]
        poses.append(np.array([x[1] for x in r]))
        if still is None:
            still, gb = np.array([x[0] for x in r]), imu.gyro_bias
    assert still is not None
    cal = calibrate(still, poses, module="strut:3")
    assert np.max(np.abs(np.array(cal.accel_bias) - imu.accel_bias)) < 0.5e-3 * G0
    assert np.max(np.abs(cal.gyro(gb))) < math.radians(0.01)  # vs the bias at the still pose
    a = cal.accel(imu.accel_bias + np.array([0.0, 0.0, G0]))
    assert np.max(np.abs(a - [0.0, 0.0, G0])) < 0.5e-3 * G0
    path = Path(str(tmp_path)) / "imu.json"
    cal.save(path)
    assert ImuCalibration.load(path) == cal
    path.write_text("{}", encoding="utf-8")
    with pytest.raises(ConfigError):
        ImuCalibration.load(path)
