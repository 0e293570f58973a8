"""Wire bytes and error texts pinned against ``tests/data/protocol_golden.json``.

The JSON was generated with the implementation before the declarative rewrite of
``protocol/messages.py`` (``_generate()`` below, run once against that implementation), so these
tests prove that every message type still encodes to the very same payload and datagram bytes,
decodes back to an equal message, and that invalid values fail with the same exception type and
text.  Do not regenerate it to make a failing test pass: a difference is a wire-format change.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from freesn_agent.ids import Side
from protocol.codec import decode, decode_payload, encode, encode_payload
from protocol.examples import TEST_KEY, f32
from protocol.messages import (
    MESSAGE_TYPES,
    AckStatus,
    AssignTrack,
    AttachSide,
    Behave,
    BehaveAction,
    BehaviourPhase,
    BehaviourState,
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
    StrutFlags,
    StrutReport,
    TargetFrame,
    TopologyEdge,
    Track,
    VehicleTarget,
    WheelDrive,
)

GOLDEN = Path(__file__).resolve().parent / "data" / "protocol_golden.json"
N1, N2, S3, C0 = ModuleId.node(1), ModuleId.node(2), ModuleId.strut(3), ModuleId.coordinator()


def _datagram(m: Message) -> bytes:
    return encode(m, src=N1, dst=C0, epoch=1_765_000_000, counter=77, key=TEST_KEY)


def golden_messages() -> list[tuple[str, Message]]:
    """Representative instances of every message type: optional fields set and unset, floats
    not representable in float32, enums given as ints, sequences as lists / numpy arrays."""
    q = (0.5, -0.5, 0.5, 0.5)
    tracks = (
        Track(1, (0.0, f32(0.6), f32(0.8)), 0.97, 3, Side.LOWER, IdSource.DECODED),
        Track(2, (0.8, 0.0, -0.6), 0.1, 4094, Side.UPPER, IdSource.ASSIGNED, True),
        Track(65535, (0.0, 0.0, -1.0), 0.0),
        Track(np.uint16(9), np.array([1.0, 0.0, 0.0]), np.float32(1.0), decoding=True),  # type: ignore[arg-type]
    )
    return [
        ("hello", Hello("freesn-agent 0.1.0", 0.5, 0b1011, True)),
        ("hello_defaults", Hello("", 0.0)),
        ("hello_utf8", Hello("ß" * 32, 3600.0, 2**32 - 1, False)),
        (
            "heartbeat",
            Heartbeat(
                3600.25,
                Health(HealthStatus.DEGRADED, int(Fault.SENSOR | Fault.BUS), 99.5, 12.3, 17, "x"),
            ),
        ),
        ("heartbeat_defaults", Heartbeat(0.0, Health())),
        ("heartbeat_from_list", Heartbeat(1e9, [3, 1023, 1e6, None, 2**32 - 1, "y" * 96])),  # type: ignore[arg-type]
        ("node_report", NodeReport(2**64 - 1, q, (0.1, -0.2, 3.0), (1 << 42) - 1, tracks)),
        ("node_report_empty", NodeReport(0, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0)),
        (
            "node_report_numpy",
            NodeReport(
                np.int64(5),  # type: ignore[arg-type]
                np.array([0.0, 0.0, 0.0, 1.0]),  # type: ignore[arg-type]
                np.array([1e4, -1e4, 0.123456789]),  # type: ignore[arg-type]
                7,
                [(5, [0.0, 1.0, 0.0], 0.5, None, None, 0, False)],  # type: ignore[arg-type]
            ),
        ),
        (
            "strut_report",
            StrutReport(
                5,
                N1,
                q,
                int(StrutFlags.LOWER_ATTACHED | StrutFlags.FILTER_CONVERGED),
                (0.01, -0.015),
                -3.1,
                (N1, N2),
                (1.0, -1.0, 0.5, 0.25),
            ),
        ),
        (
            "strut_report_unset",
            StrutReport(0, None, (1.0, 0.0, 0.0, 0.0), 0, (0.0, 0.0), None, [None, None], [0] * 4),  # type: ignore[arg-type]
        ),
        (
            "identify_request",
            IdentifyRequest(
                2**32 - 1, N1, 65535, (0.6, 0.0, 0.8), math.pi, 3, (1, 2, 4094), 2.5, 64
            ),
        ),
        ("identify_request_defaults", IdentifyRequest(1, N2, 0, (0.0, 0.0, -1.0), 0.1, 1)),
        ("bit_stream_start", BitStreamStart(7, Side.UPPER, 2.0, 12, 0b110100110101, 3, 0.5)),
        ("bit_stream_start_max", BitStreamStart(0, 0, 1000.0, 64, 2**64 - 1)),  # type: ignore[arg-type]
        ("bit_stream_stop", BitStreamStop(7, None, StopReason.IDENTIFIED)),
        ("bit_stream_stop_side", BitStreamStop(8, Side.LOWER, 3)),  # type: ignore[arg-type]
        ("vehicle_target", VehicleTarget(1, Side.LOWER, (0.0, 0.6, 0.8), 0.75, TargetFrame.N)),
        ("vehicle_target_defaults", VehicleTarget(2, Side.UPPER, (1.0, 0.0, 0.0))),
        ("magnet_height", MagnetHeight(3, Side.UPPER, -0.015)),
        ("wheel_drive", WheelDrive(4, Side.LOWER, 3.5, -3.5, 0.75)),
        ("assign_track", AssignTrack(5, 9, 12, Side.UPPER)),
        ("assign_track_clear", AssignTrack(6, 9, None, None)),
        ("attach_side", AttachSide(7, Side.LOWER, N1, 9, True)),
        ("attach_side_detached", AttachSide(8, Side.UPPER, None)),
        ("stop_all", StopAll(9)),
        ("command_ack", CommandAck(9, AckStatus.REJECTED, "height out of range")),
        ("command_ack_defaults", CommandAck(2**32 - 1)),
        ("status_query", StatusQuery(11)),
        ("status_query_chunks", StatusQuery(12, 5, [0, 3, 65535])),  # type: ignore[arg-type]
        (
            "state_snapshot",
            StateSnapshot(
                11,
                1,
                0,
                2,
                123,
                N1,
                (
                    ModuleState(N1, True, 0.5, HealthStatus.OK, 0, 99),
                    ModuleState(S3, False, 12.0, HealthStatus.FAULT, int(Fault.IMU), 2**32 - 1),
                    ModuleState(ModuleId(ModuleKind.CLIENT, 7), True, 0.0),
                ),
                (
                    TopologyEdge(3, N1, None, 4, None, EdgeSource.SEARCH),
                    TopologyEdge(4, None, N2, None, 1, EdgeSource.RECOVERED),
                    TopologyEdge(4094, N1, N2),
                ),
                (
                    PoseRecord(N1, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
                    PoseRecord(S3, (0.1, -0.2, 1e6), q),
                ),
            ),
        ),
        ("state_snapshot_empty", StateSnapshot(1, 1, 0, 1, 0, None)),
        ("error_report", ErrorReport(ErrorCode.BAD_REQUEST, 0x40, 11, "no such snapshot")),
        ("error_report_defaults", ErrorReport(6)),  # type: ignore[arg-type]
        # added with the behaviour runner (issue 13): new bytes, appended; none above changed
        ("behave", Behave(10, BehaveAction.START, "tetra-roll-step", 1)),
        ("behave_stop", Behave(11, BehaveAction.STOP)),
        (
            "strut_report_done",
            StrutReport(6, N1, q, 0, (0.0, 0.0), None, (N1, None), (0.0,) * 4, (7, 2**32 - 1)),  # type: ignore[arg-type]
        ),
        (
            "state_snapshot_behaviours",
            StateSnapshot(
                3,
                9,
                0,
                1,
                5,
                N1,
                behaviours=(
                    BehaviourState(
                        "tetra-roll-step",
                        BehaviourPhase.FAILED,
                        1,
                        3,
                        12.5,
                        1,
                        (1, 2, 3, 4),
                        (1, 2, 3, 4, 5, 6, 7),
                        0b100,
                        "step 1: strut:7 lost",
                    ),
                    BehaviourState("fig9-wave", BehaviourPhase.MATCHES, 0, 4, 0.0, 6),
                ),
            ),
        ),
    ]


#: invalid constructions and payloads; each fails on exactly one field or rule
BAD: dict[str, Callable[[], object]] = {
    "track_p_n_norm": lambda: Track(1, (1.0, 1.0, 0.0), 0.5),
    "track_p_n_len": lambda: Track(1, (1.0, 0.0), 0.5),  # type: ignore[arg-type]
    "track_p_n_str": lambda: Track(1, "abc", 0.5),  # type: ignore[arg-type]
    "track_score": lambda: Track(1, (1.0, 0.0, 0.0), 1.5),
    "track_score_nan": lambda: Track(1, (1.0, 0.0, 0.0), math.nan),
    "track_score_str": lambda: Track(1, (1.0, 0.0, 0.0), "x"),  # type: ignore[arg-type]
    "track_id": lambda: Track(70000, (1.0, 0.0, 0.0), 0.5),
    "track_id_bool": lambda: Track(True, (1.0, 0.0, 0.0), 0.5),
    "track_id_float": lambda: Track(1.0, (1.0, 0.0, 0.0), 0.5),  # type: ignore[arg-type]
    "track_identity": lambda: Track(1, (1.0, 0.0, 0.0), 0.5, 3, None),
    "track_strut_id": lambda: Track(1, (1.0, 0.0, 0.0), 0.5, 4095, Side.LOWER, 1),  # type: ignore[arg-type]
    "track_side": lambda: Track(1, (1.0, 0.0, 0.0), 0.5, 3, 2, 1),  # type: ignore[arg-type]
    "track_id_source": lambda: Track(1, (1.0, 0.0, 0.0), 0.5, 3, 0, 7),  # type: ignore[arg-type]
    "track_decoding": lambda: Track(1, (1.0, 0.0, 0.0), 0.5, decoding=1),  # type: ignore[arg-type]
    "node_report_stamp": lambda: NodeReport(-1, (1.0, 0, 0, 0), (0.0, 0.0, 0.0), 0),
    "node_report_omega": lambda: NodeReport(0, (1.0, 0, 0, 0), (0.0, math.nan, 0.0), 0),
    "node_report_omega_big": lambda: NodeReport(0, (1.0, 0, 0, 0), (0.0, 1e5, 0.0), 0),
    "node_report_q": lambda: NodeReport(0, (1.0, 1.0, 0, 0), (0.0, 0.0, 0.0), 0),
    "node_report_sensor_ok": lambda: NodeReport(0, (1.0, 0, 0, 0), (0.0, 0.0, 0.0), 2**64),
    "node_report_tracks_many": lambda: NodeReport(
        0, (1.0, 0, 0, 0), (0.0, 0.0, 0.0), 0, tuple(Track(i, (1.0, 0, 0), 0.5) for i in range(33))
    ),
    "node_report_tracks_type": lambda: NodeReport(0, (1.0, 0, 0, 0), (0.0, 0.0, 0.0), 0, [1]),  # type: ignore[arg-type]
    "node_report_tracks_short": lambda: NodeReport(
        0,
        (1.0, 0, 0, 0),
        (0.0, 0.0, 0.0),
        0,
        [(1, (1.0, 0.0, 0.0))],  # type: ignore[arg-type]
    ),
    "magnet_height_side": lambda: MagnetHeight(1, 2, 0.0),  # type: ignore[arg-type]
    "magnet_height_inf": lambda: MagnetHeight(1, Side.LOWER, math.inf),
    "magnet_height_range": lambda: MagnetHeight(1, Side.LOWER, 0.2),
    "magnet_height_side_enum": lambda: MagnetHeight(1, HealthStatus.OK, 0.0),  # type: ignore[arg-type]
    "hello_software": lambda: Hello("x" * 65, 0.5),
    "hello_software_type": lambda: Hello(b"x", 0.5),  # type: ignore[arg-type]
    "hello_reply": lambda: Hello("x", 0.5, 0, 1),  # type: ignore[arg-type]
    "hello_capabilities": lambda: Hello("x", 0.5, -1),
    "heartbeat_health": lambda: Heartbeat(1.0, 5),  # type: ignore[arg-type]
    "heartbeat_uptime": lambda: Heartbeat(-1.0, Health()),
    "health_status": lambda: Health(9),  # type: ignore[arg-type]
    "health_battery": lambda: Health(battery_v=-1.0),
    "health_detail": lambda: Health(detail="é" * 49),
    "bit_stream_frame": lambda: BitStreamStart(1, Side.LOWER, 2.0, 4, 16),
    "bit_stream_n_bits": lambda: BitStreamStart(1, Side.LOWER, 2.0, 65, 16),
    "bit_stream_n_bits_zero": lambda: BitStreamStart(1, Side.LOWER, 2.0, 0, 0),
    "bit_stream_stop_reason": lambda: BitStreamStop(1, None, 9),  # type: ignore[arg-type]
    "command_ack_id": lambda: CommandAck(0),
    "command_ack_status": lambda: CommandAck(1, 9),  # type: ignore[arg-type]
    "state_snapshot_chunk": lambda: StateSnapshot(1, 1, 2, 2, 0, None),
    "state_snapshot_id": lambda: StateSnapshot(1, 0, 0, 1, 0, None),
    "state_snapshot_root": lambda: StateSnapshot(1, 1, 0, 1, 0, 0x5001),  # type: ignore[arg-type]
    "state_snapshot_root_type": lambda: StateSnapshot(1, 1, 0, 1, 0, "node:1"),  # type: ignore[arg-type]
    "module_id_any": lambda: ModuleId(ModuleKind.ANY, 3),
    "module_id_kind": lambda: ModuleId(7, 3),  # type: ignore[arg-type]
    "module_id_packed": lambda: ModuleId.from_packed(0x5001),
    "identify_tolerance": lambda: IdentifyRequest(1, N1, 0, (0.0, 0.0, 1.0), 0.0, 1),
    "identify_sides": lambda: IdentifyRequest(1, N1, 0, (0.0, 0.0, 1.0), 0.1, 4),
    "identify_candidates": lambda: IdentifyRequest(1, N1, 0, (0.0, 0.0, 1.0), 0.1, 1, (4096,)),
    "identify_frame_bits": lambda: IdentifyRequest(1, N1, 0, (0.0, 0.0, 1.0), 0.1, 1, (), 2.0, 65),
    "identify_node": lambda: IdentifyRequest(1, None, 0, (0.0, 0.0, 1.0), 0.1, 1),  # type: ignore[arg-type]
    "assign_track_pair": lambda: AssignTrack(1, 2, 3, None),
    "attach_side_reference": lambda: AttachSide(1, Side.LOWER, N1, None, None),  # type: ignore[arg-type]
    "attach_side_track": lambda: AttachSide(1, Side.LOWER, N1, 65536),
    "strut_report_attached": lambda: StrutReport(
        0,
        None,
        (1.0, 0.0, 0.0, 0.0),
        0,
        (0.0, 0.0),
        None,
        (None,),  # type: ignore[arg-type]
        (0.0,) * 4,
    ),
    "strut_report_wheels": lambda: StrutReport(
        0,
        None,
        (1.0, 0.0, 0.0, 0.0),
        0,
        (0.0, 0.0),
        None,
        (None, None),
        (0.0,) * 3,  # type: ignore[arg-type]
    ),
    "strut_report_yaw": lambda: StrutReport(
        0, None, (1.0, 0.0, 0.0, 0.0), 0, (0.0, 0.0), 8.0, (None, None), (0.0,) * 4
    ),
    "status_query_chunks": lambda: StatusQuery(1, 0, (65536,)),
    "status_query_chunks_many": lambda: StatusQuery(1, 0, tuple(range(65))),
    "topology_edge_strut": lambda: TopologyEdge(4096, None, None),
    "pose_position": lambda: PoseRecord(N1, (1e7, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
    "module_state_age": lambda: ModuleState(N1, True, -1.0),
    "error_report_code": lambda: ErrorReport(0),  # type: ignore[arg-type]
    "behave_action": lambda: Behave(1, 2),  # type: ignore[arg-type]
    "behave_name": lambda: Behave(1, BehaveAction.START, "x" * 33),
    "behaviour_state_flipped": lambda: BehaviourState("x", 0, 0, 1, 0.0, 1, (), (), -1),  # type: ignore[arg-type]
    "strut_report_done_many": lambda: StrutReport(
        0, None, (1.0, 0.0, 0.0, 0.0), 0, (0.0, 0.0), None, (None, None), (0.0,) * 4, (1,) * 9
    ),
    "decode_short": lambda: decode_payload(NodeReport.TYPE, bytes.fromhex("93000000")),
    "decode_track_short": lambda: decode_payload(
        Heartbeat.TYPE, bytes.fromhex("92ca3f80000093000000")
    ),
    "decode_bool_as_int": lambda: decode_payload(StopAll.TYPE, bytes.fromhex("91c3")),
    "decode_health_type": lambda: decode_payload(Heartbeat.TYPE, bytes.fromhex("92ca3f80000001")),
}


def _error_text(build: Callable[[], object]) -> str:
    try:
        build()
    except Exception as exc:
        return f"{type(exc).__name__}: {exc}"
    return "no error"


def _generate() -> dict[str, Any]:
    """The golden data as the implementation at hand produces it (used once, see the module
    docstring: ``json.dump(_generate(), f, indent=1)``)."""
    msgs = []
    for name, m in golden_messages():
        msgs.append(
            {
                "name": name,
                "type": m.TYPE,
                "payload": encode_payload(m).hex(),
                "datagram": _datagram(m).hex(),
            }
        )
    return {
        "_comment": (
            "Generated with the implementation before the declarative rewrite of "
            "protocol/messages.py, by tests/test_protocol_golden.py::_generate(). "
            "Do not regenerate to make a test pass: a difference is a wire-format change."
        ),
        "messages": msgs,
        "errors": {name: _error_text(build) for name, build in BAD.items()},
    }


@pytest.fixture(scope="module")
def golden() -> dict[str, Any]:
    data: dict[str, Any] = json.loads(GOLDEN.read_text(encoding="utf-8"))
    return data


def test_golden_covers_every_message_type(golden: dict[str, Any]) -> None:
    assert [c["name"] for c in golden["messages"]] == [n for n, _ in golden_messages()]
    assert {c["type"] for c in golden["messages"]} == set(MESSAGE_TYPES)


@pytest.mark.parametrize(("idx", "name"), list(enumerate(n for n, _ in golden_messages())))
def test_encoding_matches_old_implementation(golden: dict[str, Any], idx: int, name: str) -> None:
    case = golden["messages"][idx]
    _, m = golden_messages()[idx]
    assert case["name"] == name and case["type"] == m.TYPE
    assert encode_payload(m).hex() == case["payload"]
    datagram = _datagram(m)
    assert datagram.hex() == case["datagram"]
    # and back: the golden bytes decode to a message that encodes to the same bytes
    got = decode(bytes.fromhex(case["datagram"]), TEST_KEY)
    assert type(got.message) is type(m)
    assert _datagram(got.message) == datagram


@pytest.mark.parametrize("name", sorted(BAD))
def test_errors_match_old_implementation(golden: dict[str, Any], name: str) -> None:
    assert _error_text(BAD[name]) == golden["errors"][name]
