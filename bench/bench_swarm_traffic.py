"""Datagrams of the simulated swarm by message type and direction (issue 16).

Runs ``freesn swarm --scenario fig9 --copies N`` on the virtual clock (one process, one BLAS
thread; ``FREESN_BENCH_TRAFFIC_COPIES``, default 10: 110 modules) for
``FREESN_BENCH_TRAFFIC_S`` simulated seconds (default 25: identification takes ≈ 21 s) and
reports, from every link's ``sent_by_type`` (:class:`protocol.linkstate.LinkStats`):

* ``per_module_s``: datagrams sent per module per simulated second, all services together;
* ``by_type_per_module_s``: the same split as ``"<sender>:<Message>><receiver kind>"`` (sender
  ``node``, ``strut`` or ``coordinator``);
* ``static_need_per_module_s``: what a static, identified configuration needs at the agents'
  rates — every node's ``NodeReport`` to the coordinator and to each strut on it, every strut's
  ``StrutReport``, every module's heartbeat and the coordinator's heartbeat back — counted from
  the same run's report and heartbeat rows, so the rest is identification;
* ``cpu_s_per_module_per_sim_s``: the run's process CPU (world, coordinator and agents) per
  module per simulated second, with the identification result (identified, wrong, phantom).

Before the identification rounds left out the requests a strut was still answering (fig9 × 10,
25 s, both trees run side by side): 78.1 datagrams per module per second, 53.7 of them the
struts' ``BitStreamStart`` answers, 0.0304 CPU-s per module-s; after: 26.1 (3.5), 0.0279.
"""

from __future__ import annotations

import os
import time
from collections import Counter
from typing import Any

COPIES = int(os.environ.get("FREESN_BENCH_TRAFFIC_COPIES", "10"))
DURATION = float(os.environ.get("FREESN_BENCH_TRAFFIC_S", "25"))

#: the rows a static configuration keeps sending (reports at their rates, heartbeats)
STATIC = (
    "node:NodeReport>COORDINATOR",
    "node:NodeReport>STRUT",
    "strut:StrutReport>COORDINATOR",
    "node:Heartbeat>COORDINATOR",
    "strut:Heartbeat>COORDINATOR",
    "coordinator:Heartbeat>NODE",
    "coordinator:Heartbeat>STRUT",
)


def traffic(copies: int = COPIES, duration: float = DURATION) -> dict[str, Any]:
    from freesn_sim.swarm import SwarmOptions, launcher

    got: dict[str, Any] = {}
    results = launcher.Swarm.results

    def keep(self: Any, sim_time: float) -> dict[str, Any]:
        got["agents"] = [(str(m.kind.name).lower(), a.stats()) for m, a in self.agents.items()]
        got["coordinator"] = self.coordinator.stats()
        return results(self, sim_time)

    launcher.Swarm.results = keep  # type: ignore[method-assign]
    try:
        t0 = time.process_time()
        res = launcher.run_swarm(
            SwarmOptions(
                scenario="fig9", copies=copies, duration=duration, stop_when_done=False, seed=0
            )
        )
        cpu = time.process_time() - t0
    finally:
        launcher.Swarm.results = results  # type: ignore[method-assign]
    by: Counter[str] = Counter()
    for kind, st in [*got["agents"], ("coordinator", got["coordinator"])]:
        for row, n in st.get("sent_by_type", {}).items():
            by[f"{kind}:{row}"] += n
    mods, sim = res["modules"], res["sim_time_s"]

    def rate(n: float) -> float:
        return round(float(n) / float(mods) / float(sim), 3)

    return {
        "modules": mods,
        "sim_time_s": sim,
        "identified": res["identified"],
        "identification_time_s": res["identification_time_s"],
        "wrong_ids": len(res["wrong_ids"]),
        "phantom": len(res["phantom"]),
        "identification_broadcasts": res["identification_broadcasts"],
        "per_module_s": rate(sum(by.values())),
        "static_need_per_module_s": rate(sum(by[k] for k in STATIC)),
        "by_type_per_module_s": {k: rate(n) for k, n in by.most_common()},
        "cpu_s_per_module_per_sim_s": round(res["run_cpu_s"] / mods / sim, 5),
        "process_cpu_s": round(cpu, 2),
    }


def run() -> dict[str, Any]:
    return {"fig9": traffic(), "load_average_1min": round(os.getloadavg()[0], 2)}
