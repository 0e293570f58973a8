"""The world process's per-module cuts (issue 16) keep what the swarm sees: the gap-node caches
of the pose field model, the static fast paths of the world step, the batched snapshot reads and
the chips' block draws."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from freesn_agent.ids import Side
from freesn_sim.scenario import load_scenario
from freesn_sim.sensors import Mpu6050Model
from freesn_sim.swarm import Swarm, SwarmOptions
from freesn_sim.swarm.copies import build_copies_world, scenario_copies
from freesn_sim.swarm.fields import FieldTables
from freesn_sim.swarm.workers import assign
from freesn_sim.swarm.worldserver import WorldServer
from freesn_sim.world import closure


@pytest.fixture(scope="module")
def triangle() -> Swarm:
    sw = Swarm(SwarmOptions(scenario="triangle"), localizer_factory=lambda s, n: None)
    sw.port.prepare()
    return sw


def _connected(w: object) -> list[tuple[int, Side]]:
    return [(s, d) for s in w.strut_ids for d in Side if w.connection(s, d) is not None]  # type: ignore[attr-defined]


def test_gap_cache_matches_the_direct_sums_while_magnets_swing_and_wheels_turn(
    triangle: Swarm,
) -> None:
    """Cached (gap-node sums) against uncached (one tensor-product sum) fields, swinging
    magnets then a rolling vehicle: within 20 nT of ≈ 30 mT fields (float32 tables, the
    uncached sums in float32), and the cache is used (hits) while only magnets move."""
    w = triangle.world
    fast = triangle.port.fields
    slow = FieldTables(w, l_max=fast.l_max, cache_dir=fast.model.cache_dir, memo=False)
    slow.model = type(fast.model).__new__(type(fast.model))
    slow.model.__dict__.update(fast.model.__dict__)
    slow.model.gap_cache = False
    fast.memo = False
    nodes = list(w.node_ids)
    conn = _connected(w)
    s0 = conn[0][0]
    worst, big = 0.0, 0.0
    try:
        hits0 = fast.model.caches["field"].hits
        for k in range(10):
            for s, side in conn:
                w.set_magnet_height(s, side, 0.6e-3 + 0.35e-3 * ((k + s) % 2))
            if k >= 6:  # then one vehicle drives: new poses every step
                w.set_wheel_speeds(s0, Side.LOWER, 0.5, 0.3)
            w.step(0.02)
            a, b = fast.field_many(nodes), slow.field_many(nodes)
            for n in nodes:
                worst = max(worst, float(np.abs(a[n] - b[n]).max()))
                big = max(big, float(np.abs(b[n]).max()))
        assert fast.model.caches["field"].hits > hits0
    finally:
        fast.memo = True
        w.set_wheel_speeds(s0, Side.LOWER, 0.0, 0.0)
    assert big > 1e-2  # real fields
    assert worst < 2e-8  # measured ≈ 1e-8


def test_gap_cache_values_do_not_depend_on_the_batch(triangle: Swarm) -> None:
    """A node's field is the same evaluated alone, in a batch, before or after its poses were
    cached (to 1e-15 T: float64 sums of the same table values)."""
    w = triangle.world
    ft = triangle.port.fields
    nodes = list(w.node_ids)
    for s, side in _connected(w):
        w.set_magnet_height(s, side, 0.8e-3)
    w.step(0.02)
    for c in ft.model.caches.values():
        c._d.clear()
    ft._memo.clear()
    alone = {n: ft.field_n(n) for n in reversed(nodes)}  # new poses, one node at a time
    ft._memo.clear()
    batch = ft.field_many(nodes)  # every value from the cache now
    for n in nodes:
        assert np.allclose(alone[n], batch[n], rtol=0.0, atol=1e-15)


def test_static_step_is_exact_and_skips_the_rolling_solve() -> None:
    w = load_scenario("fig9").build_world(seed=0)
    for _ in range(5):
        w.step(0.02)
    st = w._state
    t = w._topology()
    lengths, cmd = st.reaches(t.att), st.wheel_cmds(t.att)
    assert not np.any(cmd)
    omega = closure.solve_rates(t, st.r, lengths, cmd, w._w_slip, w.spec)
    assert omega.shape == (len(t.rot), 3) and not np.any(omega)
    # the full path with a vanishing command answers (numerically) zero too
    tiny = closure.solve_rates(t, st.r, lengths, np.full_like(cmd, 1e-200), w._w_slip, w.spec)
    assert np.abs(tiny).max() < 1e-190
    r0 = st.r.copy()
    w.step(0.02)
    assert np.array_equal(w._state.r, r0)  # at rest R stays exactly
    assert np.abs(w._state.omega_b).max() == 0.0


def test_batched_snapshots_equal_module_by_module_reads() -> None:
    """The world server's batched reads (body_truth / strut_truth over the copies) fill the
    snapshots with exactly the values the per-module accessors give, while wheels turn and
    magnets lift."""
    copies = 2
    w: Any = build_copies_world(scenario_copies("fig9", copies), copies, 0)
    lays = assign(list(w.node_ids), list(w.strut_ids), 2)
    srv = WorldServer(w, None, lays, 0.02, 0.05)
    conn = _connected(w)
    for k in range(6):
        s, side = conn[k % len(conn)]
        w.set_wheel_speeds(s, side, 0.3, -0.2)
        w.set_magnet_height(s, side, 0.6e-3 + 0.2e-3 * k)
        w.step(0.02)
        srv.batched = False
        generic = [b.copy() for b in srv.snapshots()]
        srv.batched = True
        for a, b in zip(generic, srv.snapshots(), strict=True):
            assert np.array_equal(a, b)
    n0, s0 = w.node_ids[-1], w.strut_ids[-1]
    om, sf = w.body_truth("node", [n0])
    assert np.array_equal(om[0], w.omega_n(n0)) and np.array_equal(sf[0], w.specific_force_n(n0))
    ang, h = w.strut_truth([s0])
    assert np.array_equal(ang[0, 1], w.wheel_angles(s0, Side(1)))
    assert h[0, 0] == w.magnet_height(s0, Side(0))


def test_mpu6050_block_draws_read_the_same_numbers() -> None:
    a = Mpu6050Model(np.random.default_rng(11))
    b = Mpu6050Model(np.random.default_rng(11), block=64)
    om, sf = np.array([0.02, -0.01, 0.4]), np.array([0.3, -0.1, 9.7])
    for k in range(300):  # past several blocks
        dt = 0.01 if k % 7 else 0.004
        for x, y in zip(a.read(om, sf, dt), b.read(om, sf, dt), strict=True):
            assert np.array_equal(x, y)
    assert np.array_equal(a.gyro_bias, b.gyro_bias)


def test_an_array_read_again_at_its_pose_and_gap_gets_its_last_sums_back(
    triangle: Swarm,
) -> None:
    """An array read again at the same pose and gap (it stands still while a neighbour swings;
    here: the same state read twice) gets its direct sums back (``repeats``): exactly the first
    read's values, within 20 nT of the uncached sums as every cached value."""
    w = triangle.world
    old = triangle.port.fields
    fast = FieldTables(w, l_max=old.l_max, cache_dir=old.model.cache_dir, memo=False)
    fast.prepare()  # fresh caches (the tables from disk): no pose has swung here yet
    slow = FieldTables(w, l_max=old.l_max, cache_dir=old.model.cache_dir, memo=False)
    slow.model = type(fast.model).__new__(type(fast.model))
    slow.model.__dict__.update(fast.model.__dict__)
    slow.model.gap_cache = False
    nodes = list(w.node_ids)
    rep0 = fast.model.caches["field"].repeats
    worst = 0.0
    for _ in range(3):
        w.step(0.02)
        a, again, b = fast.field_many(nodes), fast.field_many(nodes), slow.field_many(nodes)
        for n in nodes:
            assert np.array_equal(a[n], again[n])
            worst = max(worst, float(np.abs(a[n] - b[n]).max()))
    assert worst < 20e-9
    assert fast.model.caches["field"].repeats > rep0
