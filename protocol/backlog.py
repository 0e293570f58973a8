"""What a receiver that fell behind its socket still processes (sans-IO; SPEC.md section 1.1).

A coordinator receiving from 1,000 modules takes ~22 k datagrams/s (a NodeReport or
StrutReport at 20 Hz and a Heartbeat every 0.5 s from each module).  When it is starved of CPU
it cannot verify and handle them all, and a socket left to overflow drops at random -- status
queries, command acks and identification answers as readily as reports.  Reading is cheap
(one ``recvfrom``) while handling is not (HMAC, msgpack, the core's bookkeeping), so the
transport reads everything and queues it here, and the queue keeps what is still worth
handling:

* every datagram whose type is not periodic state (commands, acks, Hellos, identification
  answers, status queries, anything from a CLIENT) in arrival order, delivered first;
* of each ``(source id, type)`` stream of periodic state (:data:`SHED_TYPES`: each report
  carries the module's whole current state, a heartbeat only liveness and health) only the
  newest datagram, kept at the place in the queue of the oldest one it superseded, so no
  stream is starved by its own newer reports.

The peek reads the plain header (:data:`protocol.codec.HEADER`: type at byte 3, packed source
id at bytes 6-7) and verifies nothing: a forged datagram can only displace an older one of the
same claimed sender while they wait, and is then refused by the receive path like any other.

Liveness (:attr:`Backlog.clock`): each datagram is queued with a lower bound of its arrival
time (the socket clock before the read that got it); every arrival before :attr:`clock` has
been handed on or superseded by a queued datagram of the same stream, so a receiver judging
silence at that clock never times out a module whose datagrams are waiting.
"""

from __future__ import annotations

import collections
from collections.abc import Iterable
from typing import Any

from .messages import Heartbeat, NodeReport, StrutReport

__all__ = ["SHED_TYPES", "Backlog", "shed_key"]

#: periodic state a newer datagram of the same sender and type supersedes
SHED_TYPES = frozenset({Heartbeat.TYPE, NodeReport.TYPE, StrutReport.TYPE})
_TYPE_AT, _SRC_AT = 3, 6  # byte offsets in the header (protocol.codec.HEADER)

Datagram = tuple[bytes, Any]


def shed_key(data: bytes, types: frozenset[int] = SHED_TYPES) -> int | None:
    """``(source id << 8) | type`` of a periodic-state datagram, else ``None``."""
    if len(data) > _SRC_AT + 1 and data[_TYPE_AT] in types:
        return (data[_SRC_AT] << 16) | (data[_SRC_AT + 1] << 8) | data[_TYPE_AT]
    return None


class Backlog:
    """Datagrams read and not yet handed on, superseded state shed (see the module docstring).

    ``max_other``: bound of the non-state queue (beyond it the oldest are dropped and counted in
    :attr:`dropped`); the state streams are bounded by the number of senders."""

    def __init__(self, max_other: int = 8192, types: frozenset[int] = SHED_TYPES) -> None:
        if max_other < 1:
            raise ValueError("Backlog: max_other must be >= 1")
        self.types = types
        self.max_other = max_other
        self._other: collections.deque[tuple[Datagram, float]] = collections.deque()
        #: stream key -> (newest datagram, lower bound of the arrival of the oldest it replaced)
        #: (an OrderedDict: taking from the front of a plain dict is O(n) after deletions)
        self._state: collections.OrderedDict[int, tuple[Datagram, float]] = (
            collections.OrderedDict()
        )
        #: datagrams superseded by a newer one of their stream (state) or over ``max_other``
        self.shed = 0
        self.dropped = 0

    def __len__(self) -> int:
        return len(self._other) + len(self._state)

    def add(self, datagrams: Iterable[Datagram], lo: float) -> None:
        """Queue datagrams read together, oldest first, that arrived no earlier than ``lo``."""
        state, other, types = self._state, self._other, self.types
        for d in datagrams:
            k = shed_key(d[0], types)
            if k is None:
                other.append((d, lo))
                if len(other) > self.max_other:
                    other.popleft()
                    self.dropped += 1
                continue
            old = state.get(k)
            if old is None:
                state[k] = (d, lo)
            else:  # newest content, the oldest place (and arrival bound)
                state[k] = (d, old[1])
                self.shed += 1

    def take(self, n: int) -> list[Datagram]:
        """Up to ``n`` datagrams to hand on: the non-state queue first, then the state streams
        in the order they started waiting."""
        out: list[Datagram] = []
        other = self._other
        while other and len(out) < n:
            out.append(other.popleft()[0])
        state = self._state
        while state and len(out) < n:
            out.append(state.popitem(last=False)[1][0])
        return out

    @property
    def clock(self) -> float | None:
        """Every arrival before this time has been handed on or superseded by a queued one
        (``None`` when empty)."""
        t = [q[0][1] for q in (self._other,) if q]
        if self._state:
            t.append(next(iter(self._state.values()))[1])
        return min(t) if t else None
