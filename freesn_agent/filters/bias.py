"""Gyro bias estimated whenever the module is at rest (:class:`RestGyroBias`).

The filters of Sec. IV-B integrate the gyro; a residual MEMS bias (MPU6050 zero-rate offset after
the power-on calibration: a few tenths of °/s) then drifts every estimate that the correction
(rate β, Eq. 8) cannot hold: the strut filter's gain is 0.005 rad/s (0.29°/s), so a strut whose
bias is larger drifts linearly — seen in the fake swarm as a fused pose error growing by
≈0.1 mm/s on a structure that stands still.  A module at rest measures its bias directly: the gyro
then reads bias + noise (Earth's rate, 0.004°/s, is below the noise).

"At rest" is decided from the module's own data, every sample: the accelerometer within
``accel_tol`` of its recent mean (no translation or tilting), the bias-corrected gyro below
``gyro_max`` (no rotation about the vertical either; ``gyro_max_first`` until the first
``rest_s`` were averaged, since the bias itself can exceed ``gyro_max``), and the caller's
``still`` (a strut: its wheels neither commanded nor turning) — for at least ``rest_s``.
Then the estimate follows the gyro with time constant ``min(tau, time at rest)`` (a running mean
at first, an exponential average later), so the first rest period converges at once and a slow
bias walk is followed.
"""

from __future__ import annotations

import math

from .common import VecLike, finite

DEG = math.pi / 180.0


class RestGyroBias:
    """Gyro bias (rad/s, module frame) from the periods at rest; :meth:`update` per IMU sample.

    ``tau`` (s): averaging time constant once settled; ``rest_s`` (s): rest needed before
    averaging; ``gyro_max`` (rad/s): largest corrected rate counted as rest once settled;
    ``gyro_max_first`` (rad/s): the same before (the raw rate is the bias: 1σ 0.5°/s per axis on
    the MPU6050 after power-on calibration, so |b| > 1.5°/s happens to a few % of modules);
    ``accel_tol`` (m/s²): largest deviation of the accelerometer from its 0.5 s mean.
    """

    __slots__ = (
        "_acc",
        "_n",
        "_rest",
        "accel_tol",
        "bias",
        "gyro_max",
        "gyro_max_first",
        "rest_s",
        "samples",
        "tau",
    )

    def __init__(
        self,
        tau: float = 20.0,
        rest_s: float = 1.0,
        gyro_max: float = 1.5 * DEG,
        accel_tol: float = 0.1,
        gyro_max_first: float = 5.0 * DEG,
    ) -> None:
        if not (tau > 0.0 and rest_s >= 0.0 and gyro_max > 0.0 and accel_tol > 0.0):
            raise ValueError("tau, gyro_max and accel_tol must be > 0 and rest_s ≥ 0")
        self.tau, self.rest_s, self.gyro_max, self.accel_tol = tau, rest_s, gyro_max, accel_tol
        self.gyro_max_first = max(gyro_max_first, gyro_max)
        self.bias = (0.0, 0.0, 0.0)
        self._acc: tuple[float, float, float] | None = None
        self._rest = 0.0  # s at rest so far (this period)
        self._n = 0.0  # s averaged in total (caps the running mean's weight)
        #: samples that updated the bias
        self.samples = 0

    @property
    def settled(self) -> bool:
        """Whether at least ``rest_s`` of rest has been averaged."""
        return self._n >= self.rest_s

    def update(
        self, dt: float, gyro: VecLike, accel: VecLike, still: bool = True
    ) -> tuple[float, float, float]:
        """One IMU sample (``dt`` s, gyro rad/s, accel m/s², module frame); returns the bias."""
        gx, gy, gz = (float(c) for c in gyro)
        ax, ay, az = (float(c) for c in accel)
        if not (finite(gx, gy, gz, ax, ay, az, dt) and dt > 0.0):
            return self.bias
        if self._acc is None:
            self._acc = (ax, ay, az)
        k = min(1.0, dt / 0.5)
        mx, my, mz = self._acc
        mx, my, mz = mx + k * (ax - mx), my + k * (ay - my), mz + k * (az - mz)
        self._acc = (mx, my, mz)
        bx, by, bz = self.bias
        rx, ry, rz = gx - bx, gy - by, gz - bz
        steady = (ax - mx) ** 2 + (ay - my) ** 2 + (az - mz) ** 2 <= self.accel_tol**2
        lim = self.gyro_max if self.settled else self.gyro_max_first
        slow = rx * rx + ry * ry + rz * rz <= lim * lim
        if not (still and steady and slow):
            self._rest = 0.0
            return self.bias
        self._rest += dt
        if self._rest < self.rest_s:
            return self.bias
        self._n += dt
        w = dt / min(self.tau, self._n)  # running mean, then exponential forgetting
        self.bias = (bx + w * rx, by + w * ry, bz + w * rz)
        self.samples += 1
        return self.bias
