"""Magnet-array tracker (paper Sec. III-C, Fig. 6). Sans-IO: the caller passes ``now``.

Each frame's detections (unit vectors ``p_n`` in the node frame) are associated with the tracked
arrays: the prediction of a track is its last position moved on by its angular velocity
(constant-velocity on the sphere, estimated from the last two fixes), a detection may join a track
only if it lies within the gate ``max_angular_speed · dt + gate_margin`` of the prediction, and
the pairing is the minimum-total-angle assignment (Hungarian, ``scipy.optimize.
linear_sum_assignment``) over the gated pairs.  Unmatched detections open new tracks (``appear``);
matched tracks report ``move``; a track unseen for ``vanish_after_s`` is dropped (``vanish``).
Track ids are never reused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment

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
    localisation noise on top of the motion gate.
    """

    def __init__(
        self,
        max_angular_speed: float = 1.0,
        vanish_after_s: float = 0.5,
        gate_margin: float = math.radians(5.0),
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
        self._tracks: dict[int, Track] = {}
        self._next_id = 0
        self._last_now: float | None = None

    @property
    def tracks(self) -> list[Track]:
        """Live tracks, by id."""
        return [self._tracks[k] for k in sorted(self._tracks)]

    def update(
        self,
        now_s: float,
        p_n: ArrayLike | Detections,
        score: ArrayLike | None = None,
    ) -> list[Event]:
        """Feed one frame at time ``now_s`` (s, monotonic): ``p_n`` ``(n, 3)`` unit vectors (or a
        :class:`Detections`), ``score`` ``(n,)`` (default 1).  Returns this frame's events:
        vanish first, then move, then appear."""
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
            ang = np.arccos(np.clip(pred @ p.T, -1.0, 1.0))  # (tracks, detections)
            big = 1e6
            cost = np.where(ang <= gate[:, None], ang, big)
            rows, cols = linear_sum_assignment(cost)
            for r, c in zip(rows, cols, strict=True):
                if cost[r, c] >= big:
                    continue
                tr = self._tracks[ids[r]]
                dtr = now - tr.last_seen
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
        vanished = [
            i
            for i in ids
            if i not in matched_trk and now - self._tracks[i].last_seen > self.vanish_after_s
        ]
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
