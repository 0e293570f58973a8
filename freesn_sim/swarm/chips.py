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
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from freesn_agent.calibrate_imu import ImuCalibration

    from ..sensors import Mpu6050Model

F64 = NDArray[np.float64]

#: the IMU's dt when the world has not advanced since the last read (the swarm's 100 Hz filter)
DEFAULT_IMU_DT = 0.01


class _Imu:
    """An MPU6050 read at world times: dt is the world time since the previous read."""

    def __init__(self, rng: np.random.Generator) -> None:
        from ..sensors import Mpu6050Model

        self.model = Mpu6050Model(rng, block=64)  # the chip owns its rng: draw ahead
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


def six_position_calibration(model: Mpu6050Model, samples: int = 200) -> ImuCalibration:
    """What ``freesn calibrate imu`` records from MPU6050 ``model``: ``samples`` still readings
    at 100 Hz in each of its six poses (each axis up, then down; the first also gives the gyro
    bias), fitted by :func:`freesn_agent.calibrate_imu.calibrate`.  Advances ``model``."""
    from freesn_agent.calibrate_imu import G0, calibrate

    still: F64 | None = None
    poses = []
    for k in range(6):
        sf = np.zeros(3)
        sf[k // 2] = G0 if k % 2 == 0 else -G0
        reads = [model.read(np.zeros(3), sf, DEFAULT_IMU_DT) for _ in range(samples)]
        poses.append(np.array([a for _, a in reads]))
        if still is None:
            still = np.array([g for g, _ in reads])
    assert still is not None
    return calibrate(still, poses)


def factory_imu_calibration(seed: int, kind: str, module_id: int) -> ImuCalibration:
    """Module ``kind``:``module_id``'s IMU calibration as ``freesn calibrate imu`` would record it
    before the run (:func:`six_position_calibration`) on a twin of the module's MPU6050 — same
    seed, hence the same biases; its own draws, so the chip's in-service readings are
    untouched."""
    from dataclasses import replace

    from ..sensors import Mpu6050Model

    tag = {"node": 2, "strut": 3}[kind]
    twin = Mpu6050Model(np.random.default_rng([seed, tag, module_id]), block=64)
    return replace(six_position_calibration(twin), module=f"{kind}:{module_id}")
