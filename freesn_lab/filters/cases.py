"""Evaluation set-ups of ``freesn eval filters`` (:class:`Case`: the base under the node, the
wheels' errors, the IMU residuals) and the six-position calibration of a simulated IMU."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .base import BaseMotion
from .plant import OdometryErrors

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Case:
    """One evaluation set-up: the base under the node, the wheels' errors, the IMU residuals.

    ``accel_drift_mg``: 1σ accelerometer bias change (mg, per axis) *after* the six-position
    calibration (the MPU6050's zero-g level moves ≈0.3-0.5 mg/°C, datasheet: ±35/±60 mg over
    −40…85 °C; a few degrees of warm-up); ``imu_calibrated``: run the six-position calibration
    (:mod:`freesn_agent.calibrate_imu`) on each simulated IMU before the run.
    """

    name: str
    base: BaseMotion = field(default_factory=lambda: BaseMotion(0.0, yaw_amp=0.0, sway_amp=0.0))
    odometry: OdometryErrors = field(default_factory=OdometryErrors)
    imu_calibrated: bool = True
    accel_drift_mg: float = 0.0

    def describe(self) -> dict[str, Any]:
        b, o = self.base, self.odometry
        return {
            "base": "fixed, level" if b.still else (
                f"tilt {math.degrees(b.tilt_amp):.0f} deg (periods {b.tilt_periods} s), yaw "
                f"{math.degrees(b.yaw_amp):.0f} deg ({b.yaw_period} s), sway {b.sway_amp} m "
                f"({b.sway_periods} s)"
            ),
            "wheel_radius_scale": list(o.radius_scale),
            "wheel_interval_scale": o.interval_scale,
            "slip": {"rate_hz": o.slip_rate_hz, "duration_s": o.slip_duration_s,
                     "loss": o.slip_loss, "yaw_rad_s": o.slip_yaw},
            "imu_six_position_calibrated": self.imu_calibrated,
            "accel_drift_after_calibration_mg": self.accel_drift_mg,
        }  # fmt: skip


#: the paper's set-up (Sec. VI-C): node fixed and level, wheels exactly as nominal, no slip
PAPER = Case("paper")
#: the harder one: a tilting, turning, swaying node; +3 %/−2 % wheel radii, +5 % wheel interval,
#: slip episodes; accelerometer bias drifts 2 mg (1σ) after its calibration
HARD = Case(
    "hard",
    base=BaseMotion(),
    odometry=OdometryErrors((1.03, 0.98), 1.05, slip_rate_hz=0.1),
    accel_drift_mg=2.0,
)
#: ablation: the harder set-up with the accelerometers left uncalibrated (the old evaluation's IMU)
HARD_UNCALIBRATED = dataclasses.replace(HARD, name="hard-uncalibrated", imu_calibrated=False,
                                        accel_drift_mg=0.0)  # fmt: skip
CASES = {c.name: c for c in (HARD, PAPER, HARD_UNCALIBRATED)}
DEFAULT_CASES = ("hard", "paper")


def calibrate_imu_model(model: Any, dt: float, samples: int = 200) -> Any:
    """Run the six-position procedure (:func:`freesn_agent.calibrate_imu.calibrate`) on a
    simulated MPU6050: ``samples`` still readings per pose, gravity along ±x, ±y, ±z."""
    from freesn_agent.calibrate_imu import calibrate

    poses: list[F64] = []
    still = np.zeros((0, 3))
    for k in range(6):
        sf = np.zeros(3)
        sf[k // 2] = 9.80665 * (1.0 if k % 2 == 0 else -1.0)
        reads = [model.read(np.zeros(3), sf, dt) for _ in range(samples)]
        poses.append(np.array([r[1] for r in reads]))
        if k == 0:
            still = np.array([r[0] for r in reads])
    return calibrate(still, poses)
