"""``sim`` backend: devices that read and drive the in-process simulated world.

The swarm launcher hands each agent a :class:`SimPort` (``HalContext.sim``) — the only thing this
backend knows about the world, so it depends on no simulator module.  ``fail_rate`` (config)
injects seeded bus errors (``HalError``) and ``bad_sensor_rate`` NaN sensor rows, to exercise the
agents' error handling exactly as a flaky I2C bus would.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np

from ..ids import Side
from . import F64, HalContext, HalError, ImuSample


class SimPort(Protocol):
    """The simulated world as one module's hardware sees it (ids are the module's own)."""

    def node_magnetometers(self, node_id: int) -> F64:
        """(42, 3) T, sensor frames M_m (sensor model applied: noise, LSB, clipping)."""
        ...

    def node_imu(self, node_id: int) -> tuple[F64, F64]:
        """(accel m/s², gyro rad/s) of the node body."""
        ...

    def strut_imu(self, strut_id: int) -> tuple[F64, F64]: ...

    def strut_encoders(self, strut_id: int) -> F64:
        """(2, 2) cumulative wheel angles, rad, [side, (left, right)]."""
        ...

    def strut_set_wheels(self, strut_id: int, side: Side, left: float, right: float) -> None: ...

    def strut_set_magnet_target(self, strut_id: int, side: Side, height: float) -> None: ...

    def strut_magnet_height(self, strut_id: int, side: Side) -> float: ...


class _Faulty:
    def __init__(self, cfg: Mapping[str, Any], ctx: HalContext) -> None:
        if ctx.sim is None:
            raise HalError("sim backend: no simulated world was handed to this agent")
        self.port: SimPort = ctx.sim
        self.mid = ctx.module_id
        self.fail_rate = float(cfg.get("fail_rate", 0.0))
        self.rng = np.random.default_rng(int(cfg.get("seed", ctx.module_id)))

    def _maybe_fail(self, what: str) -> None:
        if self.fail_rate > 0.0 and self.rng.random() < self.fail_rate:
            raise HalError(f"sim {what}: injected bus error (fail_rate={self.fail_rate})")

    def close(self) -> None:
        return None


class SimMagnetometers(_Faulty):
    def __init__(self, cfg: Mapping[str, Any], ctx: HalContext) -> None:
        super().__init__(cfg, ctx)
        self.n_sensors = 42
        self.bad_sensors = 0
        self.bad_sensor_rate = float(cfg.get("bad_sensor_rate", 0.0))

    def read(self) -> F64:
        self._maybe_fail("magnetometer bus")
        b = np.array(self.port.node_magnetometers(self.mid), dtype=np.float64)
        if self.bad_sensor_rate > 0.0:
            bad = self.rng.random(len(b)) < self.bad_sensor_rate
            b[bad] = np.nan
            self.bad_sensors = int(bad.sum())
        return b


class SimImu(_Faulty):
    def __init__(self, cfg: Mapping[str, Any], ctx: HalContext) -> None:
        super().__init__(cfg, ctx)
        self.is_node = ctx.kind == "node"

    def read(self) -> ImuSample:
        self._maybe_fail("imu")
        a, g = (self.port.node_imu if self.is_node else self.port.strut_imu)(self.mid)
        return ImuSample(np.asarray(a, dtype=np.float64), np.asarray(g, dtype=np.float64))


class SimWheels(_Faulty):
    def set_speeds(self, side: Side, left: float, right: float) -> None:
        self._maybe_fail("motor driver")
        self.port.strut_set_wheels(self.mid, side, left, right)

    def read_encoders(self) -> F64:
        self._maybe_fail("encoders")
        return np.asarray(self.port.strut_encoders(self.mid), dtype=np.float64)


class SimLifter(_Faulty):
    def __init__(self, cfg: Mapping[str, Any], ctx: HalContext) -> None:
        super().__init__(cfg, ctx)
        self.h_min = float(cfg.get("height_min", -0.015))
        self.h_max = float(cfg.get("height_max", 0.010))

    def set_target(self, side: Side, height: float) -> None:
        self._maybe_fail("lifter")
        self.port.strut_set_magnet_target(self.mid, side, min(max(height, self.h_min), self.h_max))

    def read_height(self, side: Side) -> float:
        return float(self.port.strut_magnet_height(self.mid, side))

    def limits(self, side: Side) -> tuple[bool, bool]:
        h = self.read_height(side)
        return h <= self.h_min + 1e-5, h >= self.h_max - 1e-5


KINDS = {"magnetometer": SimMagnetometers, "imu": SimImu, "wheels": SimWheels, "lifter": SimLifter}
