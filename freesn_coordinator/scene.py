"""The operators' 3D view, pure half: the coordinator's state as scene entities (issue 15,
item 3; the Foxglove half is :mod:`freesn_coordinator.viz`).

:func:`view_of` copies what the view needs out of a
:class:`~freesn_coordinator.core.CoordinatorCore` (its public ``poses()``, ``topology_edges()``,
``estimate``, the registry, the last reports and the pending identifications) into a
:class:`ConfigurationView`; :func:`build_scene` turns a view into plain :class:`Entity` records:
nodes as spheres of radius ``SPEC.node_radius``, struts as cylinders of ``SPEC.strut_height``
between their two connector faces (along the strut's z axis, lower face towards the lower node),
connection points and localizer detections as small spheres, ids as text, and the
identification state (:class:`IdState`) as colour.  :func:`build_truth_scene` draws the
simulated world's truth (:class:`TruthView`) with the same geometry, translucent, expressed in
the estimate's root frame so that the two scenes overlay.

Frames: the fused estimate lives in ``H_r`` of each group's root node (Alg. 1); everything is
drawn in one frame :data:`FRAME`, the first group at the origin and every further group shifted
by :data:`GROUP_SPACING` along y.  Modules known to the registry but not in a fused group yet
are drawn in a row below (y = :data:`STAGING_Y`), so every module has an entity from its first
datagram on.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from freesn_agent.ids import Side
from freesn_agent.quat import rotate3
from freesn_agent.spec import SPEC, ModuleSpec
from protocol import messages as pm

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
RGBA = tuple[float, float, float, float]

#: the frame every entity is drawn in (H_r of the first group's root node)
FRAME = "fused"
#: m between fused groups (each has its own root frame) along y
GROUP_SPACING = 1.0
#: m: y of the row of modules that are not in a fused group yet
STAGING_Y = -0.6
STAGING_PITCH = 0.3  # m between staged modules along x
#: display-only sizes (not in Table I): strut body diameter, connection point, detection marks
STRUT_DIAMETER = 0.04
CONNECTOR_DIAMETER = 0.03
DETECTION_DIAMETER = 0.012
TRUTH_ALPHA = 0.25
#: the live view's topics (:mod:`freesn_coordinator.viz`); plus one per node
TOPICS = ("/scene", "/truth/scene", "/tf", "/filters", "/health")
DETECTIONS_TOPIC = "/node/{node}/detections"


class IdState(enum.IntEnum):
    """Identification state of a connector (strut side) or a node's track (Fig. 6)."""

    UNKNOWN = 0  # no identity, no identification running for it
    SEARCHING = 1  # a broadcast is pending for the track / the strut is sending its bit frame
    DECODED = 2  # the coordinator knows the identity (decoded frame, pose search, recovery)
    CONFIRMED = 3  # ... and the strut reports the attachment back


#: colour of each identification state (RGBA, 0..1)
STATE_COLOURS: dict[IdState, RGBA] = {
    IdState.UNKNOWN: (0.55, 0.55, 0.55, 1.0),
    IdState.SEARCHING: (1.0, 0.6, 0.0, 1.0),
    IdState.DECODED: (0.2, 0.5, 1.0, 1.0),
    IdState.CONFIRMED: (0.1, 0.8, 0.25, 1.0),
}
NODE_COLOUR: RGBA = (0.85, 0.85, 0.9, 0.8)
DOWN_COLOUR: RGBA = (0.9, 0.15, 0.15, 0.8)
TEXT_COLOUR: RGBA = (1.0, 1.0, 1.0, 1.0)
TRUTH_COLOUR: RGBA = (1.0, 1.0, 1.0, TRUTH_ALPHA)


# --------------------------------------------------------------------------- the view (pure)
@dataclass(frozen=True)
class Pose:
    """``position`` (m) and ``q`` ([w, x, y, z], module → frame) of a module."""

    position: Vec3
    q: Quat


@dataclass(frozen=True)
class Detection:
    """One localizer track of a node (``p_n``: unit vector to the magnet array, node frame)."""

    track_id: int
    p_n: Vec3
    score: float
    strut_id: int | None
    side: Side | None
    state: IdState


@dataclass(frozen=True)
class NodeState:
    alive: bool
    status: str
    pose: Pose | None = None
    root: int | None = None
    detections: tuple[Detection, ...] = ()


@dataclass(frozen=True)
class StrutState:
    alive: bool
    status: str
    pose: Pose | None = None
    root: int | None = None
    #: per side: (the node it is identified on, its identification state)
    sides: Mapping[Side, tuple[int | None, IdState]] = field(default_factory=dict)


@dataclass(frozen=True)
class ConfigurationView:
    """What the coordinator knows, as plain data (:func:`view_of`)."""

    nodes: Mapping[int, NodeState]
    struts: Mapping[int, StrutState]
    roots: tuple[int, ...] = ()
    health: tuple[dict[str, Any], ...] = ()
    filters: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class TruthView:
    """The simulated world's truth, world frame W: node and strut poses, each node's horizontal
    frame ``q_w_h`` (for aligning to the estimate's root), and the connections."""

    nodes: Mapping[int, Pose]
    q_w_h: Mapping[int, Quat]
    struts: Mapping[int, Pose]
    connections: Mapping[tuple[int, Side], int | None]


_FAULTS = tuple((int(f), f.name or "") for f in pm.Fault)


def fault_names(faults: int) -> list[str]:
    """The names of the :class:`protocol.enums.Fault` bits set in ``faults``."""
    return [name for bit, name in _FAULTS if faults & bit]


def _status(st: pm.ModuleState) -> str:
    faults = fault_names(st.faults)
    return st.status.name + (f" ({', '.join(faults)})" if faults else "")


def view_of(core: Any, now: float) -> ConfigurationView:
    """Snapshot of ``core`` (a :class:`~freesn_coordinator.core.CoordinatorCore`) at ``now``."""
    states = {m.module: m for m in core.registry.states(now)}
    edges = {e.strut_id: e for e in core.topology_edges()}
    poses = {p.module: Pose(p.position, p.q) for p in core.poses()}
    est = core.estimate
    node_root = dict(est.node_root) if est is not None else {}
    strut_root = dict(est.strut_root) if est is not None else {}
    pending = set(core.identifier.pending)
    node_ids = {m.num for m in states if m.kind == pm.ModuleKind.NODE} | set(core.topology.nodes())
    strut_ids = {m.num for m in states if m.kind == pm.ModuleKind.STRUT} | set(edges)

    def alive(m: pm.ModuleId) -> tuple[bool, str]:
        st = states.get(m)
        return (st.alive, _status(st)) if st is not None else (False, "UNKNOWN")

    struts: dict[int, StrutState] = {}
    for s in sorted(strut_ids):
        rep = core.struts[s].report if s in core.struts else None
        e = edges.get(s)
        sides: dict[Side, tuple[int | None, IdState]] = {}
        for side in Side:
            on = None if e is None else (e.lower if side is Side.LOWER else e.upper)
            if on is not None:
                confirmed = rep is not None and rep.attached[int(side)] == on
                sides[side] = (on.num, IdState.CONFIRMED if confirmed else IdState.DECODED)
            elif rep is not None and rep.flags & pm.StrutFlags.ENCODING:
                sides[side] = (None, IdState.SEARCHING)
            else:
                sides[side] = (None, IdState.UNKNOWN)
        ok, status = alive(pm.ModuleId.strut(s))
        struts[s] = StrutState(
            ok, status, poses.get(pm.ModuleId.strut(s)), strut_root.get(s), sides
        )
    nodes: dict[int, NodeState] = {}
    for n in sorted(node_ids):
        nv = core.nodes.get(n)
        dets = []
        for t in nv.tracks.values() if nv is not None else ():
            if t.strut_id is not None and t.side is not None:
                side_state = struts.get(t.strut_id)
                st = side_state.sides.get(t.side) if side_state is not None else None
                state = st[1] if st is not None and st[0] == n else IdState.DECODED
            elif t.decoding or (n, t.track_id) in pending:
                state = IdState.SEARCHING
            else:
                state = IdState.UNKNOWN
            dets.append(Detection(t.track_id, t.p_n, t.score, t.strut_id, t.side, state))
        ok, status = alive(pm.ModuleId.node(n))
        nodes[n] = NodeState(
            ok, status, poses.get(pm.ModuleId.node(n)), node_root.get(n), tuple(dets)
        )
    health = tuple(
        {
            "module": str(m),
            "alive": st.alive,
            "age_s": st.age_s,
            "status": st.status.name,
            "faults": fault_names(st.faults),
            "epoch": st.epoch,
        }
        for m, st in sorted(states.items())
    )
    filters = {
        "nodes": [
            {"node": n, "q_h_n": list(v.q_h_n), "t": v.t}
            for n, v in sorted(core.nodes.items())
            if math.isfinite(v.t)
        ],
        "struts": [
            {
                "strut": s,
                "ref_node": None if v.report.ref_node is None else v.report.ref_node.num,
                "q_h_s": list(v.report.q_h_s),
                "yaw_diff": v.report.yaw_diff,
                "t": v.t,
            }
            for s, v in sorted(core.struts.items())
            if v.report is not None
        ],
    }
    roots = tuple(est.roots) if est is not None else ()
    return ConfigurationView(nodes, struts, roots, health, filters)


# --------------------------------------------------------------------------- the scene (pure)
@dataclass(frozen=True)
class Sphere:
    position: Vec3
    diameter: float
    colour: RGBA


@dataclass(frozen=True)
class Cylinder:
    """A cylinder along the z axis of ``q`` (the strut's S frame), ``length`` m long."""

    position: Vec3
    q: Quat
    diameter: float
    length: float
    colour: RGBA


@dataclass(frozen=True)
class Text:
    position: Vec3
    text: str
    colour: RGBA = TEXT_COLOUR
    size: float = 14.0  # px (scale-invariant billboard)


@dataclass(frozen=True)
class Entity:
    """One scene entity (``id`` ``node/N``, ``strut/S``, ``truth/node/N``...) in :data:`FRAME`."""

    id: str
    spheres: tuple[Sphere, ...] = ()
    cylinders: tuple[Cylinder, ...] = ()
    texts: tuple[Text, ...] = ()
    metadata: Mapping[str, str] = field(default_factory=dict)


# Scalar kernels (ARCHITECTURE "Vectorised numerics": scalar only where measured faster): a
# scene rotates a few vectors per module, where freesn_agent.quat's array form costs ~15 µs a
# call and the scalar form (quat.rotate3, and this product) ~1 µs (tests/test_viz.py checks
# both against the array forms).
def _mul(p: Sequence[float], q: Sequence[float]) -> Quat:
    """Hamilton product ``p ⊗ q``."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    )


def _add(a: Sequence[float], b: Sequence[float], k: float = 1.0) -> Vec3:
    return (a[0] + k * b[0], a[1] + k * b[1], a[2] + k * b[2])


def placed(view: ConfigurationView) -> dict[str, Pose]:
    """Every module's pose in :data:`FRAME` (``node/N`` / ``strut/S``): fused ones in their
    group's frame shifted by the group's offset, the others in the staging row."""
    offset = {r: (0.0, GROUP_SPACING * k, 0.0) for k, r in enumerate(view.roots)}
    out: dict[str, Pose] = {}
    staged = 0
    mods: list[tuple[str, NodeState | StrutState]] = [
        *((f"node/{n}", v) for n, v in sorted(view.nodes.items())),
        *((f"strut/{s}", v) for s, v in sorted(view.struts.items())),
    ]
    for key, st in mods:
        if st.pose is not None and st.root in offset:
            out[key] = Pose(_add(st.pose.position, offset[st.root]), st.pose.q)
        else:
            out[key] = Pose((STAGING_PITCH * staged, STAGING_Y, 0.0), (1.0, 0.0, 0.0, 0.0))
            staged += 1
    return out


def _node_entity(
    eid: str, label: str, pose: Pose, colour: RGBA, spec: ModuleSpec, extra: tuple[Sphere, ...]
) -> Entity:
    r = spec.node_radius
    return Entity(
        eid,
        spheres=(Sphere(pose.position, 2 * r, colour), *extra),
        texts=(Text(_add(pose.position, (0.0, 0.0, 1.3 * r)), label),),
    )


def _strut_entity(
    eid: str, label: str, pose: Pose, body: RGBA, ends: Sequence[RGBA], spec: ModuleSpec
) -> Entity:
    z = rotate3(pose.q, (0.0, 0.0, 1.0))
    h = 0.5 * spec.strut_height
    # the lower connector face towards the lower node (-z_S), the upper one towards +z_S
    faces = (_add(pose.position, z, -h), _add(pose.position, z, h))
    return Entity(
        eid,
        spheres=tuple(Sphere(p, CONNECTOR_DIAMETER, c) for p, c in zip(faces, ends, strict=True)),
        cylinders=(Cylinder(pose.position, pose.q, STRUT_DIAMETER, spec.strut_height, body),),
        texts=(Text(_add(pose.position, (0.0, 0.0, 0.02)), label),),
    )


def build_scene(view: ConfigurationView, spec: ModuleSpec = SPEC) -> list[Entity]:
    """The estimated configuration: one entity per module (see the module docstring)."""
    where = placed(view)
    out: list[Entity] = []
    r = spec.node_radius
    for n, st in sorted(view.nodes.items()):
        pose = where[f"node/{n}"]
        dets = tuple(
            Sphere(
                _add(pose.position, rotate3(pose.q, d.p_n), r),
                DETECTION_DIAMETER,
                STATE_COLOURS[d.state],
            )
            for d in st.detections
        )
        e = _node_entity(
            f"node/{n}", f"N{n}", pose, NODE_COLOUR if st.alive else DOWN_COLOUR, spec, dets
        )
        meta = {"status": st.status, "fused": str(st.pose is not None)}
        out.append(Entity(e.id, e.spheres, e.cylinders, e.texts, meta))
    for s, sst in sorted(view.struts.items()):
        states = [sst.sides.get(side, (None, IdState.UNKNOWN))[1] for side in Side]
        ends = [STATE_COLOURS[x] for x in states]
        body = STATE_COLOURS[min(states)] if sst.alive else DOWN_COLOUR
        e = _strut_entity(f"strut/{s}", f"S{s}", where[f"strut/{s}"], body, ends, spec)
        meta = {"status": sst.status, "fused": str(sst.pose is not None)}
        for side, (node, state) in sst.sides.items():
            meta[side.name.lower()] = f"{state.name} node {node}"
        out.append(Entity(e.id, e.spheres, e.cylinders, e.texts, meta))
    return out


def build_truth_scene(
    truth: TruthView, view: ConfigurationView | None = None, spec: ModuleSpec = SPEC
) -> list[Entity]:
    """The world's truth, translucent, in the first group's root frame H_r (the estimate's), so
    the two scenes overlay; in W when the estimate has no root yet."""
    root = view.roots[0] if view is not None and view.roots else None
    if root is not None and root in truth.nodes:
        q_h_w = truth.q_w_h[root]
        q_h_w = (q_h_w[0], -q_h_w[1], -q_h_w[2], -q_h_w[3])
        p0 = truth.nodes[root].position
    else:
        q_h_w, p0 = (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)

    def to_frame(p: Pose) -> Pose:
        return Pose(rotate3(q_h_w, _add(p.position, p0, -1.0)), _mul(q_h_w, p.q))

    out = [
        _node_entity(f"truth/node/{n}", f"N{n}", to_frame(p), TRUTH_COLOUR, spec, ())
        for n, p in sorted(truth.nodes.items())
    ]
    for s, p in sorted(truth.struts.items()):
        ends = [
            TRUTH_COLOUR if truth.connections.get((s, side)) is not None else (1, 1, 1, 0.1)
            for side in Side
        ]
        out.append(
            _strut_entity(f"truth/strut/{s}", f"S{s}", to_frame(p), TRUTH_COLOUR, ends, spec)
        )
    return out
