"""World kinematics: steps per second for every shipped scenario (random wheel commands).

Each scenario runs 300 steps of 20 ms with random wheel commands within Table I's limits,
redrawn every 25 steps; reported with the worst closure residual and the mean RMS slip speed.
``steps_per_cpu_s`` divides by this process's CPU time (the machine's two cores are shared).
``tetrahedron-free`` is the tetrahedron held at node 1 only (the whole structure turns).
"""

from __future__ import annotations

import time

import numpy as np

from freesn_agent.ids import Side
from freesn_sim.scenario import list_scenarios, load_scenario
from freesn_sim.world import World

STEPS = 300
DT = 0.02


def _run(w: World, seed: int) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    lim = w.spec.wheel_speed_max
    worst, slip = 0.0, 0.0
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(STEPS):
        if k % 25 == 0:
            for s in w.strut_ids:
                for sd in Side:
                    w.set_wheel_speeds(s, sd, *rng.uniform(-lim, lim, 2))
        r = w.step(DT)
        worst = max(worst, r.closure_residual)
        slip += r.slip_speed_rms / STEPS
    el, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {
        "steps_per_s": round(STEPS / el, 1),
        "steps_per_cpu_s": round(STEPS / cpu, 1),
        "max_closure_residual_m": float(f"{worst:.3e}"),
        "mean_slip_speed_m_s": round(slip, 5),
    }


def run() -> dict[str, object]:
    out: dict[str, object] = {}
    for name in list_scenarios():
        out[name] = _run(load_scenario(name).build_world(seed=0), seed=1)
    w = load_scenario("tetrahedron").build_world(seed=0)
    for n in (2, 3):
        w.set_fixed("node", n, False)
    out["tetrahedron-free"] = _run(w, seed=1)
    return out
