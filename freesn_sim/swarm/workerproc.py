"""One worker process of ``freesn swarm --workers N``: some of the swarm's agents, each with its
own module's chips, on a real-time asyncio loop, talking signed UDP on 127.0.0.1.

The worker holds the *agent side* of the world port (:class:`RemoteWorld`): the latest snapshot
the world server sent (:mod:`.worldserver`), and the commands to send back.  Each agent's HAL gets
a facade of its own module (:class:`RemoteNodePort` implements
:class:`freesn_agent.hal.sim.NodeSimPort`, :class:`RemoteStrutPort`
:class:`freesn_agent.hal.sim.StrutSimPort`) which reads that module's slice of the snapshot
through the module's chips (:mod:`.chips`, seeded by module id: the numbers the single-process
swarm's chips would draw) and nothing else.

Pipe messages: one tag byte, then ``S`` snapshot (float64 vector), ``C`` command rows (float64,
worker -> world), ``P`` a pickled control dict (spec, address book, stop, stats).
"""

from __future__ import annotations

import asyncio
import os
import pickle
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent.ids import Side

from .chips import NodeChips, StrutChips, factory_imu_calibration
from .worldserver import OP_MAG_READ, OP_MAGNET, OP_WHEELS, PortLayout

F64 = NDArray[np.float64]

#: environment that pins BLAS/OpenMP to one thread in a worker (issue 16 item 1)
THREAD_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass
class WorkerSpec:
    """What a worker needs to run its agents (picklable; built by the parent)."""

    index: int
    seed: int
    layout: PortLayout
    #: (kind, module id, AgentConfig, boot epoch, FaultConfig or None) per agent
    agents: list[tuple[str, int, Any, int, Any]]
    secret: bytes
    key_id: int
    #: the world's truth before the first step: the agents' first reads see it (a zero
    #: snapshot would start every attitude filter from a zero accelerometer)
    first_snapshot: bytes = b""
    lag_probe_s: float = 0.05
    #: the agents start with their factory IMU calibration (SwarmOptions.calibrate_imu)
    calibrate_imu: bool = False
    extra: dict[str, Any] = field(default_factory=dict)


#: how long a command row may wait for others before its message goes (s); well inside a world
#: step (20 ms) and the read schedule's slack (a read notice is needed one read period later)
FLUSH_DELAY_S = 0.004
#: an actuator target equal to the last one sent is sent again only after this long (s): the
#: world holds its targets, so repeating one every 50 ms changes nothing; the refresh covers a
#: world that replaced the module's record meanwhile
RESEND_S = 0.5


class RemoteWorld:
    """The worker's end of the world port: the latest snapshot and the outgoing commands."""

    def __init__(self, conn: Any, layout: PortLayout) -> None:
        self.conn = conn
        self.layout = layout
        self.snap = np.zeros(layout.size)
        self.snapshots = 0  # snapshots received
        self.control: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
        self._rows: list[tuple[float, float, float, float, float]] = []
        self.messages = 0  # command messages sent
        self._flush_armed = False

    def on_readable(self) -> None:
        """Read every message waiting on the pipe (event-loop reader callback)."""
        while self.conn.poll():
            try:
                data = self.conn.recv_bytes()
            except EOFError:  # the parent went away: stop
                self.control.put_nowait({"op": "stop", "reason": "pipe closed"})
                asyncio.get_running_loop().remove_reader(self.conn.fileno())
                return
            tag, body = data[:1], data[1:]
            if tag == b"S":
                snap = np.frombuffer(body, dtype=np.float64)
                if snap.size == self.snap.size:
                    self.snap = snap
                    self.snapshots += 1
            elif tag == b"P":
                self.control.put_nowait(pickle.loads(body))

    def command(self, op: float, module: int, side: int, a: float, b: float = 0.0) -> None:
        """Queue one command row; the rows queued within :data:`FLUSH_DELAY_S` go in one
        message (before: the rows of one event-loop iteration, so about one message per agent
        loop iteration, the agents' loops running at their own phases)."""
        self._rows.append((op, float(module), float(side), float(a), float(b)))
        if not self._flush_armed:
            self._flush_armed = True
            asyncio.get_running_loop().call_later(FLUSH_DELAY_S, self.flush)

    def flush(self) -> None:
        self._flush_armed = False
        if self._rows:
            rows, self._rows = self._rows, []
            self.conn.send_bytes(b"C" + np.asarray(rows, dtype=np.float64).tobytes())
            self.messages += 1

    def send_control(self, msg: dict[str, Any]) -> None:
        self.flush()
        self.conn.send_bytes(b"P" + pickle.dumps(msg))

    @property
    def time(self) -> float:
        return float(self.snap[0])


class RemoteNodePort:
    """One node's simulated hardware in a worker: its magnetometer array and IMU."""

    __slots__ = ("_at", "_chips", "_clock", "_id", "_world", "reads")

    def __init__(self, world: RemoteWorld, node_id: int, chips: NodeChips, clock: Any) -> None:
        self._world, self._id, self._chips, self._clock = world, node_id, chips, clock
        self._at = world.layout.node_at[node_id]
        self.reads = 0

    @property
    def module_id(self) -> int:
        return self._id

    def magnetometers(self) -> F64:
        o, snap = self._at, self._world.snap
        self.reads += 1
        self._world.command(OP_MAG_READ, self._id, 0, self._clock())
        return self._chips.magnetometers(snap[o : o + 126].reshape(42, 3))

    def imu(self) -> tuple[F64, F64]:
        o, snap = self._at, self._world.snap
        return self._chips.imu(snap[o + 126 : o + 129], snap[o + 129 : o + 132], float(snap[0]))

    def __repr__(self) -> str:
        return f"RemoteNodePort(node {self._id})"


class RemoteStrutPort:
    """One strut's simulated hardware in a worker: IMU, wheel encoders, motors and lifters."""

    __slots__ = ("_at", "_chips", "_id", "_sent", "_world", "commands_skipped")

    def __init__(self, world: RemoteWorld, strut_id: int, chips: StrutChips) -> None:
        self._world, self._id, self._chips = world, strut_id, chips
        self._at = world.layout.strut_at[strut_id]
        #: (op, side) -> (values, world time) of the last command sent
        self._sent: dict[tuple[float, int], tuple[tuple[float, float], float]] = {}
        self.commands_skipped = 0

    def _command(self, op: float, side: Side, a: float, b: float = 0.0) -> None:
        """Send an actuator target unless it repeats the last one sent less than
        :data:`RESEND_S` of world time ago."""
        key, vals, t = (op, int(side)), (float(a), float(b)), self._world.time
        last = self._sent.get(key)
        if last is not None and last[0] == vals and 0.0 <= t - last[1] < RESEND_S:
            self.commands_skipped += 1
            return
        self._sent[key] = (vals, t)
        self._world.command(op, self._id, int(side), vals[0], vals[1])

    @property
    def module_id(self) -> int:
        return self._id

    def imu(self) -> tuple[F64, F64]:
        o, snap = self._at, self._world.snap
        return self._chips.imu(snap[o : o + 3], snap[o + 3 : o + 6], float(snap[0]))

    def encoders(self) -> F64:
        o = self._at
        return self._chips.encoders(self._world.snap[o + 6 : o + 10].reshape(2, 2))

    def set_wheels(self, side: Side, left: float, right: float) -> None:
        self._command(OP_WHEELS, side, left, right)

    def set_magnet_target(self, side: Side, height: float) -> None:
        self._command(OP_MAGNET, side, height)

    def magnet_height(self, side: Side) -> float:
        return float(self._world.snap[self._at + 10 + int(side)])

    def __repr__(self) -> str:
        return f"RemoteStrutPort(strut {self._id})"


async def _lag_probe(period: float, out: list[float]) -> None:
    """How late the event loop wakes a ``period`` sleep (s): the loop's real-time slack."""
    loop = asyncio.get_running_loop()
    while True:
        t = loop.time()
        await asyncio.sleep(period)
        out.append(loop.time() - t - period)


async def serve(conn: Any) -> int:
    """The worker's main coroutine: spec, agents, address book, run until told to stop;
    returns the worker's index."""
    from freesn_agent.hal import HalContext
    from freesn_agent.localizer.model import Localizer
    from freesn_agent.runtime import AgentRuntime
    from protocol.signing import SwarmKey

    loop = asyncio.get_running_loop()
    spec: WorkerSpec = pickle.loads(conn.recv_bytes()[1:])
    world = RemoteWorld(conn, spec.layout)
    if spec.first_snapshot:
        world.snap = np.frombuffer(spec.first_snapshot, dtype=np.float64)
    loop.add_reader(conn.fileno(), world.on_readable)
    key = SwarmKey(spec.secret, spec.key_id)
    localizer = Localizer.load()
    agents: dict[int, AgentRuntime] = {}
    ports: dict[int, Any] = {}
    for kind, mid, cfg, epoch, faults in spec.agents:
        if kind == "node":
            port: Any = RemoteNodePort(world, mid, NodeChips(spec.seed, mid), loop.time)
        else:
            port = RemoteStrutPort(world, mid, StrutChips(spec.seed, mid))
        rt = AgentRuntime(
            cfg,
            key,
            epoch,
            hal_ctx=HalContext(mid, kind, sim=port),
            localizer=localizer if kind == "node" else None,
            faults=faults,
            imu_calibration=(
                factory_imu_calibration(spec.seed, kind, mid) if spec.calibrate_imu else None
            ),
        )
        await rt.start()
        agents[int(cfg.me.packed)] = rt
        ports[int(cfg.me.packed)] = port
    addrs = {packed: rt.endpoint.local_addr for packed, rt in agents.items() if rt.endpoint}
    world.send_control({"op": "addrs", "addrs": addrs})
    lags: list[float] = []
    probe = asyncio.create_task(_lag_probe(spec.lag_probe_s, lags))
    cpu0, wall0 = time.process_time(), time.perf_counter()
    reason = ""
    while True:
        msg = await world.control.get()
        if msg["op"] == "book":
            from protocol import messages as pm

            book = {pm.ModuleId.from_packed(k): tuple(v) for k, v in msg["book"].items()}
            for rt in agents.values():
                rt.peers.update(book)
        elif msg["op"] == "stop":
            reason = str(msg.get("reason", ""))
            break
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    probe.cancel()
    stats = [rt.stats() for rt in agents.values()]
    mag_reads = sum(p.reads for p in ports.values() if isinstance(p, RemoteNodePort))
    skipped = sum(p.commands_skipped for p in ports.values() if isinstance(p, RemoteStrutPort))
    for rt in agents.values():
        await rt.close()
    world.send_control(
        {
            "op": "stats",
            "index": spec.index,
            "stats": stats,
            "run_cpu_s": cpu,
            "run_wall_s": wall,
            "snapshots": world.snapshots,
            "mag_reads": mag_reads,
            "commands_skipped": skipped,
            "command_messages": world.messages,
            "nodes": len(spec.layout.node_ids),
            "lags": lags,
            "reason": reason,
        }
    )
    return spec.index


#: environment variable: a directory; each worker runs under cProfile and writes
#: ``worker-<index>.prof`` there (``python -m pstats`` / snakeviz read it)
PROFILE_ENV = "FREESN_WORKER_PROFILE"


def worker_main(fd: int) -> None:
    """Process entry point: serve on the pipe (a socket) at file descriptor ``fd`` (under
    cProfile when :data:`PROFILE_ENV` names a directory)."""
    from multiprocessing.connection import Connection

    conn = Connection(fd)
    out = os.environ.get(PROFILE_ENV)
    try:
        if not out:
            asyncio.run(serve(conn))
            return
        import cProfile

        prof = cProfile.Profile()
        index = prof.runcall(asyncio.run, serve(conn))
        os.makedirs(out, exist_ok=True)
        prof.dump_stats(os.path.join(out, f"worker-{index}.prof"))
    finally:
        conn.close()


if __name__ == "__main__":  # python -m freesn_sim.swarm.workerproc FD (started by .workers)
    import sys

    for _k in THREAD_ENV:  # before numpy loads its BLAS (the parent sets them too)
        os.environ.setdefault(_k, "1")
    worker_main(int(sys.argv[1]))
