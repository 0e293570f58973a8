"""Library-based behaviours (Sec. V-B): parsing, topology matching with strut directions, steps."""

from __future__ import annotations

from typing import Any

import pytest

from freesn_agent.errors import ConfigError
from freesn_agent.ids import Side
from freesn_coordinator.library import Sequencer, candidates, load_library, match, parse_behaviour
from freesn_coordinator.topology import Topology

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
