"""Issue 11, items 4-6: Hello ``reply``, the unit norm, state directories, a HalError at start,
who may command an agent, bind addresses, the counter lock-out, link statistics (heartbeats,
status, logs), the peer table across a crash, and SPEC points the code must agree with."""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import re
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from freesn_agent.health import ModuleHealth
from freesn_agent.ids import Side
from freesn_agent.node import NodeCore
from freesn_agent.strut import StrutCore
from freesn_coordinator.core import CoordinatorCore
from protocol import messages as pm
from protocol.aio import DropLog, open_endpoint
from protocol.codec import HEADER, MAGIC, decode_payload, encode, encode_payload
from protocol.errors import DROP_REASONS, ConfigError, InvalidField
from protocol.examples import EXAMPLES, TEST_KEY
from protocol.link import Link, Received
from protocol.signing import (
    COUNTER_JUMP_BASE,
    EpochStore,
    PeerRecord,
    PeerTableStore,
    SwarmKey,
)

C0, N9, S5 = pm.ModuleId.coordinator(), pm.ModuleId.node(9), pm.ModuleId.strut(5)
SPEC = Path(__file__).resolve().parents[1] / "protocol" / "SPEC.md"


class _NoLocalizer:
    def locate(self, readings: Any, dead: Any) -> Any:
        raise AssertionError("not used")


# ------------------------------------------------------------------ Hello reply (SPEC section 5)


@pytest.mark.parametrize("kind", ["node", "strut", "coordinator"])
def test_hello_reply_flag_means_answer_me(kind: str) -> None:
    core: Any = (
        NodeCore(1, _NoLocalizer())
        if kind == "node"
        else StrutCore(5)
        if kind == "strut"
        else CoordinatorCore()
    )
    src = pm.ModuleId.client(3) if kind == "coordinator" else C0
    if kind != "coordinator":
        core.start(0.0)
        (start,) = [m for _, m in core.drain()]
        assert isinstance(start, pm.Hello) and start.reply  # an agent asks its coordinator
    core.on_message(1.0, src, pm.Hello("x", 0.5, 0, False))
    assert core.drain() == []  # an answer is not answered
    core.on_message(2.0, src, pm.Hello("x", 0.5, 0, True))
    ((dst, ans),) = core.drain()
    assert dst == src and isinstance(ans, pm.Hello) and not ans.reply


# ------------------------------------------------------------------ unit norm


def test_unit_fields_test_the_norm_not_its_square() -> None:
    for n in (1.0019, 0.9981):  # inside 1 ± 2e-3 (their squares are not within 2e-3 of 1)
        v = (0.0, 0.0, n)
        assert pm.Track(1, v, 0.5).p_n == v  # fast path (a tuple of floats)
        assert pm.Track(1, list(v), 0.5).p_n == v  # general path
        q = (n, 0.0, 0.0, 0.0)
        assert pm.NodeReport(0, q, (0.0, 0.0, 0.0), 0).q_h_n == q
        wire = msgpack.unpackb(encode_payload(pm.Track(1, v, 0.5)), use_list=False)
        assert pm.Track.from_wire(wire).p_n[2] == pytest.approx(n, rel=1e-6)
    for n in (1.0021, 0.9979):
        with pytest.raises(InvalidField, match="norm"):
            pm.Track(1, (0.0, 0.0, n), 0.5)
        with pytest.raises(InvalidField, match="norm"):
            pm.NodeReport(0, (n, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0)


# ------------------------------------------------------------------ state directories


def test_missing_state_directory_is_a_config_error_naming_it(tmp_path: Path) -> None:
    where = tmp_path / "no" / "such" / "dir"
    with pytest.raises(ConfigError, match=re.escape(str(where))) as e:
        EpochStore(where / "node-1.epoch").next_epoch()
    assert "create the directory" in str(e.value)
    with pytest.raises(ConfigError, match="peer table"):
        PeerTableStore(where / "node-1.epoch.peers").save({1: PeerRecord(5, 7)})
    assert PeerTableStore(where / "x.peers").load() == {}  # nothing saved yet: empty


def test_peer_table_round_trip_and_a_corrupt_file(tmp_path: Path) -> None:
    st = PeerTableStore(tmp_path / "t.peers")
    st.save({0x1005: PeerRecord(1_766_000_000, 300), 0x0001: PeerRecord(7, -1)}, now_unix=100.0)
    got = st.load(now_unix=130.0)
    assert got == {0x1005: PeerRecord(1_766_000_000, 300, 30.0), 1: PeerRecord(7, -1, 30.0)}
    (tmp_path / "t.peers").write_text("garbage\n")
    with pytest.raises(ConfigError, match="not a peer table"):
        st.load()


# ------------------------------------------------------------------ HalError at start


def test_hal_error_at_agent_start_is_reported_with_its_message(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from freesn_agent import agent_cli, runtime
    from freesn_agent.hal import HalError
    from protocol.signing import generate_key_file

    key = tmp_path / "swarm.key"
    generate_key_file(key)
    cfg = tmp_path / "strut.toml"
    cfg.write_text(
        f'[agent]\nkind = "strut"\nid = 5\ncoordinator = "127.0.0.1:7600"\n'
        f'key_file = "{key}"\nepoch_file = "{tmp_path / "s.epoch"}"\n'
        '[imu]\nbackend = "smbus2"\n[wheels]\nbackend = "serial"\nport = "/dev/ttyS1"\n'
        '[lifter]\nbackend = "serial"\nport = "/dev/ttyS1"\n'
    )

    class Broken:
        def __init__(self, *a: Any, **k: Any) -> None:
            raise HalError("imu: MPU6050 at 0x68 does not answer (WHO_AM_I)")

    monkeypatch.setattr(runtime, "AgentRuntime", Broken)
    with pytest.raises(ConfigError) as e:
        agent_cli.run(argparse.Namespace(config=str(cfg), check=False))
    msg = str(e.value)
    assert "MPU6050 at 0x68 does not answer" in msg and "None" not in msg
    assert "agent.listen" not in msg  # it is not the socket


# ------------------------------------------------------------------ who may command an agent


def test_agents_obey_commands_only_from_the_coordinator_or_a_client() -> None:
    s = StrutCore(5)
    wd = pm.WheelDrive(7, Side.LOWER, 500.0, 500.0, 60.0)
    ack = s.on_message(0.0, N9, wd)  # the review's finding: acked and driven
    assert ack is not None and ack.status is pm.AckStatus.REJECTED and "node:9" in ack.detail
    assert s.wheel_targets(1.0)[Side.LOWER] == (0.0, 0.0)
    assert s.health.unauthorised == 1
    for src in (C0, pm.ModuleId.client(4)):
        ack = s.on_message(0.0, src, pm.WheelDrive(8, Side.LOWER, 5.0, 5.0, 1.0))
        assert ack is not None and ack.status is pm.AckStatus.OK
    assert s.wheel_targets(0.5)[Side.LOWER] == (5.0, 5.0)
    # identification requests move the magnets: the same rule
    req = pm.IdentifyRequest(1, pm.ModuleId.node(1), 0, (0.0, 0.0, 1.0), 0.5, 3)
    s.on_imu(0.0, np.array([0.0, 0.0, 9.81]), np.zeros(3))
    assert s.on_message(0.0, pm.ModuleId.strut(6), req) is None
    assert all(st.encoder is None for st in s.sides.values())
    n = NodeCore(1, _NoLocalizer())
    ack = n.on_message(0.0, pm.ModuleId.strut(3), pm.AssignTrack(3, 0, 4, Side.LOWER))
    assert ack is not None and ack.status is pm.AckStatus.REJECTED


def test_the_coordinator_acks_commands_unsupported() -> None:
    ack = CoordinatorCore().on_message(0.0, pm.ModuleId.client(1), pm.StopAll(5))
    assert ack is not None and ack.status is pm.AckStatus.UNSUPPORTED


# ------------------------------------------------------------------ bind addresses


def test_status_client_binds_the_local_address_towards_the_coordinator(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from freesn_coordinator import status_cli
    from freesn_coordinator.daemon import CoordinatorService

    assert status_cli.default_bind(("127.0.0.1", 7600)) == ("127.0.0.1", 0)
    assert status_cli.default_bind(("::1", 7600)) == ("::1", 0)
    assert status_cli.default_bind(("192.0.2.10", 7600))[0] != "0.0.0.0"
    bound: list[Any] = []
    import protocol.aio

    real = protocol.aio.open_endpoint

    async def spy(link: Link, local_addr: Any, **kw: Any) -> Any:
        bound.append(local_addr)
        return await real(link, local_addr, **kw)

    monkeypatch.setattr(protocol.aio, "open_endpoint", spy)
    with pytest.raises(ConfigError, match="no answer: nothing listens there"):
        asyncio.run(status_cli.query(("127.0.0.1", 9), TEST_KEY, wait_s=0.3))
    assert bound == [("127.0.0.1", 0)]
    import inspect

    listen = inspect.signature(CoordinatorService).parameters["listen"].default
    assert listen == ("127.0.0.1", 7600)


# ------------------------------------------------------------------ counter lock-out


def test_one_huge_counter_cannot_lock_a_sender_out() -> None:
    """A key holder sends one datagram as strut 5 with counter 2^64 - 1 (same epoch)."""
    c, s = Link(C0, TEST_KEY, 1000), Link(S5, TEST_KEY, 2000)
    s.send(pm.Heartbeat(1.0, pm.Health()), ("10.0.0.1", 7600), C0)
    ((d, _),) = s.datagrams_to_send(0.0)
    assert c.receive_datagram(d, ("10.0.0.5", 1), 0.0)
    forged = encode(
        pm.Heartbeat(1.0, pm.Health()),
        src=S5,
        dst=C0,
        epoch=2000,
        counter=2**64 - 1,
        key=TEST_KEY,
    )
    assert c.receive_datagram(forged, ("10.6.6.6", 1), 0.5) == []
    assert c.stats.dropped["counter_jump"] == 1 and c.peer_addr(S5) == ("10.0.0.5", 1)
    for _ in range(3):  # the genuine sender goes on, not locked out
        s.send(pm.Heartbeat(1.0, pm.Health()), ("10.0.0.1", 7600), C0)
    for d, _ in s.datagrams_to_send(1.0):
        assert any(isinstance(e, Received) for e in c.receive_datagram(d, ("10.0.0.5", 1), 1.0))
    # the bound grows with time: an honest sender that talked to others for a while is accepted
    far = encode(
        pm.Heartbeat(1.0, pm.Health()), src=S5, dst=C0, epoch=2000, counter=10**6, key=TEST_KEY
    )
    assert c.receive_datagram(far, ("10.0.0.5", 1), 1.0 + 10**6 / COUNTER_JUMP_BASE)


# ------------------------------------------------------------------ link statistics


def test_link_statistics_travel_in_heartbeats_and_status() -> None:
    c, s = Link(C0, TEST_KEY, 1000), Link(S5, TEST_KEY, 2000)
    s.add_heartbeat(C0, ("10.0.0.1", 7600))
    for _ in range(3):
        s.receive_datagram(b"junk", ("10.6.6.6", 1), 0.0)  # counted drops at the strut
    s.handle_timer(0.0)
    ((d, _),) = s.datagrams_to_send(0.0)
    (ev,) = [e for e in c.receive_datagram(d, ("10.0.0.5", 1), 0.0) if isinstance(e, Received)]
    hb = ev.message
    assert isinstance(hb, pm.Heartbeat)
    assert dict(zip(DROP_REASONS, hb.drops, strict=True))["truncated"] == 3
    # the agents' own heartbeats (ModuleHealth) carry them too; the registry keeps the sum
    h = ModuleHealth()
    h.link_drops = (1, 2, 0)
    beat = h.heartbeat(1.0, 10.0)
    assert beat.drops == (1, 2, 0)
    core = CoordinatorCore()
    core.link_drops = (0, 0, 0, 0, 0, 0, 4)
    core.on_message(0.0, S5, beat, 2000)
    snap = core.snapshot(0.0, 1)
    assert snap[0].modules[0].drops == 3 and snap[0].drops == core.link_drops
    # a heartbeat without drops has its revision-1.0 bytes (SPEC section 9, the first example)
    plain = pm.Heartbeat(12.5, pm.Health(pm.HealthStatus.OK, 0, 100.0, 12.5, 0, ""))
    assert encode_payload(plain).hex() == "92ca41480000960000ca42c80000ca4148000000a0"
    assert any(e.name == "heartbeat" for e in EXAMPLES)


def test_drops_are_logged_once_per_interval_never_per_datagram(
    caplog: pytest.LogCaptureFixture,
) -> None:
    log = DropLog(10.0)
    c = Link(C0, TEST_KEY, 1000)
    assert log.line(0.0, c.stats) is None
    for t in range(100):
        c.receive_datagram(b"x" * 30, ("10.6.6.6", 1), float(t) * 0.01)
    line = log.line(1.0, c.stats)
    assert line is not None and line[0] == logging.INFO and "bad_magic +100" in line[1]
    c.receive_datagram(
        encode(pm.StopAll(1), src=S5, dst=C0, epoch=1, counter=1, key=SwarmKey(b"\x01" * 32, 1)),
        ("10.6.6.6", 1),
        2.0,
    )
    assert log.line(5.0, c.stats) is None  # within the interval
    line = log.line(11.0, c.stats)
    assert line is not None and line[0] == logging.WARNING and "bad_tag +1" in line[1]
    assert log.line(30.0, c.stats) is None  # nothing changed

    async def main() -> None:
        ep = await open_endpoint(Link(C0, TEST_KEY, 1000), ("127.0.0.1", 0))
        sock = __import__("socket").socket(2, 2)
        try:
            for _ in range(200):
                sock.sendto(b"FS\x01" + bytes(40), ep.local_addr)
            await asyncio.sleep(0.2)
        finally:
            sock.close()
            ep.close()
            await ep.wait_closed()

    with caplog.at_level(logging.INFO, logger="protocol.aio"):
        asyncio.run(main())
    lines = [r for r in caplog.records if r.name == "protocol.aio"]
    assert len(lines) == 1 and "dropped" in lines[0].getMessage()


# ------------------------------------------------------------------ the peer table across a crash


def test_peer_table_reserved_ahead_refuses_every_datagram_acted_on_before_a_crash() -> None:
    s = Link(S5, TEST_KEY, 2000)
    r = Link(C0, TEST_KEY, 1000)
    sent: list[bytes] = []
    saved: dict[int, PeerRecord] = {}
    saves = 0
    t = 0.0
    for _ in range(3000):  # 100 datagrams/s for 30 s
        s.send(pm.Heartbeat(t, pm.Health()), ("10.0.0.1", 7600), C0)
        ((d, _),) = s.datagrams_to_send(t)
        sent.append(d)
        assert r.receive_datagram(d, ("10.0.0.5", 1), t)
        if r.persist_due(t):  # written before the datagram is acted on
            saved = r.export_peers(t)
            saves += 1
        t += 0.01
    assert 25 <= saves <= 40  # about once a second, not once per datagram
    # crash (no clean save): a new receiver from the last table refuses every recorded datagram
    r2 = Link(
        C0, TEST_KEY, 1001, known_epochs={pm.ModuleId.from_packed(m): v for m, v in saved.items()}
    )
    assert all(r2.receive_datagram(d, ("10.6.6.6", 1), 0.0) == [] for d in sent)
    assert r2.stats.dropped["replay"] == len(sent)
    # the genuine sender comes through again after at most its reservation (< 2 s of traffic)
    lost = 0
    while True:
        s.send(pm.Heartbeat(t, pm.Health()), ("10.0.0.1", 7600), C0)
        ((d, _),) = s.datagrams_to_send(t)
        if r2.receive_datagram(d, ("10.0.0.5", 1), 0.01 * lost):
            break
        lost += 1
    assert lost <= 256 + 200


# ------------------------------------------------------------------ SPEC agreement


def test_spec_drop_reasons_and_liveness_agree_with_the_code() -> None:
    text = SPEC.read_text(encoding="utf-8")
    sec6 = text[text.index("## 6. Receive pipeline") : text.index("## 7. Security")]
    listed = re.findall(r"\| `(\w+)` \|$", sec6, re.M)
    assert sorted(set(listed)) == sorted(DROP_REASONS)
    order = re.search(r"in this order \(([^)]*)\)", sec6)
    assert order is not None
    assert [w.strip("`\n ") for w in order[1].split(",")] == list(DROP_REASONS)
    assert "peer is down after **1.5 s**" in text and "## 7. Security considerations" in text


def test_id_fields_hold_the_kinds_the_spec_says() -> None:
    q = (1.0, 0.0, 0.0, 0.0)
    with pytest.raises(InvalidField, match=r"ref_node.*not a node id"):
        pm.StrutReport(0, S5, q, 0, (0.0, 0.0), None, (None, None), (0.0,) * 4)
    with pytest.raises(InvalidField, match=r"attached.*not a node id"):
        pm.StrutReport(0, None, q, 0, (0.0, 0.0), None, (S5, None), (0.0,) * 4)
    with pytest.raises(InvalidField, match=r"IdentifyRequest\.node"):
        pm.IdentifyRequest(1, pm.ModuleId.client(1), 0, (0.0, 0.0, 1.0), 0.1, 1)
    with pytest.raises(InvalidField, match="broadcast"):
        pm.ModuleState(pm.ModuleId.broadcast(), True, 0.0)
    with pytest.raises(InvalidField, match="at most 4094"):
        pm.TopologyEdge(4095, None, None)
    with pytest.raises(InvalidField, match="at most 4094"):
        pm.IdentifyRequest(1, pm.ModuleId.node(1), 0, (0.0, 0.0, 1.0), 0.1, 1, (4095,))
    # on the wire too: a signed payload naming a strut as ref_node is malformed
    wire = pm.StrutReport(0, None, q, 0, (0.0, 0.0), None, (None, None), (0.0,) * 4).to_wire()
    wire[1] = S5.packed
    with pytest.raises(InvalidField):
        decode_payload(pm.StrutReport.TYPE, msgpack.packb(wire, use_single_float=True))


def test_revision_1_1_fields_may_be_absent_and_are_left_out_at_their_defaults() -> None:
    hb = pm.Heartbeat(1.0, pm.Health(), (0, 5))
    assert len(hb.to_wire()) == 3
    short = pm.Heartbeat(1.0, pm.Health())
    assert len(short.to_wire()) == 2  # the 1.0 array
    assert decode_payload(pm.Heartbeat.TYPE, encode_payload(short)).drops == ()
    head = HEADER.pack(MAGIC, 1, pm.Heartbeat.TYPE, 1, 1, S5.packed, C0.packed, 5, 1)
    data = head + encode_payload(hb)
    r = Link(C0, TEST_KEY, 1).receive_datagram(data + TEST_KEY.tag(data), ("10.0.0.5", 1), 0.0)
    assert any(isinstance(e, Received) and e.message == hb for e in r)
    req = pm.IdentifyRequest(1, pm.ModuleId.node(1), 2, (0.0, 0.0, 1.0), 0.1, 3)
    assert len(req.to_wire()) == 9 and req.split() == [req]
    assert math.isfinite(hb.health.loop_hz)
