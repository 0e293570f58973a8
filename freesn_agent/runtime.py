"""The agent service: one module (node or strut) around its sans-IO core.

:class:`AgentRuntime` builds the core (:class:`~freesn_agent.node.NodeCore` /
:class:`~freesn_agent.strut.StrutCore`) and the HAL devices, and declares its loops and handlers
to the shared asyncio shell (:class:`~freesn_agent.service.ServiceShell`: loop pacing, UDP
endpoint, outbox flush, systemd notify/watchdog, signals, lifecycle):

* loops: node — magnetometers + localizer at ``localizer_hz``, IMU + node filter at
  ``filter_hz``; strut — IMU + encoders + strut filter at ``filter_hz``, lifter/wheel outputs at
  ``report_hz``; both — core ``tick`` (reports, heartbeats), 10 Hz on a node, ``report_hz`` on a
  strut;
* a HAL error (``HalError``/``OSError``) is counted in the core's health and the device is read
  again on the next cycle; it never ends a loop.  One that escapes a loop body is counted in
  ``loop_errors`` and recorded as a ``BUS`` fault; an overrun sets ``LOOP_OVERRUN`` and skips the
  missed cycles;
* routing: the coordinator at the address its datagrams last came from (initially
  ``cfg.coordinator``), another module at its address in the link's peer table or else in
  :attr:`AgentRuntime.peers` (the configured address book);
* commands the core answers are acked through the link.
"""

from __future__ import annotations

import contextlib
import logging
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from protocol import messages as pm
from protocol.faults import FaultConfig
from protocol.link import Event, LinkConfig, PeerDown, PeerUp, Received
from protocol.signing import SwarmKey

from .calibrate_imu import ImuCalibration, load_imu_calibration
from .config import AgentConfig
from .device_log import DeviceWatch, RateLimited
from .hal import HalContext, HalError, open_device
from .ids import Side
from .node import NodeCore
from .sdnotify import Notifier
from .service import Addr, Dest, Out, ServiceShell
from .strut import StrutCore

#: what a device read/write may raise without ending a loop
HAL_ERRORS: tuple[type[Exception], ...] = (HalError, OSError)

log = logging.getLogger("freesn.agent")


class AgentRuntime(ServiceShell):
    """Runs one agent.  ``localizer`` (nodes) defaults to the shipped ONNX model;
    ``hal_ctx.sim`` carries the simulated world for the ``sim`` backend; ``imu_calibration``
    defaults to the module's ``freesn calibrate imu`` file, if it has one."""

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
        imu_calibration: ImuCalibration | None = None,
    ) -> None:
        super().__init__(
            str(cfg.me),
            cfg.me,
            key,
            epoch,
            cfg.listen,
            faults=faults,
            notifier=notifier,
            link_config=link_config,
        )
        self.cfg = cfg
        if cfg.transport.kind != "udp":  # [transport] / --transport (SPEC.md section 1.1)
            self.transport = cfg.transport.build()
        ctx = hal_ctx or HalContext(cfg.module_id, cfg.kind)
        ctx.kind = cfg.kind
        self.devices = {
            k: open_device(k, v, ctx, f"{cfg.source}: {k}") for k, v in cfg.devices.items()
        }
        self.core: NodeCore | StrutCore
        #: gyro bias, accelerometer bias and scale (freesn calibrate imu), applied to every sample
        #: (``imu_calibration`` given: the simulated swarm's factory calibration; else the file)
        self.imu_calibration = imu_calibration or load_imu_calibration(cfg)
        self.mag_calibration: Any = None  # node: zero-field offsets (freesn calibrate node)
        self.mag_stuck: Any = None  # node: stuck-sensor detector on the magnetometer path
        if cfg.kind == "node":
            from .localizer.calibration import StuckDetector
            from .localizer.options import (
                load_calibration,
                load_localizer,
                localizer_options,
                with_pairs,
            )

            opts = localizer_options(cfg)  # [localizer] backend/refine/response/calibration
            self.mag_calibration = load_calibration(cfg, opts)
            self.mag_stuck = StuckDetector()
            if localizer is None:
                localizer = load_localizer(cfg, opts)
            localizer = with_pairs(localizer, opts)  # a given one too ([localizer] pair_refit)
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
                accel_tilt=None if self.imu_calibration is None else self.imu_calibration.tilt(),
            )
        #: the configured coordinator address: the route whenever the coordinator is not alive
        self.coordinator_configured: Addr = cfg.coordinator
        self._anchored = -1  # newest coordinator epoch heard from the configured address
        self._restored = -1  # the coordinator's epoch in the peer table loaded at start
        self._bound_at = 0.0
        self.peers: dict[pm.ModuleId, Addr] = dict(cfg.peers)
        #: one failing/recovered log state per device (and per direction for the wheels)
        self.watch: dict[str, DeviceWatch] = {}
        for k, v in cfg.devices.items():
            names = ("wheels.encoders", "wheels.motors") if k == "wheels" else (k,)
            for n in names:
                self.watch[n] = DeviceWatch(n, v, log, str(cfg.me))
        self._overruns: dict[str, RateLimited] = {}
        self._escaped = RateLimited(log)
        self._silence_logged = False
        if cfg.kind == "node":
            self._hal_loop("magnetometer", cfg.localizer_hz, self._node_mag_loop)
            self._hal_loop("imu", cfg.filter_hz, self._node_imu_loop)
            self._hal_loop("tick", 10.0, self._tick)
        else:
            self._hal_loop("imu", cfg.filter_hz, self._strut_sense_loop)
            self._hal_loop("actuators", cfg.report_hz, self._strut_act_loop)
            self._hal_loop("tick", cfg.report_hz, self._tick)

    def _hal_loop(self, name: str, hz: float, body: Callable[[float], None]) -> None:
        self._overruns[name] = RateLimited(log)
        self.every(
            name,
            hz,
            body,
            recover=HAL_ERRORS,
            on_error=self._loop_fault,
            on_overrun=lambda: self._overrun(name, hz),
        )

    def _device(self, name: str, now: float, exc: BaseException | None) -> None:
        w = self.watch.get(name)
        if w is not None:
            if exc is None:
                w.ok(now)
            else:
                w.failed(now, exc)

    # ------------------------------------------------------------------ shell hooks
    def outgoing(self) -> list[Out]:
        return self.core.drain()

    @property
    def coordinator_addr(self) -> Addr:
        """Where the coordinator is reached (SPEC.md section 1, addresses): the address its
        authentic datagrams come from -- which the link moves only on a datagram that advances
        the coordinator's counter, never on a replay -- while the coordinator is alive (heard
        within the peer timeout) *and* its current epoch was anchored at the configured
        address (heard from there, or restored from the peer table); else the configured
        address.  So a recorded datagram of the coordinator, delivered by an outsider from
        elsewhere, never redirects an agent that has not heard the coordinator at home yet (it
        booted while the coordinator was unreachable), and any other redirect lasts until the
        coordinator's next datagram or at most the peer timeout."""
        if self.endpoint is not None:
            p = self.endpoint.link.peer(self.core.coordinator)
            if (
                p is not None
                and p.alive
                and p.addr is not None
                and p.epoch in (self._anchored, self._restored)
            ):
                return p.addr
        return self.coordinator_configured

    def route(self, dst: pm.ModuleId) -> Sequence[Dest] | None:
        if dst.kind == pm.ModuleKind.COORDINATOR and not dst.is_broadcast:
            return ((dst, self.coordinator_addr),)
        assert self.endpoint is not None
        if dst.is_broadcast:
            return self.alive_copies(dst)
        addr = self.endpoint.link.peer_addr(dst) or self.peers.get(dst)
        return None if addr is None else ((dst, addr),)

    def on_received(self, now: float, ev: Received) -> pm.CommandAck | None:
        if ev.src == self.core.coordinator and ev.addr == self.coordinator_configured:
            self._anchored = max(self._anchored, ev.epoch)  # heard at home in this epoch
        return self.core.on_message(now, ev.src, ev.message)

    def _tick(self, now: float) -> None:
        """The core's tick, with the link's state in its health: the link drops by reason go in
        the heartbeats; NO_COORDINATOR while the coordinator is not heard."""
        health = self.core.health
        if self.endpoint is not None:
            link = self.endpoint.link
            health.link_drops = link.drops()
            p = link.peer(self.core.coordinator)
            silent = p is None or not p.alive
            if silent and now - self._bound_at >= link.config.peer_timeout_s:
                health.faults |= int(pm.Fault.NO_COORDINATOR)
                if not self._silence_logged:  # once per silence (PeerUp ends it)
                    self._silence_logged = True
                    log.warning(
                        "%s: no datagram from the coordinator at %s for %.1f s: is it running, "
                        "at this address, with the same swarm key?",
                        self.cfg.me,
                        ":".join(map(str, self.coordinator_addr)),
                        now - max(self._bound_at, -math.inf if p is None else p.last_seen),
                    )
        self.core.tick(now)

    def on_bound(self, now: float) -> None:
        self._bound_at = now
        if self.endpoint is not None:  # an epoch of the peer table was anchored last run
            p = self.endpoint.link.peer(self.core.coordinator)
            self._restored = -1 if p is None else p.epoch
        self.core.start(now)

    def on_closed(self) -> None:
        for d in self.devices.values():
            with contextlib.suppress(Exception):
                d.close()

    def _loop_fault(self, name: str, exc: Exception) -> None:
        self.core.health.fault(pm.Fault.BUS, f"{name}: {exc}")
        self._escaped.hit(
            self.now, "%s: loop %s: %s: %s", self.cfg.me, name, type(exc).__name__, exc
        )

    def _overrun(self, name: str = "", hz: float = 0.0) -> None:
        self.core.health.faults |= int(pm.Fault.LOOP_OVERRUN)
        lim = self._overruns.get(name)
        if lim is not None:  # overload: this agent cannot keep the loop's rate
            lim.hit(
                self.now,
                "%s: loop %s cannot keep %g Hz (overload; missed cycles skipped)",
                self.cfg.me,
                name,
                hz,
            )

    def on_link_event(self, now: float, ev: Event) -> None:
        if isinstance(ev, PeerUp) and ev.peer == self.core.coordinator:
            self._silence_logged = False
            log.info("%s: coordinator %s up", self.cfg.me, ev.peer)
        elif isinstance(ev, PeerDown) and ev.peer == self.core.coordinator:
            log.warning("%s: coordinator %s down (silent, retrying)", self.cfg.me, ev.peer)

    # ------------------------------------------------------------------ loops
    def _node_mag_loop(self, now: float) -> None:
        core = self.core
        assert isinstance(core, NodeCore)
        try:
            b = self.devices["magnetometer"].read()
        except HAL_ERRORS as exc:
            core.on_magnetometer_error(exc)
            self._device("magnetometer", now, exc)
            return
        self._device("magnetometer", now, None)
        b = np.asarray(b, dtype=np.float64)
        if self.mag_calibration is not None:  # offsets removed, flagged sensors masked (NaN)
            b = self.mag_calibration.apply(b)
        if self.mag_stuck is not None:  # a chip repeating its reading is masked (NaN)
            b = self.mag_stuck.apply(b)
        core.on_magnetometers(now, b)

    def _imu_sample(self, s: Any) -> tuple[Any, Any]:
        """``(accel m/s², gyro rad/s)`` of one IMU sample, calibrated when a file was loaded."""
        cal = self.imu_calibration
        if cal is None:
            return s.accel, s.gyro
        return cal.accel(s.accel), cal.gyro(s.gyro)

    def _node_imu_loop(self, now: float) -> None:
        core = self.core
        assert isinstance(core, NodeCore)
        try:
            s = self.devices["imu"].read()
        except HAL_ERRORS as exc:
            core.on_imu_error(exc)
            self._device("imu", now, exc)
            return
        self._device("imu", now, None)
        core.on_imu(now, *self._imu_sample(s))

    def _strut_sense_loop(self, now: float) -> None:
        core = self.core
        assert isinstance(core, StrutCore)
        try:
            enc = self.devices["wheels"].read_encoders()
        except HAL_ERRORS as exc:
            core.on_error(pm.Fault.ENCODER, exc)
            self._device("wheels.encoders", now, exc)
        else:
            self._device("wheels.encoders", now, None)
            core.on_encoders(now, np.asarray(enc, dtype=np.float64))
        try:
            s = self.devices["imu"].read()
        except HAL_ERRORS as exc:
            core.on_error(pm.Fault.IMU, exc)
            self._device("imu", now, exc)
            return
        self._device("imu", now, None)
        core.on_imu(now, *self._imu_sample(s))

    def _strut_act_loop(self, now: float) -> None:
        core = self.core
        assert isinstance(core, StrutCore)
        for side, h in core.lifter_targets(now).items():
            try:
                self.devices["lifter"].set_target(side, h)
            except HAL_ERRORS as exc:
                core.on_error(pm.Fault.LIFTER, exc)
                self._device("lifter", now, exc)
            else:
                self._device("lifter", now, None)
        for side, (wl, wr) in core.wheel_targets(now).items():
            try:
                self.devices["wheels"].set_speeds(Side(side), wl, wr)
            except HAL_ERRORS as exc:
                core.on_error(pm.Fault.MOTOR, exc)
                self._device("wheels.motors", now, exc)
            else:
                self._device("wheels.motors", now, None)


def wall_epoch() -> int:
    import time

    return math.floor(time.time()) & 0xFFFFFFFF
