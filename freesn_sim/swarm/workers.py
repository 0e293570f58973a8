"""``freesn swarm --workers N``: the agents in N worker processes, the world and the coordinator
in this one, every boundary a real one.

* **Agents** run in worker processes (:mod:`.workerproc`), each the same
  :class:`freesn_agent.runtime.AgentRuntime` as in the single-process swarm, on its own
  127.0.0.1 UDP port; agents and coordinator talk signed UDP across processes.
* **World** (this process): :class:`~.worldserver.WorldServer` steps it every ``world_dt`` and
  sends each worker, over its own pipe (a Unix socket pair framed by
  :class:`multiprocessing.connection.Connection`; the worker is a fresh interpreter,
  ``python -m freesn_sim.swarm.workerproc FD``), the truth of that worker's modules only; the
  workers send back actuator commands.  The chips (sensor models) run next to their
  agents, seeded by module id.  A snapshot goes only when the worker's pipe has room
  (:class:`SnapshotPipe`): a worker that falls behind skips steps instead of blocking the
  world and the coordinator.
* **Coordinator** (this process): :class:`freesn_coordinator.daemon.CoordinatorService`, as in
  the single-process swarm; identification, fusion and the figures are read from it.
* **Time**: real time (``CLOCK_MONOTONIC``, which every process shares).  The virtual clock of
  :mod:`.clock` jumps when *its* loop is idle, which several processes cannot agree on without a
  barrier per timer; so ``--workers`` always runs against the wall clock, and whether the swarm
  kept up is measured (each process's event-loop lag, magnetometer reads achieved, world steps)
  rather than assumed.

Modules go to workers round-robin, nodes first (a node's localizer costs several struts).

Profiling: with ``FREESN_WORKER_PROFILE=DIR`` in the environment every worker runs under cProfile
and writes ``DIR/worker-<index>.prof`` when it stops (:data:`.workerproc.PROFILE_ENV`); the parent
profiles as any command does (``python -m cProfile -o parent.prof -m freesn_agent.cli swarm ...``).
"""

from __future__ import annotations

import array
import asyncio
import contextlib
import fcntl
import os
import pickle
import socket
import subprocess
import sys
import termios
import time
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from protocol import messages as pm

from .launcher import Swarm, SwarmOptions
from .workerproc import THREAD_ENV, WorkerSpec
from .worldserver import PortLayout, WorldServer

#: seconds to wait for a worker to start its agents / to report and exit
START_TIMEOUT_S = 900.0  # 55 agents per worker take minutes to start on a loaded 2-core machine
STOP_TIMEOUT_S = 30.0


def _no_local_agents(swarm: Any, node: int) -> Any:
    raise RuntimeError("--workers: the agents run in the worker processes")


def assign(node_ids: list[int], strut_ids: list[int], n: int) -> list[PortLayout]:
    """Round-robin split of the modules over ``n`` workers (nodes, then struts)."""
    return [PortLayout(node_ids[i::n], strut_ids[i::n]) for i in range(n)]


def spawn_worker(env: dict[str, str]) -> tuple[subprocess.Popen[bytes], Connection]:
    """Start one worker: a fresh interpreter (no forked event loop, sockets or BLAS threads)
    running :mod:`.workerproc`, with one end of a socket pair as its pipe."""
    mine, theirs = socket.socketpair()
    with theirs:
        p = subprocess.Popen(
            [sys.executable, "-m", "freesn_sim.swarm.workerproc", str(theirs.fileno())],
            pass_fds=(theirs.fileno(),),
            env=env,
        )
    return p, Connection(mine.detach())


#: snapshots a worker's pipe may hold unread before the world skips that worker's next ones
SNAPSHOT_BACKLOG = 4
#: bytes of kernel bookkeeping allowed per queued message (a 24 kB frame takes 24.8 kB)
_FRAME_SLACK = 2048
#: the send buffer asked for at least (the kernel doubles it): small frames (a few modules a
#: worker) still queue several steps, not one or two
_MIN_SNDBUF = 32768


class SnapshotPipe:
    """The world's end of one worker's pipe for snapshots: a snapshot is sent only when the
    pipe has room for it, else skipped (the worker has older ones unread and uses only the
    latest), so a worker that falls behind never blocks the world's loop — and with it the
    coordinator — as a blocking write into a full pipe would.  The pipe's send buffer is sized
    for :data:`SNAPSHOT_BACKLOG` snapshots of ``frame_bytes`` (more of small ones): a lagging
    worker reads at most a few steps old."""

    def __init__(self, conn: Connection, frame_bytes: int) -> None:
        self.conn = conn
        self.frame_bytes = int(frame_bytes)
        self.sent = 0
        self.skipped = 0
        sock = socket.socket(fileno=os.dup(conn.fileno()))
        try:  # the kernel doubles the value set (bookkeeping): ask for half
            want = SNAPSHOT_BACKLOG * (self.frame_bytes + _FRAME_SLACK) // 2
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, max(want, _MIN_SNDBUF))
            self._size = int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF))
        finally:
            sock.close()

    def send(self, frame: bytes) -> bool:
        """Send one snapshot frame if the pipe has room now (True), else skip it (False)."""
        queued = array.array("i", [0])
        fcntl.ioctl(self.conn.fileno(), termios.TIOCOUTQ, queued)
        if self._size - int(queued[0]) < len(frame) + _FRAME_SLACK:
            self.skipped += 1
            return False
        self.conn.send_bytes(frame)
        self.sent += 1
        return True


def _pct(xs: list[float], q: float) -> float | None:
    return None if not xs else round(float(np.percentile(xs, q)) * 1e3, 3)


class WorkerSwarm(Swarm):
    """A :class:`~.launcher.Swarm` whose agents run in ``opts.workers`` processes."""

    def __init__(self, opts: SwarmOptions) -> None:
        if opts.workers < 1:
            raise ValueError("WorkerSwarm needs opts.workers >= 1")
        super().__init__(opts, localizer_factory=_no_local_agents)
        self.layouts = assign(list(self.world.node_ids), list(self.world.strut_ids), opts.workers)
        self.server = WorldServer(
            self.world, self.port.fields, self.layouts, opts.world_dt, read_period=1.0 / 20.0
        )
        self.procs: list[Any] = []
        self.conns: list[Any] = []
        self.addresses: dict[pm.ModuleId, tuple[str, int]] = {}
        self.worker_reports: dict[int, dict[str, Any]] = {}
        self._addr_waits: dict[int, asyncio.Future[dict[str, Any]]] = {}
        self._stats_waits: dict[int, asyncio.Future[dict[str, Any]]] = {}
        self._lags: list[float] = []
        self._step_wall = 0.0
        self._step_cpu = 0.0  # CPU s of the world steps (this thread's: the event loop's)
        self.pipes: list[SnapshotPipe] = []

    # ---------------------------------------------------------------- world port
    def _on_readable(self, i: int) -> None:
        conn = self.conns[i]
        while conn.poll():
            try:
                data = conn.recv_bytes()
            except (EOFError, OSError):
                asyncio.get_running_loop().remove_reader(conn.fileno())
                for waits in (self._addr_waits, self._stats_waits):
                    f = waits.get(i)
                    if f is not None and not f.done():
                        f.set_exception(RuntimeError(f"swarm worker {i} exited"))
                return
            tag, body = data[:1], data[1:]
            if tag == b"C":
                self.server.apply(np.frombuffer(body, dtype=np.float64))
            elif tag == b"P":
                msg = pickle.loads(body)
                waits = self._addr_waits if msg["op"] == "addrs" else self._stats_waits
                f = waits.get(i)
                if f is not None and not f.done():
                    f.set_result(msg)

    async def _world_loop(self) -> None:
        """Step the world every ``world_dt`` of wall time and serve the snapshots."""
        loop = asyncio.get_running_loop()
        dt = self.opts.world_dt
        nxt = loop.time()
        while True:
            t0, c0 = time.perf_counter(), time.thread_time()
            for pipe, snap in zip(self.pipes, self.server.step(loop.time()), strict=True):
                with contextlib.suppress(BrokenPipeError, OSError):
                    pipe.send(b"S" + snap.tobytes())
            self.world_steps += 1
            self._step_wall += time.perf_counter() - t0
            self._step_cpu += time.thread_time() - c0
            nxt += dt
            await asyncio.sleep(max(0.0, nxt - loop.time()))

    async def _lag_probe(self, period: float = 0.05) -> None:
        loop = asyncio.get_running_loop()
        while True:
            t = loop.time()
            await asyncio.sleep(period)
            self._lags.append(loop.time() - t - period)

    # ---------------------------------------------------------------- agents
    def _spec(self, i: int, layout: PortLayout) -> WorkerSpec:
        agents = []
        for kind, ids in (("node", layout.node_ids), ("strut", layout.strut_ids)):
            for mid in ids:
                cfg = self.agent_config(kind, mid)
                me = cfg.me
                agents.append((kind, mid, cfg, self._epoch(me), self._faults(int(me.packed))))
        return WorkerSpec(
            index=i,
            seed=self.opts.seed,
            layout=layout,
            agents=agents,
            secret=self.key.secret,
            key_id=self.key.key_id,
            first_snapshot=self.server.snapshots()[i].tobytes(),
            calibrate_imu=self.opts.calibrate_imu,
        )

    async def start_workers(self) -> None:
        """Spawn the workers, hand each its spec, gather the agents' addresses, then send every
        worker the whole address book (the swarm's "hosts file")."""
        loop = asyncio.get_running_loop()
        env = dict(os.environ)
        for k in THREAD_ENV:  # one BLAS/OpenMP thread per worker (issue 16 item 1)
            env.setdefault(k, "1")
        for i, layout in enumerate(self.layouts):
            p, parent = spawn_worker(env)
            self.procs.append(p)
            self.conns.append(parent)
            self._addr_waits[i] = loop.create_future()
            loop.add_reader(parent.fileno(), self._on_readable, i)
            parent.send_bytes(b"P" + pickle.dumps(self._spec(i, layout)))
        for i in range(len(self.layouts)):
            msg = await asyncio.wait_for(self._addr_waits[i], START_TIMEOUT_S)
            for packed, addr in msg["addrs"].items():
                self.addresses[pm.ModuleId.from_packed(packed)] = tuple(addr)
        book = {m.packed: a for m, a in self.addresses.items()}
        for conn in self.conns:
            conn.send_bytes(b"P" + pickle.dumps({"op": "book", "book": book}))
        self.pipes = [
            SnapshotPipe(conn, 1 + 8 * lay.size)
            for conn, lay in zip(self.conns, self.layouts, strict=True)
        ]

    async def stop_workers(self) -> None:
        """Tell every worker to stop, collect its stats, join it (terminate if it hangs)."""
        loop = asyncio.get_running_loop()
        for i, conn in enumerate(self.conns):
            self._stats_waits[i] = loop.create_future()
            with contextlib.suppress(BrokenPipeError, OSError):
                conn.send_bytes(b"P" + pickle.dumps({"op": "stop", "reason": "done"}))
        for i in range(len(self.conns)):
            with contextlib.suppress(asyncio.TimeoutError, RuntimeError):
                self.worker_reports[i] = await asyncio.wait_for(
                    self._stats_waits[i], STOP_TIMEOUT_S
                )
        for i, (p, conn) in enumerate(zip(self.procs, self.conns, strict=True)):
            with contextlib.suppress(ValueError, OSError):
                loop.remove_reader(conn.fileno())
            try:
                await loop.run_in_executor(None, p.wait, STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                p.terminate()
                p.wait(5.0)
            conn.close()
            if i not in self.worker_reports:
                self.worker_reports[i] = {"error": f"worker exited with {p.returncode}"}

    def agent_address(self, m: pm.ModuleId) -> tuple[str, int]:
        return self.addresses[m]

    # ---------------------------------------------------------------- run
    async def setup(self) -> None:
        """Field tables, coordinator, workers (agents), then the world loop."""
        loop = asyncio.get_running_loop()
        self._wall0 = time.perf_counter()
        cpu0 = time.process_time()
        self.port.prepare()
        self._wall_prep = time.perf_counter() - self._wall0
        await self.start_coordinator()
        self.start_tools()
        self.server.refresh_fields(loop.time())  # the first truth, in each worker's spec
        await self.start_workers()
        self._cpu_run0 = time.process_time()
        self._cpu_prep = self._cpu_run0 - cpu0
        self.t_start = loop.time()
        self._world_task = asyncio.create_task(self._world_loop())
        self._probe_task = asyncio.create_task(self._lag_probe())

    async def teardown(self) -> None:
        """Stop the workers (a worker whose pipe closes stops by itself), then the rest."""
        probe = getattr(self, "_probe_task", None)
        if probe is not None:
            probe.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await probe
        await self.stop_workers()
        await super().teardown()

    def stats(self) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = []
        for r in self.worker_reports.values():
            out.extend(r.get("stats", []))
        return [*out, self.coordinator.stats()]

    async def run(self) -> dict[str, Any]:
        res = await super().run()
        res["datagrams"] = self.datagram_counts()  # the agents' final counters
        res.update(self.worker_figures(res))
        return res

    def worker_figures(self, res: dict[str, Any]) -> dict[str, Any]:
        """CPU per process, real-time slack and the rates the loops achieved."""
        sim = float(res["sim_time_s"])
        parent_cpu = float(res["run_cpu_s"])
        workers = []
        lags: list[float] = []
        reads = nodes = 0
        for i in sorted(self.worker_reports):
            r = self.worker_reports[i]
            lags.extend(r.get("lags", []))
            reads += int(r.get("mag_reads", 0))
            nodes += int(r.get("nodes", 0))
            workers.append(
                {
                    "modules": len(self.layouts[i].node_ids) + len(self.layouts[i].strut_ids),
                    "run_cpu_s": round(float(r.get("run_cpu_s", float("nan"))), 3),
                    "snapshots": r.get("snapshots"),
                    "snapshots_skipped": self.pipes[i].skipped if i < len(self.pipes) else None,
                    # command messages sent to the world; repeated actuator targets not sent
                    "command_messages": r.get("command_messages"),
                    "commands_skipped": r.get("commands_skipped"),
                    "loop_lag_ms_p50": _pct(r.get("lags", []), 50),
                    "loop_lag_ms_p99": _pct(r.get("lags", []), 99),
                    "loop_lag_ms_max": _pct(r.get("lags", []), 100),
                    **({"error": r["error"]} if "error" in r else {}),
                }
            )
        cpus = [parent_cpu] + [w["run_cpu_s"] for w in workers]
        total = float(sum(cpus))
        cores = os.cpu_count() or 1
        mods = int(res["modules"])
        expect_reads = nodes * sim * 20.0
        snaps = [int(w["snapshots"] or 0) for w in workers]
        steps = sim / self.opts.world_dt
        # real time kept: the fraction of the nominal rates the run achieved (world snapshots
        # served to every worker, the nodes' 20 Hz magnetometer reads); 1.0 = kept up
        kept = min(
            [min(snaps) / steps if steps else 0.0] + ([reads / expect_reads] if nodes else [])
        )
        # CPU capacity: simulated seconds per wall second these processes could run on this
        # machine's cores (each process on at most one core) — meaningful only when the run
        # kept real time (an overloaded run skips work and its CPU time shrinks with it)
        cap = min(sim / max(cpus), cores * sim / total) if total > 0 and sim > 0 else None
        return {
            "workers": {
                "n": len(workers),
                "clock": "real time (CLOCK_MONOTONIC shared by all processes)",
                "parent_run_cpu_s": round(parent_cpu, 3),
                "world_step_wall_s": round(self._step_wall, 3),
                # the world's share of parent_run_cpu_s (step, due fields, snapshots, sends);
                # the rest is the coordinator, the UDP plumbing and the pipes' commands
                "world_step_cpu_s": round(self._step_cpu, 3),
                "world_step_cpu_ms_mean": (
                    round(self._step_cpu / self.world_steps * 1e3, 3) if self.world_steps else None
                ),
                "field_model_evaluations": self.port.fields.evaluations,
                "world_steps_expected": round(sim / self.opts.world_dt),
                "field_evaluations": self.server.field_evaluations,
                "parent_loop_lag_ms_p50": _pct(self._lags, 50),
                "parent_loop_lag_ms_p99": _pct(self._lags, 99),
                "processes": workers,
                "agent_loop_lag_ms_p99": _pct(lags, 99),
                "mag_reads_fraction": round(reads / expect_reads, 3) if expect_reads else None,
            },
            "total_cpu_s": round(total, 3),
            "cpu_s_per_module_per_sim_s": round(total / mods / sim, 4) if sim > 0 else None,
            "realtime_factor": round(kept, 3),
            "cpu_capacity_factor": None if cap is None or kept < 0.95 else round(cap, 3),
            "cores": cores,
        }


def run_worker_swarm(opts: SwarmOptions) -> dict[str, Any]:
    """Run one swarm with its agents in ``opts.workers`` processes (real time)."""
    return asyncio.run(WorkerSwarm(opts).run())
