"""Magnet-array tracker (paper Sec. III-C, Fig. 6). Sans-IO: the caller passes ``now``.

Each frame's detections (unit vectors ``p_n`` in the node frame) are associated with the tracked
arrays: the prediction of a track is its last position moved on by its angular velocity
(constant-velocity on the sphere, estimated from the last two fixes), a detection may join a track
only if it lies within the gate ``max_angular_speed · dt + gate_margin`` of the prediction, and
the pairing is the minimum-total-angle assignment (Hungarian, ``scipy.optimize.
linear_sum_assignment``) over the gated pairs.  Unmatched detections open new tracks (``appear``);
matched tracks report ``move``; a track unseen for ``vanish_after_s`` is dropped (``vanish``).
Track ids are never reused.  Per frame the tracks are handled as arrays — one Rodrigues
prediction, one gate, one angular-velocity update for all of them (:func:`predict_many`) — and
the Hungarian step runs only when some track or detection has two gated partners (otherwise the
gated pairs are the assignment).

Arrays that slide over a turning node: where a node can roll under connectors that keep their
directions in W (a spherical joint at its centre, Sec. II, with nothing holding it), every array
moves over the sphere at the node's own rate, and the tracks would lag that common motion by a
frame.  The caller may then pass the node frame's rotation since the previous frame
(``q_prev_now``, from the node's gyro): every track is first carried into the new frame with it.
The agent does not: a FreeSN vehicle that does not drive holds its connector on the node (its
wheels are geared 1000:1), so a node that tips or is raised with its struts carries its arrays
along and they stay put in N (measured on the physics world: with the gyro rotation a hidden
array's track drifted 61–71° off its neighbours during a 109° raise).

Occlusion: the localizer tells arrays apart only when they are far enough apart on the sphere
(Sec. III-B: 55°); closer, two arrays give one detection.  A track that finds no detection while
its position lies within ``occlusion_angle`` of a track that did is *occluded* — hidden by its
neighbour, not gone: it is kept and flagged while a neighbour stays that near (its position
carried with the node's turns, not extrapolated; at most ``occluded_after_s``), and it takes the
next detection that appears near it (within ``occlusion_angle`` plus the margin).  A lone array
that goes away (a connector lifted off) vanishes after ``vanish_after_s`` as before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment

from .. import quat
from ..errors import ConfigError
from .postprocess import Detections

F64 = NDArray[np.float64]
EventKind = Literal["appear", "move", "vanish"]


@dataclass(frozen=True)
class Event:
    """``kind`` of change for track ``track_id`` at time ``t`` (s), position ``p_n`` (3,)."""

    kind: EventKind
    track_id: int
    t: float
    p_n: F64
    score: float


@dataclass
class Track:
    """One tracked magnet array."""

    track_id: int
    p_n: F64  # (3,) last fix, node frame
    score: float
    first_seen: float
    last_seen: float
    omega: F64 = field(default_factory=lambda: np.zeros(3))  # rad/s, angular velocity vector
    hits: int = 1
    occluded: bool = False  # hidden next to another track (no detection of its own)
    covered: float = -math.inf  # last time (s) a seen neighbour hid it

    def predict(self, now: float) -> F64:
        """Position ``(3,)`` at ``now``: last fix rotated by ``omega · (now − last_seen)``."""
        dt = np.array([now - self.last_seen])
        out: F64 = predict_many(self.p_n[None], self.omega[None], dt)[0]
        return out


_I1, _I2 = np.array([1, 2, 0]), np.array([2, 0, 1])


def _cross(a: F64, b: F64) -> F64:
    """Row-wise cross product of ``(n, 3)`` arrays, ``a₁b₂ − a₂b₁, …`` as ``np.cross`` computes
    it, without its axis handling (which costs more than the product at a few rows)."""
    out: F64 = a[:, _I1] * b[:, _I2] - a[:, _I2] * b[:, _I1]
    return out


def _norms(v: F64) -> F64:
    """Row norms ``(n,)`` of ``(n, 3)``."""
    out: F64 = np.sqrt(np.einsum("ij,ij->i", v, v))
    return out


def predict_many(p: F64, omega: F64, dt: F64) -> F64:
    """Constant-velocity prediction on the sphere for ``n`` tracks at once: fixes ``p`` ``(n, 3)``
    (unit), angular velocities ``omega`` ``(n, 3)`` (rad/s, perpendicular to ``p`` by
    construction), elapsed times ``dt`` ``(n,)`` (s) → ``(n, 3)`` unit vectors.  Rodrigues:
    ``p cos a + (ω̂ × p) sin a`` with ``a = |ω| dt``; a track turning by less than 1e-12 rad keeps
    its fix."""
    w = _norms(omega)
    a = w * dt
    moving = ~(a < 1e-12)
    every = bool(moving.all())
    if not every and not moving.any():
        return p
    axis = omega / (w if every else np.where(w > 0.0, w, 1.0))[:, None]
    q = p * np.cos(a)[:, None] + _cross(axis, p) * np.sin(a)[:, None]
    out: F64 = q / _norms(q)[:, None]
    return out if every else np.where(moving[:, None], out, p)


class Tracker:
    """Associates detections over time.  ``update(now_s, p_n, score)`` → list of :class:`Event`.

    ``max_angular_speed`` (rad/s): fastest a connector moves over the node surface (a vehicle at
    full wheel speed moves ≈ r_w·ω_max / l_S ≈ 0.2 rad/s; the default 1 rad/s leaves room);
    ``vanish_after_s``: a track not seen for this long is dropped; ``gate_margin`` (rad) absorbs
    localisation noise on top of the motion gate; ``occlusion_angle`` (rad; 0: off) and
    ``occluded_after_s``: a track unseen within that angle of a seen one is occluded, kept while
    one is that near, at most that long (see the module docstring).
    """

    def __init__(
        self,
        max_angular_speed: float = 1.0,
        vanish_after_s: float = 0.5,
        gate_margin: float = math.radians(5.0),
        occlusion_angle: float = 0.0,
        occluded_after_s: float = 300.0,
    ) -> None:
        if max_angular_speed <= 0:
            raise ConfigError(f"max_angular_speed must be > 0, got {max_angular_speed}")
        if vanish_after_s < 0:
            raise ConfigError(f"vanish_after_s must be >= 0, got {vanish_after_s}")
        if gate_margin < 0:
            raise ConfigError(f"gate_margin must be >= 0, got {gate_margin}")
        self.max_angular_speed = float(max_angular_speed)
        self.vanish_after_s = float(vanish_after_s)
        self.gate_margin = float(gate_margin)
        if occlusion_angle < 0 or occluded_after_s < 0:
            raise ConfigError("occlusion_angle and occluded_after_s must be >= 0")
        self.occlusion_angle = float(occlusion_angle)
        self.occluded_after_s = float(occluded_after_s)
        self._tracks: dict[int, Track] = {}
        self._next_id = 0
        self._last_now: float | None = None

    @property
    def tracks(self) -> list[Track]:
        """Live tracks, by id."""
        return [self._tracks[k] for k in sorted(self._tracks)]

    def rotate_frame(self, q_prev_now: ArrayLike) -> None:
        """Carry every track into the node frame after the node turned by ``q_prev_now``
        (``[w, x, y, z]``, rotates vectors from the new node frame into the previous one: the
        gyro integrated over the interval, the product of ``quat.from_rotvec(ω dt)``): an array
        that stayed still in W is now at ``R(q_prev_now)ᵀ p``; a track's own angular velocity
        turns with the frame."""
        q = quat.normalize(q_prev_now)
        if abs(float(q[0])) > 1.0 - 1e-15:
            return
        q_now_prev = quat.conj(q)
        for tr in self._tracks.values():
            tr.p_n = quat.rotate(q_now_prev, tr.p_n)
            tr.omega = quat.rotate(q_now_prev, tr.omega)

    def update(
        self,
        now_s: float,
        p_n: ArrayLike | Detections,
        score: ArrayLike | None = None,
        q_prev_now: ArrayLike | None = None,
    ) -> list[Event]:
        """Feed one frame at time ``now_s`` (s, monotonic): ``p_n`` ``(n, 3)`` unit vectors (or a
        :class:`Detections`), ``score`` ``(n,)`` (default 1); ``q_prev_now``: the node frame's
        rotation since the previous frame (:meth:`rotate_frame`; None: the node held still).
        Returns this frame's events: vanish first, then move, then appear."""
        if isinstance(p_n, Detections):
            p, s = p_n.p_n, p_n.score
        else:
            p = np.asarray(p_n, dtype=np.float64).reshape(-1, 3)
            s = np.ones(len(p)) if score is None else np.asarray(score, dtype=np.float64)
        if s.shape != (len(p),):
            raise ConfigError(f"score must have shape ({len(p)},), got {s.shape}")
        if not np.isfinite(p).all():
            raise ConfigError("p_n must be finite")
        now = float(now_s)
        if self._last_now is not None and now < self._last_now:
            raise ConfigError(f"now_s went backwards ({now} < {self._last_now})")
        self._last_now = now
        if q_prev_now is not None:
            self.rotate_frame(q_prev_now)
        if len(p):
            p = p / _norms(p)[:, None]

        events: list[Event] = []
        ids = sorted(self._tracks)
        trs = [self._tracks[i] for i in ids]
        matched_det: set[int] = set()
        matched = np.zeros(len(ids), dtype=bool)
        if ids and len(p):
            age = now - np.array([tr.last_seen for tr in trs])  # (tracks,) s since each fix
            fix = np.array([tr.p_n for tr in trs])
            pred = predict_many(fix, np.array([tr.omega for tr in trs]), age)
            hidden = np.array([tr.occluded for tr in trs])
            # an occluded track re-emerges next to where it hid
            cap = np.where(hidden, self.occlusion_angle + 2 * self.gate_margin, np.inf)
            gate = np.minimum(self.max_angular_speed * age + self.gate_margin, cap)
            # clip as min(max()): the same values, without np.clip's dispatch (~2 µs)
            ang = np.arccos(np.minimum(np.maximum(pred @ p.T, -1.0), 1.0))  # (tracks, dets)
            gated = ang <= gate[:, None]
            if gated.sum(axis=0).max() <= 1 and gated.sum(axis=1).max() <= 1:
                # no track or detection with two candidates (the usual frame): every gated pair
                # is in the minimum-total-angle assignment, so it needs no Hungarian step
                rows, cols = gated.nonzero()
            else:
                big = 1e6
                cost = np.where(gated, ang, big)
                rows, cols = linear_sum_assignment(cost)
                ok = cost[rows, cols] < big
                rows, cols = rows[ok], cols[ok]
            # angular velocity from the last two fixes, all matched tracks at once: the axis
            # p_old × p_new, the angle atan2(|×|, ·) over the time between the fixes (none for a
            # track back from occlusion: its last fix is too old)
            old, new = fix[rows], p[cols]
            ax = _cross(old, new)
            n = _norms(ax)
            turn = np.arctan2(n, np.einsum("ij,ij->i", old, new))
            dtr = np.where(hidden[rows], 0.0, age[rows])
            spin = n > 1e-12
            use = spin & (dtr > 0)
            unit = np.divide(ax, n[:, None], out=np.zeros(ax.shape), where=use[:, None])
            omegas = unit * np.divide(turn, dtr, out=np.zeros(n.shape), where=use)[:, None]
            moved = zip(
                rows.tolist(), cols.tolist(), (dtr > 0).tolist(), spin.tolist(), strict=True
            )
            for j, (r, c, timed, turned) in enumerate(moved):
                tr = trs[r]
                if tr.occluded:  # back in view: no velocity from a fix that old
                    tr.occluded = False
                    tr.omega = np.zeros(3)
                if timed:
                    tr.omega = omegas[j] if turned else np.zeros(3)
                tr.p_n, tr.score, tr.last_seen = new[j].copy(), float(s[c]), now
                tr.hits += 1
                matched_det.add(c)
                matched[r] = True
                events.append(Event("move", tr.track_id, now, tr.p_n.copy(), tr.score))
        # hidden by a neighbour that was there while it was still seen (a track that opened
        # where this one was lost is this array found again: vanish and re-link, node.py)
        if self.occlusion_angle > 0.0 and matched.any() and not matched.all():
            seen = [trs[k] for k in matched.nonzero()[0]]
            lost = [trs[k] for k in (~matched).nonzero()[0]]
            s_p = np.array([o.p_n for o in seen])
            s_first = np.array([o.first_seen for o in seen])
            l_p = np.array([tr.p_n for tr in lost])
            l_last = np.array([tr.last_seen for tr in lost])
            near = (
                (l_p @ s_p.T >= math.cos(self.occlusion_angle))
                & (s_first[None, :] < l_last[:, None])
            ).any(axis=1)
            for tr in (lost[k] for k in near.nonzero()[0]):
                if not tr.occluded:
                    tr.occluded, tr.omega = True, np.zeros(3)
                tr.covered = now
        matched_trk = {ids[k] for k in matched.nonzero()[0]}

        def gone(tr: Track) -> bool:
            if not tr.occluded:
                return now - tr.last_seen > self.vanish_after_s
            return (
                now - tr.covered > self.vanish_after_s or now - tr.last_seen > self.occluded_after_s
            )

        vanished = [i for i in ids if i not in matched_trk and gone(self._tracks[i])]
        vanish_events = []
        for i in vanished:
            tr = self._tracks.pop(i)
            vanish_events.append(Event("vanish", i, now, tr.p_n.copy(), tr.score))
        for c in range(len(p)):
            if c in matched_det:
                continue
            tid = self._next_id
            self._next_id += 1
            self._tracks[tid] = Track(tid, p[c].copy(), float(s[c]), now, now)
            events.append(Event("appear", tid, now, p[c].copy(), float(s[c])))
        return vanish_events + events
