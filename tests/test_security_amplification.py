"""Issue 11, item 3: the answer to one datagram is bounded, snapshots are packed greedily and
merged by one snapshot id, clients are rate limited, and the identification fan-out is one
request per round covering every open track.  ``freesn status`` against a 10,000-module registry
loses no module.

The registry: every node id (4,095) and every strut id (4,095) -- the whole id space of modules --
and, to reach the 10,000 records the issue asks for, 1,810 entries under COORDINATOR-kind ids
(``ModuleState.module`` may hold any non-broadcast id); plus an edge per strut and a pose per node
and strut: 22,285 records in all.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import random
from types import SimpleNamespace
from typing import Any

import pytest

from freesn_agent.ids import Side
from freesn_coordinator.core import CoordinatorCore, EdgeInfo, StrutView
from freesn_coordinator.daemon import CoordinatorService
from freesn_coordinator.registry import ModuleEntry
from protocol import messages as pm
from protocol.codec import MAX_DATAGRAM, OVERHEAD, encode, encode_payload
from protocol.examples import TEST_KEY
from protocol.faults import FaultConfig
from protocol.status import SnapshotCollector, SnapshotLimits, SnapshotServer
from tests.test_service_shell import Recorder, run

pytestmark = pytest.mark.timeout(300)

C0 = pm.ModuleId.coordinator()
CLIENT = pm.ModuleId.client(9)
N_MODULES = 10_000


def _module_ids() -> list[pm.ModuleId]:
    ids = [pm.ModuleId.node(i) for i in range(pm.NUM_MAX + 1)]
    ids += [pm.ModuleId.strut(i) for i in range(pm.NUM_MAX + 1)]
    ids += [pm.ModuleId.coordinator(1 + i) for i in range(N_MODULES - len(ids))]
    assert len(ids) == N_MODULES and len(set(ids)) == N_MODULES
    return ids


def big_core(n_modules: int = N_MODULES) -> CoordinatorCore:
    """A coordinator whose registry holds 10,000 modules (module docstring), or the first
    ``n_modules`` of them."""
    core = CoordinatorCore(status=SnapshotServer(rng=random.Random(5)))
    for k, m in enumerate(_module_ids()[:n_modules]):
        core.registry.modules[m] = ModuleEntry(
            m,
            0.0,
            math.inf,  # never expires
            epoch=1_765_000_000 + k,
            status=pm.HealthStatus(k % 4),
            faults=k % 7,
            drops=(k % 3,),
        )
    n = pm.NUM_MAX + 1
    for s in range(n):
        core.struts[s] = StrutView()
        core.edges[(s, Side.LOWER)] = EdgeInfo(s, 1, pm.EdgeSource.DECODED, 0.0)
        core.edges[(s, Side.UPPER)] = EdgeInfo((s + 1) % n, 2, pm.EdgeSource.SEARCH, 0.0)
    q = (1.0, 0.0, 0.0, 0.0)
    core.estimate = SimpleNamespace(
        roots=[0],
        node_position={i: (0.1 * i, -0.2, 0.3) for i in range(n)},
        node_orientation=dict.fromkeys(range(n), q),
        strut_position={i: (0.1 * i, 0.2, -0.3) for i in range(n)},
        strut_orientation=dict.fromkeys(range(n), q),
    )
    return core


def _datagrams(msgs: list[tuple[pm.ModuleId, pm.Message]]) -> list[bytes]:
    return [
        encode(m, src=C0, dst=dst, epoch=2**32 - 1, counter=2**64 - 1, key=TEST_KEY)
        for dst, m in msgs
    ]


def test_one_status_query_gets_at_most_one_datagram_then_at_most_16() -> None:
    core = big_core()
    q = pm.StatusQuery(1)
    q_bytes = len(encode(q, src=CLIENT, dst=C0, epoch=1, counter=1, key=TEST_KEY))
    assert q_bytes == 42
    assert core.on_message(1.0, CLIENT, q) is None
    first = _datagrams(core.drain())
    # without the snapshot id this client was issued: chunk 0 alone (address not validated)
    assert len(first) == 1 and len(first[0]) <= MAX_DATAGRAM
    assert sum(map(len, first)) / q_bytes < 30  # was 685 datagrams / 180 KB
    chunk0 = pm.StateSnapshot.from_wire(_payload(first[0]))
    assert chunk0.chunk == 0 and chunk0.chunk_count > 500
    # with it: the listed chunks, at most 16, however many are listed
    q2 = pm.StatusQuery(2, chunk0.snapshot_id, tuple(range(1, 65)))
    core.on_message(1.01, CLIENT, q2)
    second = _datagrams(core.drain())
    assert len(second) == SnapshotLimits().per_query == 16
    assert max(map(len, second)) <= MAX_DATAGRAM
    assert sum(map(len, second)) <= SnapshotLimits().max_answer_bytes == 19_200
    got = [pm.StateSnapshot.from_wire(_payload(d)) for d in second]
    assert [c.chunk for c in got] == list(range(1, 17))
    assert {c.snapshot_id for c in got} == {chunk0.snapshot_id}  # one snapshot throughout
    assert {c.query_id for c in got} == {2}
    # a module id asking for status gets nothing; a forged snapshot id gets chunk 0 only
    core.on_message(1.02, pm.ModuleId.node(3), pm.StatusQuery(3, chunk0.snapshot_id))
    assert core.drain() == []
    core.on_message(1.03, pm.ModuleId.client(10), pm.StatusQuery(4, chunk0.snapshot_id))
    assert len(core.drain()) == 1


def _payload(datagram: bytes) -> Any:
    import msgpack

    return msgpack.unpackb(datagram[22:-16], use_list=False)


def test_snapshot_chunks_are_packed_greedily() -> None:
    core = big_core()
    chunks = core.snapshot(0.0, 1)
    sizes = [len(encode_payload(c)) + OVERHEAD for c in chunks]
    assert max(sizes) <= MAX_DATAGRAM
    assert sum(sizes[:-1]) / (len(sizes) - 1) > 1_000  # fixed 12-record chunks: ~350 bytes
    records = [r for c in chunks for r in (*c.modules, *c.edges, *c.poses)]
    assert len(records) == N_MODULES + 4_095 + 8_190
    # greedy: the first record of each chunk would not have fitted into the previous one (or
    # that list was full); sizes with the largest header values, as the packer assumes them
    for prev, nxt in itertools.pairwise(chunks):
        first = (nxt.modules or nxt.edges or nxt.poses)[0]
        lists = (prev.modules, prev.edges, prev.poses)
        which = 0 if nxt.modules else 1 if nxt.edges else 2
        full = len(lists[which]) >= pm.MAX_LIST
        worst = dataclasses.replace(
            prev,
            query_id=2**32 - 1,
            snapshot_id=2**32 - 1,
            stamp_ns=2**64 - 1,
            chunk=300,
            root=pm.ModuleId.node(4000),
        )
        size = len(encode_payload(worst)) + OVERHEAD + len(encode_payload_rec(first))
        assert full or size > MAX_DATAGRAM - 6  # (list headers: up to 2 bytes short each)


def encode_payload_rec(rec: Any) -> bytes:
    import msgpack

    return bytes(msgpack.packb(rec.to_wire(), use_single_float=True))


def test_per_client_and_total_rate_limits() -> None:
    core = big_core()
    core.on_message(0.0, CLIENT, pm.StatusQuery(1))
    (c0,) = [m for _, m in core.drain()]
    assert isinstance(c0, pm.StateSnapshot)
    sent = 0
    for k in range(100):  # 100 queries within 0.1 s, each asking for 64 chunks
        q = pm.StatusQuery(2 + k, c0.snapshot_id, tuple(range(64 * (k % 8), 64 * (k % 8) + 64)))
        core.on_message(0.001 * k, CLIENT, q)
        sent += len(core.drain())
    lim = SnapshotLimits()
    assert sent <= lim.client_burst + lim.client_rate * 0.1 + 1
    # many clients at once: the bucket of all clients holds (256 datagrams), and they share one
    # capture of the state (no number of clients makes the coordinator rebuild faster)
    core = big_core(1_000)
    built = core.status.built
    total = 0
    for c in range(24):
        cid = pm.ModuleId.client(100 + c)
        core.on_message(1.0, cid, pm.StatusQuery(1))
        first = [m for _, m in core.drain()]
        total += len(first)
        if first:
            assert isinstance(first[0], pm.StateSnapshot)
            core.on_message(1.0, cid, pm.StatusQuery(2, first[0].snapshot_id, tuple(range(64))))
            total += len(core.drain())
    assert lim.total_burst - 16 <= total <= lim.total_burst
    assert core.status.built == built + 1


def test_collector_merges_one_snapshot_and_never_asks_for_more_than_64() -> None:
    server = SnapshotServer(rng=random.Random(1))
    core = big_core()
    col = SnapshotCollector()
    q = col.query()
    (c0,) = server.answer(0.0, CLIENT, q, lambda: core.snapshot_content(0.0))
    assert col.add(c0) and col.count is not None and col.count > 64
    q = col.query()  # more than 64 missing: the query lists 64 and is valid
    assert len(q.chunks) == 64 and q.snapshot_id == c0.snapshot_id
    some = server.answer(0.01, CLIENT, q, lambda: core.snapshot_content(0.01))
    assert [col.add(c) for c in some] == [True] * 16 and not col.awaiting
    # the server gave the snapshot up (expired): an answer to a newer query brings another id
    later = 20.0
    q = col.query()
    (fresh,) = server.answer(later, CLIENT, q, lambda: core.snapshot_content(later))
    assert fresh.snapshot_id != c0.snapshot_id
    # a late chunk of the old snapshot answering an older query: discarded, nothing mixed
    late = some[0]._replace(chunk=40) if hasattr(some[0], "_replace") else some[0]
    assert col.add(fresh) and col.snapshot_id == fresh.snapshot_id and len(col.chunks) == 1
    assert not col.add(late) and col.discarded == 1
    n = 0
    while not col.done and n < 200:
        q = col.query()
        for c in server.answer(later + 0.01 * n, CLIENT, q, lambda: core.snapshot_content(0.0)):
            col.add(c)
        n += 1
    assert col.done
    snap = col.merged()
    assert len(snap.modules) == N_MODULES and len({m.module for m in snap.modules}) == N_MODULES


def test_freesn_status_against_a_10000_module_registry_loses_no_module() -> None:
    """End to end on 127.0.0.1 (virtual time), 10 % of the coordinator's datagrams lost."""
    from freesn_coordinator.status_cli import query

    async def main() -> tuple[dict[str, Any], dict[str, Any]]:
        coord = CoordinatorService(
            TEST_KEY,
            1000,
            ("127.0.0.1", 0),
            core=big_core(),
            notifier=Recorder(),
            faults=FaultConfig.from_loss(0.1, seed=3),
        )
        await coord.start()
        assert coord.endpoint is not None
        try:
            st = await query(coord.endpoint.local_addr, TEST_KEY, wait_s=60.0, client=9)
            return st, coord.stats()
        finally:
            await coord.close()

    st, stats = run(main())
    mods = [m["module"] for m in st["modules"]]
    assert len(mods) == N_MODULES and len(set(mods)) == N_MODULES
    assert len(st["edges"]) == 4_095 and len(st["poses"]) == 8_190
    assert stats["faults"]["dropped"] > 0  # chunks were lost and asked for again
    assert st["modules"][1]["link_drops"] == 1  # the modules' reported link drops travel


def test_identification_fanout_is_one_request_per_round_covering_the_open_tracks() -> None:
    """10 nodes with 4 unknown tracks each, 30 alive struts: 4 s of reports and ticks.  Before,
    every open track was broadcast to every alive strut each second (40 x 31 datagrams/s)."""
    core = CoordinatorCore()
    struts = [pm.ModuleId.strut(s) for s in range(30)]
    nodes = [pm.ModuleId.node(n) for n in range(10)]
    for m in struts + nodes:
        core.on_message(0.0, m, pm.Hello("m", 0.5, 0, True))
    core.drain()
    p = [(0.0, 0.6, 0.8), (0.8, 0.0, -0.6), (0.0, -1.0, 0.0), (-0.6, 0.0, 0.8)]
    rounds: list[list[tuple[pm.ModuleId, pm.Message]]] = []
    t = 0.0
    while t < 4.0:
        for n in nodes:
            for m in struts + nodes:  # everyone stays alive
                core.registry.seen(t, m)
            tracks = tuple(pm.Track(k, p[k], 0.9) for k in range(4))
            core.on_message(
                t, n, pm.NodeReport(int(t * 1e9), (1.0, 0.0, 0.0, 0.0), (0.0,) * 3, 0, tracks)
            )
        core.tick(t)
        out = [(d, m) for d, m in core.drain() if isinstance(m, pm.IdentifyRequest)]
        if out:
            rounds.append(out)
        t = round(t + 0.05, 10)
    datagrams = sum(
        len([s for s in struts if s.accepts(d)]) if d.is_broadcast else 1
        for r in rounds
        for d, _ in r
    )
    # 40 open tracks take two datagrams (33 per datagram) for each strut, one for each node
    per_round = 30 * math.ceil(40 / (1 + pm.MAX_MORE)) + 10
    assert len(rounds) == 4 and datagrams == 4 * per_round == 280  # was 4 x 40 x 31 = 4,960
    for r in rounds:
        per_dst: dict[pm.ModuleId, set[tuple[pm.ModuleId, int]]] = {}
        for d, m in r:
            assert isinstance(m, pm.IdentifyRequest) and not d.is_broadcast
            per_dst.setdefault(d, set()).update((x.node, x.track_id) for x in m.split())
        everything = {(n, k) for n in nodes for k in range(4)}
        assert all(per_dst[s] == everything for s in struts)  # each strut: every open track
        assert all(per_dst[n] == {(n, k) for k in range(4)} for n in nodes)  # a node: its own
