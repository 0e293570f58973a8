"""Virtual time: the asyncio event loop the fake swarm runs on.

``loop.time()`` is simulated time, and whenever every task waits on a timer the clock jumps to
that timer instead of sleeping, so a run goes as fast as the CPU allows while every timeout,
heartbeat, link retransmission and fault-injector delay keeps its simulated meaning.  Loopback
UDP delivers a datagram into the receiver's buffer during ``sendto``, so the zero-timeout poll
that precedes every jump sees it.  :func:`run_on_loop` with ``realtime=True`` runs on a normal
loop against the wall clock instead.

Work handed to a thread (``run_in_executor``, and so ``loop.getaddrinfo``, which the UDP
transport's ``open`` awaits) takes no simulated time, like any other code: while such a job is
outstanding the clock does not jump, the loop waits for the thread in real time instead.  (It
used to jump meanwhile: the coordinator's socket opened 0.1 s of wall time after the world loop
started, and on a loaded machine the world stepped 3–4 simulated seconds in that window, so the
run's clock had moved on before the coordinator existed.)
"""

from __future__ import annotations

import asyncio
import selectors
from collections.abc import Callable, Coroutine
from concurrent.futures import Executor
from typing import Any, TypeVar

T = TypeVar("T")


class _VirtualSelector(selectors.DefaultSelector):
    """Polls without blocking; when nothing is ready, advances the loop's virtual clock by the
    timeout the loop asked for (its next timer) instead of sleeping."""

    def __init__(self) -> None:
        super().__init__()
        self.loop: VirtualTimeLoop | None = None

    def select(self, timeout: float | None = None) -> list[Any]:
        ready = super().select(0)
        if ready or timeout == 0 or self.loop is None:
            return ready
        if timeout is None or self.loop.threads_busy:
            # nothing scheduled, or a thread's job outstanding: only real I/O (its completion
            # arrives through the loop's self-pipe) can wake us; the clock stands still
            return super().select(0.05)
        self.loop.advance(timeout)
        return []


class VirtualTimeLoop(asyncio.SelectorEventLoop):
    """An event loop whose ``time()`` is simulated and jumps to the next timer when idle."""

    def __init__(self) -> None:
        sel = _VirtualSelector()
        super().__init__(sel)
        sel.loop = self
        self._vtime = 0.0
        self.threads_busy = 0  # run_in_executor jobs not finished yet

    def time(self) -> float:
        return self._vtime

    def advance(self, dt: float) -> None:
        self._vtime += max(0.0, dt)

    def run_in_executor(  # type: ignore[override]  # typeshed's TypeVarTuple signature
        self, executor: Executor | None, func: Callable[..., T], *args: Any
    ) -> asyncio.Future[T]:
        """As asyncio's, counted in :attr:`threads_busy` until the job is done (the clock does
        not jump meanwhile; see the module docstring)."""
        fut = super().run_in_executor(executor, func, *args)
        self.threads_busy += 1

        def _done(_: asyncio.Future[T]) -> None:
            self.threads_busy -= 1

        fut.add_done_callback(_done)
        return fut


def run_on_loop(main: Coroutine[Any, Any, T], realtime: bool = False) -> T:
    """Run coroutine ``main`` on a virtual-time loop (or a normal one if ``realtime``)."""
    if realtime:
        return asyncio.run(main)
    loop = VirtualTimeLoop()
    try:
        asyncio.set_event_loop(loop)
        return loop.run_until_complete(main)
    finally:
        asyncio.set_event_loop(None)
        loop.close()
