"""The fused-pose errors a swarm run reports (``freesn_sim.swarm.metrics.module_pose_errors``,
batched per root) against the definition written out module by module: truth expressed in the
root node's H frame (its position, the yaw of H_r), position error |p̂ − p| (m) and the geodesic
angle (rad, Huynh's Φ₆ — the paper's ref. [60]) between the estimated and true orientations."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from freesn_agent import quat
from freesn_sim.scenario import load_scenario
from freesn_sim.swarm.metrics import module_pose_errors, pose_errors


def _reference(world, est) -> dict[str, tuple[float, float]]:  # type: ignore[no-untyped-def]
    out = {}
    for root in est.roots:
        q_h_w = quat.conj(world.q_w_h(root))
        p0 = world.node_position(root)
        rows = [
            ("n", n, p, est.node_orientation[n], world.node_position(n), world.q_w_n(n))
            for n, p in est.node_position.items()
            if est.node_root.get(n) == root and n in world.node_ids
        ] + [
            ("s", s, p, est.strut_orientation[s], world.strut_position(s), world.q_w_s(s))
            for s, p in est.strut_position.items()
            if est.strut_root.get(s) == root and s in world.strut_ids
        ]
        for kind, i, p, q, p_true, q_true in rows:
            dp = np.asarray(p) - quat.rotate(q_h_w, p_true - p0)
            da = quat.geodesic_angle(quat.mul(q_h_w, q_true), q)
            out[f"{kind}{i}"] = (float(np.linalg.norm(dp)), float(da))
    return out


def _estimate(world, rng: np.random.Generator, sigma: float) -> SimpleNamespace:  # type: ignore[no-untyped-def]
    """Truth in H_r of two roots, perturbed by ``sigma`` m / rad; one strut the world lacks."""
    est = SimpleNamespace(
        roots=[1, 3],
        node_position={},
        node_orientation={},
        node_root={},
        strut_position={},
        strut_orientation={},
        strut_root={},
    )
    for kind, ids in (("node", world.node_ids), ("strut", world.strut_ids)):
        for i in ids:
            root = 1 if i % 2 else 3
            q_h_w = quat.conj(world.q_w_h(root))
            p0 = world.node_position(root)
            pos = world.node_position(i) if kind == "node" else world.strut_position(i)
            q = world.q_w_n(i) if kind == "node" else world.q_w_s(i)
            getattr(est, f"{kind}_position")[i] = quat.rotate(q_h_w, pos - p0) + rng.normal(
                0.0, sigma, 3
            )
            getattr(est, f"{kind}_orientation")[i] = quat.mul(
                quat.mul(q_h_w, q), quat.from_rotvec(rng.normal(0.0, sigma, 3))
            )
            getattr(est, f"{kind}_root")[i] = root
    est.strut_position[99] = np.zeros(3)  # not in the world: not compared
    est.strut_orientation[99] = np.array([1.0, 0.0, 0.0, 0.0])
    est.strut_root[99] = 1
    return est


@pytest.mark.parametrize("scenario", ["fig18", "fig9"])
def test_batched_pose_errors_equal_the_module_by_module_definition(scenario: str) -> None:
    world = load_scenario(scenario).build_world(0)
    est = _estimate(world, np.random.default_rng(7), sigma=2e-3)
    got = module_pose_errors(world, est)
    want = _reference(world, est)
    assert list(got) == list(want)  # same modules, same order (nodes, then struts, per root)
    assert len(got) == len(world.node_ids) + len(world.strut_ids)
    for k, (p, a) in want.items():
        assert got[k][0] == pytest.approx(p, rel=1e-12, abs=1e-15)
        assert got[k][1] == pytest.approx(a, rel=1e-12, abs=1e-15)
    # a 2 mm / 2 mrad perturbation per axis: errors of that size (|N(0, σ² I₃)| ≈ 1.6 σ mean)
    pos = np.array([p for p, _ in got.values()])
    assert 1e-3 < float(np.mean(pos)) < 6e-3
    prms, arms, n = pose_errors(world, est)
    assert n == len(got)
    assert prms == pytest.approx(1e3 * float(np.sqrt(np.mean(pos**2))), rel=1e-12)
    assert arms is not None and 0.05 < arms < 0.4  # deg


def test_pose_errors_of_the_truth_are_zero_and_of_nothing_none() -> None:
    world = load_scenario("fig18").build_world(0)
    est = _estimate(world, np.random.default_rng(0), sigma=0.0)
    got = module_pose_errors(world, est)
    assert max(p for p, _ in got.values()) < 1e-12
    assert max(a for _, a in got.values()) < 1e-7
    assert module_pose_errors(world, None) == {}
    assert pose_errors(world, None) == (None, None, 0)
