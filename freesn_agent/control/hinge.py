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
   bursts fail the turn.  With a ``tip_max``, the turn also fails as soon as the node the
   vehicle sits on has tilted more than that since the start (:meth:`HingeGang.watch`, from the
   node's own attitude estimate): the wheels then turn the node — with everything held on its
   side of the hinge — instead of the strut's far side (Fig. 18: a front triangle that turns
   back about the hinge when the rear should rise), and pushing on would flip the structure.
   With an ``angle`` in place of a target the turn is one open-loop burst.
   A last correction whose share about ``x_V`` (``|α · u·x_V|``) is under ``tol`` turns without
   re-aligning.

:class:`HingeGang` runs the hinge turns of one behaviour step together — struts that carry one
body about one hinge turn at once on the mean of their estimates, instead of fighting over the
body on their own (differently biased) estimates.

Section and equation numbers refer to Tu & Lam, "Configuration Identification for a Freeform
Modular Self-reconfigurable Robot – FreeSN".  Angles rad, rates rad/s, times s.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass

from ..filters.common import VecLike
from ..ids import Side
from ..spec import SPEC, ModuleSpec
from .arc import vehicle_axes
from .kinematics import body_to_wheel

Vec3 = tuple[float, float, float]

__all__ = [
    "HingeGains",
    "HingeGang",
    "HingePhase",
    "HingeTurn",
    "WheelBurst",
    "hinge_errors",
    "node_up",
]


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


def node_up(q_up_n: VecLike) -> Vec3:
    """The up direction (unit, in the node frame N) of a node whose orientation is ``q_up_n``
    (``[w, x, y, z]``, N → a frame whose z is up: W, or the node's H frame, Sec. IV-A): the
    third row of its rotation matrix, ``R(q)ᵀ ẑ``.  Its change is the node's tilt, whatever
    its yaw does."""
    w, x, y, z = (float(q_up_n[i]) for i in range(4))
    return (2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y))


def _angle(a: Vec3, b: Vec3) -> float:
    """Angle (rad) between unit vectors ``a`` and ``b``."""
    return math.atan2(math.sqrt(_dot(_cross(a, b), _cross(a, b))), _dot(a, b))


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
    whether the strut's other side is on a node (then aligning steers it too).  ``tip_max``
    (rad): the most the vehicle's node may tilt during the turn (checked by a
    :class:`HingeGang` given the node's attitude; None: not checked).  Call :meth:`poll` every
    control period; it returns the bursts to start now (each replaces the side's previous one).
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
        tip_max: float | None = None,
    ) -> None:
        self.side = side
        self.axis = _unit(axis)
        if (target is None) == (angle is None):
            raise ValueError("give a target or an angle")
        self.target = None if target is None else _unit(target)
        self.angle = angle
        self.other_attached = other_attached
        self.tip_max = tip_max
        self.tilt = 0.0  # rad, the node's tilt since the start (when watched)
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

    def look(self, q_h_s: VecLike) -> tuple[float, float, Vec3]:
        """``(heading_error, remaining, body)`` at ``q_h_s`` (:func:`hinge_errors`; an open-loop
        turn's remaining is the angle no burst has turned yet); kept in :attr:`heading_error` /
        :attr:`remaining`."""
        e, alpha, body = hinge_errors(q_h_s, self.side, self.axis, self.target)
        if self.angle is not None:
            alpha = self.angle
        self.heading_error, self.remaining = e, alpha
        return e, alpha, body

    def needs_align(self, body: Vec3, alpha: float = math.inf) -> bool:
        """Whether the turn's share about ``x_V`` (``u·x_V``, ≤ sin of the strut–hinge angle: a
        strut along the hinge turns by steering whatever its heading) is over the heading
        tolerance (the wider one once aligned: an estimated ``q_h_s`` does not settle finer) —
        unless what a turn by ``alpha`` (rad) would put about ``x_V``, ``|alpha · u·x_V|``, is
        under the completion tolerance anyway (a last small correction needs no alignment)."""
        g = self.gains
        tol_e = g.heading_tol_aligned if self._aligned else g.heading_tol
        return abs(body[0]) > math.sin(tol_e) and abs(alpha * body[0]) >= g.tol

    def align(self, now: float, e: float) -> list[WheelBurst]:
        """1. steer in place by ``e`` (rad): spin the strut about its own axis (both vehicles
        when the other side is attached, the far one by ``−ω_s`` in its V)."""
        g = self.gains
        self._aligned = True
        self.phase = HingePhase.ALIGN
        ws = math.copysign(g.steer_rate, e)
        wl, wr, k = self._limit(*body_to_wheel(0.0, ws, self.spec))
        dur = abs(e) / (g.steer_rate * k)
        out = [WheelBurst(self.side, wl, wr, dur)]
        if self.other_attached:
            out.append(WheelBurst(self.side.other, wr, wl, dur))
        self._busy_until = now + dur + g.settle_s
        return out

    def turn_speeds(self, alpha: float, body: Vec3) -> tuple[float, float, float]:
        """Wheel speeds (rad/s) of the rigid turn towards the signed angle ``alpha`` (rad) at
        ``rate``: ``ω u`` in V (Eq. 7 components), by Eq. 26; and the scale ``k`` ≤ 1 that keeps
        them under the rated speed (the turn then runs at ``k · rate``)."""
        w = math.copysign(self.gains.rate, alpha)
        return self._limit(*body_to_wheel(w * body[1], w * body[2], self.spec))

    def turn(
        self, now: float, alpha: float, body: Vec3, scale: float | None = None
    ) -> list[WheelBurst]:
        """2. the rigid turn by ``alpha`` (rad): one burst at ``scale · rate`` (default the
        largest scale under the rated wheel speed), for ``|alpha| / (scale · rate)``."""
        g = self.gains
        self.phase = HingePhase.TURN
        wl, wr, k = self.turn_speeds(alpha, body)
        if scale is not None:
            wl, wr, k = wl * scale / k, wr * scale / k, scale
        dur = abs(alpha) / (g.rate * k)
        self._busy_until = now + dur + g.settle_s
        if self.angle is not None:
            self.angle = 0.0
        return [WheelBurst(self.side, wl, wr, dur)]

    def fail(self, alpha: float, e: float) -> None:
        """Give up after :attr:`rounds` bursts (``alpha``, ``e``: the last look, rad)."""
        self.phase = HingePhase.FAILED
        self.failure = (
            f"hinge turn {math.degrees(alpha):.2f} deg short after {self.rounds} bursts "
            f"(heading {math.degrees(e):.2f} deg off)"
        )

    def poll(self, now: float, q_h_s: VecLike) -> list[WheelBurst]:
        """Look at ``q_h_s`` (when the last burst has settled) and start the next burst."""
        g = self.gains
        if self.done or now < self._busy_until:
            return []
        e, alpha, body = self.look(q_h_s)
        if abs(alpha) < g.tol:
            self.phase = HingePhase.DONE
            return []
        if self.rounds >= g.max_rounds:
            self.fail(alpha, e)
            return []
        self.rounds += 1
        if self.needs_align(body, alpha):
            return self.align(now, e)
        return self.turn(now, alpha, body)

    @property
    def busy_until(self) -> float:
        """End of the last burst plus its settling time (s)."""
        return self._busy_until


class HingeGang:
    """The hinge turns of one behaviour step, run as one motion of the structure.

    Hinge tasks of one step move one body: in Fig. 18 ``s5`` on ``b`` and ``s6`` on ``c`` both
    carry the apex node ``d`` about the edge ``b–c``; in Fig. 17 every foot of the vehicle
    turns about its rolling axis.  Run one by one on each strut's *own* estimate, they fight:
    the struts' estimates differ by their errors (1–3° here), the first to see its target
    stops its wheels and holds the body, and the other's bursts then stall against it (the
    failure this class removes).  So a gang

    * aligns each member that needs it on its own (an alignment spins a strut about its own
      axis and moves no node, so it is free to run alone) and turns no one meanwhile;
    * then turns *all* members at once, at one angular rate (the smallest rated-speed scale of
      the members), for one duration: members whose far side holds the same node turn the same
      rigid body, so they share one remaining angle, the mean of their estimates (the turn's
      best estimate: independent errors average down by √n); an open-loop member turns its
      own angle;
    * is done when every shared remaining angle is under ``tol``, failed after ``max_rounds``
      bursts (alignments and turns, counted once for the gang), and failed at once when a
      member with a ``tip_max`` sees its node tilt more than that (:meth:`watch`).

    ``bodies[k]``: a key naming the body member ``k`` turns (the node its far side holds; None:
    its own).  :meth:`poll` takes every member's ``q_h_s`` (same order) and returns the bursts
    to start now, each with its member's index."""

    def __init__(self, turns: list[HingeTurn], bodies: list[int | None] | None = None) -> None:
        if not turns:
            raise ValueError("a gang needs a turn")
        self.turns = turns
        self.bodies = list(bodies) if bodies is not None else [None] * len(turns)
        if len(self.bodies) != len(turns):
            raise ValueError("one body key per turn")
        self.gains = turns[0].gains
        self.phase = HingePhase.ALIGN
        self.rounds = 0
        self.failure = ""
        self._busy_until = -math.inf
        self._up0: dict[int, Vec3] = {}  # member -> its node's up (N) at the first watch

    @property
    def done(self) -> bool:
        return self.phase in (HingePhase.DONE, HingePhase.FAILED)

    @property
    def busy_until(self) -> float:
        return self._busy_until

    def watch(self, nodes: Sequence[VecLike | None]) -> bool:
        """Check the members' nodes (``nodes[k]``: the attitude ``q_up_n`` of the node member
        ``k``'s vehicle sits on, :func:`node_up`; None: unknown now) against their attitude at
        the first look; whether the gang has failed.  A member with a ``tip_max`` whose node
        tilted farther fails the gang at once, mid-burst: its node — and what is held on the
        node's side of the hinge — turns instead of the strut's far side.  Call it at every
        look, also while a burst runs (the caller stops the wheels on failure)."""
        if self.phase is HingePhase.FAILED:
            return True
        for k, (t, q) in enumerate(zip(self.turns, nodes, strict=True)):
            if t.tip_max is None or q is None:
                continue
            up = node_up(q)
            up0 = self._up0.setdefault(k, up)
            t.tilt = _angle(up0, up)
            if t.tilt > t.tip_max and not t.failure:
                t.phase = HingePhase.FAILED
                t.failure = (
                    f"hinge node tipped {math.degrees(t.tilt):.1f} > "
                    f"{math.degrees(t.tip_max):.0f} deg: its side turned"
                )
                self.phase, self.failure = HingePhase.FAILED, t.failure
        return self.phase is HingePhase.FAILED

    def shared_remaining(self, alphas: list[float]) -> list[float]:
        """Each member's remaining angle (rad) for this look: the mean over the closed-loop
        members turning the same body, an open-loop member's own."""
        out = list(alphas)
        groups: dict[int, list[int]] = {}
        for k, (t, b) in enumerate(zip(self.turns, self.bodies, strict=True)):
            if b is not None and t.angle is None:
                groups.setdefault(b, []).append(k)
        for ks in groups.values():
            m = sum(alphas[k] for k in ks) / len(ks)
            for k in ks:
                out[k] = m
        return out

    def poll(
        self, now: float, qs: Sequence[VecLike], nodes: Sequence[VecLike | None] | None = None
    ) -> list[tuple[int, WheelBurst]]:
        """Look at every member's ``q_h_s`` (when the last burst settled), start the next bursts
        (``(member index, burst)``); ``nodes``: the members' node attitudes for :meth:`watch`
        (checked first, at every call)."""
        g = self.gains
        if nodes is not None and self.watch(nodes):
            return []
        if self.done or now < self._busy_until:
            return []
        looks = [t.look(q) for t, q in zip(self.turns, qs, strict=True)]
        alphas = self.shared_remaining([a for _e, a, _b in looks])
        for t, a in zip(self.turns, alphas, strict=True):
            t.remaining = a
        todo = [k for k, a in enumerate(alphas) if abs(a) >= g.tol]
        if not todo:
            self.phase = HingePhase.DONE
            for t in self.turns:
                t.phase = HingePhase.DONE
            return []
        if self.rounds >= g.max_rounds:
            k = max(todo, key=lambda j: abs(alphas[j]))
            t = self.turns[k]
            t.rounds = self.rounds
            t.fail(alphas[k], looks[k][0])
            self.phase, self.failure = HingePhase.FAILED, t.failure
            return []
        self.rounds += 1
        out: list[tuple[int, WheelBurst]] = []
        align = [k for k in todo if self.turns[k].needs_align(looks[k][2], alphas[k])]
        if align:
            self.phase = HingePhase.ALIGN
            for k in align:
                out += [(k, b) for b in self.turns[k].align(now, looks[k][0])]
        else:
            self.phase = HingePhase.TURN
            scale = min(self.turns[k].turn_speeds(alphas[k], looks[k][2])[2] for k in todo)
            for k in todo:
                out += [(k, b) for b in self.turns[k].turn(now, alphas[k], looks[k][2], scale)]
        self._busy_until = max(self.turns[k].busy_until for k in (align or todo))
        return out
