"""Library-based behaviours (Sec. V-B): parsing, topology matching with strut directions, steps."""

from __future__ import annotations

from typing import Any

import pytest

from freesn_agent.errors import ConfigError
from freesn_agent.ids import Side
from freesn_coordinator.library import (
    Sequencer,
    candidates,
    load_library,
    match,
    parse_behaviour,
    toward,
)
from freesn_coordinator.topology import Topology
from tests.helpers import TETRA_APEX

L, U = Side.LOWER, Side.UPPER


def fig9_topology(reverse_strut_2: bool = False) -> Topology:
    """The fig9 scenario's connections (freesn_sim/scenarios/fig9.toml)."""
    t = Topology()
    edges = {1: (1, 2), 2: (3, 2), 3: (1, 3), 4: (1, 4), 5: (4, 2), 7: (3, 4)}
    if reverse_strut_2:
        edges[2] = (2, 3)
    for s, (lo, up) in edges.items():
        t.connect(s, L, lo)
        t.connect(s, U, up)
    t.connect(6, L, 2)
    return t


def test_shipped_library_loads() -> None:
    lib = load_library()
    names = [b.name for b in lib]
    assert names == sorted(names) and {"fig9-wave", "tetra-roll-step"} <= set(names)
    wave = next(b for b in lib if b.name == "fig9-wave")
    assert [len(s) for s in wave.steps()] == [1, 1, 2, 1]


def test_match_fig9_maps_every_module_and_direction() -> None:
    lib = load_library()
    t = fig9_topology()
    found = dict(candidates(lib, t.graph))
    # a tetrahedron is symmetric: both shipped behaviours fit (the user picks one, Sec. V-B)
    assert {"fig9-wave", "tetra-roll-step"} <= {b.name for b in found}
    roll = next(b for b in found if b.name == "tetra-roll-step")
    assert all(m.nodes["apex"] == 2 for m in found[roll])  # the free strut's node plays the apex
    maps = next(v for b, v in found.items() if b.name == "fig9-wave")
    assert len(maps) >= 1
    m = maps[0]
    assert m.nodes["b"] == 2  # the node carrying the free strut
    assert m.struts["arm"] == (6, False)
    assert sorted(s for s, _ in m.struts.values()) == [1, 2, 3, 4, 5, 6, 7]
    # every mapped strut connects the mapped nodes (in some direction)
    wave = lib[[b.name for b in lib].index("fig9-wave")]
    for s in wave.struts:
        sid, flipped = m.struts[s.name]
        lo, up = t.endpoints(sid)
        want = (s.lower, s.upper) if not flipped else (s.upper, s.lower)
        if want[0] is not None and want[1] is not None:
            assert (lo, up) == (m.nodes[want[0]], m.nodes[want[1]])


def test_reversed_strut_swaps_sides() -> None:
    lib = load_library()
    wave = next(b for b in lib if b.name == "fig9-wave")
    plain = {tuple(sorted(m.nodes.items())): m for m in match(wave, fig9_topology().graph)}
    rev = {tuple(sorted(m.nodes.items())): m for m in match(wave, fig9_topology(True).graph)}
    assert plain.keys() == rev.keys()
    for k, m in plain.items():
        r = rev[k]
        for name, (sid, flipped) in m.struts.items():
            assert r.struts[name][0] == sid
            assert r.struts[name][1] == (flipped != (sid == 2))
            if sid == 2:
                assert r.actual_side(name, L) is m.actual_side(name, U)


def test_no_match_on_other_topology() -> None:
    t = fig9_topology()
    t.disconnect(6, L)
    assert candidates(load_library(), t.graph) == []


def test_sequencer_steps_waits_and_completion() -> None:
    wave = next(b for b in load_library() if b.name == "fig9-wave")
    m = match(wave, fig9_topology().graph)[0]
    seq = Sequencer(wave, m)
    out = seq.poll(0.0)
    assert [(i.kind, i.strut_id, i.side) for i in out] == [("vehicle", 6, L)]
    assert seq.poll(1.0) == []  # waiting for the report
    seq.task_done(out[0].task_index)
    out = seq.poll(2.0)
    assert out[0].params["heading"] == 0.0 and out[0].params["frame"] == "H"
    seq.task_done(out[0].task_index)
    out = seq.poll(3.0)
    assert [i.kind for i in out] == ["magnet"] and out[0].params["height_m"] == 0.004
    seq.task_done(out[0].task_index)
    assert seq.poll(3.5) == []  # the 1 s wait of this step has not elapsed
    out = seq.poll(4.01)
    assert [i.kind for i in out] == ["magnet"] and out[0].params["height_m"] == 0.0
    seq.task_done(out[0].task_index)
    assert seq.poll(5.0) == [] and seq.state == "done"


def test_sequencer_times_out() -> None:
    wave = next(b for b in load_library() if b.name == "fig9-wave")
    seq = Sequencer(wave, match(wave, fig9_topology().graph)[0])
    seq.poll(0.0)
    seq.poll(59.0)
    assert seq.state == "running"
    seq.poll(61.0)
    assert seq.state == "failed" and "timed out" in seq.failure


HINGE = {"kind": "hinge", "strut": "s", "side": "lower", "target": [0, 0, 1]}
BASE = {
    "behaviour": {"name": "x"},
    "configuration": {"nodes": ["a", "b"], "struts": [{"name": "s", "lower": "a", "upper": "b"}]},
}


@pytest.mark.parametrize(
    ("patch", "message"),
    [
        ({"extra": 1}, "extra: unknown key"),
        ({"behaviour": {"name": "x", "descripton": ""}}, "did you mean description"),
        ({"task": [{"kind": "wait", "seconds": "1"}]}, "seconds: must be a finite number"),
        ({"task": [{"kind": "fly"}]}, "task\\[0\\].kind"),
        (
            {"task": [{"kind": "magnet", "strut": "s", "side": "lower", "height_m": 0.05}]},
            "height_m",
        ),
        (
            {"task": [{"kind": "vehicle", "strut": "q", "side": "lower", "target": [0, 0, 1]}]},
            "strut",
        ),
        ({"task": [{"kind": "vehicle", "strut": "s", "side": "up", "target": [0, 0, 1]}]}, "side"),
        ({"task": [{"kind": "wait", "seconds": 1, "colour": 2}]}, "unknown key"),
        (
            {"task": [HINGE]},
            "task\\[0\\].*axis",
        ),
        (
            {"task": [{**HINGE, "axis": [0, 0.01, 1]}]},
            "task\\[0\\].axis: is within 5 degrees",
        ),
    ],
)
def test_bad_behaviour_names_the_field(patch: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_behaviour({**BASE, **patch})


def test_bad_configuration() -> None:
    bad = {
        "behaviour": {"name": "x"},
        "configuration": {"nodes": ["a"], "struts": [{"name": "s", "lower": "a", "upper": "a"}]},
    }
    with pytest.raises(ConfigError, match="same node"):
        parse_behaviour(bad)


def test_unreadable_or_bad_behaviour_file(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from freesn_coordinator.library import load_behaviour

    with pytest.raises(ConfigError, match="cannot read"):
        load_behaviour(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[behaviour\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_behaviour(bad)


def test_hinge_task_parses_unit_vectors_and_waits_for_its_report() -> None:
    doc = {
        **BASE,
        "task": [
            {**HINGE, "side": "upper", "target": [2, 0, 0], "axis": [0, 0, -3]},
        ],
    }
    b = parse_behaviour(doc)
    (t,) = b.tasks
    assert t.kind == "hinge" and t.side is Side.UPPER
    assert t.params == {"target": (1.0, 0.0, 0.0), "axis": (0.0, 0.0, -1.0), "frame": "H"}
    t_ = Topology()
    t_.connect(1, L, 1)
    t_.connect(1, U, 2)
    (m,) = [m for m in match(b, t_.graph) if m.nodes["a"] == 1]
    seq = Sequencer(b, m)
    (it,) = seq.poll(0.0)
    assert (it.kind, it.strut_id, it.side) == ("hinge", 1, U)
    assert seq.pending == {0}  # done by a report, not by the clock
    seq.task_done(0)
    seq.poll(0.1)
    assert seq.state == "done"


def _rolling_tetra(front: list[str] | None) -> dict[str, Any]:
    """The tetrahedron + apex strut (as ``tetra-roll-step``), rolling over its front edge."""
    head: dict[str, Any] = {"name": "roll-front"}
    if front is not None:
        head["front"] = front
    return {
        "behaviour": head,
        "configuration": TETRA_APEX,
        "task": [{"kind": "wait", "seconds": 1.0}],
    }


def test_toward_puts_the_front_edge_ahead_of_the_travel() -> None:
    """fig9's connections (the free strut on node 2, the apex) on a base triangle 1-3-4 laid
    with node 4 at the rear (-x): travelling +x the edge 1-3 leads, b on the right (-y, node 1);
    travelling at 120 deg the edge 3-4 leads, b = node 3; node order alone gives neither."""
    import math

    b = parse_behaviour(_rolling_tetra(["b", "c"]), "roll.toml")
    maps = match(b, fig9_topology().graph)
    assert len(maps) == 6  # the base triangle's six symmetries (the apex is fixed)
    r, h = 0.197 / math.sqrt(3.0), 0.06
    pos = {
        4: (-r, 0.0, h),
        1: (r / 2, -0.0985, h),
        3: (r / 2, 0.0985, h),
        2: (0.0, 0.0, h + 0.197 * math.sqrt(2.0 / 3.0)),
    }
    best = toward(b, maps, pos, (1.0, 0.0, 0.0))
    assert dict(best[0].nodes) == {"a": 4, "b": 1, "c": 3, "apex": 2}
    assert dict(maps[0].nodes) != dict(best[0].nodes)  # not what node order picks
    # the mirror image (same front edge, b on the left) comes next, then the other edges
    assert dict(best[1].nodes) == {"a": 4, "b": 3, "c": 1, "apex": 2}
    assert {best[k].nodes["a"] for k in (2, 3, 4, 5)} == {1, 3}
    turned = (math.cos(math.radians(120.0)), math.sin(math.radians(120.0)), 0.3)  # z ignored
    assert dict(toward(b, maps, pos, turned)[0].nodes) == {"a": 1, "b": 3, "c": 4, "apex": 2}
    # no front named, or a node without a position: the order is kept
    plain = parse_behaviour(_rolling_tetra(None), "plain.toml")
    assert toward(plain, maps, pos, (1.0, 0.0, 0.0)) == maps
    assert toward(b, maps, {k: v for k, v in pos.items() if k != 1}, (1.0, 0.0, 0.0)) == maps


@pytest.mark.parametrize(
    ("front", "message"),
    [(["b", "x"], r"behaviour\.front\[1\].*'x' is not a node"), ("b", "must be a list"),
     (["b", "b"], "duplicates")],
)  # fmt: skip
def test_bad_front_is_refused(front: Any, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_behaviour(_rolling_tetra(front), "roll.toml")


def test_toward_maps_fig17_with_d_ahead() -> None:
    """The shipped fig17 behaviour fits its start configuration twice (a and d swap roles); its
    ``front = ["d"]`` picks node 4 (at +x) for the drive along +x it is written for, node 1
    for the other way."""
    from freesn_lab import reconfiguring as rc

    lib = {b.name: b for b in load_library()}
    b = lib["reconfigure"]
    assert b.front == ("d",)
    t = Topology()
    for sid, lo, up in rc.STRUTS.values():
        t.connect(sid, L, rc.NODE_IDS[lo])
        if up is not None:
            t.connect(sid, U, rc.NODE_IDS[up])
    maps = match(b, t.graph)
    assert len(maps) == 2
    pos = {rc.NODE_IDS[n]: p for n, p in rc.NODES.items()}
    assert dict(toward(b, maps, pos, (1.0, 0.0, 0.0))[0].nodes) == {"a": 1, "b": 2, "c": 3, "d": 4}
    assert toward(b, maps, pos, (-1.0, 0.0, 0.0))[0].nodes["d"] == 1
