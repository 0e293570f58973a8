"""The StatusQuery / StateSnapshot exchange, both sides, sans-IO (SPEC.md section 5, 0x40/0x41).

:class:`SnapshotServer` (the coordinator's side) answers one :class:`StatusQuery` with a bounded
number of :class:`StateSnapshot` chunks:

* it keeps **one snapshot per client** (``SnapshotLimits.clients`` clients, least recently used
  evicted, each kept ``ttl_s``), packed greedily into chunks
  (:func:`~protocol.codec.snapshot_chunks`), under a random non-zero ``snapshot_id`` of that
  client's own; every chunk of it carries that id, whatever query it answers;
* a query that does not carry the id the server issued to that client (``snapshot_id`` 0, an
  expired or foreign id) is answered with **chunk 0 alone** (one datagram of at most 1,200
  bytes): the id in it is the proof that the client receives at its address, as QUIC's address
  validation.  The state is captured at most every ``rebuild_s`` for all clients together
  (clients asking within that time share the captured chunks, each under its own id), so no
  number of clients makes the server rebuild faster;
* a query carrying the issued id gets the chunks it lists (all if empty), at most
  ``per_query`` = 16 datagrams, in the order listed;
* a token bucket per client and one for all clients bound the datagrams per second.

So the answer to any single datagram is at most ``per_query`` datagrams of at most 1,200 bytes
(``SnapshotLimits.max_answer_bytes``), and at most one datagram unless the client proved its
address.

:class:`SnapshotCollector` (the client's side, ``freesn status``) merges the chunks of **one**
snapshot id, adopts a new id only from an answer to a query at least as recent as the one that
brought the current id, and asks for the missing chunks, at most ``MAX_LIST`` (64) per query, so a
query never raises :class:`~protocol.errors.InvalidField` however many are missing.
"""

from __future__ import annotations

import random
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import NamedTuple

from .codec import MAX_DATAGRAM, snapshot_chunks
from .messages import (
    MAX_LIST,
    BehaviourState,
    ModuleId,
    ModuleState,
    PoseRecord,
    StateSnapshot,
    StatusQuery,
    TopologyEdge,
)

__all__ = [
    "SnapshotCollector",
    "SnapshotContent",
    "SnapshotLimits",
    "SnapshotServer",
    "TokenBucket",
]


class SnapshotContent(NamedTuple):
    """What a snapshot holds (the coordinator's state at one instant)."""

    stamp_ns: int
    root: ModuleId | None
    modules: Sequence[ModuleState] = ()
    edges: Sequence[TopologyEdge] = ()
    poses: Sequence[PoseRecord] = ()
    drops: tuple[int, ...] = ()
    behaviours: Sequence[BehaviourState] = ()


@dataclass
class TokenBucket:
    """``burst`` tokens, refilled at ``rate`` per second (``now``: any monotonic seconds)."""

    rate: float
    burst: float
    tokens: float = -1.0
    t: float | None = None

    def take(self, now: float, n: int) -> int:
        """Take up to ``n`` whole tokens; returns how many were taken."""
        if self.t is None or self.tokens < 0:
            self.tokens, self.t = self.burst, now
        elif now > self.t:
            self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
            self.t = now
        k = max(0, min(n, int(self.tokens)))
        self.tokens -= k
        return k


@dataclass(frozen=True, slots=True)
class SnapshotLimits:
    """The bounds of :class:`SnapshotServer` (SPEC.md section 5, "Answer bound")."""

    #: datagrams answering one query that carries the client's issued snapshot id
    per_query: int = 16
    #: datagrams answering a query that does not (address not validated)
    first_answer: int = 1
    #: per client: burst and datagrams per second
    client_burst: int = 64
    client_rate: float = 512.0
    #: all clients together
    total_burst: int = 256
    total_rate: float = 2048.0
    #: snapshots kept (one per client), for how long, and the fastest rebuild per client
    clients: int = 16
    ttl_s: float = 10.0
    rebuild_s: float = 0.5

    @property
    def max_answer_bytes(self) -> int:
        """The most bytes sent in answer to one datagram."""
        return max(self.per_query, self.first_answer) * MAX_DATAGRAM


@dataclass
class _Client:
    snapshot_id: int
    chunks: list[StateSnapshot]
    built: float
    used: float
    bucket: TokenBucket


class SnapshotServer:
    """The coordinator's side (see the module docstring).  ``rng`` draws snapshot ids (default:
    the OS's generator, so that ids are unguessable)."""

    def __init__(
        self, limits: SnapshotLimits | None = None, rng: random.Random | None = None
    ) -> None:
        self.limits = limits or SnapshotLimits()
        self.rng = rng or random.SystemRandom()
        self._clients: OrderedDict[ModuleId, _Client] = OrderedDict()
        self._total = TokenBucket(self.limits.total_rate, self.limits.total_burst)
        self._shared: list[StateSnapshot] = []  # the last captured state, as chunks
        self._shared_at = -float("inf")
        self.built = 0
        self.answered = 0
        self.limited = 0

    def _new_id(self, old: int) -> int:
        while True:
            sid = self.rng.getrandbits(32)
            if sid and sid != old:
                return sid

    def answer(
        self,
        now: float,
        client: ModuleId,
        q: StatusQuery,
        build: Callable[[], SnapshotContent],
    ) -> list[StateSnapshot]:
        """The chunks answering ``q`` from ``client`` (possibly none: rate limited).
        ``build()`` is called only when a fresh snapshot is needed."""
        lim = self.limits
        c = self._clients.get(client)
        if c is not None and now - c.built > lim.ttl_s:
            del self._clients[client]
            c = None
        validated = c is not None and q.snapshot_id == c.snapshot_id
        if not validated:
            if c is None or now - c.built >= lim.rebuild_s:
                if not self._shared or now - self._shared_at >= lim.rebuild_s:
                    content = build()
                    self.built += 1
                    self._shared = snapshot_chunks(
                        query_id=q.query_id,
                        snapshot_id=1,  # each client's copy carries that client's id
                        stamp_ns=content.stamp_ns,
                        root=content.root,
                        modules=content.modules,
                        edges=content.edges,
                        poses=content.poses,
                        drops=content.drops,
                        behaviours=content.behaviours,
                    )
                    self._shared_at = now
                bucket = (
                    c.bucket if c is not None else TokenBucket(lim.client_rate, lim.client_burst)
                )
                sid = self._new_id(0 if c is None else c.snapshot_id)
                c = _Client(sid, self._shared, now, now, bucket)
                self._clients[client] = c
                while len(self._clients) > lim.clients:
                    self._clients.popitem(last=False)
            want = [0]
            cap = lim.first_answer
        else:
            assert c is not None
            count = len(c.chunks)
            seen: set[int] = set()
            want = []
            for k in q.chunks or range(count):
                if k < count and k not in seen:
                    seen.add(k)
                    want.append(k)
                    if len(want) >= lim.per_query:
                        break
            cap = lim.per_query
        assert c is not None
        c.used = now
        self._clients.move_to_end(client)
        n = min(len(want), cap)
        k = c.bucket.take(now, n)
        k = self._total.take(now, k)
        if k < n:
            self.limited += 1
        self.answered += 1
        qid, sid = q.query_id, c.snapshot_id
        return [replace(c.chunks[i], query_id=qid, snapshot_id=sid) for i in want[:k]]


@dataclass
class SnapshotCollector:
    """The client's side (see the module docstring): :meth:`query` makes the next query,
    :meth:`add` takes an answer, :attr:`done` / :meth:`merged` give the result."""

    #: chunks a query asks for that the server answers at once (``SnapshotLimits.per_query``)
    per_query: int = 16
    snapshot_id: int = 0
    count: int | None = None
    chunks: dict[int, StateSnapshot] = field(default_factory=dict)
    query_id: int = 0
    _adopted_by: int = 0
    _awaiting: set[int] = field(default_factory=set)
    #: answers discarded: another snapshot's late chunks, inconsistent counts, duplicates
    discarded: int = 0

    def missing(self) -> list[int]:
        if self.count is None:
            return []
        return [k for k in range(self.count) if k not in self.chunks]

    @property
    def done(self) -> bool:
        return self.count is not None and len(self.chunks) == self.count

    @property
    def awaiting(self) -> bool:
        """Chunks the last query should bring are still outstanding (else ask again now)."""
        return bool(self._awaiting)

    def query(self) -> StatusQuery:
        """The next query: the first ``MAX_LIST`` missing chunks of the current snapshot (none
        yet: a fresh one)."""
        self.query_id += 1
        missing = self.missing()[:MAX_LIST]
        self._awaiting = set(missing[: self.per_query]) if self.count is not None else {0}
        return StatusQuery(self.query_id, self.snapshot_id, tuple(missing))

    def add(self, m: StateSnapshot) -> bool:
        """Take one chunk; ``True`` if it was new and belongs to the snapshot being merged."""
        if m.snapshot_id != self.snapshot_id:
            if m.query_id < self._adopted_by:
                self.discarded += 1  # a late chunk of a snapshot given up on
                return False
            # the server answers a recent query with another snapshot: restart with it
            self.snapshot_id, self.count = m.snapshot_id, m.chunk_count
            self.chunks = {}
            self._adopted_by = m.query_id
            self._awaiting = set()
        elif m.chunk_count != self.count or m.chunk in self.chunks:
            self.discarded += 1
            return False
        self.chunks[m.chunk] = m
        self._awaiting.discard(m.chunk)
        return True

    def merged(self) -> SnapshotContent:
        """The records of every chunk, in chunk order (call when :attr:`done`)."""
        mods: list[ModuleState] = []
        edges: list[TopologyEdge] = []
        poses: list[PoseRecord] = []
        behaviours: list[BehaviourState] = []
        first = self.chunks[0] if self.chunks else None
        for k in sorted(self.chunks):
            c = self.chunks[k]
            mods += c.modules
            edges += c.edges
            poses += c.poses
            behaviours += c.behaviours
        if first is None:
            return SnapshotContent(0, None)
        return SnapshotContent(
            first.stamp_ns, first.root, mods, edges, poses, first.drops, behaviours
        )
