"""The fake swarm: the simulated world, one real agent per module on its own 127.0.0.1 UDP port,
and the coordinator — everything in one process on one asyncio event loop.

* **World**: a :class:`~freesn_sim.world.World` built from a scenario, stepped every
  ``world_dt`` s.  The agents see it only through the ``sim`` HAL backend, each through a facade
  of its own module's hardware (:mod:`.port`: sensor models over tabulated shell fields,
  :mod:`.fields`).
* **Agents**: :class:`freesn_agent.runtime.AgentRuntime` — the same code ``freesn agent`` runs —
  with the shipped ONNX localizer, signed datagrams through :mod:`protocol.aio`, and the seeded
  fault injector (:mod:`protocol.faults`) under every transport for ``--loss``.
* **Coordinator**: :class:`freesn_coordinator.daemon.CoordinatorService`, told nothing: it learns
  the modules from their Hello/heartbeats and identifies every connector itself (Fig. 6 of Tu &
  Lam, "Configuration Identification for a Freeform Modular Self-reconfigurable Robot – FreeSN").
* **Time**: by default a virtual-time event loop (:mod:`.clock`), so the run goes as fast as the
  CPU allows with every timeout keeping its simulated meaning; ``realtime=True`` runs against the
  wall clock.

Modules, one job each:

=============== ==================================================================================
:mod:`.clock`    the virtual-time event loop and :func:`run_on_loop`
:mod:`.fields`   each node's true sensor field, tabulated in magnet height and cached on disk
:mod:`.port`     the simulated hardware (:class:`SwarmWorldPort`) and the per-module facades
                 handed to the agents' HAL (:class:`NodePort`, :class:`StrutPort`)
:mod:`.copies`   disjoint copies of a scenario for scaling runs (:class:`MultiWorld`)
:mod:`.launcher` :class:`Swarm`: world, coordinator and agents wired and run; :func:`run_swarm`
:mod:`.metrics`  the figures of a run: identification, pose errors, datagram counts, results
:mod:`.chips`    one module's sensor chips (MLX90393 array, MPU6050, wheel encoders), truth in
:mod:`.workers`  ``--workers N``: agents in N processes (:mod:`.workerproc`), the world served
                 to them per step by :mod:`.worldserver`; real time
=============== ==================================================================================
"""

from __future__ import annotations

from .clock import VirtualTimeLoop, run_on_loop
from .copies import MultiWorld, scenario_copies
from .fields import FieldTables
from .launcher import Swarm, SwarmOptions, default_cache_dir, run_swarm
from .metrics import datagram_counts, dumps, identified_map, pose_errors, results, truth
from .port import NodePort, StrutPort, SwarmWorldPort

__all__ = [
    "FieldTables",
    "MultiWorld",
    "NodePort",
    "StrutPort",
    "Swarm",
    "SwarmOptions",
    "SwarmWorldPort",
    "VirtualTimeLoop",
    "datagram_counts",
    "default_cache_dir",
    "dumps",
    "identified_map",
    "pose_errors",
    "results",
    "run_on_loop",
    "run_swarm",
    "scenario_copies",
    "truth",
]
