"""``smbus2`` backend: MLX90393 magnetometer arrays and the MPU6050 IMU on Linux I2C buses.

MLX90393 (Melexis datasheet rev. 008; command set as in the Adafruit and RIOT drivers, ANCHORS.md):
commands SB 0x10, SW 0x20, SM 0x30, RM 0x40, RR 0x50, WR 0x60, EX 0x80, HR 0xD0, HS 0xE0,
RT 0xF0, NOP 0x00; the low nibble is the ``zyxt`` channel mask; every command answers a status
byte ``BURST|WOC|SM|ERROR|SED|RS|D1|D0``.  ``WR`` sends ``[0x60, hi, lo, reg << 2]``.  Register 0:
HALLCONF [3:0], GAIN_SEL [6:4]; register 2: OSR [1:0], DIG_FILT [4:2], RES_X [6:5], RES_Y [8:7],
RES_Z [10:9].  Sensitivity at HALLCONF 0xC (µT/LSB, RES 0) below; each RES step doubles it; RES 2
and 3 are unsigned with offsets 0x8000 / 0x4000.  Conversion time (zyxt):
``3·(67 + 64·2^OSR·(2 + 2^DIG_FILT)) + 259 + 230`` µs, which reproduces the datasheet table
(1.27 ms at DF0/OSR0, 1.84 ms at DF0/OSR1 … 200.37 ms at DF7/OSR3).  OSR0 with DIG_FILT 0/1
and OSR1 with DIG_FILT 0 are forbidden combinations.

A bus holds ≤ 16 MLX90393 (A0/A1 × 4 factory variants), so the 42 sensors are spread over several
buses (or muxes); the config lists, per bus, the addresses in sensor order::

    [magnetometer]
    backend = "smbus2"
    gain_sel = 0        # 0..7
    res = 1             # 0..3  (gain 0, res 1: 1.502/2.420 µT/LSB, ±49 mT XY)
    dig_filt = 2
    osr = 0
    buses = [ { bus = 1, addresses = [0x0C, 0x0D, ...] }, { bus = 3, addresses = [...] }, ... ]

All sensors are started together (SM), then read after one conversion time (RM), so a 42-sensor
frame costs one conversion plus 84 short transactions.  A sensor that NACKs or reports ERROR gives
a NaN row and is re-initialised on the next frame; a whole bus failing raises :class:`HalError`.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..errors import ConfigError
from . import F64, HalContext, HalError, ImuSample

#: packages imported lazily (checked when a device is opened) -> the extra that installs them
REQUIRES = {"smbus2": "hw"}

CMD_SB, CMD_SW, CMD_SM, CMD_RM, CMD_RR, CMD_WR = 0x10, 0x20, 0x30, 0x40, 0x50, 0x60
CMD_EX, CMD_HR, CMD_HS, CMD_RT, CMD_NOP = 0x80, 0xD0, 0xE0, 0xF0, 0x00
ZYXT = 0x0F
STATUS_ERROR = 0x10
HALLCONF = 0xC
#: µT/LSB at HALLCONF 0xC, RES 0, by GAIN_SEL 0..7: (XY, Z)
SENSITIVITY_UT = [
    (0.751, 1.210),
    (0.601, 0.968),
    (0.451, 0.726),
    (0.376, 0.605),
    (0.300, 0.484),
    (0.250, 0.403),
    (0.200, 0.323),
    (0.150, 0.242),
]
RES_OFFSET = {0: 0, 1: 0, 2: 0x8000, 3: 0x4000}


def conversion_time(dig_filt: int, osr: int) -> float:
    """Seconds for one zyxt single measurement (datasheet T_CONVM formula)."""
    us = 3 * (67 + 64 * (2**osr) * (2 + 2**dig_filt)) + 259 + 230
    return float(us) * 1e-6


def _int(cfg: Mapping[str, Any], key: str, lo: int, hi: int, default: int, where: str) -> int:
    v = cfg.get(key, default)
    if not isinstance(v, int) or not lo <= v <= hi:
        raise ConfigError(f"{where}.{key}: must be an integer in {lo}..{hi}, got {v!r}")
    return v


def _open_bus(n: int) -> Any:
    import smbus2

    try:
        return smbus2.SMBus(n)
    except OSError as exc:
        raise HalError(f"cannot open /dev/i2c-{n}: {exc}") from exc


class Mlx90393Array:
    """The node's magnetometer array: 42 MLX90393 over several I2C buses."""

    def __init__(self, cfg: Mapping[str, Any], ctx: HalContext, bus_factory: Any = None) -> None:
        where = "magnetometer"
        self.gain_sel = _int(cfg, "gain_sel", 0, 7, 0, where)
        self.res = _int(cfg, "res", 0, 3, 1, where)
        self.dig_filt = _int(cfg, "dig_filt", 0, 7, 2, where)
        self.osr = _int(cfg, "osr", 0, 3, 0, where)
        if (self.osr == 0 and self.dig_filt < 2) or (self.osr == 1 and self.dig_filt == 0):
            raise ConfigError(f"{where}: OSR {self.osr} with DIG_FILT {self.dig_filt} is forbidden")
        buses = cfg.get("buses")
        if not isinstance(buses, list) or not buses:
            raise ConfigError(f"{where}.buses: a list of {{bus, addresses}} tables is required")
        self.sensors: list[tuple[int, int]] = []
        for i, b in enumerate(buses):
            if not isinstance(b, Mapping) or not isinstance(b.get("bus"), int):
                raise ConfigError(f"{where}.buses[{i}].bus: an integer bus number is required")
            addrs = b.get("addresses")
            if not isinstance(addrs, list) or not all(
                isinstance(a, int) and 0x0C <= a <= 0x1B for a in addrs
            ):
                raise ConfigError(f"{where}.buses[{i}].addresses: MLX90393 addresses 0x0C..0x1B")
            if len(set(addrs)) != len(addrs):
                raise ConfigError(f"{where}.buses[{i}].addresses: duplicate address")
            self.sensors += [(b["bus"], a) for a in addrs]
        self.n_sensors = len(self.sensors)
        expect = int(cfg.get("n_sensors", 42))
        if self.n_sensors != expect:
            raise ConfigError(f"{where}.buses: {self.n_sensors} sensors listed, {expect} expected")
        xy, z = SENSITIVITY_UT[self.gain_sel]
        scale = 2.0**self.res * 1e-6  # µT -> T
        self.lsb = np.array([xy * scale, xy * scale, z * scale])
        self.t_conv = conversion_time(self.dig_filt, self.osr)
        self.bad_sensors = 0
        self._factory = bus_factory or _open_bus
        self._bus: dict[int, Any] = {}  # opened lazily: a missing bus is a retried HalError
        self._bus_ids = sorted({s[0] for s in self.sensors})
        self._needs_init = [True] * self.n_sensors
        self.errors = 0
        self._sleep = time.sleep

    # --- raw transactions ---------------------------------------------------------------------
    def _xfer(self, bus: int, addr: int, out: list[int], n_in: int) -> list[int]:
        from smbus2 import i2c_msg

        w = i2c_msg.write(addr, out)
        r = i2c_msg.read(addr, n_in)
        self._bus[bus].i2c_rdwr(w, r)
        data: list[int] = [int(x) for x in r]  # type: ignore[attr-defined]
        if not data or data[0] & STATUS_ERROR:
            raise HalError(f"MLX90393 {bus}:{addr:#04x} status {data[:1]} after {out[0]:#04x}")
        return data

    def _init_sensor(self, bus: int, addr: int) -> None:
        from smbus2 import i2c_msg

        self._bus[bus].i2c_rdwr(i2c_msg.write(addr, [CMD_EX]), i2c_msg.read(addr, 1))
        reg0 = (self.gain_sel << 4) | HALLCONF
        reg2 = (self.res << 9) | (self.res << 7) | (self.res << 5) | (self.dig_filt << 2) | self.osr
        for reg, val in ((0, reg0), (2, reg2)):
            self._xfer(bus, addr, [CMD_WR, (val >> 8) & 0xFF, val & 0xFF, reg << 2], 1)

    def _open(self) -> None:
        for n in self._bus_ids:
            if n not in self._bus:
                self._bus[n] = self._factory(n)

    def read(self) -> F64:
        self._open()
        out = np.full((self.n_sensors, 3), np.nan)
        started = [False] * self.n_sensors
        bus_ok: dict[int, bool] = dict.fromkeys(self._bus, False)
        for i, (bus, addr) in enumerate(self.sensors):
            try:
                if self._needs_init[i]:
                    self._init_sensor(bus, addr)
                    self._needs_init[i] = False
                self._xfer(bus, addr, [CMD_SM | ZYXT], 1)
                started[i] = True
                bus_ok[bus] = True
            except OSError:
                self._needs_init[i] = True
                self.errors += 1
        if not any(bus_ok.values()):
            raise HalError("MLX90393 array: no sensor answered on any bus")
        self._sleep(self.t_conv * 1.1)
        for i, (bus, addr) in enumerate(self.sensors):
            if not started[i]:
                continue
            try:
                d = self._xfer(bus, addr, [CMD_RM | ZYXT], 9)
            except OSError:
                self._needs_init[i] = True
                self.errors += 1
                continue
            raw = [(d[k] << 8) | d[k + 1] for k in (3, 5, 7)]  # skip status, T
            off = RES_OFFSET[self.res]
            vals = [r - off if off else (r - 0x10000 if r & 0x8000 else r) for r in raw]
            out[i] = np.asarray(vals, dtype=np.float64) * self.lsb
        self.bad_sensors = int(np.isnan(out[:, 0]).sum())
        return out

    def close(self) -> None:
        for b in self._bus.values():
            b.close()


MPU_ADDR = 0x68
MPU_PWR_MGMT_1, MPU_CONFIG, MPU_GYRO_CONFIG, MPU_ACCEL_CONFIG = 0x6B, 0x1A, 0x1B, 0x1C
MPU_ACCEL_XOUT_H, MPU_WHO_AM_I = 0x3B, 0x75
G0 = 9.80665


class Mpu6050:
    """MPU6050 over I2C (register map rev. 4.2): ±2^(afs+1) g, ±250·2^fs °/s, DLPF ``dlpf``."""

    def __init__(self, cfg: Mapping[str, Any], ctx: HalContext, bus_factory: Any = None) -> None:
        where = "imu"
        self.bus_n = _int(cfg, "bus", 0, 255, 1, where)
        self.addr = _int(cfg, "address", 0x68, 0x69, MPU_ADDR, where)
        self.afs = _int(cfg, "accel_range", 0, 3, 1, where)
        self.fs = _int(cfg, "gyro_range", 0, 3, 1, where)
        self.dlpf = _int(cfg, "dlpf", 0, 6, 3, where)
        self.acc_lsb = G0 / (16384.0 / 2**self.afs)  # m/s² per LSB
        self.gyro_lsb = np.deg2rad(1.0 / (131.0 / 2**self.fs))  # rad/s per LSB
        self._factory = bus_factory or _open_bus
        self._bus: Any = None  # opened lazily (retried on the next read when it fails)
        self._ready = False

    def _setup(self) -> None:
        if self._bus is None:
            self._bus = self._factory(self.bus_n)
        who = self._bus.read_byte_data(self.addr, MPU_WHO_AM_I)
        if who & 0x7E != 0x68:
            raise HalError(f"MPU6050 {self.bus_n}:{self.addr:#04x}: WHO_AM_I {who:#04x}")
        self._bus.write_byte_data(self.addr, MPU_PWR_MGMT_1, 0x01)  # wake, PLL on gyro X
        self._bus.write_byte_data(self.addr, MPU_CONFIG, self.dlpf)
        self._bus.write_byte_data(self.addr, MPU_GYRO_CONFIG, self.fs << 3)
        self._bus.write_byte_data(self.addr, MPU_ACCEL_CONFIG, self.afs << 3)
        self._ready = True

    def read(self) -> ImuSample:
        try:
            if not self._ready:
                self._setup()
            d = self._bus.read_i2c_block_data(self.addr, MPU_ACCEL_XOUT_H, 14)
        except OSError as exc:
            self._ready = False
            raise HalError(f"MPU6050 {self.bus_n}:{self.addr:#04x}: {exc}") from exc
        v = [((d[k] << 8) | d[k + 1]) for k in range(0, 14, 2)]
        v = [x - 0x10000 if x & 0x8000 else x for x in v]
        acc = np.array(v[0:3], dtype=np.float64) * self.acc_lsb
        gyro = np.array(v[4:7], dtype=np.float64) * self.gyro_lsb
        return ImuSample(acc, gyro)

    def close(self) -> None:
        if self._bus is not None:
            self._bus.close()


KINDS = {"magnetometer": Mlx90393Array, "imu": Mpu6050}
