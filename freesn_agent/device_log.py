"""Operator log lines for an agent's devices and loops: one line when a device starts failing
(with its path and the fix), one when it recovers, rate-limited overload lines.

Sans-IO: :class:`DeviceWatch` and :class:`RateLimited` take ``now`` (s) and never read a clock;
the agent runtime calls them from its loops.  A device that keeps failing logs once, not once
per cycle: a node agent on a machine without I2C says so at its first read and then keeps
retrying quietly (the fault stays in its heartbeats and in ``freesn status``).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

#: what to do about a failing device, by backend
FIXES: dict[str, str] = {
    "smbus2": (
        "enable the I2C bus (dtparam/overlay), check the wiring and that the service user is in "
        "group i2c with DeviceAllow= in the unit (deploy/README.md, Buses); retrying every cycle"
    ),
    "serial": (
        "check the UART/USB cable and port name and that the service user is in group dialout "
        "(deploy/README.md, Buses); retrying every cycle"
    ),
    "sim": "simulated fault injection (fail_rate in the scenario); retrying every cycle",
}


def device_paths(kind: str, dcfg: Mapping[str, Any]) -> list[str]:
    """The device files a device table of an agent config uses (``/dev/i2c-N``, a UART port;
    empty for the ``sim`` backend)."""
    backend = dcfg.get("backend")
    if backend == "smbus2":
        buses = dcfg.get("buses") if kind == "magnetometer" else [dcfg]
        return [
            f"/dev/i2c-{b.get('bus', 1)}"
            for b in buses or ()
            if isinstance(b, Mapping) and isinstance(b.get("bus", 1), int)
        ] or (["/dev/i2c-1"] if kind == "imu" else [])
    if backend == "serial" and isinstance(dcfg.get("port"), str):
        return [dcfg["port"]]
    return []


class DeviceWatch:
    """One device's failing/ok state for the log.  :meth:`failed` logs a WARNING the first time
    after a success (or at start) — naming the device, its backend and paths, the error and the
    fix — and counts the rest silently; :meth:`ok` logs an INFO line when a failing device
    answers again, with how many errors and seconds it was down."""

    def __init__(
        self, name: str, dcfg: Mapping[str, Any], log: logging.Logger, where: str = ""
    ) -> None:
        self.name = name
        self.backend = str(dcfg.get("backend", "?"))
        self.paths = device_paths(name.split(".")[0], dcfg)
        self.log = log
        self.where = where
        self.failing = False
        self.errors = 0  # in the current failing spell
        self.since = 0.0

    def _what(self) -> str:
        on = f" on {', '.join(self.paths)}" if self.paths else ""
        pre = f"{self.where}: " if self.where else ""
        return f"{pre}{self.name} ({self.backend}{on})"

    def failed(self, now: float, exc: BaseException) -> None:
        """A read or write of the device raised ``exc`` at ``now``."""
        self.errors += 1
        if self.failing:
            return
        self.failing = True
        self.since = now
        fix = FIXES.get(self.backend, "retrying every cycle")
        self.log.warning("%s failing: %s; %s", self._what(), exc, fix)

    def ok(self, now: float) -> None:
        """A read or write of the device succeeded at ``now``."""
        if not self.failing:
            return
        self.log.info(
            "%s recovered after %d errors in %.1f s", self._what(), self.errors, now - self.since
        )
        self.failing = False
        self.errors = 0


class RateLimited:
    """A condition (overrun, say) logged at most once per ``every_s`` seconds, with the count of
    occurrences since the last line."""

    def __init__(self, log: logging.Logger, every_s: float = 60.0) -> None:
        self.log = log
        self.every_s = every_s
        self.count = 0
        self.total = 0
        self._last = -float("inf")

    def hit(self, now: float, msg: str, *args: Any) -> bool:
        """One occurrence at ``now``; logs ``msg % args`` plus the count when due.  Returns
        whether a line was logged."""
        self.count += 1
        self.total += 1
        if now - self._last < self.every_s:
            return False
        n, self.count = self.count, 0
        self._last = now
        self.log.warning(msg + " (%d times since the last report, %d in all)", *args, n, self.total)
        return True
