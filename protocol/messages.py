"""Typed protocol messages: each declared once, field by field, and the type-code registry.

Every message is a frozen, slotted dataclass whose fields, *in declaration order*, are the
elements of its msgpack payload array; nested records are immutable tuples.  A field is declared
once with its kind, limits, unit and meaning (:mod:`protocol.fields`); construction validation,
``to_wire``, ``from_wire`` (:mod:`protocol.schema`) and the field tables of SPEC.md section 5
(``python -m protocol.spec_tables``) all derive from that declaration.  Construction validates and
normalises every field, raising :class:`~protocol.errors.InvalidField` (a ``ValueError`` *and* a
``ProtocolError``) that names the field; decoding a payload constructs the class from the
received array, so the same checks guard the wire.

Units are SI (m, s, rad, rad/s); quaternions are ``(w, x, y, z)`` Hamilton, ``q_a_b`` maps frame b
into frame a (docs/ARCHITECTURE.md).  All floats travel as float32 (``codec`` packs with
``use_single_float=True``): 24-bit mantissa, i.e. ~1e-7 relative -- 0.06 µrad on a unit vector,
6 µm on a 50 m position, 5 ms on a day-long uptime.  Time stamps that need more are integers
(``stamp_ns``, nanoseconds of the sender's monotonic clock).

The module ids (:mod:`protocol.ids`), enums (:mod:`protocol.enums`) and limits
(:mod:`protocol.fields`) are re-exported here: ``from protocol import messages as pm;
pm.ModuleId, pm.Fault, pm.NodeReport``.
"""

from __future__ import annotations

import math
from typing import ClassVar

from .behave_messages import Behave, BehaviourState
from .enums import (
    AckStatus,
    BehaveAction,
    BehaviourPhase,
    Capability,
    EdgeSource,
    ErrorCode,
    Fault,
    HealthStatus,
    IdSource,
    SideMask,
    StopReason,
    StrutFlags,
    TargetFrame,
)
from .errors import InvalidField
from .ids import ALL, NUM_MAX, ModuleId, ModuleKind, Side
from .schema import (
    Command,
    Message,
    Record,
    enum_of,
    f32,
    flag,
    floats,
    message,
    module_id,
    nested,
    opt_f32,
    opt_id_pair,
    opt_module_id,
    opt_strut_side,
    opt_uint,
    quat,
    record,
    records,
    strut_side,
    text,
    u8,
    u16,
    u32,
    u64,
    uint,
    uints,
    unit3,
)
from .validators import MAX_DETAIL, MAX_LIST, MAX_TRACKS, U8, U16, U32, U64, UNIT_TOL, Quat, Vec3

__all__ = [
    "ALL",
    "MAX_DETAIL",
    "MAX_LIST",
    "MAX_MORE",
    "MAX_REASONS",
    "MAX_TRACKS",
    "MESSAGE_TYPES",
    "NUM_MAX",
    "RECORD_TYPES",
    "U8",
    "U16",
    "U32",
    "U64",
    "UNIT_TOL",
    "AckStatus",
    "AssignTrack",
    "AttachSide",
    "Behave",
    "BehaveAction",
    "BehaviourPhase",
    "BehaviourState",
    "BitStreamStart",
    "BitStreamStop",
    "Capability",
    "Command",
    "CommandAck",
    "EdgeSource",
    "ErrorCode",
    "ErrorReport",
    "Fault",
    "Health",
    "HealthStatus",
    "Heartbeat",
    "Hello",
    "IdSource",
    "IdentifyItem",
    "IdentifyRequest",
    "MagnetHeight",
    "Message",
    "ModuleId",
    "ModuleKind",
    "ModuleState",
    "NodeReport",
    "PoseRecord",
    "Quat",
    "Record",
    "Side",
    "SideMask",
    "StateSnapshot",
    "StatusQuery",
    "StopAll",
    "StopReason",
    "StrutFlags",
    "StrutReport",
    "TargetFrame",
    "TopologyEdge",
    "Track",
    "Vec3",
    "VehicleTarget",
    "WheelDrive",
]


_COMMAND_ID = "unique per sender and epoch, increasing; 0 = let the link assign one"
_DROPS = (
    "the sender's cumulative link drops by reason, in the order of section 6 (oversized, "
    "truncated, bad_magic, version, unsigned, unknown_key, bad_tag, misaddressed, replay, "
    "stale_epoch, unknown_type, malformed, counter_jump); saturating"
)
#: at most this many drop reasons travel in ``drops`` (room for reasons a later revision adds)
MAX_REASONS = 16
_NODE = (ModuleKind.NODE,)
_NODE_OR_STRUT = (ModuleKind.NODE, ModuleKind.STRUT)


# --------------------------------------------------------------------------- hello / heartbeat


@message
class Hello(Message):
    """Announce a module (on start, and in answer to a Hello with ``reply``)."""

    TYPE: ClassVar[int] = 0x01
    software: str = text(64, doc="e.g. `freesn-agent 0.1.0`")
    heartbeat_interval_s: float = f32(0.0, 3600.0, unit="s", doc="the sender's heartbeat period")
    capabilities: int = u32(flags=Capability, default=0, doc="what the sender can do")
    reply: bool = flag(default=False, doc="ask the receiver to answer with its own Hello")


@record
class Health(Record):
    """A module's health (inside :class:`Heartbeat`)."""

    status: HealthStatus = enum_of(HealthStatus, default=HealthStatus.OK)
    faults: int = u32(flags=Fault, default=0, doc="faults now")
    loop_hz: float = f32(
        0.0, 1e6, default=0.0, unit="Hz", doc="achieved rate of the main estimator loop"
    )
    battery_v: float | None = opt_f32(0.0, 1000.0, default=None, unit="V", doc="nil: not measured")
    errors: int = u32(default=0, doc="cumulative sensor/bus errors since boot (saturating)")
    detail: str = text(96, default="", doc="free text for humans")


@message
class Heartbeat(Message):
    """Liveness and health, every ``heartbeat_interval_s`` (default 0.5 s); ``drops`` are the
    sender's link statistics (cumulative drops by reason, ``protocol.errors.DROP_REASONS``
    order)."""

    TYPE: ClassVar[int] = 0x02
    uptime_s: float = f32(0.0, unit="s", doc="since the sender's link started")
    health: Health = nested(Health, doc="the sender's health")
    drops: tuple[int, ...] = uints(
        U32,
        MAX_REASONS,
        default=(),
        added=True,
        doc=_DROPS,
    )


# --------------------------------------------------------------------------- reports


@record
class Track(Record):
    """One tracked magnet array seen by a node (inside :class:`NodeReport`).  Identity:
    ``strut_id``, ``side`` and ``id_source`` are all set or all unset."""

    track_id: int = u16(doc="stable while the tracker follows the array")
    p_n: Vec3 = unit3(
        doc="unit vector from the node centre to the magnet array centre, frame N (Sec. III-B)"
    )
    score: float = f32(0.0, 1.0, doc="existence probability C_k of the detection")
    strut_id: int | None = opt_uint(NUM_MAX, default=None, doc="identity, when known")
    side: Side | None = opt_strut_side(default=None)
    id_source: IdSource = enum_of(IdSource, default=IdSource.NONE, doc="how the identity is known")
    decoding: bool = flag(default=False, doc="a magnetic bit decoder runs on this track")
    TOGETHER: ClassVar[tuple[str, ...]] = ("strut_id", "side", "id_source")


@message
class NodeReport(Message):
    """A node's estimate: its tracks and orientation; at the localizer rate (>= 20 Hz)."""

    TYPE: ClassVar[int] = 0x10
    stamp_ns: int = u64(unit="ns", doc="sender's monotonic clock")
    q_h_n: Quat = quat(doc="node orientation N → H (node filter, Sec. IV-B1)")
    omega_n: Vec3 = floats(
        3, lim=1e4, unit="rad/s", doc="gyro rate of the node in N (for strut gyrodometry, Eq. 13)"
    )
    sensor_ok: int = u64(doc="bit m set = magnetometer m healthy (m = 0..41)")
    tracks: tuple[Track, ...] = records(
        Track, MAX_TRACKS, default=(), doc="the magnet arrays the node tracks"
    )


@message
class StrutReport(Message):
    """A strut's estimate and status; at the strut filter report rate (default 20 Hz)."""

    TYPE: ClassVar[int] = 0x11
    stamp_ns: int = u64(unit="ns", doc="sender's monotonic clock")
    ref_node: ModuleId | None = opt_module_id(
        kinds=_NODE,
        doc="node whose H frame `q_h_s` refers to (Sec. IV-B2: the lower connector's node if "
        "both attached); nil = none attached (tilt only, yaw arbitrary)",
    )
    q_h_s: Quat = quat(doc="strut orientation S → H_ref")
    flags: int = u32(flags=StrutFlags, doc="status")
    magnet_height: tuple[float, float] = floats(
        2, lim=1.0, unit="m", doc="(lower, upper) magnet heights (Table I range [-0.015, 0.010])"
    )
    yaw_diff: float | None = opt_f32(
        -7.0,
        7.0,
        unit="rad",
        doc="ψ_Sj = yaw of the upper node's H in the lower node's H (Sec. IV-B3); nil unless "
        "both attached",
    )
    attached: tuple[ModuleId | None, ModuleId | None] = opt_id_pair(
        ("lower", "upper"), kinds=_NODE, doc="(lower, upper) node as assigned by AttachSide"
    )
    wheel_speed: tuple[float, float, float, float] = floats(
        4, lim=1e4, unit="rad/s", doc="lower-left, lower-right, upper-left, upper-right"
    )
    done: tuple[int, ...] = uints(
        U32,
        8,
        default=(),
        added=True,
        doc="command ids of the last VehicleTarget / MagnetHeight carried out (target reached, "
        "lifter at the height), most recent last, each repeated for 5 s",
    )
    q_h_s_cov: tuple[float, float, float, float, float, float] = floats(
        6,
        lim=10.0,
        unit="rad²",
        default=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        added=True,
        doc="covariance of the `q_h_s` error as a rotation vector ε in H_ref (q̂ = exp(ε) ⊗ q), "
        "upper triangle xx, xy, xz, yy, yz, zz; all zero = not given",
    )
    yaw_var: float | None = opt_f32(
        0.0,
        100.0,
        unit="rad²",
        default=None,
        added=True,
        doc="variance of `yaw_diff`; nil = not given",
    )


# --------------------------------------------------------------------------- identification


@record
class IdentifyItem(Record):
    """One more open track of an aggregated :class:`IdentifyRequest` (fields 0-3 of it)."""

    request_id: int = u32(doc="one per unknown track, as IdentifyRequest.request_id")
    node: ModuleId = module_id(kinds=_NODE, doc="the node that sees the unknown magnet array")
    track_id: int = u16(doc="that node's track")
    z_est_h: Vec3 = unit3(doc="as IdentifyRequest.z_est_h, for this track")


#: tracks in ``IdentifyRequest.more`` (1 + 32 tracks: 71 + 32 x 31 bytes fits a datagram)
MAX_MORE = 32


@message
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
    request_id: int = u32(doc="one per unknown track; repeats keep it (receivers de-duplicate)")
    node: ModuleId = module_id(kinds=_NODE, doc="the node that sees the unknown magnet array")
    track_id: int = u16(doc="that node's track")
    z_est_h: Vec3 = unit3(
        doc="estimated strut z axis in the node's H frame **if the LOWER side is attached**: "
        "`R_h_n · p_n` (Sec. IV-A, z_S = p for the lower array); for the UPPER side the axis "
        "is `-z_est_h`"
    )
    tolerance_rad: float = f32(
        1e-9, math.pi, unit="rad", doc="accept a side whose axis matches within this angle"
    )
    sides: int = uint(2, lo=1, flags=SideMask, doc="which sides may answer")
    candidates: tuple[int, ...] = uints(
        12,
        MAX_LIST,
        at_most=NUM_MAX,
        default=(),
        doc="strut ids allowed to answer; empty = any not yet identified",
    )
    bit_rate_hz: float = f32(
        1e-3, 1000.0, default=2.0, unit="Hz", doc="magnetic bit rate (Sec. III-C: ~2 bit/s)"
    )
    frame_bits: int = uint(
        7, at_most=64, default=0, doc="expected frame length in bits; 0 = the encoder default"
    )
    more: tuple[IdentifyItem, ...] = records(
        IdentifyItem,
        MAX_MORE,
        default=(),
        added=True,
        doc="further open tracks in the same request, each answered like fields 0-3 with the "
        "shared fields 4-8",
    )

    def split(self) -> list[IdentifyRequest]:
        """One single-track request per open track (the first is this one without ``more``):
        what a revision-1.0 receiver would have been sent one by one.  Equal to
        ``dataclasses.replace(first, request_id=..., ...)`` per item, but built by copying the
        slots: every value comes from this validated request or its validated items, of the
        same field kinds, so the constructor's checks (~7 µs a copy, 33 per datagram) are not
        repeated."""
        if not self.more:
            return [self]
        out = [_track_copy(self, self.request_id, self.node, self.track_id, self.z_est_h)]
        for i in self.more:
            out.append(_track_copy(self, i.request_id, i.node, i.track_id, i.z_est_h))
        return out


#: IdentifyRequest's slots (field order) and the four an IdentifyItem replaces
_IR_SLOTS = tuple(IdentifyRequest.__dict__[f.name] for f in IdentifyRequest.WIRE_FIELDS)
_IR_TRACK = frozenset({"request_id", "node", "track_id", "z_est_h", "more"})
_IR_SHARED = tuple(
    d
    for f, d in zip(IdentifyRequest.WIRE_FIELDS, _IR_SLOTS, strict=True)
    if f.name not in _IR_TRACK
)
_ir_request_id, _ir_node, _ir_track_id, _ir_z_est_h, _ir_more = (
    IdentifyRequest.__dict__[k].__set__
    for k in ("request_id", "node", "track_id", "z_est_h", "more")
)


def _track_copy(
    req: IdentifyRequest, request_id: int, node: ModuleId, track_id: int, z_est_h: Vec3
) -> IdentifyRequest:
    """``req`` for one track, without ``more``; the values must be validated ones (see
    :meth:`IdentifyRequest.split`)."""
    out: IdentifyRequest = object.__new__(IdentifyRequest)
    for d in _IR_SHARED:
        d.__set__(out, d.__get__(req))
    _ir_request_id(out, request_id)
    _ir_node(out, node)
    _ir_track_id(out, track_id)
    _ir_z_est_h(out, z_est_h)
    _ir_more(out, ())
    return out


@message
class BitStreamStart(Message):
    """A magnetic bit frame (Sec. III-C) starts on ``side`` of a strut.

    strut -> coordinator: "I am encoding" (the answer to an IdentifyRequest, ``request_id``
    echoed); coordinator -> strut: "encode" (``request_id`` chosen by the coordinator).
    ``frame`` holds ``n_bits`` bits, the first transmitted bit is the most significant; the bit
    layout (start bits, side bit, strut id, check bits) belongs to the encoder/decoder, the
    protocol carries it so a receiver can cross-check what the node decodes.
    """

    TYPE: ClassVar[int] = 0x21
    request_id: int = u32(doc="0 = unsolicited")
    side: Side = strut_side(doc="the connector whose magnet array encodes")
    bit_rate_hz: float = f32(1e-3, 1000.0, unit="Hz", doc="magnetic bit rate")
    n_bits: int = uint(7, lo=1, at_most=64, doc="frame length")
    frame: int = u64(doc="the bits, < 2^n_bits; the first transmitted is the most significant")
    repeats: int = u8(default=0, doc="frames to send; 0 = until BitStreamStop")
    start_delay_s: float = f32(0.0, 600.0, default=0.0, unit="s", doc="from receipt to first bit")

    def _validate(self) -> None:
        if self.frame >> self.n_bits:
            raise InvalidField(
                f"BitStreamStart.frame: {self.frame} out of range 0..{(1 << self.n_bits) - 1}"
            )


@message
class BitStreamStop(Message):
    """End of a magnetic bit stream: strut -> coordinator (finished/aborted) or coordinator ->
    strut (stop: identified or cancelled).  ``side`` None = both sides."""

    TYPE: ClassVar[int] = 0x22
    request_id: int = u32(doc="of the BitStreamStart")
    side: Side | None = opt_strut_side(doc="nil = both")
    reason: StopReason = enum_of(StopReason)


# --------------------------------------------------------------------------- commands


@message
class VehicleTarget(Command):
    """Drive vehicle ``side`` to the target direction (shortest-arc controller, Eq. 21-25)."""

    TYPE: ClassVar[int] = 0x30
    command_id: int = u32(doc=_COMMAND_ID)
    side: Side = strut_side()
    target: Vec3 = unit3(doc="H_i r (or N_i r): the target direction, in the frame `frame`")
    heading: float | None = opt_f32(
        -7.0,
        7.0,
        default=None,
        unit="rad",
        doc="in tangent_basis(target); nil = keep the arrival heading",
    )
    frame: TargetFrame = enum_of(TargetFrame, default=TargetFrame.H, doc="frame of `target`")


@message
class MagnetHeight(Command):
    """Move the magnet array of ``side`` to ``height_m`` (Table I range [-0.015, 0.010] m; the
    agent rejects heights outside its ModuleSpec)."""

    TYPE: ClassVar[int] = 0x31
    command_id: int = u32(doc=_COMMAND_ID)
    side: Side = strut_side()
    height_m: float = f32(-0.1, 0.1, unit="m", doc="the agent rejects heights outside its spec")


@message
class WheelDrive(Command):
    """Open-loop wheel speeds for ``duration_s`` (then stop) on vehicle ``side``."""

    TYPE: ClassVar[int] = 0x32
    command_id: int = u32(doc=_COMMAND_ID)
    side: Side = strut_side()
    left_rad_s: float = f32(-1e3, 1e3, unit="rad/s", doc="left wheel speed")
    right_rad_s: float = f32(-1e3, 1e3, unit="rad/s", doc="right wheel speed")
    duration_s: float = f32(0.0, 60.0, unit="s", doc="open loop: the wheels stop after it")


@message
class AssignTrack(Command):
    """coordinator -> node: track ``track_id`` is ``side`` of strut ``strut_id`` (found by the
    pose search or the decoder); ``None``/``None`` clears it.  The node then reports the identity
    with ``IdSource.ASSIGNED``, so a restarted coordinator recovers it from reports."""

    TYPE: ClassVar[int] = 0x33
    command_id: int = u32(doc=_COMMAND_ID)
    track_id: int = u16(doc="a track of the receiving node")
    strut_id: int | None = opt_uint(NUM_MAX, doc="nil (with side nil): clear the identity")
    side: Side | None = opt_strut_side()
    TOGETHER: ClassVar[tuple[str, ...]] = ("strut_id", "side")


@message
class AttachSide(Command):
    """coordinator -> strut: connector ``side`` is on ``node`` (``None``: detached), seen there
    as track ``track_id``; ``reference`` marks the node whose H frame the strut filter uses
    (Sec. IV-B2: the lower connector's node when both are attached)."""

    TYPE: ClassVar[int] = 0x34
    command_id: int = u32(doc=_COMMAND_ID)
    side: Side = strut_side()
    node: ModuleId | None = opt_module_id(kinds=_NODE, doc="nil: detached")
    track_id: int | None = opt_uint(0xFFFF, default=None, doc="the track of this side on `node`")
    reference: bool = flag(default=False, doc="`node` is the strut filter's reference node")


@message
class StopAll(Command):
    """Stop every motion (wheels, lifters, bit streams) now."""

    TYPE: ClassVar[int] = 0x35
    command_id: int = u32(doc=_COMMAND_ID)


@message
class CommandAck(Message):
    """Answer to a command; a retransmitted duplicate gets the very same ack."""

    TYPE: ClassVar[int] = 0x3F
    command_id: int = u32(lo=1, doc="of the command answered")
    status: AckStatus = enum_of(AckStatus, default=AckStatus.OK)
    detail: str = text(96, default="", doc="free text for humans")


# --------------------------------------------------------------------------- status


@message
class StatusQuery(Message):
    """client -> coordinator: ask for a state snapshot.  ``snapshot_id`` 0 = a fresh one; else
    re-send ``chunks`` (indices; empty = all) of that snapshot if the coordinator still has it."""

    TYPE: ClassVar[int] = 0x40
    query_id: int = u32(doc="echoed in the answer")
    snapshot_id: int = u32(default=0, doc="0 = a fresh snapshot")
    chunks: tuple[int, ...] = uints(U16, MAX_LIST, default=(), doc="chunks to re-send; empty = all")


@record
class ModuleState(Record):
    """One registry entry of the coordinator (inside :class:`StateSnapshot`)."""

    module: ModuleId = module_id()
    alive: bool = flag(doc="up: an authentic datagram within the peer timeout")
    age_s: float = f32(0.0, unit="s", doc="since its last authentic datagram")
    status: HealthStatus = enum_of(HealthStatus, default=HealthStatus.OK, doc="Health status")
    faults: int = u32(flags=Fault, default=0, doc="from its last heartbeat")
    epoch: int = u32(default=0, doc="its current boot epoch")
    drops: int = u32(
        default=0,
        added=True,
        doc="link drops it reported in its last heartbeat (sum over the reasons)",
    )
    loop_hz: float = f32(
        0.0, 1e6, default=0.0, added=True, unit="Hz", doc="its main loop rate (last heartbeat)"
    )
    errors: int = u32(default=0, added=True, doc="its cumulative sensor/bus errors")
    detail: str = text(96, default="", added=True, doc="its last error text")
    drops_by_reason: tuple[int, ...] = uints(U32, MAX_REASONS, default=(), added=True, doc=_DROPS)


@record
class TopologyEdge(Record):
    """A strut as an edge of the topology graph G (Sec. IV-C): lower node -> upper node, the
    direction of the strut z axis.  ``None`` = that connector is free (the paper's virtual node,
    whose id is the strut id)."""

    strut_id: int = uint(12, at_most=NUM_MAX, doc="the strut (the edge)")
    lower: ModuleId | None = opt_module_id(kinds=_NODE, doc="nil = the paper's virtual node")
    upper: ModuleId | None = opt_module_id(kinds=_NODE, doc="nil = the paper's virtual node")
    lower_track: int | None = opt_uint(0xFFFF, default=None, doc="track of this strut side")
    upper_track: int | None = opt_uint(0xFFFF, default=None, doc="track of this strut side")
    source: EdgeSource = enum_of(EdgeSource, default=EdgeSource.NONE)


@record
class PoseRecord(Record):
    """A module pose in the root horizontal frame H_r (Alg. 1): ``position`` (m) and ``q`` =
    q_hr_module (module frame -> H_r)."""

    module: ModuleId = module_id(kinds=_NODE_OR_STRUT)
    position: Vec3 = floats(3, lim=1e6, unit="m", doc="in H_r of the root node")
    q: Quat = quat(doc="module → H_r")


@message
class StateSnapshot(Message):
    """coordinator -> client: one chunk of a state snapshot.  A snapshot is split into
    ``chunk_count`` self-contained chunks (each decodable alone, see
    :func:`~protocol.codec.snapshot_chunks`); a client merges the records of all chunks with the
    same ``snapshot_id`` and re-asks for missing ones with
    ``StatusQuery(snapshot_id=..., chunks=[...])``."""

    TYPE: ClassVar[int] = 0x41
    query_id: int = u32(doc="of the StatusQuery answered")
    snapshot_id: int = u32(lo=1)
    chunk: int = u16(doc="< chunk_count")
    chunk_count: int = u16(lo=1)
    stamp_ns: int = u64(unit="ns", doc="sender's monotonic clock")
    root: ModuleId | None = opt_module_id(
        kinds=_NODE, doc="root node N_r of the spanning tree, frame H_r of the poses"
    )
    modules: tuple[ModuleState, ...] = records(
        ModuleState, MAX_LIST, default=(), doc="registry entries"
    )
    edges: tuple[TopologyEdge, ...] = records(
        TopologyEdge, MAX_LIST, default=(), doc="edges of the topology graph G"
    )
    poses: tuple[PoseRecord, ...] = records(PoseRecord, MAX_LIST, default=(), doc="module poses")
    drops: tuple[int, ...] = uints(
        U32,
        MAX_REASONS,
        default=(),
        added=True,
        doc="the coordinator's own cumulative link drops by reason, order of section 6",
    )
    behaviours: tuple[BehaviourState, ...] = records(
        BehaviourState,
        MAX_LIST,
        default=(),
        added=True,
        doc="library behaviours: the running / last one, then those matching the topology",
    )

    def _validate(self) -> None:
        if self.chunk >= self.chunk_count:
            raise InvalidField("StateSnapshot.chunk: must be < chunk_count")


@message
class ErrorReport(Message):
    """An authenticated peer's request could not be served (never sent in answer to a datagram
    that failed authentication: no amplification, no oracle)."""

    TYPE: ClassVar[int] = 0x7F
    code: ErrorCode = enum_of(ErrorCode, bits=U16)
    ref_type: int = u8(default=0, doc="type byte of the offending message, 0 = none")
    ref_id: int = u32(default=0, doc="its command_id / query_id / request_id, 0 = none")
    detail: str = text(MAX_DETAIL, default="", doc="free text for humans")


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
        Behave,
        CommandAck,
        StatusQuery,
        StateSnapshot,
        ErrorReport,
    )
}
#: the records nested in messages
RECORD_TYPES: tuple[type[Record], ...] = (
    Health,
    Track,
    IdentifyItem,
    ModuleState,
    TopologyEdge,
    PoseRecord,
    BehaviourState,
)
