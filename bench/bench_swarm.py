"""Fake-swarm scaling: how many simulated modules one process keeps in real time.

The swarm runs on the virtual-time loop (simulated time advances as fast as the CPU allows), so
``realtime_factor = simulated seconds / CPU seconds`` of the run (field tables excluded; CPU
rather than wall time because the machine is shared).  ≥ 1 means that many modules — every
agent with its localizer at 20 Hz and filters at 100 Hz, signed UDP on 127.0.0.1, the
coordinator and the world — keep up with real time on one core.  Disjoint copies of ``fig9``
(11 modules each) give 11, 33, 66, 99 modules.  Target: 100.

``workers``: the same swarms with the agents in ``FREESN_BENCH_WORKERS`` (default 2) worker
processes (``freesn swarm --workers``, :mod:`freesn_sim.swarm.workers`): real time, so each row
takes its simulated time in wall time.  Reported per row: identified / wrong / phantom, CPU-s per
module per simulated second over every process, ``realtime_factor`` (the fraction of the
nominal rates the run achieved in wall time: world snapshots served to every worker, the nodes'
20 Hz magnetometer reads; 1.0 = kept real time), ``cpu_capacity_factor`` (from CPU time:
``min(sim / max process CPU, cores · sim / total CPU)``, only for runs that kept real time) and
the processes' event-loop lag.  On a machine shared with other work the wall-clock figures show
the contention (``load_average_1min``).
``port``: the cost of the world port itself (pack, send and receive one snapshot over the pipe,
against one request/response per sensor read).
"""

from __future__ import annotations

import os
import socket
import time
from multiprocessing.connection import Connection
from typing import Any


def port_cost(copies: int = 10, workers: int = 2, n: int = 2000) -> dict[str, Any]:
    """CPU µs per world step to serve one worker's snapshot (fig9 × ``copies`` split over
    ``workers``), against a round trip per read at the agents' rates (both ends in this
    process, so neither includes the context switches a real round trip adds)."""
    import numpy as np

    from freesn_sim.swarm.workers import assign

    nodes, struts = list(range(4 * copies)), list(range(7 * copies))
    lay = assign(nodes, struts, workers)[0]
    a_sock, b_sock = socket.socketpair()
    a, b = Connection(a_sock.detach()), Connection(b_sock.detach())
    snap = np.random.default_rng(0).normal(size=lay.size)
    t0 = time.process_time()
    for _ in range(n):
        a.send_bytes(b"S" + snap.tobytes())
        np.frombuffer(b.recv_bytes()[1:], dtype=np.float64)
    per_snapshot = (time.process_time() - t0) / n
    req = np.zeros(5).tobytes()
    t0 = time.process_time()
    for _ in range(n):
        a.send_bytes(req)
        b.recv_bytes()
        b.send_bytes(snap[:132].tobytes())
        a.recv_bytes()
    per_round_trip = (time.process_time() - t0) / n
    a.close()
    b.close()
    # reads per second of this worker's modules: nodes 20 Hz magnetometer + 100 Hz IMU,
    # struts 100 Hz (IMU and encoders)
    reads = len(lay.node_ids) * 120 + len(lay.strut_ids) * 200
    return {
        "worker_modules": len(lay.node_ids) + len(lay.strut_ids),
        "snapshot_bytes": lay.size * 8,
        "snapshot_us": round(per_snapshot * 1e6, 2),
        "push_cpu_s_per_s": round(per_snapshot * 50, 5),  # 50 world steps a second
        "round_trip_us": round(per_round_trip * 1e6, 2),
        "pull_cpu_s_per_s": round(per_round_trip * reads, 4),
        "reads_per_s": reads,
    }


def run_workers() -> dict[str, Any]:
    """The swarm with its agents in worker processes (real time)."""
    from freesn_sim.swarm import SwarmOptions, run_swarm

    n = int(os.environ.get("FREESN_BENCH_WORKERS", "2"))
    copies_list = [
        int(c) for c in os.environ.get("FREESN_BENCH_WORKER_COPIES", "1,3,10").split(",")
    ]
    duration = float(os.environ.get("FREESN_BENCH_WORKER_DURATION", "45"))
    rows = []
    largest = 0
    for copies in copies_list:
        opts = SwarmOptions(
            scenario="fig9", copies=copies, duration=duration, l_max=48, seed=0, workers=n
        )
        res = run_swarm(opts)
        wk = res["workers"]
        row = {
            "modules": res["modules"],
            "sim_time_s": res["sim_time_s"],
            "identified": res["identified"],
            "identification_time_s": res["identification_time_s"],
            "missing": len(res["missing"]),
            "wrong": len(res["wrong_ids"]),
            "phantom": len(res["phantom"]),
            "total_cpu_s": res["total_cpu_s"],
            "parent_cpu_s": wk["parent_run_cpu_s"],
            "worker_cpu_s": [p["run_cpu_s"] for p in wk["processes"]],
            "cpu_s_per_module_per_sim_s": res["cpu_s_per_module_per_sim_s"],
            "realtime_factor": res["realtime_factor"],
            "cpu_capacity_factor": res["cpu_capacity_factor"],
            "snapshots_fraction": round(
                min(p["snapshots"] or 0 for p in wk["processes"]) / wk["world_steps_expected"], 3
            ),
            "agent_loop_lag_ms_p99": wk["agent_loop_lag_ms_p99"],
            "parent_loop_lag_ms_p99": wk["parent_loop_lag_ms_p99"],
            "mag_reads_fraction": wk["mag_reads_fraction"],
            "datagrams_sent": res["datagrams"]["sent"],
        }
        rows.append(row)
        kept = res["realtime_factor"] >= 0.95
        if res["identified"] and not row["wrong"] and not row["phantom"] and kept:
            largest = max(largest, res["modules"])
    return {
        "workers": n,
        "runs": rows,
        "largest_kept_realtime_modules": largest,
        "load_average_1min": round(os.getloadavg()[0], 2),
        "note": "real time on a shared machine: wall-clock figures include other users' load",
    }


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
    out_workers = run_workers() if os.environ.get("FREESN_BENCH_SKIP_WORKERS") != "1" else None
    return {
        "runs": rows,
        "port": port_cost(),
        "workers": out_workers,
        "largest_realtime_modules": largest,
        "target_modules": 100,
        "meets_target": largest >= 100,
        "note": "one process, one asyncio loop, virtual time; localizer = shipped ONNX model",
    }
