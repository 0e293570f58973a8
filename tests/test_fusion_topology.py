"""Topology 𝔾 (Sec. IV-C, Fig. 9b): incremental events, virtual nodes, groups, refusals."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest

from freesn_agent.ids import Side
from freesn_coordinator.fusion import build_plan
from freesn_coordinator.topology import Topology, TopologyError, VirtualNode, is_virtual


def fig9() -> Topology:
    """Fig. 9a-like: 4 nodes, 7 struts, strut 6 with a free upper side (virtual node V6)."""
    t = Topology()
    for sid, lo, up in [(0, 1, 2), (1, 2, 3), (2, 3, 1), (3, 1, 4), (4, 4, 2), (5, 3, 4)]:
        t.connect(sid, Side.LOWER, lo)
        t.connect(sid, Side.UPPER, up)
    t.connect(6, Side.LOWER, 4)
    return t


def test_edges_follow_strut_z_and_virtual_node_has_strut_id() -> None:
    t = fig9()
    g = t.graph
    assert g.has_edge(1, 2, key=0) and not g.has_edge(2, 1, key=0)
    assert g.has_edge(4, VirtualNode(6), key=6)
    assert g.nodes[VirtualNode(6)]["virtual"] is True
    assert is_virtual(VirtualNode(6)) and not is_virtual(6)
    assert VirtualNode(6) != 6
    assert t.endpoints(6) == (4, VirtualNode(6))
    assert t.reference_node(6) == 4
    assert t.nodes() == [1, 2, 3, 4]
    assert t.struts() == list(range(7))
    assert g.number_of_edges() == 7


def test_connect_other_side_replaces_virtual_node() -> None:
    t = Topology()
    t.connect(9, Side.UPPER, 5)
    assert t.endpoints(9) == (VirtualNode(9), 5)
    assert t.reference_node(9) == 5  # the only node
    t.connect(9, Side.LOWER, 2)
    assert t.endpoints(9) == (2, 5)
    assert VirtualNode(9) not in t.graph
    assert t.reference_node(9) == 2  # the lower side's node once attached
    t.disconnect(9, Side.UPPER)
    assert t.endpoints(9) == (2, VirtualNode(9))
    t.disconnect(9, Side.LOWER)
    assert not t.has_strut(9)
    assert t.graph.number_of_edges() == 0
    assert set(t.graph.nodes) == {2, 5}  # node modules stay


def test_impossible_events_are_refused() -> None:
    t = Topology()
    t.connect(1, Side.LOWER, 10)
    with pytest.raises(TopologyError, match="same node twice"):
        t.connect(1, Side.UPPER, 10)
    with pytest.raises(TopologyError, match="already attached to node 10"):
        t.connect(1, Side.LOWER, 11)
    with pytest.raises(TopologyError, match="not attached"):
        t.disconnect(1, Side.UPPER)
    with pytest.raises(TopologyError, match="node_id"):
        t.connect(2, Side.LOWER, "n3")  # type: ignore[arg-type]
    with pytest.raises(TopologyError, match="strut_id"):
        t.connect(2.5, Side.LOWER, 3)  # type: ignore[arg-type]
    with pytest.raises(TopologyError, match="unknown strut_id"):
        t.endpoints(77)
    assert isinstance(TopologyError("x"), ValueError)
    # the refused events changed nothing; a repeated event is a no-op
    v = t.version
    t.connect(1, Side.LOWER, 10)
    assert t.version == v
    assert t.endpoints(1) == (10, VirtualNode(1))


def test_parallel_struts_are_separate_edges_and_make_a_cycle() -> None:
    t = Topology()
    for sid in (3, 4):
        t.connect(sid, Side.LOWER, 1)
        t.connect(sid, Side.UPPER, 2)
    t.connect(5, Side.LOWER, 2)  # antiparallel third strut
    t.connect(5, Side.UPPER, 1)
    assert t.graph.number_of_edges(1, 2) == 2
    plan = build_plan(t)
    assert len(plan.cycles) == 2
    for c in plan.cycles:
        assert len(c.struts) == 2
        # a consistent loop: the two struts' z axes cancel with their dirs
        assert set(c.struts) in ({3, 4}, {3, 5}, {4, 5})
    by_chord = {c.chord: c for c in plan.cycles}
    tree_strut = ({3, 4, 5} - set(by_chord)).pop()
    for chord, c in by_chord.items():
        same_dir = t.endpoints(chord) == t.endpoints(tree_strut)
        assert c.dirs == ((1, -1) if same_dir else (1, 1))


def test_groups_kept_apart_with_default_roots() -> None:
    t = fig9()
    t.connect(20, Side.LOWER, 30)
    t.connect(20, Side.UPPER, 31)
    t.connect(21, Side.LOWER, 32)
    t.connect(21, Side.UPPER, 31)
    t.add_node(40)
    groups = t.groups()
    assert len(groups) == 3
    assert groups[0] == {1, 2, 3, 4, VirtualNode(6)}
    assert groups[1] == {30, 31, 32}
    assert groups[2] == {40}
    # most struts wins: node 4 has struts 3, 4, 5, 6; ties broken by the smaller id
    assert t.default_root(groups[0]) == 4
    assert t.default_root(groups[1]) == 31
    assert t.default_root(groups[2]) == 40
    plan = build_plan(t, roots=[2, 30])
    assert [g.root for g in plan.groups] == [2, 30, 40]
    # the groups' plans share nothing
    assert set(plan.groups[0].struts) == set(range(7))
    assert set(plan.groups[1].struts) == {20, 21}
    assert plan.groups[2].struts == ()


def test_remove_node_disconnects_its_struts() -> None:
    t = fig9()
    t.remove_node(4)
    assert 4 not in t.graph
    assert t.endpoints(3) == (1, VirtualNode(3))
    assert t.endpoints(4) == (VirtualNode(4), 2)
    assert not t.has_strut(6)
    with pytest.raises(TopologyError):
        t.remove_node(4)


def test_fundamental_cycles_close_on_random_events(rng: np.random.Generator) -> None:
    """Random connect/disconnect sequences keep 𝔾 consistent; cycles = E − V + components."""
    t = Topology()
    for _ in range(300):
        sid = int(rng.integers(12))
        side = Side(int(rng.integers(2)))
        node = int(rng.integers(6))
        if t.attachment(sid, side) is not None and rng.random() < 0.4:
            t.disconnect(sid, side)
            continue
        with contextlib.suppress(TopologyError):
            t.connect(sid, side, node)
    g = t.graph
    plan = build_plan(t)
    n_cycles = g.number_of_edges() - g.number_of_nodes() + len(t.groups())
    assert len(plan.cycles) == n_cycles
    for c in plan.cycles:
        # walking the cycle returns to its start vertex
        lo, up = t.endpoints(c.struts[0])
        at = up
        for sid, d in zip(c.struts[1:], c.dirs[1:], strict=True):
            a, b = t.endpoints(sid)
            assert at == (a if d == 1 else b)
            at = b if d == 1 else a
        assert at == lo
