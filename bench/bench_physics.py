"""Physics world (MuJoCo): real-time factor of the 11-module scenarios on one core.

Each run steps ``freesn_sim.physics`` worlds at the fake swarm's 20 ms world step:
``realtime_factor`` = simulated seconds / this process's CPU seconds (the machine's two cores are
shared).  ``fig9`` standing still (what identification runs on), ``fig9`` with random wheel
commands within Table I's limits redrawn every 0.5 s on every vehicle (the structure squirms and
slips), and the free-standing ``tetrahedron``.  Also reported: the MuJoCo share of the CPU time,
the largest connector-joint violation, the tetrahedron's drift over the run.  Target:
``realtime_factor`` ≥ 10 for fig9.  Skipped (``{"skipped": reason}``) without ``mujoco``.

``fig18_swarm`` (issue 16's per-module cost, on the physics world): the fig18 rolling behaviour
through the real swarm — identification from scratch, then ``FREESN_BENCH_PHYSICS_SWARM_S``
(default 60; 0 skips it) simulated seconds of roll 1 — with the CPU-s per module per simulated
second and each part's share (physics world and MuJoCo, the magnetometer / IMU / encoder
simulation, the nodes' localizer, the struts' filters, the coordinator's tick and fusion, the
swarm's metrics, the rest).  Set ``OPENBLAS_NUM_THREADS=1`` (``make bench`` does).
"""

from __future__ import annotations

import importlib.util
import os
import time
from typing import Any

import numpy as np

DT = 0.02
SECONDS = float(os.environ.get("FREESN_BENCH_PHYSICS_SECONDS", "60"))
SWARM_BEHAVIOUR_S = float(os.environ.get("FREESN_BENCH_PHYSICS_SWARM_S", "60"))


def _run(name: str, seconds: float, drive: bool, seed: int = 1) -> dict[str, Any]:
    import mujoco

    from freesn_agent.ids import Side
    from freesn_sim.physics import build_physics_world

    w = build_physics_world(name, seed=0)
    rng = np.random.default_rng(seed)
    lim = w.spec.wheel_speed_max
    steps = round(seconds / DT)
    p0 = {n: w.node_position(n) for n in w.node_ids}
    mj_cpu = [0.0]
    step = mujoco.mj_step

    def timed(*a: Any, **k: Any) -> None:
        t = time.process_time()
        step(*a, **k)
        mj_cpu[0] += time.process_time() - t

    w._mj = _Shim(mujoco, timed)  # count MuJoCo's own CPU time
    c0, t0 = time.process_time(), time.perf_counter()
    for k in range(steps):
        if drive and k % 25 == 0:
            for s in w.strut_ids:
                for sd in Side:
                    w.set_wheel_speeds(s, sd, *rng.uniform(-lim, lim, 2))
        w.step(DT)
    cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    drift = max(float(np.linalg.norm(w.node_position(n) - p0[n])) for n in w.node_ids)
    return {
        "modules": len(w.node_ids) + len(w.strut_ids),
        "sim_s": round(steps * DT, 3),
        "cpu_s": round(cpu, 3),
        "wall_s": round(wall, 3),
        "realtime_factor": round(steps * DT / cpu, 2),
        "mujoco_cpu_share": round(mj_cpu[0] / cpu, 3),
        "mujoco_steps": w.substeps,
        "max_violation_mm": round(w.max_violation * 1e3, 4),
        "node_drift_mm": round(drift * 1e3, 4),
    }


class _Shim:
    """``mujoco`` with ``mj_step`` replaced (everything else passed through)."""

    def __init__(self, mod: Any, mj_step: Any) -> None:
        self._mod = mod
        self.mj_step = mj_step

    def __getattr__(self, name: str) -> Any:
        return getattr(self._mod, name)


#: the fake swarm's parts, timed inclusive of what they call: ``(name, module, class, method)``.
#: Disjoint except ``mujoco`` (inside ``physics_world``), ``node_field`` (inside
#: ``magnetometer_sim``) and ``coordinator_fusion`` (inside ``coordinator_tick``).
SWARM_PARTS = (
    ("physics_world", "freesn_sim.physics.world", "PhysicsWorld", "step"),
    ("magnetometer_sim", "freesn_sim.swarm.port", "SwarmWorldPort", "node_magnetometers"),
    ("node_field", "freesn_sim.swarm.fields", "FieldTables", "field_n"),
    ("imu_sim", "freesn_sim.swarm.port", "SwarmWorldPort", "node_imu"),
    ("imu_sim", "freesn_sim.swarm.port", "SwarmWorldPort", "strut_imu"),
    ("encoder_sim", "freesn_sim.swarm.port", "SwarmWorldPort", "strut_encoders"),
    ("node_localizer", "freesn_agent.node", "NodeCore", "on_magnetometers"),
    ("node_imu_filter", "freesn_agent.node", "NodeCore", "on_imu"),
    ("strut_core_sense", "freesn_agent.strut", "StrutCore", "on_imu"),
    ("strut_core_sense", "freesn_agent.strut", "StrutCore", "on_encoders"),
    ("coordinator_tick", "freesn_coordinator.core", "CoordinatorCore", "tick"),
    ("coordinator_fusion", "freesn_coordinator.core", "CoordinatorCore", "fuse"),
    ("coordinator_messages", "freesn_coordinator.core", "CoordinatorCore", "on_message"),
    ("swarm_metrics", "freesn_sim.swarm.motions", "ChangeLog", "poll"),
    ("swarm_metrics", "freesn_sim.swarm.behaviour", "BehaviourDriver", "poll"),
)
_NESTED = {"mujoco", "node_field", "coordinator_fusion"}


def _timed_method(cls: Any, method: str, acc: dict[str, float], name: str) -> Any:
    """Replace ``cls.method`` by a wrapper adding its process CPU time to ``acc[name]``;
    returns the original (to restore)."""
    orig = cls.__dict__[method]

    def wrapper(*a: Any, **k: Any) -> Any:
        t = time.process_time()
        try:
            return orig(*a, **k)
        finally:
            acc[name] = acc.get(name, 0.0) + time.process_time() - t

    setattr(cls, method, wrapper)
    return orig


def swarm_cost(behaviour_s: float, seed: int = 0) -> dict[str, Any]:
    """The fig18 rolling behaviour through the real swarm on the physics world (``freesn swarm
    --world physics --scenario fig18 --behaviour rolling --calibrate-imu``), stopped
    ``behaviour_s`` simulated seconds after ``Behave`` was sent: process CPU seconds per module
    per simulated second, and each part's share of the run's CPU time (:data:`SWARM_PARTS`;
    ``other`` is the rest: protocol, asyncio, the agents' and coordinator's loops)."""
    import importlib

    import mujoco

    from freesn_sim.swarm import SwarmOptions, run_on_loop
    from freesn_sim.swarm.launcher import Swarm

    acc: dict[str, float] = {}
    restore = []
    for name, mod, cls_name, method in SWARM_PARTS:
        cls = getattr(importlib.import_module(mod), cls_name)
        restore.append((cls, method, _timed_method(cls, method, acc, name)))

    def mj_step(*a: Any, **k: Any) -> None:
        t = time.process_time()
        mujoco.mj_step(*a, **k)
        acc["mujoco"] = acc.get("mujoco", 0.0) + time.process_time() - t

    class _SwarmMjTimed(Swarm):
        async def setup(self) -> None:
            self.world._mj = _Shim(mujoco, mj_step)
            await super().setup()

    opts = SwarmOptions(
        scenario="fig18",
        seed=seed,
        world="physics",
        behaviour="rolling",
        calibrate_imu=True,
        behaviour_budget=behaviour_s,
    )
    try:
        res = run_on_loop(_SwarmMjTimed(opts).run())
    finally:
        for cls, method, orig in restore:
            setattr(cls, method, orig)
    cpu, sim, n = float(res["run_cpu_s"]), float(res["sim_time_s"]), int(res["modules"])
    top = sum(v for k, v in acc.items() if k not in _NESTED)
    share = {k: round(v / cpu, 3) for k, v in sorted(acc.items(), key=lambda kv: -kv[1])}
    share["other"] = round(1.0 - top / cpu, 3)
    b = res.get("behaviour", {})
    return {
        "modules": n,
        "sim_s": sim,
        "run_cpu_s": cpu,
        "cpu_per_module_per_sim_s": round(cpu / (n * sim), 4),
        "cpu_share": share,
        "behaviour_phase": b.get("phase"),
        "behaviour_steps_done": sum(1 for s in b.get("steps", []) if s["duration_s"] is not None),
        "max_violation_mm": round(1e3 * float(res["world"]["max_violation_m"]), 4),
    }


def run() -> dict[str, Any]:
    if importlib.util.find_spec("mujoco") is None:
        return {"skipped": "mujoco not installed (the 'physics' extra)"}
    import mujoco

    out: dict[str, Any] = {"mujoco": mujoco.__version__, "world_dt_s": DT}
    out["fig9_standing"] = _run("fig9", SECONDS, drive=False)
    out["fig9_random_wheels"] = _run("fig9", SECONDS / 2, drive=True)
    out["tetrahedron_standing"] = _run("tetrahedron", SECONDS, drive=False)
    factor = out["fig9_standing"]["realtime_factor"]
    out["target_realtime_factor"] = 10.0
    out["meets_target"] = bool(factor >= 10.0)
    if SWARM_BEHAVIOUR_S > 0:
        out["fig18_swarm"] = swarm_cost(SWARM_BEHAVIOUR_S)
    return out
