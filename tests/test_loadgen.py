"""Load generator: the synthetic truss, its signed datagrams at the agents' rates, and a real
coordinator driven over UDP on 127.0.0.1 (topology = truth, fusion at its rate, status answered)."""

from __future__ import annotations

import asyncio
import math
from collections import Counter
from typing import Any

import numpy as np
import pytest

from freesn_agent import quat
from freesn_agent.ids import Side
from freesn_coordinator.core import CoordinatorCore
from freesn_coordinator.daemon import CoordinatorService
from freesn_coordinator.status_cli import query
from freesn_lab.loadgen import LoadConfig, LoadGenerator, LoadTruth, lattice_shape, run_load
from protocol import messages as pm
from protocol.codec import decode
from protocol.examples import TEST_KEY

COORD = ("127.0.0.1", 9)  # never sent to in the sans-IO tests


def test_lattice_sizes_degrees_and_cycles() -> None:
    for modules in (60, 300, 1000):
        t = LoadTruth(LoadConfig(modules=modules))
        n, e = len(t.topology.nodes()), len(t.topology.struts())
        assert abs(n + e - modules) <= 8, (modules, n, e)
        rows, cols = lattice_shape(modules)
        assert n == rows * cols and e == 3 * rows * cols - 2 * rows - 2 * cols + 1
        assert max(len(v) for v in t.tracks.values()) <= 6  # a node holds at most six struts
        assert e - n + 1 > 0  # independent cycles for Eq. 20
    assert lattice_shape(60) == (2, 10)  # a chain of triangles


def test_tracks_match_the_geometry_and_unknowns_are_one_sided() -> None:
    t = LoadTruth(LoadConfig(modules=200, seed=3, unidentified=0.1))
    topo = t.topology
    assert len(t.unknown) == round(0.1 * len(topo.struts()))
    assert len({sid for sid, _ in t.unknown}) == len(t.unknown)  # at most one side per strut
    for nid, tracks in t.tracks.items():
        for tr in tracks:
            assert topo.attachment(tr.strut_id, tr.side) == nid
            assert (tr.claim is None) == ((tr.strut_id, tr.side) in t.unknown)
            # Sec. IV-A: the lower array's p in H is the strut's z axis (upper: -z), both from
            # the estimates the agents report
            z_from_node = quat.rotate(t.q_h_n[nid], tr.p_n) * tr.side.z_sign
            z_from_strut = quat.rotate(t.q_h_s[(tr.strut_id, tr.side)], [0.0, 0.0, 1.0])
            assert np.allclose(z_from_node, z_from_strut, atol=1e-9)
            assert math.isclose(float(np.linalg.norm(tr.p_n)), 1.0, abs_tol=1e-12)
    # flat on the ground: every strut horizontal, so a tilt test fits every unknown side
    assert all(abs(v - math.pi / 2) < 1e-9 for v in t.tilt.values())


def test_datagrams_are_signed_and_at_the_agents_rates() -> None:
    cfg = LoadConfig(modules=60, seed=1)
    gen = LoadGenerator(cfg, TEST_KEY, COORD, now=0.0)
    n_mod = len(gen.agents)
    out = gen.start(0.0)
    for k in range(round(2.0 / gen.step_s)):  # 2 s of batches
        out += gen.step(k * gen.step_s)
    kinds: Counter[str] = Counter()
    counters: dict[pm.ModuleId, list[int]] = {}
    for data, addr in out:
        assert addr == COORD and len(data) <= 1200
        d = decode(data, TEST_KEY)  # verifies the HMAC tag
        assert d.dst == pm.ModuleId.coordinator() and d.epoch == cfg.epoch
        counters.setdefault(d.src, []).append(d.counter)
        kinds[type(d.message).__name__] += 1
    assert kinds["Hello"] == n_mod
    n_nodes = len(gen.truth.topology.nodes())
    # 2 s at 20 Hz per report, a heartbeat every 0.5 s
    assert kinds["NodeReport"] == 40 * n_nodes
    assert kinds["StrutReport"] == 40 * (n_mod - n_nodes)
    assert kinds["Heartbeat"] == 4 * n_mod
    assert all(c == list(range(len(c))) for c in counters.values())  # one counter per module


def test_shards_split_the_modules() -> None:
    a = LoadGenerator(LoadConfig(modules=60, shard=(0, 2)), TEST_KEY, COORD)
    b = LoadGenerator(LoadConfig(modules=60, shard=(1, 2)), TEST_KEY, COORD)
    assert set(a.agents).isdisjoint(b.agents)
    assert len(a.agents) + len(b.agents) == len(a.truth.modules())
    with pytest.raises(ValueError, match="shard"):
        LoadGenerator(LoadConfig(modules=60, shard=(2, 2)), TEST_KEY, COORD)


async def _drive(modules: int, duration: float) -> dict[str, Any]:
    core = CoordinatorCore()
    svc = CoordinatorService(TEST_KEY, 7, ("127.0.0.1", 0), core=core, peer_table=False)
    await svc.start()
    assert svc.endpoint is not None
    addr = svc.endpoint.local_addr
    loop = asyncio.get_running_loop()
    gen = LoadGenerator(LoadConfig(modules=modules, seed=2), TEST_KEY, addr, now=loop.time())
    runs: list[tuple[float, int]] = []

    async def sample() -> None:
        while True:
            runs.append((loop.time(), core.fusion_runs))
            await asyncio.sleep(0.25)

    async def late_status() -> dict[str, Any]:
        await asyncio.sleep(duration - 1.5)  # once every module has spoken
        return await query(addr, TEST_KEY, wait_s=3.0, bind=("127.0.0.1", 0))

    sampler = asyncio.create_task(sample())
    stats = await asyncio.gather(run_load(gen, duration), late_status())
    sampler.cancel()
    topo = gen.truth.topology
    correct = sum(
        core.topology.has_strut(s) and core.topology.attachment(s, side) == topo.attachment(s, side)
        for s in topo.struts()
        for side in Side
    )
    link = svc.endpoint.link.stats
    await svc.close()
    return {
        "gen": stats[0],
        "status": stats[1],
        "correct": correct,
        "connectors": 2 * len(topo.struts()),
        "unknown": len(gen.truth.unknown),
        "runs": runs,
        "interval": core.fusion_interval,
        "coord_received": link.received,
        "coord_drops": link.dropped_total,
        "modules": len(gen.agents),
        "fusion_errors": core.fusion_errors,
    }


@pytest.mark.slow
def test_coordinator_identifies_and_fuses_the_synthetic_truss_over_udp() -> None:
    duration = 6.0
    r = asyncio.run(_drive(60, duration))
    gen = r["gen"]
    assert isinstance(gen, dict)
    assert r["correct"] == r["connectors"]  # 𝔾 equals the truth, the unknown sides included
    assert r["unknown"] > 0 and gen["wrong"] == 0
    assert gen["assigned"] + gen["decoded"] >= r["unknown"]  # identification did it
    assert r["coord_drops"] == 0 and gen["dropped"] == 0
    # fusion at its rate once the truss is known: over the last 4 s, 2 Hz within one run
    runs = r["runs"]
    assert isinstance(runs, list)
    t_end, n_end = runs[-1]
    t0, n0 = next((t, n) for t, n in runs if t >= t_end - 4.0)
    rate = (n_end - n0) / (t_end - t0)
    assert rate >= 1.0 / r["interval"] - 1.0 / (t_end - t0) - 1e-9, rate
    # the coordinator heard every module at about the agents' rate (22 datagrams/s each)
    per_module = r["coord_received"] / r["modules"] / duration
    assert 18.0 < per_module < 24.0, per_module
    status = r["status"]
    assert isinstance(status, dict)
    assert sum(m["alive"] for m in status["modules"]) >= r["modules"]


@pytest.mark.slow
def test_identification_by_magnetic_frames_in_simulated_time() -> None:
    """Estimates too noisy for the pose search (Fig. 6, first branch): the coordinator's
    IdentifyRequest rounds, the struts' BitStreamStart answers and the nodes' decoded frames
    identify every new connector; the traffic stays at the static configuration's need plus a
    small identification share (no fan-out to every strut per open track)."""
    from freesn_lab.fusion.synthetic import NoiseModel
    from freesn_lab.loadgen import simulate

    noise = NoiseModel(node_deg=6.0, strut_z_deg=8.0, strut_deg=10.0, yaw_deg=15.0)
    cfg = LoadConfig(modules=60, seed=5, unidentified=0.1, noise=noise)
    gen = LoadGenerator(cfg, TEST_KEY, COORD)
    core = CoordinatorCore()
    duration = 14.0
    run = simulate(gen, core, duration)
    link = run.link
    assert run.simulated_s == pytest.approx(duration, abs=gen.step_s)
    assert 0.0 < run.coordinator_cpu_s < 60.0
    topo = gen.truth.topology
    correct = sum(
        core.topology.attachment(s, side) == topo.attachment(s, side)
        for s in topo.struts()
        for side in Side
    )
    st = gen.stats()
    assert correct == 2 * len(topo.struts()) and st["wrong"] == 0
    assert st["decoded"] == len(gen.truth.unknown) == 4 and st["assigned"] == 0
    assert st["bit_streams"] >= 4 and not core.identifier.pending
    n = len(gen.agents)
    # in: 20 reports + 2 heartbeats per module per second (+ Hellos, BitStreamStarts)
    assert 21.5 < link.stats.received / n / duration < 22.6
    # out: 2 heartbeats per module per second + once per connector AttachSide and BitStreamStop
    # + the identification rounds
    assert 2.0 < link.stats.sent / n / duration < 2.5
    assert core.fusion_runs >= 2 * duration - 1 and core.fusion_errors == 0
