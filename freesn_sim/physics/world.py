"""The physics world: :class:`PhysicsWorld`, MuJoCo dynamics behind the kinematic world's
interface.

It reads like a :class:`~freesn_sim.world.WorldView` — it *is* one, over a
:class:`~freesn_sim.world.WorldState` that every :meth:`~PhysicsWorld.step` refills from the
MuJoCo state — so the sensor models, the simulated HAL port and the metrics work unchanged; it
takes the commands the swarm gives a world (:meth:`~PhysicsWorld.set_wheel_speeds`,
:meth:`~PhysicsWorld.set_magnet_height`, :meth:`~PhysicsWorld.step`, :meth:`~PhysicsWorld.attach`,
:meth:`~PhysicsWorld.detach`, :meth:`~PhysicsWorld.set_fixed`).  The model and its figures are in
``freesn_sim/physics/PHYSICS_WORLD.md``; section and equation numbers refer to Tu & Lam,
"Configuration Identification for a Freeform Modular Self-reconfigurable Robot – FreeSN".
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent import quat
from freesn_agent.angles import wrap_angle
from freesn_agent.ids import Side

from ..vehicle import body_to_wheel
from ..world import NODE, STRUT, StepReport, WorldState, WorldView
from ..world.closure import log_so3
from ..world.state import Connector
from . import drive
from .model import Layout, build_model
from .params import DEFAULT_PARAMS, PhysicsParams

F64 = NDArray[np.float64]

_UPPER_SIGNS = np.array([-1.0, 1.0, 1.0, -1.0])


class PhysicsWorld(WorldView):
    """MuJoCo world of FreeSN modules under gravity, started from the state of ``initial`` (a
    closed kinematic world, e.g. ``Scenario.build_world``; see :func:`~.build.build_physics_world`).

    Same geometry and thresholds as the kinematic world (``attach_distance``, ``attach_height``,
    ``detach_height`` are ``initial``'s).  A module ``fixed`` in ``initial`` is welded to the
    world, except a node resting on the table (centre within ``params.ground_tolerance`` of
    ``r_n``), which friction holds.  ``closure_residual`` is the largest connector-joint violation
    ``|p_S − σ l z_S − p_N|`` (m) after the last step; :attr:`max_violation` the largest so far.
    """

    def __init__(self, initial: WorldView, params: PhysicsParams = DEFAULT_PARAMS) -> None:
        import mujoco

        spec = initial.spec
        st = WorldState(
            spec,
            attach_distance=initial.attach_distance,
            attach_height=initial.attach_height,
            detach_height=initial.detach_height,
            closure_tol=initial.closure_tol,
        )
        self._held: dict[tuple[str, int], bool] = {}
        for nid in initial.node_ids:
            p = initial.node_position(nid)
            on_table = abs(float(p[2]) - spec.node_radius) <= params.ground_tolerance
            held = initial.is_fixed(NODE, nid) and not on_table
            self._held[(NODE, nid)] = held
            st.node_row[nid] = st.add_row(NODE, nid, initial.q_w_n(nid), p, held, True)
            st.psi_h[nid] = initial.psi_h(nid)
        for sid in initial.strut_ids:
            if not initial.is_placed(sid):
                raise ValueError(f"strut {sid} has no pose: the physics world needs every strut")
            held = initial.is_fixed(STRUT, sid)
            self._held[(STRUT, sid)] = held
            st.strut_row[sid] = st.add_row(
                STRUT, sid, initial.q_w_s(sid), initial.strut_position(sid), held, True
            )
            for side in Side:
                st.conn[(sid, side)] = Connector(
                    node=initial.connection(sid, side),
                    height=initial.magnet_height(sid, side),
                    height_cmd=initial.magnet_height_command(sid, side),
                )
            st.variation[sid] = initial.variation(sid)
        super().__init__(st)
        self.params = params
        self._mj = mujoco
        self._k, self._c = drive.gains(params)
        self._gears = drive.actuator_gears(spec)
        n_c = 2 * len(st.strut_row)
        self._ctrl = np.zeros((n_c, 2))  # wheel speeds last handed to the actuators, rad/s
        self._limit = np.ones((n_c, 3))  # actuator force limits, N·m
        self._fric = np.zeros(n_c, dtype=bool)  # the wheels' limit is friction, not the motor
        self._compression = np.zeros(n_c)  # N, joint compression (last step)
        self._node_ids = np.array(sorted(st.node_row), np.int64)
        self._node_rows = np.array([st.node_row[n] for n in self._node_ids], np.int64)
        self.max_violation = 0.0  # m, over every step so far
        self.substeps = 0
        self.rebuilds = 0
        self.model: Any = None
        self.data: Any = None
        self._rebuild()

    def view(self) -> WorldView:
        """A read-only :class:`WorldView` of this world (live)."""
        return WorldView(self._state)

    # ------------------------------------------------------------------ model
    def _rebuild(self) -> None:
        """(Re)compile the model for the current attachments, carrying the dynamic state over:
        poses, velocities, the actuators' wind-up, the joints' and holds' switches and data."""
        old_m, old_d = self.model, self.data
        old_lay = getattr(self, "layout", None)
        m, lay = build_model(self, self.params, self._held)
        d = self._mj.MjData(m)
        if old_m is not None and old_lay is not None:
            d.qpos[:] = old_d.qpos
            d.qvel[:] = old_d.qvel
            d.qacc_warmstart[:] = old_d.qacc_warmstart
            d.eq_active[:] = old_d.eq_active
            m.eq_data[:] = old_m.eq_data
            m.site_pos[lay.joint_site] = old_m.site_pos[old_lay.joint_site]
            old_slot = {key: i for i, key in enumerate(old_lay.slots)}
            for i, key in enumerate(lay.slots):
                j = old_slot.get(key)
                if j is not None:
                    d.act[3 * i : 3 * i + 3] = old_d.act[3 * j : 3 * j + 3]
                    d.ctrl[3 * i : 3 * i + 3] = old_d.ctrl[3 * j : 3 * j + 3]
                else:
                    self._ctrl[key[0]] = 0.0
        self.model, self.data, self.layout = m, d, lay
        st = self._state
        self._slot_ci = np.array([ci for ci, _ in lay.slots], np.int64)
        self._rows_s = np.array(
            [st.strut_row[lay.connectors[ci][0]] for ci, _ in lay.slots], np.int64
        )
        self._rows_n = np.array([st.node_row[nid] for _, nid in lay.slots], np.int64)
        # the state's connector objects, in layout order and in slot order (the world keeps
        # them: commands and steps write their fields)
        self._conns = [st.conn[key] for key in lay.connectors]
        self._slot_conns = [self._conns[ci] for ci, _ in lay.slots]
        self._slot_sigma = np.array([lay.connectors[ci][1].z_sign for ci, _ in lay.slots], float)
        upper = np.array([lay.connectors[ci][1] is Side.UPPER for ci, _ in lay.slots], bool)
        self._upper = upper
        self._flip = np.where(upper[:, None], [1.0, -1.0, -1.0], 1.0)[:, None, :]
        self._slot_eq = np.array([lay.joint_eq[key] for key in lay.slots], np.int64)
        self._acts = 3 * np.arange(len(lay.slots))[:, None] + np.arange(3)
        weld = m.eq_type == self._mj.mjtEq.mjEQ_WELD
        self._eq_rows = np.where(weld, 6, 3).astype(np.int64)
        self._dirty = False
        self.rebuilds += 1
        self._timestep = drive.stable_timestep(
            self.params, self.spec, [len(self.connectors_on(n)) for n in st.node_row]
        )
        self._refresh_limits()
        self._mj.mj_forward(m, d)

    def _r_n_v(self) -> F64:
        """``(n, 3, 3)`` ``R_N_V`` of the attached connectors (slot order), from the state."""
        st = self._state
        r_w_v = st.r[self._rows_s] * self._flip  # R_W_S · D (D = diag(1, −1, −1) upper)
        out: F64 = np.swapaxes(st.r[self._rows_n], 1, 2) @ r_w_v
        return out

    def _q_n_v(self) -> F64:
        """``(n, 4)`` ``q_N_V`` of the attached connectors from MuJoCo's body frames (after
        :meth:`_read_pose`), slot order: ``q_N⁻¹ ⊗ q_S ⊗ q_S_V``."""
        xq, body = self.data.xquat, self.layout.body
        a, b = xq[body[self._rows_n]].T, xq[body[self._rows_s]].T
        # q_N* ⊗ q_S: quat.mul's Hamilton product written on the columns (no moveaxis/stack)
        aw, ax, ay, az = a[0], -a[1], -a[2], -a[3]
        bw, bx, by, bz = b
        q = np.empty((len(self._rows_n), 4))
        q[:, 0] = aw * bw - ax * bx - ay * by - az * bz
        q[:, 1] = aw * bx + ax * bw + ay * bz - az * by
        q[:, 2] = aw * by - ax * bz + ay * bw + az * bx
        q[:, 3] = aw * bz + ax * by - ay * bx + az * bw
        # ⊗ (0, 1, 0, 0) for the upper side (Q_S_VU): (w, x, y, z) -> (−x, w, z, −y)
        up = q[:, [1, 0, 3, 2]] * _UPPER_SIGNS
        out: F64 = np.where(self._upper[:, None], up, q)
        out /= np.linalg.norm(out, axis=1, keepdims=True)
        return out

    def _slot_heights(self) -> F64:
        """``(n,)`` m: the attached connectors' magnet heights (slot order)."""
        return np.array([c.height for c in self._slot_conns], float)

    def _refresh_limits(self) -> None:
        """Force limits of every attached connector from its magnet height and joint load."""
        ci = self._slot_ci
        if not len(ci):
            return
        h = self._slot_heights()
        normal = drive.normal_force(h, self._compression[ci], self.params)
        lim, fric = drive.force_limits(normal, h < 0.0, self.params, self.spec)
        self._limit[ci], self._fric[ci] = lim, fric
        rng = self.model.actuator_forcerange
        rng[self._acts, 0] = -lim
        rng[self._acts, 1] = lim

    # ------------------------------------------------------------------ commands
    def set_wheel_speeds(self, strut_id: int, side: Side, left: float, right: float) -> None:
        """Command the wheel speeds (rad/s), clipped to ``±spec.wheel_speed_max`` (Table I's 20 RPM
        no-load); the motors follow up to their torque limit and the wheels' friction."""
        lim = self.spec.wheel_speed_max
        c = self._state.connector(strut_id, side)
        c.wheel_cmd = np.clip(np.array([left, right], float), -lim, lim)

    def set_magnet_height(self, strut_id: int, side: Side, height: float) -> None:
        """Command a lifter's magnet height (m), clipped to Table I's range; it moves at
        ``spec.lifter_speed``."""
        lo, hi = self.spec.magnet_height_min, self.spec.magnet_height_max
        self._state.connector(strut_id, side).height_cmd = float(min(max(height, lo), hi))

    def set_fixed(self, kind: str, ident: int, fixed: bool) -> None:
        """Weld module ``(kind, ident)`` to the world where it is now, or release it."""
        if kind not in (NODE, STRUT):
            raise ValueError(f"kind must be 'node' or 'strut', not {kind!r}")
        st = self._state
        row = st.row(kind, ident)
        eq = self.layout.hold_eq[row]
        if fixed:  # weld relpose: the world's pose in the body frame (MuJoCo eq_data[3:10])
            r, p = st.r[row], st.p[row]
            self.model.eq_data[eq, 0:3] = 0.0
            self.model.eq_data[eq, 3:6] = -r.T @ p
            self.model.eq_data[eq, 6:10] = quat.conj(quat.from_matrix(r))
        self.data.eq_active[eq] = 1 if fixed else 0
        st.fixed[row] = fixed
        self._held[(kind, ident)] = fixed

    def attach(
        self,
        strut_id: int,
        side: Side,
        node_id: int,
        *,
        tolerance: float | None = None,
        settle: bool = True,
    ) -> None:
        """Attach connector ``(strut_id, side)`` to node ``node_id`` where it stands (checks as
        the kinematic world's ``attach``: free, not the strut's other node, within ``tolerance``
        — default ``attach_distance`` —, ≥ ``spec.min_connector_angle`` from the node's other
        connectors).  The joint switches on (``eq_active``) with its site where the node centre
        is now; the magnets then pull it onto its nominal place at ``params.capture_speed``.
        ``settle`` is accepted for the kinematic world's signature: the dynamics settle alone."""
        del settle
        st, lay = self._state, self.layout
        side = Side(side)
        c = st.connector(strut_id, side)
        self.check_attach(strut_id, side, node_id, tolerance)
        ci = lay.conn_index[(strut_id, side)]
        rs, rn = st.row_s(strut_id), st.row_n(node_id)
        self.model.site_pos[lay.joint_site[ci]] = st.r[rs].T @ (st.p[rn] - st.p[rs])
        self.data.eq_active[lay.joint_eq[(ci, node_id)]] = 1
        c.node = node_id
        self._compression[ci] = 0.0
        self._dirty = True

    def detach(self, strut_id: int, side: Side) -> None:
        """Detach connector ``(strut_id, side)`` (no-op if it is free): its joint switches off
        (``eq_active``) and gravity takes over."""
        side = Side(side)
        c = self._state.connector(strut_id, side)
        if c.node is not None:
            ci = self.layout.conn_index[(strut_id, side)]
            self.data.eq_active[self.layout.joint_eq[(ci, c.node)]] = 0
            c.node = None
            self._dirty = True

    # ------------------------------------------------------------------ stepping
    def step(self, dt: float) -> StepReport:
        """Advance by ``dt`` s (MuJoCo steps of at most ``params.contact.timestep``): lifters,
        the drive, dynamics, then the bookkeeping the views read (poses, IMU truth, wheel angles
        and slip), stalls and attach / detach / tear-off events."""
        if dt <= 0.0:
            raise ValueError("dt must be positive")
        if self._dirty:
            self._rebuild()
        st = self._state
        m, d = self.model, self.data
        n_sub = max(1, math.ceil(dt / self._timestep - 1e-9))
        m.opt.timestep = dt / n_sub
        moved = self._move_lifters(dt)
        self._command()
        self._refresh_limits()
        r_old, p_old = st.r, st.p
        r_nv_old = self._r_n_v()
        self._mj.mj_step(m, d, nstep=n_sub)
        self.substeps += n_sub
        self._read_pose()
        viol = self._violations()
        stalled = self._stall_lifters(moved, viol)
        # body and vehicle-relative rotation increments over the step, in one conversion
        n_m = len(r_old)
        rv = log_so3(
            np.concatenate(
                [np.swapaxes(r_old, 1, 2) @ st.r, np.swapaxes(r_nv_old, 1, 2) @ self._r_n_v()]
            )
        )
        slip_rms = self._drive_bookkeeping(rv[n_m:], dt) if len(self._slot_ci) else 0.0
        for c in st.conn.values():  # free wheels spin at their command
            if c.node is None:
                c.wheel_angle = c.wheel_angle + c.wheel_cmd * dt
        # IMU truth: mean body rates and the backward second difference (as the kinematic world)
        omega_b = rv[:n_m] / dt
        v = (st.p - p_old) / dt
        st.acc = (v - st.v) / dt
        st.v = v
        st.omega_b = omega_b
        dw_z = np.einsum("mj,mj->m", r_old[:, 2, :], omega_b) * dt
        for nid, row in st.node_row.items():
            if dw_z[row] != 0.0:
                st.psi_h[nid] = wrap_angle(st.psi_h[nid] + float(dw_z[row]))
        st.time += dt
        st.residual = float(viol.max()) if len(viol) else 0.0
        self.max_violation = max(self.max_violation, st.residual)
        events = self._attach_detach()
        return StepReport(
            time=st.time,
            closure_residual=st.residual,
            slip_speed_rms=slip_rms,
            events=tuple(events),
            stalled=tuple(stalled),
        )

    def _move_lifters(self, dt: float) -> list[tuple[int, float]]:
        """Lifters towards their commands at Table I's speed; the joint sites of attached
        connectors follow their reach (``l`` grows as the magnets protrude, Sec. II-A) and
        captured ones are pulled onto it.  Returns ``(connector index, old height)``."""
        dh = self._state.spec.lifter_speed * dt
        moved = []
        for ci, c in enumerate(self._conns):
            if c.height_cmd != c.height:
                moved.append((ci, c.height))
                c.height += min(max(c.height_cmd - c.height, -dh), dh)
        self._pull_sites(self.params.capture_speed * dt + dh)
        return moved

    def _site_goals(self) -> F64:
        """``(n, 3)`` m: the nominal joint-site places ``(0, 0, −σ l(h))`` in S (slot order)."""
        out = np.zeros((len(self._slot_ci), 3))
        # spec.strut_reach_at(h) = l + max(0, −h), for every slot at once
        reach = self._state.spec.strut_reach + np.maximum(0.0, -self._slot_heights())
        out[:, 2] = -self._slot_sigma * reach
        return out

    def _pull_sites(self, step: float) -> None:
        """Move the attached connectors' joint sites at most ``step`` m towards their nominal
        places (the lifter's reach; a capture being pulled in)."""
        if not len(self._slot_ci):
            return
        sites = self.layout.joint_site[self._slot_ci]
        pos = self.model.site_pos[sites]
        e = self._site_goals() - pos
        n = np.linalg.norm(e, axis=1)
        if not n.any():
            return
        scale = np.where(n <= step, 1.0, step / np.maximum(n, 1e-300))
        self.model.site_pos[sites] = pos + e * scale[:, None]

    def _command(self) -> None:
        """Wheel speed controls of the attached connectors (0 for wheels off the shell, magnets
        protruded), with the anchor lead for speed changes (:func:`.drive.lead`)."""
        ci = self._slot_ci
        if not len(ci):
            return
        d, conns = self.data, self._slot_conns
        on_shell = np.array([c.height >= 0.0 for c in conns])
        u = np.array([c.wheel_cmd for c in conns]) * on_shell[:, None]
        if np.array_equal(u, self._ctrl[ci]):
            return  # no change: no lead, the controls hold
        wheels = self._acts[:, :2]
        d.act[wheels] += drive.lead(u - self._ctrl[ci], self.params)
        d.ctrl[wheels] = u
        self._ctrl[ci] = u

    def _read_pose(self) -> None:
        """The state's poses from MuJoCo's kinematics at the current ``qpos``."""
        st, d, body = self._state, self.data, self.layout.body
        self._mj.mj_kinematics(self.model, d)
        st.p = d.xpos[body]
        st.r = d.xmat[body].reshape(-1, 3, 3)
        st.q_cache = None

    def _violations(self) -> F64:
        """``(n,)`` m: |joint site − node centre| of the attached connectors (slot order)."""
        if not len(self._slot_ci):
            return np.zeros(0)
        d, lay = self.data, self.layout
        e = d.site_xpos[lay.joint_site[self._slot_ci]] - d.xpos[lay.body[self._rows_n]]
        out: F64 = np.sqrt(np.einsum("ni,ni->n", e, e))
        return out

    def _stall_lifters(self, moved: list[tuple[int, float]], viol: F64) -> list[tuple[int, Side]]:
        """Lifters that lengthened an attached strut whose joint the structure could not follow
        (violation above ``params.lifter_stall_violation``) go back: they stalled."""
        if not moved:
            return []
        lay, st = self.layout, self._state
        strain = {int(ci): float(v) for ci, v in zip(self._slot_ci, viol, strict=True)}
        out = []
        for ci, h_prev in moved:
            key = lay.connectors[ci]
            c = st.conn[key]
            if c.node is None or min(h_prev, c.height) >= 0.0:
                continue
            if strain.get(ci, 0.0) > self.params.lifter_stall_violation:
                l_new = self.reach(*key)
                c.height = h_prev
                pos = self.model.site_pos[lay.joint_site[ci]]
                pos[2] += key[1].z_sign * (l_new - self.reach(*key))  # z = −σ l: undo
                out.append(key)
        return out

    def _drive_bookkeeping(self, rho: F64, dt: float) -> float:
        """Wheel angles and slip of the attached connectors from their relative rotation over
        the step ``rho`` ``(n, 3)`` (rad, in V), the joints' compression, then the actuators'
        re-reference with anti-windup.  Returns the RMS contact slip speed (m/s)."""
        m, d, st, lay = self.model, self.data, self._state, self.layout
        spec = st.spec
        ci, acts = self._slot_ci, self._acts
        rolled = body_to_wheel(rho[:, 1:], spec)  # Eq. 26
        saturated = np.abs(d.actuator_force[acts[:, :2]]) >= self._limit[ci, :2] * (1.0 - 1e-6)
        conns = self._slot_conns
        heights = self._slot_heights()
        cmd = np.array([c.wheel_cmd for c in conns])
        turned = drive.wheel_turn(rolled, cmd, saturated, self._fric[ci], heights < 0.0, dt)
        lateral = spec.node_radius * rho[:, 0]
        # new (n, 2) arrays each step, one row per connector (a row is never written again)
        angle = np.array([c.wheel_angle for c in conns]) + turned
        slip = np.array([c.wheel_slip for c in conns]) + turned - rolled
        for c, a, s_, lat in zip(conns, angle, slip, lateral.tolist(), strict=True):
            c.wheel_angle, c.wheel_slip = a, s_
            c.lateral_slip += lat
        ds = spec.wheel_radius * (turned - rolled)
        slip2 = float(np.sum(ds * ds) + 2.0 * np.sum(lateral * lateral))
        self._compression[ci] = self._joint_compression()
        # re-reference: the lengths now (MuJoCo's: gear · rotvec(q_V⁻¹ q_site), the slot site
        # being V at the step's start, so −gear · rho), then zero them by turning the sites to V
        d.act[acts] = drive.windup_limit(
            d.act[acts] + rho @ self._gears.T,
            d.actuator_velocity[acts],
            self._limit[ci],
            self._k[None, :],
            self._c[None, :],
        )
        m.site_quat[lay.slot_site] = self._q_n_v()
        return math.sqrt(slip2 / (2.0 * len(ci))) / dt

    def _joint_compression(self) -> F64:
        """``(n,)`` N: each attached joint's force on its strut along the outward axis (node
        centre to strut centre), from the last MuJoCo step — positive presses the connector onto
        the shell, negative pulls it off.  MuJoCo lays the active equalities' rows first, in
        equality order, 6 per weld and 3 per connect."""
        d, st = self.data, self._state
        rows = np.cumsum(self._eq_rows * d.eq_active) - self._eq_rows * d.eq_active
        first = rows[self._slot_eq]
        if d.nefc < int(first.max()) + 3 if len(first) else True:
            return np.zeros(len(self._slot_eq))
        f = d.efc_force[first[:, None] + np.arange(3)]
        u = st.p[self._rows_s] - st.p[self._rows_n]
        out: F64 = np.einsum("ni,ni->n", f, u) / np.sqrt(np.einsum("ni,ni->n", u, u))
        return out

    def _attach_detach(self) -> list[str]:
        """Let go of connectors raised to ``detach_height`` or torn off (the structure pulls
        harder than the magnets hold); attach free ones lowered to ``attach_height`` onto the
        nearest node within ``attach_distance`` (as the kinematic world)."""
        st, lay = self._state, self.layout
        events: list[str] = []
        ci_all = self._slot_ci
        if len(ci_all):
            # the connectors that may let go: the exact test below only for them (a margin
            # covers np.exp against math.exp)
            h = self._slot_heights()
            normal = drive.normal_force(h, self._compression[ci_all], self.params)
            ci_all = ci_all[(h >= st.detach_height - 1e-12) | (normal < 1e-6)]
        for ci in ci_all:
            key = lay.connectors[ci]
            c = st.conn[key]
            nid = c.node
            normal = self.params.magnet.force(c.height) + self._compression[ci]
            if c.height >= st.detach_height - 1e-12:
                events.append(f"detach {key[0]} {key[1].name.lower()} {nid}")
            elif normal < 0.0:
                events.append(f"tear {key[0]} {key[1].name.lower()} {nid}")
            else:
                continue
            self.detach(*key)
            self._compression[ci] = 0.0
        for (sid, side), c in st.conn.items():
            if c.node is not None or c.height > st.attach_height + 1e-12:
                continue
            rs = st.strut_row[sid]
            centre = st.p[rs] - side.z_sign * st.spec.strut_reach_at(c.height) * st.r[rs, :, 2]
            gaps = np.linalg.norm(st.p[self._node_rows] - centre, axis=1)
            other = st.conn[(sid, side.other)].node
            if other is not None:
                gaps[self._node_ids == other] = np.inf
            j = int(np.argmin(gaps))
            nid = int(self._node_ids[j])
            if gaps[j] > st.attach_distance or self.crowding(sid, nid):
                continue
            self.attach(sid, side, nid)
            events.append(f"attach {sid} {side.name.lower()} {nid}")
        return events

    # ------------------------------------------------------------------ extras
    def joint_forces(self) -> dict[tuple[int, Side], float]:
        """Compression (N; negative: tension) of every attached connector's joint at the last
        step: what the magnets hold against, on top of their own pull."""
        return {self.layout.connectors[i]: float(self._compression[i]) for i in self._slot_ci}

    def stats(self) -> dict[str, Any]:
        """Counters of the run: MuJoCo steps, model rebuilds, the largest joint violation (m)."""
        return {
            "substeps": self.substeps,
            "rebuilds": self.rebuilds,
            "max_violation_m": self.max_violation,
        }


__all__ = ["Layout", "PhysicsWorld"]
