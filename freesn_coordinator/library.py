"""Library-based behaviours (paper Sec. V-B, Fig. 11): match, map and sequence meta-tasks.

A *behaviour file* (TOML, shipped ones in ``freesn_coordinator/behaviours/``) names a
configuration — abstract node and strut names, each strut's lower and upper node (or a free end) —
and a sequence of parameterised meta-tasks.  The coordinator

1. **matches** the live topology 𝔾 of a group against the library (:func:`candidates`): a behaviour
   fits when its configuration is isomorphic to the group's graph, virtual nodes to free ends;
2. **maps** behaviour modules to actual modules (:class:`Mapping`): node names to ``node_id``, strut
   names to ``strut_id`` *and direction*: a strut mounted the other way round has its sides swapped,
   so "lower vehicle of s1" is sent to the side that is actually on the intended node.  A
   symmetric configuration fits in several ways; :func:`match` lists them in node order, and
   :func:`toward` orders them by geometry when the file names its ``front`` (the nodes that
   lead): first the mapping whose front is ahead along a requested travel direction;
3. **sequences** the tasks (:class:`Sequencer`, sans-IO): tasks between two ``sync`` tasks form one
   step and run in parallel; a step ends when every task in it is reported done (or a ``wait``
   elapses); a step that exceeds its timeout fails the behaviour.

Meta-tasks (``kind``): ``vehicle`` (drive a connector to a unit-vector target in its node's H or N
frame, optional heading — Sec. V-A controller), ``hinge`` (turn the strut about the hinge line
``axis`` through its node until its vehicle is at ``target``, both unit vectors in the node's H or
N frame, or by ``angle_deg`` open-loop; optional ``rate_deg_s``, and ``tip_max_deg``: fail the
step when the vehicle's node tilts more than that; align the vehicle's x axis
normal to the hinge, then constant Eq. 26 wheel speeds — :mod:`freesn_agent.control.hinge`; for
a triangle turning about an edge, Fig. 18, or a node rolling under a strut, Fig. 17), ``magnet``
(magnet height, m), ``drive`` (raw wheel speeds for a duration), ``wait`` (seconds), ``sync``
(barrier), and the two configuration changes
(Fig. 17, 18): ``connect`` (strut side + behaviour node: done once the coordinator's topology has
that edge, i.e. once it is re-identified like any new connection) and ``disconnect`` (strut side:
done once the edge is gone).  A configuration change is made by the tasks before it (a magnet or
vehicle task); the ``connect``/``disconnect`` task is the wait for it, so the step after the
``sync`` that follows it starts only on the new topology.  The sequencer emits
:class:`CommandIntent` objects; the runner (:mod:`freesn_coordinator.behave`) turns them into
protocol commands and reports completion with :meth:`Sequencer.task_done`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from collections.abc import Mapping as MappingT
from dataclasses import dataclass, field
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

import networkx as nx
import numpy as np
from networkx.algorithms import isomorphism

from freesn_agent.errors import ConfigError
from freesn_agent.ids import Side
from freesn_agent.schema import Checker, read_toml

from .topology import is_virtual

__all__ = [
    "Behaviour",
    "CommandIntent",
    "Mapping",
    "Sequencer",
    "StrutSpec",
    "Task",
    "candidates",
    "load_behaviour",
    "load_library",
    "match",
    "mismatch",
    "toward",
]

TASK_KINDS = ("vehicle", "hinge", "magnet", "drive", "wait", "sync", "connect", "disconnect")
_TASK_KEYS: dict[str, set[str]] = {
    "vehicle": {"kind", "strut", "side", "target", "frame", "heading", "timeout_s"},
    "hinge": {
        "kind",
        "strut",
        "side",
        "target",
        "angle_deg",
        "axis",
        "rate_deg_s",
        "tip_max_deg",
        "frame",
        "timeout_s",
    },
    "magnet": {"kind", "strut", "side", "height_m", "timeout_s"},
    "drive": {"kind", "strut", "side", "left_rad_s", "right_rad_s", "duration_s"},
    "wait": {"kind", "seconds"},
    "sync": {"kind", "timeout_s"},
    "connect": {"kind", "strut", "side", "node", "timeout_s"},
    "disconnect": {"kind", "strut", "side", "timeout_s"},
}


@dataclass(frozen=True)
class StrutSpec:
    """A strut of a behaviour's configuration: nodes on its lower/upper side (None = free end)."""

    name: str
    lower: str | None
    upper: str | None


@dataclass(frozen=True, eq=False)
class Task:
    """One meta-task; ``params`` holds the kind-specific fields (SI units)."""

    index: int
    kind: str
    strut: str | None = None
    side: Side | None = None
    params: MappingT[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class Behaviour:
    """A library behaviour: configuration and task sequence."""

    name: str
    description: str
    nodes: tuple[str, ...]
    struts: tuple[StrutSpec, ...]
    tasks: tuple[Task, ...]
    step_timeout_s: float = 120.0
    #: nodes that lead when the behaviour travels, listed right to left seen from behind (file
    #: key ``behaviour.front``; empty: the behaviour names no front, :func:`toward` keeps order)
    front: tuple[str, ...] = ()

    def graph(self) -> nx.MultiGraph:
        """Undirected multigraph of the configuration; free ends become ``("free", strut)``."""
        g = nx.MultiGraph()
        for n in self.nodes:
            g.add_node(n, virtual=False)
        for s in self.struts:
            a = s.lower if s.lower is not None else ("free", s.name)
            b = s.upper if s.upper is not None else ("free", s.name)
            for end in (a, b):
                if isinstance(end, tuple):
                    g.add_node(end, virtual=True)
            g.add_edge(a, b, key=s.name)
        return g

    def steps(self) -> list[list[Task]]:
        """Tasks grouped into parallel steps separated by ``sync`` tasks."""
        out: list[list[Task]] = [[]]
        for t in self.tasks:
            if t.kind == "sync":
                if out[-1]:
                    out.append([])
            else:
                out[-1].append(t)
        return [s for s in out if s]


def _unit_vector(v: Checker, raw: Any, where: str) -> tuple[float, ...]:
    vec = v.vector(raw, where)
    norm = math.sqrt(float(vec @ vec))
    if norm < 1e-9:
        raise v.err(where, "must not be the zero vector")
    return tuple(float(x) / norm for x in vec)


def _frame(v: Checker, raw: Any, where: str) -> str:
    frame = v.string(raw.get("frame", "H"), f"{where}.frame").upper()
    if frame not in ("H", "N"):
        raise v.err(f"{where}.frame", "must be 'H' or 'N'")
    return frame


def _parse_task(v: Checker, i: int, raw: Any, struts: set[str], nodes: tuple[str, ...]) -> Task:
    where = f"task[{i}]"
    raw = v.table(raw, where, required={"kind"})
    kind = v.string(raw["kind"], f"{where}.kind", choices=TASK_KINDS)
    v.table(raw, where, allowed=_TASK_KEYS[kind])
    params: dict[str, Any] = {}
    if "timeout_s" in raw:
        params["timeout_s"] = v.number(raw["timeout_s"], f"{where}.timeout_s", 0.0, 3600.0)
    if kind in ("wait", "sync"):
        if kind == "wait":
            v.table(raw, where, required={"seconds"})
            params["seconds"] = v.number(raw["seconds"], f"{where}.seconds", 0.0, 3600.0)
        return Task(i, kind, params=params)
    v.table(raw, where, required={"strut", "side"})
    strut = v.string(raw["strut"], f"{where}.strut")
    if strut not in struts:
        raise v.err(f"{where}.strut", f"{strut!r} is not a strut of the configuration")
    side_raw = raw["side"]
    side = v.side(side_raw.lower() if isinstance(side_raw, str) else side_raw, f"{where}.side")
    if kind == "connect":
        v.table(raw, where, required={"node"})
        node = v.string(raw["node"], f"{where}.node")
        if node not in nodes:
            raise v.err(f"{where}.node", f"{node!r} is not a node of the configuration")
        params["node"] = node
    elif kind == "vehicle":
        v.table(raw, where, required={"target"})
        params["target"] = _unit_vector(v, raw["target"], f"{where}.target")
        params["frame"] = _frame(v, raw, where)
        if "heading" in raw:  # the file gives degrees
            params["heading"] = math.radians(v.number(raw["heading"], f"{where}.heading"))
    elif kind == "hinge":
        v.table(raw, where, required={"axis"})
        params["axis"] = _unit_vector(v, raw["axis"], f"{where}.axis")
        params["frame"] = _frame(v, raw, where)
        if ("target" in raw) == ("angle_deg" in raw):
            raise v.err(where, "a hinge task needs either target or angle_deg")
        if "target" in raw:
            t, u = _unit_vector(v, raw["target"], f"{where}.target"), params["axis"]
            if abs(sum(a * b for a, b in zip(t, u, strict=True))) > math.cos(math.radians(5.0)):
                raise v.err(f"{where}.axis", "is within 5 degrees of the target: no turn about it")
            params["target"] = t
        else:  # the file gives degrees
            ang = v.number(raw["angle_deg"], f"{where}.angle_deg", -3600.0, 3600.0)
            params["angle"] = math.radians(ang)
        if "rate_deg_s" in raw:
            rate = v.number(raw["rate_deg_s"], f"{where}.rate_deg_s", 0.0, 60.0, open_lo=True)
            params["rate"] = math.radians(rate)
        if "tip_max_deg" in raw:  # fail when the vehicle's node tilts more (hinge.HingeGang)
            tip = v.number(raw["tip_max_deg"], f"{where}.tip_max_deg", 0.0, 90.0, open_lo=True)
            params["tip_max"] = math.radians(tip)
    elif kind == "magnet":
        v.table(raw, where, required={"height_m"})
        params["height_m"] = v.number(raw["height_m"], f"{where}.height_m", -0.015, 0.010)
    elif kind == "drive":
        v.table(raw, where, required={"left_rad_s", "right_rad_s", "duration_s"})
        for k in ("left_rad_s", "right_rad_s"):
            params[k] = v.number(raw[k], f"{where}.{k}", -1e3, 1e3)
        params["duration_s"] = v.number(raw["duration_s"], f"{where}.duration_s", 0.0, 60.0)
    return Task(i, kind, strut=strut, side=side, params=params)


def _front(v: Checker, raw: Any, nodes: tuple[str, ...]) -> tuple[str, ...]:
    if not isinstance(raw, list):
        raise v.err("behaviour.front", "must be a list of node names")
    out = tuple(v.string(n, f"behaviour.front[{i}]") for i, n in enumerate(raw))
    for i, n in enumerate(out):
        if n not in nodes:
            raise v.err(f"behaviour.front[{i}]", f"{n!r} is not a node of the configuration")
    if len(set(out)) != len(out):
        raise v.err("behaviour.front", "has duplicates")
    return out


def parse_behaviour(data: MappingT[str, Any], source: str = "behaviour") -> Behaviour:
    """Check a parsed behaviour TOML document; :class:`ConfigError` names the bad key."""
    v = Checker(source)
    doc = v.table(dict(data), "", {"behaviour", "configuration", "task"}, {"behaviour"})
    head = v.sub(doc, "behaviour", allowed={"name", "description", "step_timeout_s", "front"},
                 required={"name"})  # fmt: skip
    name = v.string(head["name"], "behaviour.name")
    conf = v.table(doc.get("configuration"), "configuration", {"nodes", "struts"},
                   {"nodes", "struts"})  # fmt: skip
    if not isinstance(conf["nodes"], list):
        raise v.err("configuration.nodes", "must be a list of node names")
    nodes = tuple(v.string(n, f"configuration.nodes[{i}]") for i, n in enumerate(conf["nodes"]))
    if len(set(nodes)) != len(nodes):
        raise v.err("configuration.nodes", "has duplicates")
    struts = []
    for i, s in enumerate(v.tables(conf, "struts", "configuration")):
        where = f"configuration.struts[{i}]"
        v.table(s, where, {"name", "lower", "upper"}, {"name"})
        lo, up = s.get("lower") or None, s.get("upper") or None
        for side_name, n in (("lower", lo), ("upper", up)):
            if n is not None and n not in nodes:
                raise v.err(f"{where}.{side_name}", f"unknown node {n!r}")
        if lo is None and up is None:
            raise v.err(where, "a strut needs at least one node")
        if lo is not None and lo == up:
            raise v.err(where, f"lower and upper are the same node {lo!r}")
        struts.append(StrutSpec(v.string(s["name"], f"{where}.name"), lo, up))
    names = [s.name for s in struts]
    if len(set(names)) != len(names):
        raise v.err("configuration.struts", "has duplicate names")
    tasks = tuple(
        _parse_task(v, i, t, set(names), nodes) for i, t in enumerate(v.tables(doc, "task"))
    )
    return Behaviour(
        name=name,
        description=v.string(head.get("description", ""), "behaviour.description"),
        nodes=nodes,
        struts=tuple(struts),
        tasks=tasks,
        front=_front(v, head.get("front", []), nodes),
        step_timeout_s=v.number(
            head.get("step_timeout_s", 120.0),
            "behaviour.step_timeout_s",
            0.0,
            86400.0,
            open_lo=True,
        ),
    )


def load_behaviour(path: str | Path | Traversable, src: str | None = None) -> Behaviour:
    """Load and check one behaviour file (``src`` names it in errors; default: the path)."""
    return parse_behaviour(read_toml(path, src), str(path) if src is None else src)


def load_library(
    extra: Iterable[str | Path] = (), errors: list[str] | None = None
) -> list[Behaviour]:
    """The shipped behaviours plus those in ``extra`` files, sorted by name.

    A bad file raises its :class:`ConfigError` (naming the file, the task index and the key);
    with ``errors`` given it is refused instead: left out, its error text appended there (the
    coordinator daemon keeps running with the good files)."""
    out = []

    def one(path: str | Path | Traversable, src: str | None) -> None:
        try:
            out.append(load_behaviour(path, src))
        except ConfigError as exc:
            if errors is None:
                raise
            errors.append(str(exc))

    root = resources.files("freesn_coordinator").joinpath("behaviours")
    for entry in sorted(root.iterdir(), key=lambda e: e.name):
        if entry.name.endswith(".toml"):
            one(entry, entry.name)
    for p in extra:
        one(p, None)
    return sorted(out, key=lambda b: b.name)


@dataclass(frozen=True)
class Mapping:
    """Behaviour modules -> actual modules.  ``struts[name] = (strut_id, flipped)``."""

    behaviour: str
    nodes: MappingT[str, int]
    struts: MappingT[str, tuple[int, bool]]

    def actual_side(self, strut: str, side: Side) -> Side:
        """The actual side of the strut that plays ``side`` in the behaviour."""
        return side.other if self.struts[strut][1] else side


def _group_graph(topology_graph: nx.MultiDiGraph) -> nx.MultiGraph:
    g = nx.MultiGraph()
    for n in topology_graph.nodes:
        g.add_node(n, virtual=is_virtual(n))
    for u, v, k in topology_graph.edges(keys=True):
        g.add_edge(u, v, key=k)
    return g


def match(behaviour: Behaviour, topology_graph: nx.MultiDiGraph) -> list[Mapping]:
    """Every mapping of ``behaviour``'s configuration onto one group's topology graph.

    ``topology_graph`` is a MultiDiGraph as kept by :class:`~freesn_coordinator.topology.Topology`
    (edges lower-node -> upper-node, key = strut_id, :class:`VirtualNode` free ends); pass one
    connected group.  Node correspondences come from networkx's VF2 multigraph matcher; parallel
    struts between the same pair are assigned in id order.  Mappings are returned in a
    deterministic order (sorted by node assignment).
    """
    bg = behaviour.graph()
    ag = _group_graph(topology_graph)
    if bg.number_of_nodes() != ag.number_of_nodes() or bg.number_of_edges() != ag.number_of_edges():
        return []
    gm = isomorphism.MultiGraphMatcher(ag, bg, node_match=lambda a, b: a["virtual"] == b["virtual"])
    out: dict[tuple[tuple[str, int], ...], Mapping] = {}
    for a2b in gm.isomorphisms_iter():
        b2a = {b: a for a, b in a2b.items()}
        nodes = {n: int(b2a[n]) for n in behaviour.nodes}
        struts: dict[str, tuple[int, bool]] = {}
        used: set[int] = set()
        ok = True
        for s in behaviour.struts:
            lo = b2a[s.lower if s.lower is not None else ("free", s.name)]
            up = b2a[s.upper if s.upper is not None else ("free", s.name)]
            options = sorted(
                [(k, False) for k in topology_graph.get_edge_data(lo, up, default={})]
                + [(k, True) for k in topology_graph.get_edge_data(up, lo, default={})]
            )
            options = [(k, f) for k, f in options if k not in used]
            if not options:
                ok = False
                break
            struts[s.name] = options[0]
            used.add(options[0][0])
        if ok:
            key = tuple(sorted(nodes.items()))
            out.setdefault(key, Mapping(behaviour.name, nodes, struts))
    return [out[k] for k in sorted(out)]


def _shape(g: nx.MultiGraph, degrees: bool) -> str:
    real = [n for n, d in g.nodes(data=True) if not d["virtual"]]
    free = g.number_of_nodes() - len(real)
    out = f"{len(real)} nodes, {g.number_of_edges()} struts, {free} free"
    if degrees:
        out += f", degrees {sorted((int(g.degree(n)) for n in real), reverse=True)}"
    return out


def mismatch(behaviour: Behaviour, groups: Iterable[nx.MultiDiGraph]) -> str:
    """Why ``behaviour`` matches none of ``groups`` (the topology's connected groups), for a
    refusal: its shape (nodes, struts, free ends; node degrees when those agree) against each
    group's, e.g. ``needs 4 nodes, 7 struts, 1 free; has 4 nodes, 6 struts, 0 free``."""
    bg = behaviour.graph()
    gs = [_group_graph(g) for g in groups]
    if not gs:
        return f"needs {_shape(bg, False)}; the topology has no strut"
    same = any(_shape(g, False) == _shape(bg, False) for g in gs)
    return f"needs {_shape(bg, same)}; has " + " / ".join(_shape(g, same) for g in gs)


def toward(
    behaviour: Behaviour,
    mappings: Iterable[Mapping],
    positions: MappingT[int, Any],
    travel: Any,
    up: Any = (0.0, 0.0, 1.0),
) -> list[Mapping]:
    """``mappings`` best first for travelling along ``travel`` (3,) (W, any length): the one
    whose :attr:`Behaviour.front` nodes lead — their mean ahead of the mean of all the
    behaviour's nodes along ``travel`` projected normal to ``up`` — and, among those leading
    equally (leads rounded to the mm: mirror images, a front listed right to left), whose first
    front node lies furthest to the right (``travel × up``) of its last.  ``positions``: node
    id -> (3,) m, in one frame with ``up`` vertical (W, or a fused estimate's root frame H_r,
    Sec. IV-C), ``travel`` in the same frame.  Without a front, or without a position for
    every node, the order is kept (node order, :func:`match`)."""
    maps = list(mappings)
    u = np.asarray(up, dtype=np.float64)
    u = u / np.linalg.norm(u)
    d = np.asarray(travel, dtype=np.float64)
    d = d - (d @ u) * u  # the travel over the ground
    if not behaviour.front or not np.linalg.norm(d) > 0.0:
        return maps
    d = d / np.linalg.norm(d)
    right = np.cross(d, u)

    def score(m: Mapping) -> tuple[float, float]:
        p = {n: np.asarray(positions[m.nodes[n]], dtype=np.float64) for n in behaviour.nodes}
        lead = float((np.mean([p[n] for n in behaviour.front], axis=0)
                      - np.mean(list(p.values()), axis=0)) @ d)  # fmt: skip
        side = float((p[behaviour.front[0]] - p[behaviour.front[-1]]) @ right)
        return round(lead, 3), side  # mm steps: equal leads fall to the handedness

    if any(m.nodes[n] not in positions for m in maps for n in behaviour.nodes):
        return maps
    return sorted(maps, key=score, reverse=True)  # stable: ties keep node order


def candidates(
    library: Iterable[Behaviour], topology_graph: nx.MultiDiGraph
) -> list[tuple[Behaviour, list[Mapping]]]:
    """Behaviours of ``library`` that fit the group, each with its mappings."""
    res = []
    for b in library:
        m = match(b, topology_graph)
        if m:
            res.append((b, m))
    return res


@dataclass(frozen=True)
class CommandIntent:
    """A command the runner should send (``kind`` vehicle / magnet / drive) or a topology change
    to wait for (``connect``, ``params["node"]`` the actual node id / ``disconnect``), on actual
    modules."""

    task_index: int
    kind: str
    strut_id: int
    side: Side
    params: MappingT[str, Any]


class Sequencer:
    """Runs a mapped behaviour step by step (sans-IO; times in seconds of any monotonic clock).

    ``poll(now)`` returns the intents to send when a step starts; the caller reports finished
    tasks with :meth:`task_done`.  ``state`` is ``"idle"``, ``"running"``, ``"done"`` or
    ``"failed"`` (``failure`` says why).
    """

    def __init__(self, behaviour: Behaviour, mapping: Mapping) -> None:
        if mapping.behaviour != behaviour.name:
            raise ValueError("mapping belongs to another behaviour")
        self.behaviour = behaviour
        self.mapping = mapping
        self._steps = behaviour.steps()
        self._step = -1
        self._pending: set[int] = set()
        self._step_started = 0.0
        self._wait_until = 0.0
        self.state = "idle"
        self.failure = ""

    @property
    def step(self) -> int:
        """Index of the running step (−1 before the start)."""
        return self._step

    @property
    def pending(self) -> frozenset[int]:
        """Task indices of the current step not yet reported done."""
        return frozenset(self._pending)

    def task_done(self, task_index: int) -> None:
        self._pending.discard(task_index)

    def fail(self, reason: str) -> None:
        self.state, self.failure = "failed", reason

    def _timeout(self, tasks: list[Task]) -> float:
        t = [float(x.params["timeout_s"]) for x in tasks if "timeout_s" in x.params]
        return max(t) if t else self.behaviour.step_timeout_s

    def poll(self, now: float) -> list[CommandIntent]:
        """Advance; return the intents of a step that starts now (empty otherwise)."""
        if self.state in ("done", "failed"):
            return []
        if self.state == "running" and (self._pending or now < self._wait_until):
            if now - self._step_started > self._timeout(self._steps[self._step]):
                limit = self._timeout(self._steps[self._step])
                self.fail(f"timed out after {limit:g} s waiting for tasks {sorted(self._pending)}")
            return []
        self.state = "running"
        self._step += 1
        if self._step >= len(self._steps):
            self.state = "done"
            return []
        tasks = self._steps[self._step]
        self._step_started = now
        # wait tasks and timed wheel drives end by the clock, not by a report
        self._wait_until = now + max(
            (
                t.params["seconds"] if t.kind == "wait" else t.params["duration_s"]
                for t in tasks
                if t.kind in ("wait", "drive")
            ),
            default=0.0,
        )
        intents = []
        self._pending = set()
        for t in tasks:
            if t.kind == "wait":
                continue
            assert t.strut is not None and t.side is not None
            strut_id, _ = self.mapping.struts[t.strut]
            side = self.mapping.actual_side(t.strut, t.side)
            params = dict(t.params)
            params.pop("timeout_s", None)
            if t.kind == "connect":
                params["node"] = self.mapping.nodes[str(t.params["node"])]
            intents.append(CommandIntent(t.index, t.kind, strut_id, side, params))
            if t.kind != "drive":
                self._pending.add(t.index)
        return intents
