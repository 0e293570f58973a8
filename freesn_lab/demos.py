"""The paper's two demonstrations (Sec. VII, Figs. 17–18) executed directly on the physics world.

A feasibility driver, not the runtime: it runs a library behaviour's meta-tasks
(:mod:`freesn_coordinator.library`, Sec. V-B) on a :class:`~freesn_sim.physics.PhysicsWorld`
with the world's *truth* as the state — no agents, no estimators, no protocol.  A ``vehicle`` task
goes through the runtime's own shortest-arc controller (:class:`freesn_agent.control.arc.
ArcController`, Eq. 21–26) fed with the true ``q_h_s``; a ``hinge`` task through the runtime's
hinge turn (:class:`freesn_agent.control.hinge.HingeTurn`: align ``x_V`` normal to the hinge,
then timed constant-speed wheel bursts — what ``WheelDrive`` commands carry), the hinge tasks of
one step run together as one :class:`~freesn_agent.control.hinge.HingeGang` as the coordinator's
runner runs them, on the same truth; a
``magnet`` task commands the lifter and
ends when it is there; a ``drive`` task holds raw wheel speeds for its duration; ``wait`` and
``sync`` as the sequencer has them (tasks between two ``sync`` run in parallel).  The behaviour is
mapped onto the scenario with :func:`freesn_coordinator.library.match` on the true topology; the
driver picks the mapping that binds the behaviour's names to the demo's intended modules
(:class:`Demo`), since the library maps by topology alone.

It reports, per step: simulated and CPU time, the world's events (attach / detach / tear), the
configuration (edges) after the step against the one the behaviour should have produced, the
centre of mass; and for the run: the outcome, the centre of mass travel, connectors that let go
without being asked, the largest connector-joint violation.  Section, equation and figure numbers
refer to Tu & Lam, "Configuration Identification for a Freeform Modular Self-reconfigurable Robot
– FreeSN".
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent import quat
from freesn_agent.control.arc import ArcController, ArcGains
from freesn_agent.control.hinge import HingeGains, HingeGang, HingePhase, HingeTurn
from freesn_agent.frames import tangent_basis
from freesn_agent.ids import Side
from freesn_coordinator.library import Behaviour, Mapping, Task, load_behaviour, match

from .fusion.filterbank import world_topology

F64 = NDArray[np.float64]
Edge = tuple[int, int | None, int | None]  # (strut_id, lower node, upper node)

__all__ = [
    "DEMOS",
    "Demo",
    "DemoReport",
    "StepResult",
    "centre_of_mass",
    "run_behaviour",
    "run_demo",
]

DEFAULT_GAINS = ArcGains()  # the agent's shortest-arc gains (Eq. 24/25)


@dataclass(frozen=True)
class Demo:
    """A shipped demonstration: scenario, behaviour file (in ``freesn_coordinator/behaviours``),
    the intended binding of the behaviour's node names to scenario node ids, the node each
    reconnection should capture (in the order the behaviour lowers free magnets), and the
    forward direction (W, unit) in which the centre of mass should travel."""

    scenario: str
    behaviour: str
    nodes: dict[str, int]
    attach_to: tuple[str, ...]
    forward: tuple[float, float, float] = (1.0, 0.0, 0.0)


DEMOS: dict[str, Demo] = {
    "fig18": Demo(
        scenario="fig18",
        behaviour="fig18-rolling.toml",
        nodes={"a": 1, "b": 2, "c": 3, "d": 4},
        # each roll's apex strut captures the risen rear node (freesn_lab/rolling.py)
        attach_to=("a", "b", "c", "a"),
    ),
    "fig17": Demo(
        scenario="fig17",
        behaviour="fig17-reconfigure.toml",
        nodes={"a": 1, "b": 2, "c": 3, "d": 4},
        attach_to=("c", "d"),
    ),
}


@dataclass
class StepResult:
    """One step of the behaviour: task indices and kinds, simulated start/end (s), CPU s, the
    world's events, the true edges after it and the expected ones, the centre of mass and the
    node centres (m, W)."""

    index: int
    tasks: list[str]
    t_start: float
    t_end: float
    cpu_s: float
    events: list[str]
    edges: list[Edge]
    expected: list[Edge]
    com: list[float]
    nodes: dict[int, list[float]] = field(default_factory=dict)  # node centres (m, W)
    #: smallest angle (deg) between two connectors on one node during the step (the
    #: localizer separates arrays ≥ 55° apart, Sec. III-B)
    separation_deg: float = 180.0
    ok: bool = True
    reason: str = ""

    @property
    def matches(self) -> bool:
        return self.edges == self.expected


@dataclass
class DemoReport:
    """Outcome of a run: ``outcome`` ``"done"`` / ``"failed"`` (``reason``), the steps, the
    centre of mass at the start and the end (m, W), its travel along ``forward`` (m), connectors
    that let go unasked (``unintended``), the largest joint violation (m), CPU and simulated s."""

    outcome: str
    reason: str
    steps: list[StepResult]
    com_start: list[float]
    com_end: list[float]
    com_forward: float
    unintended: list[str]
    max_violation: float
    sim_s: float
    cpu_s: float
    stats: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (per-step times, events, configuration checks, CoM travel)."""
        return {
            "outcome": self.outcome,
            "reason": self.reason,
            "com_start_m": self.com_start,
            "com_end_m": self.com_end,
            "com_forward_m": self.com_forward,
            "unintended_detaches": self.unintended,
            "max_violation_m": self.max_violation,
            "sim_s": self.sim_s,
            "cpu_s": self.cpu_s,
            "real_time_factor": self.sim_s / self.cpu_s if self.cpu_s > 0 else math.inf,
            "steps": [
                {
                    "index": s.index,
                    "tasks": s.tasks,
                    "t_start_s": s.t_start,
                    "duration_s": s.t_end - s.t_start,
                    "cpu_s": s.cpu_s,
                    "events": s.events,
                    "configuration_as_expected": s.matches,
                    "separation_deg": s.separation_deg,
                    "ok": s.ok,
                    "reason": s.reason,
                }
                for s in self.steps
            ],
            **self.stats,
        }


def centre_of_mass(world: Any) -> F64:
    """``(3,)`` m: the structure's centre of mass in W (Table I masses)."""
    spec = world.spec
    p = [spec.node_mass * world.node_position(n) for n in world.node_ids]
    p += [spec.strut_mass * world.strut_position(s) for s in world.strut_ids]
    total = spec.node_mass * len(world.node_ids) + spec.strut_mass * len(world.strut_ids)
    out: F64 = np.sum(p, axis=0) / total
    return out


def connector_separation(world: Any) -> float:
    """Smallest angle (deg) between two connectors on one node of ``world``: the directions from
    the node centre to the centres of its attached struts (the arrays' directions, Sec. III-B;
    180 with fewer than two on every node)."""
    dirs: dict[int, list[F64]] = {}
    for sid, lo, up in world.edges():
        for nid in (lo, up):
            if nid is not None:
                v = world.strut_position(sid) - world.node_position(nid)
                dirs.setdefault(nid, []).append(v / np.linalg.norm(v))
    worst = -1.0  # the largest cosine: the closest pair
    for vs in dirs.values():
        if len(vs) > 1:
            m = np.array(vs)
            c = m @ m.T
            np.fill_diagonal(c, -1.0)
            worst = max(worst, float(c.max()))
    return math.degrees(math.acos(max(-1.0, min(1.0, worst))))


def _edges(world: Any) -> list[Edge]:
    return sorted(world.edges(), key=lambda e: e[0])


def _mapping(behaviour: Behaviour, world: Any, nodes: dict[str, int] | None) -> Mapping:
    found = match(behaviour, world_topology(world).graph)
    if not found:
        raise ValueError(f"behaviour {behaviour.name!r} does not match the scenario's topology")
    if nodes is None:
        return found[0]
    for m in found:
        if dict(m.nodes) == nodes:
            return m
    raise ValueError(f"no mapping of {behaviour.name!r} binds its nodes as {nodes}")


class _Running:
    """Per-task execution state of one step (a ``hinge`` task: its :class:`HingeTurn` and the
    wheel bursts it started, side → (left, right, until))."""

    def __init__(self, task: Task, strut_id: int, side: Side, gains: ArcGains, spec: Any):
        self.task = task
        self.strut_id = strut_id
        self.side = side
        self.arc = ArcController(gains, spec)
        self.hinge: HingeTurn | None = None
        self.bursts: dict[Side, tuple[float, float, float]] = {}
        self.node: int | None = None  # a ``connect`` task's node id
        self.done = False


def _heading_vector(target: tuple[float, ...], heading: float) -> F64:
    """Desired vehicle x axis at ``target`` for ``heading`` (rad, ``frames.tangent_basis``)."""
    e1, e2 = tangent_basis(np.asarray(target, dtype=np.float64))
    out: F64 = math.cos(heading) * e1 + math.sin(heading) * e2
    return out


def run_behaviour(
    world: Any,
    behaviour: Behaviour,
    *,
    nodes: dict[str, int] | None = None,
    attach_to: tuple[str, ...] = (),
    forward: tuple[float, float, float] = (1.0, 0.0, 0.0),
    dt: float = 0.02,
    gains: ArcGains = DEFAULT_GAINS,
    settle_s: float = 1.0,
    max_steps: int | None = None,
) -> DemoReport:
    """Execute ``behaviour`` on ``world`` (a physics or kinematic world) with truth as the
    state; ``dt`` (s) is the control and world step.  ``nodes`` picks the mapping (behaviour node
    name → node id); ``attach_to`` names, in order, the node each free magnet the behaviour lowers
    should capture (for the expected configuration).  The structure first settles ``settle_s``;
    ``max_steps`` stops after that many steps (a partial run still reports ``"done"``)."""
    cpu0 = time.process_time()
    mapping = _mapping(behaviour, world, nodes)
    spec = world.spec
    for _ in range(max(0, round(settle_s / dt))):
        world.step(dt)
    fwd = np.asarray(forward, dtype=np.float64)
    com0 = centre_of_mass(world)
    t0 = world.time
    expected = _edges(world)
    attach_queue = [mapping.nodes[n] for n in attach_to]
    asked: set[tuple[int, Side]] = set()  # connectors the behaviour raised (may detach)
    unintended: list[str] = []
    steps: list[StepResult] = []
    outcome, why = "done", ""
    for k, tasks in enumerate(behaviour.steps()[:max_steps]):
        c0, s0 = time.process_time(), world.time
        running = []
        for t in tasks:
            if t.kind == "wait":
                continue
            assert t.strut is not None and t.side is not None
            sid, _ = mapping.struts[t.strut]
            run = _Running(t, sid, mapping.actual_side(t.strut, t.side), gains, spec)
            if t.kind == "connect":
                run.node = mapping.nodes[str(t.params["node"])]
            running.append(run)
        duration = max(
            [t.params["seconds"] for t in tasks if t.kind == "wait"]
            + [t.params["duration_s"] for t in tasks if t.kind == "drive"]
            + [0.0]
        )
        timeout = max(
            [float(t.params["timeout_s"]) for t in tasks if "timeout_s" in t.params]
            or [behaviour.step_timeout_s]
        )
        expected = _expect(world, running, expected, attach_queue, asked)
        events: list[str] = []
        ok, reason = True, ""
        separation = connector_separation(world)
        gang: list[HingeGang] = []
        while True:
            elapsed = world.time - s0
            if all(r.done for r in running) and elapsed >= duration - 1e-9:
                break
            if elapsed > timeout:
                ok = False
                pending = [r.task.index for r in running if not r.done]
                reason = f"step {k} timed out waiting for tasks {pending}"
                break
            try:
                _control(world, running, elapsed)
                _hinges(world, running, gang)
            except _TaskFailed as exc:
                ok, reason = False, f"step {k}: {exc}"
                break
            rep = world.step(dt)
            separation = min(separation, connector_separation(world))
            for e in rep.events:
                events.append(e)
                kind, s, sd = e.split()[:3]
                key = (int(s), Side.LOWER if sd == "lower" else Side.UPPER)
                if kind in ("detach", "tear") and key not in asked:
                    unintended.append(f"t={world.time:.2f} s: {e}")
        for r in running:
            for side in (r.side, r.side.other) if r.task.kind == "hinge" else (r.side,):
                if world.connection(r.strut_id, side) is not None:
                    world.set_wheel_speeds(r.strut_id, side, 0.0, 0.0)
        res = StepResult(
            index=k,
            tasks=[f"{t.index}:{t.kind}" for t in tasks],
            t_start=s0 - t0,
            t_end=world.time - t0,
            cpu_s=time.process_time() - c0,
            events=events,
            edges=_edges(world),
            expected=expected,
            com=[float(x) for x in centre_of_mass(world)],
            nodes={n: [float(x) for x in world.node_position(n)] for n in world.node_ids},
            separation_deg=separation,
            ok=ok,
            reason=reason,
        )
        if ok and not res.matches:
            res.ok, res.reason = (
                False,
                f"step {k}: configuration {res.edges} != expected {expected}",
            )
        steps.append(res)
        if not res.ok:
            outcome, why = "failed", res.reason
            break
    com1 = centre_of_mass(world)
    stats = world.stats() if hasattr(world, "stats") else {}
    return DemoReport(
        outcome=outcome,
        reason=why,
        steps=steps,
        com_start=[float(x) for x in com0],
        com_end=[float(x) for x in com1],
        com_forward=float((com1 - com0) @ fwd),
        unintended=unintended,
        max_violation=float(getattr(world, "max_violation", None) or world.closure_residual()),
        sim_s=world.time - t0,
        cpu_s=time.process_time() - cpu0,
        stats=stats,
    )


def _expect(
    world: Any,
    running: list[_Running],
    expected: list[Edge],
    attach_queue: list[int],
    asked: set[tuple[int, Side]],
) -> list[Edge]:
    """The configuration this step should leave: a magnet raised to the release height on an
    attached connector detaches it; one lowered to the capture height on a free connector
    attaches it to the next node of ``attach_queue``."""
    conn = {(s, Side.LOWER): lo for s, lo, _ in expected} | {
        (s, Side.UPPER): up for s, _, up in expected
    }
    for r in running:
        if r.task.kind != "magnet":
            continue
        key = (r.strut_id, r.side)
        h = float(r.task.params["height_m"])
        if conn[key] is not None and h >= world.detach_height:
            conn[key] = None
            asked.add(key)
        elif conn[key] is None and h <= world.attach_height and attach_queue:
            conn[key] = attach_queue.pop(0)
    return sorted((s, conn[(s, Side.LOWER)], conn[(s, Side.UPPER)]) for s, _, _ in expected)


class _TaskFailed(RuntimeError):
    """A task gave up (the step fails with its message)."""


def _q_vehicle(world: Any, r: _Running) -> F64:
    """True ``q_h_s`` (or ``q_n_s`` for frame N) of the strut w.r.t. the node under ``r``'s side."""
    nid = world.connection(r.strut_id, r.side)
    if nid is None:
        raise _TaskFailed(f"task {r.task.index}: strut {r.strut_id} {r.side.name} is free")
    if r.task.params["frame"] == "N":
        out: F64 = quat.mul(quat.conj(world.q_w_n(nid)), world.q_w_s(r.strut_id))
        return out
    out = world.q_h_s(r.strut_id, nid)
    return out


def _control(world: Any, running: list[_Running], elapsed: float) -> None:
    """One control tick: arc controllers on truth, lifter commands, raw drives."""
    for r in running:
        t, p = r.task, r.task.params
        if t.kind in ("connect", "disconnect"):  # the configuration change, seen in the truth
            r.done = world.connection(r.strut_id, r.side) == r.node
        elif t.kind == "magnet":
            world.set_magnet_height(r.strut_id, r.side, float(p["height_m"]))
            r.done = abs(world.magnet_height(r.strut_id, r.side) - float(p["height_m"])) < 1e-7
        elif t.kind == "drive":
            on = elapsed < float(p["duration_s"])
            wl, wr = (float(p["left_rad_s"]), float(p["right_rad_s"])) if on else (0.0, 0.0)
            if world.connection(r.strut_id, r.side) is not None:
                world.set_wheel_speeds(r.strut_id, r.side, wl, wr)
            r.done = True
        elif t.kind == "hinge":
            pass  # the step's hinge gang, below
        elif t.kind == "vehicle" and not r.done:
            q = _q_vehicle(world, r)
            tgt = p["target"]
            hv = _heading_vector(tgt, p["heading"]) if "heading" in p else None
            cmd = r.arc.command(q, tgt, r.side, hv)
            if cmd.done:
                r.done = True
                world.set_wheel_speeds(r.strut_id, r.side, 0.0, 0.0)
            else:
                world.set_wheel_speeds(r.strut_id, r.side, cmd.wheel_left, cmd.wheel_right)


def _hinges(world: Any, running: list[_Running], gang: list[HingeGang]) -> None:
    """The step's ``hinge`` tasks as one :class:`HingeGang` (members whose far side holds the
    same node share one remaining angle), on the true ``q_h_s``; ``gang``: its one-element
    holder, made at the first call."""
    runs = [r for r in running if r.task.kind == "hinge"]
    if not runs or all(r.done for r in runs):
        return
    qs = [_q_vehicle(world, r) for r in runs]
    if not gang:
        turns = []
        for r in runs:
            p = r.task.params
            other = world.connection(r.strut_id, r.side.other) is not None
            r.hinge = HingeTurn(
                r.side,
                p["axis"],
                p.get("target"),
                angle=p.get("angle"),
                other_attached=other,
                gains=HingeGains(rate=p.get("rate", HingeGains.rate)),
                tip_max=p.get("tip_max"),
            )
            turns.append(r.hinge)
        bodies = [world.connection(r.strut_id, r.side.other) for r in runs]
        gang.append(HingeGang(turns, bodies))
    g = gang[0]
    now = world.time
    nodes = [world.q_w_n(world.connection(r.strut_id, r.side)) for r in runs]
    for k, b in g.poll(now, list(qs), nodes):
        runs[k].bursts[b.side] = (b.left, b.right, now + b.duration)
    for r in runs:
        for side, (wl, wr, until) in list(r.bursts.items()):
            if now + 1e-9 >= until:
                wl, wr = 0.0, 0.0
                del r.bursts[side]
            if world.connection(r.strut_id, side) is not None:
                world.set_wheel_speeds(r.strut_id, side, wl, wr)
    if g.phase is HingePhase.FAILED or (g.done and not any(r.bursts for r in runs)):
        for r in runs:
            r.done = True
        if g.failure:
            k = next((i for i, r in enumerate(runs) if r.hinge and r.hinge.failure), 0)
            raise _TaskFailed(f"task {runs[k].task.index}: {g.failure}")


def run_demo(name: str, seed: int = 0, **kw: Any) -> DemoReport:
    """Build demo ``name``'s scenario as a physics world and run its behaviour on it."""
    from importlib import resources

    from freesn_sim.physics import build_physics_world

    demo = DEMOS[name]
    world = build_physics_world(demo.scenario, seed)
    src = resources.files("freesn_coordinator").joinpath("behaviours", demo.behaviour)
    beh = load_behaviour(src, demo.behaviour)
    return run_behaviour(
        world, beh, nodes=demo.nodes, attach_to=demo.attach_to, forward=demo.forward, **kw
    )
