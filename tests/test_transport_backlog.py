"""Receiving behind the socket (issue 16): the backlog that sheds superseded reports
(protocol.backlog), the UDP transport's receive lag from kernel arrival stamps, and batches
handed on one per turn of the event loop."""

from __future__ import annotations

import asyncio
import socket
import time
from typing import Any

import pytest

from protocol import messages as pm
from protocol.backlog import SHED_TYPES, Backlog, shed_key
from protocol.codec import HEADER, MAGIC
from protocol.transport import UdpTransport


def _dgram(mtype: int, src: int, tag: int) -> bytes:
    """A header with ``mtype`` and packed source ``src``, then ``tag`` (4 bytes) as payload."""
    return HEADER.pack(MAGIC, 1, mtype, 0, 1, src, 0x2000, 1, tag) + tag.to_bytes(4, "big")


def _tag(d: bytes) -> int:
    return int.from_bytes(d[-4:], "big")


NODE, STRUT = pm.NodeReport.TYPE, pm.StrutReport.TYPE
HELLO, ACK = pm.Hello.TYPE, pm.CommandAck.TYPE


def test_shed_key_reads_the_plain_header() -> None:
    n3 = pm.ModuleId.node(3).packed
    assert shed_key(_dgram(NODE, n3, 0)) == (n3 << 8) | NODE
    assert shed_key(_dgram(HELLO, n3, 0)) is None  # not periodic state
    assert shed_key(b"FS") is None  # too short to say: kept, the link refuses it
    assert {pm.Heartbeat.TYPE, NODE, STRUT} == SHED_TYPES


def test_backlog_keeps_commands_in_order_and_the_newest_state_at_its_oldest_place() -> None:
    a, b = pm.ModuleId.node(1).packed, pm.ModuleId.strut(2).packed
    bl = Backlog()
    bl.add([(_dgram(NODE, a, 1), "x"), (_dgram(ACK, a, 2), "x"), (_dgram(STRUT, b, 3), "y")], 10.0)
    bl.add([(_dgram(NODE, a, 4), "x"), (_dgram(HELLO, b, 5), "y"), (_dgram(NODE, a, 6), "x")], 11.0)
    assert len(bl) == 4 and bl.shed == 2  # reports 1 and 4 superseded by 6
    assert bl.clock == 10.0  # node 1's stream has waited since the first read
    first = bl.take(3)
    # acks / Hellos first, in arrival order; then the streams in the order they started waiting
    assert [_tag(d) for d, _ in first] == [2, 5, 6]
    assert bl.clock == 10.0  # strut 2's report (read at 10.0) still waits
    assert [_tag(d) for d, _ in bl.take(10)] == [3]
    assert len(bl) == 0 and bl.clock is None


def test_backlog_bounds_what_it_cannot_shed() -> None:
    bl = Backlog(max_other=5)
    src = pm.ModuleId.client(1).packed
    bl.add([(_dgram(HELLO, src, i), None) for i in range(8)], 0.0)
    assert len(bl) == 5 and bl.dropped == 3
    assert [_tag(d) for d, _ in bl.take(5)] == [3, 4, 5, 6, 7]  # the newest kept
    with pytest.raises(ValueError):
        Backlog(max_other=0)


class _Sink(asyncio.DatagramProtocol):
    def __init__(self, loop: asyncio.AbstractEventLoop, tr_of: Any) -> None:
        self.loop = loop
        self.tr_of = tr_of
        self.got: list[int] = []
        self.lags: list[float] = []

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.got.append(_tag(data))
        self.lags.append(self.tr_of().receive_lag(self.loop.time()))


def test_udp_receive_lag_follows_the_arrivals_and_sheds_while_behind() -> None:
    """Datagrams that waited 0.3 s in the socket: the lag says so (kernel stamps) while they
    are handed on, 64 per turn of the loop; superseded reports are shed; once caught up the
    lag is ~0 again."""

    async def main() -> tuple[_Sink, UdpTransport, float, list[int]]:
        loop = asyncio.get_running_loop()
        udp = UdpTransport(batch=64, shed=True)
        sink = _Sink(loop, lambda: udp.opened)
        tr = await udp.open(sink, ("127.0.0.1", 0), pm.ModuleId.coordinator())
        addr = tr.get_extra_info("sockname")
        assert udp.receive_lag(loop.time()) < 0.05  # nothing waiting
        out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # 40 modules x 10 reports each (400 state datagrams) and 100 Hellos, then the loop is
        # held for 0.3 s (a starved process): nothing is read meanwhile
        for k in range(10):
            for m in range(40):
                out.sendto(_dgram(NODE, pm.ModuleId.node(m + 1).packed, 1000 * k + m), addr)
            for h in range(10):
                out.sendto(_dgram(HELLO, pm.ModuleId.client(h).packed, 90000 + 10 * k + h), addr)
        time.sleep(0.3)  # noqa: ASYNC251 - the loop held on purpose (a starved process)
        ticks: list[int] = []

        async def ticker() -> None:  # a timer (the coordinator's tick) between batches
            for _ in range(200):
                ticks.append(len(sink.got))
                await asyncio.sleep(0)

        await ticker()
        for _ in range(100):  # bounded: 1 s
            if len(sink.got) >= 140:
                break
            await asyncio.sleep(0.01)
        after = udp.receive_lag(loop.time())
        out.close()
        tr.close()
        return sink, udp, after, ticks

    sink, udp, after, ticks = asyncio.run(main())
    hellos = [t for t in sink.got if t >= 90000]
    reports = [t for t in sink.got if t < 90000]
    assert len(hellos) == 100 and hellos == sorted(hellos)  # never shed, in order, first
    assert sink.got[:100] == hellos
    # of each node's 10 reports only the newest (k = 9) was handed on
    assert sorted(reports) == [9000 + m for m in range(40)]
    assert udp.opened is not None and udp.opened.shed_dropped == 360
    assert sink.lags[0] >= 0.25  # the first datagram handed on had waited ~0.3 s
    # the ticker ran between batches of 64, not only before or after all 140
    assert {64, 128} <= set(ticks)
    assert after < 0.05  # caught up


def test_udp_clock_does_not_advance_over_datagrams_lost_at_a_full_socket() -> None:
    """A small receive buffer overflows while the loop is held 0.3 s: the datagrams it kept are
    read, but silence over the hold proves nothing (some were lost), so the episode's ~0.3 s
    stays in the lag for ``loss_hold_s`` after the losses ended; then it is ~0."""

    async def main() -> tuple[int | None, float, float]:
        loop = asyncio.get_running_loop()
        udp = UdpTransport(rcvbuf=4096, batch=8, shed=True, loss_hold_s=0.2)
        sink = _Sink(loop, lambda: udp.opened)
        tr = await udp.open(sink, ("127.0.0.1", 0), pm.ModuleId.coordinator())
        out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for k in range(300):  # far more than a 4 KiB buffer holds
            out.sendto(
                _dgram(HELLO, pm.ModuleId.client(1).packed, k), tr.get_extra_info("sockname")
            )
        time.sleep(0.3)  # noqa: ASYNC251 - the loop held on purpose (a starved process)
        for _ in range(100):  # bounded: until what the socket kept is handed on
            await asyncio.sleep(0.005)
            if sink.got and udp.opened is not None and not udp.opened.backlog:
                break
        during = udp.receive_lag(loop.time())
        drops = udp.opened.kernel_drops if udp.opened is not None else None
        await asyncio.sleep(0.3)  # past loss_hold_s: every live sender has spoken again
        after = udp.receive_lag(loop.time())
        out.close()
        tr.close()
        return drops, during, after

    drops, during, after = asyncio.run(main())
    if drops is None:
        pytest.skip("SO_MEMINFO is not available here (not Linux)")
    assert drops > 0
    assert during >= 0.25
    assert after < 0.05
