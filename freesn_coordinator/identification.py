"""Identification of newly tracked connectors (paper Fig. 6, Sec. III-C).

For every track a node reports without an identity:

1. **search the known group**: if the node's pose is known (it is in a fused group), every strut of
   that group with a free connector predicts where a node centre on that connector would be
   (``free_end_position``, the virtual node of Fig. 9b).  Exactly one within ``search_radius`` whose
   direction also matches the track's ``p_n`` → assign it (``AssignTrack`` to the node,
   ``AttachSide`` to the strut); no magnetic frame needed.
2. otherwise **ask the struts**: every ``broadcast_interval`` s one round of ``IdentifyRequest``
   covers every open track (the estimated strut axis ``z_est_h = R_h_n p_n`` of each): one
   datagram to each alive strut with a side not yet identified (the first open track in the fields,
   up to 32 more in ``more``; more than 33 open tracks take several datagrams) and one to each node
   with open tracks (its own ones).  A round costs (struts + nodes) datagrams instead of
   open tracks × alive struts.  Struts whose tilt fits answer by sending their bit frame, which
   the node decodes and reports (``IdSource.DECODED``).

   A strut answers every request whose tilt fits with one ``BitStreamStart`` each, in every round
   it is sent, while one bit frame serves them all: so a strut is **not asked again** about a
   request it already answered while that answer's frames are still being sent (its reports say
   ``ENCODING`` and the announced ``repeats`` frames have not ended, :meth:`Identifier.answered`);
   it is asked again one ``broadcast_interval`` before they end, so that a side whose frames ran
   out restarts as soon as it did before.  At fig9 × 10 the struts' answers were 70 % of every
   datagram of the swarm (54 per module per second).

Sans-IO: :meth:`Identifier.open` records an open track from the latest report,
:meth:`Identifier.round` returns the messages of a round when one is due.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import dataclass, field

import numpy as np

from freesn_agent import quat
from freesn_agent.identify import DEFAULT_FORMAT
from freesn_agent.ids import Side
from protocol import messages as pm


@dataclass
class Pending:
    request_id: int
    node: int
    track_id: int
    first: float
    z_est_h: tuple[float, float, float] = (0.0, 0.0, 1.0)
    last_sent: float = -math.inf
    sent: int = 0


@dataclass
class Answering:
    """One strut side's current run of its bit frame, from its ``BitStreamStart`` answers:
    when it started, when its announced frames end (``inf``: until stopped) and the requests it
    answered during it."""

    start: float
    end: float
    requests: set[int] = field(default_factory=set)


def _rotate_unit(
    q: tuple[float, float, float, float], v: tuple[float, float, float]
) -> tuple[float, float, float]:
    """``R(q) v`` normalised (:func:`freesn_agent.quat.rotate3`: called for every open track of
    every node report, 20 Hz each, where the array form costs ~70 µs a call)."""
    ox, oy, oz = quat.rotate3(q, v)
    n = math.sqrt(ox * ox + oy * oy + oz * oz)
    return (ox / n, oy / n, oz / n)


def _item(p: Pending) -> pm.IdentifyItem:
    """Open track ``p`` as one entry of an aggregated request's ``more``."""
    return pm.IdentifyItem(p.request_id, pm.ModuleId.node(p.node), p.track_id, p.z_est_h)


def _chunks(items: list[Pending], n: int) -> list[list[Pending]]:
    return [items[i : i + n] for i in range(0, len(items), n)]


@dataclass
class Identifier:
    broadcast_interval: float = 1.0
    tolerance_rad: float = math.radians(12.0)
    search_radius: float = 0.03  # m
    search_angle: float = math.radians(15.0)
    bit_rate: float = 2.0
    frame_bits: int = DEFAULT_FORMAT.n_bits
    #: idle bits after each frame (the encoder's format): a run of ``repeats`` frames lasts
    #: ``repeats * (n_bits + gap_bits) / bit_rate`` s
    gap_bits: int = DEFAULT_FORMAT.gap_bits
    pending: dict[tuple[int, int], Pending] = field(default_factory=dict)
    #: request id -> (node, track, last sent): what a strut's BitStreamStart answers
    sent: dict[int, tuple[int, int, float]] = field(default_factory=dict)
    _next_id: int = 1
    searched: int = 0
    #: open tracks covered, summed over rounds (one per track per round)
    broadcasts: int = 0
    rounds: int = 0
    datagrams: int = 0
    #: (strut, side) -> the run of its bit frame that answers requests now
    answering: dict[tuple[int, Side], Answering] = field(default_factory=dict)
    #: requests left out of a strut's round because it was answering them (one per strut and
    #: track per round)
    not_reasked: int = 0
    _last_round: float = -math.inf

    def forget_node(self, node: int) -> None:
        for k in [k for k in self.pending if k[0] == node]:
            del self.pending[k]

    def asked_node(self, request_id: int) -> int | None:
        """The node whose track request ``request_id`` was about (None: never sent)."""
        got = self.sent.get(request_id)
        return None if got is None else got[0]

    def answered(self, now: float, strut: int, msg: pm.BitStreamStart) -> None:
        """Strut ``strut`` announced (``BitStreamStart``) that ``msg.side`` encodes in answer to
        ``msg.request_id``.  The first answer after a run ended starts a new run, lasting the
        announced ``repeats`` frames (0: until stopped)."""
        key = (strut, msg.side)
        a = self.answering.get(key)
        if a is None or now >= a.end:
            period = (msg.n_bits + self.gap_bits) / msg.bit_rate_hz
            end = now + msg.repeats * period if msg.repeats else math.inf
            a = self.answering[key] = Answering(now, end)
        a.requests.add(msg.request_id)

    def stopped(self, strut: int, side: Side | None = None) -> None:
        """``side`` of ``strut`` (None: both) no longer encodes (identified, stopped)."""
        for sd in Side if side is None else (side,):
            self.answering.pop((strut, sd), None)

    def _answering(self, now: float, strut: int) -> set[int]:
        """The requests ``strut`` is answering at ``now``: those of its sides' runs that end more
        than one ``broadcast_interval`` from now."""
        out: set[int] = set()
        for sd in Side:
            a = self.answering.get((strut, sd))
            if a is not None and now < a.end - self.broadcast_interval:
                out |= a.requests
        return out

    def resolved(self, node: int, track_id: int) -> Pending | None:
        return self.pending.pop((node, track_id), None)

    def search(
        self,
        node: int,
        p_n: tuple[float, float, float],
        node_pos: dict[int, np.ndarray],
        node_q: dict[int, np.ndarray],
        free_ends: dict[int, tuple[Side, np.ndarray, np.ndarray]],
    ) -> tuple[int, Side] | None:
        """Fig. 6 first branch.  ``free_ends``: strut -> (free side, predicted node centre (3,),
        strut centre (3,)), all in the group's root frame; ``node_q``: q_Hr_N of fused nodes."""
        if node not in node_pos:
            return None
        d = quat.rotate(node_q[node], np.asarray(p_n))
        hits = []
        for sid, (side, centre, strut_c) in free_ends.items():
            if np.linalg.norm(centre - node_pos[node]) > self.search_radius:
                continue
            v = strut_c - node_pos[node]
            ang = math.acos(max(-1.0, min(1.0, float(d @ v / (np.linalg.norm(v) + 1e-12)))))
            if ang <= self.search_angle:
                hits.append((sid, side))
        self.searched += 1
        return hits[0] if len(hits) == 1 else None

    def open(
        self,
        now: float,
        node: int,
        track_id: int,
        p_n: tuple[float, float, float],
        q_h_n: tuple[float, float, float, float],
    ) -> Pending:
        """Record (or refresh) the open track ``(node, track_id)`` with its estimated strut axis
        ``z_est_h = R_h_n p_n`` from the latest report; sent at the next :meth:`round`."""
        key = (node, track_id)
        p = self.pending.get(key)
        if p is None:
            p = self.pending[key] = Pending(self._next_id, node, track_id, now)
            self._next_id += 1
        p.z_est_h = _rotate_unit(q_h_n, p_n)
        return p

    def due(self, now: float) -> bool:
        """Whether a round is due (open tracks, and the last round is old enough)."""
        return bool(self.pending) and now - self._last_round >= self.broadcast_interval

    def _request(
        self, part: list[Pending], items: dict[int, pm.IdentifyItem] | None = None
    ) -> pm.IdentifyRequest:
        """The request for ``part`` (its first track in the fields, the rest in ``more``);
        ``items``: the round's :class:`~protocol.messages.IdentifyItem` per request id, built
        once for every strut's requests (a validated item costs ~7 µs)."""
        head, more = part[0], part[1:]
        return pm.IdentifyRequest(
            request_id=head.request_id,
            node=pm.ModuleId.node(head.node),
            track_id=head.track_id,
            z_est_h=head.z_est_h,
            tolerance_rad=self.tolerance_rad,
            sides=int(pm.SideMask.BOTH),
            candidates=(),  # every receiver is a strut with a side not yet identified
            bit_rate_hz=self.bit_rate,
            frame_bits=self.frame_bits,
            more=tuple(_item(p) if items is None else items[p.request_id] for p in more),
        )

    def round(
        self, now: float, struts: list[int], encoding: Collection[int] = ()
    ) -> list[tuple[pm.ModuleId, pm.Message]]:
        """If due: one round of requests covering every open track, to each strut of ``struts``
        (alive, with a side not yet identified) and to each node with open tracks (its own).
        A strut of ``encoding`` (its last report says ``ENCODING``) is not sent the requests it
        is still answering (:meth:`answered`); a strut not encoding has no run any more."""
        if not self.due(now):
            return []
        self._last_round = now
        self.rounds += 1
        tracks = sorted(self.pending.values(), key=lambda p: (p.node, p.track_id))
        per = 1 + pm.MAX_MORE
        out: list[tuple[pm.ModuleId, pm.Message]] = []
        items = {p.request_id: _item(p) for p in tracks}
        shared = [self._request(part, items) for part in _chunks(tracks, per)]
        asks: list[tuple[pm.ModuleId, list[pm.IdentifyRequest]]] = []
        for s in struts:
            busy = self._answering(now, s) if s in encoding else set()
            if s not in encoding:
                self.stopped(s)
            if not busy:
                asks.append((pm.ModuleId.strut(s), shared))
                continue
            mine = [p for p in tracks if p.request_id not in busy]
            self.not_reasked += len(tracks) - len(mine)
            reqs = [self._request(c, items) for c in _chunks(mine, per)]
            asks.append((pm.ModuleId.strut(s), reqs))
        for i in range(len(shared)):  # chunk by chunk, every strut (the order of one request)
            out += [(dst, reqs[i]) for dst, reqs in asks if i < len(reqs)]
        for node in sorted({p.node for p in tracks}):
            mine = [p for p in tracks if p.node == node]
            out += [
                (pm.ModuleId.node(node), self._request(part, items)) for part in _chunks(mine, per)
            ]
        for p in tracks:
            p.last_sent = now
            p.sent += 1
            self.sent[p.request_id] = (p.node, p.track_id, now)
        if len(self.sent) > 4096:  # forget requests nobody can still be answering
            for rid in [r for r, v in self.sent.items() if now - v[2] > 300.0]:
                del self.sent[rid]
        self.broadcasts += len(tracks)
        self.datagrams += len(out)
        return out
