"""Gyro bias estimated whenever the module is at rest (:class:`RestGyroBias`); accelerometer bias
from gravity's known norm (:class:`AccelNormBias`).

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


class AccelNormBias:
    """Online accelerometer bias (m/s², module frame) from gravity's known norm.

    Whenever the module moves slowly its accelerometer reads ``a = R g_up + b + noise`` with
    ``‖R g_up‖ = g``: the bias is what makes ``‖a − b‖ = g`` hold in every orientation (the sphere
    fit of magnetometer hard-iron calibration, with the radius known).  Components of ``b`` along
    the directions gravity visits are observable, so a strut driving over its node (the vertical
    in S moves) or a tilting node learns its bias; a module that never turns learns only the
    component along its vertical, which does not move its tilt.  A three-state extended Kalman
    filter with a random-walk bias: measurement ``h(b) = ‖a − b‖ = g``, Jacobian ``−(a−b)ᵀ/‖a−b‖``,
    variance ``sigma²``; one scalar update per accepted sample (≈60 flops).

    ``sigma`` (m/s²): 1σ of the norm per sample (noise and the slow vehicles' accelerations);
    ``walk`` (m/s²/√s): bias random walk; ``b0_sigma`` (m/s²): prior 1σ per axis (the drift
    after the six-position calibration); ``gate`` (m/s²): samples with ``|‖a−b‖ − g|`` above it
    are moving (not used); ``gyro_max`` (rad/s): faster rotation is not used either.
    """

    __slots__ = ("_p", "bias", "g", "gate", "gyro_max", "samples", "sigma", "walk")

    def __init__(
        self,
        sigma: float = 0.03,
        walk: float = 1e-4,
        b0_sigma: float = 0.05,
        gate: float = 0.15,
        gyro_max: float = 0.5,
        g: float = 9.80665,
    ) -> None:
        if not (sigma > 0.0 and walk >= 0.0 and b0_sigma > 0.0 and gate > 0.0 and g > 0.0):
            raise ValueError("sigma, b0_sigma, gate and g must be > 0 and walk ≥ 0")
        self.sigma, self.walk, self.gate, self.gyro_max, self.g = sigma, walk, gate, gyro_max, g
        v = b0_sigma * b0_sigma
        # P (3×3, symmetric) row-major as a flat list
        self._p = [v, 0.0, 0.0, 0.0, v, 0.0, 0.0, 0.0, v]
        self.bias = (0.0, 0.0, 0.0)
        #: samples that updated the bias
        self.samples = 0

    @property
    def sigma_bias(self) -> tuple[float, float, float]:
        """1σ (m/s²) of each bias component now (square roots of P's diagonal)."""
        p = self._p
        return math.sqrt(p[0]), math.sqrt(p[4]), math.sqrt(p[8])

    def update(self, dt: float, gyro: VecLike, accel: VecLike) -> tuple[float, float, float]:
        """One IMU sample (``dt`` s, gyro rad/s, accel m/s², module frame); returns the bias."""
        gx, gy, gz = (float(c) for c in gyro)
        ax, ay, az = (float(c) for c in accel)
        if not (finite(gx, gy, gz, ax, ay, az, dt) and dt > 0.0):
            return self.bias
        p = self._p
        q = self.walk * self.walk * dt  # random walk: P += Q
        p[0] += q
        p[4] += q
        p[8] += q
        if gx * gx + gy * gy + gz * gz > self.gyro_max * self.gyro_max:
            return self.bias
        bx, by, bz = self.bias
        vx, vy, vz = ax - bx, ay - by, az - bz
        r = math.sqrt(vx * vx + vy * vy + vz * vz)
        nu = self.g - r  # innovation of h(b) = ‖a − b‖
        if not r > 0.0 or abs(nu) > self.gate:
            return self.bias
        hx, hy, hz = -vx / r, -vy / r, -vz / r  # H = ∂‖a − b‖/∂b
        px = p[0] * hx + p[1] * hy + p[2] * hz  # P Hᵀ
        py = p[3] * hx + p[4] * hy + p[5] * hz
        pz = p[6] * hx + p[7] * hy + p[8] * hz
        s = hx * px + hy * py + hz * pz + self.sigma * self.sigma
        kx, ky, kz = px / s, py / s, pz / s
        self.bias = (bx + kx * nu, by + ky * nu, bz + kz * nu)
        # P ← P − K (H P) = P − K (P Hᵀ)ᵀ  (P symmetric)
        p[0] -= kx * px
        p[1] -= kx * py
        p[2] -= kx * pz
        p[3] -= ky * px
        p[4] -= ky * py
        p[5] -= ky * pz
        p[6] -= kz * px
        p[7] -= kz * py
        p[8] -= kz * pz
        self.samples += 1
        return self.bias
