"""Hardware abstraction layer: one ``typing.Protocol`` per device kind, backends behind a table.

Device kinds (SI units at this boundary; conversions live in the backends):

=============== ===================================================================================
``magnetometer`` :class:`MagnetometerArray` — the node's 42 MLX90393, field (T) in sensor frames M_m
``imu``          :class:`Imu` — MPU6050: specific force (m/s²) and angular rate (rad/s), body frame
``wheels``       :class:`WheelMotors` — the strut's two vehicles: wheel speed commands and encoders
``lifter``       :class:`Lifter` — the two magnet lifters: height targets, heights, limit switches
=============== ===================================================================================

Backends are named in the agent's config (``backend = "sim" | "smbus2" | "serial"``) and imported
lazily (python-can style), so ``smbus2``/``pyserial`` are only needed on a real module.  A backend
module exposes ``KINDS: dict[str, factory]`` with ``factory(cfg: Mapping, ctx: HalContext)``
and ``REQUIRES: dict[package, extra]`` for the packages it imports lazily: a missing one is a
``ConfigError`` naming the extra when the device is opened, not an ImportError in a loop.

Errors: a device raises :class:`HalError` for a failed transaction; the agent counts it in its
health, retries on the next cycle and never dies of it.  A magnetometer array returns NaN rows for
individual sensors that failed (``bad_sensors``) rather than failing the whole frame.
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from ..errors import ConfigError
from ..ids import Side

F64 = NDArray[np.float64]


class HalError(OSError):
    """A device or bus transaction failed (I/O error, NACK, bad status, checksum, timeout)."""


@dataclass
class ImuSample:
    """One IMU reading: ``accel`` (3,) m/s² (specific force), ``gyro`` (3,) rad/s, body frame."""

    accel: F64
    gyro: F64


@runtime_checkable
class MagnetometerArray(Protocol):
    n_sensors: int
    bad_sensors: int  # sensors that failed in the last read (NaN rows)

    def read(self) -> F64:
        """Field (n_sensors, 3) in T, each row in its sensor frame M_m; NaN rows for failures."""
        ...

    def close(self) -> None: ...


@runtime_checkable
class Imu(Protocol):
    def read(self) -> ImuSample: ...

    def close(self) -> None: ...


@runtime_checkable
class WheelMotors(Protocol):
    def set_speeds(self, side: Side, left: float, right: float) -> None:
        """Wheel speed commands (rad/s) of the vehicle on ``side`` (paper Eq. 26 output)."""
        ...

    def read_encoders(self) -> F64:
        """Cumulative wheel angles (2, 2) rad, ``[side, (left, right)]``."""
        ...

    def close(self) -> None: ...


@runtime_checkable
class Lifter(Protocol):
    def set_target(self, side: Side, height: float) -> None:
        """Magnet height target (m, Table I range [-15, 10] mm) of the connector on ``side``."""
        ...

    def read_height(self, side: Side) -> float:
        """Current magnet height (m) from the lifter encoder, calibrated at the limit switches."""
        ...

    def limits(self, side: Side) -> tuple[bool, bool]:
        """(lower, upper) limit switches of the lifter on ``side``."""
        ...

    def close(self) -> None: ...


@dataclass
class HalContext:
    """What a backend may need besides its own config: the module and, for ``sim``, the world."""

    module_id: int
    kind: str = "node"  # "node" | "strut"
    sim: Any = None  # the simulated hardware of this module only (freesn_agent.hal.sim.SimPort)
    extra: dict[str, Any] = field(default_factory=dict)


#: backend name -> module that implements it (imported on first use)
BACKENDS: dict[str, str] = {
    "sim": "freesn_agent.hal.sim",
    "smbus2": "freesn_agent.hal.i2c",
    "serial": "freesn_agent.hal.serial_link",
}

DEVICE_KINDS = ("magnetometer", "imu", "wheels", "lifter")


def open_device(kind: str, cfg: Mapping[str, Any], ctx: HalContext, where: str = "hal") -> Any:
    """Open a device of ``kind`` with ``cfg["backend"]``; ConfigError naming ``where`` if bad."""
    if kind not in DEVICE_KINDS:
        raise ConfigError(f"{where}: unknown device kind {kind!r}; have {list(DEVICE_KINDS)}")
    name = cfg.get("backend")
    if name not in BACKENDS:
        raise ConfigError(f"{where}.backend: {name!r} is not one of {sorted(BACKENDS)}")
    try:
        mod = importlib.import_module(BACKENDS[name])
    except ImportError as exc:  # optional hardware extra not installed
        raise ConfigError(
            f"{where}.backend: {name!r} needs a package that is missing ({exc}); "
            "install the 'hw' extra"
        ) from exc
    for pkg, extra in getattr(mod, "REQUIRES", {}).items():  # imported lazily by the backend:
        if importlib.util.find_spec(pkg) is None:  # a missing one would end a loop later
            raise ConfigError(
                f"{where}.backend: {name!r} needs the package {pkg!r}, which is not installed: "
                f"pip install 'freesn[{extra}]'"
            )
    kinds: Mapping[str, Callable[..., Any]] = mod.KINDS
    if kind not in kinds:
        raise ConfigError(f"{where}.backend: {name!r} has no {kind!r} device")
    return kinds[kind](cfg, ctx)
