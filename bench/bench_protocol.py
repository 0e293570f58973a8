"""Protocol throughput on one core: encode + sign + verify + decode (target >= 50,000 msgs/s).

Measured as CPU time of this process (``time.process_time``), best of several repeats, so other
jobs on the shared 2-core machine do not count against it.  Two paths:

* ``codec``: ``codec.encode`` (msgpack float32 + header + HMAC-SHA256 tag) then ``codec.decode``
  (frame checks, tag verification, msgpack with limits, validation into typed messages);
* ``link``: ``Link.send`` + ``datagrams_to_send`` on one link and ``Link.receive_datagram`` on
  another -- the same plus counters, addressing, the replay window and peer bookkeeping.

The *typical node report* is a node with 3 tracked struts (the fig9 configuration has 3-4 per
node), two of them identified.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from freesn_agent.ids import Side
from protocol.codec import decode, encode
from protocol.examples import TEST_KEY, f32
from protocol.link import Link
from protocol.messages import (
    Health,
    Heartbeat,
    IdSource,
    Message,
    ModuleId,
    NodeReport,
    StrutReport,
    Track,
)

TARGET = 50_000


def typical_node_report() -> NodeReport:
    return NodeReport(
        stamp_ns=123_456_789_000,
        q_h_n=(f32(0.9238795), 0.0, 0.0, f32(0.3826834)),
        omega_n=(0.001, -0.002, 0.25),
        sensor_ok=(1 << 42) - 1,
        tracks=(
            Track(1, (0.0, f32(0.6), f32(0.8)), 0.97, 3, Side.LOWER, IdSource.DECODED),
            Track(2, (f32(0.8), 0.0, f32(-0.6)), 0.91, 5, Side.UPPER, IdSource.ASSIGNED),
            Track(3, (0.0, 0.0, -1.0), 0.55, decoding=True),
        ),
    )


def _rate(fn: Callable[[], object], n: int, reps: int = 15) -> float:
    best = float("inf")
    for _ in range(reps):
        t0 = time.process_time()
        for _ in range(n):
            fn()
        best = min(best, time.process_time() - t0)
    return n / best


def _codec_cycle(msg: Message) -> Callable[[], object]:
    src, dst = ModuleId.node(1), ModuleId.coordinator()
    counter = [0]

    def cycle() -> object:
        counter[0] += 1
        d = encode(msg, src=src, dst=dst, epoch=1_765_000_000, counter=counter[0], key=TEST_KEY)
        return decode(d, TEST_KEY).message

    return cycle


def _link_cycle(msg: Message) -> Callable[[], object]:
    a = Link(ModuleId.node(1), TEST_KEY, 1_765_000_000)
    b = Link(ModuleId.coordinator(), TEST_KEY, 1_765_000_001)
    addr_b, addr_a = ("127.0.0.1", 7600), ("127.0.0.1", 7601)
    dst = ModuleId.coordinator()

    def cycle() -> object:
        a.send(msg, addr_b, dst)
        ((data, _),) = a.datagrams_to_send(0.0)
        return b.receive_datagram(data, addr_a, 0.0)

    return cycle


def _coordinator_receive_rate(msg: Message, peers: int = 100, n: int = 20_000) -> float:
    """Receive-side rate of a coordinator link that follows ``peers`` senders (datagrams
    pre-encoded, round-robin over the senders), timers serviced as an endpoint would."""
    coord = Link(ModuleId.coordinator(), TEST_KEY, 1_765_000_000)
    senders = [Link(ModuleId.node(i), TEST_KEY, 1_765_000_000 + i) for i in range(peers)]
    dst = ModuleId.coordinator()
    data: list[tuple[bytes, tuple[str, int]]] = []
    for k in range(n):
        s = senders[k % peers]
        s.send(msg, ("127.0.0.1", 7600), dst)
        ((d, _),) = s.datagrams_to_send(0.0)
        data.append((d, ("127.0.0.1", 8000 + k % peers)))
    t0 = time.process_time()
    for k, (d, addr) in enumerate(data):
        now = k * 1e-4
        coord.receive_datagram(d, addr, now)
        t = coord.next_timer()
        if t is not None and t <= now:
            coord.handle_timer(now)
        coord.datagrams_to_send(now)
    return n / (time.process_time() - t0)


def run() -> dict[str, object]:
    nr = typical_node_report()
    hb = Heartbeat(12.5, Health(loop_hz=100.0))
    sr = StrutReport(
        1,
        ModuleId.node(1),
        (0.5, 0.5, 0.5, 0.5),
        0b1000011,
        (0.0, -0.005),
        0.3,
        (ModuleId.node(1), ModuleId.node(2)),
        (0.1, 0.2, 0.3, 0.4),
    )
    n = 5_000  # per repeat; best of 15 repeats (the machine is shared)
    size = len(
        encode(
            nr, src=ModuleId.node(1), dst=ModuleId.coordinator(), epoch=1, counter=1, key=TEST_KEY
        )
    )
    codec_nr = _rate(_codec_cycle(nr), n)
    link_nr = _rate(_link_cycle(nr), n)
    out: dict[str, object] = {
        "node_report_bytes": size,
        "node_report_tracks": len(nr.tracks),
        "codec_node_report_msgs_per_s": round(codec_nr),
        "link_node_report_msgs_per_s": round(link_nr),
        "codec_heartbeat_msgs_per_s": round(_rate(_codec_cycle(hb), n)),
        "codec_strut_report_msgs_per_s": round(_rate(_codec_cycle(sr), n)),
        "coordinator_100_peers_receive_msgs_per_s": round(_coordinator_receive_rate(nr)),
        "target_msgs_per_s": TARGET,
        "meets_target": codec_nr >= TARGET,
        "clock": "process_time (CPU of this process, one thread)",
    }
    return out
