"""The coordinator's fusion at load-generator scale: group plans reused across topology copies
(same results), struts whose estimates cannot fit left out up front, O(1) topology queries."""

from __future__ import annotations

import numpy as np
import pytest

from freesn_agent.ids import Side
from freesn_coordinator.fusion import FusionError, ModuleEstimates, build_plan, fuse, unfit_struts
from freesn_coordinator.topology import Topology
from freesn_lab.fusion.synthetic import exact_estimates, noisy_estimates
from freesn_lab.loadgen import LoadConfig, LoadTruth


def _truth() -> tuple[Topology, ModuleEstimates]:
    t = LoadTruth(LoadConfig(modules=120, seed=7))
    est = noisy_estimates(exact_estimates(t.truss), np.random.default_rng(7))
    return t.topology, ModuleEstimates(q_h_n=est.q_h_n, q_h_s=est.q_h_s, yaw_diff=est.yaw_diff)


def _rebuilt(topo: Topology, order: int) -> Topology:
    """The same 𝔾 built in another insertion order."""
    out = Topology()
    struts = topo.struts()[::order]
    for n in topo.nodes()[::order]:
        out.add_node(n)
    for sid in struts:
        for side in (Side.UPPER, Side.LOWER)[::order]:
            node = topo.attachment(sid, side)
            if node is not None:
                out.connect(sid, side, node)
    return out


def test_plans_are_shared_between_copies_and_results_identical() -> None:
    topo, est = _truth()
    a = fuse(topo, est)
    copy = _rebuilt(topo, -1)
    b = fuse(copy, est)
    pa, pb = build_plan(topo), build_plan(copy)
    assert all(x is y for x, y in zip(pa.groups, pb.groups, strict=True))  # one plan per group
    for n, p in a.node_position.items():
        assert np.array_equal(p, b.node_position[n])
        assert np.array_equal(a.node_orientation[n], b.node_orientation[n])


def test_without_and_unfit_struts() -> None:
    topo, est = _truth()
    s_missing, s_wrong, s_yaw = topo.struts()[:3]
    q_h_s = dict(est.q_h_s)
    del q_h_s[s_missing]
    other = next(n for n in topo.nodes() if n not in (topo.endpoints(s_wrong)))
    q_h_s[s_wrong] = (other, q_h_s[s_wrong][1])
    yaw = {k: v for k, v in est.yaw_diff.items() if k != s_yaw}
    bad = ModuleEstimates(q_h_n=est.q_h_n, q_h_s=q_h_s, yaw_diff=yaw)
    unfit = unfit_struts(topo, bad)
    assert sorted(unfit) == sorted([s_missing, s_wrong, s_yaw])
    assert "no strut orientation" in unfit[s_missing] and "not attached" in unfit[s_wrong]
    assert "yaw" in unfit[s_yaw]
    with pytest.raises(FusionError):
        fuse(topo, bad)
    rest = topo.without(unfit)
    assert rest.version == 0 and topo.has_strut(s_wrong) and not rest.has_strut(s_wrong)
    assert rest.nodes() == topo.nodes() and len(rest.struts()) == len(topo.struts()) - 3
    assert unfit_struts(rest, bad) == {}
    res = fuse(rest, bad)
    assert set(res.node_position) == set(topo.nodes())  # the lattice stays connected
    assert topo.has_node(topo.nodes()[0]) and not topo.has_node(10_000)
