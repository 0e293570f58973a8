"""The Fig. 18 rolling demonstration on the physics world, driven by freesn_lab.demos (truth as the
state, the agent's shortest-arc controller, no agents)."""

from __future__ import annotations

import math
from importlib import resources

import numpy as np
import pytest

from freesn_coordinator.library import load_behaviour
from freesn_lab import demos, rolling

EDGE = 0.197


def _shipped_rolling() -> str:
    src = resources.files("freesn_coordinator").joinpath("behaviours", "fig18-rolling.toml")
    return src.read_text(encoding="utf-8")


def test_rolling_geometry_advances_three_face_widths() -> None:
    # four rolls over hinges at 0°, +60°, 0°, −60°: (1 + ½ + 1 + ½) · a/√3 = √3 a forward
    fwd, side = rolling.expected_advance(4)
    assert fwd == pytest.approx(math.sqrt(3.0) * EDGE, abs=1e-9)
    assert abs(side) < 1e-9
    normals = [r.normal for r in rolling.plan(rolling.NODES, 4)]
    angles = [round(math.degrees(math.atan2(n[1], n[0]))) for n in normals]
    assert angles == [0, 60, 0, -60]
    # each roll lands the apex one face further on, a mirror image of the rear node
    for r in rolling.plan(rolling.NODES, 4):
        assert r.p_new[2] == pytest.approx(0.06, abs=1e-12)


def test_every_roll_keeps_its_centre_of_mass_on_the_safe_side_of_the_hinge() -> None:
    # the shipped plan: the front comes down with the CoM behind the hinge, the rear lifts off
    # with it in front (over the new base), by >= rolling.MIN_MARGIN (8 mm) in every roll
    checks = rolling.balances()
    assert [(b.roll, b.phase) for b in checks] == [
        (k, ph) for k in (1, 2, 3, 4) for ph in ("lower", "raise")
    ]
    for b in checks:
        assert b.margin >= rolling.MIN_MARGIN, b
        assert b.ratio > 1.2, b
    # the apex strut keeps the apex: every roll has it on the front node, as roll 1
    assert [(r.opened, r.top) for r in rolling.plan(rolling.NODES, 4)] == [
        ("s4", "top"), ("s1", "s4"), ("s2", "s1"), ("s3", "s2")
    ]  # fmt: skip


def test_balance_of_a_landed_roll_is_its_free_arms_alone() -> None:
    # landed (p' down, r still down) the structure is symmetric about the hinge: the CoM
    # offset is the two free struts' moments over the total mass (Table I: 4 x 310 g + 7 x 430 g)
    pos = {k: v.copy() for k, v in rolling.NODES.items()}
    roll = rolling.plan(pos, 1)[0]
    conn = rolling.initial_conn()
    conn["s4"][1] = None
    pos["d"] = roll.p_new
    nf = roll.normal
    free = {"top": ("d", nf), "s4": ("a", nf)}  # both horizontal, forward
    off, fwd, back = rolling.balance(pos, free, pos["b"], nf, conn)
    l = EDGE / 2.0
    r_in = EDGE * math.sqrt(3.0) / 2.0  # hinge to the rear node / to p'
    expect = 0.430 * ((r_in + l) - (r_in - l)) / (4 * 0.310 + 7 * 0.430)
    assert off == pytest.approx(expect, abs=1e-6)
    assert fwd > back > 0.0


def test_shipped_rolling_behaviour_is_the_generated_one_and_matches_fig18() -> None:
    assert _shipped_rolling() == rolling.behaviour_toml()
    beh = load_behaviour(
        resources.files("freesn_coordinator").joinpath("behaviours", "fig18-rolling.toml"),
        "fig18-rolling.toml",
    )
    pytest.importorskip("mujoco")
    from freesn_sim.scenario import load_scenario

    world = load_scenario("fig18").build_world(0)
    m = demos._mapping(beh, world, demos.DEMOS["fig18"].nodes)
    assert dict(m.nodes) == {"a": 1, "b": 2, "c": 3, "d": 4}
    assert {k: v[0] for k, v in m.struts.items()} == {
        "s1": 1, "s2": 2, "s3": 3, "s4": 4, "s5": 5, "s6": 6, "top": 7
    }  # fmt: skip
    assert not any(flipped for _, flipped in m.struts.values())


@pytest.mark.slow
def test_fig18_opens_and_lowers_the_front_arm_onto_the_table() -> None:
    """Roll 1, open + lower: strut 4 lets go of the apex when asked (and nothing else does), the
    front triangle turns about the hinge until the apex node rests where the mirror image of the
    rear node is; the joints stay within 0.5 mm."""
    pytest.importorskip("mujoco")
    rep = demos.run_demo("fig18", seed=0, max_steps=2 + rolling.WAYPOINTS)
    assert rep.outcome == "done", rep.reason
    assert rep.steps[0].events == ["detach 4 upper 4"]
    assert rep.unintended == []
    assert all(s.matches for s in rep.steps)
    assert rep.max_violation < 0.5e-3
    # the centre of mass moved forward as the front came down, and stayed behind the hinge
    assert 0.02 < rep.com_forward < 0.06
    assert rep.com_end[0] < 0.0


@pytest.mark.slow
def test_fig18_rolls_four_times() -> None:
    """Four rolls: every step done, the configuration after every step as the behaviour makes it
    (each roll detaches one strut and captures the node one face on), nothing lets go unasked,
    joints within 0.5 mm, ≥ 10× real time, the centre of mass √3·a forward (three face
    advances of a/√3 each in the hinge normals' direction: 1 + ½ + 1 + ½) and the base nodes
    where the geometry puts them after each roll."""
    pytest.importorskip("mujoco")
    rep = demos.run_demo("fig18", seed=0)
    assert rep.outcome == "done", rep.reason
    assert all(s.ok and s.matches for s in rep.steps)
    closes = [s for s in rep.steps if any(e.startswith("attach") for e in s.events)]
    # each roll's apex strut captures the risen rear node (7 on a, 4 on b, 1 on c, 2 on a)
    assert [s.events for s in closes] == [
        ["attach 7 upper 1"], ["attach 4 upper 2"], ["attach 1 lower 3"], ["attach 2 lower 1"]
    ]  # fmt: skip
    assert rep.unintended == []
    assert rep.max_violation < 0.5e-3
    assert rep.sim_s / rep.cpu_s >= 10.0
    fwd, _ = rolling.expected_advance(4)
    # three face advances (a/√3 each) = √3·a = 0.341 m (1.73 edge lengths: a roll advances a
    # face, not an edge); the base centroid's figure, the CoM within the apex strut's lean
    assert fwd == pytest.approx(3 * EDGE / math.sqrt(3.0), abs=1e-9)
    assert rep.com_forward == pytest.approx(fwd, abs=0.01)
    assert abs(rep.com_end[1] - rep.com_start[1]) < 0.02
    # node centres after each roll against the plan (node name -> id as mapped: a..d = 1..4)
    pos = {k: v.copy() for k, v in rolling.NODES.items()}
    ids = demos.DEMOS["fig18"].nodes
    for roll, step in zip(rolling.plan(rolling.NODES, 4), closes, strict=True):
        pos[roll.apex], pos[roll.rear] = roll.p_new, roll.r_new
        for name, p in pos.items():
            got = np.asarray(step.nodes[ids[name]])
            # the settle shifts the start by < 1 mm; each roll's landing within 6 mm
            assert np.linalg.norm(got - p) < 0.012, (name, got, p)


def test_shipped_fig17_files_are_the_generated_ones() -> None:
    from freesn_lab import reconfiguring

    src = resources.files("freesn_coordinator").joinpath("behaviours", "fig17-reconfigure.toml")
    assert src.read_text(encoding="utf-8") == reconfiguring.behaviour_toml()
    scen = resources.files("freesn_sim").joinpath("scenarios", "fig17.toml")
    assert scen.read_text(encoding="utf-8") == reconfiguring.scenario_toml()
    beh = load_behaviour(src, "fig17-reconfigure.toml")
    kinds = [t.kind for t in beh.tasks]
    assert kinds.count("connect") == 2 and kinds.count("disconnect") == 1


@pytest.mark.slow
def test_fig17_reconfigures_stands_up_and_drives_forward() -> None:
    """Two connections (strut 2 onto node 3, strut 4 onto node 4) and one disconnection (the
    mast, strut 7, off node 4) into the three-legged vehicle, node 1 stood up over 2-3-4, then
    0.3 m forward on its feet: nothing else lets go, joints within 0.5 mm."""
    pytest.importorskip("mujoco")
    from freesn_lab import reconfiguring

    rep = demos.run_demo("fig17", seed=0)
    assert rep.outcome == "done", rep.reason
    assert all(s.ok and s.matches for s in rep.steps)
    events = [e for s in rep.steps for e in s.events]
    assert events == ["attach 2 upper 3", "attach 4 upper 4", "detach 7 lower 4"]
    assert rep.steps[-1].edges == reconfiguring.expected_edges_final()
    assert rep.unintended == []
    assert rep.max_violation < 0.5e-3
    # stood up: node 1 over the centroid of 2-3-4 at the tetrahedron's height (±5 mm)
    stand = next(s for s in rep.steps if "attach 4 upper 4" in s.events)
    base = np.mean([stand.nodes[n] for n in (2, 3, 4)], axis=0)
    apex = np.asarray(stand.nodes[1])
    assert np.linalg.norm(apex[:2] - base[:2]) < 0.005
    assert apex[2] - base[2] == pytest.approx(EDGE * math.sqrt(2.0 / 3.0), abs=0.005)
    # drove: the vehicle's nodes 0.3 m along +x (≥ 0.2 m asked), straight, still on the table
    before = next(s for s in rep.steps if "detach 7 lower 4" in s.events)
    travel = np.mean([np.subtract(rep.steps[-1].nodes[n], before.nodes[n]) for n in
                      (1, 2, 3, 4)], axis=0)  # fmt: skip
    assert travel[0] >= 0.2
    assert travel[0] == pytest.approx(reconfiguring.DRIVE_M, abs=0.01)
    assert abs(travel[1]) < 0.01 and abs(travel[2]) < 0.002
