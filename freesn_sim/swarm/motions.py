"""A scenario's motions in the fake swarm, and the configuration changes they make.

:func:`run_motions` plays a scenario's ``[[motions]]`` (:class:`freesn_sim.scenario.Motion`) once
the swarm is identified: what is a *command* goes to the strut's real agent through the
:class:`~freesn_sim.swarm.operator.Operator` (``vehicle`` → ``VehicleTarget`` per waypoint,
``magnet`` → ``MagnetHeight``), what is *external* is done to the world (``remove``: a person pulls
the strut off both nodes and carries it 1 m away; ``replace``: puts it back where it was).  A run
of consecutive ``vehicle`` motions drives its vehicles together (each its own waypoints, in
lockstep, as the evaluations do); every other kind waits for what came before it.

:class:`ChangeLog` watches the world's connections and the coordinator's topology: one entry per
configuration change (a connector that attached or detached) with the time the coordinator got
it right (``identified_after_s``), and when the fused poses were back within twice their static
error (``poses_recovered_after_s``).
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from freesn_agent import quat
from freesn_agent.ids import Side
from protocol import messages as pm

from . import metrics

#: how far a person carries a removed strut (m, straight up): out of every node's field
CARRY_AWAY_M = 1.0


@dataclass
class Change:
    """One connector that attached (``node``) or detached (from ``node``) at simulated ``t``
    (seconds since the swarm started)."""

    t: float
    kind: str  # "attach" | "detach"
    strut: int
    side: Side
    node: int
    identified_after_s: float | None = None
    poses_recovered_after_s: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "t_s": round(self.t, 3),
            "kind": self.kind,
            "strut": self.strut,
            "side": self.side.name.lower(),
            "node": self.node,
            "identified_after_s": _r(self.identified_after_s),
            "poses_recovered_after_s": _r(self.poses_recovered_after_s),
        }


def _r(x: float | None) -> float | None:
    return None if x is None else round(x, 3)


@dataclass
class ChangeLog:
    """Configuration changes of the world and when the coordinator followed them."""

    changes: list[Change] = field(default_factory=list)
    #: position RMS (mm) of the fused poses just before the first change (the static figure)
    static_position_rms_mm: float | None = None
    _last: metrics.Topology | None = None
    _rms: list[tuple[float, float]] = field(default_factory=list)

    def poll(self, t: float, world: Any, core: Any) -> None:
        """Record changes since the last poll; update who is identified; poses (every poll)."""
        now = metrics.truth(world)
        if self._last is not None:
            for key, node in now.items():
                old = self._last.get(key)
                if node == old:
                    continue
                sid, side = key
                if old is not None:
                    self.changes.append(Change(t, "detach", sid, side, old))
                if node is not None:
                    self.changes.append(Change(t, "attach", sid, side, node))
        self._last = now
        prms, _arms, _n = metrics.pose_errors(world, core.estimate)
        if prms is not None:
            self._rms.append((t, prms))
            del self._rms[:-50]
            if not self.changes:
                # the static figure: the median of the recent polls (robust to one odd fusion)
                self.static_position_rms_mm = float(np.median([r for _, r in self._rms[-20:]]))
        got = metrics.identified_map(world, core)
        settled = all(got[k] == now[k] for k in now)
        for c in self.changes:
            key = (c.strut, c.side)
            # right for this connector, and (for an attach) still the truth now
            if (
                c.identified_after_s is None
                and got.get(key) == now.get(key)
                and (c.kind == "attach") == (now.get(key) == c.node)
            ):
                c.identified_after_s = t - c.t
            if (
                c.identified_after_s is not None
                and c.poses_recovered_after_s is None
                and settled
                and prms is not None
                and self.static_position_rms_mm is not None
                and prms <= 2.0 * self.static_position_rms_mm
            ):
                c.poses_recovered_after_s = t - c.t

    def as_list(self) -> list[dict[str, Any]]:
        return [c.as_dict() for c in self.changes]


def phantom_edges(world: Any, core: Any) -> list[str]:
    """Edges the coordinator believes that the truth does not have: ``"strut:side->node"``
    (a strut the world does not have counts too)."""
    truth = metrics.truth(world)
    return sorted(
        f"{sid}:{side.name.lower()}->{e.node}"
        for (sid, side), e in core.edges.items()
        if truth.get((sid, side)) != e.node
    )


def toward(world: Any, node: int, other: int) -> tuple[float, float, float]:
    """The unit vector from ``node``'s centre towards ``other``'s, in ``node``'s H frame."""
    d = world.node_position(other) - world.node_position(node)
    h = quat.rotate(quat.conj(world.q_w_h(node)), d / np.linalg.norm(d))
    return float(h[0]), float(h[1]), float(h[2])


@dataclass
class MotionRecord:
    name: str
    kind: str
    start_s: float
    end_s: float | None = None
    commands: int = 0
    refused: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "kind": self.kind,
            "start_s": round(self.start_s, 3),
            "end_s": _r(self.end_s),
            "commands": self.commands,
            "refused": self.refused,
        }


class MotionPlayer:
    """Plays a scenario's motions on a running :class:`~freesn_sim.swarm.launcher.Swarm`."""

    def __init__(self, swarm: Any, operator: Any, t0: float) -> None:
        self.swarm = swarm
        self.operator = operator
        self.t0 = t0  # the swarm's start (loop time)
        self.records: list[MotionRecord] = []
        self._removed: dict[int, tuple[Any, Any, dict[Side, int | None]]] = {}
        self._cids: list[tuple[MotionRecord, int]] = []

    def _now(self) -> float:
        return asyncio.get_running_loop().time()

    def _send(self, rec: MotionRecord, strut: int, msg: pm.Command) -> None:
        cid = self.operator.command(self._now(), pm.ModuleId.strut(strut), msg)
        rec.commands += 1
        self._cids.append((rec, cid))

    async def run(self, motions: list[Any]) -> None:
        """Play ``motions`` in order (consecutive vehicles together)."""
        k = 0
        while k < len(motions):
            batch = [motions[k]]
            if motions[k].kind == "vehicle":
                while k + len(batch) < len(motions) and motions[k + len(batch)].kind == "vehicle":
                    batch.append(motions[k + len(batch)])
            k += len(batch)
            recs = [MotionRecord(m.name, m.kind, self._now() - self.t0) for m in batch]
            self.records += recs
            if batch[0].kind == "vehicle":
                await self._vehicles(batch, recs)
            else:
                await self._one(batch[0], recs[0])
            for rec in recs:
                rec.end_s = self._now() - self.t0
            wait = max(m.wait_s for m in batch)
            if wait > 0:
                await asyncio.sleep(wait)
        self._collect_refusals()

    def _collect_refusals(self) -> None:
        for rec, cid in self._cids:
            out = self.operator.acks.get(cid)
            if out is not None and out.status != "OK":
                rec.refused.append(f"command {cid}: {out.status} {out.detail}".strip())

    async def _vehicles(self, batch: list[Any], recs: list[MotionRecord]) -> None:
        w = self.swarm.world
        plans = []
        for m in batch:
            wps = (
                np.array([toward(w, m.node, m.toward_node)])
                if m.toward_node is not None
                else np.asarray(m.waypoints)
            )
            plans.append(wps)
        steps = max(len(p) for p in plans)
        dwell = max(m.dwell_s for m in batch)
        for j in range(steps):
            for m, rec, wps in zip(batch, recs, plans, strict=True):
                if j < len(wps):
                    tgt = (float(wps[j][0]), float(wps[j][1]), float(wps[j][2]))
                    self._send(
                        rec, m.strut, pm.VehicleTarget(1, m.side, tgt, None, pm.TargetFrame.H)
                    )
            if any(m.toward_node is not None for m in batch):
                await self._until_reached(batch, plans, dwell)
            else:
                await asyncio.sleep(dwell)

    async def _until_reached(self, batch: list[Any], plans: list[Any], budget: float) -> None:
        """Until every vehicle has stopped at its target (the world's wheels at rest for 1 s
        after moving) or ``budget`` s."""
        loop = asyncio.get_running_loop()
        t_end = loop.time() + budget
        still_since: float | None = None
        moved = False
        while loop.time() < t_end:
            await asyncio.sleep(0.1)
            speeds = [
                float(np.max(np.abs(self.swarm.world.wheel_speeds(m.strut, m.side)))) for m in batch
            ]
            if max(speeds) > 1e-3:
                moved, still_since = True, None
            elif moved:
                still_since = still_since or loop.time()
                if loop.time() - still_since >= 1.0:
                    return

    async def _one(self, m: Any, rec: MotionRecord) -> None:
        w = self.swarm.world
        if m.kind == "magnet":
            self._send(rec, m.strut, pm.MagnetHeight(1, m.side, float(m.height_m)))
            # until the lifter is there (Table I: 0.87 mm/s), with a margin for retries
            span = abs(w.magnet_height(m.strut, m.side) - m.height_m)
            budget = span / w.spec.lifter_speed + 5.0
            loop = asyncio.get_running_loop()
            t_end = loop.time() + budget
            while loop.time() < t_end:
                await asyncio.sleep(0.1)
                if abs(w.magnet_height(m.strut, m.side) - m.height_m) < 1e-6:
                    break
        elif m.kind == "remove":
            was = {side: w.connection(m.strut, side) for side in Side}
            pos, q = w.strut_position(m.strut).copy(), w.q_w_s(m.strut).copy()
            for side in Side:
                w.detach(m.strut, side)
            self._removed[m.strut] = (pos, q, was)
            w.carry(m.strut, pos + np.array([0.0, 0.0, CARRY_AWAY_M]), q)
        elif m.kind == "replace":
            if m.strut not in self._removed:
                rec.refused.append(f"strut {m.strut} was not removed")
                return
            pos, q, was = self._removed.pop(m.strut)
            w.carry(m.strut, pos, q)
            for side, node in was.items():
                if node is not None:
                    try:
                        w.attach(m.strut, side, node)
                    except ValueError as exc:  # e.g. another connector took the place
                        rec.refused.append(f"{side.name.lower()} on node {node}: {exc}")
        elif m.kind == "wait":
            return
        else:  # validated by the scenario loader
            raise AssertionError(m.kind)


def time_budget(motions: list[Any], lifter_speed: float, per_change_s: float = 40.0) -> float:
    """A generous duration (s) for playing ``motions`` and re-identifying what they change:
    their own time (dwell per waypoint, a full lifter stroke per magnet move, waits) plus
    ``per_change_s`` for each motion that can change the configuration."""
    total = 0.0
    for m in motions:
        total += m.wait_s
        if m.kind == "vehicle":
            total += m.dwell_s * max(1, len(m.waypoints))
        elif m.kind == "magnet":
            total += 0.025 / lifter_speed + per_change_s
        elif m.kind in ("remove", "replace"):
            total += per_change_s
    return total
