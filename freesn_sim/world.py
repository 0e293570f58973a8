"""The simulated FreeSN world: module poses, connections, rolling vehicles, closure (issue 3, 1).

A :class:`World` holds node and strut modules with poses in the world frame W (gravity along −z)
and the connections between them.  Each strut has two connectors (:class:`~freesn_agent.ids.Side`);
a connector is either attached to a node or free (the paper's virtual node, Sec. IV-C).  The model
and its parametrisation are documented in ``freesn_sim/KINEMATICS.md``; in short:

* **State** = the orientation ``q_w_*`` of every module plus the positions of modules not tied to a
  fixed one.  An attached connector is a spherical joint at the node centre: the strut is radial
  to the node (Sec. IV-A), so ``p_S − p_N = σ·l·z_S`` with ``σ = +1`` for the lower connector,
  ``−1`` for the upper one and ``l = spec.strut_reach_at(magnet_height)``.  The connection point
  ``p_n`` and the heading are *derived* from the relative orientation ``R_N_V`` (never stored), so
  connectors always sit on their spheres.
* **Closure.**  Given the orientations, the positions solve the linear system ``E P = b`` of all
  attachments (``E`` the incidence matrix of free modules).  It is consistent iff the strut axes
  close every cycle (``Uᵀ b = 0``, ``U`` a basis of the cycle space, paths between fixed modules
  included).  After integrating a step, a Gauss-Newton projection corrects the strut orientations
  (minimum-norm) until ``Uᵀ b`` vanishes, then positions follow exactly; the residual
  ``max_a |b_a − (E P)_a|`` is reported (≤ ``closure_tol`` = 1e-9 m).
* **Rolling.**  Each attached vehicle asks for the relative angular velocity ``(0, ω_f, ω_s)`` of
  Eq. 7 (:mod:`freesn_sim.vehicle`).  Each step solves, among the angular velocities that keep the
  cycles closed to first order, the one closest to all requests in the contact-slip metric
  (least squares, minimum norm for what the requests leave free); the remainder is wheel slip.
  True wheel angles integrate the (clipped) commands, so encoders never see the slip.
* **Lifters** move each magnet height towards its command at ``spec.lifter_speed``; a negative
  height lengthens the strut; a lifter whose motion the closure cannot absorb stalls.  A free
  connector attaches to a node when brought within ``attach_distance`` of the surface with its
  magnet height ≤ ``attach_height``; an attached one detaches when raised to ≥ ``detach_height``.

Everything is sans-IO: :meth:`World.step` takes ``dt`` and advances ``World.time``.

Typical use (the filters, fusion and the fake swarm drive it like this)::

    from freesn_agent.ids import Side
    from freesn_sim.scenario import load_scenario

    w = load_scenario("triangle").build_world(seed=0)
    w.set_wheel_speeds(2, Side.LOWER, 0.5, 0.7)        # rad/s, Eq. 7 vehicle on node 1
    w.set_magnet_height(3, Side.LOWER, -0.004)         # m, lengthens strut 3 at 0.87 mm/s
    rep = w.step(0.01)                                  # StepReport: residual, slip, events
    w.q_w_n(3), w.node_position(3), w.q_h_s(2), w.yaw_diff(2)   # ground truth
    w.wheel_angles(2, Side.LOWER), w.slip(2, Side.LOWER)        # encoder truth vs slip
    w.omega_s(2), w.specific_force_s(2)                         # IMU truth (body frame)
    w.arrays(1)                                         # ArrayPose list for the field model
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freesn_agent import quat
from freesn_agent.frames import heading_of, vehicle_matrix
from freesn_agent.ids import Side
from freesn_agent.spec import SPEC, ModuleSpec

from .vehicle import body_to_wheel, relative_rate, slip_weights

if TYPE_CHECKING:  # A1's module; imported lazily at run time
    from .field import ArrayPose

F64 = NDArray[np.float64]

GRAVITY: F64 = np.array([0.0, 0.0, -9.81])
"""Gravitational acceleration ``g`` in W (m/s²)."""

#: ``q_S_Vu``: the upper vehicle frame V^u in S (rotation π about x: y and z flipped, Sec. IV-A)
Q_S_VU: F64 = np.array([0.0, 1.0, 0.0, 0.0])
_D_UPPER: F64 = np.diag([1.0, -1.0, -1.0])

NODE = "node"
STRUT = "strut"


@dataclass(frozen=True)
class VehicleSlip:
    """Ground-truth slip of one vehicle, accumulated since the world was built.

    ``wheel``: ``(2,)`` rad, left/right wheel angle turned minus the angle the vehicle actually
    rolled (Eq. 26 of its true relative motion) — what separates odometry from truth.
    ``lateral``: m, sideways distance the wheel contacts were dragged (rotation about V's x axis
    times ``r_n``).
    """

    wheel: F64
    lateral: float


@dataclass(frozen=True)
class StepReport:
    """What one :meth:`World.step` did."""

    time: float  # s, world time after the step
    closure_residual: float  # m, max over attachments of |p_S − p_N − σ l z_S|
    slip_speed_rms: float  # m/s, RMS contact slip speed over attached vehicles' wheels
    events: tuple[str, ...]  # "attach 3 upper 2", "detach 3 upper 2"
    stalled: tuple[tuple[int, Side], ...]  # lifters the closure could not follow this step


@dataclass
class _Connector:
    node: int | None
    height: float  # m, magnet height
    height_cmd: float  # m
    wheel_cmd: F64 = field(default_factory=lambda: np.zeros(2))  # rad/s, clipped
    wheel_angle: F64 = field(default_factory=lambda: np.zeros(2))  # rad, true motor angle
    wheel_slip: F64 = field(default_factory=lambda: np.zeros(2))  # rad, cumulative
    lateral_slip: float = 0.0  # m, cumulative


@dataclass
class _Topo:
    """Cached incidence structure of the attachments (rebuilt when connections or fixing change)."""

    att: list[tuple[int, Side, int]]  # (strut_id, side, node_id), sorted
    a_s: NDArray[np.int64]  # (n_att,) module row of the strut
    a_n: NDArray[np.int64]  # (n_att,) module row of the node
    sigma: F64  # (n_att,) +1 lower, −1 upper
    upper: NDArray[np.bool_]  # (n_att,)
    rot: NDArray[np.int64]  # module rows whose orientation is unknown: free nodes, then struts
    n_rot_nodes: int
    col_s: NDArray[np.int64]  # (n_att,) index into the strut part of `rot` (−1: strut fixed)
    col_n: NDArray[np.int64]  # (n_att,) index into the node part of `rot` (−1: node fixed)
    pos: NDArray[np.int64]  # module rows whose position is unknown
    e0: F64  # (n_att, n_pos) incidence: +1 strut, −1 node
    e0_pinv: F64  # (n_pos, n_att)
    u: F64  # (n_att, c) orthonormal basis of the cycle space (left null space of e0)
    fixed_s: F64  # (n_att,) 1.0 where the strut is fixed
    fixed_n: F64  # (n_att,) 1.0 where the node is fixed


def _skew(v: F64) -> F64:
    """``(n, 3, 3)`` cross-product matrices of ``(n, 3)`` vectors."""
    o = np.zeros(v.shape[0])
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    return np.stack([o, -z, y, z, o, -x, -y, x, o], axis=-1).reshape(-1, 3, 3)


def _exp_so3(rv: F64) -> F64:
    """``(n, 3, 3)`` rotation matrices of rotation vectors ``(n, 3)`` (Rodrigues' formula, with
    its Taylor series below 1e-6 rad); the world's inner loop, written out because
    ``quat.to_matrix(quat.from_rotvec(.))`` costs twice as much here."""
    th2 = np.einsum("ni,ni->n", rv, rv)
    th = np.sqrt(th2)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(ths)) / (ths * ths))
    k = _skew(rv)
    out: F64 = np.eye(3) + a[:, None, None] * k + b[:, None, None] * (k @ k)
    return out


def _log_so3(r: F64) -> F64:
    """Rotation vectors ``(n, 3)`` of rotation matrices ``(n, 3, 3)``.

    ``θ = atan2(|v|, (tr R − 1)/2)`` with ``v = vee(R − Rᵀ)/2 = sin θ · axis``: exact and
    well-conditioned below ~3 rad, which per-step increments always are; rows beyond fall back
    to ``quat.to_rotvec(quat.from_matrix(.))`` (5× slower, so not the default here)."""
    v = 0.5 * np.stack(
        [r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]], axis=-1
    )
    s = np.sqrt(np.einsum("ni,ni->n", v, v))
    c = 0.5 * (r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2] - 1.0)
    th = np.arctan2(s, c)
    small = s < 1e-8
    k = np.where(small, 1.0 + th * th / 6.0, th / np.where(small, 1.0, s))
    out: F64 = k[:, None] * v
    big = th > 3.0
    if np.any(big):
        out[big] = quat.to_rotvec(quat.from_matrix(r[big]))
    return out


_RIDGE = 1e-13  # relative Tikhonov term: picks the minimum-norm solution of singular systems


def _least_squares(a: F64, b: F64) -> F64:
    """Least-squares solution of ``a x ≈ b``, minimum-norm where ``a`` is rank deficient
    (ridge-regularised normal equations; 4-8× faster than ``np.linalg.lstsq`` at these sizes and
    accurate to ~1e-13 relative, the systems being well conditioned: entries are metres)."""
    g = a.T @ a
    eps = _RIDGE * max(float(np.trace(g)), 1e-300)
    out: F64 = np.asarray(np.linalg.solve(g + eps * np.eye(g.shape[0]), a.T @ b), np.float64)
    return out


def _min_norm(a: F64, b: F64) -> F64:
    """Minimum-norm (least-squares where inconsistent) solution of ``a x = b`` for wide ``a``."""
    g = a @ a.T
    eps = _RIDGE * max(float(np.trace(g)), 1e-300)
    out: F64 = a.T @ np.linalg.solve(g + eps * np.eye(g.shape[0]), b)
    return out


def _copy(a: Any) -> F64:
    out: F64 = np.array(a, dtype=np.float64)
    return out


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class World:
    """Kinematic world of FreeSN node and strut modules (see the module docstring).

    ``spec``: module specification (Table I).  ``attach_distance`` (m): how close a free
    connector must bring its node-centre point to a node centre to attach (lateral + axial
    misalignment).  ``attach_height`` / ``detach_height`` (m): magnet heights at or below which a
    free connector can attach, at or above which an attached one lets go.  ``closure_tol`` (m):
    the closure residual the projection must reach.  All assumed values are discussed in
    ``KINEMATICS.md``.
    """

    DEFAULT_ATTACH_DISTANCE = 0.003  # m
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
        self.spec = spec
        self.attach_distance = attach_distance
        self.attach_height = attach_height
        self.detach_height = detach_height
        self.closure_tol = closure_tol
        self.time = 0.0
        self._w_slip = slip_weights(spec)
        self._kind: list[str] = []
        self._ident: list[int] = []
        self._node_row: dict[int, int] = {}
        self._strut_row: dict[int, int] = {}
        self._r = np.zeros((0, 3, 3))  # R_W_module, the orientation state
        self._q_cache: F64 | None = None  # quaternions of _r, computed on demand
        self._p = np.zeros((0, 3))
        self._n_steps = 0
        self._fixed = np.zeros(0, dtype=bool)
        self._placed = np.zeros(0, dtype=bool)
        self._v = np.zeros((0, 3))  # m/s, last step's mean velocity
        self._acc = np.zeros((0, 3))  # m/s², last step's acceleration
        self._omega_b = np.zeros((0, 3))  # rad/s, body frame, last step
        self._psi_h: dict[int, float] = {}  # node id -> yaw of its H frame (rad)
        self._conn: dict[tuple[int, Side], _Connector] = {}
        self._variation: dict[int, Any] = {}
        self._topo: _Topo | None = None
        self._residual = 0.0

    # ------------------------------------------------------------------ building
    def _add_row(self, kind: str, ident: int, q: F64, p: F64, fixed: bool, placed: bool) -> int:
        row = len(self._kind)
        self._kind.append(kind)
        self._ident.append(ident)
        self._r = np.concatenate([self._r, quat.to_matrix(quat.normalize(q))[None]])
        self._q_cache = None
        self._p = np.vstack([self._p, p[None]])
        self._fixed = np.append(self._fixed, fixed)
        self._placed = np.append(self._placed, placed)
        self._v = np.vstack([self._v, np.zeros((1, 3))])
        self._acc = np.vstack([self._acc, np.zeros((1, 3))])
        self._omega_b = np.vstack([self._omega_b, np.zeros((1, 3))])
        self._topo = None
        return row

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
        if node_id in self._node_row:
            raise ValueError(f"node {node_id} already exists")
        q = quat.IDENTITY if q_w_n is None else np.asarray(q_w_n, dtype=np.float64)
        row = self._add_row(NODE, int(node_id), q, np.asarray(position, float), fixed, True)
        self._node_row[int(node_id)] = row
        self._psi_h[int(node_id)] = float(math.atan2(self._r[row, 1, 0], self._r[row, 0, 0]))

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
        :meth:`place_strut`.  ``variation`` is the strut's manufacturing variation (A1's
        :mod:`freesn_sim.variation` object), handed on in :meth:`arrays`.
        """
        if strut_id in self._strut_row:
            raise ValueError(f"strut {strut_id} already exists")
        placed = position is not None and q_w_s is not None
        if (position is None) != (q_w_s is None):
            raise ValueError(f"strut {strut_id}: give both position and q_w_s, or neither")
        p = np.zeros(3) if position is None else np.asarray(position, float)
        q = quat.IDENTITY if q_w_s is None else np.asarray(q_w_s, float)
        row = self._add_row(STRUT, int(strut_id), q, p, fixed, placed)
        self._strut_row[int(strut_id)] = row
        for side, h in zip((Side.LOWER, Side.UPPER), magnet_height, strict=True):
            h = self._check_height(h, f"strut {strut_id} {side.name.lower()} magnet_height")
            self._conn[(int(strut_id), side)] = _Connector(node=None, height=h, height_cmd=h)
        self._variation[int(strut_id)] = variation

    def _check_height(self, h: float, what: str) -> float:
        lo, hi = self.spec.magnet_height_min, self.spec.magnet_height_max
        if not lo - 1e-12 <= h <= hi + 1e-12:
            raise ValueError(f"{what} {h} m outside the Table I range [{lo}, {hi}] m")
        return float(min(max(h, lo), hi))

    def _row_n(self, node_id: int) -> int:
        try:
            return self._node_row[node_id]
        except KeyError:
            raise ValueError(f"unknown node id {node_id}") from None

    def _row_s(self, strut_id: int) -> int:
        try:
            return self._strut_row[strut_id]
        except KeyError:
            raise ValueError(f"unknown strut id {strut_id}") from None

    def _c(self, strut_id: int, side: Side) -> _Connector:
        self._row_s(strut_id)
        return self._conn[(strut_id, Side(side))]

    def is_placed(self, strut_id: int) -> bool:
        """Whether strut ``strut_id`` has a pose (given to :meth:`add_strut` or by
        :meth:`place_strut`)."""
        return bool(self._placed[self._row_s(strut_id)])

    def reach(self, strut_id: int, side: Side) -> float:
        """``l`` (m): node centre to strut centre for this connector at its magnet height."""
        return self.spec.strut_reach_at(self._c(strut_id, side).height)

    def place_strut(
        self, strut_id: int, side: Side, node_id: int, p_n: ArrayLike, heading: float
    ) -> None:
        """Pose strut ``strut_id`` so that its ``side`` connector sits on node ``node_id`` at the
        unit vector ``p_n`` ``(3,)`` (node frame) with vehicle ``heading`` (rad, in
        ``tangent_basis(p_n)``).  Does not attach (see :meth:`attach`)."""
        rs, rn = self._row_s(strut_id), self._row_n(node_id)
        side = Side(side)
        p = np.asarray(p_n, dtype=np.float64)
        if abs(float(np.linalg.norm(p)) - 1.0) > 1e-6:
            raise ValueError(f"p_n {p.tolist()} is not a unit vector")
        p = p / np.linalg.norm(p)
        r_w_v = self._r[rn] @ vehicle_matrix(p, np.asarray(heading, dtype=np.float64))
        self._r[rs] = r_w_v if side is Side.LOWER else r_w_v @ _D_UPPER
        self._q_cache = None
        self._p[rs] = self._p[rn] + self.reach(strut_id, side) * (self._r[rn] @ p)
        self._placed[rs] = True
        self._topo = None

    def gap(self, strut_id: int, side: Side, node_id: int) -> float:
        """Distance (m) between node ``node_id``'s centre and the point where this connector needs
        a node centre (``p_S − σ l z_S``); 0 for a connector seated exactly."""
        rs, rn = self._row_s(strut_id), self._row_n(node_id)
        side = Side(side)
        z = self._r[rs, :, 2]
        centre = self._p[rs] - side.z_sign * self.reach(strut_id, side) * z
        return float(np.linalg.norm(centre - self._p[rn]))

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
        side = Side(side)
        c = self._c(strut_id, side)
        rs = self._row_s(strut_id)
        self._row_n(node_id)
        if not self._placed[rs]:
            raise ValueError(f"strut {strut_id} has no pose yet (place_strut first)")
        if c.node is not None:
            raise ValueError(f"strut {strut_id} {side.name.lower()} is attached to node {c.node}")
        if self._conn[(strut_id, side.other)].node == node_id:
            raise ValueError(f"strut {strut_id}: both connectors on node {node_id}")
        tol = self.attach_distance if tolerance is None else tolerance
        g = self.gap(strut_id, side, node_id)
        if g > tol:
            raise ValueError(
                f"strut {strut_id} {side.name.lower()} is {g * 1e3:.3f} mm from node {node_id} "
                f"(tolerance {tol * 1e3:.3f} mm)"
            )
        p_new = self._direction_to(strut_id, node_id)
        for (sid, sd), other in self._conn.items():
            if other.node == node_id:
                ang = quat.central_angle(p_new, self.p_n(sid, sd))
                if ang < self.spec.min_connector_angle - 1e-9:
                    raise ValueError(
                        f"strut {strut_id} {side.name.lower()} would sit {math.degrees(ang):.1f}° "
                        f"from strut {sid} {sd.name.lower()} on node {node_id} (minimum "
                        f"{math.degrees(self.spec.min_connector_angle):.1f}°)"
                    )
        c.node = node_id
        self._topo = None
        if settle:
            saved = (self._r.copy(), self._p.copy(), self._residual)
            try:
                self.settle()
            except ValueError:
                c.node = None
                self._topo = None
                self._r, self._p, self._residual = saved
                self._q_cache = None
                raise

    def _direction_to(self, strut_id: int, node_id: int) -> F64:
        rs, rn = self._row_s(strut_id), self._row_n(node_id)
        d = self._r[rn].T @ (self._p[rs] - self._p[rn])
        out: F64 = d / np.linalg.norm(d)
        return out

    def detach(self, strut_id: int, side: Side) -> None:
        """Detach connector ``(strut_id, side)`` (no-op if it is free); the strut stays put."""
        c = self._c(strut_id, side)
        if c.node is not None:
            c.node = None
            self._topo = None

    def set_fixed(self, kind: str, ident: int, fixed: bool) -> None:
        """Hold (``fixed=True``) or release module ``(kind, ident)``; kind "node" or "strut"."""
        if kind not in (NODE, STRUT):
            raise ValueError(f"kind must be 'node' or 'strut', not {kind!r}")
        row = self._row_n(ident) if kind == NODE else self._row_s(ident)
        self._fixed[row] = fixed
        self._topo = None

    def settle(self, max_iter: int = 50) -> float:
        """Project the world onto its closure constraints; returns the residual (m).

        Raises ``ValueError`` when the residual stays above ``closure_tol`` (the connections are
        geometrically impossible, e.g. a strut too short between two fixed nodes)."""
        for sid, row in self._strut_row.items():
            if not self._placed[row]:
                raise ValueError(f"strut {sid} has no pose (no connection places it)")
        res = self._project(self._topology(), max_iter)
        self._residual = res
        if res > self.closure_tol:
            raise ValueError(f"connections cannot be closed: residual {res:.3e} m")
        return res

    # ------------------------------------------------------------------ commands
    def set_wheel_speeds(self, strut_id: int, side: Side, left: float, right: float) -> None:
        """Command the wheel speeds (rad/s) of the vehicle on ``side``; each is clipped to
        ``±spec.wheel_speed_max`` (Table I's 20 RPM, the motor's no-load speed)."""
        lim = self.spec.wheel_speed_max
        self._c(strut_id, side).wheel_cmd = np.clip(np.array([left, right], float), -lim, lim)

    def set_magnet_height(self, strut_id: int, side: Side, height: float) -> None:
        """Command a lifter's magnet height (m); clipped to Table I's range (the limit switches).
        The lifter moves towards it at ``spec.lifter_speed``."""
        lo, hi = self.spec.magnet_height_min, self.spec.magnet_height_max
        self._c(strut_id, side).height_cmd = float(min(max(height, lo), hi))

    # ------------------------------------------------------------------ topology
    def _topology(self) -> _Topo:
        if self._topo is not None:
            return self._topo
        att = sorted(
            (sid, side, c.node) for (sid, side), c in self._conn.items() if c.node is not None
        )
        n_att = len(att)
        a_s = np.array([self._strut_row[s] for s, _, _ in att], dtype=np.int64)
        a_n = np.array([self._node_row[n] for _, _, n in att], dtype=np.int64)
        sigma = np.array([sd.z_sign for _, sd, _ in att], dtype=np.float64)
        upper = np.array([sd is Side.UPPER for _, sd, _ in att], dtype=bool)
        active = sorted(set(a_s.tolist()) | set(a_n.tolist()))
        free = [r for r in active if not self._fixed[r]]
        rot_n = [r for r in free if self._kind[r] == NODE]
        rot_s = [r for r in free if self._kind[r] == STRUT]
        cs = {r: i for i, r in enumerate(rot_s)}
        cn = {r: i for i, r in enumerate(rot_n)}
        pos = np.array(free, dtype=np.int64)
        cp = {r: i for i, r in enumerate(free)}
        e0 = np.zeros((n_att, len(free)))
        for a in range(n_att):
            if a_s[a] in cp:
                e0[a, cp[a_s[a]]] += 1.0
            if a_n[a] in cp:
                e0[a, cp[a_n[a]]] -= 1.0
        if n_att and len(free):
            uu, sv, _ = np.linalg.svd(e0, full_matrices=True)
            rank = int(np.sum(sv > 1e-10 * max(sv[0], 1.0)))
            u = uu[:, rank:]
            e0_pinv = np.asarray(np.linalg.pinv(e0), dtype=np.float64)
        else:
            u = np.eye(n_att)
            e0_pinv = np.zeros((len(free), n_att))
        self._topo = _Topo(
            att=att,
            a_s=a_s,
            a_n=a_n,
            sigma=sigma,
            upper=upper,
            rot=np.array(rot_n + rot_s, dtype=np.int64),
            n_rot_nodes=len(rot_n),
            col_s=np.array([cs.get(int(r), -1) for r in a_s], dtype=np.int64),
            col_n=np.array([cn.get(int(r), -1) for r in a_n], dtype=np.int64),
            pos=pos,
            e0=e0,
            e0_pinv=e0_pinv,
            u=u,
            fixed_s=self._fixed[a_s].astype(float),
            fixed_n=self._fixed[a_n].astype(float),
        )
        return self._topo

    def _reaches(self, t: _Topo) -> F64:
        f = self.spec.strut_reach_at
        return np.array([f(self._conn[(s, sd)].height) for s, sd, _ in t.att])

    def _rhs(self, t: _Topo, z: F64, lengths: F64) -> F64:
        """``b`` ``(n_att, 3)``: ``σ l z_S`` minus fixed strut positions plus fixed node ones."""
        b: F64 = (
            (t.sigma * lengths)[:, None] * z
            - t.fixed_s[:, None] * self._p[t.a_s]
            + t.fixed_n[:, None] * self._p[t.a_n]
        )
        return b

    def _closure_jac(self, t: _Topo, z: F64, lengths: F64) -> F64:
        """``∂(Uᵀ b)/∂δθ_struts`` ``(3c, 3 n_rot_struts)`` for world-frame rotation increments."""
        n_rs = len(t.rot) - t.n_rot_nodes
        c = t.u.shape[1]
        k = -(t.sigma * lengths)[:, None, None] * _skew(z)  # ∂(σ l z)/∂δθ = −σ l [z]×
        sel = np.zeros((len(t.att), n_rs))
        ok = t.col_s >= 0
        sel[np.flatnonzero(ok), t.col_s[ok]] = 1.0
        jac: F64 = np.einsum("ai,akl,aj->ikjl", t.u, k, sel).reshape(3 * c, 3 * n_rs)
        return jac

    def _project(self, t: _Topo, max_iter: int = 12) -> float:
        """Gauss-Newton on the free struts' orientations until the cycles close, then positions.
        Returns the closure residual (m)."""
        n_att = len(t.att)
        if n_att == 0:
            return 0.0
        lengths = self._reaches(t)
        rot_s = t.rot[t.n_rot_nodes :]
        z = self._r[t.a_s, :, 2]
        b = self._rhs(t, z, lengths)
        if t.u.shape[1] and len(rot_s):
            for _ in range(max_iter):
                r = t.u.T @ b
                if float(np.linalg.norm(r)) <= 1e-13:
                    break
                jac = self._closure_jac(t, z, lengths)
                dth = _min_norm(jac, -r.ravel())
                dth = dth.reshape(-1, 3)
                self._r[rot_s] = _exp_so3(dth) @ self._r[rot_s]
                self._q_cache = None
                z = self._r[t.a_s, :, 2]
                b = self._rhs(t, z, lengths)
        if len(t.pos):
            p = self._p[t.pos]
            p = p + t.e0_pinv @ (b - t.e0 @ p)
            self._p[t.pos] = p
            res = b - t.e0 @ p
        else:
            res = b
        return float(np.max(np.linalg.norm(res, axis=1)))

    def _r_n_v(self, t: _Topo) -> F64:
        """``R_N_V`` ``(n_att, 3, 3)`` of every attached vehicle."""
        r_w_v = self._r[t.a_s].copy()
        r_w_v[t.upper] = r_w_v[t.upper] @ _D_UPPER
        out: F64 = np.swapaxes(self._r[t.a_n], 1, 2) @ r_w_v
        return out

    def _solve_rates(self, t: _Topo) -> F64:
        """World-frame angular velocities ``(len(t.rot), 3)`` rad/s closest (slip metric) to the
        commanded vehicle rates, subject to first-order closure (see the module docstring)."""
        n_att = len(t.att)
        n_rn = t.n_rot_nodes
        n_rs = len(t.rot) - n_rn
        lengths = self._reaches(t)
        r_s = self._r[t.a_s]  # (n_att, 3, 3) R_W_S
        # rows: W^(1/2) D R_S^T (ω_S − ω_N) = W^(1/2) (0, ω_f, ω_s)   (Eq. 7, Eq. 13)
        rt = np.swapaxes(r_s, 1, 2).copy()
        rt[t.upper] = _D_UPPER @ rt[t.upper]
        m = self._w_slip[None, :, None] * rt
        cmd = np.array([self._conn[(s, sd)].wheel_cmd for s, sd, _ in t.att])
        target = (self._w_slip[None, :] * relative_rate(cmd, self.spec)).ravel()
        jac = np.zeros((3 * n_att, 3 * (n_rn + n_rs)))
        for a in range(n_att):
            if t.col_s[a] >= 0:
                j = 3 * (n_rn + t.col_s[a])
                jac[3 * a : 3 * a + 3, j : j + 3] = m[a]
            if t.col_n[a] >= 0:
                j = 3 * t.col_n[a]
                jac[3 * a : 3 * a + 3, j : j + 3] = -m[a]
        if t.u.shape[1] and n_rs:
            cj = self._closure_jac(t, r_s[:, :, 2], lengths)
            _, sv, vt = np.linalg.svd(cj, full_matrices=True)
            rank = int(np.sum(sv > 1e-10 * max(sv[0], 1e-300))) if sv.size else 0
            ns = vt[rank:].T  # (3 n_rs, k) null space of the closure constraint
            jr = np.hstack([jac[:, : 3 * n_rn], jac[:, 3 * n_rn :] @ ns])
            y = _least_squares(jr, target)
            omega = np.concatenate([y[: 3 * n_rn], ns @ y[3 * n_rn :]])
        else:
            omega = _least_squares(jac, target)
        out: F64 = omega.reshape(-1, 3)
        return out

    # ------------------------------------------------------------------ stepping
    def step(self, dt: float) -> StepReport:
        """Advance the world by ``dt`` seconds: lifters, rolling with closure, slip accounting,
        attach/detach.  Returns a :class:`StepReport`."""
        if dt <= 0.0:
            raise ValueError("dt must be positive")
        t = self._topology()
        # lifters (Table I rated speed)
        dh = self.spec.lifter_speed * dt
        moved: list[tuple[tuple[int, Side], float]] = []
        for key, c in self._conn.items():
            new = c.height + min(max(c.height_cmd - c.height, -dh), dh)
            if new != c.height:
                moved.append((key, c.height))
                c.height = new
        r_old = self._r.copy()
        p_old = self._p.copy()
        stalled: list[tuple[int, Side]] = []
        slip_rms = 0.0
        n_att = len(t.att)
        rot = t.rot
        if n_att:
            r_nv_old = self._r_n_v(t)
            if len(rot):
                omega = self._solve_rates(t)
                self._r[rot] = _exp_so3(omega * dt) @ self._r[rot]
            integrated = (self._r.copy(), self._p.copy())
            res = self._project(t)
            if res > self.closure_tol and moved:
                # lifters whose length change the closure cannot absorb stall this step
                self._r, self._p = integrated
                attached = {(s, sd) for s, sd, _ in t.att}
                for key, h_prev in moved:
                    c = self._conn[key]
                    if key in attached and min(h_prev, c.height) < 0.0:
                        c.height = h_prev
                        stalled.append(key)
                res = self._project(t, 30)
            self._residual = res
            self._n_steps += 1
            if self._n_steps % 256 == 0 and len(rot):  # re-orthonormalise the integrated rows
                self._r[rot] = quat.to_matrix(quat.from_matrix(self._r[rot]))
            # relative (vehicle) and body rotation increments in one conversion
            d_rel = np.swapaxes(r_nv_old, 1, 2) @ self._r_n_v(t)
            d_body = np.swapaxes(r_old[rot], 1, 2) @ self._r[rot]
            rv = _log_so3(np.concatenate([d_rel, d_body]))
            rho = rv[:n_att]  # (n_att, 3) rad, in V at the start of the step
            # ground-truth slip: commanded wheel angles minus what the vehicles really rolled
            cmd = np.array([self._conn[(s, sd)].wheel_cmd for s, sd, _ in t.att])
            rolled = body_to_wheel(rho[:, 1:], self.spec)
            err = (rho - relative_rate(cmd, self.spec) * dt) * self._w_slip
            slip_rms = math.sqrt(float(np.mean(np.sum(err * err, axis=1))) / 2.0) / dt
            for a, (s, sd, _) in enumerate(t.att):
                c = self._conn[(s, sd)]
                c.wheel_slip = c.wheel_slip + cmd[a] * dt - rolled[a]
                c.lateral_slip += self.spec.node_radius * float(rho[a, 0])
            omega_b = np.zeros_like(self._omega_b)
            omega_b[rot] = rv[n_att:] / dt
        else:
            self._residual = 0.0
            omega_b = np.zeros_like(self._omega_b)
        self._q_cache = None
        for c in self._conn.values():
            c.wheel_angle = c.wheel_angle + c.wheel_cmd * dt
        # true kinematic derivatives (mean over the step) for IMU models
        self._omega_b = omega_b
        v = (self._p - p_old) / dt
        self._acc = (v - self._v) / dt
        self._v = v
        # H frames follow the vertical component of each node's rotation increment (in W)
        dw_z = np.einsum("mj,mj->m", r_old[:, 2, :], omega_b) * dt
        for nid, row in self._node_row.items():
            if dw_z[row] != 0.0:
                self._psi_h[nid] = _wrap(self._psi_h[nid] + float(dw_z[row]))
        self.time += dt
        events = self._attach_detach()
        return StepReport(
            time=self.time,
            closure_residual=self._residual,
            slip_speed_rms=slip_rms,
            events=tuple(events),
            stalled=tuple(stalled),
        )

    def _attach_detach(self) -> list[str]:
        events: list[str] = []
        for (sid, side), c in self._conn.items():
            if c.node is not None and c.height >= self.detach_height - 1e-12:
                events.append(f"detach {sid} {side.name.lower()} {c.node}")
                self.detach(sid, side)
        for (sid, side), c in self._conn.items():
            if c.node is not None or c.height > self.attach_height + 1e-12:
                continue
            if not self._placed[self._strut_row[sid]]:
                continue
            best: tuple[float, int] | None = None
            other = self._conn[(sid, side.other)].node
            for nid in self._node_row:
                if nid == other:
                    continue
                g = self.gap(sid, side, nid)
                if g <= self.attach_distance and (best is None or g < best[0]):
                    best = (g, nid)
            if best is None:
                continue
            try:
                self.attach(sid, side, best[1])
            except ValueError:
                continue  # blocked by a neighbouring connector or not closable: stays free
            events.append(f"attach {sid} {side.name.lower()} {best[1]}")
        return events

    # ------------------------------------------------------------------ ground truth
    @property
    def node_ids(self) -> list[int]:
        """Sorted node ids."""
        return sorted(self._node_row)

    @property
    def strut_ids(self) -> list[int]:
        """Sorted strut ids."""
        return sorted(self._strut_row)

    def snapshot(self) -> dict[str, Any]:
        """The whole ground truth as plain Python (JSON/msgpack-able): time, closure residual,
        per node ``id, position, q_w_n, psi_h, fixed``, per strut ``id, position, q_w_s, fixed``
        and per connector ``side, node (None = free), p_n, heading, magnet_height, wheel_angles,
        wheel_slip, lateral_slip`` (SI units, rad)."""
        q = self._quats()
        nodes = [
            {
                "id": nid,
                "position": self._p[row].tolist(),
                "q_w_n": q[row].tolist(),
                "psi_h": self._psi_h[nid],
                "fixed": bool(self._fixed[row]),
            }
            for nid, row in sorted(self._node_row.items())
        ]
        struts = []
        for sid, row in sorted(self._strut_row.items()):
            conns = []
            for side in Side:
                c = self._conn[(sid, side)]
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
                    "position": self._p[row].tolist(),
                    "q_w_s": q[row].tolist(),
                    "fixed": bool(self._fixed[row]),
                    "connectors": conns,
                }
            )
        return {
            "time": self.time,
            "closure_residual": self._residual,
            "nodes": nodes,
            "struts": struts,
        }

    def closure_residual(self) -> float:
        """Closure residual (m) after the last step / settle: max |p_S − p_N − σ l z_S|."""
        return self._residual

    def is_fixed(self, kind: str, ident: int) -> bool:
        row = self._row_n(ident) if kind == NODE else self._row_s(ident)
        return bool(self._fixed[row])

    def _quats(self) -> F64:
        if self._q_cache is None:
            self._q_cache = quat.from_matrix(self._r) if len(self._r) else np.zeros((0, 4))
        return self._q_cache

    def q_w_n(self, node_id: int) -> F64:
        """``(4,)`` orientation of node ``node_id`` (N → W), ``w ≥ 0``."""
        return _copy(self._quats()[self._row_n(node_id)])

    def q_w_s(self, strut_id: int) -> F64:
        """``(4,)`` orientation of strut ``strut_id`` (S → W), ``w ≥ 0``."""
        return _copy(self._quats()[self._row_s(strut_id)])

    def r_w_n(self, node_id: int) -> F64:
        """``(3, 3)`` rotation matrix ``R_W_N`` of node ``node_id``."""
        return _copy(self._r[self._row_n(node_id)])

    def r_w_s(self, strut_id: int) -> F64:
        """``(3, 3)`` rotation matrix ``R_W_S`` of strut ``strut_id``."""
        return _copy(self._r[self._row_s(strut_id)])

    def node_position(self, node_id: int) -> F64:
        """``(3,)`` m, node centre in W."""
        return _copy(self._p[self._row_n(node_id)])

    def strut_position(self, strut_id: int) -> F64:
        """``(3,)`` m, strut centre (origin of S) in W."""
        return _copy(self._p[self._row_s(strut_id)])

    def connection(self, strut_id: int, side: Side) -> int | None:
        """Node id the connector is attached to, or ``None`` (free: the virtual node whose id, in
        the paper's graph, is the strut id)."""
        return self._c(strut_id, side).node

    def edges(self) -> list[tuple[int, int | None, int | None]]:
        """``(strut_id, lower node or None, upper node or None)`` for every strut (the directed
        edges of the topology graph, Sec. IV-C)."""
        return [
            (s, self._conn[(s, Side.LOWER)].node, self._conn[(s, Side.UPPER)].node)
            for s in self.strut_ids
        ]

    def connectors_on(self, node_id: int) -> list[tuple[int, Side]]:
        """``(strut_id, side)`` of the connectors attached to node ``node_id``, sorted."""
        self._row_n(node_id)
        return sorted(k for k, c in self._conn.items() if c.node == node_id)

    def q_n_v(self, strut_id: int, side: Side, node_id: int | None = None) -> F64:
        """``(4,)`` vehicle frame of connector ``(strut_id, side)`` in the frame of ``node_id``
        (default: the node it is attached to)."""
        return quat.from_matrix(self.r_n_v(strut_id, side, node_id))

    def r_n_v(self, strut_id: int, side: Side, node_id: int | None = None) -> F64:
        """``(3, 3)`` ``R_N_V`` of connector ``(strut_id, side)`` (as :meth:`q_n_v`)."""
        side = Side(side)
        nid = self._c(strut_id, side).node if node_id is None else node_id
        if nid is None:
            raise ValueError(f"strut {strut_id} {side.name.lower()} is free: give node_id")
        r_w_v = self._r[self._row_s(strut_id)]
        if side is Side.UPPER:
            r_w_v = r_w_v @ _D_UPPER
        out: F64 = self._r[self._row_n(nid)].T @ r_w_v
        return out

    def p_n(self, strut_id: int, side: Side, node_id: int | None = None) -> F64:
        """``(3,)`` unit vector to the connector's magnet array centre in the node frame
        (``N p̂``, Sec. IV-A): the vehicle's z axis."""
        return self.r_n_v(strut_id, side, node_id)[:, 2].copy()

    def heading(self, strut_id: int, side: Side, node_id: int | None = None) -> float:
        """Vehicle heading (rad) at ``p_n`` (``freesn_agent.frames.heading_of``)."""
        r = self.r_n_v(strut_id, side, node_id)
        return float(heading_of(r[:, 2], r[:, 0]))

    def magnet_height(self, strut_id: int, side: Side) -> float:
        """Magnet height (m) of the connector's lifter."""
        return self._c(strut_id, side).height

    def magnet_height_command(self, strut_id: int, side: Side) -> float:
        """The lifter's current target (m)."""
        return self._c(strut_id, side).height_cmd

    def wheel_speeds(self, strut_id: int, side: Side) -> F64:
        """``(2,)`` rad/s, the commanded (clipped) left/right wheel speeds."""
        return self._c(strut_id, side).wheel_cmd.copy()

    def wheel_angles(self, strut_id: int, side: Side) -> F64:
        """``(2,)`` rad, true left/right wheel (motor) angles since the start — what an encoder
        counts; slip does not appear in them."""
        return self._c(strut_id, side).wheel_angle.copy()

    def slip(self, strut_id: int, side: Side) -> VehicleSlip:
        """Accumulated ground-truth slip of the vehicle (see :class:`VehicleSlip`)."""
        c = self._c(strut_id, side)
        return VehicleSlip(wheel=c.wheel_slip.copy(), lateral=c.lateral_slip)

    def variation(self, strut_id: int) -> Any:
        """The strut's manufacturing-variation object (or ``None``)."""
        self._row_s(strut_id)
        return self._variation[strut_id]

    def nearby_connectors(
        self, node_id: int, within: float, max_tilt: float = math.radians(15.0)
    ) -> list[tuple[int, Side, float]]:
        """Free connectors close to node ``node_id``: ``(strut_id, side, gap)`` for each whose
        wheel plane is at most ``within`` m from the node surface (``gap``, m, clamped at 0 — the
        world has no collisions) and whose axis is within ``max_tilt`` rad of the node's radial
        direction, sorted.  These are the arrays a node "sees" while a connector approaches."""
        rn = self._row_n(node_id)
        out = []
        for (sid, side), c in sorted(self._conn.items()):
            rs = self._strut_row[sid]
            if c.node is not None or not self._placed[rs]:
                continue
            axis = -side.z_sign * self._r[rs, :, 2]  # outward: from the connector into the node
            wheel_pt = self._p[rs] + (self.spec.strut_reach - self.spec.node_radius) * axis
            d = wheel_pt - self._p[rn]
            dist = float(np.linalg.norm(d))
            if dist == 0.0 or dist - self.spec.node_radius > within:
                continue
            if float(quat.central_angle(-axis, d / dist)) > max_tilt:
                continue
            out.append((sid, side, max(0.0, dist - self.spec.node_radius)))
        return out

    def arrays(self, node_id: int, *, free_within: float = 0.0) -> list[ArrayPose]:
        """The magnet arrays on node ``node_id`` as ``freesn_sim.field.ArrayPose`` (p_n, heading,
        magnet_height, variation — nominal when the strut has none —, side): the attached ones in
        :meth:`connectors_on` order, then, with ``free_within`` > 0, the free connectors of
        :meth:`nearby_connectors` (their magnet height plus the wheel plane's gap to the surface,
        the axis taken as radial)."""
        from .field import ArrayPose  # A1's module (imported here: it pulls in magpylib)
        from .variation import StrutVariation

        def var(sid: int) -> Any:
            v = self._variation[sid]
            return StrutVariation.nominal(self.spec) if v is None else v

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
            rn = self._row_n(node_id)
            for sid, side, gap in self.nearby_connectors(node_id, free_within):
                rs = self._strut_row[sid]
                d = self._r[rn].T @ (self._p[rs] - self._p[rn])
                p = d / np.linalg.norm(d)
                x = self._r[rn].T @ self._r[rs, :, 0]  # V's x is S's x on both sides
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

    def omega_n(self, node_id: int) -> F64:
        """``(3,)`` rad/s, true angular velocity of node ``node_id`` in its body frame N (mean
        over the last step)."""
        return _copy(self._omega_b[self._row_n(node_id)])

    def omega_s(self, strut_id: int) -> F64:
        """``(3,)`` rad/s, true angular velocity of strut ``strut_id`` in S (last step)."""
        return _copy(self._omega_b[self._row_s(strut_id)])

    def _specific_force(self, row: int) -> F64:
        out: F64 = self._r[row].T @ (self._acc[row] - GRAVITY)
        return out

    def specific_force_n(self, node_id: int) -> F64:
        """``(3,)`` m/s², specific force ``Rᵀ(a − g)`` at the node centre in N (an ideal
        accelerometer; at rest ``Rᵀ (0, 0, 9.81)``)."""
        return self._specific_force(self._row_n(node_id))

    def specific_force_s(self, strut_id: int) -> F64:
        """``(3,)`` m/s², specific force at the strut centre in S."""
        return self._specific_force(self._row_s(strut_id))

    def psi_h(self, node_id: int) -> float:
        """Yaw (rad) of node ``node_id``'s horizontal frame H in W: starts at the node's ZYX yaw
        and follows the vertical component of the node's rotation (Sec. IV-A, as the node filter
        does by zeroing the H-frame yaw rate)."""
        self._row_n(node_id)
        return self._psi_h[node_id]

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
        """``ψ_S`` (rad, in (−π, π]): yaw of the upper node's H frame in the lower node's
        (``H_f H_c q = yaw_quat(ψ)``, Sec. IV-B-3).  Needs both connectors attached."""
        lo, up = self.connection(strut_id, Side.LOWER), self.connection(strut_id, Side.UPPER)
        if lo is None or up is None:
            raise ValueError(f"strut {strut_id} is not attached on both sides")
        return _wrap(self.psi_h(up) - self.psi_h(lo))
