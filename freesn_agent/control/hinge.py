"""Turning a strut about a hinge line through its node (Fig. 18 rolling), sans-IO.

The shortest-arc controller (Sec. V-A, :mod:`.arc`) moves a vehicle along the great circle to its
target.  A strut that is one side of a closed triangle turning about an edge (the hinge line
through the node the vehicle sits on) cannot follow a great circle: the triangle's far node
moves on the circle about the hinge, so the strut's relative rotation with respect to its node is
``ω u`` about the hinge's unit direction ``u``.  The vehicle drives only about ``y_V`` (forward)
and ``z_V`` (steering), never about ``x_V`` (Eq. 7), so the turn is possible exactly when
``x_V ⊥ u``, i.e. when the vehicle's x axis is the normal of the plane through the hinge and the
strut.  Then constant body rates

    ω_f = ω (u · y_V),   ω_s = ω (u · z_V)                       (Eq. 7, V components of ω u)

and their wheel speeds from Eq. 26 give the rigid turn, and ``u`` is constant in ``V`` during it
(the rotation is about ``u``).

:class:`HingeTurn` runs one such turn as timed wheel bursts — what a ``WheelDrive`` command is
(``protocol`` SPEC §5) — so it can run on a strut or remotely in the coordinator:

1. **align** (when ``|u · x_V|`` exceeds the sine of the heading tolerance): steer in place until
   ``x_V = ±n``, ``n = (z_V × u)/|z_V × u|`` (the nearer sign);
   the strut spins about its own axis, so a strut attached on both sides steers both vehicles
   (the other side by ``−ω_s``: its ``z_V`` is ``−z_S``) and neither node moves;
2. **turn**: the rigid turn by the remaining signed angle ``α`` about ``u`` (from ``z_V`` to the
   target, both projected on the plane normal to ``u``) at ``rate``, for ``|α| / rate``;
3. repeat from 1 after each burst has settled, until ``|α| < tol``; more than ``max_rounds``
   bursts fail the turn.  With an ``angle`` in place of a target the turn is one open-loop burst.

Section and equation numbers refer to Tu & Lam, "Configuration Identification for a Freeform
Modular Self-reconfigurable Robot – FreeSN".  Angles rad, rates rad/s, times s.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from ..filters.common import VecLike
from ..ids import Side
from ..spec import SPEC, ModuleSpec
from .arc import vehicle_axes
from .kinematics import body_to_wheel

Vec3 = tuple[float, float, float]

__all__ = ["HingeGains", "HingePhase", "HingeTurn", "WheelBurst", "hinge_errors"]


class HingePhase(enum.Enum):
    ALIGN = "align"
    TURN = "turn"
    DONE = "done"
    FAILED = "failed"


@dataclass(frozen=True)
class HingeGains:
    """Rates and tolerances of a hinge turn (rad/s, rad, s)."""

    rate: float = 0.10  # ω about the hinge (5.7°/s)
    steer_rate: float = 0.30  # ω_s while aligning
    tol: float = math.radians(0.5)  # remaining hinge angle that counts as reached
    heading_tol: float = math.radians(1.0)  # |x_V · u| allowed, as an angle (asin)
    #: after one alignment burst a heading error up to this turns anyway (an estimated q_h_s
    #: does not settle within heading_tol; the grip takes the small x_V share of the turn)
    heading_tol_aligned: float = math.radians(4.0)
    settle_s: float = 0.4  # wait after a burst before the next look
    max_rounds: int = 8


@dataclass(frozen=True, slots=True)
class WheelBurst:
    """Constant wheel speeds (rad/s) on ``side`` for ``duration`` (s): one ``WheelDrive``."""

    side: Side
    left: float
    right: float
    duration: float


def _dot(a: VecLike, b: VecLike) -> float:
    return float(a[0] * b[0] + a[1] * b[1] + a[2] * b[2])


def _cross(a: VecLike, b: VecLike) -> Vec3:
    return (
        float(a[1] * b[2] - a[2] * b[1]),
        float(a[2] * b[0] - a[0] * b[2]),
        float(a[0] * b[1] - a[1] * b[0]),
    )


def _unit(v: VecLike) -> Vec3:
    n = math.sqrt(_dot(v, v))
    if not n > 1e-9:
        raise ValueError("zero vector")
    return (float(v[0]) / n, float(v[1]) / n, float(v[2]) / n)


def hinge_errors(
    q_h_s: VecLike, side: Side, axis: VecLike, target: VecLike | None
) -> tuple[float, float, Vec3]:
    """``(heading_error, remaining, body)``: the steering angle (rad, about ``z_V``) that brings
    ``x_V`` to the nearer of ``±n``; the signed angle (rad, about ``axis``) from ``z_V`` to
    ``target`` (NaN without one); and ``(u·x_V, u·y_V, u·z_V)``.  ``q_h_s`` as for :mod:`.arc`
    (same frame as the unit vectors ``axis`` and ``target``)."""
    cx, cy, cz = vehicle_axes(q_h_s, side)
    u = _unit(axis)
    c = _cross(cz, u)
    e = 0.0  # a strut along the hinge turns by steering alone: any heading
    if _dot(c, c) > 1e-6:
        n = _unit(c)
        e = math.atan2(_dot(cy, n), _dot(cx, n))
        if e > math.pi / 2:  # −n is nearer
            e -= math.pi
        elif e < -math.pi / 2:
            e += math.pi
    if target is None:
        return e, math.nan, (_dot(u, cx), _dot(u, cy), _dot(u, cz))
    r = _unit(target)
    a = tuple(cz[i] - u[i] * _dot(u, cz) for i in range(3))
    b = tuple(r[i] - u[i] * _dot(u, r) for i in range(3))
    alpha = math.atan2(_dot(u, _cross(a, b)), _dot(a, b))
    return e, alpha, (_dot(u, cx), _dot(u, cy), _dot(u, cz))


class HingeTurn:
    """One hinge turn of the vehicle on ``side`` (see the module docstring).

    ``axis`` / ``target``: unit 3-vectors in the frame of the ``q_h_s`` the caller passes (the H
    frame of the node the vehicle sits on).  Without ``target``, ``angle`` (rad, about ``axis``)
    is turned open-loop in one burst after the alignment — for a turn the H frame does not see,
    e.g. a node rolling on the table under a strut that only translates.  ``other_attached``:
    whether the strut's other side is on a node (then aligning steers it too).  Call
    :meth:`poll` every control period; it returns the bursts to start now (each replaces the
    side's previous one).
    """

    def __init__(
        self,
        side: Side,
        axis: VecLike,
        target: VecLike | None = None,
        *,
        angle: float | None = None,
        other_attached: bool = True,
        gains: HingeGains = HingeGains(),
        spec: ModuleSpec = SPEC,
    ) -> None:
        self.side = side
        self.axis = _unit(axis)
        if (target is None) == (angle is None):
            raise ValueError("give a target or an angle")
        self.target = None if target is None else _unit(target)
        self.angle = angle
        self.other_attached = other_attached
        self.gains = gains
        self.spec = spec
        self.phase = HingePhase.ALIGN
        self.rounds = 0
        self.failure = ""
        self.remaining = math.nan  # rad, last look
        self.heading_error = math.nan  # rad, last look
        self._busy_until = -math.inf
        self._aligned = False

    @property
    def done(self) -> bool:
        return self.phase in (HingePhase.DONE, HingePhase.FAILED)

    def _limit(self, wl: float, wr: float) -> tuple[float, float, float]:
        """Wheel speeds scaled under the rated speed; the scale factor."""
        m = max(abs(wl), abs(wr))
        k = min(1.0, self.spec.wheel_speed_max / m) if m > 0.0 else 1.0
        return wl * k, wr * k, k

    def poll(self, now: float, q_h_s: VecLike) -> list[WheelBurst]:
        """Look at ``q_h_s`` (when the last burst has settled) and start the next burst."""
        g = self.gains
        if self.done or now < self._busy_until:
            return []
        e, alpha, body = hinge_errors(q_h_s, self.side, self.axis, self.target)
        if self.angle is not None:  # open loop: the angle left is what no burst has turned yet
            alpha = self.angle
        self.heading_error, self.remaining = e, alpha
        if abs(alpha) < g.tol:
            self.phase = HingePhase.DONE
            return []
        if self.rounds >= g.max_rounds:
            self.phase = HingePhase.FAILED
            self.failure = (
                f"hinge turn {math.degrees(alpha):.2f} deg short after {self.rounds} bursts "
                f"(heading {math.degrees(e):.2f} deg off)"
            )
            return []
        self.rounds += 1
        tol_e = g.heading_tol_aligned if self._aligned else g.heading_tol
        # what matters is the turn's share about x_V, u·x_V (≤ sin of the strut–hinge angle:
        # a strut along the hinge turns by steering whatever its heading)
        if abs(body[0]) > math.sin(tol_e):  # 1. align: spin the strut about its own axis
            self._aligned = True
            self.phase = HingePhase.ALIGN
            ws = math.copysign(g.steer_rate, e)
            wl, wr, k = self._limit(*body_to_wheel(0.0, ws, self.spec))
            dur = abs(e) / (g.steer_rate * k)
            out = [WheelBurst(self.side, wl, wr, dur)]
            if self.other_attached:  # the far vehicle steers the same spin: −ω_s in its V
                out.append(WheelBurst(self.side.other, wr, wl, dur))
            self._busy_until = now + dur + g.settle_s
            return out
        # 2. the rigid turn: ω u in V (Eq. 7 components), wheel speeds by Eq. 26
        self.phase = HingePhase.TURN
        w = math.copysign(g.rate, alpha)
        wl, wr, k = self._limit(*body_to_wheel(w * body[1], w * body[2], self.spec))
        dur = abs(alpha) / (g.rate * k)
        self._busy_until = now + dur + g.settle_s
        if self.angle is not None:
            self.angle = 0.0
        return [WheelBurst(self.side, wl, wr, dur)]
