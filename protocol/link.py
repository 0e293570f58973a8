"""Sans-IO link core: authentication, replay protection, liveness, heartbeats, reliable commands.

No sockets, no clocks: every entry point takes ``now`` (seconds of a monotonic clock, float) and
data, and returns data (as h11 / aioquic do).  The asyncio shell is :mod:`protocol.aio`.

::

    link = Link(ModuleId.strut(3), key, epoch=EpochStore(path).next_epoch(), now=t)
    link.add_heartbeat(ModuleId.coordinator(), ("127.0.0.1", 7600))
    link.send(StrutReport(...), ("127.0.0.1", 7600), ModuleId.coordinator())
    for data, addr in link.datagrams_to_send(t):       # hand these to the transport
        sock.sendto(data, addr)
    for ev in link.receive_datagram(data, addr, t):    # never raises
        ...                                            # Received / PeerUp / PeerDown / ...
    t_next = link.next_timer()                         # call handle_timer(t) at or after it

Receive pipeline (first failure counts ``stats.dropped[reason]`` and drops the datagram):
length/magic/version/SIGNED flag -> key id and HMAC tag -> header ids and addressing -> epoch,
replay window and counter-jump bound -> msgpack payload and field validation -> record counter,
update the peer (liveness; the address only when the datagram advanced the sender's counter, so
a replay inside the window never redirects traffic) -> dispatch.  Nothing updates state before
the tag verified.

First contact (a sender with no window yet): any epoch of a module, but a CLIENT's epoch must not
be older than this link's own (a client's epoch is its start time: a query recorded before this
receiver booted is refused).  Persistence (SPEC.md section 4.3): ``known_epochs`` restores a saved
peer table; :meth:`Link.persist_due` says when the table must be written (before acting on the
datagram just received, when a counter passed the reserved limit; else once a second while it
changed) and :meth:`Link.export_peers` gives it, reserving counters ahead.

Commands (:class:`~protocol.messages.Command` subclasses) are reliable: the sender keeps each one
until the matching :class:`~protocol.messages.CommandAck` arrives, re-sending it (as a fresh
datagram with a new counter, same ``command_id``) with exponential back-off, and reports
:class:`CommandAcked` or :class:`CommandFailed`.  The receiver delivers a command once; a
duplicate (retransmission) is not delivered again but answered with the cached ack (or ignored
while the application has not acked yet).
"""

from __future__ import annotations

import heapq
from collections.abc import Callable, Iterable, Mapping
from dataclasses import replace

from .codec import decode_payload, parse_frame, sign_payload, signable_payload
from .errors import Malformed, Misaddressed, ProtocolError, StaleEpoch
from .linkstate import (
    Addr,
    CommandAcked,
    CommandFailed,
    Event,
    LinkConfig,
    LinkStats,
    Peer,
    PeerDown,
    PeerUp,
    Received,
    _Pending,
)
from .messages import (
    ALL,
    AckStatus,
    Command,
    CommandAck,
    Health,
    HealthStatus,
    Heartbeat,
    Message,
    ModuleId,
    ModuleKind,
)
from .signing import COUNTER_JUMP_BASE, KeyRing, PeerRecord, ReplayWindow, SwarmKey, as_keyring

__all__ = [
    "PERSIST_PERIOD_S",
    "RESERVE_MIN",
    "Addr",
    "CommandAcked",
    "CommandFailed",
    "Event",
    "Link",
    "LinkConfig",
    "LinkStats",
    "Peer",
    "PeerDown",
    "PeerUp",
    "Received",
]

#: how often a changed peer table is written (s), and the smallest counter reservation a save
#: makes per peer (a peer's reservation covers twice its counter rate over this period)
PERSIST_PERIOD_S = 1.0
RESERVE_MIN = 256
U32_MAX = 0xFFFF_FFFF
#: message types the link itself looks into (commands too, by ``isinstance``)
_LINK_TYPES = frozenset({Heartbeat, CommandAck})


class Link:
    """The protocol state of one module (sans-IO).

    Parameters: ``me`` this module's id; ``key`` the swarm key (or a :class:`KeyRing`: send with
    its first key, accept all); ``epoch`` this boot's epoch (:class:`~protocol.signing.EpochStore`
    or :func:`~protocol.signing.wall_clock_epoch`); ``now`` the current monotonic time;
    ``known_epochs`` a persisted peer table, ``{peer: epoch}`` or ``{peer: PeerRecord}`` (older
    epochs of those peers are refused even on first contact; with a record, so are counters up
    to its ``counter`` in its epoch).
    """

    def __init__(
        self,
        me: ModuleId,
        key: SwarmKey | KeyRing,
        epoch: int,
        *,
        config: LinkConfig | None = None,
        now: float = 0.0,
        known_epochs: Mapping[ModuleId, int | PeerRecord] | None = None,
    ) -> None:
        if me.is_broadcast:
            raise ValueError("a link's own id cannot be a broadcast id")
        if not isinstance(epoch, int) or isinstance(epoch, bool) or not 0 <= epoch <= U32_MAX:
            raise ValueError(f"epoch must be a u32, got {epoch!r}")
        self.me = me
        self._me_packed = me.packed
        self._kind_all = ModuleId(me.kind, ALL).packed
        self.epoch = int(epoch)
        self.config = config or LinkConfig()
        self.stats = LinkStats()
        self.health = Health(HealthStatus.STARTING)
        self._keys = as_keyring(key)
        self._send_key = self._keys.send_key
        #: the destinations this link accepts, by packed id (SPEC.md section 3)
        self._dst_ids = {
            self._me_packed: me,
            self._kind_all: ModuleId(me.kind, ALL),
            0xFFFF: ModuleId.broadcast(),
        }
        #: the same peers as ``_peers``, by packed id (the receive path's lookup)
        self._by_packed: dict[int, Peer] = {}
        self._start = now
        self._now = now
        self._counter = 0
        self._next_cid = 1
        self._outbox: list[tuple[bytes, Addr]] = []
        self._packed_msg: Message | None = None  # the last message packed, and its payload
        self._packed_payload = b""
        self._peers: dict[ModuleId, Peer] = {}
        self._pending: dict[tuple[ModuleId, int], _Pending] = {}
        self._unarmed: list[_Pending] = []  # queued commands whose clock starts at the flush
        self._hb_targets: dict[ModuleId, Addr | None] = {}
        self._hb_deadline = now
        self._live_deadline: float | None = None  # <= the earliest alive peer's timeout
        self._lag = 0.0  # see receive_lag
        #: where the lag comes from when the liveness deadline is checked, ``lag_source(now)``
        #: (the shell's transport, e.g. ``UdpTransport.receive_lag``): fresh at that moment,
        #: not as last set (the timer can run before the shell's next update, right after a
        #: stall); ``None``: :attr:`receive_lag` as set
        self.lag_source: Callable[[float], float] | None = None
        # retransmission deadlines (deadline, seq, command key), a heap; an entry whose
        # command was acked or re-armed since is stale and skipped (O(log n) per command)
        self._rt_heap: list[tuple[float, int, tuple[ModuleId, int]]] = []
        self._rt_seq = 0
        self._save_forced = False  # a counter passed its persisted limit: save before acting
        self._table_changed = False
        self._last_save = now
        for m, e in (known_epochs or {}).items():
            rec = e if isinstance(e, PeerRecord) else PeerRecord(int(e))
            w = ReplayWindow(
                rec.epoch, self.config.replay_window, top=rec.counter, t_top=now - rec.age_s
            )
            p = Peer(m, w, limit=rec.counter, saved_top=rec.counter, t_saved=now)
            self._peers[m] = self._by_packed[m.packed] = p

    # ------------------------------------------------------------------ sending

    def _emit(self, msg: Message, addr: Addr, dst: ModuleId) -> None:
        # a message sent to several receivers in a row (a node's report to the coordinator and
        # its struts, a heartbeat or an identification request to many) is packed once: messages
        # are immutable, and the cache holds the message, so ``is`` cannot see a recycled id
        if msg is not self._packed_msg:
            self._packed_payload = signable_payload(msg)
            self._packed_msg = msg
        data = sign_payload(
            msg.TYPE,
            self._packed_payload,
            self._me_packed,
            dst.packed,
            self.epoch,
            self._counter,
            self._send_key,
        )
        self._counter += 1
        self._outbox.append((data, addr))

    def send(self, msg: Message, addr: Addr, dst: ModuleId) -> Message:
        """Queue ``msg`` for ``dst`` at ``addr`` and return the message as sent.

        A :class:`Command` with ``command_id == 0`` gets the next id of this link; commands are
        retransmitted until acked (see the module docstring) and need a unicast ``dst``.
        Raises :class:`~protocol.errors.MessageTooLarge` (nothing queued) if it cannot fit.
        """
        if isinstance(msg, Command):
            if dst.is_broadcast:
                raise ValueError("commands need a unicast destination (acks are per peer)")
            if msg.command_id == 0:
                msg = replace(msg, command_id=self._next_cid)
            self._next_cid = max(self._next_cid, msg.command_id + 1)
            key = (dst, msg.command_id)
            if key in self._pending:
                raise ValueError(f"command {msg.command_id} to {dst} is already pending")
            self._emit(msg, addr, dst)
            p = self._pending[key] = _Pending(msg, dst, addr, 1)
            self._unarmed.append(p)
            self.stats.commands_sent += 1
            return msg
        self._emit(msg, addr, dst)
        return msg

    def send_to(self, msg: Message, dst: ModuleId) -> Message:
        """:meth:`send` to the address ``dst`` last sent from; ``LookupError`` if unknown."""
        addr = self.peer_addr(dst)
        if addr is None:
            raise LookupError(f"no known address for {dst}")
        return self.send(msg, addr, dst)

    def ack(
        self, received: Received, status: AckStatus = AckStatus.OK, detail: str = ""
    ) -> CommandAck:
        """Acknowledge a delivered command; duplicates of it will get this same ack."""
        cmd = received.message
        if not isinstance(cmd, Command):
            raise ValueError("ack() needs a Received event carrying a Command")
        ack = CommandAck(cmd.command_id, status, detail)
        peer = self._peers.get(received.src)
        if peer is not None and peer.epoch == received.epoch:
            peer.acks[cmd.command_id] = ack
        self._emit(ack, received.addr, received.src)
        return ack

    def add_heartbeat(self, dst: ModuleId, addr: Addr | None = None) -> None:
        """Send a :class:`Heartbeat` to ``dst`` every ``heartbeat_interval_s`` (first one at the
        next :meth:`handle_timer`), at ``addr`` or (``None``) wherever ``dst``'s authentic
        datagrams come from (skipped while that is unknown)."""
        if not self._hb_targets:
            self._hb_deadline = self._now
        self._hb_targets[dst] = addr

    def remove_heartbeat(self, dst: ModuleId) -> None:
        self._hb_targets.pop(dst, None)

    def set_health(self, health: Health) -> None:
        """The health carried by the following heartbeats."""
        self.health = health

    def cancel_command(self, dst: ModuleId, command_id: int) -> bool:
        """Stop retransmitting a pending command; returns whether it was pending."""
        return self._pending.pop((dst, command_id), None) is not None

    def datagrams_to_send(self, now: float) -> list[tuple[bytes, Addr]]:
        """Everything queued since the last call, as ``(datagram, addr)``; the caller sends them
        in order (starts the retransmission clock of new commands)."""
        self._now = now
        if self._unarmed:
            for p in self._unarmed:
                if p.deadline is None:
                    p.first_sent = now
                    p.deadline = now + self.config.command_rto_s
                    self._arm_retransmit(p)
            self._unarmed = []
        out, self._outbox = self._outbox, []
        st = self.stats
        st.sent += len(out)
        n = 0
        by_type = st.sent_by_type
        for d, _ in out:
            n += len(d)
            k = d[3] << 4 | d[8] >> 4  # type byte, destination kind (SPEC.md section 2)
            by_type[k] = by_type.get(k, 0) + 1
        st.sent_bytes += n
        return out

    # ------------------------------------------------------------------ timers

    @property
    def timers(self) -> dict[str, float]:
        """Named deadlines currently armed (absolute ``now`` values)."""
        t: dict[str, float] = {}
        if self._hb_targets:
            t["heartbeat"] = self._hb_deadline
        heap = self._rt_heap
        while heap and not self._rt_live(heap[0]):
            heapq.heappop(heap)
        if heap:
            t["retransmit"] = heap[0][0]
        if self._live_deadline is not None:
            t["liveness"] = self._live_deadline
        return t

    def _arm_retransmit(self, p: _Pending) -> None:
        assert p.deadline is not None
        self._rt_seq += 1
        heapq.heappush(self._rt_heap, (p.deadline, self._rt_seq, (p.dst, p.command.command_id)))

    def _rt_live(self, entry: tuple[float, int, tuple[ModuleId, int]]) -> bool:
        p = self._pending.get(entry[2])
        return p is not None and p.deadline == entry[0]

    @property
    def receive_lag(self) -> float:
        """How far (s) the receiver is behind its transport: datagrams waiting unread (the shell
        sets it, e.g. from :meth:`protocol.transport.UdpTransport.receive_lag`).  A peer times
        out only when silent for ``peer_timeout_s`` on the clock of the arrivals read,
        ``now - receive_lag``, so a peer whose datagrams wait unread stays alive."""
        return self._lag

    @receive_lag.setter
    def receive_lag(self, lag: float) -> None:
        lag = max(0.0, float(lag))
        if self._live_deadline is not None:  # the deadline moves with the lag
            self._live_deadline += lag - self._lag
        self._lag = lag

    def next_timer(self) -> float | None:
        """The earliest armed deadline, or ``None``; call :meth:`handle_timer` when it passed.

        The liveness deadline is a lower bound (kept O(1) per datagram), so a timer may fire with
        nothing to do; it is recomputed exactly then."""
        t = self.timers
        return min(t.values()) if t else None

    def handle_timer(self, now: float) -> list[Event]:
        """Fire every deadline <= ``now``: heartbeats, retransmissions, peer timeouts."""
        cfg = self.config
        self._now = now
        events: list[Event] = []
        if self._hb_targets and now >= self._hb_deadline:
            hb = Heartbeat(max(0.0, now - self._start), self.health, self.drops())
            for dst, addr in self._hb_targets.items():
                to = addr if addr is not None else self.peer_addr(dst)
                if to is None:
                    continue
                self._emit(hb, to, dst)
                self.stats.heartbeats_sent += 1
            nxt = self._hb_deadline + cfg.heartbeat_interval_s
            self._hb_deadline = nxt if nxt > now else now + cfg.heartbeat_interval_s
        heap, due = self._rt_heap, []
        while heap and heap[0][0] <= now:
            entry = heapq.heappop(heap)
            if self._rt_live(entry):
                due.append((entry[2], self._pending[entry[2]]))
        for key, p in due:
            if p.tries >= cfg.command_max_tries:
                del self._pending[key]
                self.stats.commands_failed += 1
                events.append(CommandFailed(p.dst, p.command, p.tries))
                continue
            self._emit(p.command, p.addr, p.dst)
            p.tries += 1
            self.stats.retransmits += 1
            rto = min(
                cfg.command_rto_s * cfg.command_backoff ** (p.tries - 1), cfg.command_rto_max_s
            )
            p.deadline = now + rto
            self._arm_retransmit(p)
        if self._live_deadline is not None and now >= self._live_deadline:
            oldest: float | None = None
            if self.lag_source is not None:
                self.receive_lag = self.lag_source(now)
            lag = self._lag
            for peer in self._peers.values():
                if not peer.alive:
                    continue
                # the same expression as the deadline below: ``now - last_seen >= timeout``
                # can be False while ``last_seen + timeout <= now`` (rounding), which would
                # re-arm the timer at ``now`` forever
                if now >= peer.last_seen + cfg.peer_timeout_s + lag:
                    peer.alive = False
                    self.stats.peers_down += 1
                    events.append(PeerDown(peer.module, peer.last_seen))
                elif oldest is None or peer.last_seen < oldest:
                    oldest = peer.last_seen
            # a lower bound of the next timeout: later datagrams only push real deadlines out,
            # so next_timer() stays O(1) per datagram instead of a scan of every peer
            self._live_deadline = None if oldest is None else oldest + cfg.peer_timeout_s + lag
        return events

    # ------------------------------------------------------------------ receiving

    def receive_datagram(
        self, data: bytes | bytearray | memoryview, addr: Addr, now: float
    ) -> list[Event]:
        """Process one received datagram; never raises.  Anything refused is counted in
        ``stats.dropped[reason]`` and yields ``[]``."""
        st = self.stats
        st.received += 1
        self._now = now
        try:
            st.received_bytes += len(data)
            f = parse_frame(data)
            self._keys.verify(f.key_id, f.signed, f.tag)
            if f.src == self._me_packed:
                raise Misaddressed("datagram claims to come from this module (reflected)")
            dst = self._dst_ids.get(f.dst)
            if dst is None:
                raise Misaddressed(f"addressed to {f.dst:#06x}, this is {self.me}")
            peer = self._by_packed.get(f.src)
            if peer is not None:
                src = peer.module
                w = peer.window
                c = f.counter
                if f.epoch == w.epoch and w.top < c <= w.top + COUNTER_JUMP_BASE:
                    restarted = False  # the common case, as ReplayWindow.check decides it
                else:
                    restarted = w.check(f.epoch, c, now)
            else:
                try:
                    src = ModuleId.from_packed(f.src)
                except ProtocolError as exc:
                    raise Malformed(f"header: {exc}") from None
                if src.is_broadcast:
                    raise Malformed("broadcast source id")
                restarted = False
                if src.kind is ModuleKind.CLIENT and f.epoch < self.epoch:
                    raise StaleEpoch(
                        f"first contact with {src} in epoch {f.epoch}, older than this "
                        f"receiver's boot (epoch {self.epoch})"
                    )
            msg = decode_payload(f.type, f.payload)
            if isinstance(msg, Command) and msg.command_id == 0:
                raise Malformed("command_id 0 on the wire")
        except ProtocolError as exc:
            st.dropped[exc.reason] += 1
            return []
        except Exception:  # defensive: the receive path must never raise
            st.dropped["malformed"] += 1
            return []
        return self._accept(src, dst, addr, f.epoch, f.counter, msg, peer, restarted, now)

    def _accept(
        self,
        src: ModuleId,
        dst: ModuleId,
        addr: Addr,
        epoch: int,
        counter: int,
        msg: Message,
        peer: Peer | None,
        restarted: bool,
        now: float,
    ) -> list[Event]:
        st = self.stats
        events: list[Event] = []
        prev_epoch: int | None = None
        if peer is None:
            peer = Peer(src, ReplayWindow(epoch, self.config.replay_window))
            self._peers[src] = self._by_packed[src.packed] = peer
            advanced = True
        elif restarted:
            prev_epoch = peer.epoch
            peer.acks.clear()
            peer.acks_floor = 0
            st.peer_restarts += 1
            advanced = True
        else:
            advanced = counter > peer.window.top
        first = not peer.alive or restarted
        peer.window.accept(epoch, counter, now)
        if advanced:
            # only a datagram that advances the sender's counter moves its address (roaming):
            # a replay inside the window or a late copy never redirects traffic
            peer.addr = addr
            if src.kind is not ModuleKind.CLIENT:  # clients are not persisted (first contact)
                self._table_changed = True
                if restarted or counter > peer.limit:
                    self._save_forced = True
        peer.last_seen = now
        if first:
            peer.alive = True
            st.peers_up += 1
            dl = now + self.config.peer_timeout_s
            if self._live_deadline is None or dl < self._live_deadline:
                self._live_deadline = dl
            events.append(PeerUp(src, addr, epoch, restarted, prev_epoch))
        if type(msg) not in _LINK_TYPES and not isinstance(msg, Command):
            st.delivered += 1
            events.append(Received(src, addr, msg, epoch, counter, dst))
            return events
        if isinstance(msg, Heartbeat):
            peer.health = msg.health
            peer.drops = msg.drops
        if isinstance(msg, CommandAck):
            p = self._pending.pop((src, msg.command_id), None)
            if p is None:
                st.unmatched_acks += 1
                return events
            st.commands_acked += 1
            rtt = now - (p.first_sent if p.first_sent is not None else now)
            events.append(CommandAcked(src, p.command, msg, p.tries, rtt))
            return events
        if isinstance(msg, Command):
            cid = msg.command_id
            if cid in peer.acks or cid <= peer.acks_floor:
                st.duplicate_commands += 1
                cached = peer.acks.get(cid)
                if cached is not None:
                    self._emit(cached, addr, src)
                    st.acks_resent += 1
                return events
            peer.acks[cid] = None
            while len(peer.acks) > self.config.ack_cache_per_peer:
                old, _ = peer.acks.popitem(last=False)
                peer.acks_floor = max(peer.acks_floor, old)
        st.delivered += 1
        events.append(Received(src, addr, msg, epoch, counter, dst))
        return events

    # ------------------------------------------------------------------ introspection

    def peer(self, module: ModuleId) -> Peer | None:
        return self._peers.get(module)

    def peer_addr(self, module: ModuleId) -> Addr | None:
        p = self._peers.get(module)
        return None if p is None else p.addr

    def peers(self) -> Iterable[Peer]:
        return self._peers.values()

    def alive_peers(self) -> list[ModuleId]:
        return [m for m, p in self._peers.items() if p.alive]

    @property
    def pending_commands(self) -> int:
        return len(self._pending)

    def export_epochs(self) -> dict[ModuleId, int]:
        """``{peer: epoch}`` of the peers heard from (see :meth:`export_peers` for the table a
        service persists)."""
        return {m: p.epoch for m, p in self._peers.items() if p.addr is not None}

    def drops(self) -> tuple[int, ...]:
        """This link's drops by reason (``DROP_REASONS`` order), saturated to u32: what its
        heartbeats carry."""
        return tuple(min(v, U32_MAX) for v in self.stats.dropped.values())

    # ------------------------------------------------------------------ persistence

    def persist_due(self, now: float) -> bool:
        """Whether the peer table must be written now: at once when a sender's counter passed
        its persisted limit or a sender restarted (before acting on that datagram), else at most
        once per ``PERSIST_PERIOD_S`` while it changed."""
        return self._save_forced or (
            self._table_changed and now - self._last_save >= PERSIST_PERIOD_S
        )

    def mark_unsaved(self) -> None:
        """The table :meth:`export_peers` gave could not be written: retry within
        ``PERSIST_PERIOD_S`` (not on every datagram while, say, the disk is full)."""
        self._table_changed = True

    def export_peers(self, now: float, *, exact: bool = False) -> dict[int, PeerRecord]:
        """The peer table to persist, ``{packed id: PeerRecord(epoch, limit)}``, and mark it
        saved.  Each limit reserves counters ahead (at least ``RESERVE_MIN``, or twice the
        sender's counter rate over ``PERSIST_PERIOD_S``), so that after a crash every counter
        accepted before it is still refused; ``exact`` (a clean stop): the limits are the highest
        counters accepted.  CLIENT senders are left out (their first-contact rule covers them).
        """
        out: dict[int, PeerRecord] = {}
        for m, p in self._peers.items():
            if m.kind is ModuleKind.CLIENT:
                continue
            top = p.window.top
            if exact or top < 0:  # a clean stop, or nothing accepted in this epoch yet
                limit = top
            elif 0 <= top <= p.limit:
                limit = p.limit  # nothing new since the last reservation
            else:
                rate = 0.0
                if p.saved_top >= 0 and now > p.t_saved:
                    rate = (top - p.saved_top) / (now - p.t_saved)
                limit = top + max(RESERVE_MIN, int(2.0 * PERSIST_PERIOD_S * rate) + 1)
            p.limit, p.saved_top, p.t_saved = limit, top, now
            out[m.packed] = PeerRecord(p.epoch, limit)
        self._save_forced = self._table_changed = False
        self._last_save = now
        return out
