"""Tree-based system configuration fusion (paper Sec. IV-C, Fig. 9c, Alg. 1).

For every interconnected group of the topology 𝔾 (:mod:`.topology`) a spanning tree 𝕋 is grown
from the group's root N_r, and Alg. 1 walks 𝕋 depth first, composing the per-module estimates
into the pose of every node and strut relative to the root's horizontal frame H_r:

* node filter ``q_h_n[i]`` = :math:`{}^{H_i}_{N_i}q` (Sec. IV-B-1);
* strut filter ``q_h_s[j] = (i, q)`` with q = :math:`{}^{H_i}_{S_j}q` relative to its reference
  node i (Sec. IV-B-2; normally the lower side's node, any attached node is accepted);
* yaw-difference filter ``yaw_diff[j]`` = ψ_Sj,
  :math:`{}^{H_f}_{H_c}q = [\\cos ψ/2, 0, 0, \\sin ψ/2]` with f the lower and c the upper node
  (Sec. IV-B-3, Eq. 16-19);
* ``strut_reach[j]`` = l_Sj (node centre to strut centre), one value or ``(lower, upper)``.

Alg. 1, line by line, for a tree step from parent N_n to child N_m over strut S_j:
``H_r q_H_m = H_r q_H_n ⊗ yaw(±ψ_Sj)`` (+ when N_n is the lower node),
``H_r q_S_j = H_r q_H_i ⊗ H_i q_S_j`` (i the strut's reference node),
``H_r q_N_m = H_r q_H_m ⊗ H_m q_N_m``,
``d = ±H_r z_S_j``, ``p_N_m = p_N_n + (l_n + l_m) d`` (the paper's ``2 l_S d``) and
``p_S_j = p_N_n + l_n d``.  Rotations about the common vertical axis compose by adding angles,
so the chain of yaw quaternions equals ``yaw(Θ_m)`` with ``Θ_m`` the signed sum of ψ along the tree
path; we evaluate that sum and the position sums as sparse path-matrix products (one DFS when the
plan is built, vectorised numpy per estimate update).  Chord struts (not in 𝕋) get their pose from
their reference node the same way; their ψ only enters the cycle optimisation (:mod:`.optimise`).

Spanning tree: every spanning tree of an unweighted graph is minimum, so by default we take the
breadth-first one from the root (shortest tree paths, hence least accumulated error in Alg. 1);
with per-strut ``weights`` (e.g. filter variances) it is the minimum spanning tree by weight
(networkx Kruskal, strut keys kept).  Virtual nodes are always leaves.
"""

from __future__ import annotations

import weakref
from collections import OrderedDict, deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import networkx as nx
import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from freesn_agent import quat
from freesn_agent.ids import Side
from freesn_agent.spec import SPEC, ModuleSpec

from .topology import NodeKey, Topology, TopologyError, is_virtual

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

E_Z: F64 = np.array([0.0, 0.0, 1.0])

__all__ = [
    "ConfigurationEstimate",
    "Cycle",
    "FusionError",
    "FusionPlan",
    "GroupPlan",
    "ModuleEstimates",
    "build_plan",
    "fuse",
    "plan_for",
    "reported_covariance",
    "unfit_struts",
]


def reported_covariance(upper: ArrayLike) -> F64 | None:
    """The (3, 3) attitude covariance (rad²) of a ``StrutReport.q_h_s_cov`` upper triangle
    ``(xx, xy, xz, yy, yz, zz)``, or ``None`` when it is not given (all zero), not finite or
    not positive semidefinite (SPEC §5: a receiver then treats it as not given)."""
    u = np.asarray(upper, dtype=np.float64)
    if u.shape != (6,) or not np.all(np.isfinite(u)) or not np.any(u):
        return None
    m = np.array([[u[0], u[1], u[2]], [u[1], u[3], u[4]], [u[2], u[4], u[5]]])
    if np.linalg.eigvalsh(m)[0] < -1e-12 * max(float(np.trace(m)), 1e-300):
        return None
    return m


class FusionError(ValueError):
    """The estimates do not fit the topology (a missing or inconsistent estimate, named)."""


@dataclass(frozen=True)
class ModuleEstimates:
    """Per-module filter outputs at one instant (SI units, quaternions ``[w,x,y,z]``).

    ``q_h_n``: node_id -> :math:`{}^{H_i}_{N_i}q` (4,).
    ``q_h_s``: strut_id -> ``(ref_node_id, q)`` with q = :math:`{}^{H_i}_{S_j}q` (4,).
    ``yaw_diff``: strut_id -> ψ_Sj (rad), yaw of the upper node's H frame in the lower node's;
    needed for every strut whose two sides are on nodes.
    ``strut_reach``: strut_id -> l_S (m) for both sides or ``(l_lower, l_upper)``; missing struts
    use ``spec.strut_reach``.

    Optional error covariances (what Eq. 20 weights each strut's residuals by; a strut without one
    gets the global weights of :class:`~freesn_coordinator.optimise.OptimiseParams`, so estimates
    that carry none optimise exactly as before):

    ``q_h_s_cov``: strut_id -> (3, 3) covariance (rad²) of the strut filter's attitude error, as a
    rotation vector ε in the reference node's frame H_i: q̂ = exp(ε) ⊗ q.  Only
    its part across the strut axis matters here: the axis error is ε × z, covariance
    ``[ẑ]× P [ẑ]×ᵀ`` (the spin about z does not enter Eq. 20).
    ``yaw_var``: strut_id -> variance (rad²) of ψ_Sj (the yaw filter's ``YawEstimate.variance``).
    Variances below ``OptimiseParams.min_variance`` count as that (a capped weight).
    """

    q_h_n: Mapping[int, ArrayLike]
    q_h_s: Mapping[int, tuple[int, ArrayLike]]
    yaw_diff: Mapping[int, float]
    strut_reach: Mapping[int, float | tuple[float, float]] = field(default_factory=dict)
    q_h_s_cov: Mapping[int, ArrayLike] = field(default_factory=dict)
    yaw_var: Mapping[int, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Cycle:
    """A fundamental cycle: the chord ``struts[0]`` then the tree path back to its lower node.

    ``dirs[k]`` is dir(S_j) of Eq. 20: +1 when the traversal follows the strut's z axis.
    """

    chord: int
    struts: tuple[int, ...]
    dirs: tuple[int, ...]


@dataclass(frozen=True, eq=False)
class GroupPlan:
    """Spanning tree, DFS order and cycles of one group (arrays indexed by vertex / strut position).

    Vertices are in DFS preorder (root first); struts are the tree struts in DFS order followed by
    the chords.  ``path`` (n_vertices, n_struts) sparse holds the sign of each tree strut on the
    root -> vertex path (+1 when the path runs along the strut's z axis), so that vertex yaw
    ``Θ = path @ ψ`` and vertex position ``p = path @ (L z)``.
    """

    root: int
    vertices: tuple[NodeKey, ...]
    real: NDArray[np.bool_]  # (V,)
    node_ids: tuple[int, ...]  # real vertices in vertex order
    node_index: I64  # (N,) vertex index of node_ids
    struts: tuple[int, ...]
    n_tree: int  # struts[:n_tree] are tree edges
    lower: I64  # (S,) vertex index of the lower side
    upper: I64  # (S,) vertex index of the upper side
    two_ended: NDArray[np.bool_]  # (S,) both sides on nodes
    parent: I64  # (V,) parent vertex (-1 at the root)
    parent_strut: I64  # (V,) strut position of the tree edge to the parent (-1 at the root)
    depth: I64  # (V,)
    path: sp.csr_matrix  # (V, S)
    cycles: tuple[Cycle, ...]
    vertex_index: dict[NodeKey, int]
    strut_index: dict[int, int]


@dataclass(frozen=True, eq=False)
class FusionPlan:
    """Everything Alg. 1 and Eq. 20 need from the topology, for one ``topology.version``."""

    version: int
    groups: tuple[GroupPlan, ...]

    @property
    def cycles(self) -> tuple[Cycle, ...]:
        return tuple(c for g in self.groups for c in g.cycles)


@dataclass(frozen=True)
class ConfigurationEstimate:
    """Poses of all modules, each relative to its group root's horizontal frame H_r.

    Positions (3,) in m, orientations (4,) ``q_Hr_X``.  ``node_yaw`` is the yaw (rad) of H_i in H_r.
    ``free_end_position`` gives, per strut with a free connector, where a node centre on that
    connector would be (the virtual node of Fig. 9b).  ``node_root`` / ``strut_root`` name the root
    each pose is relative to; ``roots`` lists one root per group.
    """

    roots: tuple[int, ...]
    node_root: dict[int, int]
    strut_root: dict[int, int]
    node_position: dict[int, F64]
    node_orientation: dict[int, F64]
    node_yaw: dict[int, float]
    strut_position: dict[int, F64]
    strut_orientation: dict[int, F64]
    free_end_position: dict[int, F64]


# --------------------------------------------------------------------------- plan
def _tree_edges_bfs(g: nx.MultiDiGraph, root: NodeKey) -> list[tuple[NodeKey, NodeKey, int]]:
    """Breadth-first spanning tree from ``root`` ignoring direction: ``(parent, child, key)``."""
    seen = {root}
    out: list[tuple[NodeKey, NodeKey, int]] = []
    queue = deque([root])
    while queue:
        u = queue.popleft()
        nbrs = [(k, v) for _, v, k in g.out_edges(u, keys=True)]
        nbrs += [(k, v) for v, _, k in g.in_edges(u, keys=True)]
        for k, v in sorted(nbrs, key=lambda kv: kv[0]):
            if v not in seen:
                seen.add(v)
                out.append((u, v, k))
                queue.append(v)
    return out


def _tree_edges_mst(
    group: set[NodeKey],
    edges: list[tuple[NodeKey, NodeKey, int]],
    weights: Mapping[int, float],
) -> list[tuple[NodeKey, NodeKey, int]]:
    ug = nx.MultiGraph()
    ug.add_nodes_from(group)
    for u, v, k in edges:
        ug.add_edge(u, v, key=k, w=float(weights.get(k, 1.0)))
    return [
        (u, v, k) for u, v, k in nx.minimum_spanning_edges(ug, weight="w", keys=True, data=False)
    ]


def _group_plan(
    topology: Topology, group: set[NodeKey], root: int, weights: Mapping[int, float] | None
) -> GroupPlan:
    g = topology.graph  # the group is a component: a search from its root stays inside it
    edges = [(u, v, k) for u in group for _, v, k in g.out_edges(u, keys=True)]
    if weights is None:
        tree_edges = _tree_edges_bfs(g, root)
    else:
        tree_edges = _tree_edges_mst(group, edges, weights)
    tree = nx.MultiGraph()
    tree.add_node(root)
    tree.add_edges_from(tree_edges)
    # Alg. 1: DFS over 𝕋 from the root; edge_dfs yields (parent, child, key) in discovery order
    vertices: list[NodeKey] = [root]
    vidx: dict[NodeKey, int] = {root: 0}
    struts: list[int] = []
    sidx: dict[int, int] = {}
    steps: list[tuple[int, int, int]] = []  # (parent vertex, child vertex, strut pos)
    for u, v, k in nx.edge_dfs(tree, root):
        if v in vidx:  # edge_dfs on a tree only discovers; guard anyway
            continue
        vidx[v] = len(vertices)
        vertices.append(v)
        sidx[k] = len(struts)
        struts.append(k)
        steps.append((vidx[u], vidx[v], sidx[k]))
    if len(vertices) != len(group):
        raise TopologyError("spanning tree does not reach the whole group")  # pragma: no cover
    n_tree = len(struts)
    for sid in sorted(k for _, _, k in edges if k not in sidx):
        sidx[sid] = len(struts)
        struts.append(sid)
    n_v, n_s = len(vertices), len(struts)
    lower = np.empty(n_s, dtype=np.int64)
    upper = np.empty(n_s, dtype=np.int64)
    for s, sid in enumerate(struts):
        lo, up = topology.endpoints(sid)
        lower[s], upper[s] = vidx[lo], vidx[up]
    real = np.array([not is_virtual(k) for k in vertices])
    two_ended = real[lower] & real[upper]
    parent = np.full(n_v, -1, dtype=np.int64)
    parent_strut = np.full(n_v, -1, dtype=np.int64)
    depth = np.zeros(n_v, dtype=np.int64)
    sign = np.zeros(n_s, dtype=np.float64)  # +1 when the tree step parent -> child follows z
    rows: list[int] = []
    cols: list[int] = []
    vals: list[float] = []
    paths: list[tuple[list[int], list[float]]] = [([], [])]
    for p, c, s in steps:  # preorder: parents come first
        parent[c], parent_strut[c], depth[c] = p, s, depth[p] + 1
        sign[s] = 1.0 if lower[s] == p else -1.0
        pc, pv = paths[p]
        paths.append(([*pc, s], [*pv, sign[s]]))
        rows.extend([c] * (len(pc) + 1))
        cols.extend([*pc, s])
        vals.extend([*pv, sign[s]])
    path = sp.csr_matrix((vals, (rows, cols)), shape=(n_v, n_s))
    cycles = []
    for s in range(n_tree, n_s):
        a, b = int(lower[s]), int(upper[s])  # traverse the chord a -> b, back to a through 𝕋
        up_part: list[tuple[int, int]] = []
        down_part: list[tuple[int, int]] = []
        x, y = b, a
        while depth[x] > depth[y]:
            up_part.append((int(parent_strut[x]), -int(sign[parent_strut[x]])))
            x = int(parent[x])
        while depth[y] > depth[x]:
            down_part.append((int(parent_strut[y]), int(sign[parent_strut[y]])))
            y = int(parent[y])
        while x != y:
            up_part.append((int(parent_strut[x]), -int(sign[parent_strut[x]])))
            x = int(parent[x])
            down_part.append((int(parent_strut[y]), int(sign[parent_strut[y]])))
            y = int(parent[y])
        seq = [(s, 1), *up_part, *reversed(down_part)]
        cycles.append(
            Cycle(
                chord=struts[s],
                struts=tuple(struts[t] for t, _ in seq),
                dirs=tuple(d for _, d in seq),
            )
        )
    node_ids = tuple(int(k) for k in vertices if not is_virtual(k))  # type: ignore[call-overload]
    return GroupPlan(
        root=root,
        vertices=tuple(vertices),
        real=real,
        node_ids=node_ids,
        node_index=np.flatnonzero(real).astype(np.int64),
        struts=tuple(struts),
        n_tree=n_tree,
        lower=lower,
        upper=upper,
        two_ended=two_ended,
        parent=parent,
        parent_strut=parent_strut,
        depth=depth,
        path=path,
        cycles=tuple(cycles),
        vertex_index=vidx,
        strut_index=sidx,
    )


def build_plan(
    topology: Topology,
    roots: Iterable[int] = (),
    weights: Mapping[int, float] | None = None,
) -> FusionPlan:
    """Spanning trees, DFS orders and fundamental cycles of every group of ``topology``.

    ``roots``: preferred roots; a group containing one of them uses the first listed, the others
    the default (most struts, ties by smallest id).  ``weights``: optional strut_id -> weight for a
    minimum spanning tree (default: breadth-first tree from the root).
    """
    prefs = list(roots)
    groups = []
    g = topology.graph
    for grp in topology.groups():
        root = next((r for r in prefs if r in grp), None)
        if root is None:
            root = topology.default_root(grp)
        if weights is not None:
            groups.append(_group_plan(topology, grp, root, weights))
            continue
        # a group's breadth-first plan is a function of its root and its struts (id, lower
        # vertex, upper vertex) alone: the tree visits neighbours by strut id, chords are
        # sorted.  So the plan of a group that did not change is reused across topology
        # versions and copies (a coordinator's 𝔾 changes one group at a time).
        key = (root, tuple(sorted((k, u, v) for u in grp for _, v, k in g.out_edges(u, keys=True))))
        gp = _GROUP_PLANS.get(key)
        if gp is None:
            gp = _group_plan(topology, grp, root, None)
            if len(_GROUP_PLANS) >= _GROUP_PLANS_MAX:
                _GROUP_PLANS.popitem(last=False)
            _GROUP_PLANS[key] = gp
        else:
            _GROUP_PLANS.move_to_end(key)
        groups.append(gp)
    return FusionPlan(version=topology.version, groups=tuple(groups))


#: breadth-first group plans by (root, struts), least recently used dropped first
_GROUP_PLANS: OrderedDict[tuple[Any, ...], GroupPlan] = OrderedDict()
_GROUP_PLANS_MAX = 4096


_PLAN_CACHE: weakref.WeakKeyDictionary[Topology, tuple[int, tuple[int, ...], FusionPlan]] = (
    weakref.WeakKeyDictionary()
)


def plan_for(topology: Topology, roots: Iterable[int] = ()) -> FusionPlan:
    """:func:`build_plan` (breadth-first trees), cached until ``topology.version`` changes."""
    key = tuple(roots)
    hit = _PLAN_CACHE.get(topology)
    if hit is not None and hit[0] == topology.version and hit[1] == key:
        return hit[2]
    plan = build_plan(topology, key)
    _PLAN_CACHE[topology] = (topology.version, key, plan)
    return plan


# --------------------------------------------------------------------- estimates
@dataclass(frozen=True, eq=False)
class GroupArrays:
    """Estimates of one group gathered into arrays in plan order (used by Alg. 1 and Eq. 20)."""

    q_h_n: F64  # (N, 4) in node_ids order
    q_h_s: F64  # (S, 4)
    ref: I64  # (S,) vertex index of each strut estimate's reference node
    psi: F64  # (S,) ψ, 0 for one-ended struts
    reach_lower: F64  # (S,) m
    reach_upper: F64  # (S,) m
    q_h_s_cov: F64 | None = None  # (S, 3, 3) rad², NaN where a strut has none; None: no strut has
    yaw_var: F64 | None = None  # (S,) rad², NaN where a strut has none; None: no strut has


def unfit_struts(topology: Topology, est: ModuleEstimates) -> dict[int, str]:
    """The struts of ``topology`` whose estimates :func:`gather` would refuse, with the reason:
    no orientation estimate, one that refers to a node the strut is not attached to (a strut
    whose AttachSide is still on its way), or no yaw difference ψ for a two-ended strut.
    O(struts); leaving them out (``topology.without``) lets the rest of 𝔾 fuse."""
    out: dict[int, str] = {}
    q_h_s, yaw = est.q_h_s, est.yaw_diff
    for sid in topology.struts():
        lo, up = topology.attachment(sid, Side.LOWER), topology.attachment(sid, Side.UPPER)
        pair = q_h_s.get(sid)
        if pair is None:
            out[sid] = f"q_h_s: no strut orientation estimate for strut {sid}"
        elif pair[0] is None or (pair[0] != lo and pair[0] != up):
            out[sid] = (
                f"q_h_s: strut {sid} estimate refers to node {pair[0]!r}, "
                "which it is not attached to"
            )
        elif lo is not None and up is not None:
            v = yaw.get(sid)
            if v is None or v != v:  # missing or NaN
                out[sid] = f"yaw_diff: no yaw difference estimate for strut {sid}"
    return out


def gather(plan: GroupPlan, est: ModuleEstimates, spec: ModuleSpec = SPEC) -> GroupArrays:
    """Pull one group's estimates out of ``est`` (FusionError naming what is missing)."""
    n_s = len(plan.struts)
    try:
        q_h_n = np.array([est.q_h_n[nid] for nid in plan.node_ids], dtype=np.float64)
    except KeyError:
        nid = next(n for n in plan.node_ids if n not in est.q_h_n)
        raise FusionError(f"q_h_n: no node orientation estimate for node {nid}") from None
    try:
        pairs = [est.q_h_s[sid] for sid in plan.struts]
    except KeyError:
        sid = next(s for s in plan.struts if s not in est.q_h_s)
        raise FusionError(f"q_h_s: no strut orientation estimate for strut {sid}") from None
    vidx = plan.vertex_index
    ref = np.array([vidx.get(r, -1) for r, _ in pairs], dtype=np.int64)
    bad = ~((ref == plan.lower) | (ref == plan.upper)) | (ref < 0)
    bad[~bad] = ~plan.real[ref[~bad]]
    if np.any(bad):
        s = int(np.flatnonzero(bad)[0])
        raise FusionError(
            f"q_h_s: strut {plan.struts[s]} estimate refers to node {pairs[s][0]!r}, "
            "which it is not attached to"
        )
    q_h_s = np.array([q for _, q in pairs], dtype=np.float64).reshape(n_s, 4)
    psi = np.array([est.yaw_diff.get(sid, np.nan) for sid in plan.struts], dtype=np.float64)
    missing = plan.two_ended & np.isnan(psi)
    if np.any(missing):
        sid = plan.struts[int(np.flatnonzero(missing)[0])]
        raise FusionError(f"yaw_diff: no yaw difference estimate for strut {sid}")
    psi[~plan.two_ended] = 0.0
    r_lo = np.full(n_s, spec.strut_reach)
    r_up = np.full(n_s, spec.strut_reach)
    if est.strut_reach:
        for s, sid in enumerate(plan.struts):
            reach = est.strut_reach.get(sid)
            if reach is None:
                continue
            if isinstance(reach, tuple | list):
                r_lo[s], r_up[s] = float(reach[0]), float(reach[1])
            else:
                r_lo[s] = r_up[s] = float(reach)
    q_h_n = quat.normalize(q_h_n.reshape(-1, 4)) if len(q_h_n) else np.zeros((0, 4))
    q_h_s = quat.normalize(q_h_s) if n_s else q_h_s
    return GroupArrays(
        q_h_n, q_h_s, ref, psi, r_lo, r_up, _gather_cov(plan, est), _gather_var(plan, est)
    )


def _gather_cov(plan: GroupPlan, est: ModuleEstimates) -> F64 | None:
    """(S, 3, 3) attitude covariances in plan order, NaN for struts without one (None: none)."""
    if not est.q_h_s_cov:
        return None
    out = np.full((len(plan.struts), 3, 3), np.nan)
    hit = False
    for s, sid in enumerate(plan.struts):
        c = est.q_h_s_cov.get(sid)
        if c is None:
            continue
        m = np.asarray(c, dtype=np.float64)
        if m.shape != (3, 3) or not np.all(np.isfinite(m)):
            raise FusionError(f"q_h_s_cov: strut {sid} covariance must be a finite 3x3 matrix")
        m = 0.5 * (m + m.T)
        if np.linalg.eigvalsh(m)[0] < -1e-12 * max(float(np.trace(m)), 1e-300):
            raise FusionError(f"q_h_s_cov: strut {sid} covariance is not positive semidefinite")
        out[s] = m
        hit = True
    return out if hit else None


def _gather_var(plan: GroupPlan, est: ModuleEstimates) -> F64 | None:
    """(S,) ψ variances in plan order, NaN for struts without one (None: none)."""
    if not est.yaw_var:
        return None
    out = np.array([est.yaw_var.get(sid, np.nan) for sid in plan.struts], dtype=np.float64)
    bad = ~(np.isnan(out) | (out >= 0.0)) | np.isinf(out)
    if np.any(bad):
        sid = plan.struts[int(np.flatnonzero(bad)[0])]
        raise FusionError(f"yaw_var: strut {sid} variance must be finite and >= 0")
    return out if np.any(np.isfinite(out)) else None


# ------------------------------------------------------------------- Alg. 1 core
def vertex_yaw(plan: GroupPlan, psi: F64) -> F64:
    """Θ (V,): yaw of each vertex's H frame in H_r, the signed sum of ψ along the tree path."""
    out: F64 = plan.path @ psi
    return out


def compose(
    plan: GroupPlan,
    arr: GroupArrays,
    theta: F64,
    q_hr_s: F64,
) -> tuple[F64, F64, F64, F64]:
    """Alg. 1 given vertex yaws ``theta`` (V,) and strut orientations ``q_hr_s`` (S, 4) in H_r.

    Returns ``(vertex_position (V,3), node_orientation (N,4), strut_position (S,3), z (S,3))``.
    """
    z = quat.rotate(q_hr_s, E_Z) if len(q_hr_s) else np.zeros((0, 3))
    length = (arr.reach_lower + arr.reach_upper)[:, None]
    pos: F64 = np.asarray(plan.path @ (length * z))  # p_m = p_n + (l_n + l_m) d, summed
    low_real = plan.real[plan.lower]
    strut_pos = np.where(
        low_real[:, None],
        pos[plan.lower] + arr.reach_lower[:, None] * z,
        pos[plan.upper] - arr.reach_upper[:, None] * z,
    )
    q_hr_h = quat.yaw_quat(theta[plan.node_index])
    q_hr_n = quat.mul(q_hr_h, arr.q_h_n) if len(q_hr_h) else np.zeros((0, 4))
    return pos, q_hr_n, strut_pos, z


def strut_orientations(arr: GroupArrays, theta: F64) -> F64:
    """H_r q_S_j = yaw(Θ_i) ⊗ H_i q_S_j for every strut, i its estimate's reference node."""
    if len(arr.q_h_s) == 0:
        return np.zeros((0, 4))
    out: F64 = quat.mul(quat.yaw_quat(theta[arr.ref]), arr.q_h_s)
    return out


def assemble(
    plans: Iterable[tuple[GroupPlan, GroupArrays, F64, F64]],
) -> ConfigurationEstimate:
    """ConfigurationEstimate from per-group ``(plan, arrays, theta, q_hr_s)``."""
    roots: list[int] = []
    node_root: dict[int, int] = {}
    strut_root: dict[int, int] = {}
    node_position: dict[int, F64] = {}
    node_orientation: dict[int, F64] = {}
    node_yaw: dict[int, float] = {}
    strut_position: dict[int, F64] = {}
    strut_orientation: dict[int, F64] = {}
    free_end: dict[int, F64] = {}
    for plan, arr, theta, q_hr_s in plans:
        pos, q_hr_n, spos, _ = compose(plan, arr, theta, q_hr_s)
        roots.append(plan.root)
        nids, sids = plan.node_ids, plan.struts
        node_root.update(dict.fromkeys(nids, plan.root))
        node_position.update(zip(nids, pos[plan.node_index], strict=True))
        node_orientation.update(zip(nids, q_hr_n, strict=True))
        node_yaw.update(zip(nids, theta[plan.node_index].tolist(), strict=True))
        strut_root.update(dict.fromkeys(sids, plan.root))
        strut_position.update(zip(sids, spos, strict=True))
        strut_orientation.update(zip(sids, q_hr_s, strict=True))
        for s in np.flatnonzero(~plan.two_ended):
            free = plan.lower[s] if not plan.real[plan.lower[s]] else plan.upper[s]
            free_end[sids[s]] = pos[free]
    return ConfigurationEstimate(
        roots=tuple(roots),
        node_root=node_root,
        strut_root=strut_root,
        node_position=node_position,
        node_orientation=node_orientation,
        node_yaw=node_yaw,
        strut_position=strut_position,
        strut_orientation=strut_orientation,
        free_end_position=free_end,
    )


def fuse(
    plan: FusionPlan | Topology, estimates: ModuleEstimates, spec: ModuleSpec = SPEC
) -> ConfigurationEstimate:
    """Alg. 1: every node's and strut's pose relative to its group root's H frame.

    ``plan`` is a :class:`FusionPlan` or a :class:`Topology` (default roots, breadth-first trees,
    the plan cached per ``topology.version`` by :func:`plan_for`).
    """
    if isinstance(plan, Topology):
        plan = plan_for(plan)
    parts = []
    for gp in plan.groups:
        arr = gather(gp, estimates, spec)
        theta = vertex_yaw(gp, arr.psi)
        parts.append((gp, arr, theta, strut_orientations(arr, theta)))
    return assemble(parts)
