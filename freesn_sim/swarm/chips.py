"""The sensor chips of one module: what its own hardware reads from the physical truth at it.

A node carries 42 MLX90393 magnetometers and an MPU6050; a strut an MPU6050 and four wheel
encoders (two per vehicle).  :class:`NodeChips` / :class:`StrutChips` hold those models for one
module, seeded from ``(seed, kind tag, module id)`` alone, so the same module reads the same
numbers wherever its chips are simulated — inside the single-process swarm
(:class:`~freesn_sim.swarm.port.SwarmWorldPort`) or in a worker process next to its agent
(:mod:`freesn_sim.swarm.workers`), which gets the truth from the world server.

Truth in, readings out (sans-IO): ``b_true (42, 3)`` T node frame, ``omega (3,)`` rad/s and
``specific_force (3,)`` m/s² body frame, ``t`` world time s, ``wheel_angles (2, 2)`` rad
``[side, (left, right)]`` cumulative rolling angles.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

#: the IMU's dt when the world has not advanced since the last read (the swarm's 100 Hz filter)
DEFAULT_IMU_DT = 0.01


class _Imu:
    """An MPU6050 read at world times: dt is the world time since the previous read."""

    def __init__(self, rng: np.random.Generator) -> None:
        from ..sensors import Mpu6050Model

        self.model = Mpu6050Model(rng)
        self._t: float | None = None

    def _dt(self, t: float) -> float:
        last, self._t = self._t, t
        return DEFAULT_IMU_DT if last is None or t - last <= 0.0 else t - last

    def imu(self, omega: F64, specific_force: F64, t: float) -> tuple[F64, F64]:
        """(accel m/s², gyro rad/s) of the module body (MPU6050 model applied)."""
        g, a = self.model.read(omega, specific_force, self._dt(t))
        return a, g


class NodeChips(_Imu):
    """Node ``node_id``'s magnetometer array (seed ``[seed, 1, id]``) and IMU (seed
    ``[seed, 2, id]``)."""

    def __init__(self, seed: int, node_id: int) -> None:
        from ..sensors import Mlx90393ArrayModel

        super().__init__(np.random.default_rng([seed, 2, node_id]))
        self.mlx = Mlx90393ArrayModel(np.random.default_rng([seed, 1, node_id]))

    def magnetometers(self, b_true: F64) -> F64:
        """(42, 3) T, sensor frames M_m (noise, gain, misalignment, LSB, clipping)."""
        readings, _dead = self.mlx.read(b_true)
        return readings


class StrutChips(_Imu):
    """Strut ``strut_id``'s IMU (seed ``[seed, 3, id]``) and wheel encoders (seed
    ``[seed, 4, id, side, wheel]`` each)."""

    def __init__(self, seed: int, strut_id: int) -> None:
        from ..sensors import WheelEncoder

        super().__init__(np.random.default_rng([seed, 3, strut_id]))
        enc = [
            WheelEncoder(np.random.default_rng([seed, 4, strut_id, side, w]))
            for side in (0, 1)
            for w in (0, 1)
        ]
        self.cpr = enc[0].cpr
        self.phase = np.array([e.phase for e in enc]).reshape(2, 2)
        self.rad_per_count = enc[0].rad_per_count
        self.counts = np.zeros((2, 2))  # the last counts read

    def encoders(self, wheel_angles: F64) -> F64:
        """(2, 2) cumulative wheel angles, rad, as counted: floor(θ/2π · cpr + phase) counts
        (:class:`freesn_sim.sensors.WheelEncoder`, all four at once)."""
        ang = np.asarray(wheel_angles, dtype=np.float64).reshape(2, 2)
        counts = np.floor(ang / (2.0 * math.pi) * self.cpr + self.phase)
        self.counts = counts
        out: F64 = counts * self.rad_per_count
        return out
