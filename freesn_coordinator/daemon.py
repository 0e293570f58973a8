"""The coordinator service: :class:`~freesn_coordinator.core.CoordinatorCore` in the shared
asyncio shell (:class:`freesn_agent.service.ServiceShell`: UDP endpoint, outbox flush, link
events, systemd notify/watchdog, signals, lifecycle).

It declares one loop, the core's ``tick`` (liveness, identification rounds, fusion) at
``tick_hz``; an exception in ``tick`` ends the loop (no ``recover`` types), so the watchdog stops
pinging; ticks missed under overload are skipped, not run back to back.

Overload (issue 16): when the coordinator cannot keep up with what its socket receives, it
degrades instead of cascading.  The UDP transport measures how far the reader is behind its
socket (:meth:`protocol.transport.UdpTransport.receive_lag`: the kernel arrival time of the
newest datagram read, frozen while the kernel drops at the full socket); every tick hands that
lag to the link (``Link.receive_lag``) and to the
core (``tick(now, lag=...)``), so liveness is judged on the arrivals read and no module whose
datagrams wait unread is timed out (no detach, no re-identification traffic that would keep it
behind).  The transport reads its socket empty at every wake-up into a
:class:`protocol.backlog.Backlog`, which keeps every command, ack, Hello, identification answer
and status query (handed on first) but only the newest report and heartbeat of each module, and
hands it on one batch per turn of the event loop: the work shed is the per-report bookkeeping
of superseded reports; the tick (fusion, identification) runs between batches and status
queries are neither dropped by a full socket nor queued behind reports.

Received messages go to :meth:`CoordinatorCore.on_message` with the sender's boot
epoch; a command sent to the coordinator is acked UNSUPPORTED.

Destinations: a unicast module is sent to the address its datagrams come from (the link's peer
table, which moves only on a datagram that advances the module's counter); a broadcast
(``BitStreamStop`` to every strut, say) becomes one unicast copy per alive module of that kind,
each signed for that module's own id, so the MAC binds the receiver.  The coordinator heartbeats
every module it hears from (SPEC.md section 5: C -> N,S every 0.5 s), so an agent notices a lost
coordinator and a stale address of the coordinator is corrected within one heartbeat.

Logging (logger ``freesn.coordinator``): the core's events (:attr:`CoordinatorCore.events`:
modules up and down, identification results, connectors leaving, refused edges) are forwarded as
one INFO line each after every tick and received message (``t=`` seconds since the socket was
bound); a fusion failure is one WARNING (then
one line per further failure only when its text changes); the first fusion after failures says
it recovered; a tick arriving more than three periods late is an overload WARNING (rate-limited).

Bind address: ``listen`` defaults to ``127.0.0.1:7600`` (nothing outside the laptop reaches it);
a deployment binds the address of the swarm's WiFi interface, not the wildcard (SPEC.md,
Security considerations).  The peer table persists next to the epoch file (SPEC.md section 4.3).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

from freesn_agent.device_log import RateLimited
from freesn_agent.sdnotify import Notifier
from freesn_agent.service import Dest, ServiceShell
from protocol import messages as pm
from protocol.faults import FaultConfig
from protocol.link import CommandAcked, CommandFailed, Event, PeerDown, PeerUp, Received
from protocol.signing import KeyRing, SwarmKey
from protocol.transport import Transport, UdpTransport

from .core import CoordinatorCore, Out

log = logging.getLogger("freesn.coordinator")

#: peers the coordinator heartbeats (modules; clients only ask)
_MODULES = (pm.ModuleKind.NODE, pm.ModuleKind.STRUT)


class CoordinatorService(ServiceShell):
    """Runs the coordinator on ``listen`` (``core`` defaults to a :class:`CoordinatorCore`
    with default settings) over ``transport`` (default: UDP that sheds superseded reports while
    behind, see the module docstring; a :class:`~protocol.transport_zenoh.ZenohTransport` for
    Zenoh)."""

    def __init__(
        self,
        key: SwarmKey | KeyRing,
        epoch: int,
        listen: tuple[str, int] = ("127.0.0.1", 7600),
        *,
        core: CoordinatorCore | None = None,
        faults: FaultConfig | None = None,
        notifier: Notifier | None = None,
        tick_hz: float = 20.0,
        peer_table: str | bool | None = None,
        transport: Transport | None = None,
    ) -> None:
        self.core = core or CoordinatorCore()
        super().__init__(
            "coordinator",
            self.core.me,
            key,
            epoch,
            listen,
            faults=faults,
            notifier=notifier,
            peer_table=peer_table,
        )
        self.transport = transport if transport is not None else UdpTransport(shed=True, batch=128)
        self.tick_hz = tick_hz
        #: how far behind its socket the coordinator was at the last tick, and at worst (s)
        self.receive_lag = 0.0
        self.max_receive_lag = 0.0
        #: ticks skipped because the loop was more than a period late
        self.ticks_skipped = 0
        #: observers (freesn_coordinator.record.Recorder): ``received(now, ev)`` with every
        #: authentic message before the core sees it, ``ticked(now)`` after every core tick
        self.observers: list[Any] = []
        self._last_event: tuple[float, str] | None = None
        self._fusion_errors = 0
        self._fusion_runs = 0
        self._fusion_error_text = ""
        self._last_tick: float | None = None
        self._t_bound = 0.0  # the event times logged are seconds since the socket was bound
        self._late = RateLimited(log)
        self.every("tick", tick_hz, self._tick, on_overrun=self._skipped)

    def _skipped(self) -> None:
        self.ticks_skipped += 1

    def _tick(self, now: float) -> None:
        period = 1.0 / self.tick_hz
        lag_of = getattr(self.transport, "receive_lag", None)
        lag = float(lag_of(now)) if lag_of is not None else 0.0
        self.receive_lag = lag
        self.max_receive_lag = max(self.max_receive_lag, lag)
        if self.endpoint is not None:
            self.endpoint.link.receive_lag = lag
        if self._last_tick is not None and now - self._last_tick > 3.0 * period:
            self._late.hit(
                now,
                "coordinator cannot keep its %g Hz tick: %.2f s between ticks, %.2f s behind "
                "its socket (overload: superseded reports are shed, liveness is judged on the "
                "arrivals read)",
                self.tick_hz,
                now - self._last_tick,
                lag,
            )
        self._last_tick = now
        self.core.tick(now, lag=lag)
        for o in self.observers:
            o.ticked(now)
        self.forward_events()
        self._log_fusion()

    def forward_events(self) -> int:
        """Log the core's events not logged yet (one INFO line each); returns how many.  The
        core keeps its last 200 events: the newest one already logged is found by identity."""
        ev = self.core.events
        if not ev or ev[-1] is self._last_event:
            return 0
        k = len(ev)
        while k > 0 and ev[k - 1] is not self._last_event:
            k -= 1
        for t, text in ev[k:]:
            log.info("%s (t=%.2f s)", text, t - self._t_bound)
        self._last_event = ev[-1]
        return len(ev) - k

    def _log_fusion(self) -> None:
        core = self.core
        n = core.fusion_errors
        if n > self._fusion_errors:
            text = core.last_fusion_error
            if text != self._fusion_error_text:
                log.warning("fusion failed (%d failures in all): %s", n, text)
            self._fusion_error_text = text
        elif self._fusion_error_text and core.fusion_runs > self._fusion_runs:
            log.info("fusion recovered (%d runs, %d failures in all)", core.fusion_runs, n)
            self._fusion_error_text = ""
        self._fusion_errors = n
        self._fusion_runs = core.fusion_runs

    def outgoing(self) -> list[Out]:
        return self.core.drain()

    def on_bound(self, now: float) -> None:
        self._t_bound = now
        assert self.endpoint is not None
        self.endpoint.link.set_health(pm.Health(pm.HealthStatus.OK))
        # the link checks peer liveness on its own timer: it asks the transport how far
        # behind it is then (right after a stall that timer may run before the next tick)
        self.endpoint.link.lag_source = getattr(self.transport, "receive_lag", None)

    def route(self, dst: pm.ModuleId) -> Sequence[Dest] | None:
        assert self.endpoint is not None
        link = self.endpoint.link
        if dst.is_broadcast:
            return [
                (p.module, p.addr)
                for p in link.peers()
                if p.addr is not None
                and p.module.accepts(dst)
                and self.core.registry.is_alive(p.module)
            ]
        addr = link.peer_addr(dst)
        return None if addr is None else ((dst, addr),)

    def on_received(self, now: float, ev: Received) -> pm.CommandAck | None:
        for o in self.observers:
            o.received(now, ev)
        if isinstance(ev.message, pm.StatusQuery) and self.endpoint is not None:
            self.core.link_drops = self.endpoint.link.drops()
        ack = self.core.on_message(now, ev.src, ev.message, ev.epoch)
        self.forward_events()
        return ack

    def on_link_event(self, now: float, ev: Event) -> None:
        assert self.endpoint is not None
        link = self.endpoint.link
        if isinstance(ev, PeerUp) and ev.peer.kind in _MODULES:
            link.add_heartbeat(ev.peer)  # at wherever its authentic datagrams come from
            self.endpoint.poke()
        elif isinstance(ev, PeerDown):
            link.remove_heartbeat(ev.peer)
        elif isinstance(ev, CommandAcked | CommandFailed):  # the behaviour runner's commands
            ack = ev.ack if isinstance(ev, CommandAcked) else None
            self.core.on_command_result(now, ev.peer, ev.command.command_id, ack)
