"""Transports under the endpoint (protocol.transport): UDP with batched reads, the optional Zenoh
transport (skipped when eclipse-zenoh is missing), and a coordinator daemon round trip with
synthetic agents over both, on 127.0.0.1 only."""

from __future__ import annotations

import asyncio
import secrets
import socket
from typing import Any

import pytest

from freesn_agent.ids import Side
from freesn_coordinator.core import CoordinatorCore
from freesn_coordinator.daemon import CoordinatorService
from freesn_lab.loadgen import LoadConfig, LoadGenerator, run_load
from protocol import messages as pm
from protocol.aio import open_endpoint
from protocol.examples import TEST_KEY
from protocol.link import Link, Received
from protocol.signing import wall_clock_epoch
from protocol.status import SnapshotCollector
from protocol.transport import DEFAULT_RCVBUF, Transport, UdpTransport, transport_from_name
from protocol.transport_zenoh import available as zenoh_available
from protocol.transport_zenoh import key_for

NO_ZENOH = "eclipse-zenoh is not installed (pip install 'freesn[zenoh]')"
needs_zenoh = pytest.mark.skipif(not zenoh_available(), reason=NO_ZENOH)


def transports(kind: str, n: int) -> list[Transport | None]:
    """``n`` transports that reach each other on 127.0.0.1 (``None``: the UDP default)."""
    if kind == "udp":
        return [None] * n
    from protocol.transport_zenoh import loopback_transports

    return list(loopback_transports(n, f"freesn-test-{secrets.token_hex(4)}"))


KINDS = ["udp", pytest.param("zenoh", marks=needs_zenoh)]


class _Sink(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.got: list[tuple[bytes, Any]] = []
        self.errors: list[Exception] = []
        self.lost = asyncio.Event()

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.got.append((data, addr))

    def error_received(self, exc: Exception) -> None:
        self.errors.append(exc)

    def connection_lost(self, exc: Exception | None) -> None:
        self.lost.set()


def test_udp_drains_bursts_and_raises_the_receive_buffer() -> None:
    async def main() -> tuple[_Sink, int, int]:
        sink = _Sink()
        tr = await UdpTransport(batch=64).open(sink, ("127.0.0.1", 0), pm.ModuleId.coordinator())
        sock = tr.get_extra_info("socket")
        rcvbuf = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for i in range(1000):  # a burst well over one batch, faster than the loop turns
            out.sendto(i.to_bytes(4, "big") + bytes(196), tr.get_extra_info("sockname"))
        out.close()
        for _ in range(500):  # bounded: at most 5 s
            if len(sink.got) >= 1000:
                break
            await asyncio.sleep(0.01)
        tr.sendto(b"x", ("127.0.0.1", 0))  # port 0: refused synchronously -> error_received
        tr.close()
        await asyncio.wait_for(sink.lost.wait(), 1.0)
        return sink, rcvbuf, len(sink.errors)

    sink, rcvbuf, errors = asyncio.run(main())
    assert [int.from_bytes(d[:4], "big") for d, _ in sink.got] == list(range(1000))
    with open("/proc/sys/net/core/rmem_max") as f:
        cap = int(f.read())
    # Linux doubles the value asked for (bookkeeping), capped at rmem_max
    assert rcvbuf >= 2 * min(DEFAULT_RCVBUF, cap)
    assert errors == 1


def test_transport_names() -> None:
    assert isinstance(transport_from_name("udp"), UdpTransport)
    with pytest.raises(ValueError, match="'udp' or 'zenoh'"):
        transport_from_name("carrier-pigeon")
    with pytest.raises(ValueError, match="batch"):
        UdpTransport(batch=0)
    assert key_for("freesn", pm.ModuleId.strut(3).packed) == "freesn/1003"  # kind 1 << 12 | 3
    if not zenoh_available():
        with pytest.raises(ImportError, match="zenoh"):
            transport_from_name("zenoh")


@needs_zenoh
def test_zenoh_options_are_checked() -> None:
    from protocol.transport_zenoh import ZenohTransport

    t = ZenohTransport(router="tcp/10.0.0.2:7447")
    assert t.mode == "client" and t.connect == ["tcp/10.0.0.2:7447"]
    with pytest.raises(ValueError, match="mode"):
        ZenohTransport(mode="router")
    with pytest.raises(ValueError, match="prefix"):
        ZenohTransport("freesn/**")


@needs_zenoh
def test_zenoh_carries_datagrams_by_module_id() -> None:
    """The payload is the datagram byte for byte; the key is the header's destination."""

    async def main() -> tuple[list[Any], list[Any]]:
        a_tr, b_tr = transports("zenoh", 2)
        assert a_tr is not None and b_tr is not None
        a, b = _Sink(), _Sink()
        ta = await a_tr.open(a, ("127.0.0.1", 0), pm.ModuleId.coordinator())
        tb = await b_tr.open(b, ("127.0.0.1", 0), pm.ModuleId.strut(3))
        lb = Link(pm.ModuleId.strut(3), TEST_KEY, 5)
        la = Link(pm.ModuleId.coordinator(), TEST_KEY, 6)
        for _ in range(300):  # until the subscriptions met (bounded: 3 s)
            lb.send(pm.Heartbeat(1.0, pm.Health()), ("anything", 0), pm.ModuleId.coordinator())
            for d, addr in lb.datagrams_to_send(0.0):
                tb.sendto(d, addr)
            await asyncio.sleep(0.01)
            if a.got:
                break
        la.send(pm.Hello("x", 0.5), ("ignored", 1), pm.ModuleId.strut(3))
        sent = la.datagrams_to_send(0.0)
        ta.sendto(sent[0][0], None)
        for _ in range(300):
            if b.got:
                break
            await asyncio.sleep(0.01)
        ta.close()
        tb.close()
        await asyncio.sleep(0.05)
        return [la.receive_datagram(d, addr, 0.1) for d, addr in a.got[:1]], [
            (d == sent[0][0], addr) for d, addr in b.got
        ]

    at_a, at_b = asyncio.run(main())
    evs = at_a[0]
    assert any(isinstance(e, Received) and isinstance(e.message, pm.Heartbeat) for e in evs)
    # the strut got the coordinator's datagram unchanged, "from" the coordinator's packed id
    assert at_b == [(True, ("zenoh", pm.ModuleId.coordinator().packed))]


async def _status(addr: Any, transport: Transport | None) -> list[pm.StateSnapshot]:
    """A ``freesn status`` exchange (StatusQuery from a CLIENT id) over ``transport``."""
    loop = asyncio.get_running_loop()
    me = pm.ModuleId.client(secrets.randbelow(pm.NUM_MAX))
    ep = await open_endpoint(
        Link(me, TEST_KEY, wall_clock_epoch(), now=loop.time()),
        ("127.0.0.1", 0),
        transport=transport,
    )
    col = SnapshotCollector()
    try:
        async with asyncio.timeout(8.0):
            while not col.done:
                ep.send(col.query(), addr, pm.ModuleId.coordinator())
                try:
                    while not col.done:
                        ev = await asyncio.wait_for(ep.recv(), 0.3)
                        if isinstance(ev, Received) and isinstance(ev.message, pm.StateSnapshot):
                            col.add(ev.message)
                            if not col.awaiting:
                                break
                except TimeoutError:
                    continue
    finally:
        ep.close()
        await ep.wait_closed()
    return list(col.chunks.values())


async def _round_trip(kind: str, modules: int, duration: float) -> dict[str, Any]:
    coord_tr, gen_tr, client_tr = transports(kind, 3)
    core = CoordinatorCore()
    svc = CoordinatorService(TEST_KEY, 7, ("127.0.0.1", 0), core=core, peer_table=False)
    svc.transport = coord_tr
    await svc.start()
    assert svc.endpoint is not None
    addr = svc.endpoint.local_addr
    loop = asyncio.get_running_loop()
    gen = LoadGenerator(LoadConfig(modules=modules, seed=4), TEST_KEY, addr, now=loop.time())

    async def late_status() -> list[pm.StateSnapshot]:
        await asyncio.sleep(duration - 2.0)
        return await _status(addr, client_tr)

    stats, chunks = await asyncio.gather(run_load(gen, duration, transport=gen_tr), late_status())
    topo = gen.truth.topology
    correct = sum(
        core.topology.has_strut(s) and core.topology.attachment(s, side) == topo.attachment(s, side)
        for s in topo.struts()
        for side in Side
    )
    link = svc.endpoint.link.stats.as_dict()
    await svc.close()
    return {
        "gen": stats,
        "chunks": chunks,
        "correct": correct,
        "connectors": 2 * len(topo.struts()),
        "modules": len(gen.agents),
        "link": link,
        "fusion_runs": core.fusion_runs,
    }


@pytest.mark.slow
@pytest.mark.parametrize("kind", KINDS)
def test_daemon_round_trip_with_synthetic_agents(kind: str) -> None:
    """The real coordinator daemon and 20 signed synthetic agents: every connector identified,
    commands acked, fusion running, status answered -- the same over UDP and over Zenoh."""
    r = asyncio.run(_round_trip(kind, 20, 5.0))
    gen, link = r["gen"], r["link"]
    assert r["correct"] == r["connectors"]
    assert gen["wrong"] == 0 and gen["attached"] > 0 and gen["dropped"] == 0
    assert link["dropped_total"] == 0 and link["commands_failed"] == 0
    assert link["commands_acked"] >= gen["attached"] // 2
    assert r["fusion_runs"] >= 6  # 2 Hz over the last ~4 s
    merged = {m.module for c in r["chunks"] for m in c.modules}
    assert len(merged) == r["modules"]  # every module in the status snapshot
