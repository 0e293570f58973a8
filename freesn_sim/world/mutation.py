"""The mutable world: :class:`World` = :class:`~freesn_sim.world.view.WorldView` plus building,
connections, commands, settling and stepping.

:class:`World` owns a :class:`~freesn_sim.world.state.WorldState`, changes it only here, and
hands the maths to :mod:`freesn_sim.world.closure`; the reads it inherits.  Section and equation
numbers refer to Tu & Lam, "Configuration Identification for a Freeform Modular
Self-reconfigurable Robot – FreeSN".
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freesn_agent import quat
from freesn_agent.angles import wrap_angle
from freesn_agent.frames import vehicle_matrix
from freesn_agent.ids import Side
from freesn_agent.spec import SPEC, ModuleSpec

from ..vehicle import body_to_wheel, relative_rate, slip_weights
from . import closure
from .state import D_UPPER, NODE, STRUT, Connector, StepReport, TruthToken, WorldState
from .view import WorldView

F64 = NDArray[np.float64]


class World(WorldView):
    """Kinematic world of FreeSN node and strut modules (see :mod:`freesn_sim.world`).

    ``spec``: module specification (Table I).  ``attach_distance`` (m): how close a free
    connector must bring its node-centre point to a node centre to attach (lateral + axial
    misalignment).  ``attach_height`` / ``detach_height`` (m): magnet heights at or below which a
    free connector can attach, at or above which an attached one lets go.  ``closure_tol`` (m):
    the closure residual the projection must reach.  All assumed values are discussed in
    ``KINEMATICS.md``.
    """

    DEFAULT_ATTACH_DISTANCE = 0.008  # m (KINEMATICS.md: the lowered magnets pull a connector in)
    DEFAULT_ATTACH_HEIGHT = 0.005  # m
    DEFAULT_DETACH_HEIGHT = 0.008  # m
    DEFAULT_CLOSURE_TOL = 1e-9  # m

    def __init__(
        self,
        spec: ModuleSpec = SPEC,
        *,
        attach_distance: float = DEFAULT_ATTACH_DISTANCE,
        attach_height: float = DEFAULT_ATTACH_HEIGHT,
        detach_height: float = DEFAULT_DETACH_HEIGHT,
        closure_tol: float = DEFAULT_CLOSURE_TOL,
    ) -> None:
        if not spec.magnet_height_min < attach_height < detach_height <= spec.magnet_height_max:
            raise ValueError("need magnet_height_min < attach_height < detach_height ≤ max")
        super().__init__(
            WorldState(
                spec,
                attach_distance=attach_distance,
                attach_height=attach_height,
                detach_height=detach_height,
                closure_tol=closure_tol,
            )
        )
        self._w_slip = slip_weights(spec)  # (3,) square roots of the contact-slip metric
        #: (topology, r, p) the last step left the world in, when nothing could move it on
        #: (see :meth:`_at_rest`); None otherwise
        self._rest: tuple[closure.Topology, F64, F64] | None = None
        self.rest_steps = 0  # steps taken through the at-rest path

    def truth_token(self, module_id: int | None = None) -> TruthToken:
        """What the world's truth is now (:class:`~freesn_sim.world.state.TruthToken`): a
        reader that kept the token of its last read knows, by ``==``, whether anything a sensor
        reads changed since.  ``module_id`` is ignored (any module: one world, one token)."""
        return TruthToken(self._state)

    def view(self) -> WorldView:
        """A read-only :class:`WorldView` of this world (live: it follows every later change)."""
        return WorldView(self._state)

    # ------------------------------------------------------------------ building
    def add_node(
        self,
        node_id: int,
        position: ArrayLike,
        q_w_n: ArrayLike | None = None,
        *,
        fixed: bool = False,
    ) -> None:
        """Add node ``node_id`` at ``position`` ``(3,)`` m (W) with orientation ``q_w_n`` ``(4,)``
        (identity by default); ``fixed`` holds it (the paper's counterweight base / the ground)."""
        st = self._state
        if node_id in st.node_row:
            raise ValueError(f"node {node_id} already exists")
        q = quat.IDENTITY if q_w_n is None else np.asarray(q_w_n, dtype=np.float64)
        row = st.add_row(NODE, int(node_id), q, np.asarray(position, float), fixed, True)
        st.node_row[int(node_id)] = row
        st.psi_h[int(node_id)] = float(math.atan2(st.r[row, 1, 0], st.r[row, 0, 0]))

    def add_strut(
        self,
        strut_id: int,
        *,
        magnet_height: tuple[float, float] = (0.0, 0.0),
        position: ArrayLike | None = None,
        q_w_s: ArrayLike | None = None,
        fixed: bool = False,
        variation: Any = None,
    ) -> None:
        """Add strut ``strut_id``; ``magnet_height`` = (lower, upper) m within Table I's range.

        Give its pose (``position`` m, ``q_w_s``) here, or place it later from a connection with
        :meth:`place_strut`.  ``variation`` is the strut's manufacturing variation (a
        :class:`freesn_sim.variation.StrutVariation`), handed on in :meth:`arrays`.
        """
        st = self._state
        if strut_id in st.strut_row:
            raise ValueError(f"strut {strut_id} already exists")
        placed = position is not None and q_w_s is not None
        if (position is None) != (q_w_s is None):
            raise ValueError(f"strut {strut_id}: give both position and q_w_s, or neither")
        p = np.zeros(3) if position is None else np.asarray(position, float)
        q = quat.IDENTITY if q_w_s is None else np.asarray(q_w_s, float)
        row = st.add_row(STRUT, int(strut_id), q, p, fixed, placed)
        st.strut_row[int(strut_id)] = row
        for side, h in zip((Side.LOWER, Side.UPPER), magnet_height, strict=True):
            h = self._check_height(h, f"strut {strut_id} {side.name.lower()} magnet_height")
            st.conn[(int(strut_id), side)] = Connector(node=None, height=h, height_cmd=h)
        st.variation[int(strut_id)] = variation

    def _check_height(self, h: float, what: str) -> float:
        lo, hi = self.spec.magnet_height_min, self.spec.magnet_height_max
        if not lo - 1e-12 <= h <= hi + 1e-12:
            raise ValueError(f"{what} {h} m outside the Table I range [{lo}, {hi}] m")
        return float(min(max(h, lo), hi))

    def place_strut(
        self, strut_id: int, side: Side, node_id: int, p_n: ArrayLike, heading: float
    ) -> None:
        """Pose strut ``strut_id`` so that its ``side`` connector sits on node ``node_id`` at the
        unit vector ``p_n`` ``(3,)`` (node frame) with vehicle ``heading`` (rad, in
        ``tangent_basis(p_n)``).  Does not attach (see :meth:`attach`)."""
        st = self._state
        rs, rn = st.row_s(strut_id), st.row_n(node_id)
        side = Side(side)
        p = np.asarray(p_n, dtype=np.float64)
        if abs(float(np.linalg.norm(p)) - 1.0) > 1e-6:
            raise ValueError(f"p_n {p.tolist()} is not a unit vector")
        p = p / np.linalg.norm(p)
        r_w_v = st.r[rn] @ vehicle_matrix(p, np.asarray(heading, dtype=np.float64))
        st.r[rs] = r_w_v if side is Side.LOWER else r_w_v @ D_UPPER
        st.q_cache = None
        st.p[rs] = st.p[rn] + self.reach(strut_id, side) * (st.r[rn] @ p)
        st.placed[rs] = True
        st.topo = None
        st.version += 1

    # ------------------------------------------------------------------ connections
    def attach(
        self,
        strut_id: int,
        side: Side,
        node_id: int,
        *,
        tolerance: float | None = None,
        settle: bool = True,
    ) -> None:
        """Attach connector ``(strut_id, side)`` to node ``node_id`` where it stands.

        Raises ``ValueError`` if the connector is attached already, the strut's other side is on
        the same node, the :meth:`gap` exceeds ``tolerance`` (default ``attach_distance``) or the
        connection point is closer than ``spec.min_connector_angle`` to another connector on that
        node.  With ``settle`` the world then projects onto the closure constraints (raising
        ``ValueError`` and undoing the attachment if that is impossible).
        """
        st = self._state
        side = Side(side)
        c = st.connector(strut_id, side)
        rs = st.row_s(strut_id)
        st.row_n(node_id)
        if not st.placed[rs]:
            raise ValueError(f"strut {strut_id} has no pose yet (place_strut first)")
        self.check_attach(strut_id, side, node_id, tolerance)
        c.node = node_id
        st.topo = None
        st.version += 1
        if settle:
            saved = (st.r.copy(), st.p.copy(), st.residual)
            try:
                self.settle()
            except ValueError:
                c.node = None
                st.topo = None
                st.version += 1
                st.r, st.p, st.residual = saved
                st.q_cache = None
                raise

    def _direction_to(self, strut_id: int, node_id: int) -> F64:
        """``(3,)`` unit vector from node ``node_id``'s centre to the strut centre, node frame."""
        st = self._state
        rs, rn = st.row_s(strut_id), st.row_n(node_id)
        d = st.r[rn].T @ (st.p[rs] - st.p[rn])
        out: F64 = d / np.linalg.norm(d)
        return out

    def detach(self, strut_id: int, side: Side) -> None:
        """Detach connector ``(strut_id, side)`` (no-op if it is free); the strut stays put."""
        c = self._state.connector(strut_id, side)
        if c.node is not None:
            c.node = None
            self._state.topo = None
            self._state.version += 1

    def carry(self, strut_id: int, position: ArrayLike, q_w_s: ArrayLike) -> None:
        """Put strut ``strut_id`` (both connectors free) at ``position`` ``(3,)`` m with
        orientation ``q_w_s`` ``(4,)``: a person carrying it (the scenario motions ``remove`` and
        ``replace``).  The move happens between two steps (the next step's velocity is taken from
        the new position), so the IMU does not see the carrying itself.  Raises ``ValueError`` if
        a connector is attached."""
        st = self._state
        rs = st.row_s(strut_id)
        for side in Side:
            node = st.conn[(strut_id, side)].node
            if node is not None:
                raise ValueError(f"strut {strut_id} {side.name.lower()} is on node {node}")
        q = quat.normalize(np.asarray(q_w_s, dtype=np.float64))
        r, p = st.r.copy(), st.p.copy()
        r[rs] = quat.to_matrix(q)
        p[rs] = np.asarray(position, dtype=np.float64)
        st.r, st.p = r, p
        st.placed[rs] = True
        st.q_cache = None
        st.topo = None
        st.version += 1

    def set_fixed(self, kind: str, ident: int, fixed: bool) -> None:
        """Hold (``fixed=True``) or release module ``(kind, ident)``; kind "node" or "strut"."""
        if kind not in (NODE, STRUT):
            raise ValueError(f"kind must be 'node' or 'strut', not {kind!r}")
        st = self._state
        st.fixed[st.row(kind, ident)] = fixed
        st.topo = None
        st.version += 1

    def _topology(self) -> closure.Topology:
        """The attachments' :class:`~freesn_sim.world.closure.Topology`, cached in the state."""
        st = self._state
        if st.topo is None:
            is_node = np.array([k == NODE for k in st.kind], dtype=bool)
            st.topo = closure.build_topology(
                st.attachments(), st.strut_row, st.node_row, st.fixed, is_node
            )
        return st.topo

    def settle(self, max_iter: int = 50) -> float:
        """Project the world onto its closure constraints; returns the residual (m).

        Raises ``ValueError`` when the residual stays above ``closure_tol`` (the connections are
        geometrically impossible, e.g. a strut too short between two fixed nodes)."""
        st = self._state
        for sid, row in st.strut_row.items():
            if not st.placed[row]:
                raise ValueError(f"strut {sid} has no pose (no connection places it)")
        t = self._topology()
        st.r, st.p, res = closure.project(t, st.r, st.p, st.reaches(t.att), max_iter)
        st.q_cache = None
        st.residual = res
        st.version += 1
        if res > st.closure_tol:
            raise ValueError(f"connections cannot be closed: residual {res:.3e} m")
        return res

    # ------------------------------------------------------------------ commands
    def set_wheel_speeds(self, strut_id: int, side: Side, left: float, right: float) -> None:
        """Command the wheel speeds (rad/s) of the vehicle on ``side``; each is clipped to
        ``±spec.wheel_speed_max`` (Table I's 20 RPM, the motor's no-load speed)."""
        lim = self.spec.wheel_speed_max
        c = self._state.connector(strut_id, side)
        c.wheel_cmd = np.clip(np.array([left, right], float), -lim, lim)

    def set_magnet_height(self, strut_id: int, side: Side, height: float) -> None:
        """Command a lifter's magnet height (m); clipped to Table I's range (the limit switches).
        The lifter moves towards it at ``spec.lifter_speed``."""
        lo, hi = self.spec.magnet_height_min, self.spec.magnet_height_max
        self._state.connector(strut_id, side).height_cmd = float(min(max(height, lo), hi))

    # ------------------------------------------------------------------ stepping
    def step(self, dt: float) -> StepReport:
        """Advance the world by ``dt`` seconds: lifters, rolling with closure, slip accounting,
        attach/detach.  Returns a :class:`StepReport`."""
        if dt <= 0.0:
            raise ValueError("dt must be positive")
        st = self._state
        spec = st.spec
        t = self._topology()
        if self._at_rest(t):
            return self._step_at_rest(dt)
        # lifters (Table I rated speed)
        dh = spec.lifter_speed * dt
        moved: list[tuple[tuple[int, Side], float]] = []
        for key, c in st.conn.items():
            new = c.height + min(max(c.height_cmd - c.height, -dh), dh)
            if new != c.height:
                moved.append((key, c.height))
                c.height = new
        # st.r / st.p are replaced below, never written in place: these stay the start of the step
        r_old, p_old = st.r, st.p
        stalled: list[tuple[int, Side]] = []
        slip_rms = 0.0
        n_att = len(t.att)
        rot = t.rot
        if n_att:
            lengths = st.reaches(t.att)
            cmd = st.wheel_cmds(t.att)  # (n_att, 2) rad/s
            r_nv_old = closure.r_n_v(t, r_old)
            r_int = r_old
            if len(rot):
                omega = closure.solve_rates(t, r_old, lengths, cmd, self._w_slip, spec)
                r_int = r_old.copy()
                if np.any(omega):  # exp(0) = I exactly: a world at rest keeps R as it is
                    r_int[rot] = closure.exp_so3(omega * dt) @ r_old[rot]  # R ← exp(dt ω) R
            r, p, res = closure.project(t, r_int, p_old, lengths)
            if res > st.closure_tol and moved:
                # lifters whose length change the closure cannot absorb stall this step
                attached = {(s, sd) for s, sd, _ in t.att}
                for key, h_prev in moved:
                    c = st.conn[key]
                    if key in attached and min(h_prev, c.height) < 0.0:
                        c.height = h_prev
                        stalled.append(key)
                r, p, res = closure.project(t, r_int, p_old, st.reaches(t.att), 30)
            st.residual = res
            st.n_steps += 1
            if st.n_steps % 256 == 0 and len(rot):  # re-orthonormalise the integrated rows
                r[rot] = quat.to_matrix(quat.from_matrix(r[rot]))  # r is project's own copy
            st.r, st.p = r, p
            # relative (vehicle) and body rotation increments in one conversion
            d_rel = np.swapaxes(r_nv_old, 1, 2) @ closure.r_n_v(t, r)
            d_body = np.swapaxes(r_old[rot], 1, 2) @ r[rot]
            rv = closure.log_so3(np.concatenate([d_rel, d_body]))
            rho = rv[:n_att]  # (n_att, 3) rad, in V at the start of the step
            # ground-truth slip: commanded wheel angles minus what the vehicles really rolled
            rolled = body_to_wheel(rho[:, 1:], spec)  # Eq. 26
            err = (rho - relative_rate(cmd, spec) * dt) * self._w_slip  # Eq. 7
            slip_rms = math.sqrt(float(np.sum(err * err)) / n_att / 2.0) / dt
            cmd_dt = cmd * dt  # the same products as cmd[a] * dt, in one call
            lateral = (spec.node_radius * rho[:, 0]).tolist()
            for a, (s, sd, _) in enumerate(t.att):
                c = st.conn[(s, sd)]
                c.wheel_slip = c.wheel_slip + cmd_dt[a] - rolled[a]
                c.lateral_slip += lateral[a]
            omega_b = np.zeros(st.omega_b.shape)
            omega_b[rot] = rv[n_att:] / dt
        else:
            st.residual = 0.0
            omega_b = np.zeros(st.omega_b.shape)
        st.q_cache = None
        for c in st.conn.values():
            w_cmd = c.wheel_cmd
            if w_cmd[0] != 0.0 or w_cmd[1] != 0.0:  # a still wheel keeps its angle exactly
                c.wheel_angle = c.wheel_angle + w_cmd * dt
        # true kinematic derivatives (mean over the step) for IMU models
        st.omega_b = omega_b
        v = (st.p - p_old) / dt
        st.acc = (v - st.v) / dt
        st.v = v
        # H frames follow the vertical component of each node's rotation increment (in W)
        dw_z = np.einsum("mj,mj->m", r_old[:, 2, :], omega_b) * dt
        for nid, row in st.node_row.items():
            if dw_z[row] != 0.0:
                st.psi_h[nid] = wrap_angle(st.psi_h[nid] + float(dw_z[row]))
        st.time += dt
        st.version += 1
        events = self._attach_detach()
        # the next step may take the at-rest path if this one closed the loops and changed
        # nothing that the next one could carry on (no event; lifters and wheels checked then)
        closed = st.residual <= st.closure_tol and not events and not stalled
        self._rest = (t, st.r, st.p) if closed and st.topo is t else None
        return StepReport(
            time=st.time,
            closure_residual=st.residual,
            slip_speed_rms=slip_rms,
            events=tuple(events),
            stalled=tuple(stalled),
        )

    def _at_rest(self, t: closure.Topology) -> bool:
        """True when a full step would leave every pose as it is: the last step closed the
        loops of this same topology and left ``r`` / ``p`` untouched since, no lifter is away
        from its target and no wheel is commanded.  Then the projection starts from its own
        fixed point (to its 1e-13 m tolerance) and every rate is zero, so :meth:`step` takes
        :meth:`_step_at_rest` instead (a world at rest between identification swings costs
        ≈ 25 µs a step instead of ≈ 230 µs; ``bench/bench_swarm_scale.py``)."""
        rest = self._rest
        st = self._state
        if rest is None or rest[0] is not t or rest[1] is not st.r or rest[2] is not st.p:
            return False
        for c in st.conn.values():
            if c.height != c.height_cmd or c.wheel_cmd[0] != 0.0 or c.wheel_cmd[1] != 0.0:
                return False
        return True

    def _step_at_rest(self, dt: float) -> StepReport:
        """:meth:`step` of a world at rest (:meth:`_at_rest`): poses, wheel angles, slips, H
        yaws and connections stay; rates and velocities are zero and the acceleration is the
        change of velocity over the step (as the full step computes them).  The attach/detach
        check is skipped: its inputs (heights, poses, topology) are those it last ran on."""
        st = self._state
        if st.v.any() or st.acc.any() or st.omega_b.any():  # else these stay zero
            st.omega_b = np.zeros(st.omega_b.shape)
            st.acc = -st.v / dt  # (v = 0 − v_prev) / dt
            st.v = np.zeros_like(st.v)
            st.version += 1
        st.time += dt
        self.rest_steps += 1
        return StepReport(
            time=st.time,
            closure_residual=st.residual,
            slip_speed_rms=0.0,
            events=(),
            stalled=(),
        )

    def _attach_detach(self) -> list[str]:
        """Let go of connectors raised to ``detach_height``; attach free ones lowered to
        ``attach_height`` onto the nearest node within ``attach_distance``.  Returns events."""
        st = self._state
        events: list[str] = []
        for (sid, side), c in st.conn.items():
            if c.node is not None and c.height >= st.detach_height - 1e-12:
                events.append(f"detach {sid} {side.name.lower()} {c.node}")
                self.detach(sid, side)
        for (sid, side), c in st.conn.items():
            if c.node is not None or c.height > st.attach_height + 1e-12:
                continue
            if not st.placed[st.strut_row[sid]]:
                continue
            other = st.conn[(sid, side.other)].node
            nids = [nid for nid in st.node_row if nid != other]
            if not nids:
                continue
            # :meth:`gap` to every candidate node at once: |p_S − σ l z_S − p_N|
            rs = st.strut_row[sid]
            centre = st.p[rs] - side.z_sign * self.reach(sid, side) * st.r[rs, :, 2]
            rows = [st.node_row[nid] for nid in nids]
            gaps = np.linalg.norm(centre[None, :] - st.p[rows], axis=1)
            k = int(np.argmin(gaps))
            if gaps[k] > st.attach_distance:
                continue
            best = (float(gaps[k]), nids[k])
            try:
                self.attach(sid, side, best[1])
            except ValueError:
                continue  # blocked by a neighbouring connector or not closable: stays free
            events.append(f"attach {sid} {side.name.lower()} {best[1]}")
        return events
