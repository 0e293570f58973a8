"""Event-loop cost of the agents' periodic loops (issue 16): CPU µs per loop iteration.

One fig9 × 10 worker runs 55 agents, each with three loops (a strut: IMU 100 Hz, actuators and
tick 20 Hz; a node: IMU 100 Hz, magnetometers 20 Hz, tick 10 Hz): ~7,700 iterations a second.
:class:`freesn_agent.service.ServiceShell` runs each loop on timer callbacks
(``loop.call_later``, :class:`~freesn_agent.service._LoopRun`); before, each loop was a task
awaiting ``asyncio.sleep`` (a Task step and a Future per iteration).  Both run here on the same
services (real ones: bound UDP sockets, empty loop bodies, nothing to send) on the swarm's
virtual-time loop, so the count of iterations is exact and the CPU is the event loop's alone:

* ``timer_callbacks_us`` / ``task_sleep_us``: process CPU µs per iteration of the shell's loops /
  of the old task-per-loop form of the same loops (``_task_loops`` below, the code it replaced);
* ``iterations_per_s``: the 55 agents' nominal rate (what a worker pays per second: multiply).
"""

from __future__ import annotations

import asyncio
import os
import time
from typing import Any

AGENTS = int(os.environ.get("FREESN_BENCH_LOOPS_AGENTS", "55"))
SIM_S = float(os.environ.get("FREESN_BENCH_LOOPS_S", "20"))
RATES = (100.0, 20.0, 20.0)


def _shells() -> list[Any]:
    from freesn_agent.service import ServiceShell
    from protocol import messages as pm
    from protocol.signing import SwarmKey

    key = SwarmKey(b"k" * 32, 1)
    out = []
    for i in range(AGENTS):
        svc = ServiceShell(f"s{i}", pm.ModuleId.strut(1 + i), key, 1, ("127.0.0.1", 0))
        for j, hz in enumerate(RATES):
            svc.every(f"loop{j}", hz, lambda now: None)
        out.append(svc)
    return out


async def _task_loops(svc: Any) -> list[asyncio.Task[None]]:
    """The replaced form: one task per loop, ``await asyncio.sleep`` between iterations."""

    async def periodic(spec: Any) -> None:
        loop = asyncio.get_running_loop()
        nxt = loop.time()
        while True:
            spec.body(loop.time())
            svc._alive[spec.name] = True
            svc.flush()
            nxt += spec.period
            await asyncio.sleep(max(0.0, nxt - loop.time()))

    return [asyncio.create_task(periodic(s)) for s in svc.loops]


async def _run(tasks: bool) -> float:
    """CPU s per loop iteration over ``SIM_S`` simulated seconds."""
    loop = asyncio.get_running_loop()
    shells = _shells()
    extra: list[asyncio.Task[None]] = []
    for svc in shells:
        if tasks:
            loops, svc.loops = svc.loops, []
            await svc.start()
            svc.loops = loops
            extra += await _task_loops(svc)
        else:
            await svc.start()
        await asyncio.sleep(0.0013)  # the agents start one after another
    await asyncio.sleep(1.0)  # warm-up
    t0, c0 = loop.time(), time.process_time()
    await asyncio.sleep(SIM_S)
    cpu, sim = time.process_time() - c0, loop.time() - t0
    for t in extra:
        t.cancel()
    for svc in shells:
        await svc.close()
    return cpu / (sim * AGENTS * sum(RATES))


def run() -> dict[str, Any]:
    from freesn_sim.swarm.clock import run_on_loop

    new = min(run_on_loop(_run(False)) for _ in range(3))
    old = min(run_on_loop(_run(True)) for _ in range(3))
    per_s = AGENTS * sum(RATES)
    return {
        "agents": AGENTS,
        "iterations_per_s": per_s,
        "timer_callbacks_us": round(new * 1e6, 3),
        "task_sleep_us": round(old * 1e6, 3),
        "cpu_s_per_s_saved": round((old - new) * per_s, 4),
        "note": "best of 3, virtual-time loop, empty bodies; process CPU",
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
