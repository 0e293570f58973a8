"""Per-strut error records of ``freesn eval filters`` and their summaries (degrees)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


def deg_stats(x: Sequence[float] | F64) -> dict[str, float]:
    """``{"mean", "rms"}`` of angles in rad, reported in degrees."""
    a = np.degrees(np.asarray(x, dtype=float))
    if a.size == 0:
        return {"mean": math.nan, "rms": math.nan}
    return {"mean": float(np.mean(a)), "rms": float(np.sqrt(np.mean(a * a)))}


@dataclass
class StrutRecord:
    """Per-strut error samples (rad) and the controller's per-waypoint errors (rad)."""

    z_meas: list[float] = field(default_factory=list)
    z_est: list[float] = field(default_factory=list)
    geodesic: list[float] = field(default_factory=list)
    euler: list[F64] = field(default_factory=list)
    reached: list[float] = field(default_factory=list)
    reached_est: list[float] = field(default_factory=list)
    timeouts: int = 0
    p_first: F64 | None = None
    variation: list[float] = field(default_factory=list)
    degraded_steps: int = 0
    gyro_steps: int = 0
    steps: int = 0
    odometry_scale: tuple[float, float] = (1.0, 1.0)
    slip_s: float = 0.0

    def summary(self) -> dict[str, Any]:
        eu = np.abs(np.asarray(self.euler)) if self.euler else np.zeros((0, 3))
        return {
            "z_meas_central_deg": deg_stats(self.z_meas),
            "z_est_central_deg": deg_stats(self.z_est),
            "geodesic_deg": deg_stats(self.geodesic),
            "euler_alpha_deg": deg_stats(eu[:, 0]),
            "euler_beta_deg": deg_stats(eu[:, 1]),
            "euler_gamma_deg": deg_stats(eu[:, 2]),
            "controller": {
                "waypoints_reached": len(self.reached),
                "timeouts": self.timeouts,
                "true_error_at_reach_deg": deg_stats(self.reached),
                "max_true_error_at_reach_deg": (
                    float(np.degrees(max(self.reached))) if self.reached else math.nan
                ),
                "max_estimated_error_at_reach_deg": (
                    float(np.degrees(max(self.reached_est))) if self.reached_est else math.nan
                ),
            },
            "degraded_6axis_fraction": self.degraded_steps / max(self.steps, 1),
            "gyro_fraction": self.gyro_steps / max(self.steps, 1),
            "odometry_scale_estimate": list(self.odometry_scale),
            "slip_time_s": self.slip_s,
        }
