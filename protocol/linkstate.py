"""The link's configuration, events, statistics and per-peer state (:mod:`protocol.link` is the
state machine using them and re-exports every name here).

Events are frozen, slotted dataclasses; :class:`Received` (one per delivered message) gets a
constructor that sets its slots directly, as :mod:`protocol.schema` does for messages (a frozen
dataclass's generated ``__init__`` goes through ``object.__setattr__`` per field).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

from .errors import DROP_REASONS
from .messages import MESSAGE_TYPES, Command, CommandAck, Health, Message, ModuleId, ModuleKind
from .signing import REPLAY_WINDOW, ReplayWindow

__all__ = [
    "Addr",
    "CommandAcked",
    "CommandFailed",
    "Event",
    "LinkConfig",
    "LinkStats",
    "Peer",
    "PeerDown",
    "PeerUp",
    "Received",
]

#: a transport address, e.g. ``("127.0.0.1", 7600)``; opaque to the link (only hashed/compared)
Addr = tuple[Any, ...]


@dataclass(frozen=True, slots=True)
class LinkConfig:
    """Timing and bounds of a :class:`Link` (seconds)."""

    heartbeat_interval_s: float = 0.5
    #: a peer is down when no authentic datagram arrived for this long (any message counts;
    #: SPEC.md section 5, liveness: three heartbeat periods)
    peer_timeout_s: float = 1.5
    command_rto_s: float = 0.2
    command_backoff: float = 1.5
    command_rto_max_s: float = 1.0
    #: transmissions of one command (first + retries) before CommandFailed
    command_max_tries: int = 12
    #: acks remembered per peer for answering duplicates
    ack_cache_per_peer: int = 256
    replay_window: int = REPLAY_WINDOW

    def __post_init__(self) -> None:
        for name in (
            "heartbeat_interval_s",
            "peer_timeout_s",
            "command_rto_s",
            "command_rto_max_s",
        ):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"LinkConfig.{name} must be a positive number, got {v!r}")
        if self.command_backoff < 1.0:
            raise ValueError("LinkConfig.command_backoff must be >= 1")
        if self.command_max_tries < 1 or self.ack_cache_per_peer < 1 or self.replay_window < 1:
            raise ValueError(
                "LinkConfig: command_max_tries, ack_cache_per_peer and replay_window must be >= 1"
            )


# --------------------------------------------------------------------------- events


@dataclass(frozen=True, slots=True)
class Received:
    """An authentic, fresh, valid message (commands: delivered once)."""

    src: ModuleId
    addr: Addr
    message: Message
    epoch: int
    counter: int
    dst: ModuleId


@dataclass(frozen=True, slots=True)
class PeerUp:
    """First authentic datagram from ``peer``, or the first after it was down or restarted."""

    peer: ModuleId
    addr: Addr
    epoch: int
    restarted: bool  # a newer boot epoch than the one followed so far
    previous_epoch: int | None


@dataclass(frozen=True, slots=True)
class PeerDown:
    """No authentic datagram from ``peer`` for ``LinkConfig.peer_timeout_s``."""

    peer: ModuleId
    last_seen: float


@dataclass(frozen=True, slots=True)
class CommandAcked:
    peer: ModuleId
    command: Command
    ack: CommandAck
    tries: int
    rtt_s: float  # from the first transmission to the ack


@dataclass(frozen=True, slots=True)
class CommandFailed:
    """No ack after ``LinkConfig.command_max_tries`` transmissions."""

    peer: ModuleId
    command: Command
    tries: int


def _fast_received_init(
    self: Received,
    src: ModuleId,
    addr: Addr,
    message: Message,
    epoch: int,
    counter: int,
    dst: ModuleId,
) -> None:
    _set_src(self, src)
    _set_addr(self, addr)
    _set_message(self, message)
    _set_epoch(self, epoch)
    _set_counter(self, counter)
    _set_dst(self, dst)


_set_src = Received.__dict__["src"].__set__
_set_addr = Received.__dict__["addr"].__set__
_set_message = Received.__dict__["message"].__set__
_set_epoch = Received.__dict__["epoch"].__set__
_set_counter = Received.__dict__["counter"].__set__
_set_dst = Received.__dict__["dst"].__set__
_fast_received_init.__qualname__ = "Received.__init__"
Received.__init__ = _fast_received_init  # type: ignore[method-assign]

Event = Received | PeerUp | PeerDown | CommandAcked | CommandFailed


@dataclass
class LinkStats:
    """Datagram and event counters of one link (``as_dict()`` is JSON-able)."""

    sent: int = 0
    sent_bytes: int = 0
    #: datagrams sent by message type and destination kind, keyed ``type << 4 | kind`` (the
    #: header's type byte and the high nibble of ``dst``); :meth:`as_dict` names them
    #: ``"NodeReport>STRUT"``
    sent_by_type: dict[int, int] = field(default_factory=dict)
    received: int = 0
    received_bytes: int = 0
    delivered: int = 0
    dropped: dict[str, int] = field(default_factory=lambda: dict.fromkeys(DROP_REASONS, 0))
    heartbeats_sent: int = 0
    commands_sent: int = 0
    retransmits: int = 0
    commands_acked: int = 0
    commands_failed: int = 0
    duplicate_commands: int = 0
    acks_resent: int = 0
    unmatched_acks: int = 0
    peers_up: int = 0
    peers_down: int = 0
    peer_restarts: int = 0

    @property
    def dropped_total(self) -> int:
        return sum(self.dropped.values())

    def as_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["dropped"] = dict(self.dropped)
        d["dropped_total"] = self.dropped_total
        d["sent_by_type"] = {type_key_name(k): n for k, n in sorted(self.sent_by_type.items())}
        return d


def type_key_name(key: int) -> str:
    """``"NodeReport>STRUT"`` for a :attr:`LinkStats.sent_by_type` key ``type << 4 | kind``."""
    cls = MESSAGE_TYPES.get(key >> 4)
    name = cls.__name__ if cls is not None else f"0x{key >> 4:02x}"
    try:
        kind = ModuleKind(key & 0xF).name
    except ValueError:
        kind = str(key & 0xF)
    return f"{name}>{kind}"


# --------------------------------------------------------------------------- state


@dataclass
class Peer:
    """What the link knows about one authenticated sender."""

    module: ModuleId
    window: ReplayWindow
    addr: Addr | None = None
    last_seen: float = -math.inf
    alive: bool = False
    #: command_id -> the ack sent (None: delivered, application has not acked yet)
    acks: OrderedDict[int, CommandAck | None] = field(default_factory=OrderedDict)
    #: command ids <= this were evicted from ``acks``; such duplicates are dropped unanswered
    acks_floor: int = 0
    health: Health | None = None
    #: the sender's link drops by reason, from its last heartbeat
    drops: tuple[int, ...] = ()
    #: persisted counter limit (every accepted counter of this epoch is <= it once saved)
    limit: int = -1
    saved_top: int = -1
    t_saved: float = -math.inf

    @property
    def epoch(self) -> int:
        return self.window.epoch


@dataclass
class _Pending:
    command: Command
    dst: ModuleId
    addr: Addr
    tries: int
    first_sent: float | None = None
    deadline: float | None = None  # None: not flushed yet
