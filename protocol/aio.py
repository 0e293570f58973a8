"""Thin asyncio shell over :class:`protocol.link.Link`: one datagram transport, one timer, no
logic.

::

    link = Link(ModuleId.node(1), key, epoch)
    ep = await open_endpoint(link, ("127.0.0.1", 0))          # or on_event=callback
    ep.send(NodeReport(...), coord_addr, ModuleId.coordinator())
    ev = await ep.recv()                                     # Received / PeerUp / ...
    ep.close(); await ep.wait_closed()

Every received datagram goes through ``link.receive_datagram`` (which never raises); events go
to ``on_event`` if given (called synchronously in the event loop; an exception there is logged
and counted, never propagated into the transport) or else into a bounded queue (oldest event
dropped and counted when full).  After every receive, send and timer the link's outgoing
datagrams are flushed and the single ``loop.call_later`` timer re-armed at
``link.next_timer()``.  ICMP errors reported by ``error_received`` are counted.

``persist(table)``, if given, writes the link's peer table (``link.export_peers``, e.g. with
:meth:`protocol.signing.PeerTableStore.save`) whenever ``link.persist_due(now)`` after a
receive -- *before* the datagram's events are delivered, so nothing is acted on that a crash
could make acceptable again (SPEC.md section 4.3); an exception there is logged and counted
(``persist_errors``) and the write retried a second later.

Link statistics are logged (stdlib :mod:`logging`, logger ``protocol.aio``): never a line per
datagram, but one summary line of the drops by reason since the last one, at most every
``log_interval_s`` and only when they changed (WARNING when authentication failed or counters
were refused, INFO for the rest).

The datagrams travel over a :class:`protocol.transport.Transport`: UDP by default
(:class:`~protocol.transport.UdpTransport`, the socket's receive buffer raised to
``DEFAULT_RCVBUF``), or ``transport=ZenohTransport(...)`` (:mod:`protocol.transport_zenoh`)
carrying the same signed datagrams through Eclipse Zenoh.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from typing import Any, cast

from .faults import FaultConfig, FaultModel, FaultyTransport
from .link import Addr, Event, Link, Received
from .linkstate import LinkStats
from .messages import AckStatus, CommandAck, Message, ModuleId
from .signing import PeerRecord
from .transport import DatagramTransport, Transport, UdpTransport

log = logging.getLogger(__name__)

#: drop reasons worth a WARNING: forged, foreign-key or replayed traffic
SUSPICIOUS = frozenset(
    {"unsigned", "unknown_key", "bad_tag", "stale_epoch", "replay", "counter_jump"}
)


class DropLog:
    """Rate-limited summaries of a link's drops (sans-IO: :meth:`line` takes ``now`` and the
    stats and returns the text to log, or ``None``)."""

    def __init__(self, interval_s: float = 10.0) -> None:
        self.interval_s = interval_s
        self.next_at = -float("inf")
        self.last: dict[str, int] = {}
        self._last_total = 0

    def line(self, now: float, stats: LinkStats) -> tuple[int, str] | None:
        """``(logging level, text)`` if the drops changed since the last line and the interval
        passed; else ``None``."""
        if now < self.next_at or stats.dropped_total == self._last_total:
            return None  # (the total first: O(1) per datagram while nothing is dropped)
        self._last_total = stats.dropped_total
        cur = stats.dropped
        delta = {k: v - self.last.get(k, 0) for k, v in cur.items() if v != self.last.get(k, 0)}
        if not delta:
            return None
        self.last = dict(cur)
        self.next_at = now + self.interval_s
        level = logging.WARNING if SUSPICIOUS.intersection(delta) else logging.INFO
        parts = ", ".join(f"{k} +{v}" for k, v in delta.items())
        return level, (
            f"link dropped {sum(delta.values())} datagrams ({parts}); "
            f"{stats.dropped_total} of {stats.received} received since start"
        )


class Endpoint(asyncio.DatagramProtocol):
    """An open datagram endpoint driving a :class:`Link`; create it with :func:`open_endpoint`."""

    def __init__(
        self,
        link: Link,
        *,
        clock: Callable[[], float] = time.monotonic,
        on_event: Callable[[Event], None] | None = None,
        faults: FaultConfig | None = None,
        queue_size: int = 4096,
        persist: Callable[[dict[int, PeerRecord]], None] | None = None,
        log_interval_s: float = 10.0,
        name: str = "",
    ) -> None:
        self.link = link
        self.clock = clock
        self.on_event = on_event
        self.persist = persist
        self.persist_errors = 0
        self.drop_log = DropLog(log_interval_s)
        self.name = name or str(link.me)
        self.events: asyncio.Queue[Event] = asyncio.Queue(queue_size)
        self.fault_model = FaultModel(faults) if faults is not None and faults.active else None
        self.transport_errors = 0
        self.last_transport_error: Exception | None = None
        self.queue_overflow = 0
        self.callback_errors = 0
        self._transport: DatagramTransport | FaultyTransport | None = None
        self._timer: asyncio.TimerHandle | None = None
        self._timer_at: float | None = None
        self._closed: asyncio.Future[None] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    # ------------------------------------------------------------ DatagramProtocol

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        # CPython 3.11's selector datagram transport does not subclass DatagramTransport; any
        # transport of protocol.transport has its sendto/close/is_closing/get_extra_info
        tr = cast(DatagramTransport, transport)
        self._loop = asyncio.get_running_loop()
        self._closed = self._loop.create_future()
        self._transport = (
            FaultyTransport(cast(asyncio.DatagramTransport, tr), self.fault_model, self._loop)
            if self.fault_model is not None
            else tr
        )
        self._service()

    def datagram_received(self, data: bytes, addr: Addr) -> None:
        now = self.clock()
        events = self.link.receive_datagram(data, addr, now)
        if self.persist is not None and self.link.persist_due(now):
            self.save(now)
        self._deliver(events)
        self._service()
        if now >= self.drop_log.next_at:
            self._log_drops(now)

    def save(self, now: float, *, exact: bool = False) -> bool:
        """Write the peer table through ``persist`` now (``exact``: at a clean stop, see
        :meth:`Link.export_peers`); errors are logged and counted, never raised."""
        if self.persist is None:
            return False
        try:
            self.persist(self.link.export_peers(now, exact=exact))
        except Exception as exc:
            self.link.mark_unsaved()
            self.persist_errors += 1
            if self.persist_errors & (self.persist_errors - 1) == 0:  # 1, 2, 4, 8, ...
                log.error(
                    "%s: peer table not saved (%d failures): %s",
                    self.name,
                    self.persist_errors,
                    exc,
                )
            return False
        return True

    def _log_drops(self, now: float) -> None:
        got = self.drop_log.line(now, self.link.stats)
        if got is not None:
            log.log(got[0], "%s: %s", self.name, got[1])

    def error_received(self, exc: Exception) -> None:
        self.transport_errors += 1
        self.last_transport_error = exc

    def connection_lost(self, exc: Exception | None) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if self._closed is not None and not self._closed.done():
            self._closed.set_result(None)

    # ------------------------------------------------------------ API

    @property
    def local_addr(self) -> Addr:
        """The bound ``(host, port)``."""
        if self._transport is None:
            raise RuntimeError("endpoint is not open")
        addr: Addr = self._transport.get_extra_info("sockname")
        return addr

    @property
    def closing(self) -> bool:
        return self._transport is None or self._transport.is_closing()

    def send(self, msg: Message, addr: Addr, dst: ModuleId) -> Message:
        """:meth:`Link.send` and flush now; returns the message as sent (command id set)."""
        m = self.link.send(msg, addr, dst)
        self._service()
        return m

    def send_to(self, msg: Message, dst: ModuleId) -> Message:
        m = self.link.send_to(msg, dst)
        self._service()
        return m

    def ack(
        self, received: Received, status: AckStatus = AckStatus.OK, detail: str = ""
    ) -> CommandAck:
        a = self.link.ack(received, status, detail)
        self._service()
        return a

    def poke(self) -> None:
        """Flush and re-arm after changing the link directly (e.g. ``add_heartbeat``)."""
        self._service()

    async def recv(self) -> Event:
        """The next event (only when no ``on_event`` callback was given)."""
        return await self.events.get()

    def stats(self) -> dict[str, Any]:
        """Link counters plus transport errors, queue overflow and fault-injector counters."""
        d = self.link.stats.as_dict()
        d["transport_errors"] = self.transport_errors
        d["queue_overflow"] = self.queue_overflow
        d["callback_errors"] = self.callback_errors
        d["persist_errors"] = self.persist_errors
        if self.fault_model is not None:
            d["faults"] = self.fault_model.stats.as_dict()
        return d

    def close(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if self._transport is not None and not self._transport.is_closing():
            self._transport.close()

    async def wait_closed(self) -> None:
        if self._closed is not None:
            await self._closed

    # ------------------------------------------------------------ internals

    def _deliver(self, events: list[Event]) -> None:
        for ev in events:
            if self.on_event is not None:
                try:
                    self.on_event(ev)
                except Exception:
                    self.callback_errors += 1
                    log.exception("on_event callback failed for %s", type(ev).__name__)
                continue
            if self.events.full():
                self.events.get_nowait()
                self.queue_overflow += 1
            self.events.put_nowait(ev)

    def _flush(self) -> None:
        out = self.link.datagrams_to_send(self.clock())
        tr = self._transport
        if tr is None or tr.is_closing():
            return
        for data, addr in out:
            try:
                tr.sendto(data, addr)
            except OSError as exc:  # e.g. EHOSTUNREACH reported synchronously
                self.error_received(exc)

    def _service(self) -> None:
        self._flush()
        self._arm()

    def _arm(self) -> None:
        if self._loop is None or self.closing:
            return
        t = self.link.next_timer()
        if t is None:
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None
                self._timer_at = None
            return
        if self._timer is not None and self._timer_at is not None and self._timer_at <= t:
            return  # already armed at or before the deadline
        if self._timer is not None:
            self._timer.cancel()
        self._timer_at = t
        self._timer = self._loop.call_later(max(0.0, t - self.clock()), self._on_timer)

    def _on_timer(self) -> None:
        # asyncio runs a handle up to its clock resolution early, and ``call_later``'s
        # ``now + (t - now)`` can round below ``t``: fire the link at the deadline it asked for,
        # or a due-but-not-yet-due deadline re-arms at zero delay forever (a livelock on a
        # virtual clock, a busy spin on a real one).
        due = self._timer_at
        self._timer = None
        self._timer_at = None
        now = self.clock()
        if due is not None and due > now:
            now = due
        self._deliver(self.link.handle_timer(now))
        self._service()
        if now >= self.drop_log.next_at:
            self._log_drops(now)


async def open_endpoint(
    link: Link,
    local_addr: Addr = ("127.0.0.1", 0),
    *,
    clock: Callable[[], float] = time.monotonic,
    on_event: Callable[[Event], None] | None = None,
    faults: FaultConfig | None = None,
    queue_size: int = 4096,
    persist: Callable[[dict[int, PeerRecord]], None] | None = None,
    log_interval_s: float = 10.0,
    name: str = "",
    transport: Transport | None = None,
) -> Endpoint:
    """Open ``transport`` (default :class:`~protocol.transport.UdpTransport`: a UDP socket bound
    at ``local_addr``, port 0 = any free port) for ``link.me`` and return its endpoint.

    ``faults`` (if active) puts a seeded :class:`~protocol.faults.FaultyTransport` under the
    outgoing datagrams; ``persist`` writes the peer table (see the module docstring).  Raises
    ``OSError`` if the address cannot be bound.
    """
    proto = Endpoint(
        link,
        clock=clock,
        on_event=on_event,
        faults=faults,
        queue_size=queue_size,
        persist=persist,
        log_interval_s=log_interval_s,
        name=name,
    )
    await (transport or UdpTransport()).open(proto, local_addr, link.me)
    return proto
