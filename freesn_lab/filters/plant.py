"""Exact kinematic truth for filter/controller development and tests (no magnetics).

``KinematicPlant`` is a *fixed* node with strut vehicles rolling on it: each vehicle's relative
angular velocity is Eq. 7/13 of its true wheel speeds with the *true* geometry (per-wheel radius
and wheel-interval scale factors: the systematic odometry errors of ref. [57]), times an optional
slip factor, plus an optional injected yaw rate the encoders do not see, integrated exactly per step
(``q_n_s ← q_n_s ⊗ exp(ω Δt)``, constant ω over the step).  The wheel motors are first-order
(time constant ``motor_tau``) and saturate at the Table I rated speed.

``LocalizationNoise`` is the documented ``truth+noise`` localisation model the evaluation uses
when the shipped localizer is not available:

* Localisation (``truth+noise``): the true unit vector rotated by a tangent error that is the sum of
  a *smooth position-dependent bias field* (RMS ``bias_rms``, default 1.7°: the localizer's error is
  mostly systematic, a function of where the array sits over the sensor grid) and *white noise*
  (per tangent axis ``white_sigma``, default 1.2°).  Together ≈ 2.4° RMS central angle, the paper's
  Table II value for the raw magnetic measurement.

Gravity is along −z of the world frame E; the accelerometer measures specific force
``R_s_e (a − g)``.  Arrays and frames follow ``freesn_agent.quat`` (``q_a_b`` maps b into a).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from freesn_agent import quat
from freesn_agent.filters.common import VecLike
from freesn_agent.frames import vehicle_matrix
from freesn_agent.spec import SPEC, ModuleSpec

F64 = NDArray[np.float64]
G = 9.80665


@dataclass
class VehicleTruth:
    """One strut's lower vehicle on the fixed node: orientation, wheel state, slip settings."""

    q_n_s: F64
    wheel_speed: F64 = field(default_factory=lambda: np.zeros(2))  # rad/s (left, right)
    wheel_angle: F64 = field(default_factory=lambda: np.zeros(2))  # rad
    slip: float = 1.0  # body motion = slip × Eq. 7 motion (1 = no slip)
    extra_yaw_rate: float = 0.0  # rad/s about S's z the encoders do not see (slip)
    omega_rel_s: F64 = field(default_factory=lambda: np.zeros(3))  # rad/s, S w.r.t. N, in S


class KinematicPlant:
    """A fixed node (orientation ``q_e_n``) carrying strut vehicles on their lower side.

    ``placements``: ``(p_n, heading)`` per strut, ``p_n`` a unit vector (N) and the vehicle heading
    (rad, :func:`freesn_agent.frames.vehicle_matrix` convention).
    """

    def __init__(
        self,
        q_e_n: VecLike,
        placements: Sequence[tuple[VecLike, float]],
        spec: ModuleSpec = SPEC,
        motor_tau: float = 0.05,
        wheel_radius_scale: tuple[float, float] = (1.0, 1.0),
        interval_scale: float = 1.0,
    ) -> None:
        self.q_e_n = quat.normalize(np.asarray(q_e_n, dtype=float))
        self.spec = spec
        self.motor_tau = float(motor_tau)
        self.vehicles: list[VehicleTruth] = []
        for p, heading in placements:
            r = vehicle_matrix(np.asarray(p, dtype=float), np.asarray(heading, dtype=float))
            self.vehicles.append(VehicleTruth(q_n_s=quat.from_matrix(r)))
        # the true geometry may differ from the nominal spec the filters use (systematic
        # odometry error, ref. [57]): per-wheel radius scale and wheel-interval scale
        lw = spec.wheel_interval * interval_scale
        s = math.sqrt(4.0 * spec.node_radius**2 - lw**2)
        self._rl = spec.wheel_radius * wheel_radius_scale[0]
        self._rr = spec.wheel_radius * wheel_radius_scale[1]
        self._s = s
        self._lw = lw

    def step(self, duties: Sequence[tuple[float, float]], dt: float) -> None:
        """Advance by ``dt`` (s) with motor duties ``(left, right)`` in ``[−1, 1]`` per vehicle."""
        a = 1.0 - math.exp(-dt / self.motor_tau)
        wmax = self.spec.wheel_speed_max
        for v, (dl, dr) in zip(self.vehicles, duties, strict=True):
            target = np.clip(np.array([dl, dr], dtype=float), -1.0, 1.0) * wmax
            old = v.wheel_speed.copy()
            v.wheel_speed = old + a * (target - old)
            mean = 0.5 * (old + v.wheel_speed)
            v.wheel_angle = v.wheel_angle + mean * dt
            vl, vr = self._rl * mean[0], self._rr * mean[1]  # contact speeds
            f = (vl + vr) / self._s  # Eq. 7 with the true geometry
            s = (vr - vl) / self._lw
            v.omega_rel_s = np.array([0.0, v.slip * f, v.slip * s + v.extra_yaw_rate])  # Eq. 13
            v.q_n_s = quat.normalize(quat.mul(v.q_n_s, quat.from_rotvec(v.omega_rel_s * dt)))

    # ---- truth queries ----
    def q_e_s(self, j: int) -> F64:
        return quat.mul(self.q_e_n, self.vehicles[j].q_n_s)

    def q_e_h(self) -> F64:
        """True horizontal frame of the (fixed) node: its tilt removed by the shortest arc."""
        up_n = quat.rotate(quat.conj(self.q_e_n), [0.0, 0.0, 1.0])
        q_h_n = quat.from_two_vectors(up_n, [0.0, 0.0, 1.0])
        return quat.mul(self.q_e_n, quat.conj(q_h_n))

    def q_h_s(self, j: int) -> F64:
        return quat.mul(quat.conj(self.q_e_h()), self.q_e_s(j))

    def q_h_n(self) -> F64:
        return quat.mul(quat.conj(self.q_e_h()), self.q_e_n)

    def p_n(self, j: int) -> F64:
        """True unit vector to strut j's (lower) array centre in N: its z axis."""
        return quat.rotate(self.vehicles[j].q_n_s, [0.0, 0.0, 1.0])

    def specific_force_s(self, j: int) -> F64:
        """Specific force at the strut (m/s², S): gravity reaction plus the centripetal term of the
        strut centre moving on the sphere of radius ``strut_reach``."""
        v = self.vehicles[j]
        w = v.omega_rel_s
        r = np.array([0.0, 0.0, self.spec.strut_reach])
        acc_s = np.cross(w, np.cross(w, r))  # rigid rotation about the node centre
        up_s = quat.rotate(quat.conj(self.q_e_s(j)), [0.0, 0.0, G])
        out: F64 = up_s + acc_s
        return out


class LocalizationNoise:
    """``truth+noise`` localisation model: smooth bias field + white noise (module docstring)."""

    BIAS_RMS = math.radians(1.7)
    WHITE_SIGMA = math.radians(1.2)

    def __init__(
        self,
        rng: np.random.Generator,
        bias_rms: float = BIAS_RMS,
        white_sigma: float = WHITE_SIGMA,
        n_modes: int = 8,
    ) -> None:
        self.rng = rng
        self.white_sigma = float(white_sigma)
        self._dirs = rng.normal(size=(n_modes, 3))
        self._freq = rng.uniform(1.5, 4.0, n_modes)
        self._phase = rng.uniform(0.0, 2.0 * math.pi, n_modes)
        self._vec = rng.normal(size=(n_modes, 3))
        self._scale = 1.0
        if bias_rms > 0.0:
            probe = rng.normal(size=(4000, 3))
            probe /= np.linalg.norm(probe, axis=1, keepdims=True)
            b = self._field(probe)
            self._scale = bias_rms / math.sqrt(float(np.mean(np.sum(b * b, axis=1))))
        else:
            self._scale = 0.0

    def _field(self, p: F64) -> F64:
        amp = np.sin(self._freq * (p @ self._dirs.T) + self._phase)  # (n, modes)
        v = amp @ self._vec  # (n, 3)
        out: F64 = v - np.sum(v * p, axis=1, keepdims=True) * p  # tangent at p
        return out

    def bias(self, p: F64) -> F64:
        """Bias rotation vector (rad, tangent) at unit vector ``p`` (3,)."""
        out: F64 = self._scale * self._field(np.asarray(p, dtype=float)[None, :])[0]
        return out

    def measure(self, p: F64) -> F64:
        """Noisy unit vector for the true unit vector ``p`` (3,)."""
        p = np.asarray(p, dtype=float)
        t = self.bias(p) + self.rng.normal(0.0, self.white_sigma, 3)
        t -= np.dot(t, p) * p  # tangent error vector: rotate p by |t| towards t
        ang = float(np.linalg.norm(t))
        if ang == 0.0:
            return p.copy()
        out: F64 = math.cos(ang) * p + math.sin(ang) * t / ang
        return out


@dataclass(frozen=True)
class OdometryErrors:
    """What separates the wheels' encoders from the vehicle's motion (systematic odometry errors,
    ref. [57], and slip).

    ``radius_scale``: true / nominal radius of the (left, right) wheel; ``interval_scale``: true /
    nominal wheel interval ``l_w``; slip episodes start at ``slip_rate_hz`` (Poisson, only while
    the vehicle drives), last ``slip_duration_s``, lose ``slip_loss`` of the rolling and add a
    yaw rate ``slip_yaw`` (rad/s, random sign) the encoders never see.
    """

    radius_scale: tuple[float, float] = (1.0, 1.0)
    interval_scale: float = 1.0
    slip_rate_hz: float = 0.0
    slip_duration_s: float = 0.5
    slip_loss: float = 0.3
    slip_yaw: float = 0.02


class WheelPlant:
    """One vehicle's wheels: motor speeds in, the motion the world rolls and the encoder angles out.

    :meth:`step` integrates the motor (wheel) angles the encoders count and returns the wheel
    speeds to hand the world (which rolls with the *nominal* Eq. 7) so that the vehicle moves as
    Eq. 7 with the *true* geometry says, times the slip of the current episode.
    """

    def __init__(
        self, errors: OdometryErrors, rng: np.random.Generator, spec: ModuleSpec = SPEC
    ) -> None:
        self.errors = errors
        self.rng = rng
        self.spec = spec
        self.angle = np.zeros(2)  # rad, (left, right): what the encoders see
        lw = spec.wheel_interval * errors.interval_scale
        self._lw = lw
        self._s = math.sqrt(4.0 * spec.node_radius**2 - lw**2)
        self._rl = spec.wheel_radius * errors.radius_scale[0]
        self._rr = spec.wheel_radius * errors.radius_scale[1]
        self._slip_left = 0.0
        self._slip_sign = 1.0
        self.slip_time = 0.0  # s spent slipping

    def step(self, left: float, right: float, dt: float) -> tuple[float, float]:
        """Motor wheel speeds (rad/s) over ``dt`` (s) → world wheel speeds (rad/s, nominal Eq 7)."""
        from freesn_agent.control.kinematics import body_to_wheel

        e = self.errors
        self.angle += np.array([left, right]) * dt
        f = (self._rl * left + self._rr * right) / self._s  # Eq. 7, true geometry
        s = (self._rr * right - self._rl * left) / self._lw
        driving = abs(left) + abs(right) > 1e-6
        start = self._slip_left <= 0.0 and driving and e.slip_rate_hz > 0.0
        if start and self.rng.random() < e.slip_rate_hz * dt:
            self._slip_left = e.slip_duration_s
            self._slip_sign = 1.0 if self.rng.random() < 0.5 else -1.0
        if self._slip_left > 0.0:
            self._slip_left -= dt
            if driving:
                self.slip_time += dt
                f *= 1.0 - e.slip_loss
                s = s * (1.0 - e.slip_loss) + self._slip_sign * e.slip_yaw
        return body_to_wheel(f, s, self.spec)
