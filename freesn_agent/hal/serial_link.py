"""``serial`` backend: a module's ESP32 over a UART (pyserial).

On a strut (this module) the ESP32 runs the wheel PID loops, the lifters and the MPU6050 and the
agent talks to it with a small line protocol, below.  On a node the ESP32 reads the 42 MLX90393
and the MPU6050 and streams binary frames (:mod:`freesn_agent.hal.esp32_node`); ``KINDS`` picks
the node's devices when the agent is a node.  Both protocols, with their byte budgets, are
specified in ``docs/ESP32_LINK.md``.

Strut line protocol.  Every line is ASCII, ``$`` + body + ``*`` + two hex digits (XOR of the body
bytes, as NMEA 0183) + ``\\n``; fields are separated by single spaces; numbers in SI units.

Host → ESP32
    ``W <side> <left> <right>``   wheel speed targets of vehicle ``side`` (0 lower, 1 upper), rad/s
    ``L <side> <height>``         lifter target, m
    ``Q``                         request one ``S`` and one ``I`` line
ESP32 → host
    ``S <t_us> <l0> <r0> <l1> <r1> <h0> <h1> <limits>``  cumulative wheel angles (rad), magnet
                                  heights (m), limit-switch bits (bit 2·side lower, 2·side+1 upper)
    ``I <t_us> <ax> <ay> <az> <gx> <gy> <gz>``           m/s², rad/s
    ``E <code> <text>``           an error on the ESP32 (reported in health)

Example: ``$W 0 1.500 -1.500*6A\\n``.  A line with a bad checksum or shape is dropped and counted;
no answer to ``Q`` within ``timeout`` s raises :class:`HalError` (retried next cycle).  A read or
write that fails closes the port; the next call reopens it (a USB-CDC ESP32 that reset comes back
behind the same udev symlink), counted in ``reopens``.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np

from ..errors import ConfigError
from ..ids import Side
from . import F64, HalContext, HalError, ImuSample

#: packages imported lazily (checked when a device is opened) -> the extra that installs them
REQUIRES = {"serial": "hw"}


def checksum(body: str) -> str:
    c = 0
    for ch in body.encode("ascii"):
        c ^= ch
    return f"{c:02X}"


def frame(body: str) -> bytes:
    """One protocol line for ``body``: ``$body*CS\\n``."""
    return f"${body}*{checksum(body)}\n".encode("ascii")


def parse_line(line: bytes) -> list[str] | None:
    """Fields of a received line, or ``None`` if it is malformed or its checksum is wrong."""
    try:
        s = line.decode("ascii").strip()
    except UnicodeDecodeError:
        return None
    if not s.startswith("$") or len(s) < 4 or s[-3] != "*":
        return None
    body, cs = s[1:-3], s[-2:]
    if checksum(body) != cs.upper():
        return None
    return body.split(" ")


class Esp32Link:
    """Shared UART link; one instance serves the strut's ``imu``, ``wheels`` and ``lifter``."""

    _links: ClassVar[dict[str, Esp32Link]] = {}
    _lock = threading.Lock()

    def __init__(self, port: Any, timeout: float) -> None:
        self.port = port
        self.device = ""
        self.baudrate = 0
        self.timeout = timeout
        self.bad_lines = 0
        self.remote_errors: list[str] = []
        self.state: list[float] | None = None
        self.imu: list[float] | None = None
        self.reopens = 0
        self._injected = port is not None  # a test's port is never closed and reopened

    @classmethod
    def get(cls, cfg: Mapping[str, Any], where: str) -> Esp32Link:
        dev = cfg.get("port")
        if not isinstance(dev, str):
            raise ConfigError(f"{where}.port: a serial device path (e.g. /dev/ttyUSB0) is required")
        baud = cfg.get("baudrate", 921600)
        if not isinstance(baud, int) or baud <= 0:
            raise ConfigError(f"{where}.baudrate: a positive integer is required")
        with cls._lock:
            if dev not in cls._links:
                link = Esp32Link(cfg.get("_port"), float(cfg.get("timeout", 0.2)))
                link.device, link.baudrate = dev, baud
                cls._links[dev] = link
            return cls._links[dev]

    def _ensure_open(self) -> Any:
        """The port, opened on first use; a failure is a HalError retried on the next call."""
        if self.port is None:
            import serial

            try:
                self.port = serial.Serial(
                    self.device, baudrate=self.baudrate, timeout=0.05, exclusive=True
                )
            except (OSError, serial.SerialException) as exc:
                raise HalError(f"cannot open {self.device}: {exc}") from exc
        return self.port

    def _drop_port(self) -> None:
        """Close a port that failed; the next call reopens it."""
        if self._injected or self.port is None:
            return
        with contextlib.suppress(OSError):
            self.port.close()
        self.port = None
        self.reopens += 1

    def send(self, body: str) -> None:
        port = self._ensure_open()
        try:
            port.write(frame(body))
        except OSError as exc:
            self._drop_port()
            raise HalError(f"ESP32 link write: {exc}") from exc

    def poll(self) -> None:
        """Send ``Q`` and read lines until both ``S`` and ``I`` arrived (or timeout → HalError)."""
        self.send("Q")
        port = self._ensure_open()
        got_s = got_i = False
        for _ in range(64):
            try:
                line = port.readline()
            except OSError as exc:
                self._drop_port()
                raise HalError(f"ESP32 link read: {exc}") from exc
            if not line:
                break
            f = parse_line(line)
            if f is None:
                self.bad_lines += 1
                continue
            try:
                if f[0] == "S" and len(f) == 9:
                    self.state = [float(x) for x in f[1:]]
                    got_s = True
                elif f[0] == "I" and len(f) == 8:
                    self.imu = [float(x) for x in f[1:]]
                    got_i = True
                elif f[0] == "E":
                    self.remote_errors = [*self.remote_errors[-9:], " ".join(f[1:])]
                else:
                    self.bad_lines += 1
            except ValueError:
                self.bad_lines += 1
            if got_s and got_i:
                return
        raise HalError("ESP32 link: no state/IMU answer to Q")


class _Dev:
    def __init__(self, cfg: Mapping[str, Any], ctx: HalContext, where: str) -> None:
        self.link = Esp32Link.get(cfg, where)

    def close(self) -> None:
        return None


class SerialImu(_Dev):
    def __init__(self, cfg: Mapping[str, Any], ctx: HalContext) -> None:
        super().__init__(cfg, ctx, "imu")

    def read(self) -> ImuSample:
        self.link.poll()
        assert self.link.imu is not None
        v = self.link.imu
        return ImuSample(np.array(v[1:4]), np.array(v[4:7]))


class SerialWheels(_Dev):
    def __init__(self, cfg: Mapping[str, Any], ctx: HalContext) -> None:
        super().__init__(cfg, ctx, "wheels")

    def set_speeds(self, side: Side, left: float, right: float) -> None:
        self.link.send(f"W {int(side)} {left:.4f} {right:.4f}")

    def read_encoders(self) -> F64:
        self.link.poll()
        assert self.link.state is not None
        return np.array(self.link.state[1:5]).reshape(2, 2)


class SerialLifter(_Dev):
    def __init__(self, cfg: Mapping[str, Any], ctx: HalContext) -> None:
        super().__init__(cfg, ctx, "lifter")

    def set_target(self, side: Side, height: float) -> None:
        self.link.send(f"L {int(side)} {height:.6f}")

    def read_height(self, side: Side) -> float:
        if self.link.state is None:
            self.link.poll()
        assert self.link.state is not None
        return float(self.link.state[5 + int(side)])

    def limits(self, side: Side) -> tuple[bool, bool]:
        if self.link.state is None:
            self.link.poll()
        assert self.link.state is not None
        bits = int(self.link.state[7])
        return bool(bits >> (2 * side) & 1), bool(bits >> (2 * side + 1) & 1)


def _imu(cfg: Mapping[str, Any], ctx: HalContext) -> Any:
    """A strut's IMU on the line protocol; a node's on its ESP32 frame link."""
    if ctx.kind == "node":
        from .esp32_node import Esp32Imu

        return Esp32Imu(cfg, ctx)
    return SerialImu(cfg, ctx)


def _magnetometer(cfg: Mapping[str, Any], ctx: HalContext) -> Any:
    """A node's 42 MLX90393 on its ESP32 frame link (a strut has none)."""
    from .esp32_node import Esp32Magnetometer

    if ctx.kind != "node":
        raise ConfigError(f"magnetometer: a {ctx.kind} has no magnetometer array")
    return Esp32Magnetometer(cfg, ctx)


KINDS = {"imu": _imu, "wheels": SerialWheels, "lifter": SerialLifter, "magnetometer": _magnetometer}
