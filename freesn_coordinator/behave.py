"""Library execution in the coordinator (Sec. V-B, Fig. 11), sans-IO: :class:`BehaviourRunner`.

The runner sits in :class:`~freesn_coordinator.core.CoordinatorCore` next to the topology 𝔾 and
the registry.  It

1. **lists** the library behaviours that match the live topology, per connected group, with their
   mappings (:meth:`BehaviourRunner.matching`, cached per :attr:`Topology.version`);
2. **starts** one on an operator's ``Behave`` (:meth:`BehaviourRunner.on_behave`): the configuration
   must match a group (else REJECTED with the reason, :func:`~.library.mismatch`), every mapped
   module must be alive, nothing else may run;
3. **runs** it with the :class:`~.library.Sequencer`: each :class:`~.library.CommandIntent` becomes
   a protocol command (``VehicleTarget``, ``MagnetHeight``, ``WheelDrive``) with a command id of
   the coordinator's own sequence (``next_id``), sent to the strut side that plays the behaviour's
   side.  The link retransmits a command until it is acked (SPEC.md section 5); if the link gives
   up (:meth:`on_ack` with ``ack=None``) while the step still runs, the runner sends it again with
   the *same* id, so the strut carries it out once.  A ``VehicleTarget`` / ``MagnetHeight`` task is
   done when the strut lists the command id in ``StrutReport.done``; a ``WheelDrive`` / ``wait``
   when its time passed; ``connect`` / ``disconnect`` when 𝔾 has (re-identified) / no longer has
   the edge.  ``hinge`` tasks are run from here: the step's hinge tasks as one
   :class:`~freesn_agent.control.hinge.HingeGang` on the struts' reported ``q_h_s`` (turned into
   the H frame of the hinge node by the reported yaw difference when that is the strut's upper
   node, Sec. IV-B3) send timed ``WheelDrive`` bursts — align each heading (both vehicles), then
   turn every member about its hinge at once, struts carrying the same node on the mean of
   their remaining angles — until the reported orientations are on target, and are done then.
   Steps are synchronised by the sequencer (tasks between ``sync`` barriers);
4. **ends** it: ``DONE``; ``FAILED`` with ``"step k: why"`` (a command refused, a step timed out, a
   mapped module lost); ``CANCELLED`` on ``Behave STOP``.  On failure and cancel every alive strut
   of the mapping is sent ``StopAll``.

:meth:`BehaviourRunner.states` gives the :class:`protocol.messages.BehaviourState` records of a
status snapshot; :func:`behaviour_rows` / :func:`format_behaviours` turn them into JSON rows and
text lines (for ``freesn status`` and ``freesn behave --list``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from collections.abc import Mapping as MappingT
from dataclasses import dataclass, field
from typing import Any

import networkx as nx

from freesn_agent import quat
from freesn_agent.control.hinge import HingeGains, HingeGang, HingeTurn
from freesn_agent.ids import Side
from protocol import messages as pm

from .library import Behaviour, CommandIntent, Mapping, Sequencer, load_library, match, mismatch
from .topology import Topology

__all__ = ["BehaviourRunner", "behaviour_rows", "format_behaviours"]

Out = tuple[pm.ModuleId, pm.Message]
Alive = Callable[[pm.ModuleId], bool]
_COMMAND_KINDS = ("vehicle", "magnet", "drive")


@dataclass
class _Sent:
    """A command of the running step: sent, acked, and whether the link gave up on it."""

    task: int
    dst: pm.ModuleId
    command: pm.Command
    acked: bool = False
    resend: bool = False


@dataclass
class _Hinges:
    """The ``hinge`` tasks of the running step, run from here as one
    :class:`~freesn_agent.control.hinge.HingeGang` (timed ``WheelDrive`` bursts, on the struts'
    reported orientations; started once every member has a report); ``busy_until``: the last
    burst's end (s)."""

    intents: list[CommandIntent]
    gang: HingeGang | None = None
    busy_until: float = -math.inf


@dataclass
class _Run:
    behaviour: Behaviour
    mapping: Mapping
    sequencer: Sequencer
    started: float
    phase: pm.BehaviourPhase = pm.BehaviourPhase.RUNNING
    detail: str = ""
    ended: float | None = None
    sent: dict[int, _Sent] = field(default_factory=dict)  # command id -> command
    waits: dict[int, CommandIntent] = field(default_factory=dict)  # task -> topology change
    done_ids: set[int] = field(default_factory=set)  # command ids the struts carried out
    hinges: _Hinges | None = None  # the step's hinge tasks in progress
    #: (behaviour-clock start, end) of each step so far (s, the coordinator's clock)
    step_times: list[tuple[float, float | None]] = field(default_factory=list)

    def modules(self) -> list[pm.ModuleId]:
        return [pm.ModuleId.node(n) for n in self.mapping.nodes.values()] + [
            pm.ModuleId.strut(s) for s, _ in self.mapping.struts.values()
        ]


def _command(cid: int, it: CommandIntent) -> pm.Command:
    p = it.params
    if it.kind == "vehicle":
        frame = pm.TargetFrame.N if p.get("frame") == "N" else pm.TargetFrame.H
        return pm.VehicleTarget(cid, it.side, tuple(p["target"]), p.get("heading"), frame)
    if it.kind == "magnet":
        return pm.MagnetHeight(cid, it.side, float(p["height_m"]))
    return pm.WheelDrive(
        cid, it.side, float(p["left_rad_s"]), float(p["right_rad_s"]), float(p["duration_s"])
    )


def _clip(text: str, n: int = 96) -> str:
    """At most ``n`` UTF-8 bytes (the wire limit of ``detail``)."""
    b = text.encode()
    return text if len(b) <= n else b[: n - 3].decode(errors="ignore") + "..."


class BehaviourRunner:
    """Matches, starts, runs and reports library behaviours (see the module docstring).

    ``library``: the behaviours (``load_errors``: files refused when loading, quoted when a
    name is unknown); ``next_id()``: the coordinator's command id sequence (shared with its own
    commands, so a strut never sees one id twice).  Outgoing messages are taken with
    :meth:`drain`.
    """

    def __init__(
        self,
        library: Iterable[Behaviour],
        next_id: Callable[[], int],
        load_errors: Sequence[str] = (),
    ) -> None:
        self.library = {b.name: b for b in library}
        self.load_errors = list(load_errors)
        self._next_id = next_id
        self.run: _Run | None = None  # the running or the last run behaviour
        self.outbox: list[Out] = []
        self._matches: tuple[int, list[tuple[Behaviour, list[Mapping]]]] | None = None
        self._reports: dict[int, pm.StrutReport] = {}  # the latest StrutReport per strut
        self._node_q: dict[int, tuple[float, ...]] = {}  # the latest q_h_n per node

    @classmethod
    def shipped(cls, next_id: Callable[[], int]) -> BehaviourRunner:
        """A runner over the shipped library; a bad file is refused (left out, its error kept
        in :attr:`load_errors`), not fatal to the coordinator."""
        errors: list[str] = []
        return cls(load_library(errors=errors), next_id, errors)

    # ------------------------------------------------------------------ matching
    @staticmethod
    def groups(topology: Topology) -> list[nx.MultiDiGraph]:
        """The connected groups of 𝔾 that hold a strut, as subgraphs (node-id order)."""
        out = []
        for g in topology.groups():
            sub = topology.graph.subgraph(g)
            if sub.number_of_edges():
                out.append(sub)
        return out

    def matching(self, topology: Topology) -> list[tuple[Behaviour, list[Mapping]]]:
        """Behaviours matching a group of ``topology``, by name, with every mapping (the
        mappings of all groups, group by group)."""
        if self._matches is not None and self._matches[0] == topology.version:
            return self._matches[1]
        groups = self.groups(topology)
        res = []
        for name in sorted(self.library):
            b = self.library[name]
            maps = [m for g in groups for m in match(b, g)]
            if maps:
                res.append((b, maps))
        self._matches = (topology.version, res)
        return res

    # ------------------------------------------------------------------ operator
    @property
    def running(self) -> bool:
        return self.run is not None and self.run.phase is pm.BehaviourPhase.RUNNING

    def on_behave(
        self, now: float, src: pm.ModuleId, msg: pm.Behave, topology: Topology, alive: Alive
    ) -> pm.CommandAck:
        """Handle an operator's ``Behave``; the ack says what happened."""
        cid = msg.command_id or 1
        if src.kind is not pm.ModuleKind.CLIENT:
            return pm.CommandAck(cid, pm.AckStatus.REJECTED, "Behave only from a CLIENT id")
        if msg.action is pm.BehaveAction.STOP:
            if not self.running:
                return pm.CommandAck(cid, pm.AckStatus.REJECTED, "nothing is running")
            assert self.run is not None
            self._end(now, pm.BehaviourPhase.CANCELLED, "cancelled by the operator")
            return pm.CommandAck(
                cid, pm.AckStatus.OK, _clip(f"cancelled {self.run.behaviour.name}")
            )
        ok, why = self.start(now, msg.name, topology, alive, msg.mapping)
        return pm.CommandAck(cid, pm.AckStatus.OK if ok else pm.AckStatus.REJECTED, _clip(why))

    def start(
        self, now: float, name: str, topology: Topology, alive: Alive, mapping: int = 0
    ) -> tuple[bool, str]:
        """Start behaviour ``name`` on its ``mapping``-th mapping; ``(started, why)``."""
        if self.running:
            assert self.run is not None
            return False, f"{self.run.behaviour.name} is running"
        b = self.library.get(name)
        if b is None:
            refused = f" (refused files: {'; '.join(self.load_errors)})" if self.load_errors else ""
            return False, f"no behaviour {name!r}{refused}"
        maps = next((m for bb, m in self.matching(topology) if bb.name == name), [])
        if not maps:
            return False, f"does not match: {mismatch(b, self.groups(topology))}"
        if mapping >= len(maps):
            return False, f"{name} has {len(maps)} mappings, not {mapping + 1}"
        m = maps[mapping]
        run = _Run(b, m, Sequencer(b, m), now)
        down = [str(x) for x in run.modules() if not alive(x)]
        if down:
            return False, f"{name}: modules down: {', '.join(down)}"
        self.run = run
        self._advance(now, topology)
        return True, f"started {name} (mapping {mapping + 1} of {len(maps)})"

    def stop(self, now: float, why: str = "cancelled by the operator") -> bool:
        """Cancel the running behaviour (StopAll to its struts); whether one was running."""
        if not self.running:
            return False
        self._end(now, pm.BehaviourPhase.CANCELLED, why)
        return True

    # ------------------------------------------------------------------ module input
    def on_ack(
        self, now: float, peer: pm.ModuleId, command_id: int, ack: pm.CommandAck | None
    ) -> None:
        """The link's outcome for a command: its ack, or ``None`` when the link gave up."""
        run = self.run
        if run is None or run.phase is not pm.BehaviourPhase.RUNNING:
            return
        s = run.sent.get(command_id)
        if s is None or s.dst != peer:
            return
        if ack is None:
            s.resend = True  # sent again, same id, on the next tick
        elif ack.status is pm.AckStatus.OK:
            s.acked = True
        else:
            name = type(s.command).__name__
            self._fail(now, f"{peer} refused {name} ({ack.status.name}: {ack.detail})")

    def on_node_report(self, now: float, node_id: int, rep: pm.NodeReport) -> None:
        """The node's attitude (``q_h_n``): a hinge task with ``tip_max_deg`` watches it."""
        self._node_q[node_id] = tuple(rep.q_h_n)

    def on_strut_report(self, now: float, strut_id: int, rep: pm.StrutReport) -> None:
        """Completions the strut reports (``StrutReport.done``)."""
        self._reports[strut_id] = rep
        run = self.run
        if run is not None and run.phase is pm.BehaviourPhase.RUNNING and rep.done:
            for cid in rep.done:
                s = run.sent.get(cid)
                if s is not None and s.dst == pm.ModuleId.strut(strut_id):
                    run.done_ids.add(cid)

    # ------------------------------------------------------------------ periodic
    def tick(self, now: float, topology: Topology, alive: Alive) -> None:
        """Check modules, completions and timeouts; start the next step when one ends."""
        run = self.run
        if run is None or run.phase is not pm.BehaviourPhase.RUNNING:
            return
        lost = [m for m in run.modules() if not alive(m)]
        if lost:
            why = f"{', '.join(map(str, lost))} lost (no datagram within the timeout)"
            self._fail(now, why, skip=set(lost))
            return
        for s in run.sent.values():
            if s.resend:
                s.resend = False
                self.outbox.append((s.dst, s.command))
        self._advance(now, topology)

    def _advance(self, now: float, topology: Topology) -> None:
        run = self.run
        assert run is not None
        seq = run.sequencer
        while True:
            for cid in list(run.done_ids):
                s = run.sent.get(cid)
                if s is not None:
                    seq.task_done(s.task)
            for task, it in list(run.waits.items()):
                on = (
                    topology.attachment(it.strut_id, it.side)
                    if topology.has_strut(it.strut_id)
                    else None
                )
                if (it.kind == "connect" and on == it.params["node"]) or (
                    it.kind == "disconnect" and on is None
                ):
                    del run.waits[task]
                    seq.task_done(task)
            if run.hinges is not None:
                h = run.hinges
                why = self._hinge(now, run, h, topology)
                if why:
                    self._fail(now, why)
                    return
                if h.gang is not None and h.gang.done and now >= h.busy_until:
                    run.hinges = None
                    for it in h.intents:
                        seq.task_done(it.task_index)
            step = seq.step
            intents = seq.poll(now)
            if seq.state == "failed":
                self._fail(now, seq.failure)
                return
            if seq.state == "done":
                self._end(now, pm.BehaviourPhase.DONE, f"{len(run.behaviour.steps())} steps done")
                return
            if seq.step == step:
                break
            if run.step_times:
                run.step_times[-1] = (run.step_times[-1][0], now)
            run.step_times.append((now, None))
            run.sent, run.waits, run.done_ids, run.hinges = {}, {}, set(), None
            for it in intents:
                if it.kind == "hinge":
                    run.hinges = run.hinges or _Hinges([])
                    run.hinges.intents.append(it)
                elif it.kind in _COMMAND_KINDS:
                    cmd = _command(self._next_id(), it)
                    dst = pm.ModuleId.strut(it.strut_id)
                    run.sent[cmd.command_id] = _Sent(it.task_index, dst, cmd)
                    self.outbox.append((dst, cmd))
                else:
                    run.waits[it.task_index] = it
        run.detail = self._progress(run)

    def _q_on(self, strut_id: int, node: int) -> tuple[float, ...] | None:
        """The strut's reported orientation in the H frame of ``node`` (one of its nodes):
        ``q_h_s`` as reported when ``node`` is its reference node, else turned by the reported
        yaw difference (Sec. IV-B3: ``H_lower q H_upper = yaw_quat(ψ)``); None if unknown."""
        rep = self._reports.get(strut_id)
        if rep is None or rep.ref_node is None:
            return None
        if rep.ref_node == pm.ModuleId.node(node):
            return tuple(rep.q_h_s)
        up = rep.attached[int(Side.UPPER)]
        if rep.yaw_diff is None or up != pm.ModuleId.node(node):
            return None
        q = quat.mul(quat.conj(quat.yaw_quat(rep.yaw_diff)), rep.q_h_s)
        return tuple(float(x) for x in q)

    def _hinge(self, now: float, run: _Run, h: _Hinges, topology: Topology) -> str:
        """One look at the step's hinge tasks: start the gang, send its next bursts; a failure's
        reason.  Members whose far side holds the same node turn one body (they share one
        remaining angle, :class:`~freesn_agent.control.hinge.HingeGang`)."""
        qs, bodies, others, vnodes = [], [], [], []
        for it in h.intents:
            if it.params.get("frame", "H") != "H":
                return f"task {it.task_index}: a hinge in frame N is not supported by the runner"
            node = None
            if topology.has_strut(it.strut_id):
                node = topology.attachment(it.strut_id, it.side)
            if node is None:
                return f"task {it.task_index}: strut {it.strut_id} {it.side.name} is on no node"
            far = topology.attachment(it.strut_id, it.side.other)
            qs.append(self._q_on(it.strut_id, node))
            bodies.append(far)
            others.append(far is not None)
            vnodes.append(node)
        nodes = [self._node_q.get(n) for n in vnodes]  # watched also mid-burst
        if h.gang is not None and h.gang.watch(nodes):
            return self._hinge_failure(h, vnodes)
        if any(q is None for q in qs) or now < h.busy_until:
            return ""
        if h.gang is None:
            turns = []
            for it, other in zip(h.intents, others, strict=True):
                gains = HingeGains(rate=float(it.params.get("rate", HingeGains.rate)))
                turns.append(HingeTurn(
                    it.side, it.params["axis"], it.params.get("target"),
                    angle=it.params.get("angle"), other_attached=other, gains=gains,
                    tip_max=it.params.get("tip_max"),
                ))  # fmt: skip
            h.gang = HingeGang(turns, bodies)
        for k, b in h.gang.poll(now, [q for q in qs if q is not None], nodes):
            it = h.intents[k]
            cmd = pm.WheelDrive(self._next_id(), b.side, b.left, b.right, b.duration)
            dst = pm.ModuleId.strut(it.strut_id)
            run.sent[cmd.command_id] = _Sent(it.task_index, dst, cmd)
            self.outbox.append((dst, cmd))
            h.busy_until = max(h.busy_until, now + b.duration)
        if h.gang.phase.name == "FAILED":
            return self._hinge_failure(h, vnodes)
        return ""

    @staticmethod
    def _hinge_failure(h: _Hinges, vnodes: list[int]) -> str:
        """The failed gang's reason: its failing task, and the node for a tipped one."""
        assert h.gang is not None
        k = next((i for i, t in enumerate(h.gang.turns) if t.failure), 0)
        t = h.gang.turns[k]
        why = f"task {h.intents[k].task_index}: {h.gang.failure}"
        tipped = t.tip_max is not None and t.tilt > t.tip_max
        return why + (f" (node {vnodes[k]})" if tipped else "")

    def _progress(self, run: _Run) -> str:
        seq = run.sequencer
        n = len(run.behaviour.steps())
        waits = sorted(seq.pending)
        return _clip(f"step {seq.step + 1}/{n}" + (f": waiting for tasks {waits}" if waits else ""))

    def _fail(self, now: float, why: str, skip: set[pm.ModuleId] | None = None) -> None:
        run = self.run
        assert run is not None
        k, n = max(run.sequencer.step, 0) + 1, len(run.behaviour.steps())
        self._end(now, pm.BehaviourPhase.FAILED, f"step {k}/{n}: {why}", skip)

    def _end(
        self,
        now: float,
        phase: pm.BehaviourPhase,
        detail: str,
        skip: set[pm.ModuleId] | None = None,
    ) -> None:
        run = self.run
        assert run is not None
        run.phase, run.detail, run.ended = phase, _clip(detail), now
        if phase is not pm.BehaviourPhase.DONE:  # motors commanded to stop
            for sid, _ in sorted(set(run.mapping.struts.values())):
                if pm.ModuleId.strut(sid) not in (skip or ()):  # the lost ones cannot hear it
                    self.outbox.append((pm.ModuleId.strut(sid), pm.StopAll(self._next_id())))
        run.sent, run.waits, run.hinges = {}, {}, None
        if run.step_times and run.step_times[-1][1] is None:
            run.step_times[-1] = (run.step_times[-1][0], now)

    def drain(self) -> list[Out]:
        out, self.outbox = self.outbox, []
        return out

    # ------------------------------------------------------------------ status
    @staticmethod
    def _record(
        b: Behaviour, m: Mapping, phase: pm.BehaviourPhase, step: int, elapsed: float,
        mappings: int = 1, detail: str = "",
    ) -> pm.BehaviourState:  # fmt: skip
        flipped = sum(1 << k for k, s in enumerate(b.struts) if m.struts[s.name][1])
        return pm.BehaviourState(
            b.name,
            phase,
            max(step, 0),
            len(b.steps()),
            max(0.0, elapsed),
            mappings,
            tuple(m.nodes[n] for n in b.nodes),
            tuple(m.struts[s.name][0] for s in b.struts),
            flipped,
            detail,
        )

    def states(self, now: float, topology: Topology) -> list[pm.BehaviourState]:
        """The snapshot records: the running / last run behaviour, then those that match."""
        out = []
        run = self.run
        if run is not None:
            end = run.ended if run.ended is not None else now
            step = run.sequencer.step
            out.append(
                self._record(
                    run.behaviour, run.mapping, run.phase, step, end - run.started, 1, run.detail
                )
            )
        for b, maps in self.matching(topology):
            out.append(self._record(b, maps[0], pm.BehaviourPhase.MATCHES, 0, 0.0, len(maps)))
        return out[: pm.MAX_LIST]


def behaviour_rows(
    states: Iterable[pm.BehaviourState], library: MappingT[str, Behaviour] | None = None
) -> list[dict[str, Any]]:
    """JSON-able rows of snapshot records; with ``library`` (name -> behaviour) the mapping is
    keyed by the behaviour's own node and strut names (strut value ``[id, flipped]``)."""
    rows = []
    for st in states:
        b = None if library is None else library.get(st.name)
        row: dict[str, Any] = {
            "name": st.name,
            "phase": st.phase.name,
            "step": st.step,
            "steps": st.steps,
            "elapsed_s": round(st.elapsed_s, 2),
            "mappings": st.mappings,
            "detail": st.detail,
        }
        if b is not None and len(b.nodes) == len(st.nodes) and len(b.struts) == len(st.struts):
            row["nodes"] = dict(zip(b.nodes, st.nodes, strict=True))
            row["struts"] = {
                s.name: [i, bool(st.flipped >> k & 1)]
                for k, (s, i) in enumerate(zip(b.struts, st.struts, strict=True))
            }
        else:
            row["nodes"], row["struts"] = list(st.nodes), list(st.struts)
        rows.append(row)
    return rows


def format_behaviours(rows: Sequence[dict[str, Any]]) -> list[str]:
    """Text lines for :func:`behaviour_rows` (``freesn status``, ``freesn behave --list``)."""
    if not rows:
        return ["behaviours: none matches the topology"]
    lines = ["behaviours:"]
    for r in rows:
        if r["phase"] == "MATCHES":
            head = f"  {r['name']:20s} matches ({r['mappings']} mapping(s), {r['steps']} steps)"
        else:
            head = (
                f"  {r['name']:20s} {r['phase']:9s} step {r['step'] + 1}/{r['steps']} "
                f"after {r['elapsed_s']} s  {r['detail']}"
            )
        lines.append(head.rstrip())
        nodes, struts = r["nodes"], r["struts"]
        if isinstance(nodes, dict):
            n_txt = " ".join(f"{k}=node:{v}" for k, v in nodes.items())
            s_txt = " ".join(
                f"{k}=strut:{v[0]}{' (flipped)' if v[1] else ''}" for k, v in struts.items()
            )
        else:
            n_txt = " ".join(f"node:{v}" for v in nodes)
            s_txt = " ".join(f"strut:{v}" for v in struts)
        lines.append(f"    {n_txt}")
        lines.append(f"    {s_txt}")
    return lines
