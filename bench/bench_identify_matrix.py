"""Identification that never gives a wrong id (issue 12 targets), as a benchmark: every shipped
scenario × seeds × loss rates through the fake swarm (``freesn swarm --json``), with the motions
each scenario ships (``reconfigure``: detach, drive, re-attach, remove and put back by hand).

Per run: identified at the end, wrong ids, phantom edges (the coordinator's edges the truth does
not have), refused claims, identification time, and for every configuration change the simulated
seconds until the coordinator had it right and until the fused poses were back within twice
their static error.  Environment: ``FREESN_BENCH_SCENARIOS`` (comma list, default all shipped),
``FREESN_BENCH_SEEDS`` (default ``0,1,2,3,4``), ``FREESN_BENCH_LOSSES`` (default ``0,0.2,0.3``).
The summary counts runs that miss a target; each row keeps its numbers.
"""

from __future__ import annotations

import os
from typing import Any


def _floats(var: str, default: str) -> list[float]:
    return [float(x) for x in os.environ.get(var, default).split(",") if x]


def _inf(x: float | None) -> float:
    return float("inf") if x is None else x


def run() -> dict[str, Any]:
    from freesn_sim.scenario import list_scenarios
    from freesn_sim.swarm import SwarmOptions, run_swarm

    chosen = os.environ.get("FREESN_BENCH_SCENARIOS", ",".join(list_scenarios()))
    names = [s for s in chosen.split(",") if s]
    seeds = [int(s) for s in _floats("FREESN_BENCH_SEEDS", "0,1,2,3,4")]
    losses = _floats("FREESN_BENCH_LOSSES", "0,0.2,0.3")
    rows = []
    for name in names:
        for seed in seeds:
            for loss in losses:
                res = run_swarm(SwarmOptions(scenario=name, seed=seed, loss=loss, duration=90.0))
                changes = res.get("changes", [])
                rows.append(
                    {
                        "scenario": name,
                        "seed": seed,
                        "loss": loss,
                        "identified": res["identified"],
                        "wrong_ids": res["wrong_ids"],
                        "phantom": res["phantom"],
                        "refused_ids": res.get("refused_ids", 0),
                        "identification_time_s": res["identification_time_s"],
                        "changes": len(changes),
                        "worst_change_identified_s": max(
                            (_inf(c["identified_after_s"]) for c in changes),
                            default=None,
                        ),
                        "worst_poses_recovered_s": max(
                            (_inf(c["poses_recovered_after_s"]) for c in changes),
                            default=None,
                        ),
                        "position_rms_mm": res["position_rms_mm"],
                        "sim_time_s": res["sim_time_s"],
                        "run_cpu_s": res["run_cpu_s"],
                    }
                )
    bad = [
        r
        for r in rows
        if not r["identified"]
        or r["wrong_ids"]
        or r["phantom"]
        or (r["worst_change_identified_s"] or 0.0) > 10.0
    ]
    return {
        "runs": len(rows),
        "missed_targets": len(bad),
        "missed": [f"{r['scenario']} seed {r['seed']} loss {r['loss']}" for r in bad],
        "rows": rows,
    }
