"""Magnet-array tracker (paper Sec. III-C, Fig. 6). Sans-IO: the caller passes ``now``.

Each frame's detections (unit vectors ``p_n`` in the node frame) are associated with the tracked
arrays: the prediction of a track is its last position moved on by its angular velocity
(constant-velocity on the sphere, estimated from the last two fixes), a detection may join a track
only if it lies within the gate ``max_angular_speed · dt + gate_margin`` of the prediction, and
the pairing is the minimum-total-angle assignment (Hungarian, ``scipy.optimize.
linear_sum_assignment``) over the gated pairs.  Unmatched detections open new tracks (``appear``);
matched tracks report ``move``; a track unseen for ``vanish_after_s`` is dropped (``vanish``).
Track ids are never reused.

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
        dt = now - self.last_seen
        w = np.linalg.norm(self.omega)
        if w * dt < 1e-12:
            return self.p_n
        axis = self.omega / w
        a = w * dt
        p = self.p_n
        # Rodrigues; the axis is perpendicular to p by construction
        out: F64 = p * math.cos(a) + np.cross(axis, p) * math.sin(a)
        return out / np.linalg.norm(out)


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
        if not np.all(np.isfinite(p)):
            raise ConfigError("p_n must be finite")
        now = float(now_s)
        if self._last_now is not None and now < self._last_now:
            raise ConfigError(f"now_s went backwards ({now} < {self._last_now})")
        self._last_now = now
        if q_prev_now is not None:
            self.rotate_frame(q_prev_now)
        if len(p):
            p = p / np.linalg.norm(p, axis=1, keepdims=True)

        events: list[Event] = []
        ids = sorted(self._tracks)
        matched_det: set[int] = set()
        matched_trk: set[int] = set()
        if ids and len(p):
            pred = np.array([self._tracks[i].predict(now) for i in ids])
            dt = np.array([now - self._tracks[i].last_seen for i in ids])
            gate = self.max_angular_speed * dt + self.gate_margin
            hidden = np.array([self._tracks[i].occluded for i in ids])
            # an occluded track re-emerges next to where it hid
            gate = np.where(
                hidden, np.minimum(gate, self.occlusion_angle + 2 * self.gate_margin), gate
            )
            ang = np.arccos(np.clip(pred @ p.T, -1.0, 1.0))  # (tracks, detections)
            big = 1e6
            cost = np.where(ang <= gate[:, None], ang, big)
            rows, cols = linear_sum_assignment(cost)
            for r, c in zip(rows, cols, strict=True):
                if cost[r, c] >= big:
                    continue
                tr = self._tracks[ids[r]]
                dtr = now - tr.last_seen
                if tr.occluded:  # back in view: no velocity from a fix that old
                    tr.occluded, dtr = False, 0.0
                    tr.omega = np.zeros(3)
                if dtr > 0:
                    ax = np.cross(tr.p_n, p[c])
                    n = np.linalg.norm(ax)
                    a = math.atan2(n, float(tr.p_n @ p[c]))
                    tr.omega = ax / n * (a / dtr) if n > 1e-12 else np.zeros(3)
                tr.p_n, tr.score, tr.last_seen = p[c].copy(), float(s[c]), now
                tr.hits += 1
                matched_det.add(int(c))
                matched_trk.add(ids[r])
                events.append(Event("move", tr.track_id, now, tr.p_n.copy(), tr.score))
        # hidden by a neighbour that was there while it was still seen (a track that opened
        # where this one was lost is this array found again: vanish and re-link, node.py)
        seen = [self._tracks[i] for i in ids if i in matched_trk]
        cos_occ = math.cos(self.occlusion_angle)
        for i in ids:
            tr = self._tracks[i]
            if i in matched_trk or self.occlusion_angle <= 0.0:
                continue
            near = any(
                float(tr.p_n @ o.p_n) >= cos_occ and o.first_seen < tr.last_seen for o in seen
            )
            if near:
                if not tr.occluded:
                    tr.occluded, tr.omega = True, np.zeros(3)
                tr.covered = now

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
