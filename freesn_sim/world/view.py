"""Read-only ground truth of a world: :class:`WorldView`.

Every query a sensor model, the simulated HAL port, a metric or a test needs — poses, connections,
connection points and headings, lifters, wheels and slip, IMU truth, filter truth (H frames, yaw
differences), field-model inputs and a plain-Python :meth:`~WorldView.snapshot`.  Nothing here
changes the world: type code that must only read against :class:`WorldView`
(:class:`~freesn_sim.world.World` is one, and :meth:`World.view
<freesn_sim.world.World.view>` gives a view that has no mutators at all).  Arrays returned are
copies.  Section numbers refer to Tu & Lam, "Configuration Identification for a Freeform Modular
Self-reconfigurable Robot – FreeSN".
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent import quat
from freesn_agent.angles import wrap_angle
from freesn_agent.frames import heading_of
from freesn_agent.ids import Side
from freesn_agent.spec import ModuleSpec

from .state import D_UPPER, GRAVITY, NODE, VehicleSlip, WorldState

if TYPE_CHECKING:  # imported lazily at run time: it pulls in magpylib
    from ..field import ArrayPose

F64 = NDArray[np.float64]


def _copy(a: Any) -> F64:
    out: F64 = np.array(a, dtype=np.float64)
    return out


class WorldView:
    """Read-only ground truth over a :class:`~freesn_sim.world.state.WorldState` (see the module
    docstring); it follows the state live, so a view taken once stays current."""

    def __init__(self, state: WorldState) -> None:
        self._state = state

    # ------------------------------------------------------------------ parameters
    @property
    def spec(self) -> ModuleSpec:
        """Module specification (Table I)."""
        return self._state.spec

    @property
    def time(self) -> float:
        """World time (s)."""
        return self._state.time

    @property
    def attach_distance(self) -> float:
        """m: how close a free connector must bring its node-centre point to a node to attach."""
        return self._state.attach_distance

    @property
    def attach_height(self) -> float:
        """m: magnet height at or below which a free connector can attach."""
        return self._state.attach_height

    @property
    def detach_height(self) -> float:
        """m: magnet height at or above which an attached connector lets go."""
        return self._state.detach_height

    @property
    def closure_tol(self) -> float:
        """m: the closure residual the projection must reach."""
        return self._state.closure_tol

    # ------------------------------------------------------------------ modules
    @property
    def node_ids(self) -> list[int]:
        """Sorted node ids."""
        return sorted(self._state.node_row)

    @property
    def strut_ids(self) -> list[int]:
        """Sorted strut ids."""
        return sorted(self._state.strut_row)

    def is_placed(self, strut_id: int) -> bool:
        """Whether strut ``strut_id`` has a pose (given to ``add_strut`` or by ``place_strut``)."""
        st = self._state
        return bool(st.placed[st.row_s(strut_id)])

    def is_fixed(self, kind: str, ident: int) -> bool:
        """Whether module ``(kind, ident)`` (kind "node" or "strut") is held."""
        st = self._state
        return bool(st.fixed[st.row(kind, ident)])

    def closure_residual(self) -> float:
        """Closure residual (m) after the last step / settle: max |p_S − p_N − σ l z_S|."""
        return self._state.residual

    def variation(self, strut_id: int) -> Any:
        """The strut's manufacturing-variation object (or ``None``)."""
        self._state.row_s(strut_id)
        return self._state.variation[strut_id]

    # ------------------------------------------------------------------ poses
    def q_w_n(self, node_id: int) -> F64:
        """``(4,)`` orientation of node ``node_id`` (N → W), ``w ≥ 0``."""
        st = self._state
        return _copy(st.quats()[st.row_n(node_id)])

    def q_w_s(self, strut_id: int) -> F64:
        """``(4,)`` orientation of strut ``strut_id`` (S → W), ``w ≥ 0``."""
        st = self._state
        return _copy(st.quats()[st.row_s(strut_id)])

    def r_w_n(self, node_id: int) -> F64:
        """``(3, 3)`` rotation matrix ``R_W_N`` of node ``node_id``."""
        st = self._state
        return _copy(st.r[st.row_n(node_id)])

    def r_w_s(self, strut_id: int) -> F64:
        """``(3, 3)`` rotation matrix ``R_W_S`` of strut ``strut_id``."""
        st = self._state
        return _copy(st.r[st.row_s(strut_id)])

    def node_position(self, node_id: int) -> F64:
        """``(3,)`` m, node centre in W."""
        st = self._state
        return _copy(st.p[st.row_n(node_id)])

    def strut_position(self, strut_id: int) -> F64:
        """``(3,)`` m, strut centre (origin of S) in W."""
        st = self._state
        return _copy(st.p[st.row_s(strut_id)])

    # ------------------------------------------------------------------ connections
    def connection(self, strut_id: int, side: Side) -> int | None:
        """Node id the connector is attached to, or ``None`` (free: the virtual node whose id, in
        the paper's graph, is the strut id)."""
        return self._state.connector(strut_id, side).node

    def edges(self) -> list[tuple[int, int | None, int | None]]:
        """``(strut_id, lower node or None, upper node or None)`` for every strut (the directed
        edges of the topology graph, Sec. IV-C)."""
        conn = self._state.conn
        return [(s, conn[(s, Side.LOWER)].node, conn[(s, Side.UPPER)].node) for s in self.strut_ids]

    def connectors_on(self, node_id: int) -> list[tuple[int, Side]]:
        """``(strut_id, side)`` of the connectors attached to node ``node_id``, sorted."""
        self._state.row_n(node_id)
        return sorted(k for k, c in self._state.conn.items() if c.node == node_id)

    def reach(self, strut_id: int, side: Side) -> float:
        """``l`` (m): node centre to strut centre for this connector at its magnet height."""
        return self._state.spec.strut_reach_at(self._state.connector(strut_id, side).height)

    def gap(self, strut_id: int, side: Side, node_id: int) -> float:
        """Distance (m) between node ``node_id``'s centre and the point where this connector needs
        a node centre (``p_S − σ l z_S``); 0 for a connector seated exactly."""
        st = self._state
        rs, rn = st.row_s(strut_id), st.row_n(node_id)
        side = Side(side)
        z = st.r[rs, :, 2]
        centre = st.p[rs] - side.z_sign * self.reach(strut_id, side) * z
        return float(np.linalg.norm(centre - st.p[rn]))

    def crowding(self, strut_id: int, node_id: int) -> str:
        """Why strut ``strut_id`` cannot attach to node ``node_id`` where it stands ('' if it
        can): its connection point closer than ``spec.min_connector_angle`` to another one on
        that node (Sec. II-C / III-B)."""
        st = self._state
        rs, rn = st.row_s(strut_id), st.row_n(node_id)
        d = st.r[rn].T @ (st.p[rs] - st.p[rn])
        p_new = d / np.linalg.norm(d)
        for sid, sd in self.connectors_on(node_id):
            ang = float(quat.central_angle(p_new, self.p_n(sid, sd)))
            if ang < self.spec.min_connector_angle - 1e-9:
                return (
                    f"would sit {math.degrees(ang):.1f}° from strut {sid} {sd.name.lower()} on "
                    f"node {node_id} (minimum {math.degrees(self.spec.min_connector_angle):.1f}°)"
                )
        return ""

    def check_attach(
        self, strut_id: int, side: Side, node_id: int, tolerance: float | None = None
    ) -> None:
        """Raise ``ValueError`` (naming why) unless connector ``(strut_id, side)`` can attach to
        node ``node_id`` where it stands: free, the strut's other side not on that node, its
        :meth:`gap` within ``tolerance`` (default ``attach_distance``), not :meth:`crowding`.
        The one precondition of both worlds' ``attach``."""
        st = self._state
        side = Side(side)
        c = st.connector(strut_id, side)
        st.row_n(node_id)
        if c.node is not None:
            raise ValueError(f"strut {strut_id} {side.name.lower()} is attached to node {c.node}")
        if st.conn[(strut_id, side.other)].node == node_id:
            raise ValueError(f"strut {strut_id}: both connectors on node {node_id}")
        tol = st.attach_distance if tolerance is None else tolerance
        g = self.gap(strut_id, side, node_id)
        if g > tol:
            raise ValueError(
                f"strut {strut_id} {side.name.lower()} is {g * 1e3:.3f} mm from node {node_id} "
                f"(tolerance {tol * 1e3:.3f} mm)"
            )
        reason = self.crowding(strut_id, node_id)
        if reason:
            raise ValueError(f"strut {strut_id} {side.name.lower()}: {reason}")

    def q_n_v(self, strut_id: int, side: Side, node_id: int | None = None) -> F64:
        """``(4,)`` vehicle frame of connector ``(strut_id, side)`` in the frame of ``node_id``
        (default: the node it is attached to)."""
        return quat.from_matrix(self.r_n_v(strut_id, side, node_id))

    def r_n_v(self, strut_id: int, side: Side, node_id: int | None = None) -> F64:
        """``(3, 3)`` ``R_N_V`` of connector ``(strut_id, side)`` (as :meth:`q_n_v`)."""
        st = self._state
        side = Side(side)
        nid = st.connector(strut_id, side).node if node_id is None else node_id
        if nid is None:
            raise ValueError(f"strut {strut_id} {side.name.lower()} is free: give node_id")
        r_w_v = st.r[st.row_s(strut_id)]
        if side is Side.UPPER:
            r_w_v = r_w_v @ D_UPPER
        out: F64 = st.r[st.row_n(nid)].T @ r_w_v
        return out

    def p_n(self, strut_id: int, side: Side, node_id: int | None = None) -> F64:
        """``(3,)`` unit vector to the connector's magnet array centre in the node frame
        (``N p̂``, Sec. IV-A): the vehicle's z axis."""
        return self.r_n_v(strut_id, side, node_id)[:, 2].copy()

    def heading(self, strut_id: int, side: Side, node_id: int | None = None) -> float:
        """Vehicle heading (rad) at ``p_n`` (``freesn_agent.frames.heading_of``)."""
        r = self.r_n_v(strut_id, side, node_id)
        return float(heading_of(r[:, 2], r[:, 0]))

    # ------------------------------------------------------------------ lifters and wheels
    def magnet_height(self, strut_id: int, side: Side) -> float:
        """Magnet height (m) of the connector's lifter."""
        return self._state.connector(strut_id, side).height

    def magnet_height_command(self, strut_id: int, side: Side) -> float:
        """The lifter's current target (m)."""
        return self._state.connector(strut_id, side).height_cmd

    def wheel_speeds(self, strut_id: int, side: Side) -> F64:
        """``(2,)`` rad/s, the commanded (clipped) left/right wheel speeds."""
        return self._state.connector(strut_id, side).wheel_cmd.copy()

    def wheel_angles(self, strut_id: int, side: Side) -> F64:
        """``(2,)`` rad, true left/right wheel (motor) angles since the start — what an encoder
        counts; slip does not appear in them."""
        return self._state.connector(strut_id, side).wheel_angle.copy()

    def slip(self, strut_id: int, side: Side) -> VehicleSlip:
        """Accumulated ground-truth slip of the vehicle (see :class:`VehicleSlip`)."""
        c = self._state.connector(strut_id, side)
        return VehicleSlip(wheel=c.wheel_slip.copy(), lateral=c.lateral_slip)

    # ------------------------------------------------------------------ field-model inputs
    def nearby_connectors(
        self, node_id: int, within: float, max_tilt: float = math.radians(15.0)
    ) -> list[tuple[int, Side, float]]:
        """Free connectors close to node ``node_id``: ``(strut_id, side, gap)`` for each whose
        wheel plane is at most ``within`` m from the node surface (``gap``, m, clamped at 0 — the
        world has no collisions) and whose axis is within ``max_tilt`` rad of the node's radial
        direction, sorted.  These are the arrays a node "sees" while a connector approaches."""
        st = self._state
        spec = st.spec
        rn = st.row_n(node_id)
        out = []
        for (sid, side), c in sorted(st.conn.items()):
            rs = st.strut_row[sid]
            if c.node is not None or not st.placed[rs]:
                continue
            axis = -side.z_sign * st.r[rs, :, 2]  # outward: from the connector into the node
            wheel_pt = st.p[rs] + (spec.strut_reach - spec.node_radius) * axis
            d = wheel_pt - st.p[rn]
            dist = float(np.linalg.norm(d))
            if dist == 0.0 or dist - spec.node_radius > within:
                continue
            if float(quat.central_angle(-axis, d / dist)) > max_tilt:
                continue
            out.append((sid, side, max(0.0, dist - spec.node_radius)))
        return out

    def arrays(self, node_id: int, *, free_within: float = 0.0) -> list[ArrayPose]:
        """The magnet arrays on node ``node_id`` as ``freesn_sim.field.ArrayPose`` (p_n, heading,
        magnet_height, variation — nominal when the strut has none —, side): the attached ones in
        :meth:`connectors_on` order, then, with ``free_within`` > 0, the free connectors of
        :meth:`nearby_connectors` (their magnet height plus the wheel plane's gap to the surface,
        the axis taken as radial)."""
        from ..field import ArrayPose  # imported here: it pulls in magpylib
        from ..variation import StrutVariation

        st = self._state

        def var(sid: int) -> Any:
            v = st.variation[sid]
            return StrutVariation.nominal(st.spec) if v is None else v

        out = []
        for sid, side in self.connectors_on(node_id):
            r = self.r_n_v(sid, side)
            out.append(
                ArrayPose(
                    p_n=r[:, 2].copy(),
                    heading=float(heading_of(r[:, 2], r[:, 0])),
                    magnet_height=self.magnet_height(sid, side),
                    variation=var(sid),
                    side=side,
                )
            )
        if free_within > 0.0:
            rn = st.row_n(node_id)
            for sid, side, gap in self.nearby_connectors(node_id, free_within):
                rs = st.strut_row[sid]
                d = st.r[rn].T @ (st.p[rs] - st.p[rn])
                p = d / np.linalg.norm(d)
                x = st.r[rn].T @ st.r[rs, :, 0]  # V's x is S's x on both sides
                out.append(
                    ArrayPose(
                        p_n=p,
                        heading=float(heading_of(p, x)),
                        magnet_height=self.magnet_height(sid, side) + gap,
                        variation=var(sid),
                        side=side,
                    )
                )
        return out

    # ------------------------------------------------------------------ IMU truth
    def omega_n(self, node_id: int) -> F64:
        """``(3,)`` rad/s, true angular velocity of node ``node_id`` in its body frame N (mean
        over the last step)."""
        st = self._state
        return _copy(st.omega_b[st.row_n(node_id)])

    def omega_s(self, strut_id: int) -> F64:
        """``(3,)`` rad/s, true angular velocity of strut ``strut_id`` in S (last step)."""
        st = self._state
        return _copy(st.omega_b[st.row_s(strut_id)])

    def _specific_force(self, row: int) -> F64:
        out: F64 = self._specific_forces(np.array([row], dtype=np.int64))[0]
        return out

    def _specific_forces(self, rows: NDArray[np.int64]) -> F64:
        """``(k, 3)`` m/s², ``Rᵀ(a − g)`` of module rows ``rows``: elementwise products and
        sums, so a row's value does not depend on the batch it is computed in."""
        st = self._state
        r, d = st.r[rows], st.acc[rows] - GRAVITY
        out: F64 = r[:, 0, :] * d[:, 0:1] + r[:, 1, :] * d[:, 1:2] + r[:, 2, :] * d[:, 2:3]
        return out

    def body_truth(self, kind: str, ids: Sequence[int]) -> tuple[F64, F64]:
        """``(ω (k, 3) rad/s, specific force (k, 3) m/s²)`` in the body frames of modules
        ``ids`` of ``kind`` ("node" / "strut"): :meth:`omega_n` / :meth:`specific_force_n`
        (or the strut ones) for many modules in one call, the same values."""
        st = self._state
        row = st.row_n if kind == NODE else st.row_s
        rows = np.array([row(i) for i in ids], dtype=np.int64)
        return st.omega_b[rows].copy(), self._specific_forces(rows)

    def strut_truth(self, ids: Sequence[int]) -> tuple[F64, F64]:
        """``(wheel angles (k, 2, 2) rad [strut, side, (left, right)], magnet heights (k, 2)
        m [strut, side])`` of struts ``ids``: :meth:`wheel_angles` / :meth:`magnet_height` for
        many struts in one call."""
        st = self._state
        for s in ids:
            st.row_s(s)  # ValueError for an unknown strut, as connector() raises
        conn, lower, upper = st.conn, Side.LOWER, Side.UPPER
        cs = [c for s in ids for c in (conn[(s, lower)], conn[(s, upper)])]
        ang = np.array([c.wheel_angle for c in cs], dtype=np.float64).reshape(len(ids), 2, 2)
        h = np.array([c.height for c in cs], dtype=np.float64).reshape(len(ids), 2)
        return ang, h

    def specific_force_n(self, node_id: int) -> F64:
        """``(3,)`` m/s², specific force ``Rᵀ(a − g)`` at the node centre in N (an ideal
        accelerometer; at rest ``Rᵀ (0, 0, 9.81)``)."""
        return self._specific_force(self._state.row_n(node_id))

    def specific_force_s(self, strut_id: int) -> F64:
        """``(3,)`` m/s², specific force at the strut centre in S."""
        return self._specific_force(self._state.row_s(strut_id))

    # ------------------------------------------------------------------ filter truth
    def psi_h(self, node_id: int) -> float:
        """Yaw (rad) of node ``node_id``'s horizontal frame H in W: starts at the node's ZYX yaw
        and follows the vertical component of the node's rotation (Sec. IV-A, as the node filter
        does by zeroing the H-frame yaw rate)."""
        self._state.row_n(node_id)
        return self._state.psi_h[node_id]

    def q_w_h(self, node_id: int) -> F64:
        """``(4,)`` horizontal frame H of the node in W (z up, yaw :meth:`psi_h`)."""
        return quat.yaw_quat(self.psi_h(node_id))

    def q_h_n(self, node_id: int) -> F64:
        """``(4,)`` node orientation in its horizontal frame (the node filter's ``H_N q``)."""
        return quat.mul(quat.conj(self.q_w_h(node_id)), self.q_w_n(node_id))

    def reference_node(self, strut_id: int) -> int | None:
        """The strut filter's reference node (Sec. IV-B-2): the lower connector's node if
        attached, else the upper's, else ``None``."""
        lo = self.connection(strut_id, Side.LOWER)
        return lo if lo is not None else self.connection(strut_id, Side.UPPER)

    def q_h_s(self, strut_id: int, node_id: int | None = None) -> F64:
        """``(4,)`` strut orientation in the H frame of ``node_id`` (default
        :meth:`reference_node`): the strut filter's ``H_S q``."""
        nid = self.reference_node(strut_id) if node_id is None else node_id
        if nid is None:
            raise ValueError(f"strut {strut_id} is attached to no node: give node_id")
        return quat.mul(quat.conj(self.q_w_h(nid)), self.q_w_s(strut_id))

    def z_h(self, strut_id: int, node_id: int | None = None) -> F64:
        """``(3,)`` the strut's z axis in the H frame of ``node_id`` (``H ẑ_S``, Sec. IV-A)."""
        return quat.rotate(self.q_h_s(strut_id, node_id), np.array([0.0, 0.0, 1.0]))

    def yaw_diff(self, strut_id: int) -> float:
        """``ψ_S`` (rad, in [−π, π)): yaw of the upper node's H frame in the lower node's
        (``H_f H_c q = yaw_quat(ψ)``, Sec. IV-B-3).  Needs both connectors attached."""
        lo, up = self.connection(strut_id, Side.LOWER), self.connection(strut_id, Side.UPPER)
        if lo is None or up is None:
            raise ValueError(f"strut {strut_id} is not attached on both sides")
        return wrap_angle(self.psi_h(up) - self.psi_h(lo))

    # ------------------------------------------------------------------ recording
    def snapshot(self) -> dict[str, Any]:
        """The whole ground truth as plain Python (JSON/msgpack-able): time, closure residual,
        per node ``id, position, q_w_n, psi_h, fixed``, per strut ``id, position, q_w_s, fixed``
        and per connector ``side, node (None = free), p_n, heading, magnet_height, wheel_angles,
        wheel_slip, lateral_slip`` (SI units, rad)."""
        st = self._state
        q = st.quats()
        nodes = [
            {
                "id": nid,
                "position": st.p[row].tolist(),
                "q_w_n": q[row].tolist(),
                "psi_h": st.psi_h[nid],
                "fixed": bool(st.fixed[row]),
            }
            for nid, row in sorted(st.node_row.items())
        ]
        struts = []
        for sid, row in sorted(st.strut_row.items()):
            conns = []
            for side in Side:
                c = st.conn[(sid, side)]
                r = None if c.node is None else self.r_n_v(sid, side)
                conns.append(
                    {
                        "side": side.name.lower(),
                        "node": c.node,
                        "p_n": None if r is None else r[:, 2].tolist(),
                        "heading": None if r is None else float(heading_of(r[:, 2], r[:, 0])),
                        "magnet_height": c.height,
                        "wheel_angles": c.wheel_angle.tolist(),
                        "wheel_slip": c.wheel_slip.tolist(),
                        "lateral_slip": c.lateral_slip,
                    }
                )
            struts.append(
                {
                    "id": sid,
                    "position": st.p[row].tolist(),
                    "q_w_s": q[row].tolist(),
                    "fixed": bool(st.fixed[row]),
                    "connectors": conns,
                }
            )
        return {
            "time": st.time,
            "closure_residual": st.residual,
            "nodes": nodes,
            "struts": struts,
        }
