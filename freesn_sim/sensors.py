"""Sensor models: MLX90393 magnetometers, MPU6050 IMU, wheel encoders.

Every noise and tolerance parameter lives in :class:`SensorParams` (one place, each with its
source); every random draw comes from the ``np.random.Generator`` passed in.  PHYSICS.md
("Sensors") explains each model and what it leaves out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freesn_agent.frames import frames

F64 = NDArray[np.float64]

#: MLX90393 sensitivity (µT/LSB) at HALLCONF 0xC, RES 0, by GAIN_SEL 0…7 (datasheet Table 17;
#: the Adafruit and RIOT drivers carry the same table); each RES step doubles it.
MLX_LSB_XY_UT = (0.751, 0.601, 0.451, 0.376, 0.300, 0.250, 0.200, 0.150)
MLX_LSB_Z_UT = (1.210, 0.968, 0.726, 0.605, 0.484, 0.403, 0.323, 0.242)

DEG = math.pi / 180.0
G0 = 9.80665  # m/s², standard gravity


@dataclass(frozen=True)
class SensorParams:
    """All sensor noise/tolerance parameters (SI units).  *assumed* = not in a datasheet."""

    # ---- MLX90393 (Melexis datasheet rev. 003, 2017) ----
    # white noise per reading, 1σ.  The datasheet gives RMS noise per gain/filter setting of a few
    # LSB at the highest gains; at GAIN_SEL 0 with DIG_FILT 2 / OSR 1 we take ≈ 1 LSB (assumed).
    mlx_noise_xy: float = 1.5e-6  # T
    mlx_noise_z: float = 2.5e-6  # T
    # analogue front-end linear range: "wide dynamic range (5-50 mT)"; beyond it an axis saturates
    mlx_full_scale: float = 0.050  # T
    # per-sensor, per-node (drawn once): offset after the chip's own compensation (assumed, a few
    # µT: Hall offset residue and board magnetisation), sensitivity error 1σ (datasheet
    # sensitivity tolerance ±2-3 % typ.), axis misalignment 1σ (board placement and die
    # orthogonality, assumed 0.5°)
    mlx_offset: float = 5e-6  # T, 1σ per axis
    mlx_gain_sigma: float = 0.01  # relative, 1σ per axis
    mlx_misalign: float = 0.5 * DEG  # rad, 1σ per small-angle component
    # ---- MPU6050 (InvenSense PS-MPU-6000A-00 rev. 3.4) ----
    gyro_noise_density: float = 0.005 * DEG  # rad/s/√Hz (datasheet "total RMS noise" section)
    gyro_bias: float = 0.5 * DEG  # rad/s 1σ: residue after power-on calibration (datasheet ZRO
    #                              tolerance ±20 °/s is before calibration) — assumed
    gyro_bias_rw: float = 0.002 * DEG  # rad/s/√s bias random walk (assumed, MEMS-class)
    gyro_range: float = 250.0 * DEG  # rad/s, FS_SEL 0 (131 LSB/(°/s))
    accel_noise_density: float = 400e-6 * G0  # m/s²/√Hz (datasheet 400 µg/√Hz)
    accel_bias: float = 0.02 * G0  # m/s² 1σ (datasheet zero-g ±50 mg X/Y, ±80 mg Z → ~1/3)
    accel_bias_rw: float = 1e-4  # m/s²/√s (assumed)
    accel_range: float = 2.0 * G0  # m/s², AFS_SEL 0 (16384 LSB/g)
    imu_bandwidth: float = 44.0  # Hz, DLPF_CFG 3: the noise bandwidth
    # ---- wheel encoders (N20 gear motor, magnetic quadrature encoder) ----
    # 7 pulses/rev on the motor shaft × 4 edges × 298:1 gear (assumed: an N20 variant that gives
    # ≈ 20 RPM no-load at the wheel at 12 V, Table I, is 1:1000; 1:298 is a common catalogue
    # ratio -- replace with the measured counts per wheel revolution)
    encoder_cpr: int = 7 * 4 * 298


DEFAULT_PARAMS = SensorParams()


def mlx_lsb(gain_sel: int, res: int) -> tuple[float, float]:
    """(XY, Z) sensitivity in T/LSB for GAIN_SEL 0…7 and RES 0…3 (HALLCONF 0xC)."""
    if not 0 <= gain_sel <= 7:
        raise ValueError(f"gain_sel must be 0..7, got {gain_sel}")
    if not 0 <= res <= 3:
        raise ValueError(f"res must be 0..3, got {res}")
    f = 2.0**res * 1e-6
    return MLX_LSB_XY_UT[gain_sel] * f, MLX_LSB_Z_UT[gain_sel] * f


def mlx_code_range(res: int) -> tuple[int, int]:
    """Range of the signed reading (LSB) the 16-bit register can hold at ``res``.

    RES 0/1: two's complement, −32768…32767.  RES 2: unsigned with 0x8000 = zero field,
    −32768…32767 after removing the offset.  RES 3: unsigned with 0x4000 = zero, the top bit
    unused: −16384…16383.
    """
    if res in (0, 1, 2):
        return -32768, 32767
    if res == 3:
        return -16384, 16383
    raise ValueError(f"res must be 0..3, got {res}")


def _small_rotations(rng: np.random.Generator, n: int, sigma: float) -> F64:
    """``(n, 3, 3)`` rotation-ish matrices I + [ω]× (+ non-orthogonality) with ω ~ N(0, σ²)."""
    w = rng.normal(0.0, sigma, (n, 3))
    k = np.zeros((n, 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    k[:, 1, 0], k[:, 2, 0], k[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    out: F64 = np.eye(3) + k
    return out


class Mlx90393ArrayModel:
    """One node's 42 MLX90393 sensors, with errors drawn once from ``rng``.

    The chip model for one axis: ``code = clip(round(g·(M·b)_axis + offset + noise) / lsb)``,
    where the analogue front end saturates at ``±mlx_full_scale`` and the code at the register
    range (:func:`mlx_code_range`); a saturated axis reads its limit.  Readings are returned in
    tesla (code × LSB), as the HAL converts them.

    Faults: ``dead`` (I2C error: the read returns no value -> NaN and masked) and ``stuck``
    (the chip returns the same code every time, the HAL cannot tell) — set them with
    :meth:`set_faults` or draw them with ``n_dead``/``n_stuck``.
    """

    N = 42

    def __init__(
        self,
        rng: np.random.Generator,
        params: SensorParams = DEFAULT_PARAMS,
        gain_sel: int = 0,
        res: int = 1,
        n_dead: int = 0,
        n_stuck: int = 0,
    ) -> None:
        self.rng = rng
        self.params = params
        self.gain_sel, self.res = gain_sel, res
        lxy, lz = mlx_lsb(gain_sel, res)
        self.lsb = np.array([lxy, lxy, lz])
        self.code_min, self.code_max = mlx_code_range(res)
        p = params
        self.offset = rng.normal(0.0, p.mlx_offset, (self.N, 3))
        self.gain = 1.0 + rng.normal(0.0, p.mlx_gain_sigma, (self.N, 3))
        self.misalign = _small_rotations(rng, self.N, p.mlx_misalign)
        # M_m = diag(gain) @ misalign: node-frame field -> ideal sensor frame -> chip axes
        self.M = self.gain[:, :, None] * self.misalign
        self.noise_sigma = np.array([p.mlx_noise_xy, p.mlx_noise_xy, p.mlx_noise_z])
        self.dead = np.zeros(self.N, dtype=bool)
        self.stuck = np.zeros(self.N, dtype=bool)
        self.stuck_code = np.zeros((self.N, 3))
        if n_dead or n_stuck:
            if n_dead + n_stuck > self.N:
                raise ValueError("n_dead + n_stuck exceeds the 42 sensors")
            idx = rng.permutation(self.N)
            self.dead[idx[:n_dead]] = True
            st = idx[n_dead : n_dead + n_stuck]
            self.stuck[st] = True
            self.stuck_code[st] = rng.integers(self.code_min, self.code_max + 1, (len(st), 3))

    @property
    def range_t(self) -> F64:
        """Per-axis measurable range ``(3,)`` in tesla (analogue and register limits)."""
        out: F64 = np.minimum(self.params.mlx_full_scale, self.code_max * self.lsb)
        return out

    def set_faults(self, dead: ArrayLike, stuck: ArrayLike, stuck_code: ArrayLike) -> None:
        """Set faults: ``dead (42,)`` and ``stuck (42,)`` bool, ``stuck_code (42, 3)`` LSB."""
        self.dead = np.asarray(dead, dtype=bool).copy()
        self.stuck = np.asarray(stuck, dtype=bool).copy()
        self.stuck_code = np.asarray(stuck_code, dtype=np.float64).copy()

    def codes(self, b_node: F64) -> F64:
        """Integer codes ``(..., 42, 3)`` (as float) for node-frame fields ``(..., 42, 3)`` T."""
        b_s = frames().node_to_sensor(np.asarray(b_node, dtype=np.float64))
        v = np.einsum("mij,...mj->...mi", self.M, b_s) + self.offset
        fs = self.params.mlx_full_scale
        v = np.clip(v, -fs, fs)  # analogue saturation
        v = v + self.rng.standard_normal(v.shape) * self.noise_sigma
        c = np.clip(np.rint(v / self.lsb), self.code_min, self.code_max)
        return np.where(self.stuck[:, None], self.stuck_code, c)

    def read(self, b_node: F64) -> tuple[F64, NDArray[np.bool_]]:
        """Readings ``(..., 42, 3)`` T in the SENSOR frames and the dead mask ``(42,)``.

        ``b_node (..., 42, 3)`` is the true field at the sensors in the node frame.  Dead sensors
        read NaN.
        """
        out = self.codes(b_node) * self.lsb
        out[..., self.dead, :] = np.nan
        return out, self.dead.copy()


def _lsb_code(x: float, lsb: float) -> float:
    """``x`` quantised to a signed 16-bit register of step ``lsb``: clip(rint(x / lsb)) · lsb
    (``round`` is half-to-even, as ``numpy.rint``)."""
    return min(max(float(round(x / lsb)), -32768.0), 32767.0) * lsb


class Mpu6050Model:
    """MPU6050 gyro + accelerometer with noise, bias, bias random walk, range and 16-bit LSB.

    ``read(omega_body (3,) rad/s, specific_force_body (3,) m/s², dt s) -> (gyro, accel)``; the
    bias walks by ``σ_rw·√dt`` per call; white noise has σ = density·√(min(bandwidth, 1/(2dt))).
    ``block`` > 1 draws the standard normals ``block`` reads at a time (12 per read): a
    Generator's stream does not depend on how it is chunked, so the readings are the same —
    only for an ``rng`` the model owns alone (the swarm's chips), since it runs ahead.
    """

    def __init__(
        self, rng: np.random.Generator, params: SensorParams = DEFAULT_PARAMS, block: int = 1
    ) -> None:
        self.rng = rng
        self.params = params
        self.block = max(1, int(block))
        self.gyro_bias = rng.normal(0.0, params.gyro_bias, 3)
        self.accel_bias = rng.normal(0.0, params.accel_bias, 3)
        self.gyro_lsb = params.gyro_range / 32768.0
        self.accel_lsb = params.accel_range / 32768.0
        self._z: list[float] = []  # drawn, not yet used standard normals
        self._zi = 0

    def read(
        self, omega_body: ArrayLike, specific_force_body: ArrayLike, dt: float
    ) -> tuple[F64, F64]:
        if dt <= 0.0:
            raise ValueError("dt must be positive")
        p = self.params
        sq = math.sqrt(dt)
        bw = math.sqrt(min(p.imu_bandwidth, 0.5 / dt))
        # one draw of 12 standard normals: the same numbers, in the same order, as four
        # ``normal(0, σ, 3)`` calls (gyro walk, accel walk, gyro noise, accel noise); scalar
        # arithmetic below (same IEEE operations as the array form, ≈3× faster on 3-vectors)
        i = self._zi
        if i + 12 > len(self._z):
            self._z, i = self.rng.standard_normal(12 * self.block).tolist(), 0
        z = self._z[i : i + 12]
        self._zi = i + 12
        s_gw, s_aw = p.gyro_bias_rw * sq, p.accel_bias_rw * sq
        s_gn, s_an = p.gyro_noise_density * bw, p.accel_noise_density * bw
        gb = [b + s_gw * e for b, e in zip(self.gyro_bias.tolist(), z[0:3], strict=True)]
        ab = [b + s_aw * e for b, e in zip(self.accel_bias.tolist(), z[3:6], strict=True)]
        self.gyro_bias = np.array(gb)
        self.accel_bias = np.array(ab)
        om = np.asarray(omega_body, dtype=np.float64).tolist()
        sf = np.asarray(specific_force_body, dtype=np.float64).tolist()
        lg, la = self.gyro_lsb, self.accel_lsb
        g = [_lsb_code(w + b + s_gn * e, lg) for w, b, e in zip(om, gb, z[6:9], strict=True)]
        a = [_lsb_code(f + b + s_an * e, la) for f, b, e in zip(sf, ab, z[9:12], strict=True)]
        return np.array(g), np.array(a)


class WheelEncoder:
    """Quadrature wheel encoder: cumulative counts of the wheel's *rolling* angle.

    It sees the angle the wheel turned (commanded rolling), never the slip the world computes
    between the wheel and the shell.  A random initial phase (from ``rng``) places the first
    count edge anywhere within one count.
    """

    def __init__(
        self, rng: np.random.Generator | None = None, params: SensorParams = DEFAULT_PARAMS
    ) -> None:
        self.cpr = int(params.encoder_cpr)
        if self.cpr <= 0:
            raise ValueError("encoder_cpr must be positive")
        self.phase = float(rng.uniform(0.0, 1.0)) if rng is not None else 0.0
        self.counts = 0

    def update(self, wheel_angle_rad: float) -> int:
        """Cumulative counts for the wheel's cumulative rolling angle (rad)."""
        self.counts = math.floor(wheel_angle_rad / (2.0 * math.pi) * self.cpr + self.phase)
        return self.counts

    @property
    def rad_per_count(self) -> float:
        return 2.0 * math.pi / self.cpr
