"""Typed protocol messages (frozen dataclasses) and module identifiers.

Every message is a frozen, slotted dataclass whose fields, *in declaration order*, are the
elements of its msgpack payload array (SPEC.md section "Messages" lists them with types, units,
direction and rate).  Construction validates and normalises every field, raising
:class:`~protocol.errors.InvalidField` (a ``ValueError`` *and* a ``ProtocolError``) that names the
field; decoding a payload constructs the class from the received array, so the same checks guard
the wire.  Sequences given as lists or numpy arrays are stored as tuples of Python floats/ints.

Units are SI (m, s, rad, rad/s); quaternions are ``(w, x, y, z)`` Hamilton, ``q_a_b`` maps frame b
into frame a (DESIGN.md).  All floats travel as float32 (``codec`` packs with
``use_single_float=True``): 24-bit mantissa, i.e. ~1e-7 relative -- 0.06 µrad on a unit vector,
6 µm on a 50 m position, 5 ms on a day-long uptime.  Time stamps that need more are integers
(``stamp_ns``, nanoseconds of the sender's monotonic clock).
"""

from __future__ import annotations

import enum
import functools
import math
import operator
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any, ClassVar, NamedTuple, Self, TypeVar

from freesn_agent.ids import Side

from .errors import InvalidField, Malformed

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

#: tolerance on |v| = 1 for unit vectors and quaternions (float32 keeps ~1e-7)
UNIT_TOL = 1e-3
#: element limits (also the decoder's ``max_array_len``)
MAX_TRACKS = 32
MAX_LIST = 64
MAX_DETAIL = 128
U8, U16, U32, U64 = 8, 16, 32, 64

E = TypeVar("E", bound=enum.IntEnum)
T = TypeVar("T")


# --------------------------------------------------------------------------- module ids


class ModuleKind(enum.IntEnum):
    """What a module is: the high 4 bits of a packed module id."""

    NODE = 0
    STRUT = 1
    COORDINATOR = 2
    CLIENT = 3  # a status client such as ``freesn status``
    ANY = 15  # only in destinations, with ``num == ALL``: every module


#: largest module number; ``ALL`` addresses every module of a kind (destinations only)
NUM_MAX = 0xFFE
ALL = 0xFFF
_KINDS = {int(k): k for k in ModuleKind}


@dataclass(frozen=True, slots=True, order=True)
class ModuleId:
    """A module identifier: ``kind`` and a small number ``num`` (0..4094, or ``ALL`` = 4095 for
    a destination meaning every module of that kind).  On the wire: ``kind << 12 | num`` (u16).

    ``node_id`` / ``strut_id`` in the DESIGN.md names table are the ``num`` of a NODE / STRUT id.
    """

    kind: ModuleKind
    num: int

    def __post_init__(self) -> None:
        kind = _KINDS.get(self.kind) if type(self.kind) is not ModuleKind else self.kind
        if kind is None:
            raise InvalidField(f"ModuleId.kind: {self.kind!r} is not a ModuleKind")
        object.__setattr__(self, "kind", kind)
        if type(self.num) is not int or not 0 <= self.num <= ALL:
            raise InvalidField(f"ModuleId.num: {self.num!r} not an int in 0..{ALL}")
        if kind is ModuleKind.ANY and self.num != ALL:
            raise InvalidField("ModuleId: kind ANY is only valid with num == ALL")

    @property
    def packed(self) -> int:
        return (int(self.kind) << 12) | self.num

    @staticmethod
    @functools.lru_cache(maxsize=8192)
    def from_packed(value: int) -> ModuleId:
        """Decode a packed u16 id; raises :class:`InvalidField`."""
        if type(value) is not int or not 0 <= value <= 0xFFFF:
            raise InvalidField(f"module id {value!r} is not a u16")
        kind = _KINDS.get(value >> 12)
        if kind is None:
            raise InvalidField(f"module id {value:#06x}: unknown kind {value >> 12}")
        return ModuleId(kind, value & 0xFFF)

    @property
    def is_broadcast(self) -> bool:
        return self.num == ALL

    def accepts(self, dst: ModuleId) -> bool:
        """Whether a datagram addressed to ``dst`` is for this module: ``dst`` is this module,
        every module of this kind, or every module."""
        return dst == self or (dst.num == ALL and dst.kind in (self.kind, ModuleKind.ANY))

    @classmethod
    def node(cls, num: int) -> ModuleId:
        return cls(ModuleKind.NODE, num)

    @classmethod
    def strut(cls, num: int) -> ModuleId:
        return cls(ModuleKind.STRUT, num)

    @classmethod
    def coordinator(cls, num: int = 0) -> ModuleId:
        return cls(ModuleKind.COORDINATOR, num)

    @classmethod
    def client(cls, num: int) -> ModuleId:
        return cls(ModuleKind.CLIENT, num)

    @classmethod
    def broadcast(cls, kind: ModuleKind = ModuleKind.ANY) -> ModuleId:
        """Destination for every module of ``kind`` (default: every module)."""
        return cls(kind, ALL)

    def __str__(self) -> str:
        return f"{self.kind.name.lower()}:{'all' if self.num == ALL else self.num}"


# --------------------------------------------------------------------------- enums / flags


class HealthStatus(enum.IntEnum):
    OK = 0
    DEGRADED = 1  # running, some sensor/bus faults (see ``faults``)
    FAULT = 2  # a main function is not available
    STARTING = 3


class Fault(enum.IntFlag):
    """Bits of ``Health.faults`` / ``ModuleState.faults``."""

    SENSOR = 1 << 0  # at least one magnetometer not answering or out of range
    BUS = 1 << 1  # an I2C/SPI/serial bus error (retried)
    IMU = 1 << 2
    ENCODER = 1 << 3
    LIFTER = 1 << 4
    MOTOR = 1 << 5
    LOCALIZER = 1 << 6  # inference failed or too slow
    LOOP_OVERRUN = 1 << 7  # a periodic loop missed its deadline
    LOW_BATTERY = 1 << 8
    NO_COORDINATOR = 1 << 9  # no datagram from the coordinator within the peer timeout


class Capability(enum.IntFlag):
    """Bits of ``Hello.capabilities``."""

    LOCALIZER = 1 << 0
    DECODER = 1 << 1  # magnetic bit-frame decoder (node)
    ENCODER = 1 << 2  # magnetic bit-frame encoder (strut)
    LIFTER = 1 << 3
    VEHICLE = 1 << 4
    FUSION = 1 << 5  # coordinator
    STATUS = 1 << 6  # answers StatusQuery


class IdSource(enum.IntEnum):
    """How a track's strut identity is known."""

    NONE = 0
    DECODED = 1  # from the magnetic bit frame (Sec. III-C)
    ASSIGNED = 2  # told by the coordinator (AssignTrack), e.g. after the pose search of Fig. 6


class StrutFlags(enum.IntFlag):
    """Bits of ``StrutReport.flags``."""

    LOWER_ATTACHED = 1 << 0
    UPPER_ATTACHED = 1 << 1
    MOVING = 1 << 2
    LIFTING = 1 << 3
    ENCODING = 1 << 4  # a magnetic bit frame is being sent
    TARGET_REACHED = 1 << 5
    FILTER_CONVERGED = 1 << 6
    STALL = 1 << 7


class SideMask(enum.IntFlag):
    """Bits of ``IdentifyRequest.sides``."""

    LOWER = 1 << 0
    UPPER = 1 << 1
    BOTH = LOWER | UPPER


class StopReason(enum.IntEnum):
    DONE = 0  # the requested repetitions were sent
    IDENTIFIED = 1  # the coordinator confirmed the identity; stop encoding
    ABORTED = 2
    TIMEOUT = 3


class TargetFrame(enum.IntEnum):
    """Frame of ``VehicleTarget.target`` (Sec. V-A: H_i may be replaced with N_i)."""

    H = 0  # horizontal frame of the node the vehicle sits on
    N = 1  # body frame of that node


class AckStatus(enum.IntEnum):
    OK = 0  # accepted / done
    REJECTED = 1  # understood but refused (out of range, wrong state); see detail
    UNSUPPORTED = 2  # this module does not implement the command
    BUSY = 3
    FAILED = 4


class EdgeSource(enum.IntEnum):
    """How the coordinator knows a topology edge."""

    NONE = 0
    DECODED = 1  # magnetic bit frame
    SEARCH = 2  # pose search in the known group (Fig. 6, first branch)
    RECOVERED = 3  # from agents' reports after a coordinator restart


class ErrorCode(enum.IntEnum):
    UNSUPPORTED_VERSION = 1
    UNKNOWN_TYPE = 2
    BAD_REQUEST = 3
    NOT_READY = 4
    INTERNAL = 5
    UNKNOWN_PEER = 6


# --------------------------------------------------------------------------- validators


def _where(obj: object, name: str) -> str:
    cls = obj if isinstance(obj, type) else type(obj)
    return f"{cls.__name__}.{name}"


def _set(obj: object, name: str, value: object) -> None:
    object.__setattr__(obj, name, value)


# Every validator returns its argument itself when it is already canonical (the case for a
# decoded payload), so callers store only what changed; the fast paths cost ~0.1-0.3 µs.


def _uint(obj: object, name: str, v: object, bits: int, lo: int = 0) -> int:
    if type(v) is not int:
        if isinstance(v, int) and not isinstance(v, bool):  # IntEnum / IntFlag / numpy ints
            v = int(v)
        elif isinstance(v, bool):
            raise InvalidField(f"{_where(obj, name)}: expected an int, got bool")
        else:
            try:
                v = operator.index(v)  # type: ignore[arg-type]  # numpy integers
            except TypeError:
                raise InvalidField(
                    f"{_where(obj, name)}: expected an int, got {type(v).__name__}"
                ) from None
    assert isinstance(v, int)
    if v < lo or v >> bits:
        raise InvalidField(f"{_where(obj, name)}: {v} out of range {lo}..{(1 << bits) - 1}")
    return v


def _opt_uint(obj: object, name: str, v: object, hi: int) -> int | None:
    if v is None:
        return None
    r = _uint(obj, name, v, hi.bit_length())
    if r > hi:
        raise InvalidField(f"{_where(obj, name)}: {r} out of range 0..{hi}")
    return r


def _flt(obj: object, name: str, v: object, lo: float = -math.inf, hi: float = math.inf) -> float:
    if type(v) is not float:
        if isinstance(v, bool | str | bytes):
            raise InvalidField(f"{_where(obj, name)}: expected a float, got {type(v).__name__}")
        try:
            v = float(v)  # type: ignore[arg-type]  # ints, numpy scalars
        except (TypeError, ValueError, OverflowError):
            raise InvalidField(f"{_where(obj, name)}: expected a float") from None
    assert isinstance(v, float)
    if not lo <= v <= hi:  # also refuses NaN
        # a bound itself, rounded to float32 on the way, lands just outside: still in range
        b = lo if v < lo else hi
        if not (math.isfinite(b) and abs(v - b) <= 1.2e-7 * abs(b)):
            raise InvalidField(f"{_where(obj, name)}: {v} not finite / in [{lo}, {hi}]")
    return v


def _opt_flt(
    obj: object, name: str, v: object, lo: float = -math.inf, hi: float = math.inf
) -> float | None:
    return None if v is None else _flt(obj, name, v, lo, hi)


def _floats(obj: object, name: str, v: object, n: int, lim: float = 1e30) -> tuple[float, ...]:
    if type(v) is tuple and len(v) == n:
        for x in v:
            if type(x) is not float or not -lim <= x <= lim:
                break
        else:
            return v
    if isinstance(v, str | bytes | dict) or not hasattr(v, "__iter__"):
        raise InvalidField(f"{_where(obj, name)}: expected {n} floats")
    t = tuple(v)
    if len(t) != n:
        raise InvalidField(f"{_where(obj, name)}: expected {n} floats, got {len(t)}")
    return tuple(_flt(obj, name, x, -lim, lim) for x in t)


def _unit(obj: object, name: str, v: object, n: int) -> tuple[float, ...]:
    t = _floats(obj, name, v, n, 2.0)
    nn = 0.0
    for x in t:
        nn += x * x
    if not abs(nn - 1.0) <= 2 * UNIT_TOL:
        raise InvalidField(
            f"{_where(obj, name)}: norm {math.sqrt(nn):.6f} is not 1 (tolerance {UNIT_TOL})"
        )
    return t


def _str(obj: object, name: str, v: object, maxlen: int = MAX_DETAIL) -> str:
    if type(v) is not str:
        raise InvalidField(f"{_where(obj, name)}: expected a str")
    if len(v) > maxlen // 4 and len(v.encode("utf-8")) > maxlen:
        raise InvalidField(f"{_where(obj, name)}: longer than {maxlen} bytes")
    return v


def _bool(obj: object, name: str, v: object) -> bool:
    if type(v) is not bool:
        raise InvalidField(f"{_where(obj, name)}: expected a bool")
    return v


_ENUM_MAPS: dict[type[enum.IntEnum], dict[int, enum.IntEnum]] = {}


def _enum(obj: object, name: str, cls: type[E], v: object) -> E:
    if type(v) is cls:
        return v
    m = _ENUM_MAPS.get(cls)
    if m is None:
        m = _ENUM_MAPS[cls] = {int(x): x for x in cls}
    r = m.get(v) if type(v) is int else None
    if r is None:
        raise InvalidField(f"{_where(obj, name)}: {v!r} is not a valid {cls.__name__}")
    return r  # type: ignore[return-value]


def _opt_side(obj: object, name: str, v: object) -> Side | None:
    return None if v is None else _enum(obj, name, Side, v)


def _mid(obj: object, name: str, v: object) -> ModuleId:
    if type(v) is ModuleId:
        return v
    if type(v) is not int:
        raise InvalidField(f"{_where(obj, name)}: expected a ModuleId / packed u16")
    try:
        return ModuleId.from_packed(v)
    except InvalidField as exc:
        raise InvalidField(f"{_where(obj, name)}: {exc}") from None


def _opt_mid(obj: object, name: str, v: object) -> ModuleId | None:
    return None if v is None else _mid(obj, name, v)


def _pmid(m: ModuleId | None) -> int | None:
    return None if m is None else m.packed


def _seq(obj: object, name: str, v: object) -> tuple[Any, ...]:
    if type(v) is tuple:
        return v
    if isinstance(v, str | bytes | dict) or not hasattr(v, "__iter__"):
        raise InvalidField(f"{_where(obj, name)}: expected a sequence")
    return tuple(v)


def _items(obj: object, name: str, v: object, cls: type[T], maxlen: int) -> tuple[T, ...]:
    t = _seq(obj, name, v)
    if len(t) > maxlen:
        raise InvalidField(f"{_where(obj, name)}: more than {maxlen} elements")
    for x in t:
        if type(x) is not cls:
            break
    else:
        return t
    out = []
    for x in t:
        if type(x) is cls:
            out.append(x)
        elif type(x) is tuple or type(x) is list:
            out.append(_build(cls, x))
        else:
            raise InvalidField(f"{_where(obj, name)}: expected {cls.__name__} elements")
    return tuple(out)


def _uints(obj: object, name: str, v: object, bits: int, maxlen: int) -> tuple[int, ...]:
    t = _seq(obj, name, v)
    if len(t) > maxlen:
        raise InvalidField(f"{_where(obj, name)}: more than {maxlen} elements")
    return tuple(_uint(obj, name, x, bits) for x in t)


_NFIELDS: dict[type, int] = {}


def _build(cls: type[T], wire: Sequence[Any]) -> T:
    """Construct ``cls`` from a wire array (extra trailing elements are ignored: forward
    compatible additions; missing ones are malformed)."""
    n = _NFIELDS.get(cls)
    if n is None:
        nt = getattr(cls, "_fields", None)
        n = _NFIELDS[cls] = len(nt) if nt is not None else len(fields(cls))  # type: ignore[arg-type]
    if len(wire) < n:
        raise Malformed(f"{cls.__name__}: {len(wire)} fields, need {n}")
    try:
        return cls(*(wire if len(wire) == n else wire[:n]))
    except InvalidField:
        raise
    except (TypeError, ValueError, OverflowError) as exc:
        raise InvalidField(f"{cls.__name__}: {exc}") from None


# --------------------------------------------------------------------------- base


class Message:
    """Base of all messages: ``TYPE`` is the header's type byte; ``to_wire()`` the payload array."""

    __slots__ = ()
    TYPE: ClassVar[int]
    NAME: ClassVar[str]

    def to_wire(self) -> list[Any]:
        raise NotImplementedError

    @classmethod
    def from_wire(cls, wire: Sequence[Any]) -> Self:
        """Build from a decoded payload array; raises :class:`~protocol.errors.Malformed`."""
        return _build(cls, wire)


class Command(Message):
    """A control command: delivered reliably by the link (retransmitted until a
    :class:`CommandAck` with the same ``command_id`` arrives; a duplicate is answered with the
    same ack and not delivered twice).  ``command_id == 0`` asks the link to assign one."""

    __slots__ = ()
    command_id: int


# --------------------------------------------------------------------------- hello / heartbeat


@dataclass(frozen=True, slots=True)
class Hello(Message):
    """Announce a module (on start, and in answer to a Hello with ``reply``)."""

    TYPE: ClassVar[int] = 0x01
    software: str
    heartbeat_interval_s: float
    capabilities: int = 0
    reply: bool = False

    def __post_init__(self) -> None:
        _str(self, "software", self.software, 64)
        _set(
            self,
            "heartbeat_interval_s",
            _flt(self, "heartbeat_interval_s", self.heartbeat_interval_s, 0.0, 3600.0),
        )
        _set(self, "capabilities", _uint(self, "capabilities", self.capabilities, U32))
        _bool(self, "reply", self.reply)

    def to_wire(self) -> list[Any]:
        return [self.software, self.heartbeat_interval_s, self.capabilities, self.reply]


class _HealthFields(NamedTuple):
    status: HealthStatus
    faults: int
    loop_hz: float
    battery_v: float | None
    errors: int
    detail: str


class Health(_HealthFields):
    """A module's health (inside :class:`Heartbeat`).  An immutable record (a ``NamedTuple``:
    packed by msgpack as-is, 3x cheaper to build than a frozen dataclass)."""

    __slots__ = ()

    def __new__(
        cls,
        status: HealthStatus = HealthStatus.OK,
        faults: int = 0,  # Fault bits
        loop_hz: float = 0.0,  # achieved rate of the module's main estimator loop, Hz
        battery_v: float | None = None,  # V, None = not measured
        errors: int = 0,  # cumulative sensor/bus errors since boot (saturating u32)
        detail: str = "",  # <= 96 bytes, free text for humans
    ) -> Self:
        return super().__new__(
            cls,
            _enum(cls, "status", HealthStatus, status),
            _uint(cls, "faults", faults, U32),
            _flt(cls, "loop_hz", loop_hz, 0.0, 1e6),
            _opt_flt(cls, "battery_v", battery_v, 0.0, 1000.0),
            _uint(cls, "errors", errors, U32),
            _str(cls, "detail", detail, 96),
        )

    def to_wire(self) -> tuple[Any, ...]:
        return self


@dataclass(frozen=True, slots=True)
class Heartbeat(Message):
    """Liveness and health, every ``heartbeat_interval_s`` (default 0.5 s)."""

    TYPE: ClassVar[int] = 0x02
    uptime_s: float
    health: Health

    def __post_init__(self) -> None:
        v: Any = self.uptime_s
        if v is not (r := _flt(self, "uptime_s", v, 0.0)):
            _set(self, "uptime_s", r)
        h: Any = self.health
        if type(h) is not Health:
            if type(h) is not tuple and type(h) is not list:
                raise InvalidField("Heartbeat.health: expected Health")
            _set(self, "health", _build(Health, h))

    def to_wire(self) -> list[Any]:
        return [self.uptime_s, self.health]


# --------------------------------------------------------------------------- reports


_SIDES = (Side.LOWER, Side.UPPER)
_ID_SOURCES = tuple(IdSource)


class _TrackFields(NamedTuple):
    track_id: int
    p_n: Vec3
    score: float
    strut_id: int | None
    side: Side | None
    id_source: IdSource
    decoding: bool


class Track(_TrackFields):
    """One tracked magnet array seen by a node (inside :class:`NodeReport`).  An immutable
    record (``NamedTuple``, packed by msgpack as-is)."""

    __slots__ = ()

    def __new__(
        cls,
        track_id: int,  # u16, stable while the tracker follows the array
        p_n: Vec3,  # unit vector node centre -> magnet array centre, node frame N (Sec. III-B)
        score: float,  # existence probability C_k of the detection, [0, 1]
        strut_id: int | None = None,  # identity, when known
        side: Side | None = None,
        id_source: IdSource = IdSource.NONE,
        decoding: bool = False,  # a magnetic bit decoder runs on this track
    ) -> Self:
        # fast path: canonical types as decoded from the wire (measured 3x cheaper)
        if (
            type(track_id) is int
            and 0 <= track_id <= 0xFFFF
            and type(p_n) is tuple
            and len(p_n) == 3
            and type(score) is float
            and 0.0 <= score <= 1.0
            and type(decoding) is bool
        ):
            x, y, z = p_n
            if (
                type(x) is float
                and type(y) is float
                and type(z) is float
                and abs(x * x + y * y + z * z - 1.0) <= 2 * UNIT_TOL
            ):
                if (
                    strut_id is None
                    and side is None
                    and (type(id_source) is int or type(id_source) is IdSource)
                    and id_source == 0
                ):
                    return tuple.__new__(
                        cls, (track_id, p_n, score, None, None, IdSource.NONE, decoding)
                    )
                if (
                    type(strut_id) is int
                    and 0 <= strut_id <= NUM_MAX
                    and (type(side) is int or type(side) is Side)
                    and (side == 0 or side == 1)
                    and (type(id_source) is int or type(id_source) is IdSource)
                    and (id_source == 1 or id_source == 2)
                ):
                    return tuple.__new__(
                        cls,
                        (
                            track_id,
                            p_n,
                            score,
                            strut_id,
                            _SIDES[side],
                            _ID_SOURCES[id_source],
                            decoding,
                        ),
                    )
        sid = _opt_uint(cls, "strut_id", strut_id, NUM_MAX)
        sd = _opt_side(cls, "side", side)
        src = _enum(cls, "id_source", IdSource, id_source)
        if (sid is None) != (sd is None) or (sid is None) != (src is IdSource.NONE):
            raise InvalidField("Track: strut_id, side and id_source must be all set or all unset")
        return super().__new__(
            cls,
            _uint(cls, "track_id", track_id, U16),
            _unit(cls, "p_n", p_n, 3),  # type: ignore[arg-type]
            _flt(cls, "score", score, 0.0, 1.0),
            sid,
            sd,
            src,
            _bool(cls, "decoding", decoding),
        )

    def to_wire(self) -> tuple[Any, ...]:
        return self


@dataclass(frozen=True, slots=True)
class NodeReport(Message):
    """A node's estimate: its tracks and orientation; at the localizer rate (>= 20 Hz)."""

    TYPE: ClassVar[int] = 0x10
    stamp_ns: int  # sender monotonic clock, ns
    q_h_n: Quat  # node orientation N -> H (node orientation filter, Sec. IV-B1)
    omega_n: Vec3  # gyro angular rate of the node, frame N, rad/s (for gyrodometry, Eq. 13)
    sensor_ok: int  # bit m set = magnetometer m healthy (42 bits used)
    tracks: tuple[Track, ...] = ()

    def __post_init__(self) -> None:
        q: Any = self.q_h_n
        w: Any = self.omega_n
        st: Any = self.stamp_ns
        ok: Any = self.sensor_ok
        if (  # fast path for canonical (decoded) values; the general checks follow
            type(st) is int
            and 0 <= st <= 0xFFFF_FFFF_FFFF_FFFF
            and type(ok) is int
            and 0 <= ok <= 0xFFFF_FFFF_FFFF_FFFF
            and type(q) is tuple
            and len(q) == 4
            and type(w) is tuple
            and len(w) == 3
        ):
            q0, q1, q2, q3 = q
            w0, w1, w2 = w
            if (
                type(q0) is float
                and type(q1) is float
                and type(q2) is float
                and type(q3) is float
                and abs(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3 - 1.0) <= 2 * UNIT_TOL
                and type(w0) is float
                and type(w1) is float
                and type(w2) is float
                and abs(w0) <= 1e4
                and abs(w1) <= 1e4
                and abs(w2) <= 1e4
            ):
                t: Any = self.tracks
                if type(t) is tuple and len(t) <= MAX_TRACKS:
                    conv = False
                    for x in t:
                        if type(x) is not Track:
                            if type(x) is not tuple or len(x) != 7:
                                break
                            conv = True
                    else:
                        if conv:  # decoded arrays of exactly the v1 fields
                            _set(self, "tracks", tuple([Track(*x) for x in t]))
                        return
                _set(self, "tracks", _items(self, "tracks", t, Track, MAX_TRACKS))
                return
        v: Any
        r: Any
        if (v := self.stamp_ns) is not (r := _uint(self, "stamp_ns", v, U64)):
            _set(self, "stamp_ns", r)
        if (v := self.q_h_n) is not (r := _unit(self, "q_h_n", v, 4)):
            _set(self, "q_h_n", r)
        if (v := self.omega_n) is not (r := _floats(self, "omega_n", v, 3, 1e4)):
            _set(self, "omega_n", r)
        if (v := self.sensor_ok) is not (r := _uint(self, "sensor_ok", v, U64)):
            _set(self, "sensor_ok", r)
        if (v := self.tracks) is not (r := _items(self, "tracks", v, Track, MAX_TRACKS)):
            _set(self, "tracks", r)

    def to_wire(self) -> list[Any]:
        return [self.stamp_ns, self.q_h_n, self.omega_n, self.sensor_ok, self.tracks]


@dataclass(frozen=True, slots=True)
class StrutReport(Message):
    """A strut's estimate and status; at the strut filter report rate (default 20 Hz)."""

    TYPE: ClassVar[int] = 0x11
    stamp_ns: int
    ref_node: ModuleId | None  # node whose H frame q_h_s refers to (Sec. IV-B2); None: no node
    q_h_s: Quat  # strut orientation S -> H_ref (identity-free tilt-only if ref_node is None)
    flags: int  # StrutFlags bits
    magnet_height: tuple[float, float]  # (lower, upper), m, Table I range [-0.015, 0.010]
    yaw_diff: float | None  # psi_Sj = yaw of H_upper-node in H_lower-node (Sec. IV-B3), rad
    attached: tuple[ModuleId | None, ModuleId | None]  # (lower, upper) node, as assigned
    wheel_speed: tuple[float, float, float, float]  # rad/s: lower L, lower R, upper L, upper R

    def __post_init__(self) -> None:
        _set(self, "stamp_ns", _uint(self, "stamp_ns", self.stamp_ns, U64))
        _set(self, "ref_node", _opt_mid(self, "ref_node", self.ref_node))
        _set(self, "q_h_s", _unit(self, "q_h_s", self.q_h_s, 4))
        _set(self, "flags", _uint(self, "flags", self.flags, U32))
        _set(self, "magnet_height", _floats(self, "magnet_height", self.magnet_height, 2, 1.0))
        _set(self, "yaw_diff", _opt_flt(self, "yaw_diff", self.yaw_diff, -7.0, 7.0))
        a = self.attached
        if isinstance(a, str | bytes) or not isinstance(a, Sequence) or len(a) != 2:
            raise InvalidField("StrutReport.attached: expected (lower, upper)")
        _set(self, "attached", (_opt_mid(self, "attached", a[0]), _opt_mid(self, "attached", a[1])))
        _set(self, "wheel_speed", _floats(self, "wheel_speed", self.wheel_speed, 4, 1e4))

    def to_wire(self) -> list[Any]:
        return [
            self.stamp_ns,
            _pmid(self.ref_node),
            self.q_h_s,
            self.flags,
            self.magnet_height,
            self.yaw_diff,
            [_pmid(self.attached[0]), _pmid(self.attached[1])],
            self.wheel_speed,
        ]


# --------------------------------------------------------------------------- identification


@dataclass(frozen=True, slots=True)
class IdentifyRequest(Message):
    """Fig. 6, search failed: "broadcast the estimated strut orientation until identified".

    Sent by the coordinator to every strut (``dst = ModuleId.broadcast(STRUT)``) and to the node
    that sees the unknown track, about once a second until the identity is decoded.
    ``z_est_h`` is the strut's z axis in the node's H frame *if the LOWER side is the one
    attached* (Sec. IV-A: z_S = p_n for the lower array); for the UPPER side it is ``-z_est_h``.
    A strut compares the tilt of its own z axis (from its IMU, the only part observable without
    the node) with ``acos(±z_est_h[2])`` for each side allowed by ``sides`` and its status, and
    answers within ``tolerance_rad`` by encoding its bit frame on that side (BitStreamStart).
    """

    TYPE: ClassVar[int] = 0x20
    request_id: int  # u32, one per unknown track; repeats keep the id
    node: ModuleId  # the node that sees the unknown magnet array
    track_id: int  # that node's track id
    z_est_h: Vec3  # unit, H frame of ``node``: R_h_n · p_n
    tolerance_rad: float  # (0, pi]
    sides: int  # SideMask: which sides may answer
    candidates: tuple[int, ...] = ()  # strut ids allowed to answer; empty = any unidentified
    bit_rate_hz: float = 2.0  # magnetic bit rate to use (Sec. III-C: about 2 bit/s)
    frame_bits: int = 0  # expected frame length in bits; 0 = the encoder's default

    def __post_init__(self) -> None:
        _set(self, "request_id", _uint(self, "request_id", self.request_id, U32))
        _set(self, "node", _mid(self, "node", self.node))
        _set(self, "track_id", _uint(self, "track_id", self.track_id, U16))
        _set(self, "z_est_h", _unit(self, "z_est_h", self.z_est_h, 3))
        _set(self, "tolerance_rad", _flt(self, "tolerance_rad", self.tolerance_rad, 1e-9, math.pi))
        _set(self, "sides", _uint(self, "sides", self.sides, 2, 1))
        _set(self, "candidates", _uints(self, "candidates", self.candidates, 12, MAX_LIST))
        _set(self, "bit_rate_hz", _flt(self, "bit_rate_hz", self.bit_rate_hz, 1e-3, 1000.0))
        _set(self, "frame_bits", _uint(self, "frame_bits", self.frame_bits, 7))
        if self.frame_bits > 64:
            raise InvalidField("IdentifyRequest.frame_bits: at most 64")

    def to_wire(self) -> list[Any]:
        return [
            self.request_id,
            self.node.packed,
            self.track_id,
            self.z_est_h,
            self.tolerance_rad,
            self.sides,
            self.candidates,
            self.bit_rate_hz,
            self.frame_bits,
        ]


@dataclass(frozen=True, slots=True)
class BitStreamStart(Message):
    """A magnetic bit frame (Sec. III-C) starts on ``side`` of a strut.

    strut -> coordinator: "I am encoding" (the answer to an IdentifyRequest, ``request_id``
    echoed); coordinator -> strut: "encode" (``request_id`` chosen by the coordinator).
    ``frame`` holds ``n_bits`` bits, the first transmitted bit is the most significant; the bit
    layout (start bits, side bit, strut id, check bits) belongs to the encoder/decoder, the
    protocol carries it so a receiver can cross-check what the node decodes.
    """

    TYPE: ClassVar[int] = 0x21
    request_id: int  # u32; 0 = unsolicited
    side: Side
    bit_rate_hz: float
    n_bits: int  # 1..64
    frame: int  # the bits, < 2**n_bits
    repeats: int = 0  # u8, frames to send; 0 = until BitStreamStop
    start_delay_s: float = 0.0  # from receipt to the first bit

    def __post_init__(self) -> None:
        _set(self, "request_id", _uint(self, "request_id", self.request_id, U32))
        _set(self, "side", _enum(self, "side", Side, self.side))
        _set(self, "bit_rate_hz", _flt(self, "bit_rate_hz", self.bit_rate_hz, 1e-3, 1000.0))
        _set(self, "n_bits", _uint(self, "n_bits", self.n_bits, 7, 1))
        if self.n_bits > 64:
            raise InvalidField("BitStreamStart.n_bits: at most 64")
        _set(self, "frame", _uint(self, "frame", self.frame, self.n_bits))
        _set(self, "repeats", _uint(self, "repeats", self.repeats, U8))
        _set(self, "start_delay_s", _flt(self, "start_delay_s", self.start_delay_s, 0.0, 600.0))

    def to_wire(self) -> list[Any]:
        return [
            self.request_id,
            int(self.side),
            self.bit_rate_hz,
            self.n_bits,
            self.frame,
            self.repeats,
            self.start_delay_s,
        ]


@dataclass(frozen=True, slots=True)
class BitStreamStop(Message):
    """End of a magnetic bit stream: strut -> coordinator (finished/aborted) or coordinator ->
    strut (stop: identified or cancelled).  ``side`` None = both sides."""

    TYPE: ClassVar[int] = 0x22
    request_id: int
    side: Side | None
    reason: StopReason

    def __post_init__(self) -> None:
        _set(self, "request_id", _uint(self, "request_id", self.request_id, U32))
        _set(self, "side", _opt_side(self, "side", self.side))
        _set(self, "reason", _enum(self, "reason", StopReason, self.reason))

    def to_wire(self) -> list[Any]:
        return [self.request_id, None if self.side is None else int(self.side), int(self.reason)]


# --------------------------------------------------------------------------- commands


@dataclass(frozen=True, slots=True)
class VehicleTarget(Command):
    """Drive vehicle ``side`` to the target direction (shortest-arc controller, Eq. 21-25)."""

    TYPE: ClassVar[int] = 0x30
    command_id: int
    side: Side
    target: Vec3  # unit vector H_i r (or N_i r), frame given by ``frame``
    heading: float | None = None  # rad in tangent_basis(target); None = keep the arrival heading
    frame: TargetFrame = TargetFrame.H

    def __post_init__(self) -> None:
        _set(self, "command_id", _uint(self, "command_id", self.command_id, U32))
        _set(self, "side", _enum(self, "side", Side, self.side))
        _set(self, "target", _unit(self, "target", self.target, 3))
        _set(self, "heading", _opt_flt(self, "heading", self.heading, -7.0, 7.0))
        _set(self, "frame", _enum(self, "frame", TargetFrame, self.frame))

    def to_wire(self) -> list[Any]:
        return [self.command_id, int(self.side), self.target, self.heading, int(self.frame)]


@dataclass(frozen=True, slots=True)
class MagnetHeight(Command):
    """Move the magnet array of ``side`` to ``height_m`` (Table I range [-0.015, 0.010] m; the
    agent rejects heights outside its ModuleSpec)."""

    TYPE: ClassVar[int] = 0x31
    command_id: int
    side: Side
    height_m: float

    def __post_init__(self) -> None:
        _set(self, "command_id", _uint(self, "command_id", self.command_id, U32))
        _set(self, "side", _enum(self, "side", Side, self.side))
        _set(self, "height_m", _flt(self, "height_m", self.height_m, -0.1, 0.1))

    def to_wire(self) -> list[Any]:
        return [self.command_id, int(self.side), self.height_m]


@dataclass(frozen=True, slots=True)
class WheelDrive(Command):
    """Open-loop wheel speeds for ``duration_s`` (then stop) on vehicle ``side``."""

    TYPE: ClassVar[int] = 0x32
    command_id: int
    side: Side
    left_rad_s: float
    right_rad_s: float
    duration_s: float  # (0, 60]

    def __post_init__(self) -> None:
        _set(self, "command_id", _uint(self, "command_id", self.command_id, U32))
        _set(self, "side", _enum(self, "side", Side, self.side))
        _set(self, "left_rad_s", _flt(self, "left_rad_s", self.left_rad_s, -1e3, 1e3))
        _set(self, "right_rad_s", _flt(self, "right_rad_s", self.right_rad_s, -1e3, 1e3))
        _set(self, "duration_s", _flt(self, "duration_s", self.duration_s, 0.0, 60.0))

    def to_wire(self) -> list[Any]:
        return [self.command_id, int(self.side), self.left_rad_s, self.right_rad_s, self.duration_s]


@dataclass(frozen=True, slots=True)
class AssignTrack(Command):
    """coordinator -> node: track ``track_id`` is ``side`` of strut ``strut_id`` (found by the
    pose search or the decoder); ``None``/``None`` clears it.  The node then reports the identity
    with ``IdSource.ASSIGNED``, so a restarted coordinator recovers it from reports."""

    TYPE: ClassVar[int] = 0x33
    command_id: int
    track_id: int
    strut_id: int | None
    side: Side | None

    def __post_init__(self) -> None:
        _set(self, "command_id", _uint(self, "command_id", self.command_id, U32))
        _set(self, "track_id", _uint(self, "track_id", self.track_id, U16))
        _set(self, "strut_id", _opt_uint(self, "strut_id", self.strut_id, NUM_MAX))
        _set(self, "side", _opt_side(self, "side", self.side))
        if (self.strut_id is None) != (self.side is None):
            raise InvalidField("AssignTrack: strut_id and side must be both set or both None")

    def to_wire(self) -> list[Any]:
        return [
            self.command_id,
            self.track_id,
            self.strut_id,
            None if self.side is None else int(self.side),
        ]


@dataclass(frozen=True, slots=True)
class AttachSide(Command):
    """coordinator -> strut: connector ``side`` is on ``node`` (``None``: detached), seen there
    as track ``track_id``; ``reference`` marks the node whose H frame the strut filter uses
    (Sec. IV-B2: the lower connector's node when both are attached)."""

    TYPE: ClassVar[int] = 0x34
    command_id: int
    side: Side
    node: ModuleId | None
    track_id: int | None = None
    reference: bool = False

    def __post_init__(self) -> None:
        _set(self, "command_id", _uint(self, "command_id", self.command_id, U32))
        _set(self, "side", _enum(self, "side", Side, self.side))
        _set(self, "node", _opt_mid(self, "node", self.node))
        _set(self, "track_id", _opt_uint(self, "track_id", self.track_id, 0xFFFF))
        _bool(self, "reference", self.reference)

    def to_wire(self) -> list[Any]:
        return [self.command_id, int(self.side), _pmid(self.node), self.track_id, self.reference]


@dataclass(frozen=True, slots=True)
class StopAll(Command):
    """Stop every motion (wheels, lifters, bit streams) now."""

    TYPE: ClassVar[int] = 0x35
    command_id: int

    def __post_init__(self) -> None:
        _set(self, "command_id", _uint(self, "command_id", self.command_id, U32))

    def to_wire(self) -> list[Any]:
        return [self.command_id]


@dataclass(frozen=True, slots=True)
class CommandAck(Message):
    """Answer to a command; a retransmitted duplicate gets the very same ack."""

    TYPE: ClassVar[int] = 0x3F
    command_id: int
    status: AckStatus = AckStatus.OK
    detail: str = ""

    def __post_init__(self) -> None:
        _set(self, "command_id", _uint(self, "command_id", self.command_id, U32, 1))
        _set(self, "status", _enum(self, "status", AckStatus, self.status))
        _str(self, "detail", self.detail, 96)

    def to_wire(self) -> list[Any]:
        return [self.command_id, int(self.status), self.detail]


# --------------------------------------------------------------------------- status


@dataclass(frozen=True, slots=True)
class StatusQuery(Message):
    """client -> coordinator: ask for a state snapshot.  ``snapshot_id`` 0 = a fresh one; else
    re-send ``chunks`` (indices; empty = all) of that snapshot if the coordinator still has it."""

    TYPE: ClassVar[int] = 0x40
    query_id: int
    snapshot_id: int = 0
    chunks: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        _set(self, "query_id", _uint(self, "query_id", self.query_id, U32))
        _set(self, "snapshot_id", _uint(self, "snapshot_id", self.snapshot_id, U32))
        _set(self, "chunks", _uints(self, "chunks", self.chunks, U16, MAX_LIST))

    def to_wire(self) -> list[Any]:
        return [self.query_id, self.snapshot_id, self.chunks]


class _ModuleStateFields(NamedTuple):
    module: ModuleId
    alive: bool
    age_s: float
    status: HealthStatus
    faults: int
    epoch: int


class ModuleState(_ModuleStateFields):
    """One registry entry of the coordinator (inside :class:`StateSnapshot`)."""

    __slots__ = ()

    def __new__(
        cls,
        module: ModuleId,
        alive: bool,
        age_s: float,  # s since the last authentic datagram from it
        status: HealthStatus = HealthStatus.OK,
        faults: int = 0,  # Fault bits from its last heartbeat
        epoch: int = 0,  # its current boot epoch
    ) -> Self:
        return super().__new__(
            cls,
            _mid(cls, "module", module),
            _bool(cls, "alive", alive),
            _flt(cls, "age_s", age_s, 0.0),
            _enum(cls, "status", HealthStatus, status),
            _uint(cls, "faults", faults, U32),
            _uint(cls, "epoch", epoch, U32),
        )

    def to_wire(self) -> list[Any]:
        return [self.module.packed, self.alive, self.age_s, self.status, self.faults, self.epoch]


class _TopologyEdgeFields(NamedTuple):
    strut_id: int
    lower: ModuleId | None
    upper: ModuleId | None
    lower_track: int | None
    upper_track: int | None
    source: EdgeSource


class TopologyEdge(_TopologyEdgeFields):
    """A strut as an edge of the topology graph G (Sec. IV-C): lower node -> upper node, the
    direction of the strut z axis.  ``None`` = that connector is free (the paper's virtual node,
    whose id is the strut id)."""

    __slots__ = ()

    def __new__(
        cls,
        strut_id: int,
        lower: ModuleId | None,
        upper: ModuleId | None,
        lower_track: int | None = None,  # track id of this strut side on the lower node
        upper_track: int | None = None,
        source: EdgeSource = EdgeSource.NONE,
    ) -> Self:
        return super().__new__(
            cls,
            _uint(cls, "strut_id", strut_id, 12),
            _opt_mid(cls, "lower", lower),
            _opt_mid(cls, "upper", upper),
            _opt_uint(cls, "lower_track", lower_track, 0xFFFF),
            _opt_uint(cls, "upper_track", upper_track, 0xFFFF),
            _enum(cls, "source", EdgeSource, source),
        )

    def to_wire(self) -> list[Any]:
        return [
            self.strut_id,
            _pmid(self.lower),
            _pmid(self.upper),
            self.lower_track,
            self.upper_track,
            self.source,
        ]


class _PoseRecordFields(NamedTuple):
    module: ModuleId
    position: Vec3
    q: Quat


class PoseRecord(_PoseRecordFields):
    """A module pose in the root horizontal frame H_r (Alg. 1): ``position`` (m) and ``q`` =
    q_hr_module (module frame -> H_r)."""

    __slots__ = ()

    def __new__(cls, module: ModuleId, position: Vec3, q: Quat) -> Self:
        return super().__new__(
            cls,
            _mid(cls, "module", module),
            _floats(cls, "position", position, 3, 1e6),  # type: ignore[arg-type]
            _unit(cls, "q", q, 4),  # type: ignore[arg-type]
        )

    def to_wire(self) -> list[Any]:
        return [self.module.packed, self.position, self.q]


@dataclass(frozen=True, slots=True)
class StateSnapshot(Message):
    """coordinator -> client: one chunk of a state snapshot.  A snapshot is split into
    ``chunk_count`` self-contained chunks (each decodable alone, see :func:`snapshot_chunks`); a
    client merges the records of all chunks with the same ``snapshot_id`` and re-asks for missing
    ones with ``StatusQuery(snapshot_id=..., chunks=[...])``."""

    TYPE: ClassVar[int] = 0x41
    query_id: int
    snapshot_id: int  # >= 1
    chunk: int
    chunk_count: int
    stamp_ns: int
    root: ModuleId | None  # root node N_r of the spanning tree, frame H_r of the poses
    modules: tuple[ModuleState, ...] = ()
    edges: tuple[TopologyEdge, ...] = ()
    poses: tuple[PoseRecord, ...] = ()

    def __post_init__(self) -> None:
        _set(self, "query_id", _uint(self, "query_id", self.query_id, U32))
        _set(self, "snapshot_id", _uint(self, "snapshot_id", self.snapshot_id, U32, 1))
        _set(self, "chunk", _uint(self, "chunk", self.chunk, U16))
        _set(self, "chunk_count", _uint(self, "chunk_count", self.chunk_count, U16, 1))
        if self.chunk >= self.chunk_count:
            raise InvalidField("StateSnapshot.chunk: must be < chunk_count")
        _set(self, "stamp_ns", _uint(self, "stamp_ns", self.stamp_ns, U64))
        _set(self, "root", _opt_mid(self, "root", self.root))
        _set(self, "modules", _items(self, "modules", self.modules, ModuleState, MAX_LIST))
        _set(self, "edges", _items(self, "edges", self.edges, TopologyEdge, MAX_LIST))
        _set(self, "poses", _items(self, "poses", self.poses, PoseRecord, MAX_LIST))

    def to_wire(self) -> list[Any]:
        return [
            self.query_id,
            self.snapshot_id,
            self.chunk,
            self.chunk_count,
            self.stamp_ns,
            _pmid(self.root),
            [m.to_wire() for m in self.modules],
            [e.to_wire() for e in self.edges],
            [p.to_wire() for p in self.poses],
        ]


@dataclass(frozen=True, slots=True)
class ErrorReport(Message):
    """An authenticated peer's request could not be served (never sent in answer to a datagram
    that failed authentication: no amplification, no oracle)."""

    TYPE: ClassVar[int] = 0x7F
    code: ErrorCode
    ref_type: int = 0  # type byte of the offending message, 0 = none
    ref_id: int = 0  # its command_id / query_id / request_id, 0 = none
    detail: str = ""

    def __post_init__(self) -> None:
        _set(self, "code", _enum(self, "code", ErrorCode, self.code))
        _set(self, "ref_type", _uint(self, "ref_type", self.ref_type, U8))
        _set(self, "ref_id", _uint(self, "ref_id", self.ref_id, U32))
        _str(self, "detail", self.detail, MAX_DETAIL)

    def to_wire(self) -> list[Any]:
        return [int(self.code), self.ref_type, self.ref_id, self.detail]


#: type byte -> class; every message of protocol version 1
MESSAGE_TYPES: dict[int, type[Message]] = {
    c.TYPE: c
    for c in (
        Hello,
        Heartbeat,
        NodeReport,
        StrutReport,
        IdentifyRequest,
        BitStreamStart,
        BitStreamStop,
        VehicleTarget,
        MagnetHeight,
        WheelDrive,
        AssignTrack,
        AttachSide,
        StopAll,
        CommandAck,
        StatusQuery,
        StateSnapshot,
        ErrorReport,
    )
}
