"""The launcher: builds the world, the coordinator and one agent per module, wires them on
127.0.0.1, and runs them until the swarm is identified and fused.

Each agent is a :class:`freesn_agent.runtime.AgentRuntime` — the same code ``freesn agent`` runs —
with its own config, boot epoch, the swarm key, the fault injector for ``--loss``, and as
``HalContext.sim`` the facade of its own module's simulated hardware
(:meth:`~freesn_sim.swarm.port.SwarmWorldPort.facade`).  The coordinator is a
:class:`freesn_coordinator.daemon.CoordinatorService`, told nothing.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from freesn_agent.config import AgentConfig
from freesn_agent.hal import HalContext
from freesn_agent.identify import BitFrameFormat
from freesn_agent.ids import Side
from freesn_agent.runtime import AgentRuntime
from freesn_agent.spec import SPEC
from protocol import messages as pm
from protocol.faults import FaultConfig
from protocol.signing import SwarmKey

from . import metrics
from .behaviour import BehaviourDriver
from .chips import factory_imu_calibration
from .clock import run_on_loop
from .copies import build_copies_world, scenario_copies
from .motions import ChangeLog, MotionPlayer, phantom_edges, time_budget
from .operator import Operator
from .port import NodePort, StrutPort, SwarmWorldPort


@dataclass
class SwarmOptions:
    scenario: str = "fig9"
    duration: float = 60.0  # s of simulated time at most
    loss: float = 0.0
    seed: int = 0
    realtime: bool = False
    world_dt: float = 0.02
    bit_rate: float = SPEC.bit_rate
    swing: float = 0.35e-3
    rest_height: float = 0.6e-3
    l_max: int = 96
    cache_dir: str | None = None
    settle_after: float = 4.0  # s of fused, complete topology before stopping early
    stop_when_done: bool = True
    hal_fail_rate: float = 0.0
    copies: int = 1  # > 1: that many disjoint copies of the scenario (benchmarks)
    extra: dict[str, Any] = field(default_factory=dict)
    world: str = "kinematic"  # or "physics": freesn_sim.physics (MuJoCo), the `physics` extra
    viz_port: int | None = None  # serve the live 3D view (Foxglove WebSocket) on this port
    viz_host: str = "127.0.0.1"
    record: str | None = None  # record the coordinator and the truth to this MCAP file
    motions: bool = (
        True  # play the scenario's [[motions]] once identified (freesn_sim.swarm.motions)
    )
    #: called with the started coordinator service (freesn swarm: print the status command)
    on_coordinator: Callable[[Any], None] | None = None
    #: start this library behaviour (its name) with a signed Behave once identified and fused
    #: (freesn_sim.swarm.behaviour); the run lasts until it ends, at most this long more (s)
    behaviour: str | None = None
    behaviour_budget: float = 1800.0
    #: > 0: the agents in that many processes, real time (freesn_sim.swarm.workers)
    workers: int = 0
    #: every module's IMU calibrated before the run, as a lab would (``freesn calibrate imu``
    #: on a twin of its chip, :func:`.chips.factory_imu_calibration`); False: raw MPU6050s
    calibrate_imu: bool = False
    #: what carries the datagrams: "udp" (loopback sockets) or "zenoh" (two Zenoh peers on
    #: loopback TCP, the coordinator on one and every agent and operator on the other; the
    #: ``zenoh`` extra, real time only: Zenoh delivers on its own threads, outside the virtual
    #: clock's reach)
    transport: str = "udp"


def default_cache_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "freesn", "swarm")


class Swarm:
    """Builds and runs one fake swarm (call :meth:`run` inside the event loop)."""

    def __init__(
        self,
        opts: SwarmOptions,
        localizer: Any = None,
        localizer_factory: Callable[[Swarm, int], Any] | None = None,
    ) -> None:
        """``localizer``: the nodes' localizer (default: the shipped ONNX model);
        ``localizer_factory(swarm, node_id)``, if given, makes one per node instead (tests)."""
        from freesn_agent.localizer.model import Localizer

        from ..scenario import load_scenario

        if opts.transport not in ("udp", "zenoh"):
            raise ValueError(f"transport {opts.transport!r}: expected 'udp' or 'zenoh'")
        if opts.transport == "zenoh" and not opts.realtime:
            raise ValueError(
                "--transport zenoh needs --realtime: Zenoh delivers datagrams on its own "
                "threads, which the virtual clock cannot wait for"
            )
        self.opts = opts
        #: the Zenoh transports (coordinator's, everyone else's) or None for UDP; see setup()
        self.zenoh: list[Any] | None = None
        self.scenario = (
            load_scenario(opts.scenario)
            if opts.copies <= 1
            else scenario_copies(opts.scenario, opts.copies)
        )
        if opts.world == "physics":  # MuJoCo dynamics under gravity (freesn_sim.physics)
            from ..physics import build_swarm_world

            self.world: Any = build_swarm_world(self.scenario, opts.copies, opts.seed)
        elif opts.copies <= 1:
            self.world = self.scenario.build_world(seed=opts.seed)
        else:  # disjoint copies: one World each (same variation draws as one big world)
            self.world = build_copies_world(self.scenario, opts.copies, opts.seed)
        # the modules were assembled with their connected magnets at the identification rest
        # height (a fraction of a millimetre off the shell, where the field responds to the lifter)
        for s in self.world.strut_ids:
            for side in Side:
                if self.world.connection(s, side) is not None:
                    self.world.set_magnet_height(s, side, opts.rest_height)
        for _ in range(math.ceil(2.0 / opts.world_dt)):
            self.world.step(opts.world_dt)
        self.world_t0 = float(self.world.time)
        self.port = SwarmWorldPort(
            self.world,
            opts.seed,
            swing=opts.swing,
            l_max=opts.l_max,
            cache_dir=opts.cache_dir or default_cache_dir(),
            key_extra=f"{opts.scenario}:x{opts.copies}:seed={opts.seed}",
        )
        self.key = SwarmKey(hashlib.sha256(f"freesn-swarm-{opts.seed}".encode()).digest(), 1)
        self.localizer_factory = localizer_factory
        if localizer is None and localizer_factory is None:
            localizer = Localizer.load()
        self.localizer = localizer
        self.fmt = BitFrameFormat(bit_rate=opts.bit_rate, swing_height=opts.swing)
        self.agents: dict[pm.ModuleId, AgentRuntime] = {}
        self.coordinator: Any = None
        self.tools: Any = None  # --viz / --record (freesn_coordinator.viz.start_tools)
        self._epochs: dict[pm.ModuleId, int] = {}
        self.t_start = 0.0
        self.t_identified: float | None = None
        #: when the start configuration was first identified whole (simulated s since t_start)
        self.t_first_identified: float | None = None
        self.t_fused: float | None = None
        self.world_steps = 0
        self.changes = ChangeLog()
        self.operator: Operator | None = None
        self.player: MotionPlayer | None = None
        self._motions_task: asyncio.Task[None] | None = None
        self.t_motions: float | None = None
        self._motions_end: float | None = None
        self.behaviour: BehaviourDriver | None = None

    # ---------------------------------------------------------------- modules
    def _faults(self, salt: int) -> FaultConfig | None:
        if self.opts.loss <= 0:
            return None
        return FaultConfig.from_loss(self.opts.loss, seed=self.opts.seed * 1000 + salt)

    def _epoch(self, m: pm.ModuleId) -> int:
        e = self._epochs.get(m, 1_000_000) + 1
        self._epochs[m] = e
        return e

    def agent_config(self, kind: str, mid: int) -> AgentConfig:
        sim = {"backend": "sim", "fail_rate": self.opts.hal_fail_rate, "seed": mid}
        devs = (
            {"magnetometer": sim, "imu": sim}
            if kind == "node"
            else {"imu": sim, "wheels": sim, "lifter": sim}
        )
        return AgentConfig(
            kind=kind,
            module_id=mid,
            listen=("127.0.0.1", 0),
            coordinator=self.coordinator_addr,
            key_file=None,
            epoch_file=None,
            fmt=self.fmt,
            rest_height=self.opts.rest_height,
            devices=devs,
            source=f"swarm {kind}:{mid}",
        )

    def hal_port(self, kind: str, mid: int) -> NodePort | StrutPort:
        """The simulated hardware module ``kind``:``mid``'s agent may reach: its own only."""
        return self.port.facade(kind, mid)

    async def start_agent(self, kind: str, mid: int) -> AgentRuntime:
        cfg = self.agent_config(kind, mid)
        me = cfg.me
        rt = AgentRuntime(
            cfg,
            self.key,
            self._epoch(me),
            hal_ctx=HalContext(mid, kind, sim=self.hal_port(kind, mid)),
            localizer=self._localizer_for(mid) if kind == "node" else None,
            faults=self._faults(int(me.packed)),
            imu_calibration=(
                factory_imu_calibration(self.opts.seed, kind, mid)
                if self.opts.calibrate_imu
                else None
            ),
        )
        if self.zenoh is not None:
            rt.transport = self.zenoh[1]
        await rt.start()
        self.agents[me] = rt
        self._update_peers()
        return rt

    def _localizer_for(self, node: int) -> Any:
        if self.localizer_factory is not None:
            return self.localizer_factory(self, node)
        return self.localizer

    async def stop_agent(self, me: pm.ModuleId) -> None:
        rt = self.agents.pop(me)
        await rt.close()

    def _update_peers(self) -> None:
        """The address book ("hosts file") of the swarm: module id -> its UDP address."""
        book = {m: a.endpoint.local_addr for m, a in self.agents.items() if a.endpoint}
        for a in self.agents.values():
            a.peers.update(book)

    async def start_coordinator(self) -> None:
        from freesn_coordinator.daemon import CoordinatorService

        listen = getattr(self, "coordinator_addr", ("127.0.0.1", 0))
        self.coordinator = CoordinatorService(
            self.key,
            self._epoch(pm.ModuleId.coordinator()),
            listen,
            faults=self._faults(0xFFF),
            transport=None if self.zenoh is None else self.zenoh[0],
        )
        await self.coordinator.start()
        self.coordinator_addr = self.coordinator.endpoint.local_addr
        if self.opts.on_coordinator is not None:
            self.opts.on_coordinator(self.coordinator)

    async def stop_coordinator(self) -> None:
        await self.coordinator.close()

    # ---------------------------------------------------------------- viz / record
    def start_tools(self) -> None:
        """``--viz`` / ``--record``: serve the live view of the coordinator with the world's
        truth, record the (first) coordinator with the truth."""
        o = self.opts
        if o.viz_port is None and o.record is None:
            return
        from freesn_coordinator.viz import start_tools

        meta = {"source": "freesn swarm", "scenario": o.scenario, "seed": str(o.seed)}
        self.tools = start_tools(
            self.coordinator,
            viz_port=o.viz_port,
            viz_host=o.viz_host,
            record=o.record,
            truth=self.truth_view,
            meta={**meta, "loss": repr(o.loss), "copies": str(o.copies)},
            core_of=lambda: self.coordinator.core,
        )

    def truth_view(self) -> Any:
        """The world now as a :class:`freesn_coordinator.scene.TruthView` (frame W)."""
        from freesn_coordinator.scene import Pose, TruthView

        w = self.world

        def q4(q: Any) -> tuple[float, float, float, float]:
            return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))

        def pose(p: Any, q: Any) -> Pose:
            return Pose((float(p[0]), float(p[1]), float(p[2])), q4(q))

        return TruthView(
            nodes={n: pose(w.node_position(n), w.q_w_n(n)) for n in w.node_ids},
            q_w_h={n: q4(w.q_w_h(n)) for n in w.node_ids},
            struts={s: pose(w.strut_position(s), w.q_w_s(s)) for s in w.strut_ids},
            connections=self.truth(),
        )

    # ---------------------------------------------------------------- run
    async def _world_loop(self) -> None:
        loop = asyncio.get_running_loop()
        dt = self.opts.world_dt
        nxt = loop.time()
        while True:
            self.world.step(dt)
            self.world_steps += 1
            nxt += dt
            await asyncio.sleep(max(0.0, nxt - loop.time()))

    def done(self) -> bool:
        """Every strut side identified as it is in the world (free ones free)."""
        return self.identified_map() == self.truth()

    async def setup(self) -> None:
        """Field tables, world loop, coordinator, then one agent per module."""
        loop = asyncio.get_running_loop()
        self._wall0 = time.perf_counter()
        cpu0 = time.process_time()
        self.port.prepare()
        self._wall_prep = time.perf_counter() - self._wall0
        self._cpu_run0 = time.process_time()
        self._cpu_prep = self._cpu_run0 - cpu0
        self.t_start = loop.time()
        if self.opts.transport == "zenoh":
            from protocol.transport_zenoh import loopback_transports

            # the default key prefix, so `freesn status --router` reaches it (the two peers
            # connect only to each other: multicast scouting is off)
            self.zenoh = loopback_transports(2, "freesn")
        self._world_task = asyncio.create_task(self._world_loop())
        await self.start_coordinator()
        self.start_tools()
        for n in self.world.node_ids:
            await self.start_agent("node", n)
        for s in self.world.strut_ids:
            await self.start_agent("strut", s)

    async def wait_for(
        self, predicate: Callable[[], bool], within: float, poll: float = 0.1
    ) -> float | None:
        """Run until ``predicate()`` holds (returns the simulated time it took) or ``within``
        simulated seconds pass (returns None)."""
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        while loop.time() - t0 < within:
            if predicate():
                return loop.time() - t0
            await asyncio.sleep(poll)
        return loop.time() - t0 if predicate() else None

    @property
    def client_transport(self) -> Any:
        """What an operator's endpoint opens on (None: UDP; the agents' Zenoh peer)."""
        return None if self.zenoh is None else self.zenoh[1]

    def agent_address(self, m: pm.ModuleId) -> tuple[str, int]:
        """Module ``m``'s agent's UDP address (the workers' swarm overrides it)."""
        ep = self.agents[m].endpoint
        assert ep is not None
        return ep.local_addr

    async def start_motions(self) -> None:
        """Play the scenario's motions (commands through a signed operator client)."""
        loop = asyncio.get_running_loop()

        self.operator = Operator(
            self.key,
            self.agent_address,
            faults=self._faults(0xFFE),
            transport=self.client_transport,
        )
        await self.operator.start()
        self.player = MotionPlayer(self, self.operator, self.t_start)
        self.t_motions = loop.time()
        self._motions_task = asyncio.create_task(self.player.run(list(self.scenario.motions)))

    def motions_done(self) -> bool:
        """No motions to play, or all of them played."""
        if not (self.opts.motions and self.scenario.motions):
            return True
        return self._motions_task is not None and self._motions_task.done()

    async def teardown(self) -> None:
        if self.tools is not None:
            # first: the recording ends where the run's evaluation did (stopping the agents
            # lets the coordinator tick, and fuse, once more)
            await self.tools.close()
            self.tools = None
        if self._motions_task is not None:
            if not self._motions_task.done():
                self._motions_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._motions_task
        if self.operator is not None:
            await self.operator.close()
        if self.behaviour is not None:
            await self.behaviour.close()
        for a in list(self.agents):
            await self.stop_agent(a)
        await self.stop_coordinator()
        self._world_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._world_task

    async def run(self) -> dict[str, Any]:
        """:meth:`setup`, run until identified and fused (plus ``settle_after``) or
        ``duration``, evaluate, :meth:`teardown`."""
        loop = asyncio.get_running_loop()
        await self.setup()
        motions = list(self.scenario.motions) if self.opts.motions else []
        end = self.t_start + self.opts.duration + time_budget(motions, SPEC.lifter_speed)
        while loop.time() < end:
            await asyncio.sleep(0.1)
            now = loop.time()
            self.changes.poll(now - self.t_start, self.world, self.coordinator.core)
            if self.behaviour is not None and self.behaviour.poll(now):
                # while it runs; afterwards time to be identified and settle again
                budget_end = self.behaviour.t_sent + self.opts.behaviour_budget
                end = max(end, min(now + self.opts.settle_after + 30.0, budget_end))
                continue  # running: the topology changes under it
            if not self.done():
                self.t_identified = self.t_fused = None
                continue
            if self.t_identified is None:
                self.t_identified = now
            if self.t_first_identified is None:
                self.t_first_identified = now - self.t_start
            if self.t_fused is None and self.coordinator.core.fusion_runs > 0:
                self.t_fused = now
            settled = self.t_fused is not None and now - self.t_fused >= self.opts.settle_after
            if motions and self._motions_task is None and settled:
                await self.start_motions()
                continue
            if self.opts.behaviour and self.behaviour is None and settled:
                self.behaviour = BehaviourDriver(self, self.opts.behaviour)
                await self.behaviour.start(now)
                end = max(end, now + 1.0)
                continue
            if self.behaviour is not None:  # ended: identified, fused and settled again
                self.t_fused = max(self.t_fused or now, self.behaviour.t_ended or now)
                settled = now - self.t_fused >= self.opts.settle_after
            if self.motions_done() and self._motions_task is not None:
                # after the motions: identified, fused and settled again before stopping
                self.t_fused = max(self.t_fused or now, self._motions_end or now)
                self._motions_end = self._motions_end or now
                settled = now - self.t_fused >= self.opts.settle_after
            if self.opts.stop_when_done and settled and self.motions_done():
                break
        res = self.results(loop.time() - self.t_start)
        res["wall_time_s"] = round(time.perf_counter() - self._wall0, 3)
        res["field_table_wall_s"] = round(self._wall_prep, 3)
        res["run_cpu_s"] = round(time.process_time() - self._cpu_run0, 3)
        # identification_time_s: when the last edge of the final topology was first identified
        # (after a behaviour or motions that is one the change made); this is the start's
        res["start_identification_time_s"] = (
            None if self.t_first_identified is None else round(self.t_first_identified, 3)
        )
        res["changes"] = self.changes.as_list()
        res["phantom"] = phantom_edges(self.world, self.coordinator.core)
        res["static_position_rms_mm"] = self.changes.static_position_rms_mm
        if self.player is not None:
            res["motions"] = [r.as_dict() for r in self.player.records]
        if self.behaviour is not None:
            res["behaviour"] = self.behaviour.results(self.changes)
        res["refused_ids"] = len(self.coordinator.core.refused)
        if (world_stats := getattr(self.world, "stats", None)) is not None:
            res["world"] = {"kind": self.opts.world, **world_stats()}  # physics: violation
        await self.teardown()
        return res

    # ---------------------------------------------------------------- evaluation
    def truth(self) -> metrics.Topology:
        return metrics.truth(self.world)

    def identified_map(self) -> metrics.Topology:
        return metrics.identified_map(self.world, self.coordinator.core)

    def pose_errors(self) -> tuple[float | None, float | None, int]:
        return metrics.pose_errors(self.world, self.coordinator.core.estimate)

    def stats(self) -> list[dict[str, Any]]:
        """Every service's ``stats()``: the agents', then the coordinator's."""
        return [a.stats() for a in self.agents.values()] + [self.coordinator.stats()]

    def datagram_counts(self) -> dict[str, Any]:
        return metrics.datagram_counts(self.stats())

    def results(self, sim_time: float) -> dict[str, Any]:
        return metrics.results(
            self.opts,
            self.world,
            self.coordinator,
            self.stats(),
            t_start=self.t_start,
            sim_time=sim_time,
            world_steps=self.world_steps,
        )


def run_swarm(opts: SwarmOptions, localizer: Any = None) -> dict[str, Any]:
    """Run one swarm to completion and return the results dict."""
    if opts.workers > 0:  # agents in worker processes, real time
        from .workers import run_worker_swarm

        return run_worker_swarm(opts)
    return run_on_loop(Swarm(opts, localizer).run(), opts.realtime)
