"""The swarm's virtual clock (freesn_sim.swarm.clock): timers jump, threads take no time."""

from __future__ import annotations

import asyncio
import time

from freesn_sim.swarm.clock import run_on_loop


def test_sleeps_jump_instead_of_waiting() -> None:
    async def main() -> tuple[float, float]:
        loop = asyncio.get_running_loop()
        t0, w0 = loop.time(), time.perf_counter()
        await asyncio.sleep(30.0)
        return loop.time() - t0, time.perf_counter() - w0

    virt, wall = run_on_loop(main())
    assert virt == 30.0
    assert wall < 1.0


def test_a_thread_job_takes_no_simulated_time_while_a_timer_loop_runs() -> None:
    """A 20 ms stepping task (the world loop) must not step while the loop waits 0.2 s of wall
    time for an executor job (``loop.getaddrinfo`` when a socket opens)."""

    async def main() -> tuple[float, int, float]:
        loop = asyncio.get_running_loop()
        steps = 0

        async def stepper() -> None:
            nonlocal steps
            while True:
                steps += 1
                await asyncio.sleep(0.02)

        task = asyncio.create_task(stepper())
        await asyncio.sleep(0.1)  # 5 steps
        t0, s0 = loop.time(), steps
        await loop.run_in_executor(None, time.sleep, 0.2)
        await loop.getaddrinfo("127.0.0.1", 0)
        during = (loop.time() - t0, steps - s0)
        await asyncio.sleep(0.1)  # and the clock runs on afterwards
        task.cancel()
        return during[0], during[1], loop.time() - t0

    dt, steps, after = run_on_loop(main())
    assert dt < 0.021 and steps <= 1, (dt, steps)
    assert after >= 0.1 - 1e-9
