"""asyncio endpoint on 127.0.0.1 with the seeded fault injector (bounded by timeouts); the
loopback tests run over UDP and over the Zenoh transport (skipped without eclipse-zenoh)."""

from __future__ import annotations

import asyncio
import secrets

import pytest

from freesn_agent.ids import Side
from protocol.aio import Endpoint, open_endpoint
from protocol.examples import TEST_KEY
from protocol.faults import FaultConfig, FaultModel
from protocol.link import CommandAcked, CommandFailed, Event, Link, LinkConfig, PeerDown, Received
from protocol.messages import (
    AckStatus,
    Command,
    Health,
    HealthStatus,
    Heartbeat,
    MagnetHeight,
    ModuleId,
)
from protocol.transport import Transport
from protocol.transport_zenoh import available as zenoh_available

C0, S3 = ModuleId.coordinator(), ModuleId.strut(3)
NO_ZENOH = "eclipse-zenoh is not installed (pip install 'freesn[zenoh]')"
KINDS = [
    "udp",
    pytest.param("zenoh", marks=pytest.mark.skipif(not zenoh_available(), reason=NO_ZENOH)),
]


def _transports(kind: str) -> tuple[Transport | None, Transport | None]:
    """Two transports that reach each other on 127.0.0.1 (``None``: the UDP default)."""
    if kind == "udp":
        return None, None
    from protocol.transport_zenoh import loopback_transports

    a, b = loopback_transports(2, f"freesn-test-{secrets.token_hex(4)}")
    return a, b


FAST = LinkConfig(
    heartbeat_interval_s=0.05,
    peer_timeout_s=0.4,
    command_rto_s=0.03,
    command_rto_max_s=0.1,
    command_max_tries=30,
)


def test_fault_model_is_seeded_and_matches_rates() -> None:
    cfg = FaultConfig(drop=0.2, duplicate=0.1, reorder=0.3, delay_s=0.001, jitter_s=0.002, seed=5)
    a, b = FaultModel(cfg), FaultModel(cfg)
    plans = [a.plan() for _ in range(20000)]
    assert plans == [b.plan() for _ in range(20000)]
    n = len(plans)
    assert abs(sum(p == [] for p in plans) / n - 0.2) < 0.015
    kept = [p for p in plans if p]
    assert abs(sum(len(p) == 2 for p in kept) / len(kept) - 0.1) < 0.015
    delays = [d for p in kept for d in p]
    assert min(delays) >= 0.001 and max(delays) <= 0.001 + 0.002 + cfg.reorder_delay_s
    assert abs(a.stats.reordered / len(delays) - 0.3) < 0.02
    with pytest.raises(ValueError, match="drop"):
        FaultConfig(drop=1.5)
    assert FaultConfig.from_loss(0.2).drop == 0.2 and not FaultConfig().active


async def _loopback(
    faults: FaultConfig | None, n_commands: int, kind: str = "udp"
) -> dict[str, object]:
    strut_events: list[Event] = []
    executed: list[int] = []
    tr_c, tr_s = _transports(kind)

    coord = await open_endpoint(Link(C0, TEST_KEY, 100, config=FAST), faults=faults, transport=tr_c)

    def on_strut(ev: Event) -> None:
        strut_events.append(ev)
        if isinstance(ev, Received) and isinstance(ev.message, Command):
            executed.append(ev.message.command_id)
            strut.ack(ev, AckStatus.OK, "done")

    strut = await open_endpoint(
        Link(S3, TEST_KEY, 200, config=FAST), on_event=on_strut, faults=faults, transport=tr_s
    )
    strut.link.set_health(Health(HealthStatus.OK, 0, 50.0))
    strut.link.add_heartbeat(C0, coord.local_addr)
    strut.poke()
    acked: list[CommandAcked] = []
    failed: list[CommandFailed] = []
    beats = 0

    async def pump_until(cond, limit_s: float) -> None:  # type: ignore[no-untyped-def]
        nonlocal beats
        async with asyncio.timeout(limit_s):
            while not cond():
                ev = await coord.recv()
                if isinstance(ev, CommandAcked):
                    acked.append(ev)
                elif isinstance(ev, CommandFailed):
                    failed.append(ev)
                elif isinstance(ev, Received) and isinstance(ev.message, Heartbeat):
                    beats += 1

    await pump_until(lambda: beats >= 3, 5.0)
    for i in range(n_commands):
        coord.send(MagnetHeight(0, Side(i % 2), -0.001 * (i % 10)), strut.local_addr, S3)
    await pump_until(lambda: len(acked) + len(failed) >= n_commands, 20.0)
    # kill the strut: the coordinator notices within the peer timeout (+ one heartbeat)
    strut.close()
    await strut.wait_closed()
    t0 = asyncio.get_running_loop().time()
    async with asyncio.timeout(5.0):
        while True:
            ev = await coord.recv()
            if isinstance(ev, PeerDown) and ev.peer == S3:
                break
    noticed = asyncio.get_running_loop().time() - t0
    out = {
        "acked": acked,
        "failed": failed,
        "executed": executed,
        "noticed_s": noticed,
        "coord": coord.stats(),
        "strut": strut.stats(),
    }
    coord.close()
    await coord.wait_closed()
    return out


@pytest.mark.parametrize("kind", KINDS)
def test_loopback_clean(kind: str) -> None:
    r = asyncio.run(_loopback(None, 20, kind))
    assert len(r["acked"]) == 20 and not r["failed"]  # type: ignore[arg-type]
    assert sorted(r["executed"]) == list(range(1, 21))  # type: ignore[arg-type]
    assert r["coord"]["dropped_total"] == 0  # type: ignore[index]
    assert r["noticed_s"] < 0.4 + 0.2  # type: ignore[operator]


@pytest.mark.parametrize("kind", KINDS)
def test_loopback_with_loss_duplication_reordering(kind: str) -> None:
    faults = FaultConfig(
        drop=0.2,
        duplicate=0.2,
        reorder=0.2,
        delay_s=0.001,
        jitter_s=0.004,
        reorder_delay_s=0.01,
        seed=11,
    )
    r = asyncio.run(_loopback(faults, 40, kind))
    acked = r["acked"]
    assert len(acked) == 40 and not r["failed"]  # type: ignore[arg-type]
    # every command executed exactly once despite loss, duplicates and retransmissions
    assert sorted(r["executed"]) == list(range(1, 41))  # type: ignore[arg-type]
    assert all(a.ack.detail == "done" for a in acked)  # type: ignore[attr-defined]
    cs, ss = r["coord"], r["strut"]
    assert cs["faults"]["dropped"] > 0 and cs["faults"]["duplicated"] > 0  # type: ignore[index]
    assert cs["retransmits"] > 0  # type: ignore[index]
    # duplicated datagrams are refused by the replay window, and counted
    assert ss["dropped"]["replay"] + cs["dropped"]["replay"] > 0  # type: ignore[index]
    assert cs["dropped_total"] == cs["dropped"]["replay"]  # type: ignore[index]
    assert r["noticed_s"] < 0.4 + 0.3  # type: ignore[operator]


def test_endpoint_counts_transport_errors_and_garbage() -> None:
    async def main() -> Endpoint:
        ep = await open_endpoint(Link(C0, TEST_KEY, 1))
        ep.error_received(ConnectionRefusedError(111, "refused"))
        loop = asyncio.get_running_loop()
        tr, _ = await loop.create_datagram_endpoint(
            asyncio.DatagramProtocol, local_addr=("127.0.0.1", 0)
        )
        for data in (b"junk", b"XX" + bytes(40), b"FS\x07" + bytes(40), bytes(1500)):
            tr.sendto(data, ep.local_addr)
        for _ in range(500):  # bounded: at most 5 s
            if ep.link.stats.received >= 4:
                break
            await asyncio.sleep(0.01)  # polling a counter: no event to wait on
        tr.close()
        ep.close()
        await ep.wait_closed()
        return ep

    ep = asyncio.run(main())
    s = ep.stats()
    assert s["transport_errors"] == 1 and s["received"] == 4 and s["dropped_total"] == 4
    d = s["dropped"]
    assert d["oversized"] == d["bad_magic"] == d["truncated"] == d["version"] == 1


def test_callback_errors_are_isolated_and_queue_is_bounded() -> None:
    async def main() -> tuple[Endpoint, Endpoint]:
        calls = []

        def bad(ev: Event) -> None:
            calls.append(ev)
            raise RuntimeError("application bug")

        a = await open_endpoint(Link(C0, TEST_KEY, 1), on_event=bad)
        b = await open_endpoint(Link(S3, TEST_KEY, 2), queue_size=3)
        for _ in range(10):
            b.send(Heartbeat(1.0, Health()), a.local_addr, C0)
            a.send(Heartbeat(1.0, Health()), b.local_addr, S3)
        for _ in range(500):  # bounded: at most 5 s
            if a.link.stats.received >= 10 and b.link.stats.received >= 10:
                break
            await asyncio.sleep(0.01)
        assert len(calls) == 11  # PeerUp + 10 heartbeats, despite the exceptions
        for ep in (a, b):
            ep.close()
            await ep.wait_closed()
        return a, b

    a, b = asyncio.run(main())
    assert a.callback_errors == 11 and a.stats()["delivered"] == 10
    assert b.events.qsize() == 3 and b.queue_overflow == 11 - 3
