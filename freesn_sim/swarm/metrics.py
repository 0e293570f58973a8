"""The figures of a fake-swarm run: identification against the world's truth, fused-pose errors,
datagram counts, and the results dict ``freesn swarm --json`` prints."""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent.ids import Side

F64 = NDArray[np.float64]
Topology = dict[tuple[int, Side], int | None]


def truth(world: Any) -> Topology:
    """Every strut side -> the node it is connected to in ``world`` (None: free)."""
    return {(s, side): world.connection(s, side) for s in world.strut_ids for side in Side}


def identified_map(world: Any, core: Any) -> Topology:
    """Every strut side of ``world`` -> the node the coordinator ``core`` identified (None)."""
    out: Topology = {}
    for s in world.strut_ids:
        for side in Side:
            e = core.edges.get((s, side))
            out[(s, side)] = None if e is None else e.node
    return out


def module_pose_errors(world: Any, est: Any) -> dict[str, tuple[float, float]]:
    """Per module (``"n<id>"`` node, ``"s<id>"`` strut) the position (m) and orientation (rad)
    error of the fused poses ``est`` against the truth of ``world`` now, after aligning the
    root frames (truth expressed in H_r: position of the root node, yaw of H_r).

    One batched evaluation per root (the quaternion kernels take ``(k, 4)`` arrays), the same
    numbers as module by module."""
    from freesn_agent import quat

    out: dict[str, tuple[float, float]] = {}
    if est is None or not est.node_position:
        return out
    w = world
    nodes, struts = set(w.node_ids), set(w.strut_ids)
    for root in est.roots:
        names: list[str] = []
        p_est, q_est, p_true, q_true = [], [], [], []
        kinds = (
            ("n", est.node_position, est.node_orientation, est.node_root, nodes,
             w.node_position, w.q_w_n),
            ("s", est.strut_position, est.strut_orientation, est.strut_root, struts,
             w.strut_position, w.q_w_s),
        )  # fmt: skip
        for tag, pos, ori, roots, present, true_p, true_q in kinds:
            for m, p in pos.items():
                if roots.get(m) == root and m in present:
                    names.append(f"{tag}{m}")
                    p_est.append(p)
                    q_est.append(ori[m])
                    p_true.append(true_p(m))
                    q_true.append(true_q(m))
        if not names:
            continue
        # truth expressed in H_r of the root node
        q_h_w = quat.conj(w.q_w_h(root))
        p0 = w.node_position(root)
        dp = np.asarray(p_est, dtype=np.float64) - quat.rotate(q_h_w, np.asarray(p_true) - p0)
        da = quat.geodesic_angle(quat.mul(q_h_w, np.asarray(q_true)), np.asarray(q_est))
        err = np.sqrt(np.einsum("ki,ki->k", dp, dp))
        for name, e, a in zip(names, err.tolist(), da.tolist(), strict=True):
            out[name] = (e, a)
    return out


def pose_errors(world: Any, est: Any) -> tuple[float | None, float | None, int]:
    """RMS position (mm) and orientation (deg) error of the fused poses ``est`` against the
    truth (:func:`module_pose_errors`), and the number of poses compared."""
    errs = module_pose_errors(world, est)
    if not errs:
        return None, None, 0
    e = np.array(list(errs.values()))  # (modules, 2): m, rad
    prms = float(np.sqrt(np.mean(np.square(e[:, 0])))) * 1e3
    arms = float(np.degrees(np.sqrt(np.mean(np.square(e[:, 1])))))
    return prms, arms, len(errs)


def datagram_counts(stats: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """Totals over every service's ``stats()`` (agents and coordinator): datagrams sent,
    received and delivered, drops by reason, fault-injector counts, unroutable sends."""
    sent = received = delivered = 0
    dropped: dict[str, int] = {}
    faults: dict[str, int] = {}
    unroutable = 0
    for st in stats:
        sent += st.get("sent", 0)
        received += st.get("received", 0)
        delivered += st.get("delivered", 0)
        unroutable += st.get("unroutable", 0)
        for k, v in st.get("dropped", {}).items():
            dropped[k] = dropped.get(k, 0) + v
        for k, v in st.get("faults", {}).items():
            faults[k] = faults.get(k, 0) + v
    by_reason = {k: v for k, v in dropped.items() if v}
    if faults:
        by_reason["injected_loss"] = faults.get("dropped", 0)
    return {
        "sent": sent,
        "received": received,
        "delivered": delivered,
        "dropped": by_reason,
        "injected": faults,
        "unroutable": unroutable,
    }


def _key(s: int, side: Side) -> str:
    return f"{s}:{side.name.lower()}"


def results(
    opts: Any,
    world: Any,
    coordinator: Any,
    stats: Iterable[Mapping[str, Any]],
    *,
    t_start: float,
    sim_time: float,
    world_steps: int,
) -> dict[str, Any]:
    """The results of a run of ``opts`` (a :class:`~freesn_sim.swarm.SwarmOptions`) that started
    at simulated time ``t_start`` and lasted ``sim_time`` s; ``stats``: every service's."""
    core = coordinator.core
    want, got = truth(world), identified_map(world, core)
    wrong = sorted(
        _key(s, side) for (s, side), n in got.items() if n is not None and n != want[(s, side)]
    )
    missing = sorted(
        _key(s, side) for (s, side), n in want.items() if n is not None and got[(s, side)] is None
    )
    prms, arms, n_poses = pose_errors(world, core.estimate)
    first = dict(core.identified_at)
    t_id = None
    if got == want and first:
        t_id = max(first.values()) - t_start
    return {
        "scenario": opts.scenario,
        "identified": got == want,
        "wrong_ids": wrong,
        "missing": missing,
        "position_rms_mm": None if prms is None else round(prms, 3),
        "orientation_rms_deg": None if arms is None else round(arms, 3),
        "poses_compared": n_poses,
        "sim_time_s": round(sim_time, 3),
        "identification_time_s": None if t_id is None else round(t_id, 3),
        "loss": opts.loss,
        "seed": opts.seed,
        "bit_rate": opts.bit_rate,
        "identification_broadcasts": core.identifier.broadcasts,
        "fusion_runs": core.fusion_runs,
        "fusion_errors": core.fusion_errors,
        "last_fusion_error": core.last_fusion_error,
        "datagrams": datagram_counts(stats),
        "truth": {_key(s, side): n for (s, side), n in want.items()},
        "topology": {_key(s, side): n for (s, side), n in got.items()},
        "modules": len(world.node_ids) + len(world.strut_ids),
        "world_steps": world_steps,
    }


def dumps(res: dict[str, Any]) -> str:
    """``res`` as indented JSON (non-JSON values as their ``str``)."""
    return json.dumps(res, indent=2, default=str)
