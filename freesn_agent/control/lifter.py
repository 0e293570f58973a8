"""Lifter controller: drive the connector's magnet array to a height, with limit-switch homing.

The lifting mechanism (Table I: range [−15 mm, 10 mm], 0.87 mm/s) has no position sensor in the
paper; this controller keeps a dead-reckoned height (commanded duty × rated speed × dt) that a
limit-switch homing run zeroes, and accepts a measured height when a backend has one.

States: ``UNHOMED`` → (``home()``) ``HOMING`` → ``HOLDING`` / ``MOVING``; a homing run that does not
reach the switch within ``homing_timeout`` ends in ``FAULT``.  Command sign: +1 raises the magnet
height (towards ``magnet_height_max``).  Sans-IO: ``update(dt, switch)`` returns the duty.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from ..errors import ConfigError
from ..spec import SPEC, ModuleSpec


class LifterState(enum.Enum):
    UNHOMED = "unhomed"
    HOMING = "homing"
    MOVING = "moving"
    HOLDING = "holding"
    FAULT = "fault"


@dataclass(frozen=True, slots=True)
class LifterCommand:
    """Motor duty in ``[−1, 1]`` (+ raises), controller state, height estimate (m, NaN unhomed)."""

    duty: float
    state: LifterState
    height: float


class LifterController:
    """Magnet-height controller with limit-switch homing.

    Parameters
    ----------
    spec:
        Range and rated speed (``magnet_height_min/max``, ``lifter_speed``).
    home_at_max:
        Which end the limit switch sits at: ``True`` → ``magnet_height_max`` (magnets retracted,
        the safe direction: it weakens the connection rather than pressing into the node).
    tolerance:
        Height dead band (m) in which the motor stops.
    slow_zone:
        Distance (m) over which the duty ramps down proportionally before the target.
    homing_timeout:
        Seconds a homing run may take; default: the full stroke at rated speed, ×1.5.
    """

    def __init__(
        self,
        spec: ModuleSpec = SPEC,
        home_at_max: bool = True,
        tolerance: float = 0.0001,
        slow_zone: float = 0.001,
        homing_timeout: float | None = None,
    ) -> None:
        self.spec = spec
        self.home_at_max = home_at_max
        self.tolerance = float(tolerance)
        self.slow_zone = float(slow_zone)
        stroke = spec.magnet_height_max - spec.magnet_height_min
        self.homing_timeout = (
            1.5 * stroke / spec.lifter_speed if homing_timeout is None else float(homing_timeout)
        )
        self.state = LifterState.UNHOMED
        self.height = math.nan
        self.target: float | None = None
        self._homing_t = 0.0
        self._duty = 0.0

    @property
    def home_height(self) -> float:
        return self.spec.magnet_height_max if self.home_at_max else self.spec.magnet_height_min

    def home(self) -> None:
        """Start a homing run towards the limit switch."""
        self.state = LifterState.HOMING
        self._homing_t = 0.0

    def set_target(self, height: float) -> None:
        """Request a magnet height (m) inside the Table I range; raises ``ConfigError`` outside."""
        h = float(height)
        lo, hi = self.spec.magnet_height_min, self.spec.magnet_height_max
        if not lo <= h <= hi:
            raise ConfigError(f"magnet height {h} m outside [{lo}, {hi}] m")
        self.target = h
        if self.state in (LifterState.HOLDING, LifterState.MOVING):
            self.state = LifterState.MOVING

    def update(
        self, dt: float, limit_switch: bool, measured_height: float | None = None
    ) -> LifterCommand:
        """Advance by ``dt`` (s) with the limit switch level and an optional measured height (m)."""
        dt = float(dt)
        if not (dt > 0.0 and dt - dt == 0.0):
            return LifterCommand(self._duty, self.state, self.height)
        # dead reckoning with the duty applied during the last interval
        if not math.isnan(self.height):
            self.height += self._duty * self.spec.lifter_speed * dt
        if measured_height is not None and measured_height - measured_height == 0.0:
            self.height = float(measured_height)
        toward_home = 1.0 if self.home_at_max else -1.0
        if self.state is LifterState.HOMING:
            self._homing_t += dt
            if limit_switch:
                self.height = self.home_height
                self.state = LifterState.MOVING if self.target is not None else LifterState.HOLDING
            elif self._homing_t > self.homing_timeout:
                self.state = LifterState.FAULT
                self._duty = 0.0
                return LifterCommand(0.0, self.state, self.height)
            else:
                self._duty = toward_home
                return LifterCommand(self._duty, self.state, self.height)
        if self.state in (LifterState.UNHOMED, LifterState.FAULT):
            self._duty = 0.0
            return LifterCommand(0.0, self.state, self.height)
        if limit_switch:
            # re-zero whenever the switch closes: removes dead-reckoning drift for free
            self.height = self.home_height
        if self.target is None:
            self._duty = 0.0
            self.state = LifterState.HOLDING
            return LifterCommand(0.0, self.state, self.height)
        err = self.target - self.height
        if abs(err) <= self.tolerance:
            self._duty = 0.0
            self.state = LifterState.HOLDING
        else:
            self._duty = max(-1.0, min(1.0, err / self.slow_zone))
            # never push further into a closed switch
            if limit_switch and self._duty * toward_home > 0.0:
                self._duty = 0.0
            self.state = LifterState.MOVING
        return LifterCommand(self._duty, self.state, self.height)
