"""Scenarios: TOML descriptions of a FreeSN set-up, shipped in ``freesn_sim/scenarios``.

A scenario names its nodes (pose in W, fixed or not), its struts (magnet heights, variation seed),
the connections between them and optional motion scripts (waypoints) for the evaluations.
:func:`load_scenario` validates everything and raises :class:`~freesn_agent.errors.ConfigError`
with a message naming the field (``connections[2].p_n: ...``; list indices are 0-based);
:meth:`Scenario.build_world` builds a :class:`~freesn_sim.world.World` closed to 1e-9 m.

Schema (SI units, degrees only where the key says ``_deg``)::

    name = "triangle"                   # must match the file name for shipped scenarios
    description = "..."                 # one line
    reference = "Fig. 16"               # optional: where in the paper
    notes = "..."                       # optional: how the paper was read

    [[nodes]]
    id = 1                              # int ≥ 0, unique among nodes
    position = [x, y, z]                # m, world frame W (z up)
    orientation_deg = [yaw, pitch, roll]  # optional, intrinsic ZYX Euler angles (default 0)
    fixed = true                        # optional (default false): held by the base / ground

    [[struts]]
    id = 1                              # int ≥ 0, unique among struts
    magnet_height = [lower, upper]      # optional, m, Table I range (default [0, 0])
    variation_seed = 7                  # optional: StrutVariation.draw(id, seed); default: the
                                        #   seed given to build_world
    fixed = false                       # optional
    position = [x, y, z]                # only for a strut with no connection (both sides free)
    orientation_deg = [yaw, pitch, roll]  # idem

    [[connections]]
    strut = 1
    side = "lower"                      # "lower" | "upper"
    node = 1
    p_n = [x, y, z]                     # unit vector, node frame (or polar_deg + azimuth_deg);
                                        #   derived from the node positions (and checked, if
                                        #   given) when the strut's other side is attached too
    heading_deg = 0.0                   # optional vehicle heading; at most one per strut
                                        #   (the other side's follows from the rigid strut)

    [[motions]]                         # run in order by `freesn swarm` once identified
    name = "helix"                      # optional
    kind = "vehicle"                    # optional (default): drive a connector (a command)
    strut = 1
    side = "lower"                      # the vehicle that follows the waypoints
    dwell_s = 2.0                       # optional: time budget per waypoint (default 2 s)
    waypoints = [[x, y, z], ...]        # unit vectors in the H frame of that side's node, or
    helix = { polar_start_deg = 20, polar_end_deg = 80, turns = 3, points = 73,
              azimuth_start_deg = 0 }   # a spherical helix (Fig. 14), or
    circle = { polar_deg = 65, azimuth_deg = 0, radius_deg = 8, points = 9 }, or
    toward_node = 4                     # the direction to node 4 (the strut's far end reaches
                                        #   it: 2·l_S away), taken from the world when it starts
    wait_s = 0.0                        # optional, every kind: pause after the motion

    [[motions]]
    kind = "magnet"                     # move one side's magnets (a MagnetHeight command):
    strut = 1                           #   up past the holding limit (8 mm) lets go, down to
    side = "lower"                      #   ≤ 5 mm near a node is pulled onto it
    height_m = 0.009

    [[motions]]
    kind = "remove"                     # by hand: pull the strut off (both sides) and carry it
    strut = 2                           #   away; "replace" puts it back where it was

    [[motions]]
    kind = "wait"                       # nothing happens for wait_s
    wait_s = 5.0

Unit vectors may be written rounded: a norm within 1e-3 of 1 is accepted and normalised; further
off is an error ("not on the unit sphere").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent import quat
from freesn_agent.errors import ConfigError
from freesn_agent.ids import Side
from freesn_agent.schema import Checker, read_toml
from freesn_agent.spec import SPEC, ModuleSpec

from .world import World

F64 = NDArray[np.float64]

ASSEMBLY_TOL = 1e-3  # m, accepted node-distance mismatch of a strut joining two nodes
DIRECTION_TOL = math.radians(0.5)  # accepted angle between a given p_n and the derived one
DEFAULT_DWELL_S = 2.0

_TOP = {"name", "description", "reference", "notes", "nodes", "struts", "connections", "motions"}
_NODE = {"id", "position", "orientation_deg", "fixed"}
_STRUT = {"id", "magnet_height", "variation_seed", "fixed", "position", "orientation_deg"}
_CONN = {"strut", "side", "node", "p_n", "polar_deg", "azimuth_deg", "heading_deg"}
_MOTION = {
    "name",
    "kind",
    "strut",
    "side",
    "dwell_s",
    "waypoints",
    "helix",
    "circle",
    "toward_node",
    "height_m",
    "wait_s",
}
#: motion kinds: commands to an agent (vehicle, magnet) or external acts (remove, replace, wait)
MOTION_KINDS = ("vehicle", "magnet", "remove", "replace", "wait")
_HELIX = {"polar_start_deg", "polar_end_deg", "turns", "points", "azimuth_start_deg"}
_CIRCLE = {"polar_deg", "azimuth_deg", "radius_deg", "points"}


@dataclass(frozen=True)
class NodeSpec:
    """A node of a scenario: ``position`` (3,) m in W, ``q_w_n`` (4,), ``fixed``."""

    id: int
    position: F64
    q_w_n: F64
    fixed: bool


@dataclass(frozen=True)
class StrutSpec:
    """A strut: magnet heights (lower, upper) m, variation seed (``None``: the build seed),
    ``fixed``; ``position``/``q_w_s`` only when neither connector is attached."""

    id: int
    magnet_height: tuple[float, float]
    variation_seed: int | None
    fixed: bool
    position: F64 | None
    q_w_s: F64 | None


@dataclass(frozen=True)
class ConnectionSpec:
    """A connector attached to a node; ``p_n`` (3,) or ``None`` (derived), heading rad or
    ``None``."""

    strut: int
    side: Side
    node: int
    p_n: F64 | None
    heading: float | None


@dataclass(frozen=True)
class Motion:
    """One step of a scenario's motion script (``kind`` one of :data:`MOTION_KINDS`).

    ``vehicle``: the vehicle ``(strut, side)`` on ``node`` visits ``waypoints`` (K, 3), unit
    vectors in the node's H frame (the controller's target ``H r̂``, Sec. V-A), ``dwell_s`` each
    — or, with ``toward_node``, the one direction towards that node (``waypoints`` (0, 3)).
    ``magnet``: ``side``'s magnets to ``height_m`` (m).  ``remove`` / ``replace``: a person takes
    the strut off / puts it back.  ``wait``: nothing.  Every kind then pauses ``wait_s`` s."""

    name: str
    strut: int
    side: Side
    node: int
    waypoints: F64
    dwell_s: float
    kind: str = "vehicle"
    toward_node: int | None = None
    height_m: float | None = None
    wait_s: float = 0.0


@dataclass(frozen=True)
class Scenario:
    """A validated scenario (see the module docstring); build it with :meth:`build_world`."""

    name: str
    description: str
    reference: str
    notes: str
    nodes: tuple[NodeSpec, ...]
    struts: tuple[StrutSpec, ...]
    connections: tuple[ConnectionSpec, ...]
    motions: tuple[Motion, ...] = field(default_factory=tuple)
    source: str = ""

    @property
    def fixed_nodes(self) -> list[int]:
        return [n.id for n in self.nodes if n.fixed]

    def connection_of(self, strut: int, side: Side) -> ConnectionSpec | None:
        for c in self.connections:
            if c.strut == strut and c.side is side:
                return c
        return None

    def build_world(
        self, seed: int = 0, *, spec: ModuleSpec = SPEC, nominal: bool = False, **world_kw: Any
    ) -> World:
        """A :class:`World` in the scenario's initial state, closed to ``closure_tol``.

        ``seed`` is the variation population for struts without their own ``variation_seed``;
        ``nominal=True`` gives every strut the nominal (variation-free) arrays.  Extra keyword
        arguments go to :class:`World` (attach/detach thresholds, tolerance).
        """
        from .variation import StrutVariation

        w = World(spec, **world_kw)
        for n in self.nodes:
            w.add_node(n.id, n.position, n.q_w_n, fixed=n.fixed)
        for s in self.struts:
            var = (
                StrutVariation.nominal(spec)
                if nominal
                else StrutVariation.draw(
                    s.id, seed if s.variation_seed is None else s.variation_seed, spec
                )
            )
            w.add_strut(
                s.id,
                magnet_height=s.magnet_height,
                position=s.position,
                q_w_s=s.q_w_s,
                fixed=s.fixed,
                variation=var,
            )
        node_pos = {n.id: n.position for n in self.nodes}
        node_q = {n.id: n.q_w_n for n in self.nodes}
        for k, c in enumerate(self.connections):
            where = f"{self._src}: connections[{k}] (strut {c.strut} {c.side.name.lower()})"
            other = self.connection_of(c.strut, c.side.other)
            try:
                if not w.is_placed(c.strut):
                    # the side that carries the heading places the strut (default: this one)
                    carrier, opposite = c, other
                    if other is not None and c.heading is None and other.heading is not None:
                        carrier, opposite = other, c
                    p_n = carrier.p_n
                    if opposite is not None:
                        p_n = _derived_p_n(node_pos, node_q, carrier, opposite)
                    assert p_n is not None  # validated: a one-sided connection has p_n
                    heading = 0.0 if carrier.heading is None else carrier.heading
                    w.place_strut(c.strut, carrier.side, carrier.node, p_n, heading)
                w.attach(c.strut, c.side, c.node, tolerance=ASSEMBLY_TOL, settle=False)
            except ValueError as exc:
                raise ConfigError(f"{where}: {exc}") from None
        try:
            w.settle()
        except ValueError as exc:
            raise ConfigError(f"{self._src}: {exc}") from None
        return w

    @property
    def _src(self) -> str:
        return self.source or self.name


def _derived_p_n(
    node_pos: dict[int, F64], node_q: dict[int, F64], c: ConnectionSpec, other: ConnectionSpec
) -> F64:
    """``p_n`` of connector ``c`` when the strut's other connector ``other`` is attached too: the
    unit vector from ``c``'s node towards ``other``'s node, in ``c``'s node frame."""
    d = node_pos[other.node] - node_pos[c.node]
    out: F64 = quat.rotate(quat.conj(node_q[c.node]), d / np.linalg.norm(d))
    return out


def _euler_deg(v: F64) -> F64:
    """``q_w_*`` from intrinsic ZYX Euler angles (deg): ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    y, p, r = np.radians(v)
    qz = quat.from_axis_angle([0.0, 0.0, 1.0], y)
    qy = quat.from_axis_angle([0.0, 1.0, 0.0], p)
    qx = quat.from_axis_angle([1.0, 0.0, 0.0], r)
    return quat.normalize(quat.mul(quat.mul(qz, qy), qx))


def _sph(polar_deg: float, azimuth_deg: float) -> F64:
    th, ph = math.radians(polar_deg), math.radians(azimuth_deg)
    return np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])


def helix_waypoints(
    polar_start_deg: float,
    polar_end_deg: float,
    turns: float,
    points: int,
    azimuth_start_deg: float = 0.0,
) -> F64:
    """``(points, 3)`` unit vectors on a spherical helix (Fig. 14b): the polar angle goes linearly
    from start to end while the azimuth makes ``turns`` turns."""
    s = np.linspace(0.0, 1.0, points)
    th = np.radians(polar_start_deg + (polar_end_deg - polar_start_deg) * s)
    ph = np.radians(azimuth_start_deg) + 2.0 * math.pi * turns * s
    out: F64 = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], axis=1)
    return out


def circle_waypoints(polar_deg: float, azimuth_deg: float, radius_deg: float, points: int) -> F64:
    """``(points, 3)`` unit vectors on a small circle of angular ``radius_deg`` around the direction
    (``polar_deg``, ``azimuth_deg``), starting and ending at the point nearest the pole."""
    c = _sph(polar_deg, azimuth_deg)
    ref = np.array([0.0, 0.0, 1.0]) if abs(c[2]) < 1.0 - 1e-9 else np.array([1.0, 0.0, 0.0])
    e1 = ref - np.dot(ref, c) * c
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(c, e1)
    a = np.linspace(0.0, 2.0 * math.pi, points)[:, None]
    r = math.radians(radius_deg)
    out: F64 = math.cos(r) * c + math.sin(r) * (np.cos(a) * e1 + np.sin(a) * e2)
    return out


def parse_scenario(doc: dict[str, Any], src: str, spec: ModuleSpec = SPEC) -> Scenario:
    """Validate a parsed TOML document (see the module docstring) into a :class:`Scenario`."""
    v = Checker(src)
    v.table(doc, "", _TOP, {"name", "description", "nodes", "connections"})
    name = v.string(doc["name"], "name")
    description = v.string(doc["description"], "description")
    reference = v.string(doc.get("reference", ""), "reference")
    notes = v.string(doc.get("notes", ""), "notes")

    nodes: list[NodeSpec] = []
    for i, t in enumerate(v.tables(doc, "nodes")):
        path = f"nodes[{i}]"
        v.table(t, path, _NODE, {"id", "position"})
        nid = v.integer(t["id"], f"{path}.id")
        if any(n.id == nid for n in nodes):
            raise v.err(f"{path}.id", f"node id {nid} used twice")
        q = (
            _euler_deg(v.vector(t["orientation_deg"], f"{path}.orientation_deg"))
            if ("orientation_deg" in t)
            else quat.IDENTITY.copy()
        )
        nodes.append(
            NodeSpec(
                id=nid,
                position=v.vector(t["position"], f"{path}.position"),
                q_w_n=q,
                fixed=v.boolean(t.get("fixed", False), f"{path}.fixed"),
            )
        )
    if not nodes:
        raise v.err("nodes", "a scenario needs at least one node")
    node_ids = {n.id for n in nodes}

    lo, hi = spec.magnet_height_min, spec.magnet_height_max
    struts: list[StrutSpec] = []
    for i, t in enumerate(v.tables(doc, "struts")):
        path = f"struts[{i}]"
        v.table(t, path, _STRUT, {"id"})
        sid = v.integer(t["id"], f"{path}.id")
        if any(s.id == sid for s in struts):
            raise v.err(f"{path}.id", f"strut id {sid} used twice")
        mh = v.vector(t.get("magnet_height", [0.0, 0.0]), f"{path}.magnet_height", 2)
        for j, h in enumerate(mh):
            if not lo <= h <= hi:
                raise v.err(
                    f"{path}.magnet_height[{j}]",
                    f"{h} m outside the Table I range [{lo}, {hi}] m",
                )
        seed = t.get("variation_seed")
        pos = v.vector(t["position"], f"{path}.position") if "position" in t else None
        q_s = (
            _euler_deg(v.vector(t["orientation_deg"], f"{path}.orientation_deg"))
            if ("orientation_deg" in t)
            else None
        )
        struts.append(
            StrutSpec(
                id=sid,
                magnet_height=(float(mh[0]), float(mh[1])),
                variation_seed=None if seed is None else v.integer(seed, f"{path}.variation_seed"),
                fixed=v.boolean(t.get("fixed", False), f"{path}.fixed"),
                position=pos,
                q_w_s=q_s,
            )
        )
    strut_ids = {s.id for s in struts}

    conns: list[ConnectionSpec] = []
    for i, t in enumerate(v.tables(doc, "connections")):
        path = f"connections[{i}]"
        v.table(t, path, _CONN, {"strut", "side", "node"})
        sid = v.integer(t["strut"], f"{path}.strut")
        if sid not in strut_ids:
            raise v.err(f"{path}.strut", f"unknown strut id {sid} (have {sorted(strut_ids)})")
        side = v.side(t["side"], f"{path}.side")
        nid = v.integer(t["node"], f"{path}.node")
        if nid not in node_ids:
            raise v.err(f"{path}.node", f"unknown node id {nid} (have {sorted(node_ids)})")
        for k, c in enumerate(conns):
            if c.strut == sid and c.side is side:
                raise v.err(
                    f"{path}.side",
                    f"strut {sid} {side.name.lower()} is attached twice (also connections[{k}])",
                )
            if c.strut == sid and c.node == nid:
                raise v.err(f"{path}.node", f"strut {sid} has both connectors on node {nid}")
        p_n: F64 | None = None
        if "p_n" in t:
            if "polar_deg" in t or "azimuth_deg" in t:
                raise v.err(f"{path}.p_n", "give p_n or polar_deg/azimuth_deg, not both")
            p_n = v.unit(t["p_n"], f"{path}.p_n")
        elif "polar_deg" in t or "azimuth_deg" in t:
            for key in ("polar_deg", "azimuth_deg"):
                if key not in t:
                    raise v.err(f"{path}.{key}", "missing (polar_deg and azimuth_deg go together)")
            p_n = _sph(
                v.number(t["polar_deg"], f"{path}.polar_deg"),
                v.number(t["azimuth_deg"], f"{path}.azimuth_deg"),
            )
        heading = (
            math.radians(v.number(t["heading_deg"], f"{path}.heading_deg"))
            if "heading_deg" in t
            else None
        )
        conns.append(ConnectionSpec(sid, side, nid, p_n, heading))

    by_key = {(c.strut, c.side): (i, c) for i, c in enumerate(conns)}
    node_pos = {n.id: n.position for n in nodes}
    node_q = {n.id: n.q_w_n for n in nodes}
    for s in struts:
        lo_c, up_c = by_key.get((s.id, Side.LOWER)), by_key.get((s.id, Side.UPPER))
        i_s = next(i for i, x in enumerate(struts) if x.id == s.id)
        if lo_c is None and up_c is None:
            if s.position is None or s.q_w_s is None:
                raise v.err(
                    f"struts[{i_s}]",
                    f"strut {s.id} has no connection: give position and orientation_deg",
                )
            continue
        if s.position is not None or s.q_w_s is not None:
            raise v.err(
                f"struts[{i_s}].position",
                f"strut {s.id} is placed by its connection; position/orientation_deg not allowed",
            )
        if lo_c is not None and up_c is not None:
            (i_l, cl), (i_u, cu) = lo_c, up_c
            if cl.heading is not None and cu.heading is not None:
                raise v.err(
                    f"connections[{i_u}].heading_deg",
                    f"strut {s.id} is attached on both sides: give heading_deg on one side only",
                )
            dist = float(np.linalg.norm(node_pos[cu.node] - node_pos[cl.node]))
            need = spec.strut_reach_at(s.magnet_height[0]) + spec.strut_reach_at(s.magnet_height[1])
            if abs(dist - need) > ASSEMBLY_TOL:
                raise v.err(
                    f"connections[{i_u}].node",
                    f"nodes {cl.node} and {cu.node} are {dist:.6f} m apart but strut {s.id} spans "
                    f"{need:.6f} m (l_S at magnet heights {s.magnet_height[0]}, "
                    f"{s.magnet_height[1]} m)",
                )
            for i_c, c, o in ((i_l, cl, cu), (i_u, cu, cl)):
                if c.p_n is not None:
                    want = _derived_p_n(node_pos, node_q, c, o)
                    ang = float(quat.central_angle(c.p_n, want))
                    if ang > DIRECTION_TOL:
                        raise v.err(
                            f"connections[{i_c}].p_n",
                            f"points {math.degrees(ang):.2f}° away from node {o.node} (the strut "
                            "is radial to both nodes; omit p_n to derive it)",
                        )
        else:
            i_c, c = lo_c if lo_c is not None else up_c  # type: ignore[misc]
            if c.p_n is None:
                raise v.err(
                    f"connections[{i_c}].p_n",
                    "missing: a strut attached on one side needs p_n (or polar_deg/azimuth_deg)",
                )
        for _, c in (x for x in (lo_c, up_c) if x is not None):
            h = s.magnet_height[int(c.side)]
            if h >= World.DEFAULT_DETACH_HEIGHT:
                raise v.err(
                    f"struts[{i_s}].magnet_height[{int(c.side)}]",
                    f"{h} m: an attached connector needs < {World.DEFAULT_DETACH_HEIGHT} m "
                    "(it would detach)",
                )

    motions: list[Motion] = []
    for i, t in enumerate(v.tables(doc, "motions")):
        path = f"motions[{i}]"
        kind = v.string(t.get("kind", "vehicle"), f"{path}.kind", MOTION_KINDS)
        wait_s = v.number(t.get("wait_s", 0.0), f"{path}.wait_s")
        if wait_s < 0:
            raise v.err(f"{path}.wait_s", f"must be ≥ 0, got {wait_s}")
        if kind != "vehicle":
            motions.append(_simple_motion(v, t, path, kind, wait_s, strut_ids, spec))
            continue
        v.table(t, path, _MOTION, {"strut", "side"})
        sid = v.integer(t["strut"], f"{path}.strut")
        if sid not in strut_ids:
            raise v.err(f"{path}.strut", f"unknown strut id {sid} (have {sorted(strut_ids)})")
        side = v.side(t["side"], f"{path}.side")
        found = by_key.get((sid, side))
        if found is None:
            raise v.err(f"{path}.side", f"strut {sid} {side.name.lower()} is not attached")
        if "height_m" in t:
            raise v.err(f"{path}.height_m", "not a key of a vehicle motion")
        given = [k for k in ("waypoints", "helix", "circle", "toward_node") if k in t]
        if len(given) != 1:
            raise v.err(path, "give exactly one of waypoints, helix, circle, toward_node")
        toward = None
        if "toward_node" in t:
            toward = v.integer(t["toward_node"], f"{path}.toward_node")
            if toward not in node_ids or toward == found[1].node:
                raise v.err(
                    f"{path}.toward_node",
                    f"{toward}: must be another node of the scenario (have {sorted(node_ids)})",
                )
            wp = np.zeros((0, 3))
        elif "waypoints" in t:
            raw = t["waypoints"]
            if not isinstance(raw, list) or not raw:
                raise v.err(f"{path}.waypoints", "must be a non-empty list of [x, y, z]")
            wp = np.array([v.unit(p, f"{path}.waypoints[{j}]") for j, p in enumerate(raw)])
        elif "helix" in t:
            h = v.table(t["helix"], f"{path}.helix", _HELIX, _HELIX - {"azimuth_start_deg"})
            hp = f"{path}.helix"
            wp = helix_waypoints(
                v.number(h["polar_start_deg"], f"{hp}.polar_start_deg"),
                v.number(h["polar_end_deg"], f"{hp}.polar_end_deg"),
                v.number(h["turns"], f"{hp}.turns"),
                v.integer(h["points"], f"{hp}.points", 2),
                v.number(h.get("azimuth_start_deg", 0.0), f"{hp}.azimuth_start_deg"),
            )
        else:
            ci = v.table(t["circle"], f"{path}.circle", _CIRCLE, _CIRCLE)
            hp = f"{path}.circle"
            wp = circle_waypoints(
                v.number(ci["polar_deg"], f"{hp}.polar_deg"),
                v.number(ci["azimuth_deg"], f"{hp}.azimuth_deg"),
                v.number(ci["radius_deg"], f"{hp}.radius_deg"),
                v.integer(ci["points"], f"{hp}.points", 2),
            )
        dwell = v.number(t.get("dwell_s", DEFAULT_DWELL_S), f"{path}.dwell_s")
        if dwell <= 0:
            raise v.err(f"{path}.dwell_s", f"must be positive, got {dwell}")
        motions.append(
            Motion(
                name=v.string(t.get("name", f"motion{i}"), f"{path}.name"),
                strut=sid,
                side=side,
                node=found[1].node,
                waypoints=wp,
                dwell_s=dwell,
                kind="vehicle",
                toward_node=toward,
                wait_s=wait_s,
            )
        )
    return Scenario(
        name=name,
        description=description,
        reference=reference,
        notes=notes,
        nodes=tuple(nodes),
        struts=tuple(struts),
        connections=tuple(conns),
        motions=tuple(motions),
        source=src,
    )


def _simple_motion(
    v: Checker,
    t: dict[str, Any],
    path: str,
    kind: str,
    wait_s: float,
    strut_ids: set[int],
    spec: ModuleSpec,
) -> Motion:
    """A ``magnet``, ``remove``, ``replace`` or ``wait`` motion (see :class:`Motion`)."""
    need = {"magnet": {"strut", "side", "height_m"}, "wait": {"wait_s"}}.get(kind, {"strut"})
    allowed = {"name", "kind", "wait_s"} | need
    v.table(t, path, allowed, need)
    sid = -1
    if "strut" in t:
        sid = v.integer(t["strut"], f"{path}.strut")
        if sid not in strut_ids:
            raise v.err(f"{path}.strut", f"unknown strut id {sid} (have {sorted(strut_ids)})")
    side = v.side(t["side"], f"{path}.side") if "side" in t else Side.LOWER
    height = None
    if kind == "magnet":
        height = v.number(t["height_m"], f"{path}.height_m")
        if not spec.magnet_height_min <= height <= spec.magnet_height_max:
            raise v.err(
                f"{path}.height_m",
                f"{height} m outside the Table I range "
                f"[{spec.magnet_height_min}, {spec.magnet_height_max}] m",
            )
    return Motion(
        name=v.string(t.get("name", path), f"{path}.name"),
        strut=sid,
        side=side,
        node=-1,
        waypoints=np.zeros((0, 3)),
        dwell_s=0.0,
        kind=kind,
        height_m=height,
        wait_s=wait_s,
    )


def _shipped() -> dict[str, Any]:
    d = resources.files("freesn_sim").joinpath("scenarios")
    return {p.name[:-5]: p for p in d.iterdir() if p.name.endswith(".toml")}


def list_scenarios() -> list[str]:
    """Names of the scenarios shipped in ``freesn_sim/scenarios``, sorted."""
    return sorted(_shipped())


def load_scenario(name_or_path: str | Path, spec: ModuleSpec = SPEC) -> Scenario:
    """Load and validate a shipped scenario by name, or a TOML file by path.

    Raises :class:`ConfigError` naming the file and the field on any problem.
    """
    shipped = _shipped()
    key = str(name_or_path)
    if key in shipped:
        src = f"{key}.toml"
        doc = read_toml(shipped[key], src)
    else:
        path = Path(name_or_path)
        if not path.is_file():
            raise ConfigError(
                f"scenario {key!r}: no such shipped scenario or file "
                f"(shipped: {', '.join(sorted(shipped))})"
            )
        src = str(path)
        doc = read_toml(path)
    sc = parse_scenario(doc, src, spec)
    if key in shipped and sc.name != key:
        raise ConfigError(f"{src}: name: {sc.name!r} does not match the file name {key!r}")
    return sc
