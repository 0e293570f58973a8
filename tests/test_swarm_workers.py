"""``freesn swarm --workers N``: the world port across a process boundary, and a triangle swarm
whose agents run in two worker processes (real UDP between processes, real time)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from freesn_agent.ids import Side
from freesn_sim.swarm import Swarm, SwarmOptions, run_swarm
from freesn_sim.swarm.chips import NodeChips, StrutChips
from freesn_sim.swarm.workerproc import RemoteNodePort, RemoteStrutPort, RemoteWorld
from freesn_sim.swarm.workers import assign
from freesn_sim.swarm.worldserver import OP_MAG_READ, OP_MAGNET, OP_WHEELS, PortLayout, WorldServer


class _Pipe:
    """Collects what a worker would send (the test drives both ends in one process)."""

    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def send_bytes(self, b: bytes) -> None:
        self.sent.append(b)


def _remote(layout: PortLayout) -> RemoteWorld:
    rw = RemoteWorld.__new__(RemoteWorld)  # no event loop: rows are flushed by hand
    rw.conn, rw.layout, rw._rows, rw._flush_armed = _Pipe(), layout, [], True
    rw.snap, rw.messages = np.zeros(layout.size), 0
    return rw


@pytest.fixture(scope="module")
def triangle() -> Swarm:
    sw = Swarm(SwarmOptions(scenario="triangle"), localizer_factory=lambda s, n: None)
    sw.port.prepare()
    return sw


def test_remote_ports_read_what_the_in_process_ports_read(triangle: Swarm) -> None:
    """Snapshot + chips in a worker == the single-process port, bit for bit (same seeds),
    while a wheel turns and a magnet swings."""
    sw = triangle
    w = sw.world
    lay = PortLayout(w.node_ids, w.strut_ids)
    srv = WorldServer(w, sw.port.fields, [lay], 0.02, 0.05, every_step=True)
    rw = _remote(lay)
    nodes = {n: RemoteNodePort(rw, n, NodeChips(0, n), lambda: 0.0) for n in w.node_ids}
    struts = {s: RemoteStrutPort(rw, s, StrutChips(0, s)) for s in w.strut_ids}
    s0 = w.strut_ids[0]
    worst = 0.0
    for k in range(12):
        w.set_wheel_speeds(s0, Side.UPPER, 0.5, 0.3)
        w.set_magnet_height(s0, Side.LOWER, 0.6e-3 + 0.35e-3 * (k % 2))
        rw.snap = srv.step(float(k))[0].copy()
        for n, port in nodes.items():
            for a, b in zip(sw.port.node_imu(n), port.imu(), strict=True):
                worst = max(worst, float(np.abs(a - b).max()))
            b_in = sw.port.node_magnetometers(n)
            assert np.nanmax(np.abs(b_in)) > 1e-4  # the arrays' field, not zeros
            worst = max(worst, float(np.nanmax(np.abs(b_in - port.magnetometers()))))
        for s, sp in struts.items():
            for a, b in zip(sw.port.strut_imu(s), sp.imu(), strict=True):
                worst = max(worst, float(np.abs(a - b).max()))
            worst = max(worst, float(np.abs(sw.port.strut_encoders(s) - sp.encoders()).max()))
            for side in Side:
                h_in = sw.port.strut_magnet_height(s, side)
                worst = max(worst, abs(h_in - sp.magnet_height(side)))
    assert worst == 0.0


def test_commands_reach_the_world_and_fields_follow_the_read_schedule(triangle: Swarm) -> None:
    sw = triangle
    w = sw.world
    lay = PortLayout(w.node_ids, w.strut_ids)
    srv = WorldServer(w, sw.port.fields, [lay], 0.02, 0.05)
    rw = _remote(lay)
    s0, n0 = w.strut_ids[0], w.node_ids[0]
    sp = RemoteStrutPort(rw, s0, StrutChips(0, s0))
    sp.set_wheels(Side.UPPER, 0.25, -0.5)
    sp.set_magnet_target(Side.LOWER, 1.0e-3)
    rw.flush()
    (msg,) = rw.conn.sent
    assert msg[:1] == b"C"
    rows = np.frombuffer(msg[1:], dtype=np.float64).reshape(-1, 5)
    assert rows[:, 0].tolist() == [OP_WHEELS, OP_MAGNET]
    srv.apply(rows)
    assert np.allclose(w.wheel_speeds(s0, Side.UPPER), [0.25, -0.5])
    # never evaluated: every node due at the first step; then only before a read is due
    assert sorted(srv.due_nodes(0.0)) == sorted(w.node_ids)
    srv.refresh_fields(0.0)
    assert srv.due_nodes(0.02) == []  # no read since the evaluation
    srv.apply(np.array([[OP_MAG_READ, n0, 0, 0.03, 0]]))  # n0 read at 0.03, next at 0.08
    assert srv.due_nodes(0.04) == []  # the next step (0.06) still comes before the read
    assert srv.due_nodes(0.06) == [n0]  # the last step before the read at 0.08
    srv.refresh_fields(0.06)
    assert srv.due_nodes(0.08) == []  # once per read


def test_repeated_actuator_targets_are_not_resent_until_the_refresh(triangle: Swarm) -> None:
    """A strut's act loop repeats its targets every 50 ms; the port sends a target only when it
    changes, or again :data:`RESEND_S` of world time after it was last sent; the world ends
    with the same targets as when every row was sent."""
    from freesn_sim.swarm.workerproc import RESEND_S

    w = triangle.world
    lay = PortLayout(w.node_ids, w.strut_ids)
    rw = _remote(lay)
    s0 = w.strut_ids[0]
    sp = RemoteStrutPort(rw, s0, StrutChips(0, s0))
    sent: list[list[float]] = []
    dt = 0.0625  # binary-exact world times
    heights = [0.6e-3] * 6 + [0.95e-3] * 4 + [0.6e-3] * 30
    for k, h in enumerate(heights):
        rw.snap[0] = k * dt  # the snapshot's world time
        sp.set_magnet_target(Side.LOWER, h)
        sp.set_wheels(Side.UPPER, 0.0, 0.0)
        rw.flush()
        rw._flush_armed = True  # no event loop here: the test flushes
    for msg in rw.conn.sent:
        sent += np.frombuffer(msg[1:], dtype=np.float64).reshape(-1, 5).tolist()
    mags = [(round(r[3] * 1e6), k) for k, r in enumerate(sent) if r[0] == OP_MAGNET]
    wheels = [r for r in sent if r[0] == OP_WHEELS]
    # changes go at once (0.6, 0.95 at step 6, 0.6 at step 10), then one refresh a RESEND_S
    per = round(RESEND_S / dt)
    want_h = [600, 950, 600] + [600] * ((len(heights) - 11) // per)
    assert [h for h, _ in mags] == want_h
    assert len(wheels) == 1 + (len(heights) - 1) // per
    assert sp.commands_skipped == 2 * len(heights) - len(mags) - len(wheels)
    assert rw.messages == len(rw.conn.sent) <= len(heights)


def test_field_memo_follows_the_world_state(triangle: Swarm) -> None:
    """The memo's state key changes whenever a connector moves (wheels turn, a magnet lifts):
    memoised fields equal fresh evaluations, and a still world costs no evaluation."""
    from freesn_sim.swarm.fields import FieldTables

    w = triangle.world
    memo = triangle.port.fields
    fresh = FieldTables(w, l_max=memo.l_max, cache_dir=memo.model.cache_dir, memo=False)
    fresh.model = memo.model  # the same tables
    s0 = w.strut_ids[0]
    e0 = memo.evaluations
    for k in range(8):
        w.set_wheel_speeds(s0, Side.LOWER, 0.4 * (k % 2), 0.4)
        w.set_magnet_height(s0, Side.UPPER, 0.6e-3 + 0.35e-3 * (k % 3 == 0))
        w.step(0.02)
        got = memo.field_many(list(w.node_ids))
        for n in w.node_ids:
            assert np.array_equal(got[n], fresh.field_n(n))
    assert memo.evaluations - e0 >= 8  # the moving connector's node(s) were re-evaluated
    for s in w.strut_ids:  # everything stops where it is
        for side in Side:
            w.set_wheel_speeds(s, side, 0.0, 0.0)
            w.set_magnet_height(s, side, w.magnet_height(s, side))
    w.step(0.02)
    memo.field_many(list(w.node_ids))
    before = memo.evaluations
    w.step(0.02)
    memo.field_many(list(w.node_ids))
    assert memo.evaluations == before


def test_assign_spreads_nodes_and_struts() -> None:
    lays = assign([1, 2, 3, 4], [1, 2, 3, 4, 5, 6, 7], 2)
    assert [lay.node_ids for lay in lays] == [[1, 3], [2, 4]]
    assert [lay.strut_ids for lay in lays] == [[1, 3, 5, 7], [2, 4, 6]]
    assert lays[1].size == 2 + 2 * 132 + 3 * 12


@pytest.mark.slow
def test_workers_write_their_profiles(tmp_path: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    """``FREESN_WORKER_PROFILE=DIR``: each worker runs under cProfile and leaves its profile."""
    import pstats

    from freesn_sim.swarm.workerproc import PROFILE_ENV

    monkeypatch.setenv(PROFILE_ENV, str(tmp_path))
    run_swarm(SwarmOptions(scenario="triangle", workers=2, duration=3.0, motions=False, seed=0))
    profiles = sorted(p.name for p in tmp_path.iterdir())
    assert profiles == ["worker-0.prof", "worker-1.prof"]
    for name in profiles:  # the agents' loops ran under the profiler
        st = pstats.Stats(str(tmp_path / name))
        assert any(fn[2] == "on_imu" for fn in st.stats), name  # type: ignore[attr-defined]


@pytest.mark.slow
def test_triangle_in_two_worker_processes_is_identified() -> None:
    res: dict[str, Any] = run_swarm(
        SwarmOptions(scenario="triangle", workers=2, duration=50.0, motions=False, seed=0)
    )
    assert res["identified"], (res["topology"], res["truth"])
    assert res["wrong_ids"] == [] and res["missing"] == [] and res["phantom"] == []
    assert res["fusion_runs"] > 0
    wk = res["workers"]
    assert wk["n"] == 2 and all("error" not in p for p in wk["processes"])
    assert all(p["snapshots"] > 0.5 * wk["world_steps_expected"] for p in wk["processes"])
    assert wk["mag_reads_fraction"] > 0.8  # the nodes' 20 Hz loops ran in the workers
    for p in wk["processes"]:  # repeated actuator targets held back; commands still went
        assert p["command_messages"] > 0 and p["commands_skipped"] > 0
    d = res["datagrams"]
    assert d["sent"] > 1000 and d["unroutable"] == 0  # the agents' counters came back
    assert res["cpu_s_per_module_per_sim_s"] > 0


def test_snapshot_pipe_skips_instead_of_blocking_when_a_worker_falls_behind() -> None:
    """A worker that reads nothing: the world's snapshot sends never block (a 2 s send
    timeout would raise), they stop after a few snapshots fill the pipe and resume, newest
    first, once the worker has read what was queued."""
    import socket
    import struct
    from multiprocessing.connection import Connection

    from freesn_sim.swarm.workers import SNAPSHOT_BACKLOG, SnapshotPipe

    mine, theirs = socket.socketpair()
    mine.setsockopt(socket.SOL_SOCKET, socket.SO_SNDTIMEO, struct.pack("ll", 2, 0))
    world, worker = Connection(mine.detach()), Connection(theirs.detach())
    try:
        frame = 1 + 8 * 3060  # a fig9 x 10 worker's snapshot (55 modules)
        pipe = SnapshotPipe(world, frame)
        sent = [pipe.send(b"S" + np.full(3060, float(k)).tobytes()) for k in range(50)]
        assert 1 <= sum(sent) <= SNAPSHOT_BACKLOG + 1 and pipe.skipped == 50 - sum(sent)
        assert all(sent[: sum(sent)])  # the first ones went, the rest were skipped
        got = []
        while worker.poll(0.1):
            got.append(np.frombuffer(worker.recv_bytes()[1:])[0])
        assert got == list(range(sum(sent)))
        assert pipe.send(b"S" + np.full(3060, 99.0).tobytes())  # room again
        assert np.frombuffer(worker.recv_bytes()[1:])[0] == 99.0
    finally:
        world.close()
        worker.close()
