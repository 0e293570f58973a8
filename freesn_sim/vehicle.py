"""Differential-drive vehicle rolling on a node sphere, for the simulated world (paper Sec. IV-A).

The world's own copy of Eq. 7 and Eq. 26, vectorised over vehicles.  The agent has its own scalar
copy in ``freesn_agent/control/kinematics.py`` (used by the estimator and the controller on the
module computer); the simulator keeps a separate one on purpose, so that a sign error in the agent
shows up as a disagreement with the simulated truth instead of cancelling out.

Geometry (Fig. 7).  Vehicle frame V: z along the outward normal of the node at the connection
point, x forward, y towards the left wheel.  The two wheels touch the sphere (radius ``r_n``) at
``c_l,r = a·z ± (l_w/2)·y`` with ``a = sqrt(r_n² − l_w²/4)``, each rolling along x.

* A rotation of V relative to the node N at rate ``ω_f`` about V's y axis (through the node centre)
  moves both contacts along +x at ``a·ω_f``; a rotation at ``ω_s`` about V's z axis moves the left
  contact backwards and the right one forwards at ``(l_w/2)·ω_s``.  Equating with the wheel rim
  speeds ``r_w·ω_l``, ``r_w·ω_r`` gives Eq. 7:

      ω_f = r_w (ω_l + ω_r) / sqrt(4 r_n² − l_w²),    ω_s = r_w (ω_r − ω_l) / l_w.

* A rotation about V's x axis drags both contacts sideways at ``r_n·|ω_x|`` (the wheels cannot roll
  that way): without slip the relative angular velocity is ``V_N ω = (0, ω_f, ω_s)``.

:func:`slip_weights` gives the metric the world uses to find the motion "closest to the commanded
wheel motions": the sum over both wheels of the squared contact slip speed,
``Σ_w |(ω − ω_cmd) × c_w|² = (ω − ω_cmd)ᵀ diag(2 r_n², 2 a², l_w²/2) (ω − ω_cmd)`` in V.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freesn_agent.spec import SPEC, ModuleSpec

F64 = NDArray[np.float64]


def contact_offset(spec: ModuleSpec = SPEC) -> float:
    """``a = sqrt(r_n² − l_w²/4)`` (m): distance of the wheel contacts' chord from the node centre
    along V's z axis (half of Eq. 7's ``sqrt(4 r_n² − l_w²)``)."""
    return 0.5 * math.sqrt(4.0 * spec.node_radius**2 - spec.wheel_interval**2)


def eq7_matrix(spec: ModuleSpec = SPEC) -> F64:
    """The 2×2 matrix of Eq. 7: ``[ω_f, ω_s]ᵀ = K [ω_l, ω_r]ᵀ`` (all rad/s)."""
    r_w, l_w = spec.wheel_radius, spec.wheel_interval
    s = 2.0 * contact_offset(spec)
    return np.array([[r_w / s, r_w / s], [-r_w / l_w, r_w / l_w]])


def eq26_matrix(spec: ModuleSpec = SPEC) -> F64:
    """The 2×2 matrix of Eq. 26, the exact inverse of :func:`eq7_matrix`."""
    r_w, l_w = spec.wheel_radius, spec.wheel_interval
    s = 2.0 * contact_offset(spec)
    return np.array([[s / (2 * r_w), -l_w / (2 * r_w)], [s / (2 * r_w), l_w / (2 * r_w)]])


def wheel_to_body(omega_lr: ArrayLike, spec: ModuleSpec = SPEC) -> F64:
    """Eq. 7: ``(..., 2)`` wheel speeds ``[ω_l, ω_r]`` (rad/s) → ``(..., 2)`` ``[ω_f, ω_s]``
    (rad/s), the vehicle's forward and steering rates w.r.t. the node, in V."""
    w = np.asarray(omega_lr, dtype=np.float64)
    out: F64 = w @ eq7_matrix(spec).T
    return out


def body_to_wheel(omega_fs: ArrayLike, spec: ModuleSpec = SPEC) -> F64:
    """Eq. 26: ``(..., 2)`` ``[ω_f, ω_s]`` (rad/s) → ``(..., 2)`` wheel speeds ``[ω_l, ω_r]``."""
    w = np.asarray(omega_fs, dtype=np.float64)
    out: F64 = w @ eq26_matrix(spec).T
    return out


def relative_rate(omega_lr: ArrayLike, spec: ModuleSpec = SPEC) -> F64:
    """No-slip angular velocity ``V_N ω`` ``(..., 3)`` (rad/s, in V) of a vehicle w.r.t. its
    node for wheel speeds ``(..., 2)``: ``[0, ω_f, ω_s]`` (Eq. 7; Eq. 13 in the vehicle frame)."""
    fs = wheel_to_body(omega_lr, spec)
    out: F64 = np.concatenate([np.zeros((*fs.shape[:-1], 1)), fs], axis=-1)
    return out


def slip_weights(spec: ModuleSpec = SPEC) -> F64:
    """``(3,)`` square roots of the slip metric ``diag(2 r_n², 2 a², l_w²/2)`` (m): multiplying a
    relative-rate error (rad/s, in V) by them gives contact slip speeds (m/s) whose squared sum
    equals the squared slip speed summed over both wheels (see the module docstring)."""
    a = contact_offset(spec)
    return np.array(
        [math.sqrt(2.0) * spec.node_radius, math.sqrt(2.0) * a, spec.wheel_interval / math.sqrt(2)]
    )
