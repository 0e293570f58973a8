"""Differential-drive vehicle kinematics on the node sphere (paper Sec. IV-A, V-A).

* :func:`wheel_to_body` — Eq. 7: left/right wheel speeds (rad/s) → forward and steering angular
  speeds (rad/s) of the vehicle ``V`` with respect to the node ``N``, expressed in ``V``.  The
  forward speed is a rotation about the vehicle y axis (it moves the contact point along +x), the
  steering speed a rotation about the vehicle z axis (the outward normal).
* :func:`body_to_wheel` — Eq. 26, the exact inverse of Eq. 7.
* :func:`odometry_omega` — Eq. 13: the relative angular velocity ``S_N ω_S^odom`` of the strut with
  respect to the node, expressed in the strut frame ``S``, by the side that touches the node.

Scalar functions on floats (they run once per sample on the module computer, 32-bit ARM, so no
numpy overhead); all speeds in rad/s.
"""

from __future__ import annotations

import math

from ..ids import Side
from ..spec import SPEC, ModuleSpec


def _geometry(spec: ModuleSpec) -> tuple[float, float, float]:
    """``(r_w, l_w, sqrt(4 r_n² − l_w²))`` of Eq. 7 (m)."""
    r_w, l_w, r_n = spec.wheel_radius, spec.wheel_interval, spec.node_radius
    return r_w, l_w, math.sqrt(4.0 * r_n * r_n - l_w * l_w)


def wheel_to_body(
    omega_left: float, omega_right: float, spec: ModuleSpec = SPEC
) -> tuple[float, float]:
    """Eq. 7: ``(ω_f, ω_s)`` (rad/s) of the vehicle w.r.t. the node from wheel speeds (rad/s).

    ``ω_f = r_w (ω_l + ω_r) / sqrt(4 r_n² − l_w²)``, ``ω_s = r_w (ω_r − ω_l) / l_w``.
    """
    r_w, l_w, s = _geometry(spec)
    return r_w * (omega_left + omega_right) / s, r_w * (omega_right - omega_left) / l_w


def body_to_wheel(
    omega_forward: float, omega_steer: float, spec: ModuleSpec = SPEC
) -> tuple[float, float]:
    """Eq. 26: wheel speeds ``(ω_l, ω_r)`` (rad/s) that realise ``(ω_f, ω_s)`` (rad/s)."""
    r_w, l_w, s = _geometry(spec)
    a = s / (2.0 * r_w) * omega_forward
    b = l_w / (2.0 * r_w) * omega_steer
    return a - b, a + b


def odometry_omega(
    omega_left: float, omega_right: float, side: Side, spec: ModuleSpec = SPEC
) -> tuple[float, float, float]:
    """Eq. 13: ``S_N ω_S^odom`` (rad/s, strut frame) from the wheels of the vehicle on ``side``.

    The lower vehicle ``V^n`` is parallel to ``S`` → ``[0, ω_f, ω_s]``; the upper vehicle ``V^u``
    has its y and z axes flipped → ``[0, −ω_f, −ω_s]``.
    """
    f, s = wheel_to_body(omega_left, omega_right, spec)
    if side is Side.LOWER:
        return 0.0, f, s
    return 0.0, -f, -s
