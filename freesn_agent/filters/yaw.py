"""Yaw-difference Kalman filter between adjacent nodes (paper Sec. IV-B-3, Eq. 16–19).

A strut whose lower connector touches node ``f`` (parent) and upper connector node ``c`` (child)
estimates ``ψ = yaw(q_hf_hc)``, the rotation about the common vertical from ``H_c`` to ``H_f``
(``q_hf_hc = [cos ψ/2, 0, 0, sin ψ/2]``).  One-state Kalman filter (Eq. 16)::

    ψ_t = ψ_{t−1} + u_t Δt + w_t,      z_t = ψ_t + v_t

with the control input ``u_t`` of Eq. 17 (:func:`yaw_rate_input`) and the measurement of Eq. 18/19
(:func:`yaw_measurement`), which aligns the horizontal projections of the strut axis measured by the
two nodes.  The update runs only when both projection norms exceed ``proj_threshold``: near
vertical the projection's direction is noise.  Angles are wrapped to ``(−π, π]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..angles import wrap_angle
from .common import Status, VecLike


def yaw_measurement(z_hf: VecLike, z_hc: VecLike) -> tuple[float, float, float]:
    """Eq. 18/19: ``(z_t, ‖proj_f‖, ‖proj_c‖)`` from the strut axis measured in ``H_f`` and ``H_c``.

    ``z_t = atan2((ẑ_c^proj × ẑ_f^proj)_z, ẑ_c^proj · ẑ_f^proj)`` (rad) with the projections onto
    the horizontal plane normalised (Eq. 19); the norms before normalising are returned for the
    gate.  Both inputs are unit 3-vectors.
    """
    fx, fy = float(z_hf[0]), float(z_hf[1])
    cx, cy = float(z_hc[0]), float(z_hc[1])
    nf, nc = math.hypot(fx, fy), math.hypot(cx, cy)
    # normalising both projections does not change atan2's angle, only the norms matter for gating
    return math.atan2(cx * fy - cy * fx, cx * fx + cy * fy), nf, nc


def yaw_rate_input(q_hf_s: VecLike, omega_go_lower_s: VecLike, omega_go_upper_s: VecLike) -> float:
    """Eq. 17: ``u = H_f ω^go_{S rel N_f}(3) − H_c ω^go_{S rel N_c}(3)`` (rad/s).

    ``omega_go_lower_s`` / ``omega_go_upper_s`` are the gyrodometry rates (strut frame, Eq. 14) of
    the strut relative to the lower and the upper node.  Both H frames share the vertical, so both
    z components are taken with the strut's orientation ``q_hf_s`` (third row of ``R_hf_s``).
    """
    w, x, y, z = (float(c) for c in q_hf_s)
    ux, uy, uz = 2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)
    d = [float(a) - float(b) for a, b in zip(omega_go_lower_s, omega_go_upper_s, strict=True)]
    return ux * d[0] + uy * d[1] + uz * d[2]


@dataclass(frozen=True, slots=True)
class YawEstimate:
    """``yaw_diff`` ψ (rad, (−π, π]), its variance (rad²), and the update's status."""

    yaw_diff: float
    variance: float
    status: Status

    @property
    def q_hf_hc(self) -> tuple[float, float, float, float]:
        """``[cos ψ/2, 0, 0, sin ψ/2]`` (H_c → H_f)."""
        h = 0.5 * self.yaw_diff
        return math.cos(h), 0.0, 0.0, math.sin(h)


class YawFilter:
    """Kalman filter of Eq. 16.

    Parameters
    ----------
    process_noise:
        Variance growth of ``w_t`` per second (rad²/s): ``P += process_noise · Δt``.
    measurement_noise:
        Variance of ``v_t`` (rad²) at a projection norm of 1; it is divided by
        ``min(‖proj_f‖, ‖proj_c‖)²`` because the direction error of a projection grows like
        1/‖proj‖ for a fixed error of the 3-D axis.
    proj_threshold:
        Gate of Eq. 19: update only when both projection norms exceed it.
    psi0, var0:
        Initial state and variance; with ``psi0=None`` the first gated measurement initialises.
    """

    __slots__ = ("max_dt", "measurement_noise", "process_noise", "proj_threshold", "psi", "var")

    def __init__(
        self,
        process_noise: float = 1e-4,
        measurement_noise: float = math.radians(3.0) ** 2,
        proj_threshold: float = math.sin(math.radians(20.0)),
        psi0: float | None = None,
        var0: float = math.pi**2,
        max_dt: float = 0.5,
    ) -> None:
        if not (process_noise >= 0.0 and measurement_noise > 0.0 and 0.0 <= proj_threshold < 1.0):
            raise ValueError("need process_noise >= 0, measurement_noise > 0, 0 <= threshold < 1")
        self.process_noise = float(process_noise)
        self.measurement_noise = float(measurement_noise)
        self.proj_threshold = float(proj_threshold)
        self.max_dt = float(max_dt)
        self.psi: float | None = None if psi0 is None else wrap_angle(float(psi0))
        self.var = float(var0)

    def update(
        self,
        u: float,
        dt: float,
        z_hf: VecLike | None = None,
        z_hc: VecLike | None = None,
    ) -> YawEstimate:
        """Predict with ``u`` (rad/s, Eq. 17) over ``dt`` (s); correct with the strut axes (unit
        3-vectors) measured in ``H_f`` and ``H_c`` when given and both projections pass the gate."""
        u, dt = float(u), float(dt)
        s = u + dt
        if s - s != 0.0 or not 0.0 < dt <= self.max_dt:
            return self._est(Status.REJECTED)
        meas = None
        if z_hf is not None and z_hc is not None:
            meas = yaw_measurement(z_hf, z_hc)
            ms = meas[0] + meas[1] + meas[2]
            if ms - ms != 0.0:  # a bad magnetic sample costs the correction, not the prediction
                meas = None
        if self.psi is not None:
            self.psi = wrap_angle(self.psi + u * dt)  # Eq. 16 prediction
            self.var += self.process_noise * dt
        if meas is None:
            return self._est(Status.PREDICT_ONLY)
        zt, nf, nc = meas
        m = min(nf, nc)
        if m <= self.proj_threshold:
            return self._est(Status.PREDICT_ONLY)
        r = self.measurement_noise / (m * m)
        if self.psi is None:
            self.psi, self.var = wrap_angle(zt), r
            return self._est(Status.OK)
        k = self.var / (self.var + r)
        self.psi = wrap_angle(self.psi + k * wrap_angle(zt - self.psi))
        self.var = (1.0 - k) * self.var
        return self._est(Status.OK)

    def _est(self, st: Status) -> YawEstimate:
        if self.psi is None:
            st = Status.UNINITIALISED if st is not Status.REJECTED else st
            return YawEstimate(0.0, math.inf, st)
        return YawEstimate(self.psi, self.var, st)
