"""The coordinator's sans-IO core: :class:`CoordinatorCore` (no sockets, no clock).

Every entry point takes ``now`` and data; outgoing messages are queued as
``(destination, message)`` pairs in :attr:`CoordinatorCore.outbox` and taken by
:meth:`CoordinatorCore.drain` (the asyncio shell is
:class:`~freesn_coordinator.daemon.CoordinatorService`).

The core keeps the module registry (liveness by heartbeat timeout), the topology graph 𝔾
(:class:`~freesn_coordinator.topology.Topology`), runs identification (Tu & Lam,
"Configuration Identification for a Freeform Modular Self-reconfigurable Robot – FreeSN",
Fig. 6, :mod:`~freesn_coordinator.identification`), fuses the configuration (Alg. 1 via
:func:`~freesn_coordinator.fusion.fuse`, refined by Eq. 20 through
:mod:`~freesn_coordinator.optimise` when 𝔾 has cycles) and answers ``StatusQuery``.

Fusion runs every ``fusion_interval`` s (2 Hz) while the structure stands still and every
``moving_fusion_interval`` s (the struts' report period, 20 Hz) while it moves — a behaviour
runs or a strut reports its wheels turning: a fused pose is as old as the last fusion, and at
2 Hz a moving strut's estimate lags it by 0.25 s on average.  Measured on the first five steps
of fig18's roll 1 (physics world, seed 2; standing figure 1.24 mm): at 2 Hz 2.39 mm RMS against
the truth now, 1.31 mm against the truth at the fusion's time; at 20 Hz while moving 1.58 mm.
A fusion of the 11-module demos costs ≈3.5 ms CPU.

Nothing is configured in advance: modules announce themselves, nodes report tracks, and the
identities come from the magnetic frames the nodes decode or from the pose search.

A node's claim that one of its tracks is side ``σ`` of strut ``s`` enters 𝔾 only if it can be
true (:meth:`CoordinatorCore._accept_claim`): the strut is registered and alive, its magnets on
that side can hold (its own report), and a *decoded* claim answers a request — the strut said
``BitStreamStart`` for a request that covered this node.  Anything else is held for
``claim_hold_s`` s and then refused (the node is told to forget it with ``AssignTrack``), so a
garbage frame never becomes a phantom strut.  A change is followed both ways: a connector that
leaves (its track vanished, or the strut reports that side's magnets retracted) is removed and
the strut told (``AttachSide`` with no node); a dead strut's edges go dormant and come back
only with the strut.  A fusion failure is isolated to the strut whose removal lets the rest fuse
(:attr:`CoordinatorCore.excluded`), so one bad edge never freezes the whole estimate.  Identities
are stored *on the agents* (node track identities, strut attachments) and reported back, so a
restarted coordinator rebuilds 𝔾 from the first reports (``EdgeSource.RECOVERED``) without any
magnetic identification.

What the coordinator answers (SPEC.md section 5, "Who answers what"): a ``Hello`` with ``reply``
set, with one ``Hello`` (at most one per sender per ``hello_interval`` s); a ``StatusQuery`` from
a CLIENT id, through :class:`protocol.status.SnapshotServer` (bounded, rate limited); a command,
with one ``CommandAck`` UNSUPPORTED.  Nothing else is answered.
"""

from __future__ import annotations

import contextlib
import math
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from freesn_agent import quat
from freesn_agent.ids import Side
from freesn_agent.spec import SPEC
from protocol import messages as pm
from protocol.codec import snapshot_chunks
from protocol.status import SnapshotContent, SnapshotServer

from .behave import BehaviourRunner
from .identification import Identifier
from .registry import Registry
from .topology import Topology, TopologyError

Out = tuple[pm.ModuleId, pm.Message]


# Wire tuples for PoseRecord.  The agent builds the same tuples inline (freesn_agent/node.py,
# NodeCore.report); a shared helper would belong next to the messages (protocol.messages).
def _v3(p: Any) -> tuple[float, float, float]:
    return float(p[0]), float(p[1]), float(p[2])


def _q4(q: Any) -> tuple[float, float, float, float]:
    return float(q[0]), float(q[1]), float(q[2]), float(q[3])


@dataclass
class NodeView:
    q_h_n: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    tracks: dict[int, pm.Track] = field(default_factory=dict)
    t: float = -math.inf


@dataclass
class StrutView:
    report: pm.StrutReport | None = None
    t: float = -math.inf
    attach_sent: dict[Side, float] = field(default_factory=dict)


@dataclass
class EdgeInfo:
    node: int
    track_id: int
    source: pm.EdgeSource
    t: float


class CoordinatorCore:
    def __init__(
        self,
        me: pm.ModuleId | None = None,
        heartbeat_timeout: float = 1.5,
        fusion_interval: float = 0.5,
        moving_fusion_interval: float = 0.05,
        identifier: Identifier | None = None,
        optimise: bool = True,
        status: SnapshotServer | None = None,
    ) -> None:
        self.me = me or pm.ModuleId.coordinator()
        self.status = status or SnapshotServer()
        #: the coordinator's own link drops by reason (set by the daemon), sent in snapshots
        self.link_drops: tuple[int, ...] = ()
        self.hello_interval = 0.5
        self._hello_at: dict[pm.ModuleId, float] = {}
        self.registry = Registry(heartbeat_timeout)
        self.topology = Topology()
        self.identifier = identifier or Identifier()
        self.fusion_interval = fusion_interval
        #: the fusion interval while the structure moves (s; see :meth:`fusion_period`)
        self.moving_fusion_interval = min(moving_fusion_interval, fusion_interval)
        #: a strut whose reported wheel speed exceeds this (rad/s) is moving
        self.moving_wheel_speed = 0.05
        #: the moving interval grows with the configuration (s per module): Eq. 20 on a
        #: 1,000-node truss costs ≈62 ms CPU (``python -m bench fusion``), ≈0.06 ms per
        #: module, so fusing while moving takes about a tenth of a core at most (the 11-module
        #: demos: ≈3.5 ms a fusion, 20 Hz); a cost model, not a clock, so a run on the
        #: virtual clock schedules the same fusions every time
        self.moving_fusion_s_per_module = 6e-4
        self.use_optimiser = optimise
        self.nodes: dict[int, NodeView] = {}
        self.struts: dict[int, StrutView] = {}
        self.edges: dict[tuple[int, Side], EdgeInfo] = {}
        self.estimate: Any = None
        #: when :attr:`estimate` was fused (s; its age is ``now - fused_at``)
        self.fused_at: float | None = None
        #: node -> (root, position, q_Hr_N) from the last fusion that contained it
        self.last_node_pose: dict[int, tuple[Any, np.ndarray, np.ndarray]] = {}
        self.fusion_errors = 0
        self.fusion_runs = 0
        self.last_fusion_error = ""
        self._last_fusion = -math.inf
        self._snapshot_id = 0
        self._cmd_id = 1
        self.events: list[tuple[float, str]] = []
        self.identified_at: dict[tuple[int, Side], float] = {}
        #: connectors whose track vanished: (node, track, time); dropped after ``leave_grace`` s
        self._leaving: dict[tuple[int, Side], tuple[int, int, float]] = {}
        self.leave_grace = 2.0
        self._first_seen: tuple[int, float] = (0, math.inf)  # (modules, min first_seen)
        #: (strut, side) -> {request_id: time} of the strut's BitStreamStart answers
        self.answers: dict[tuple[int, Side], dict[int, float]] = {}
        #: how long a BitStreamStart vouches for a decoded identity (s): a whole answer (the
        #: repetitions of the frame) plus the decoder's delay
        self.answer_window = 60.0
        #: claims not (yet) believed: (node, track) -> (since, why)
        self.held: dict[tuple[int, int], tuple[float, str]] = {}
        self.claim_hold_s = 10.0
        #: identities refused (and cleared on the node): (time, node, track, strut, side, why)
        self.refused: list[tuple[float, int, int, int, Side, str]] = []
        #: edges of modules that died: (strut, side) -> (node, track); back only with the module
        self._dormant: dict[tuple[int, Side], tuple[int, int]] = {}
        self._detach_sent: dict[tuple[int, Side], float] = {}
        #: where each identified connector was last seen: (strut, side) -> p_n on its node
        self._edge_p: dict[tuple[int, Side], tuple[float, float, float]] = {}
        #: connectors that left a node: (strut, side) -> (node, p_n, time) (see _return_search)
        self._last_place: dict[tuple[int, Side], tuple[int, tuple[float, float, float], float]] = {}
        self.return_window = 120.0  # s
        self.return_angle = math.radians(5.0)
        #: struts left out of fusion because their edges made it fail: strut -> (until, why)
        self.excluded: dict[int, tuple[float, str]] = {}
        self.exclude_for = 2.0
        #: struts the last fusion left out because their estimates do not fit 𝔾 (why)
        self.unfit: dict[int, str] = {}
        #: copies of 𝔾 without some struts, by (𝔾 version, struts) (see _topology_without)
        self._without_cache: dict[tuple[int, frozenset[int]], Topology] = {}
        self._edges_at_fusion = 0  # len(edges) at the last fusion (see tick)
        self._behave_seen: tuple[str, Any, int] | None = None
        self.outbox: list[Out] = []
        #: library execution (Fig. 11): Behave from a CLIENT, StrutReport.done, command acks
        self.behave = BehaviourRunner.shipped(self._cid)

    # ------------------------------------------------------------------ helpers
    def _cid(self) -> int:
        self._cmd_id += 1
        return self._cmd_id

    def _log(self, now: float, text: str) -> None:
        self.events.append((now, text))
        del self.events[:-200]

    def _connect(
        self, now: float, sid: int, side: Side, node: int, track: int, source: pm.EdgeSource
    ) -> None:
        cur = self.topology.attachment(sid, side) if self.topology.has_strut(sid) else None
        self._leaving.pop((sid, side), None)
        if cur == node:
            e = self.edges.get((sid, side))
            if e is not None:
                e.track_id = track  # the node re-linked it to a new track
            return
        try:
            if cur is not None:
                self.topology.disconnect(sid, side)
            self.topology.connect(sid, side, node)
        except TopologyError as exc:
            self._log(now, f"topology refused strut {sid} {side.name} on node {node}: {exc}")
            return
        self.edges[(sid, side)] = EdgeInfo(node, track, source, now)
        self._dormant.pop((sid, side), None)
        self.held.pop((node, track), None)
        self.identified_at.setdefault((sid, side), now)
        done = self.identifier.resolved(node, track)
        if done is not None and not self.identifier.pending:
            # the last open track: every strut still encoding answers nothing any more.  (A stop
            # per resolved request would also stop a strut whose tilt fits that request *and*
            # its own track: a strut remembers only the last request it answered per side.)
            stop = pm.BitStreamStop(0, None, pm.StopReason.IDENTIFIED)
            self.outbox.extend((pm.ModuleId.strut(s), stop) for s in self._unidentified_struts())
        self._log(now, f"strut {sid} {side.name} -> node {node} track {track} ({source.name})")
        self._send_attach(now, sid, side)
        self.identifier.stopped(sid, side)
        self.outbox.append(
            (pm.ModuleId.strut(sid), pm.BitStreamStop(0, side, pm.StopReason.IDENTIFIED))
        )

    def _send_attach(self, now: float, sid: int, side: Side) -> None:
        e = self.edges.get((sid, side))
        if e is None:
            return
        sv = self.struts.setdefault(sid, StrutView())
        sv.attach_sent[side] = now
        ref = side is Side.LOWER or (sid, Side.LOWER) not in self.edges
        self.outbox.append(
            (
                pm.ModuleId.strut(sid),
                pm.AttachSide(self._cid(), side, pm.ModuleId.node(e.node), e.track_id, ref),
            )
        )

    def _disconnect(self, now: float, sid: int, side: Side, why: str, *, tell: bool) -> None:
        """Remove edge ``(sid, side)``: from 𝔾, from the node's track (``AssignTrack`` with no
        identity, so a stale identity cannot come back) and, if ``tell``, from the strut."""
        e = self.edges.pop((sid, side), None)
        if e is None:
            return
        self._leaving.pop((sid, side), None)
        with contextlib.suppress(TopologyError):
            self.topology.disconnect(sid, side)
        p = self._edge_p.pop((sid, side), None)
        if p is not None:
            self._last_place[(sid, side)] = (e.node, p, now)
        self.outbox.append(
            (pm.ModuleId.node(e.node), pm.AssignTrack(self._cid(), e.track_id, None, None))
        )
        if tell:
            self._send_detach(now, sid, side)
        self._log(now, f"strut {sid} {side.name} left node {e.node} ({why})")

    def _send_detach(self, now: float, sid: int, side: Side) -> None:
        self._detach_sent[(sid, side)] = now
        self.outbox.append(
            (pm.ModuleId.strut(sid), pm.AttachSide(self._cid(), side, None, None, False))
        )

    def _drop_node(self, now: float, node: int) -> None:
        for (sid, side), e in list(self.edges.items()):
            if e.node == node:
                del self.edges[(sid, side)]
                self._dormant[(sid, side)] = (node, e.track_id)
                self.outbox.append(
                    (pm.ModuleId.strut(sid), pm.AttachSide(self._cid(), side, None, None, False))
                )
                with contextlib.suppress(TopologyError):
                    self.topology.disconnect(sid, side)
        with contextlib.suppress(TopologyError):
            self.topology.remove_node(node)
        self.identifier.forget_node(node)
        self.nodes.pop(node, None)
        self._log(now, f"node {node} lost")

    # ------------------------------------------------------------------ input
    def on_message(
        self, now: float, src: pm.ModuleId, msg: pm.Message, epoch: int = 0
    ) -> pm.CommandAck | None:
        # clients (freesn status) are not modules: they do not enter the registry
        is_module = src.kind in (pm.ModuleKind.NODE, pm.ModuleKind.STRUT)
        if is_module and self.registry.seen(now, src, epoch):
            self._log(now, f"{src} up")
        if isinstance(msg, pm.Behave):  # an operator starts / stops a library behaviour
            ack = self.behave.on_behave(now, src, msg, self.topology, self.registry.is_alive)
            self.outbox.extend(self.behave.drain())
            return ack
        if isinstance(msg, pm.Command):  # nobody commands the coordinator: one ack, no effect
            return pm.CommandAck(msg.command_id, pm.AckStatus.UNSUPPORTED, "coordinator")
        if isinstance(msg, pm.Heartbeat):
            self.registry.health(src, msg.health, msg.drops)
        elif isinstance(msg, pm.NodeReport) and src.kind == pm.ModuleKind.NODE:
            self._on_node_report(now, src.num, msg)
            self.behave.on_node_report(now, src.num, msg)
        elif isinstance(msg, pm.BitStreamStart) and src.kind == pm.ModuleKind.STRUT:
            got = self.answers.setdefault((src.num, msg.side), {})
            got[msg.request_id] = now
            self.identifier.answered(now, src.num, msg)
            if len(got) > 64:
                for rid in sorted(got, key=got.__getitem__)[:-64]:
                    del got[rid]
        elif isinstance(msg, pm.StrutReport) and src.kind == pm.ModuleKind.STRUT:
            sv = self.struts.setdefault(src.num, StrutView())
            sv.report, sv.t = msg, now
            self._on_strut_report(now, src.num, msg)
            self.behave.on_strut_report(now, src.num, msg)
        elif isinstance(msg, pm.Hello):
            if src.kind == pm.ModuleKind.STRUT:
                self.struts.setdefault(src.num, StrutView())
            elif src.kind == pm.ModuleKind.NODE:
                self.nodes.setdefault(src.num, NodeView())
                self.topology.add_node(src.num)
            # SPEC section 5: ``reply`` asks the receiver to answer with its own Hello (which
            # does not ask back); at most one answer per sender per hello_interval
            if msg.reply and now - self._hello_at.get(src, -math.inf) >= self.hello_interval:
                if len(self._hello_at) > 8192:
                    self._hello_at.clear()
                self._hello_at[src] = now
                self.outbox.append(
                    (
                        src,
                        pm.Hello(
                            "freesn-coordinator/0.1",
                            0.5,
                            int(pm.Capability.FUSION | pm.Capability.STATUS),
                            False,
                        ),
                    )
                )
        elif isinstance(msg, pm.StatusQuery) and src.kind is pm.ModuleKind.CLIENT:
            answer = self.status.answer(now, src, msg, lambda: self.snapshot_content(now))
            self.outbox.extend((src, c) for c in answer)
        return None

    def _on_node_report(self, now: float, node: int, rep: pm.NodeReport) -> None:
        nv = self.nodes.setdefault(node, NodeView())
        if not self.topology.has_node(node):
            self.topology.add_node(node)
        nv.q_h_n, nv.t = rep.q_h_n, now
        seen = {t.track_id for t in rep.tracks}
        # a track that vanished frees its connector
        for tid in [t for t in nv.tracks if t not in seen]:
            old = nv.tracks.pop(tid)
            self.held.pop((node, tid), None)
            if old.strut_id is not None and old.side is not None:
                e = self.edges.get((old.strut_id, old.side))
                if e is not None and e.node == node and e.track_id == tid:
                    # leave only if no track takes the identity over within the grace time
                    self._leaving[(old.strut_id, old.side)] = (node, tid, now)
            self.identifier.resolved(node, tid)
        for t in rep.tracks:
            nv.tracks[t.track_id] = t
            if t.strut_id is not None and t.side is not None:
                src = {
                    pm.IdSource.DECODED: pm.EdgeSource.DECODED,
                    pm.IdSource.ASSIGNED: pm.EdgeSource.SEARCH,
                }[t.id_source]
                ok = self._accept_claim(now, node, t)
                if ok is None:
                    continue
                self._edge_p[(t.strut_id, t.side)] = t.p_n
                if ok is pm.EdgeSource.RECOVERED:
                    src = ok
                self._connect(now, t.strut_id, t.side, node, t.track_id, src)
            else:
                self.held.pop((node, t.track_id), None)
                self._identify(now, node, t, nv)

    def _accept_claim(self, now: float, node: int, t: pm.Track) -> pm.EdgeSource | None:
        """Whether node ``node``'s claim that track ``t`` is side ``t.side`` of strut
        ``t.strut_id`` enters 𝔾 (see the module docstring): the edge's source (``RECOVERED``
        for an edge recovered after a restart or a module's return), or None (held, refused)."""
        assert t.strut_id is not None and t.side is not None
        sid, side = t.strut_id, t.side
        e = self.edges.get((sid, side))
        if e is not None and e.node == node:
            return pm.EdgeSource.NONE  # known edge (perhaps a new track of it)
        strut = pm.ModuleId.strut(sid)
        entry = self.registry.modules.get(strut)
        if entry is None:  # (registration can lag behind a node's report: a longer hold)
            self._hold(
                now, node, t, "strut not registered", refuse=True, hold_s=3 * self.claim_hold_s
            )
            return None
        if not entry.alive:
            self._hold(now, node, t, "strut not alive", refuse=False)
            return None
        rep = self.struts.get(sid, StrutView()).report
        if rep is not None and rep.magnet_height[int(side)] >= SPEC.magnet_release_height:
            self._hold(now, node, t, "the strut's magnets are retracted", refuse=True)
            return None
        if self._dormant.get((sid, side), (None, 0))[0] == node:
            return pm.EdgeSource.RECOVERED  # back with the module that died
        says = None if rep is None else rep.attached[int(side)]
        if says == pm.ModuleId.node(node) and e is None:
            # the strut knows it sits there (after a coordinator restart): a strut believes an
            # attachment only from the coordinator or from a node whose request it answered
            return pm.EdgeSource.RECOVERED
        if t.id_source is pm.IdSource.DECODED and self._asked(now, sid, side, node):
            return pm.EdgeSource.NONE
        if t.id_source is pm.IdSource.DECODED:
            why = "decoded, but the strut did not answer a request for this node"
        else:
            why = "assigned identity that is no longer an edge"
        self._hold(now, node, t, why, refuse=True)
        return None

    def _asked(self, now: float, sid: int, side: Side, node: int) -> bool:
        """Did strut ``sid`` answer (``BitStreamStart`` on ``side``) a request covering a track
        of ``node`` within :attr:`answer_window`?"""
        for rid, t in self.answers.get((sid, side), {}).items():
            if now - t <= self.answer_window and self.identifier.asked_node(rid) == node:
                return True
        return False

    def _hold(
        self, now: float, node: int, t: pm.Track, why: str, *, refuse: bool, hold_s: float = 0.0
    ) -> None:
        """Hold a claim; after :attr:`claim_hold_s` (if ``refuse``) refuse it: log, count, and
        tell the node to forget it (the track is then identified afresh)."""
        assert t.strut_id is not None and t.side is not None
        key = (node, t.track_id)
        since, _ = self.held.setdefault(key, (now, why))
        if not refuse or now - since < (hold_s or self.claim_hold_s):
            self.held[key] = (since, why)
            return None
        del self.held[key]
        self.refused.append((now, node, t.track_id, t.strut_id, t.side, why))
        del self.refused[:-100]
        self.outbox.append(
            (pm.ModuleId.node(node), pm.AssignTrack(self._cid(), t.track_id, None, None))
        )
        self._log(
            now,
            f"refused node {node} track {t.track_id} as strut {t.strut_id} {t.side.name}: {why}",
        )
        return None

    def _fresh_start(self, now: float) -> bool:
        """Within the first seconds after the coordinator started: edges come from reports."""
        if self.identifier.broadcasts:
            return False
        # the earliest first_seen, recomputed only when modules were added (entries are never
        # removed and first_seen never changes): O(1) per report instead of O(modules)
        mods = self.registry.modules
        if self._first_seen[0] != len(mods):
            self._first_seen = (len(mods), min((e.first_seen for e in mods.values()), default=now))
        first = self._first_seen[1] if mods else now
        return now - first < 5.0

    def _return_search(self, now: float, node: int, t: pm.Track) -> tuple[int, Side] | None:
        """A connector back where it was: a new track within :attr:`return_angle` of the place
        a connector left on this node less than :attr:`return_window` s ago — a strut put back
        by hand, a side lowered again — is that connector, if the match is unambiguous: exactly
        one such place, no other unidentified track of the node near it, its strut alive with
        that side free and its magnets down, and no other alive strut with both sides free (a
        spare strut could have been put there instead: then the bits decide)."""
        hits = []
        for (sid, side), (n, p, tl) in self._last_place.items():
            if n != node or now - tl > self.return_window or (sid, side) in self.edges:
                continue
            if quat.central_angle(np.asarray(p), np.asarray(t.p_n)) > self.return_angle:
                continue
            rep = self.struts.get(sid, StrutView()).report
            if (
                rep is None
                or not self.registry.is_alive(pm.ModuleId.strut(sid))
                or rep.attached[int(side)] is not None
                or rep.magnet_height[int(side)] > SPEC.magnet_capture_height
            ):
                continue
            hits.append((sid, side, p))
        if len(hits) != 1:
            return None
        sid, side, p = hits[0]
        others = [
            o
            for o in self.nodes[node].tracks.values()
            if o.track_id != t.track_id
            and o.strut_id is None
            and quat.central_angle(np.asarray(p), np.asarray(o.p_n)) <= 2 * self.return_angle
        ]
        free = [
            s
            for s in self._unidentified_struts()
            if s != sid and all((s, sd) not in self.edges for sd in Side)
        ]
        if others or free:
            return None
        return sid, side

    def _identify(self, now: float, node: int, t: pm.Track, nv: NodeView) -> None:
        back = self._return_search(now, node, t)
        if back is not None:
            sid, side = back
            self.outbox.append(
                (pm.ModuleId.node(node), pm.AssignTrack(self._cid(), t.track_id, sid, side))
            )
            self._connect(now, sid, side, node, t.track_id, pm.EdgeSource.SEARCH)
            self._last_place.pop((sid, side), None)
            self._log(now, f"strut {sid} {side.name} is back where it left node {node}")
            return
        est = self.estimate
        last = self.last_node_pose.get(node)
        if est is not None and last is not None and last[0] in est.roots:
            # Fig. 6 first branch: the node's pose is known (now, or before it dropped out)
            free = self._free_ends(last[0])
            hit = self.identifier.search(node, t.p_n, {node: last[1]}, {node: last[2]}, free)
            if hit is not None:
                sid, side = hit
                self.outbox.append(
                    (pm.ModuleId.node(node), pm.AssignTrack(self._cid(), t.track_id, sid, side))
                )
                self._connect(now, sid, side, node, t.track_id, pm.EdgeSource.SEARCH)
                return
        self.identifier.open(now, node, t.track_id, t.p_n, nv.q_h_n)

    def _unidentified_struts(self) -> list[int]:
        """Alive struts with a side not yet identified: those an identification round asks."""
        return [
            s
            for s in sorted(self.struts)
            if self.registry.is_alive(pm.ModuleId.strut(s))
            and ((s, Side.LOWER) not in self.edges or (s, Side.UPPER) not in self.edges)
        ]

    def _free_ends(self, root: Any) -> dict[int, tuple[Side, np.ndarray, np.ndarray]]:
        """Struts of the group rooted at ``root`` with one free connector that could hold a node:
        (free side, predicted node centre on it, strut centre), root frame.  A side whose strut
        reports its magnets above the capture height cannot be on a node (as in
        :meth:`_return_search`): offering it to the pose search re-attached a connector that
        was being lifted away, which the strut's next report undid, 10–20 times a second
        (fig18 roll 3: one fused pose 187 mm off)."""
        est = self.estimate
        out = {}
        for sid, pos in est.free_end_position.items():
            if est.strut_root.get(sid) != root:
                continue
            rep = self.struts.get(sid, StrutView()).report
            for side in Side:
                if (sid, side) in self.edges or (sid, side.other) not in self.edges:
                    continue
                if rep is not None and rep.magnet_height[int(side)] > SPEC.magnet_capture_height:
                    continue
                out[sid] = (side, np.asarray(pos), np.asarray(est.strut_position[sid]))
        return out

    def _on_strut_report(self, now: float, sid: int, rep: pm.StrutReport) -> None:
        for side in Side:
            e = self.edges.get((sid, side))
            want = None if e is None else pm.ModuleId.node(e.node)
            says = rep.attached[int(side)]
            retracted = rep.magnet_height[int(side)] >= SPEC.magnet_release_height
            if e is not None and says is None and retracted:
                # the strut's own evidence: that side let go (lifted, or pulled off)
                self._disconnect(now, sid, side, "its magnets are retracted", tell=False)
                self._dormant.pop((sid, side), None)
            elif says != want and want is not None:
                # idempotent retry of AttachSide until the strut reports the attachment
                sv = self.struts[sid]
                if now - sv.attach_sent.get(side, -math.inf) > 0.5:
                    self._send_attach(now, sid, side)
            elif want is None and says is not None:
                # a strut that knows where it sits (after a coordinator restart): recover; one
                # whose side is on no node's tracks holds a stale attachment: tell it
                nv = self.nodes.get(says.num)
                track = None
                if nv is not None and self.registry.is_alive(says):
                    track = next(
                        (t for t in nv.tracks.values() if t.strut_id == sid and t.side == side),
                        None,
                    )
                if track is not None and self._accept_claim(now, says.num, track) is not None:
                    self._connect(now, sid, side, says.num, track.track_id, pm.EdgeSource.RECOVERED)
                elif not self._fresh_start(now) and (
                    now - self._detach_sent.get((sid, side), -math.inf) > 0.5
                ):
                    self._send_detach(now, sid, side)

    def on_command_result(
        self, now: float, peer: pm.ModuleId, command_id: int, ack: pm.CommandAck | None
    ) -> None:
        """The link's outcome of a command sent: its ack (``None``: no ack after every try)."""
        self.behave.on_ack(now, peer, command_id, ack)

    # ------------------------------------------------------------------ periodic
    def tick(self, now: float, *, lag: float = 0.0) -> None:
        """The periodic work at ``now``: connectors whose track vanished, liveness, an
        identification round when due, fusion every :attr:`fusion_interval` s, behaviours.
        ``lag`` (s): how far the caller is behind its socket (the daemon measures it); liveness
        is judged ``lag`` s earlier (:meth:`Registry.expire`), so an overloaded coordinator
        does not time out modules whose datagrams wait unread; and while it is more than a
        fusion interval behind and 𝔾 is still being learnt (edges added since the last fusion)
        or over 10 % of the struts are left out as unfit (their reports still waiting), fusion
        waits for them, up to 10 intervals."""
        for k in [k for k, v in self._last_place.items() if now - v[2] > self.return_window]:
            del self._last_place[k]
        for (sid, side), (node, tid, t) in list(self._leaving.items()):
            if now - t < self.leave_grace:
                continue
            del self._leaving[(sid, side)]
            e = self.edges.get((sid, side))
            if e is not None and e.node == node and e.track_id == tid:
                self._disconnect(now, sid, side, "its track vanished", tell=True)
        for m in self.registry.expire(now, lag):
            self._log(now, f"{m} down (no datagram for {self.registry.timeout} s)")
            if m.kind == pm.ModuleKind.NODE:
                self._drop_node(now, m.num)
            elif m.kind == pm.ModuleKind.STRUT:
                for side in Side:
                    e = self.edges.pop((m.num, side), None)
                    if e is not None:  # dormant: back when the strut is
                        self._dormant[(m.num, side)] = (e.node, e.track_id)
                        with contextlib.suppress(TopologyError):
                            self.topology.disconnect(m.num, side)
        if self.identifier.due(now):
            flag = pm.StrutFlags.ENCODING  # struts answering requests (Identifier.answered)
            enc = {s for s, v in self.struts.items() if v.report and v.report.flags & flag}
            self.outbox.extend(self.identifier.round(now, self._unidentified_struts(), enc))
        since = now - self._last_fusion
        period = self.fusion_period() if since >= self.moving_fusion_interval else math.inf
        # behind its socket while 𝔾 is still being learnt (edges added since the last fusion)
        # or many struts' reports have not arrived (a restart, a starved process; a fusion of
        # a fragmented 𝔾 costs ~10x a whole one): those reports come first, fusion waits (at
        # most 10 intervals) for them
        learning = len(self.edges) != self._edges_at_fusion
        waiting = lag > self.fusion_interval and (
            learning or len(self.unfit) > 0.1 * len(self.struts)
        )
        if since >= period and not (waiting and since < 10 * self.fusion_interval):
            # keep the phase (late ticks of an overloaded loop still fuse at the configured
            # rate on average); after a gap of two intervals or more, restart it at now
            late = since >= 2.0 * period
            self._last_fusion = now if late else self._last_fusion + period
            self._edges_at_fusion = len(self.edges)
            self.fuse(now)
        self.behave.tick(now, self.topology, self.registry.is_alive)
        self.outbox.extend(self.behave.drain())
        self._log_behaviour(now)

    def moving(self) -> bool:
        """Whether the structure moves: a behaviour runs, or a strut's last report has a wheel
        turning faster than :attr:`moving_wheel_speed` (the Eq. 7 drive of node–strut
        rotation)."""
        if self.behave.running:
            return True
        lim = self.moving_wheel_speed
        for sv in self.struts.values():
            rep = sv.report
            if rep is not None and max(abs(w) for w in rep.wheel_speed) > lim:
                return True
        return False

    def fusion_period(self) -> float:
        """The fusion interval now (s): :attr:`moving_fusion_interval` while the structure
        :meth:`moving` (longer for a large configuration: :attr:`moving_fusion_s_per_module`,
        never longer than standing), else :attr:`fusion_interval`.  A fused pose is as old as
        the last fusion, and the error of a moving strut grows with that age."""
        if not self.moving():
            return self.fusion_interval
        size = (len(self.nodes) + len(self.struts)) * self.moving_fusion_s_per_module
        return min(self.fusion_interval, max(self.moving_fusion_interval, size))

    def _log_behaviour(self, now: float) -> None:
        """One event per behaviour step and outcome (the daemon logs events)."""
        run = self.behave.run
        if run is None:
            return
        seen = (run.behaviour.name, run.phase, run.sequencer.step)
        if seen == self._behave_seen:
            return
        self._behave_seen = seen
        steps = len(run.behaviour.steps())
        what = f"step {run.sequencer.step + 1}/{steps}"
        self._log(now, f"behaviour {seen[0]} {run.phase.name.lower()}: {run.detail or what}")

    def estimates(self) -> Any:
        from .fusion import ModuleEstimates, reported_covariance

        q_h_n = {n: v.q_h_n for n, v in self.nodes.items() if n in self.topology.nodes()}
        q_h_s: dict[int, tuple[int, Any]] = {}
        yaw: dict[int, float] = {}
        cov: dict[int, Any] = {}  # the struts' own accuracy (StrutReport 1.1 fields), if sent
        yaw_var: dict[int, float] = {}
        for sid in self.topology.struts():
            sv = self.struts.get(sid)
            if sv is None or sv.report is None or sv.report.ref_node is None:
                continue
            q_h_s[sid] = (sv.report.ref_node.num, sv.report.q_h_s)
            c = reported_covariance(sv.report.q_h_s_cov)
            if c is not None:
                cov[sid] = c
            if sv.report.yaw_diff is not None:
                yaw[sid] = sv.report.yaw_diff
                if sv.report.yaw_var is not None:
                    yaw_var[sid] = sv.report.yaw_var
        return ModuleEstimates(q_h_n, q_h_s, yaw, q_h_s_cov=cov, yaw_var=yaw_var)

    def _topology_without(self, struts: set[int]) -> Topology:
        """A copy of 𝔾 without ``struts`` (for isolating a fusion failure, and leaving out the
        unfit struts).  The last few copies are kept while 𝔾 does not change, with the group
        plans cached on them: a copy built afresh per fusion costs its plans every time
        (~0.2 s at 600 modules), which under overload starves the reports that would make the
        struts fit again."""
        key = (self.topology.version, frozenset(struts))
        cache = self._without_cache
        topo = cache.get(key)
        if topo is None:
            if len(cache) >= 4 or any(k[0] != key[0] for k in cache):
                cache.clear()
            topo = cache[key] = self.topology.without(struts)
        return topo

    def _fuse_on(self, topo: Topology, est: Any) -> Any:
        """Alg. 1 on ``topo`` (+ Eq. 20; an optimiser failure keeps the tree estimate)."""
        from .fusion import FusionError, fuse

        res = fuse(topo, est)
        if self.use_optimiser:
            try:
                from .optimise import optimise

                opt = optimise(topo, est)
                res = getattr(opt, "estimate", res)
            except (FusionError, ValueError, ImportError, TypeError, ArithmeticError) as exc:
                self.last_fusion_error = f"optimise: {exc}"
        return res

    #: what a fusion may raise on estimates that do not fit the topology
    _FUSION_ERRORS = (ValueError, KeyError, IndexError, ArithmeticError, np.linalg.LinAlgError)

    def fuse(self, now: float) -> None:
        """Alg. 1 (+ Eq. 20 when there are cycles) on the current topology and reports.

        A failure is isolated: the struts of :attr:`excluded` are left out first (for
        :attr:`exclude_for` s, then the whole 𝔾 is tried again); if 𝔾 still fails, the strut
        the error names and then the newest edges are left out one at a time until the rest
        fuses, and that strut is excluded and reported (``events``, ``last_fusion_error``)."""
        if not self.topology.struts():
            return
        self.excluded = {s: v for s, v in self.excluded.items() if v[0] > now}
        est = self.estimates()
        from .fusion import unfit_struts

        # struts whose estimates cannot fit 𝔾 now (an AttachSide still on its way, say) are
        # left out up front: a transition of many struts costs one fusion, not a search
        self.unfit = unfit_struts(self.topology, est)
        skip = set(self.excluded) | set(self.unfit)
        topo = self._topology_without(skip) if skip else self.topology
        try:
            res = self._fuse_on(topo, est)
        except self._FUSION_ERRORS as exc:
            self.fusion_errors += 1
            self.last_fusion_error = str(exc)[:200]
            res = self._isolate(now, est, exc)
            if res is None:
                return
        self.estimate = res
        self.fused_at = now
        self.fusion_runs += 1
        for n, pos in res.node_position.items():
            self.last_node_pose[n] = (
                res.node_root.get(n),
                np.asarray(pos),
                np.asarray(res.node_orientation[n]),
            )

    def _isolate(self, now: float, est: Any, exc: Exception, tries: int = 12) -> Any:
        named = [int(m) for m in re.findall(r"strut (\d+)", str(exc))]
        last: dict[int, float] = {}
        for (sid, _side), e in self.edges.items():
            last[sid] = max(last.get(sid, -math.inf), e.t)
        newest = sorted(last, key=lambda s: -last[s])
        order = list(dict.fromkeys([*named, *newest]))
        for sid in order[:tries]:
            if sid in self.excluded or not self.topology.has_strut(sid):
                continue
            try:
                res = self._fuse_on(self._topology_without({sid, *self.excluded}), est)
            except self._FUSION_ERRORS:
                continue
            why = str(exc)[:120]
            self.excluded[sid] = (now + self.exclude_for, why)
            self._log(now, f"fusion left out strut {sid}: {why}")
            return res
        return None

    # ------------------------------------------------------------------ status
    def topology_edges(self) -> list[pm.TopologyEdge]:
        out = []
        for sid in sorted(set(self.struts) | set(self.topology.struts())):
            lo, up = self.edges.get((sid, Side.LOWER)), self.edges.get((sid, Side.UPPER))
            any_e = lo or up
            src = any_e.source if any_e is not None else pm.EdgeSource.NONE
            out.append(
                pm.TopologyEdge(
                    sid,
                    pm.ModuleId.node(lo.node) if lo else None,
                    pm.ModuleId.node(up.node) if up else None,
                    lo.track_id if lo else None,
                    up.track_id if up else None,
                    src,
                )
            )
        return out

    def poses(self) -> list[pm.PoseRecord]:
        est = self.estimate
        if est is None:
            return []
        out = []
        for n, p in est.node_position.items():
            out.append(
                pm.PoseRecord(
                    pm.ModuleId.node(n),
                    _v3(p),
                    _q4(est.node_orientation[n]),
                )
            )
        for s, p in est.strut_position.items():
            out.append(
                pm.PoseRecord(
                    pm.ModuleId.strut(s),
                    _v3(p),
                    _q4(est.strut_orientation[s]),
                )
            )
        return out

    def snapshot_content(self, now: float) -> SnapshotContent:
        """The state to report: registry, topology edges, fused poses, own link drops."""
        root = None
        if self.estimate is not None and self.estimate.roots:
            root = pm.ModuleId.node(self.estimate.roots[0])
        return SnapshotContent(
            int(now * 1e9),
            root,
            self.registry.states(now),
            self.topology_edges(),
            self.poses(),
            self.link_drops,
            behaviours=self.behave.states(now, self.topology),
        )

    def snapshot(self, now: float, query_id: int) -> list[pm.StateSnapshot]:
        """The whole state as self-contained chunks, packed greedily up to the datagram limit
        (a StatusQuery is answered from :attr:`status`, a bounded number at a time)."""
        self._snapshot_id += 1
        c = self.snapshot_content(now)
        return snapshot_chunks(
            query_id=query_id,
            snapshot_id=self._snapshot_id,
            stamp_ns=c.stamp_ns,
            root=c.root,
            modules=c.modules,
            edges=c.edges,
            poses=c.poses,
            drops=c.drops,
        )

    def drain(self) -> list[Out]:
        out, self.outbox = self.outbox, []
        return out
