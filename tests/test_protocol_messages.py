"""Protocol messages and codec: round trips of every message, SPEC examples, limits, chunking."""

from __future__ import annotations

import math
import re
import struct
from pathlib import Path

import msgpack
import numpy as np
import pytest

from freesn_agent.ids import Side
from protocol import codec
from protocol.codec import (
    MAX_DATAGRAM,
    OVERHEAD,
    decode,
    decode_payload,
    encode,
    parse_frame,
    snapshot_chunks,
)
from protocol.errors import (
    BadMagic,
    BadTag,
    InvalidField,
    Malformed,
    MessageTooLarge,
    Oversized,
    ProtocolError,
    Truncated,
    UnknownKey,
    UnknownType,
    Unsigned,
    UnsupportedVersion,
)
from protocol.examples import EXAMPLES, TEST_KEY, f32
from protocol.messages import (
    ALL,
    MAX_TRACKS,
    MESSAGE_TYPES,
    AckStatus,
    AssignTrack,
    AttachSide,
    Behave,
    BehaveAction,
    BitStreamStart,
    BitStreamStop,
    CommandAck,
    EdgeSource,
    ErrorCode,
    ErrorReport,
    Fault,
    Health,
    HealthStatus,
    Heartbeat,
    Hello,
    IdentifyRequest,
    IdSource,
    MagnetHeight,
    Message,
    ModuleId,
    ModuleKind,
    ModuleState,
    NodeReport,
    PoseRecord,
    StateSnapshot,
    StatusQuery,
    StopAll,
    StopReason,
    StrutReport,
    TargetFrame,
    TopologyEdge,
    Track,
    VehicleTarget,
    WheelDrive,
)
from protocol.signing import SwarmKey

SPEC = Path(__file__).resolve().parents[1] / "protocol" / "SPEC.md"
N1, S3, C0 = ModuleId.node(1), ModuleId.strut(3), ModuleId.coordinator()


def _unit(rng: np.random.Generator, n: int = 3) -> tuple[float, ...]:
    v = rng.standard_normal(n)
    return tuple(float(x) for x in v / np.linalg.norm(v))


def sample_messages(rng: np.random.Generator) -> list[Message]:
    """At least one instance of every message type, optional fields both set and unset."""
    tracks = tuple(
        Track(
            i,
            _unit(rng),
            float(rng.uniform()),
            *((i + 1, Side(i % 2), IdSource.DECODED) if i % 2 else (None, None, IdSource.NONE)),
            bool(i % 3 == 0),
        )
        for i in range(6)
    )
    msgs: list[Message] = [
        Hello("freesn-agent 0.1.0", 0.5, 0b1011, True),
        Hello("", 0.0),
        Heartbeat(
            3600.25,
            Health(
                HealthStatus.DEGRADED,
                int(Fault.SENSOR | Fault.BUS),
                99.5,
                12.3,
                17,
                "sensor 5 NACK",
            ),
        ),
        Heartbeat(0.0, Health()),
        NodeReport(2**63, _unit(rng, 4), (0.1, -0.2, 3.0), (1 << 42) - 1, tracks),
        NodeReport(0, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0),
        StrutReport(
            5,
            N1,
            _unit(rng, 4),
            0b1010011,
            (0.01, -0.015),
            -3.1,
            (N1, ModuleId.node(2)),
            (1.0, -1.0, 0.5, 0.25),
        ),
        StrutReport(5, None, _unit(rng, 4), 0, (0.0, 0.0), None, (None, None), (0.0,) * 4),
        IdentifyRequest(2**32 - 1, N1, 65535, _unit(rng), math.pi, 3, (1, 2, 4094), 2.0, 12),
        IdentifyRequest(1, N1, 0, _unit(rng), 0.1, 1),
        BitStreamStart(7, Side.UPPER, 2.0, 12, 0b110100110101, 3, 0.5),
        BitStreamStart(0, Side.LOWER, 1000.0, 64, 2**64 - 1),
        BitStreamStop(7, None, StopReason.IDENTIFIED),
        BitStreamStop(7, Side.LOWER, StopReason.TIMEOUT),
        VehicleTarget(1, Side.LOWER, _unit(rng), 0.75, TargetFrame.N),
        VehicleTarget(2, Side.UPPER, _unit(rng), None),
        MagnetHeight(3, Side.UPPER, -0.015),
        WheelDrive(4, Side.LOWER, 3.5, -3.5, 0.75),
        AssignTrack(5, 9, 12, Side.UPPER),
        AssignTrack(6, 9, None, None),
        AttachSide(7, Side.LOWER, N1, 9, True),
        AttachSide(8, Side.UPPER, None),
        StopAll(9),
        Behave(10, BehaveAction.START, "tetra-roll-step", 1),
        CommandAck(9, AckStatus.REJECTED, "height out of range"),
        StatusQuery(11, 0, ()),
        StatusQuery(12, 5, (0, 3, 65535)),
        StateSnapshot(
            11,
            1,
            0,
            2,
            123,
            N1,
            (
                ModuleState(N1, True, 0.5, HealthStatus.OK, 0, 99),
                ModuleState(S3, False, 12.0, HealthStatus.FAULT, int(Fault.IMU), 100),
            ),
            (
                TopologyEdge(3, N1, None, 4, None, EdgeSource.SEARCH),
                TopologyEdge(4, None, ModuleId.node(2), None, 1, EdgeSource.RECOVERED),
            ),
            (
                PoseRecord(N1, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
                PoseRecord(S3, (0.1, -0.2, 0.3), _unit(rng, 4)),
            ),
        ),
        StateSnapshot(1, 1, 0, 1, 0, None),
        ErrorReport(ErrorCode.BAD_REQUEST, 0x40, 11, "no such snapshot"),
    ]
    assert {type(m) for m in msgs} == set(MESSAGE_TYPES.values())
    return msgs


def _close(a: object, b: object) -> bool:
    """Equality up to float32 rounding (recursively through tuples)."""
    if isinstance(a, float) and isinstance(b, float):
        return math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-7)
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b, strict=True))
    if hasattr(a, "__dataclass_fields__") and type(a) is type(b):
        return all(_close(getattr(a, f), getattr(b, f)) for f in a.__dataclass_fields__)
    return a == b


def test_every_message_round_trips(rng: np.random.Generator) -> None:
    for i, m in enumerate(sample_messages(rng)):
        d = encode(m, src=N1, dst=C0, epoch=7, counter=i, key=TEST_KEY)
        assert len(d) <= MAX_DATAGRAM
        got = decode(d, TEST_KEY)
        assert (got.src, got.dst, got.epoch, got.counter, got.key_id) == (N1, C0, 7, i, 1)
        assert type(got.message) is type(m)
        assert _close(got.message, m), (m, got.message)
        # a second round trip is exact: the first one already rounded to float32
        d2 = encode(got.message, src=N1, dst=C0, epoch=7, counter=i, key=TEST_KEY)
        assert d2 == d


def test_records_types_after_decode(rng: np.random.Generator) -> None:
    m = sample_messages(rng)[4]
    got = decode(encode(m, src=N1, dst=C0, epoch=1, counter=1, key=TEST_KEY), TEST_KEY).message
    assert isinstance(got, NodeReport)
    assert all(type(t) is Track for t in got.tracks)
    t1 = got.tracks[1]
    assert t1.side is Side.UPPER and t1.id_source is IdSource.DECODED and t1.strut_id == 2
    assert got.tracks[0].side is None and type(got.tracks[0].p_n) is tuple


def _spec_blocks() -> dict[str, bytes]:
    text = SPEC.read_text(encoding="utf-8")
    blocks = re.findall(r"### (\w+) \((\d+) bytes\)\n```hex\n(.*?)```", text, re.S)
    out = {}
    for name, n, body in blocks:
        data = bytes.fromhex(body.replace("\n", " "))
        assert len(data) == int(n), name
        out[name] = data
    return out


def test_spec_examples_decode() -> None:
    blocks = _spec_blocks()
    assert set(blocks) == {e.name for e in EXAMPLES}
    for ex in EXAMPLES:
        got = decode(blocks[ex.name], TEST_KEY)
        assert got.message == ex.message, ex.name
        assert (got.src, got.dst, got.epoch, got.counter) == (ex.src, ex.dst, ex.epoch, ex.counter)
        assert ex.datagram() == blocks[ex.name], f"{ex.name}: SPEC is stale, regenerate it"


def test_spec_heartbeat_hand_decoding() -> None:
    d = _spec_blocks()["heartbeat"]
    assert d[:2] == b"FS" and d[2] == 1 and d[3] == Heartbeat.TYPE
    assert struct.unpack(">HHIQ", d[6:22]) == (0x0001, 0x2000, 1765000000, 41)
    assert msgpack.unpackb(d[22:-16]) == [12.5, [0, 0, 100.0, 12.5, 0, ""]]
    import hmac

    assert hmac.digest(bytes(range(32)), d[:-16], "sha256")[:16] == d[-16:]


def test_floats_are_float32_on_the_wire() -> None:
    m = MagnetHeight(1, Side.LOWER, 0.001)
    payload = codec.encode_payload(m)
    assert b"\xca" in payload and b"\xcb" not in payload
    got = decode_payload(MagnetHeight.TYPE, payload)
    assert isinstance(got, MagnetHeight)
    assert got.height_m == f32(0.001) and abs(got.height_m - 0.001) < 1e-10


def test_decoder_accepts_float64_and_trailing_fields() -> None:
    payload = msgpack.packb([1, 0, 0.005, "future field"], use_single_float=False)
    got = decode_payload(MagnetHeight.TYPE, payload)
    assert got == MagnetHeight(1, Side.LOWER, 0.005)


@pytest.mark.parametrize(
    ("build", "field"),
    [
        (lambda: Track(1, (1.0, 1.0, 0.0), 0.5), "p_n"),
        (lambda: Track(1, (1.0, 0.0, 0.0), 1.5), "score"),
        (lambda: Track(70000, (1.0, 0.0, 0.0), 0.5), "track_id"),
        (lambda: Track(1, (1.0, 0.0, 0.0), 0.5, 3, None), "Track"),
        (lambda: NodeReport(-1, (1.0, 0, 0, 0), (0.0, 0.0, 0.0), 0), "stamp_ns"),
        (lambda: NodeReport(0, (1.0, 0, 0, 0), (0.0, math.nan, 0.0), 0), "omega_n"),
        (
            lambda: NodeReport(
                0,
                (1.0, 0, 0, 0),
                (0.0, 0.0, 0.0),
                0,
                [Track(i, (1.0, 0.0, 0.0), 0.5) for i in range(MAX_TRACKS + 1)],
            ),
            "tracks",
        ),
        (lambda: MagnetHeight(1, 2, 0.0), "side"),  # type: ignore[arg-type]
        (lambda: MagnetHeight(1, Side.LOWER, math.inf), "height_m"),
        (lambda: Hello("x" * 65, 0.5), "software"),
        (lambda: Hello("x", 0.5, 0, 1), "reply"),  # type: ignore[arg-type]
        (lambda: BitStreamStart(1, Side.LOWER, 2.0, 4, 16), "frame"),
        (lambda: CommandAck(0), "command_id"),
        (lambda: StateSnapshot(1, 1, 2, 2, 0, None), "chunk"),
        (lambda: ModuleId(ModuleKind.ANY, 3), "ModuleId"),
        (lambda: IdentifyRequest(1, N1, 0, (0.0, 0.0, 1.0), 0.0, 1), "tolerance_rad"),
        (lambda: IdentifyRequest(1, N1, 0, (0.0, 0.0, 1.0), 0.1, 4), "sides"),
    ],
)
def test_invalid_fields_are_named(build, field: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(InvalidField, match=field) as ei:
        build()
    assert isinstance(ei.value, ValueError) and isinstance(ei.value, ProtocolError)


def test_numpy_inputs_are_normalised() -> None:
    t = Track(np.uint16(3), np.array([0.0, 0.0, 1.0]), np.float32(0.5))  # type: ignore[arg-type]
    assert type(t.track_id) is int and type(t.p_n) is tuple and type(t.p_n[0]) is float
    r = NodeReport(np.int64(5), np.array([1.0, 0, 0, 0]), np.zeros(3), 7, [t])  # type: ignore[arg-type]
    assert r.tracks == (t,) and type(r.stamp_ns) is int


def test_module_ids() -> None:
    assert ModuleId.strut(3).packed == 0x1003
    assert ModuleId.from_packed(0x2000) == ModuleId.coordinator()
    assert str(ModuleId.node(5)) == "node:5"
    assert ModuleId.broadcast().packed == 0xFFFF
    assert ModuleId.broadcast(ModuleKind.STRUT).packed == 0x1FFF
    s = ModuleId.strut(4)
    assert s.accepts(ModuleId.broadcast()) and s.accepts(ModuleId.broadcast(ModuleKind.STRUT))
    assert not s.accepts(ModuleId.broadcast(ModuleKind.NODE)) and not s.accepts(S3)
    with pytest.raises(InvalidField):
        ModuleId.from_packed(0x5001)  # unknown kind
    assert ModuleId.strut(ALL).is_broadcast


def test_oversize_refused_at_encode_with_clear_error() -> None:
    big = StateSnapshot(
        1,
        1,
        0,
        1,
        0,
        N1,
        (),
        (),
        tuple(
            PoseRecord(ModuleId.strut(i), (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0)) for i in range(40)
        ),
    )
    with pytest.raises(MessageTooLarge, match=r"StateSnapshot encodes to \d+ bytes.*1200"):
        encode(big, src=C0, dst=ModuleId.client(1), epoch=1, counter=1, key=TEST_KEY)
    with pytest.raises(ValueError):  # MessageTooLarge is a ValueError for local callers
        encode(big, src=C0, dst=ModuleId.client(1), epoch=1, counter=1, key=TEST_KEY)


def test_snapshot_chunking_fits_and_reassembles(rng: np.random.Generator) -> None:
    n = 100
    modules = [
        ModuleState(ModuleId(ModuleKind(i % 2), i), bool(i % 3), float(i), 0, i, 2**32 - 1)
        for i in range(n)
    ]
    edges = [
        TopologyEdge(i, ModuleId.node(i), ModuleId.node(i + 1), 65535, 65535, EdgeSource.DECODED)
        for i in range(n)
    ]
    poses = [
        PoseRecord(ModuleId.strut(i), tuple(rng.uniform(-50, 50, 3)), _unit(rng, 4))
        for i in range(n)
    ]
    chunks = snapshot_chunks(
        query_id=2**32 - 1,
        snapshot_id=2**32 - 1,
        stamp_ns=2**64 - 1,
        root=N1,
        modules=modules,
        edges=edges,
        poses=poses,
    )
    assert 4 <= len(chunks) <= 10
    got_m, got_e, got_p = [], [], []
    for c in chunks:
        d = encode(
            c, src=C0, dst=ModuleId.client(1), epoch=2**32 - 1, counter=2**64 - 1, key=TEST_KEY
        )
        assert len(d) <= MAX_DATAGRAM
        m = decode(d, TEST_KEY).message
        assert isinstance(m, StateSnapshot) and m.chunk_count == len(chunks)
        got_m += m.modules
        got_e += m.edges
        got_p += m.poses
    assert [m.module for m in got_m] == [m.module for m in modules]
    assert got_e == edges
    assert [p.module for p in got_p] == [p.module for p in poses]
    assert snapshot_chunks(query_id=1, snapshot_id=1, stamp_ns=0, root=None)[0].chunk_count == 1


def test_frame_errors() -> None:
    m = StopAll(1)
    d = encode(m, src=C0, dst=S3, epoch=1, counter=1, key=TEST_KEY)
    with pytest.raises(Oversized):
        parse_frame(d + bytes(MAX_DATAGRAM))
    with pytest.raises(Truncated):
        parse_frame(d[:10])
    with pytest.raises(Truncated):
        parse_frame(d[:OVERHEAD])
    with pytest.raises(BadMagic):
        parse_frame(b"XX" + d[2:])
    with pytest.raises(UnsupportedVersion):
        parse_frame(d[:2] + b"\x02" + d[3:])
    with pytest.raises(Unsigned):
        parse_frame(encode(m, src=C0, dst=S3, epoch=1, counter=1, key=None))
    with pytest.raises(BadTag):
        decode(d[:-1] + bytes([d[-1] ^ 1]), TEST_KEY)
    with pytest.raises(BadTag):
        decode(d, SwarmKey(bytes(32), 1))
    with pytest.raises(UnknownKey):
        decode(d, SwarmKey(bytes(32), 2))
    with pytest.raises(UnknownType):
        decode_payload(0x6E, msgpack.packb([1]))
    with pytest.raises(Malformed):
        decode_payload(StopAll.TYPE, msgpack.packb({"a": 1}))
    with pytest.raises(Malformed):
        decode_payload(StopAll.TYPE, msgpack.packb([1]) + b"\x00")  # trailing bytes
    with pytest.raises(Malformed):
        decode_payload(Hello.TYPE, msgpack.packb(["x" * 200, 0.5, 0, False]))  # > max_str_len
    with pytest.raises(Malformed):
        decode_payload(StatusQuery.TYPE, msgpack.packb([1, 1, list(range(65))]))
    with pytest.raises(Malformed):
        decode_payload(StopAll.TYPE, msgpack.packb([]))
    with pytest.raises(Malformed):
        decode_payload(StopAll.TYPE, msgpack.packb([True]))  # bool is not an int
