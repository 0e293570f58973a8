"""A tilting, moving base under a simulated rig: the node (and what it carries) is not level.

On the robot a node is rarely fixed and level: the truss it belongs to tilts, turns and sways
while its struts move.  :class:`MovingRig` carries the whole kinematic world on a rigid base
motion ``x_W' = R_b(t) (x_W − c) + c + t_b(t)`` about the node centre ``c`` and answers the
queries the filter loop needs *in the moved world*: orientations, IMU truth (body rates and
specific force, as the mean over the last step, like :class:`freesn_sim.world.World`), the
horizontal frame H (its yaw follows the vertical component of the node's rotation, Sec. IV-A —
the same rule the world applies) and the earth-field rotation the magnetometers see.  Quantities
relative to the node (``p_n``, arrays, wheel angles) are unchanged by a rigid base motion and are
passed through.

:class:`BaseMotion` is the motion: two tilt oscillations about horizontal axes, a yaw
oscillation and a horizontal sway (amplitudes and periods in its fields; the defaults are
assumed, a slow truss motion: 12° tilt, 40° yaw, 4 cm sway, periods 17-41 s).  With all
amplitudes zero the rig equals the world (the paper's fixed, level node).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent import quat
from freesn_agent.angles import wrap_angle
from freesn_agent.ids import Side

F64 = NDArray[np.float64]
GRAVITY = np.array([0.0, 0.0, -9.80665])  # m/s², W


@dataclass(frozen=True)
class BaseMotion:
    """Rigid base motion: ``R_b = Rz(yaw) Rx(tilt_x) Ry(tilt_y)``, ``t_b`` horizontal sway.

    Angles in rad, lengths in m, periods in s; each term is ``A sin(2π t / T + φ)``.
    """

    tilt_amp: float = math.radians(12.0)
    tilt_periods: tuple[float, float] = (23.0, 31.0)
    yaw_amp: float = math.radians(40.0)
    yaw_period: float = 41.0
    sway_amp: float = 0.04
    sway_periods: tuple[float, float] = (17.0, 29.0)
    phase: float = 0.7
    start_s: float = 0.0  # the base is still before this time (the at-rest calibration)
    ramp_s: float = 5.0  # amplitudes ramp up smoothly (raised cosine) over this long

    @property
    def still(self) -> bool:
        return self.tilt_amp == 0.0 and self.yaw_amp == 0.0 and self.sway_amp == 0.0

    def pose(self, t: float) -> tuple[F64, F64]:
        """``(q_b (4,), t_b (3,) m)`` at time ``t`` (s)."""
        tau = 2.0 * math.pi
        s = t - self.start_s
        if s <= 0.0 or self.still:
            return np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3)
        e = 0.5 * (1.0 - math.cos(math.pi * min(s / self.ramp_s, 1.0))) if self.ramp_s > 0 else 1.0
        t = s
        ax = e * self.tilt_amp * math.sin(tau * t / self.tilt_periods[0] + self.phase)
        ay = e * self.tilt_amp * math.sin(tau * t / self.tilt_periods[1])
        yw = e * self.yaw_amp * math.sin(tau * t / self.yaw_period + 2.0 * self.phase)
        qz = np.array([math.cos(0.5 * yw), 0.0, 0.0, math.sin(0.5 * yw)])
        qx = np.array([math.cos(0.5 * ax), math.sin(0.5 * ax), 0.0, 0.0])
        qy = np.array([math.cos(0.5 * ay), 0.0, math.sin(0.5 * ay), 0.0])
        q = qmul(qz, qmul(qx, qy))
        sx = e * self.sway_amp * math.sin(tau * t / self.sway_periods[0])
        sy = e * self.sway_amp * math.sin(tau * t / self.sway_periods[1] + self.phase)
        return q, np.array([sx, sy, 0.0])


def qmul(a: F64, b: F64) -> F64:
    """Hamilton product of two ``[w, x, y, z]`` (scalar code: ~10× numpy's for one pair)."""
    aw, ax, ay, az = (float(c) for c in a)
    bw, bx, by, bz = (float(c) for c in b)
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def qrot(q: F64, v: F64) -> F64:
    """``q ⊗ v ⊗ q*`` for unit ``q`` (4,) and ``v`` (3,)."""
    w, x, y, z = (float(c) for c in q)
    vx, vy, vz = (float(c) for c in v)
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return np.array(
        [
            vx + w * tx + y * tz - z * ty,
            vy + w * ty + z * tx - x * tz,
            vz + w * tz + x * ty - y * tx,
        ]
    )


def qconj(q: F64) -> F64:
    return np.array([q[0], -q[1], -q[2], -q[3]])


class _Body:
    """Moved pose history of one module: orientation, position, mean rate and acceleration."""

    __slots__ = ("acc", "omega", "p", "q", "v")

    def __init__(self, q: F64, p: F64) -> None:
        self.q, self.p = q, p
        self.v = np.zeros(3)
        self.acc = np.zeros(3)
        self.omega = np.zeros(3)

    def advance(self, q: F64, p: F64, dt: float) -> None:
        d = qmul(qconj(self.q), q)  # body-frame increment over the step
        if d[0] < 0.0:
            d = -d
        n = math.sqrt(float(d[1] * d[1] + d[2] * d[2] + d[3] * d[3]))
        k = 2.0 * math.atan2(n, float(d[0])) / n if n > 1e-15 else 2.0
        self.omega = d[1:] * (k / dt)
        v = (p - self.p) / dt
        self.acc = (v - self.v) / dt
        self.v, self.q, self.p = v, q, p


class MovingRig:
    """The world ``world`` on the base motion ``motion`` about node ``node_id``'s centre.

    Call :meth:`step` instead of ``world.step``.  Query methods mirror
    :class:`freesn_sim.world.WorldView` for the node and the struts the rig was built with.
    """

    def __init__(self, world: Any, node_id: int, struts: list[int], motion: BaseMotion) -> None:
        self.world = world
        self.node_id = node_id
        self.motion = motion
        self.centre = np.asarray(world.node_position(node_id), dtype=float)
        self._pose_t = math.nan
        self._pose: tuple[F64, F64] = (np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3))
        self._nodes = {node_id: self._make("n", node_id)}
        self._struts = {j: self._make("s", j) for j in struts}
        self._psi = {node_id: float(world.psi_h(node_id))}  # the base starts at the identity

    # ---- the moved truth ----
    def _moved(self, kind: str, ident: int) -> tuple[F64, F64]:
        w = self.world
        t = float(w.time)
        if self._pose_t != t:
            self._pose, self._pose_t = self.motion.pose(t), t
        qb, tb = self._pose
        if kind == "n":
            q, p = w.q_w_n(ident), w.node_position(ident)
        else:
            q, p = w.q_w_s(ident), w.strut_position(ident)
        d = np.asarray(p, dtype=float) - self.centre
        return qmul(qb, q), qrot(qb, d) + self.centre + tb

    def _make(self, kind: str, ident: int) -> _Body:
        q, p = self._moved(kind, ident)
        return _Body(q, p)

    def step(self, dt: float) -> Any:
        """Advance the world by ``dt`` (s), then the moved poses, rates and the H yaw."""
        rep = self.world.step(dt)
        for nid, b in self._nodes.items():
            q_old = b.q
            b.advance(*self._moved("n", nid), dt)
            if self.motion.still:
                self._psi[nid] = float(self.world.psi_h(nid))
            else:  # H follows the vertical component of the rotation increment (in W)
                self._psi[nid] = wrap_angle(self._psi[nid] + float(qrot(q_old, b.omega)[2]) * dt)
        for j, b in self._struts.items():
            b.advance(*self._moved("s", j), dt)
        return rep

    @property
    def time(self) -> float:
        return float(self.world.time)

    def q_w_n(self, node_id: int) -> F64:
        return self._nodes[node_id].q

    def r_w_n(self, node_id: int) -> F64:
        return quat.to_matrix(self._nodes[node_id].q)

    def q_w_s(self, strut_id: int) -> F64:
        return self._struts[strut_id].q

    def omega_n(self, node_id: int) -> F64:
        """``(3,)`` rad/s, body rate of the node in N (mean over the last step)."""
        return self._nodes[node_id].omega

    def omega_s(self, strut_id: int) -> F64:
        return self._struts[strut_id].omega

    def _sf(self, b: _Body) -> F64:
        return qrot(qconj(b.q), b.acc - GRAVITY)

    def specific_force_n(self, node_id: int) -> F64:
        """``(3,)`` m/s², specific force at the node centre in N."""
        return self._sf(self._nodes[node_id])

    def specific_force_s(self, strut_id: int) -> F64:
        return self._sf(self._struts[strut_id])

    def q_w_h(self, node_id: int) -> F64:
        return quat.yaw_quat(self._psi[node_id])

    def q_h_n(self, node_id: int) -> F64:
        return qmul(qconj(self.q_w_h(node_id)), self.q_w_n(node_id))

    def q_h_s(self, strut_id: int, node_id: int) -> F64:
        return qmul(qconj(self.q_w_h(node_id)), self.q_w_s(strut_id))

    # ---- relative to the node: unchanged by the base motion ----
    def p_n(self, strut_id: int, side: Side, node_id: int | None = None) -> F64:
        out: F64 = self.world.p_n(strut_id, side, node_id)
        return out

    def arrays(self, node_id: int) -> Any:
        return self.world.arrays(node_id)

    def wheel_angles(self, strut_id: int, side: Side) -> F64:
        out: F64 = self.world.wheel_angles(strut_id, side)
        return out

    def set_wheel_speeds(self, strut_id: int, side: Side, left: float, right: float) -> None:
        self.world.set_wheel_speeds(strut_id, side, left, right)
