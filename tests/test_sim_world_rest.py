"""The world's at-rest step and the truth tokens (issue 16): a world whose lifters are on target
and whose wheels are still steps without the closure projection and reads the same truth as the
full step; readers that keep a token (the copies' batched reads, the field memo) reuse their
last values exactly while nothing a sensor reads changed, and never after a change."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from freesn_agent.ids import Side
from freesn_sim.scenario import load_scenario
from freesn_sim.swarm import Swarm, SwarmOptions
from freesn_sim.swarm.copies import build_copies_world, scenario_copies
from freesn_sim.swarm.fields import FieldTables

DT = 0.02


def _world(rest: bool) -> Any:
    w = load_scenario("fig9").build_world(seed=0)
    if not rest:
        w._at_rest = lambda t: False  # type: ignore[method-assign]  # the full step always
    for s in w.strut_ids:
        for side in Side:
            if w.connection(s, side) is not None:
                w.set_magnet_height(s, side, 0.6e-3)
    return w


def _truth(w: Any) -> np.ndarray:
    parts = [np.array([w.time])]
    for n in w.node_ids:
        parts += [w.node_position(n), w.r_w_n(n).ravel(), w.omega_n(n), w.specific_force_n(n)]
        parts.append(np.array([w.psi_h(n)]))
    for s in w.strut_ids:
        parts += [w.strut_position(s), w.r_w_s(s).ravel(), w.omega_s(s), w.specific_force_s(s)]
        for side in Side:
            parts += [w.wheel_angles(s, side), np.array([w.magnet_height(s, side)])]
    return np.concatenate(parts)


def _program(k: int) -> list[tuple[str, int, Side, float, float]]:
    """Commands before step ``k``: rest, a magnet swing, rest, a vehicle rolling, rest."""
    if k == 40:
        return [("magnet", 1, Side.LOWER, 0.95e-3, 0.0)]
    if k == 120:
        return [("wheels", 1, Side.LOWER, 0.4, 0.3)]
    if k == 135:
        return [("wheels", 1, Side.LOWER, 0.0, 0.0)]
    return []


def test_rest_step_reads_what_the_full_step_reads() -> None:
    """Rest, swing, rest, roll, rest: every pose, rate, specific force, yaw, wheel angle and
    height of the fast world within 1e-12 of the always-full one (the projection's fixed
    point to its 1e-13 m tolerance), the fast path taken in the rest phases only."""
    fast, full = _world(True), _world(False)
    worst, rest_in_motion = 0.0, 0
    for k in range(200):
        for op, s, side, a, b in _program(k):
            for w in (fast, full):
                if op == "magnet":
                    w.set_magnet_height(s, side, a)
                else:
                    w.set_wheel_speeds(s, side, a, b)
        r0 = fast.rest_steps
        rep_fast, rep_full = fast.step(DT), full.step(DT)
        moving = fast.magnet_height(1, Side.LOWER) != fast.magnet_height_command(1, Side.LOWER)
        if (moving or 120 <= k < 135) and fast.rest_steps > r0:
            rest_in_motion += 1
        assert rep_fast.events == rep_full.events
        worst = max(worst, float(np.abs(_truth(fast) - _truth(full)).max()))
    assert worst < 1e-12  # measured 8e-15
    assert rest_in_motion == 0
    assert fast.rest_steps > 100  # most of the 200 steps are at rest
    assert full.rest_steps == 0


def test_truth_token_changes_with_the_truth_only() -> None:
    w = _world(True)
    for _ in range(100):  # the lifters reach their rest height, then the world rests
        w.step(DT)
    tok = w.truth_token()
    w.step(DT)
    assert w.truth_token() == tok  # at rest: nothing a sensor reads changed
    w.set_magnet_height(1, Side.LOWER, 0.9e-3)
    assert w.truth_token() == tok  # a command is not a change of the truth until a step
    w.step(DT)
    moved = w.truth_token()
    assert moved != tok
    node = w.connection(1, Side.LOWER)
    w.detach(1, Side.LOWER)
    assert w.truth_token() != moved  # a connection changed
    w.attach(1, Side.LOWER, node, settle=False)
    assert w.truth_token() != moved


def test_copies_reuse_a_resting_copy_and_reread_a_moving_one() -> None:
    """The copies' batched reads keep a resting copy's values and re-read a moving one: equal
    to every copy's own reads at each step, while copy 1's magnet swings."""
    copies = 3
    w: Any = build_copies_world(scenario_copies("fig9", copies), copies, 0)
    nodes, struts = list(w.node_ids), list(w.strut_ids)
    for k in range(30):
        if k == 5:
            w.set_magnet_height(11, Side.LOWER, 0.3e-3)
        w.step(DT)
        om, sf = w.body_truth("node", nodes)
        ang, h = w.strut_truth(struts)
        for i, n in enumerate(nodes):
            assert np.array_equal(om[i], w.omega_n(n))
            assert np.array_equal(sf[i], w.specific_force_n(n))
        for i, s in enumerate(struts):
            assert np.array_equal(ang[i, 0], w.wheel_angles(s, Side.LOWER))
            assert h[i, 1] == w.magnet_height(s, Side.UPPER)
    assert w.worlds[0].rest_steps > 20 and w.worlds[1].rest_steps < 20


@pytest.fixture(scope="module")
def triangle() -> Swarm:
    sw = Swarm(SwarmOptions(scenario="triangle"), localizer_factory=lambda s, n: None)
    sw.port.prepare()
    return sw


def test_field_memo_by_token_equals_fresh_evaluations(triangle: Swarm) -> None:
    """The field memo decided by the truth token returns exactly what a fresh evaluation
    gives, at rest (token hits) and after a magnet moved (re-evaluated, not a stale value)."""
    w = triangle.world
    memo = triangle.port.fields
    fresh = FieldTables(w, l_max=memo.l_max, cache_dir=memo.model.cache_dir, memo=False)
    fresh.model = memo.model  # the same tables
    nodes = list(w.node_ids)
    s, side = next((s, d) for s in w.strut_ids for d in Side if w.connection(s, d) is not None)
    h0 = w.magnet_height(s, side)
    hits0 = memo.token_hits
    try:
        for k in range(12):
            if k == 4:
                w.set_magnet_height(s, side, h0 + 0.3e-3)
            w.step(DT)
            a, b = memo.field_many(nodes), fresh.field_many(nodes)
            for n in nodes:
                assert np.array_equal(a[n], b[n]), (k, n)
    finally:
        w.set_magnet_height(s, side, h0)
    assert memo.token_hits > hits0
