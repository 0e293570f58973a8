"""The asyncio shell of a FreeSN service (agent or coordinator) around its sans-IO core.

A core (:class:`~freesn_agent.node.NodeCore`, :class:`~freesn_agent.strut.StrutCore`,
:class:`~freesn_coordinator.core.CoordinatorCore`) takes ``now`` and messages and queues
``(destination, message)`` pairs; it never touches a socket or a clock.  :class:`ServiceShell`
is everything around it, written once for every service:

* **periodic loops** declared with :meth:`ServiceShell.every`, started by
  :meth:`~ServiceShell.start` in declaration order.  An iteration calls ``body(loop.time())``
  (the event loop's monotonic clock; the fake swarm runs the same code on a virtual-time loop),
  flushes the core's outbox and is called again at ``t0 + k * period`` (no drift; a timer
  callback of the event loop, not a task: :class:`_LoopRun`).  An exception of
  the loop's ``recover`` types is counted in ``loop_errors`` and handed to its ``on_error``; the
  next iteration runs as scheduled.  Any other exception ends that loop (the watchdog then stops
  pinging, so the service manager restarts the service) and is re-raised by
  :meth:`~ServiceShell.close`.  Overrun (an iteration ending more than one period late): with an
  ``on_overrun`` callback the missed cycles are skipped (the cadence restarts now) and the
  callback is called; without one the loop runs the missed iterations back to back;
* **the UDP endpoint**: :mod:`protocol.aio` over a :class:`protocol.link.Link` (signing, replay
  protection, liveness, reliable commands; the endpoint flushes the link's own
  ``datagrams_to_send`` after every receive, send and timer).  The shell flushes the *core's*
  outbox (:meth:`ServiceShell.outgoing`) after every loop iteration and every received message:
  each destination is resolved by :meth:`ServiceShell.route` into ``(receiver, address)``
  pairs, and every copy is signed for its *receiver's own id* (a broadcast destination becomes
  unicast copies, so the MAC binds the real receiver and a copy replayed to another module is
  ``misaddressed``); no address, or a message the link refuses (too large, a duplicate pending
  command id), counts in ``unroutable`` and is dropped.  Once the endpoint is closing the outbox
  is drained and discarded;
* **link events**: a :class:`~protocol.link.Received` goes to :meth:`ServiceShell.on_received`;
  if it returns an ack for a :class:`~protocol.messages.Command`, the command is acked through
  the link (so a retransmitted duplicate gets the same ack).  The other events go to
  :meth:`ServiceShell.on_link_event`;
* **the peer table** (SPEC.md section 4.3): ``peer_table`` (by default next to the epoch file
  when ``epoch`` came from :class:`~protocol.signing.EpochStore`) is loaded at start into the
  link's ``known_epochs``, written whenever the link says so (before a datagram that needs it is
  acted on) and, exactly, at close; so a datagram recorded before a restart of this service is
  refused after it.  The link's drops are logged (rate-limited summaries, :mod:`protocol.aio`);
* **systemd** (:mod:`freesn_agent.sdnotify`): ``READY=1`` once the socket is bound, ``WATCHDOG=1``
  every half ``WATCHDOG_USEC`` *only while every loop has completed an iteration since the last
  ping*, ``STOPPING=1`` on the way out;
* **lifecycle**: :meth:`~ServiceShell.start`, SIGTERM/SIGINT handlers calling
  :meth:`~ServiceShell.stop`, :meth:`~ServiceShell.wait` (until stopped, then close),
  :meth:`~ServiceShell.close` (STOPPING, cancel the loops, a last flush of the core's outbox,
  close the socket, :meth:`~ServiceShell.on_closed`), :meth:`~ServiceShell.stats`.

A service subclasses the shell, builds its core, declares its loops in ``__init__`` and
overrides the hooks :meth:`~ServiceShell.outgoing`, :meth:`~ServiceShell.route`,
:meth:`~ServiceShell.on_received`, :meth:`~ServiceShell.on_bound` and
:meth:`~ServiceShell.on_closed`.  The agent package never imports the coordinator.
"""

from __future__ import annotations

import asyncio
import logging
import os
import signal
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocol import messages as pm
from protocol.aio import Endpoint, open_endpoint
from protocol.errors import InvalidField
from protocol.faults import FaultConfig
from protocol.link import Event, Link, LinkConfig, Received
from protocol.signing import (
    BootEpoch,
    KeyRing,
    PeerRecord,
    PeerTableStore,
    SwarmKey,
    peer_table_path,
)
from protocol.transport import Transport

from .sdnotify import Notifier

log = logging.getLogger("freesn.service")

Addr = tuple[Any, ...]
Out = tuple[pm.ModuleId, pm.Message]
#: one copy of a message: the receiver's own (unicast) id and its address
Dest = tuple[pm.ModuleId, Addr]
Body = Callable[[float], None]
ErrorHandler = Callable[[str, Exception], None]


@dataclass(frozen=True, slots=True)
class LoopSpec:
    """A periodic loop declared by :meth:`ServiceShell.every`."""

    name: str
    period: float
    body: Body
    recover: tuple[type[Exception], ...] = ()
    on_error: ErrorHandler | None = None
    on_overrun: Callable[[], None] | None = None


class ServiceShell:
    """The asyncio side of one service: loops, UDP endpoint, core outbox flush, link events,
    sd_notify, signals, lifecycle.  ``name`` labels the ``READY`` status; ``me``, ``key``,
    ``epoch``, ``link_config`` make the :class:`~protocol.link.Link`; ``listen`` is the address
    to bind; ``faults`` (if active) puts the seeded fault injector under the socket;
    ``peer_table`` the file the link's peer table persists in (default: next to the epoch file
    if ``epoch`` is a :class:`~protocol.signing.BootEpoch`; ``False``: none)."""

    def __init__(
        self,
        name: str,
        me: pm.ModuleId,
        key: SwarmKey | KeyRing,
        epoch: int,
        listen: Addr,
        *,
        faults: FaultConfig | None = None,
        notifier: Notifier | None = None,
        link_config: LinkConfig | None = None,
        peer_table: str | os.PathLike[str] | bool | None = None,
    ) -> None:
        self.name = name
        self.me = me
        self.key = key
        self.epoch = epoch
        self.listen = listen
        self.faults = faults
        self.notifier = notifier or Notifier()
        self.link_config = link_config
        #: what carries the datagrams (protocol.transport; None: UDP), set before start()
        self.transport: Transport | None = None
        path: Path | None = None
        if peer_table is None and isinstance(epoch, BootEpoch):
            path = peer_table_path(epoch.path)
        elif peer_table is not None and not isinstance(peer_table, bool):
            path = Path(peer_table)
        self.peer_store = PeerTableStore(path) if path is not None else None
        self.endpoint: Endpoint | None = None
        #: core messages dropped: no address for the destination, or refused by the link
        self.unroutable = 0
        #: exceptions of a loop's ``recover`` types raised by its body
        self.loop_errors = 0
        self.loops: list[LoopSpec] = []
        self._tasks: list[asyncio.Task[None]] = []  # the watchdog
        self._runs: list[_LoopRun] = []  # the periodic loops, in declaration order
        self._alive: dict[str, bool] = {}
        self._stopped: asyncio.Event | None = None

    # ------------------------------------------------------------------ declared by a service
    def every(
        self,
        name: str,
        hz: float,
        body: Body,
        *,
        recover: tuple[type[Exception], ...] = (),
        on_error: ErrorHandler | None = None,
        on_overrun: Callable[[], None] | None = None,
    ) -> None:
        """Declare a loop calling ``body(now)`` at ``hz`` (before :meth:`start`, which starts
        the loops)."""
        if self._stopped is not None:
            raise RuntimeError(f"loop {name}: declared after start()")
        if not hz > 0:
            raise ValueError(f"loop {name}: rate must be positive, got {hz!r}")
        if any(s.name == name for s in self.loops):
            raise ValueError(f"loop {name}: declared twice")
        self.loops.append(LoopSpec(name, 1.0 / hz, body, recover, on_error, on_overrun))

    def outgoing(self) -> Iterable[Out]:
        """The core's queued ``(destination, message)`` pairs, removed from the core."""
        return ()

    def route(self, dst: pm.ModuleId) -> Sequence[Dest] | None:
        """The copies of a message for ``dst``: ``(receiver, address)`` pairs, each receiver a
        unicast id (``None``: unroutable, counted; an empty sequence: nobody to send it to, not
        counted).  Default: ``dst`` at its address in the link's peer table; a broadcast ``dst``
        goes to every alive peer of that kind (see :meth:`alive_copies`)."""
        assert self.endpoint is not None
        if dst.is_broadcast:
            return self.alive_copies(dst)
        addr = self.endpoint.link.peer_addr(dst)
        return None if addr is None else ((dst, addr),)

    def alive_copies(self, dst: pm.ModuleId) -> list[Dest]:
        """A broadcast ``dst`` as unicast copies: every alive peer it covers, at its address."""
        assert self.endpoint is not None
        return [
            (p.module, p.addr)
            for p in self.endpoint.link.peers()
            if p.alive and p.addr is not None and p.module.accepts(dst)
        ]

    def on_received(self, now: float, ev: Received) -> pm.CommandAck | None:
        """An authentic message; return the ack for a command (``None``: no ack yet)."""
        return None

    def on_link_event(self, now: float, ev: Event) -> None:
        """Any other link event (:class:`~protocol.link.PeerUp`, ``PeerDown``, command
        outcomes)."""

    def on_bound(self, now: float) -> None:
        """Called once the socket is bound, before ``READY=1`` and before the loops start."""

    def on_closed(self) -> None:
        """Called by :meth:`close` after the socket is closed (release devices here)."""

    # ------------------------------------------------------------------ lifecycle
    @property
    def now(self) -> float:
        return asyncio.get_running_loop().time()

    async def start(self) -> None:
        """Bind the socket, :meth:`on_bound`, ``READY=1``, start the loops and the watchdog.
        Raises ``OSError`` if ``listen`` cannot be bound."""
        loop = asyncio.get_running_loop()
        self._stopped = asyncio.Event()
        known: dict[pm.ModuleId, int | PeerRecord] = {}
        if self.peer_store is not None:
            for m, rec in self.peer_store.load().items():
                try:
                    known[pm.ModuleId.from_packed(m)] = rec
                except InvalidField:
                    continue  # an id no longer valid: forget it
        link = Link(
            self.me,
            self.key,
            self.epoch,
            config=self.link_config,
            now=loop.time(),
            known_epochs=known,
        )
        store = self.peer_store
        self.endpoint = await open_endpoint(
            link,
            self.listen,
            clock=loop.time,
            on_event=self._on_event,
            faults=self.faults,
            persist=None if store is None else store.save,
            name=self.name,
            transport=self.transport,
        )
        self.on_bound(loop.time())
        self.notifier.ready(f"{self.name} bound to {self.endpoint.local_addr}")
        log.info(
            "%s listening on %s (loops %s)",
            self.name,
            _fmt_addr(self.endpoint.local_addr),
            ", ".join(f"{s.name} {1.0 / s.period:g} Hz" for s in self.loops) or "none",
        )
        for spec in self.loops:
            self._alive[spec.name] = False
            self._runs.append(_LoopRun(self, spec, loop))
        iv = self.notifier.watchdog_interval
        if iv:
            self._tasks.append(asyncio.create_task(self._watchdog(iv)))

    def install_signal_handlers(self) -> None:
        """SIGTERM and SIGINT call :meth:`stop` (Unix event loops only)."""
        loop = asyncio.get_running_loop()
        for s in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(s, self.stop)

    def stop(self) -> None:
        """Ask :meth:`wait` to return (safe from a signal handler; no-op before start)."""
        if self._stopped is not None:
            self._stopped.set()

    async def wait(self) -> None:
        """Until :meth:`stop`, then :meth:`close`."""
        assert self._stopped is not None, "start() first"
        await self._stopped.wait()
        await self.close()

    async def close(self) -> None:
        """``STOPPING=1``, cancel the loops, flush the core's outbox one last time, close the
        socket, :meth:`on_closed`.  Re-raises the first exception that ended a loop."""
        self.notifier.stopping()
        for r in self._runs:
            r.cancel()
        for t in self._tasks:
            t.cancel()
        failure: BaseException | None = next((r.failure for r in self._runs if r.failure), None)
        self._runs.clear()
        for t in self._tasks:
            try:
                await t
            except asyncio.CancelledError:
                pass
            except Exception as exc:
                failure = failure or exc
        self._tasks.clear()
        self.flush()
        if self.endpoint is not None:
            self.endpoint.save(self.endpoint.clock(), exact=True)
            self.endpoint.close()
            await self.endpoint.wait_closed()
        self.on_closed()
        if failure is not None:
            raise failure

    def stats(self) -> dict[str, Any]:
        """The endpoint's counters (:meth:`protocol.aio.Endpoint.stats`) plus ``unroutable``
        and ``loop_errors``."""
        d: dict[str, Any] = self.endpoint.stats() if self.endpoint is not None else {}
        d["unroutable"] = self.unroutable
        d["loop_errors"] = self.loop_errors
        d["peer_table_saves"] = 0 if self.peer_store is None else self.peer_store.saves
        return d

    # ------------------------------------------------------------------ loops
    async def _watchdog(self, interval: float) -> None:
        stalled: list[str] = []
        while True:
            await asyncio.sleep(interval)
            if all(self._alive.values()):
                if stalled:
                    log.info(
                        "%s: loops running again (%s); watchdog pings resumed",
                        self.name,
                        ", ".join(stalled),
                    )
                    stalled = []
                self.notifier.watchdog()
                for k in self._alive:
                    self._alive[k] = False
            elif not stalled:  # once per stall, not every interval
                stalled = [k for k, v in self._alive.items() if not v]
                log.warning(
                    "%s: watchdog not pinged: loop %s made no iteration in %.1f s",
                    self.name,
                    ", ".join(stalled),
                    interval,
                )

    # ------------------------------------------------------------------ network
    def flush(self) -> None:
        """Send the core's outbox now (see the module docstring)."""
        ep = self.endpoint
        if ep is None or ep.closing:
            list(self.outgoing())  # nobody to send to: discard
            return
        for dst, msg in self.outgoing():
            copies = self.route(dst)
            if copies is None:
                self.unroutable += 1
                continue
            for to, addr in copies:
                if to.is_broadcast:  # never sign a copy for a broadcast id (SPEC section 3)
                    self.unroutable += 1
                    continue
                try:
                    ep.send(msg, addr, to)
                except ValueError:  # too large, or a duplicate pending command id
                    self.unroutable += 1

    def _on_event(self, ev: Event) -> None:
        if not isinstance(ev, Received):
            self.on_link_event(self.now, ev)
            self.flush()
            return
        ack = self.on_received(self.now, ev)
        if ack is not None and isinstance(ev.message, pm.Command) and self.endpoint is not None:
            self.endpoint.ack(ev, ack.status, ack.detail)
        self.flush()


class _LoopRun:
    """One running loop of a service (:meth:`ServiceShell.every`) on the event loop's timer
    callbacks: each iteration schedules the next with ``call_later`` — the arithmetic of
    ``asyncio.sleep`` (``delay = t0 + k * period - now``), so the same wake-up times — instead
    of a task awaiting a sleep, which costs a Task step and a Future per iteration (≈8 µs
    against ≈4 µs here; a fig9 × 10 worker runs ~7,700 loop iterations a second).  A body
    raising one of the loop's ``recover`` types is counted and handed to ``on_error``; any other
    exception ends this loop only (:attr:`failure`, re-raised by :meth:`ServiceShell.close`)."""

    __slots__ = ("_handle", "_loop", "_nxt", "_shell", "_spec", "failure")

    def __init__(
        self, shell: ServiceShell, spec: LoopSpec, loop: asyncio.AbstractEventLoop
    ) -> None:
        self._shell, self._spec, self._loop = shell, spec, loop
        self.failure: Exception | None = None
        self._nxt = loop.time()
        self._handle: asyncio.Handle | None = loop.call_soon(self._iterate)

    def cancel(self) -> None:
        if self._handle is not None:
            self._handle.cancel()
            self._handle = None

    def _iterate(self) -> None:
        spec, shell, loop = self._spec, self._shell, self._loop
        self._handle = None
        try:
            try:
                spec.body(loop.time())
            except spec.recover as exc:
                shell.loop_errors += 1
                if spec.on_error is not None:
                    spec.on_error(spec.name, exc)
            shell._alive[spec.name] = True
            shell.flush()
        except Exception as exc:  # ends the loop: say so now, not at SIGTERM
            log.error(
                "%s: loop %s ended: %s: %s; the watchdog stops pinging, so systemd "
                "restarts the service",
                shell.name,
                spec.name,
                type(exc).__name__,
                exc,
            )
            self.failure = exc
            return
        period = spec.period
        self._nxt += period
        delay = self._nxt - loop.time()
        if spec.on_overrun is not None and delay < -period:
            spec.on_overrun()  # skip the missed cycles
            self._nxt = loop.time()
            delay = 0.0
        if delay > 0.0:
            self._handle = loop.call_later(delay, self._iterate)
        else:  # due already: the next loop iteration, after the I/O ready now (as sleep(0))
            self._handle = loop.call_soon(self._iterate)


def _fmt_addr(addr: Any) -> str:
    """``host:port`` of a socket address (``[v6]:port`` for IPv6)."""
    if isinstance(addr, tuple) and len(addr) >= 2:
        host = str(addr[0])
        return f"[{host}]:{addr[1]}" if ":" in host else f"{host}:{addr[1]}"
    return str(addr)
