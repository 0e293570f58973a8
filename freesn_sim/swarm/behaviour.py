"""``freesn swarm --behaviour NAME``: the operator starts a library behaviour (Sec. V-B, Fig. 11)
on the identified swarm and the swarm reports how it went.

The operator (:class:`~freesn_sim.swarm.operator.Operator`, a signed CLIENT endpoint, as
``freesn behave`` is) sends ``Behave START NAME`` to the coordinator once the swarm is
identified and fused; the coordinator's :class:`~freesn_coordinator.behave.BehaviourRunner`
maps it onto the live topology and runs it through the agents.  Which mapping: the operator
stands in for a person who looks at the structure; it picks the mapping that binds the
behaviour's nodes, in file order, to the scenario's node ids in increasing order (the shipped
``fig17`` / ``fig18`` scenarios and behaviours are written that way), else the first.

:meth:`BehaviourDriver.results` gives the outcome (phase and detail as the coordinator reports
them), per-step times, the configuration changes the world made and how long the coordinator
took to identify each (from the swarm's :class:`~freesn_sim.swarm.motions.ChangeLog`), and the
structure's centre-of-mass travel (m, W; Table I masses), and the fused poses' errors against
the truth while it runs (sampled every ``pose_every_s``; see :meth:`BehaviourDriver.pose_summary`)
next to the figure at the start, when the structure stood identified and still.

Which truth: the world's *now*, when the sample is taken — what a controller or an operator
using the fused poses at that moment gets wrong.  An estimate is as old as the last fusion
(each sample records that age), so the coordinator fuses at the struts' report rate while a
behaviour runs (:meth:`~freesn_coordinator.core.CoordinatorCore.fusion_period`); judging it
against the truth at its own time instead would hide that lag.  The summary splits the errors
by behaviour step and by module, to tell a lagging estimate from one strut's drifting one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from protocol import messages as pm

from . import metrics
from .operator import Operator

__all__ = ["BehaviourDriver", "PoseSample", "centre_of_mass"]


@dataclass(frozen=True)
class PoseSample:
    """The fused poses' errors against the truth at one moment of a behaviour."""

    t: float  #: s since the swarm started
    position_rms_mm: float  #: RMS over the modules compared
    orientation_rms_deg: float
    step: int | None  #: the behaviour step running (0-based), None before the run
    age_s: float | None  #: how long ago the estimate compared was fused (s)
    #: module (``"n<id>"`` / ``"s<id>"``) -> (position error mm, orientation error deg)
    modules: dict[str, tuple[float, float]] = field(default_factory=dict)


def _rms(x: Any) -> float:
    return round(float(np.sqrt(np.mean(np.square(x)))), 3)


def centre_of_mass(world: Any) -> list[float]:
    """``[x, y, z]`` m: the structure's centre of mass in W (Table I masses)."""
    spec = world.spec
    p = [spec.node_mass * world.node_position(n) for n in world.node_ids]
    p += [spec.strut_mass * world.strut_position(s) for s in world.strut_ids]
    total = spec.node_mass * len(world.node_ids) + spec.strut_mass * len(world.strut_ids)
    return [float(x) for x in np.sum(p, axis=0) / total]


class BehaviourDriver:
    """Starts behaviour ``name`` on ``swarm`` (a :class:`~freesn_sim.swarm.launcher.Swarm`) and
    follows it; :meth:`poll` says whether it is still running."""

    def __init__(self, swarm: Any, name: str) -> None:
        self.swarm = swarm
        self.name = name
        self.operator: Operator | None = None
        self.command_id: int | None = None
        self.mapping_index = 0
        self.mappings = 0
        self.t_sent = 0.0
        self.t_started: float | None = None
        self.t_ended: float | None = None
        self.com_start: list[float] = []
        self.com_end: list[float] = []
        self.phase = "NOT STARTED"
        self.detail = ""
        self.pose_every_s = 0.5
        #: the fused poses' errors while running, every :attr:`pose_every_s` s
        self.pose_samples: list[PoseSample] = []
        self.pose_start: tuple[float | None, float | None] = (None, None)
        self._next_pose = 0.0

    def _address_of(self, m: pm.ModuleId) -> tuple[str, int]:
        sw = self.swarm
        if m == pm.ModuleId.coordinator():
            host, port = sw.coordinator.endpoint.local_addr[:2]
            return (str(host), int(port))
        ep = sw.agents[m].endpoint
        assert ep is not None
        host, port = ep.local_addr[:2]
        return (str(host), int(port))

    def _choose_mapping(self) -> int:
        core = self.swarm.coordinator.core
        runner = core.behave
        b = runner.library.get(self.name)
        maps: list[Any] = next(
            (m for bb, m in runner.matching(core.topology) if bb.name == self.name), []
        )
        self.mappings = len(maps)
        if b is None:
            return 0
        want = sorted(self.swarm.world.node_ids)[: len(b.nodes)]
        for i, m in enumerate(maps):
            if [m.nodes[n] for n in b.nodes] == want:
                return i
        return 0

    async def start(self, now: float) -> None:
        """Send ``Behave START`` from a signed operator endpoint."""
        self.operator = Operator(
            self.swarm.key, self._address_of, num=8, transport=self.swarm.client_transport
        )
        await self.operator.start()
        self.mapping_index = self._choose_mapping()
        msg = pm.Behave(0, pm.BehaveAction.START, self.name, self.mapping_index)
        self.command_id = self.operator.command(now, pm.ModuleId.coordinator(), msg)
        self.t_sent = now
        self.com_start = centre_of_mass(self.swarm.world)
        prms, arms, _n = self._pose_errors()
        self.pose_start = (prms, arms)
        self.phase = "SENT"

    def poll(self, now: float) -> bool:
        """Whether the behaviour is (about to be) running; records its end."""
        if self.t_ended is not None or self.operator is None:
            return False
        ack = self.operator.acks.get(self.command_id or -1)
        if ack is not None and ack.status != "OK":
            self.phase, self.detail = f"REFUSED ({ack.status})", ack.detail
            self._end(now)
            return False
        run = self.swarm.coordinator.core.behave.run
        if run is None or run.behaviour.name != self.name:
            if now - self.t_sent > 10.0:
                self.phase, self.detail = "NOT STARTED", "no run 10 s after Behave"
                self._end(now)
                return False
            return True
        if self.t_started is None:
            self.t_started = run.started
        self.phase, self.detail = run.phase.name, run.detail
        if now >= self._next_pose:
            self._next_pose = now + self.pose_every_s
            self._sample(now, run.sequencer.step)
        if run.phase is pm.BehaviourPhase.RUNNING:
            return True
        self._end(now)
        return False

    def _pose_errors(self) -> tuple[float | None, float | None, int]:
        return metrics.pose_errors(self.swarm.world, self.swarm.coordinator.core.estimate)

    def _sample(self, now: float, step: int | None) -> None:
        core = self.swarm.coordinator.core
        errs = metrics.module_pose_errors(self.swarm.world, core.estimate)
        if not errs:
            return
        e = np.array(list(errs.values()))  # (modules, 2): m, rad
        fused_at = getattr(core, "fused_at", None)
        self.pose_samples.append(
            PoseSample(
                t=now - self.swarm.t_start,
                position_rms_mm=float(np.sqrt(np.mean(e[:, 0] ** 2))) * 1e3,
                orientation_rms_deg=float(np.degrees(np.sqrt(np.mean(e[:, 1] ** 2)))),
                step=step,
                age_s=None if fused_at is None else now - fused_at,
                modules={k: (1e3 * p, float(np.degrees(a))) for k, (p, a) in errs.items()},
            )
        )

    def _step_kinds(self, step: int) -> list[str]:
        run = self.swarm.coordinator.core.behave.run
        if run is None or run.behaviour.name != self.name:
            return []
        steps = run.behaviour.steps()
        return sorted({t.kind for t in steps[step]}) if 0 <= step < len(steps) else []

    def pose_summary(self) -> dict[str, Any]:
        """The fused poses while the behaviour ran: samples, RMS over the samples of the
        per-sample position (mm) / orientation (deg) RMS, the median and the worst sample, the
        figures at the start (identified, standing still) and the ratio to it, the estimates'
        age (s), and the same RMS by behaviour step (with the step's task kinds) and by module
        (worst position first)."""
        samples = self.pose_samples
        if not samples:
            return {"samples": 0}
        pos = np.array([x.position_rms_mm for x in samples])
        ang = np.array([x.orientation_rms_deg for x in samples])
        ages = np.array([x.age_s for x in samples if x.age_s is not None])
        by_step = []
        for k in sorted({x.step for x in samples if x.step is not None}):
            p = [x.position_rms_mm for x in samples if x.step == k]
            a = [x.orientation_rms_deg for x in samples if x.step == k]
            by_step.append({
                "step": k,
                "kinds": self._step_kinds(k),
                "samples": len(p),
                "position_rms_mm": _rms(p),
                "orientation_rms_deg": _rms(a),
            })  # fmt: skip
        per: dict[str, list[tuple[float, float]]] = {}
        for x in samples:
            for m, pa in x.modules.items():
                per.setdefault(m, []).append(pa)
        modules = {
            m: {
                "position_rms_mm": _rms([p for p, _a in v]),
                "position_max_mm": round(max(p for p, _a in v), 3),
                "orientation_rms_deg": _rms([a for _p, a in v]),
            }
            for m, v in sorted(
                per.items(), key=lambda kv: -float(np.mean([p**2 for p, _ in kv[1]]))
            )
        }
        prms = _rms(pos)
        start = self.pose_start[0]
        return {
            "samples": len(pos),
            "every_s": self.pose_every_s,
            "against": "truth at the sample time",
            "position_rms_mm": prms,
            "position_median_mm": round(float(np.median(pos)), 3),
            "position_max_mm": round(float(pos.max()), 3),
            "orientation_rms_deg": _rms(ang),
            "orientation_median_deg": round(float(np.median(ang)), 3),
            "orientation_max_deg": round(float(ang.max()), 3),
            "start_position_rms_mm": start,
            "start_orientation_rms_deg": self.pose_start[1],
            "position_rms_over_start": round(prms / start, 3) if start else None,
            "estimate_age_mean_s": round(float(ages.mean()), 4) if ages.size else None,
            "estimate_age_max_s": round(float(ages.max()), 4) if ages.size else None,
            "by_step": by_step,
            "modules": modules,
        }

    def _end(self, now: float) -> None:
        self.t_ended = now
        self.com_end = centre_of_mass(self.swarm.world)

    def results(self, changes: Any) -> dict[str, Any]:
        """The JSON block of ``freesn swarm --behaviour`` (see the module docstring)."""
        run = self.swarm.coordinator.core.behave.run
        t0 = self.swarm.t_start
        steps = []
        if run is not None and run.behaviour.name == self.name:
            for k, (a, b) in enumerate(run.step_times):
                steps.append({
                    "index": k,
                    "start_s": round(a - t0, 3),
                    "duration_s": None if b is None else round(b - a, 3),
                })  # fmt: skip
        com_end = self.com_end or centre_of_mass(self.swarm.world)
        travel = [b - a for a, b in zip(self.com_start, com_end, strict=True)]
        start = self.t_started if self.t_started is not None else self.t_sent
        changes_in = [c.as_dict() for c in changes.changes if self.t_sent - t0 <= c.t]
        return {
            "name": self.name,
            "phase": self.phase,
            "detail": self.detail,
            "mapping": self.mapping_index,
            "mappings": self.mappings,
            "started_at_s": round(start - t0, 3),
            "took_s": None if self.t_ended is None else round(self.t_ended - start, 3),
            "steps": steps,
            "changes": changes_in,
            "changes_identified": sum(1 for c in changes_in if c["identified_after_s"] is not None),
            "com_start_m": self.com_start,
            "com_end_m": com_end,
            "com_travel_m": travel,
            "com_travel_horizontal_m": float(np.hypot(travel[0], travel[1])) if travel else None,
            "poses_during": self.pose_summary(),
        }

    async def close(self) -> None:
        if self.operator is not None:
            await self.operator.close()
