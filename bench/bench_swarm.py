"""Fake-swarm scaling: how many simulated modules one process keeps in real time.

The swarm runs on the virtual-time loop (simulated time advances as fast as the CPU allows), so
``realtime_factor = simulated seconds / CPU seconds`` of the run (field tables excluded; CPU
rather than wall time because the machine is shared).  ≥ 1 means that many modules — every
agent with its localizer at 20 Hz and filters at 100 Hz, signed UDP on 127.0.0.1, the
coordinator and the world — keep up with real time on one core.  Disjoint copies of ``fig9``
(11 modules each) give 11, 33, 66, 99 modules.  Target: 100.
"""

from __future__ import annotations

import os
import time
from typing import Any


def run() -> dict[str, Any]:
    from freesn_sim.swarm import SwarmOptions, run_swarm

    copies_list = [int(c) for c in os.environ.get("FREESN_BENCH_COPIES", "1,3,6,9").split(",")]
    duration = float(os.environ.get("FREESN_BENCH_DURATION", "12"))
    rows = []
    largest = 0
    for copies in copies_list:
        opts = SwarmOptions(
            scenario="fig9",
            copies=copies,
            duration=duration,
            stop_when_done=False,
            l_max=48,
            seed=0,
        )
        t0 = time.perf_counter()
        res = run_swarm(opts)
        wall = time.perf_counter() - t0
        run_wall = wall - res["field_table_wall_s"]
        cpu = res["run_cpu_s"]
        factor = res["sim_time_s"] / cpu if cpu > 0 else float("inf")
        rows.append(
            {
                "modules": res["modules"],
                "sim_time_s": res["sim_time_s"],
                "run_wall_s": round(run_wall, 3),
                "run_cpu_s": cpu,
                "field_table_wall_s": res["field_table_wall_s"],
                "realtime_factor": round(factor, 3),
                "identified": res["identified"],
                "identification_time_s": res["identification_time_s"],
                "datagrams_sent": res["datagrams"]["sent"],
            }
        )
        if factor >= 1.0:
            largest = max(largest, res["modules"])
    return {
        "runs": rows,
        "largest_realtime_modules": largest,
        "target_modules": 100,
        "meets_target": largest >= 100,
        "note": "one process, one asyncio loop, virtual time; localizer = shipped ONNX model",
    }
