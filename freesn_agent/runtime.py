"""The agent's asyncio shell: HAL polling loops, the UDP endpoint, systemd notify/watchdog.

One :class:`AgentRuntime` runs one module (node or strut) around its sans-IO core
(:class:`~freesn_agent.node.NodeCore` / :class:`~freesn_agent.strut.StrutCore`):

* loops, each ``await asyncio.sleep`` paced on the event loop's clock (``loop.time()``, monotonic;
  the fake swarm runs the very same code on a virtual-time loop): node — magnetometers +
  localizer at ``localizer_hz``, IMU + node filter at ``filter_hz``; strut — IMU + encoders +
  strut filter at ``filter_hz``, lifter/wheel outputs; both — core ``tick`` (reports,
  heartbeats) and outbox flush;
* a HAL error (``HalError``/``OSError``) is counted in the core's health and the device is read
  again on the next cycle; it never ends a loop;
* the UDP endpoint is :mod:`protocol.aio` over :class:`protocol.link.Link` (signed, replay-safe,
  reliable commands).  Commands the core answers are acked through the link, so a retransmitted
  duplicate gets the same ack;
* systemd: ``READY=1`` once the socket is bound, ``WATCHDOG=1`` every half ``WATCHDOG_USEC`` *only
  while every loop has completed an iteration since the last ping*; ``STOPPING=1`` on SIGTERM,
  then the loops are cancelled and the socket closed.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import signal
from collections.abc import Callable
from typing import Any

import numpy as np

from protocol import messages as pm
from protocol.aio import Endpoint, open_endpoint
from protocol.faults import FaultConfig
from protocol.link import Link, LinkConfig, Received
from protocol.signing import SwarmKey

from .config import AgentConfig
from .hal import HalContext, HalError, open_device
from .ids import Side
from .node import NodeCore
from .sdnotify import Notifier
from .strut import StrutCore

Addr = tuple[Any, ...]


class AgentRuntime:
    """Runs one agent.  ``localizer`` (nodes) defaults to the shipped ONNX model;
    ``hal_ctx.sim`` carries the simulated world for the ``sim`` backend."""

    def __init__(
        self,
        cfg: AgentConfig,
        key: SwarmKey,
        epoch: int,
        *,
        hal_ctx: HalContext | None = None,
        localizer: Any = None,
        faults: FaultConfig | None = None,
        notifier: Notifier | None = None,
        link_config: LinkConfig | None = None,
    ) -> None:
        self.cfg = cfg
        self.key = key
        self.epoch = epoch
        self.faults = faults
        self.notifier = notifier or Notifier()
        self.link_config = link_config
        ctx = hal_ctx or HalContext(cfg.module_id, cfg.kind)
        ctx.kind = cfg.kind
        self.devices = {
            k: open_device(k, v, ctx, f"{cfg.source}: {k}") for k, v in cfg.devices.items()
        }
        self.core: NodeCore | StrutCore
        if cfg.kind == "node":
            if localizer is None:
                from .localizer.model import Localizer

                localizer = Localizer.load(
                    cfg.localizer_model or None, threshold=cfg.localizer_threshold
                )
            self.core = NodeCore(
                cfg.module_id, localizer, cfg.fmt, cfg.heartbeat_s, decode_unknown=False
            )
        else:
            self.core = StrutCore(
                cfg.module_id,
                cfg.fmt,
                heartbeat_interval=cfg.heartbeat_s,
                report_interval=1.0 / cfg.report_hz,
                rest_height=cfg.rest_height,
            )
        self.endpoint: Endpoint | None = None
        self.coordinator_addr: Addr = cfg.coordinator
        self.peers: dict[pm.ModuleId, Addr] = dict(cfg.peers)
        self._tasks: list[asyncio.Task[None]] = []
        self._alive: dict[str, bool] = {}
        self._stopped: asyncio.Event | None = None
        self.unroutable = 0
        self.loop_errors = 0

    # ------------------------------------------------------------------ lifecycle
    @property
    def now(self) -> float:
        return asyncio.get_running_loop().time()

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._stopped = asyncio.Event()
        link = Link(self.core.me, self.key, self.epoch, config=self.link_config, now=loop.time())
        self.endpoint = await open_endpoint(
            link, self.cfg.listen, clock=loop.time, on_event=self._on_event, faults=self.faults
        )
        self.core.start(loop.time())
        self.notifier.ready(f"{self.core.me} bound to {self.endpoint.local_addr}")
        if self.cfg.kind == "node":
            self._spawn("magnetometer", self._node_mag_loop, self.cfg.localizer_hz)
            self._spawn("imu", self._node_imu_loop, self.cfg.filter_hz)
        else:
            self._spawn("imu", self._strut_sense_loop, self.cfg.filter_hz)
            self._spawn("actuators", self._strut_act_loop, self.cfg.report_hz)
        self._spawn(
            "tick", self._tick_loop, 10.0 if self.cfg.kind == "node" else self.cfg.report_hz
        )
        if self.notifier.watchdog_interval:
            self._tasks.append(asyncio.create_task(self._watchdog()))

    def install_signal_handlers(self) -> None:
        loop = asyncio.get_running_loop()
        for s in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(s, self.stop)

    def stop(self) -> None:
        if self._stopped is not None:
            self._stopped.set()

    async def wait(self) -> None:
        assert self._stopped is not None
        await self._stopped.wait()
        await self.close()

    async def close(self) -> None:
        self.notifier.stopping()
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        self._tasks.clear()
        if self.endpoint is not None:
            self.endpoint.close()
            await self.endpoint.wait_closed()
        for d in self.devices.values():
            with contextlib.suppress(Exception):
                d.close()

    def _spawn(self, name: str, body: Callable[[float], None], hz: float) -> None:
        self._alive[name] = False
        self._tasks.append(asyncio.create_task(self._periodic(name, body, 1.0 / hz)))

    async def _periodic(self, name: str, body: Callable[[float], None], period: float) -> None:
        loop = asyncio.get_running_loop()
        nxt = loop.time()
        while True:
            try:
                body(loop.time())
            except (HalError, OSError) as exc:
                self.loop_errors += 1
                self.core.health.fault(pm.Fault.BUS, f"{name}: {exc}")
            self._alive[name] = True
            self._flush()
            nxt += period
            delay = nxt - loop.time()
            if delay < -period:  # overrun: skip missed cycles, note it in health
                self.core.health.faults |= int(pm.Fault.LOOP_OVERRUN)
                nxt = loop.time()
                delay = 0.0
            await asyncio.sleep(max(0.0, delay))

    async def _watchdog(self) -> None:
        iv = self.notifier.watchdog_interval
        assert iv is not None
        while True:
            await asyncio.sleep(iv)
            if all(self._alive.values()):
                self.notifier.watchdog()
                for k in self._alive:
                    self._alive[k] = False

    # ------------------------------------------------------------------ loops
    def _node_mag_loop(self, now: float) -> None:
        core = self.core
        assert isinstance(core, NodeCore)
        try:
            b = self.devices["magnetometer"].read()
        except (HalError, OSError) as exc:
            core.on_magnetometer_error(exc)
            return
        core.on_magnetometers(now, np.asarray(b, dtype=np.float64))

    def _node_imu_loop(self, now: float) -> None:
        core = self.core
        assert isinstance(core, NodeCore)
        try:
            s = self.devices["imu"].read()
        except (HalError, OSError) as exc:
            core.on_imu_error(exc)
            return
        core.on_imu(now, s.accel, s.gyro)

    def _strut_sense_loop(self, now: float) -> None:
        core = self.core
        assert isinstance(core, StrutCore)
        try:
            enc = self.devices["wheels"].read_encoders()
            core.on_encoders(now, np.asarray(enc, dtype=np.float64))
        except (HalError, OSError) as exc:
            core.on_error(pm.Fault.ENCODER, exc)
        try:
            s = self.devices["imu"].read()
        except (HalError, OSError) as exc:
            core.on_error(pm.Fault.IMU, exc)
            return
        core.on_imu(now, s.accel, s.gyro)

    def _strut_act_loop(self, now: float) -> None:
        core = self.core
        assert isinstance(core, StrutCore)
        for side, h in core.lifter_targets(now).items():
            try:
                self.devices["lifter"].set_target(side, h)
            except (HalError, OSError) as exc:
                core.on_error(pm.Fault.LIFTER, exc)
        for side, (wl, wr) in core.wheel_targets(now).items():
            try:
                self.devices["wheels"].set_speeds(Side(side), wl, wr)
            except (HalError, OSError) as exc:
                core.on_error(pm.Fault.MOTOR, exc)

    def _tick_loop(self, now: float) -> None:
        self.core.tick(now)

    # ------------------------------------------------------------------ network
    def _addr_of(self, dst: pm.ModuleId) -> Addr | None:
        if dst.kind == pm.ModuleKind.COORDINATOR:
            return self.coordinator_addr
        assert self.endpoint is not None
        return self.endpoint.link.peer_addr(dst) or self.peers.get(dst)

    def _flush(self) -> None:
        ep = self.endpoint
        if ep is None or ep.closing:
            self.core.drain()
            return
        for dst, msg in self.core.drain():
            addr = self._addr_of(dst)
            if addr is None:
                self.unroutable += 1
                continue
            try:
                ep.send(msg, addr, dst)
            except ValueError:  # too large, or a duplicate pending command id
                self.unroutable += 1

    def _on_event(self, ev: Any) -> None:
        if not isinstance(ev, Received):
            return
        if ev.src.kind == pm.ModuleKind.COORDINATOR:
            self.coordinator_addr = ev.addr
        ack = self.core.on_message(self.now, ev.src, ev.message)
        if ack is not None and isinstance(ev.message, pm.Command) and self.endpoint is not None:
            self.endpoint.ack(ev, ack.status, ack.detail)
        self._flush()

    def stats(self) -> dict[str, Any]:
        d = self.endpoint.stats() if self.endpoint is not None else {}
        d["unroutable"] = self.unroutable
        d["loop_errors"] = self.loop_errors
        return d


def wall_epoch() -> int:
    import time

    return math.floor(time.time()) & 0xFFFFFFFF
