"""Wheel speed PID on encoder feedback (paper Sec. V-A: "The wheel speeds are then controlled by
the PID controllers with feedback from the wheel encoders").

* :class:`Pid` — a generic discrete PID: derivative on the measurement (no kick on set-point
  steps) with an optional first-order filter, velocity feed-forward, output limits and
  anti-windup by conditional integration (the integrator only moves when the output is not
  saturated or the error drives it back out of saturation).
* :class:`EncoderSpeed` — wheel angle and speed (rad, rad/s) from an incremental encoder count.
* :class:`WheelPid` — the two together: target wheel speed (rad/s) and raw counts in, a motor
  command (normalised duty, ``[out_min, out_max]``) out.

Scalar float code, sans-IO: ``dt`` is passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class PidOutput:
    """Controller output ``command`` (clipped), the measured value it used, and whether the output
    limit was active."""

    command: float
    measurement: float
    saturated: bool


class Pid:
    """Discrete PID controller with output limits and anti-windup.

    ``u = kff·r + kp·e + ki·∫e dt − kd·d(y)/dt``, clipped to ``[out_min, out_max]``;
    ``d_tau`` (s) low-passes the derivative.  Non-finite inputs or a bad ``dt`` hold the last
    output and leave the state untouched.
    """

    __slots__ = (
        "_d",
        "_i",
        "_last",
        "_y",
        "d_tau",
        "kd",
        "kff",
        "ki",
        "kp",
        "max_dt",
        "out_max",
        "out_min",
    )

    def __init__(
        self,
        kp: float,
        ki: float = 0.0,
        kd: float = 0.0,
        kff: float = 0.0,
        out_min: float = -1.0,
        out_max: float = 1.0,
        d_tau: float = 0.0,
        max_dt: float = 0.5,
    ) -> None:
        if not out_min < out_max:
            raise ValueError("out_min must be below out_max")
        self.kp, self.ki, self.kd, self.kff = float(kp), float(ki), float(kd), float(kff)
        self.out_min, self.out_max = float(out_min), float(out_max)
        self.d_tau = float(d_tau)
        self.max_dt = float(max_dt)
        self.reset()

    def reset(self) -> None:
        """Clear the integrator, the derivative state and the last output."""
        self._i = 0.0
        self._d = 0.0
        self._y: float | None = None
        self._last = PidOutput(0.0, math.nan, False)

    @property
    def integral(self) -> float:
        """The integrator's contribution ``ki·∫e dt`` (output units)."""
        return self._i

    def update(self, setpoint: float, measurement: float, dt: float) -> PidOutput:
        """One step: ``setpoint`` and ``measurement`` in the same unit, ``dt`` (s)."""
        r, y, dt = float(setpoint), float(measurement), float(dt)
        s = r + y + dt
        if s - s != 0.0 or not 0.0 < dt <= self.max_dt:
            return self._last
        e = r - y
        if self._y is not None and self.kd != 0.0:
            raw = -(y - self._y) / dt
            a = dt / (self.d_tau + dt)
            self._d += a * (raw - self._d)
        self._y = y
        base = self.kff * r + self.kp * e + self.kd * self._d
        i_new = self._i + self.ki * e * dt
        u = base + i_new
        if u > self.out_max:
            # conditional integration: only accept the integrator step if it reduces saturation
            if i_new < self._i:
                self._i = i_new
            u = min(base + self._i, self.out_max)
            sat = True
        elif u < self.out_min:
            if i_new > self._i:
                self._i = i_new
            u = max(base + self._i, self.out_min)
            sat = True
        else:
            self._i = i_new
            sat = False
        u = min(max(u, self.out_min), self.out_max)
        self._last = PidOutput(u, y, sat)
        return self._last


class EncoderSpeed:
    """Wheel angle (rad) and speed (rad/s) from an incremental encoder's cumulative count.

    ``counts_per_rev`` counts per *wheel* revolution (after the gearbox).  The speed is the count
    difference over ``dt`` low-passed with time constant ``tau`` (s; 0 = raw).  Counters that wrap
    at ``wrap`` (e.g. 2**16 for a 16-bit hardware counter) are unwrapped.
    """

    __slots__ = ("_count", "_speed", "angle", "counts_per_rev", "tau", "wrap")

    def __init__(self, counts_per_rev: float, tau: float = 0.0, wrap: int | None = None) -> None:
        if not counts_per_rev > 0:
            raise ValueError("counts_per_rev must be > 0")
        self.counts_per_rev = float(counts_per_rev)
        self.tau = float(tau)
        self.wrap = wrap
        self._count: int | None = None
        self._speed = 0.0
        self.angle = 0.0

    @property
    def speed(self) -> float:
        """Last wheel speed estimate (rad/s)."""
        return self._speed

    def update(self, count: int, dt: float) -> float:
        """Feed the cumulative ``count`` read after ``dt`` (s); returns the speed (rad/s)."""
        c = int(count)
        if self._count is None or not dt > 0.0:
            self._count = c if self._count is None else self._count
            return self._speed
        d = c - self._count
        if self.wrap is not None:
            h = self.wrap // 2
            d = (d + h) % self.wrap - h
        self._count = c
        da = 2.0 * math.pi * d / self.counts_per_rev
        self.angle += da
        raw = da / dt
        a = dt / (self.tau + dt)
        self._speed += a * (raw - self._speed)
        return self._speed


class WheelPid:
    """Speed loop of one wheel: target (rad/s) and encoder count in, motor duty out.

    Defaults suit the Table I N20 motor (20 RPM = 2.09 rad/s no-load at full duty): a
    feed-forward of ``1/ω_max`` plus a PI correction.
    """

    __slots__ = ("encoder", "pid")

    def __init__(
        self,
        counts_per_rev: float,
        kp: float = 0.3,
        ki: float = 2.0,
        kd: float = 0.0,
        kff: float = 1.0 / (20.0 * 2.0 * math.pi / 60.0),
        out_limit: float = 1.0,
        speed_tau: float = 0.02,
        wrap: int | None = None,
    ) -> None:
        self.encoder = EncoderSpeed(counts_per_rev, speed_tau, wrap)
        self.pid = Pid(kp, ki, kd, kff, -out_limit, out_limit)

    def update(self, target_speed: float, count: int, dt: float) -> PidOutput:
        """One control step; the output's ``measurement`` is the encoder speed (rad/s)."""
        speed = self.encoder.update(count, dt)
        return self.pid.update(target_speed, speed, dt)
