"""Shortest-arc position controller of a strut vehicle (paper Sec. V-A, Eq. 21–26, Fig. 10).

The vehicle ``V`` on the reference node reaches a target position ``r`` (unit vector, H or N frame)
along the great-circle arc from its own position ``z_V``:

* Eq. 21/22: ``r^r = R_h_v^T (r − z_V)`` with ``R_h_v = R_h_s`` for the lower vehicle and
  ``R_h_s ∘ [1, −1, −1]`` (y, z columns flipped) for the upper one, ``z_V = ±z_S``;
* Eq. 23: arc central angle ``θ = arccos(r^r_z + 1)`` and azimuth ``φ = atan2(r^r_y, r^r_x)``;
* Eq. 24/25, steer-then-drive: ``ω_f = K_f θ`` only while ``|φ| < Φ_th``; ``ω_s = K_s φ`` only while
  ``θ > Θ_th``;
* Eq. 26: wheel speeds (:func:`~freesn_agent.control.kinematics.body_to_wheel`), scaled down
  together when one exceeds the motor's rated speed.

Orientation targets: reach the position first, then steer in place to the target heading
(the target x axis of the vehicle).  Once within ``reach_tol`` the controller holds the position
(hysteresis: it drives again only beyond ``2·reach_tol``).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from ..filters.common import VecLike
from ..ids import Side
from ..spec import SPEC, ModuleSpec
from .kinematics import body_to_wheel

Vec3 = tuple[float, float, float]


class Phase(enum.Enum):
    STEER = "steer"  # turning towards the arc (|φ| ≥ Φ_th)
    DRIVE = "drive"  # following the arc
    ALIGN = "align"  # at the position, steering to the target heading
    DONE = "done"  # position (and heading, if asked) reached


@dataclass(frozen=True)
class ArcGains:
    """Gains and thresholds of Eq. 24/25 (rad, 1/s) plus the reach tolerances."""

    k_f: float = 1.0  # K_f (1/s): forward speed per rad of arc
    k_s: float = 2.0  # K_s (1/s): steering speed per rad of azimuth
    phi_th: float = math.radians(20.0)  # Φ_th: drive only when facing the arc this well
    theta_th: float = math.radians(0.5)  # Θ_th: stop steering this close to the target
    reach_tol: float = math.radians(0.5)  # position reached (θ below it)
    k_h: float = 2.0  # heading gain (1/s) in the ALIGN phase
    heading_tol: float = math.radians(1.0)
    max_forward: float = 0.15  # rad/s cap on ω_f (keeps the arc gentle)
    max_steer: float = 1.0  # rad/s cap on ω_s


@dataclass(frozen=True, slots=True)
class ArcCommand:
    """Controller output: body speeds (rad/s, Eq. 24/25), wheel speeds (rad/s, Eq. 26), the arc
    parameters θ, φ (rad, Eq. 23), heading error (rad, NaN without a heading target), phase."""

    omega_forward: float
    omega_steer: float
    wheel_left: float
    wheel_right: float
    theta: float
    phi: float
    heading_error: float
    phase: Phase

    @property
    def done(self) -> bool:
        return self.phase is Phase.DONE


def vehicle_axes(q_h_s: VecLike, side: Side) -> tuple[Vec3, Vec3, Vec3]:
    """Columns ``(x_V, y_V, z_V)`` of ``R_h_v`` (Eq. 22): S's axes, y and z flipped for UPPER."""
    w, x, y, z = (float(c) for c in q_h_s)
    cx = (1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y))
    cy = (2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + w * x))
    cz = (2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y))
    if side is Side.UPPER:
        cy = (-cy[0], -cy[1], -cy[2])
        cz = (-cz[0], -cz[1], -cz[2])
    return cx, cy, cz


def _dot(a: VecLike, b: VecLike) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


class ArcController:
    """Shortest-arc controller (Fig. 10) for one vehicle.

    Call :meth:`command` every control period with the current strut orientation relative to
    the node the vehicle sits on (``q_h_s`` from the strut filter, or ``q_n_s``: Sec. V-A allows N
    in place of H) and the target.
    """

    def __init__(self, gains: ArcGains = ArcGains(), spec: ModuleSpec = SPEC) -> None:
        self.gains = gains
        self.spec = spec
        self._holding = False

    def reset(self) -> None:
        """Forget the position-hold latch (call when a new target is set)."""
        self._holding = False

    def command(
        self,
        q_h_s: VecLike,
        target: VecLike,
        side: Side = Side.LOWER,
        target_heading: VecLike | None = None,
    ) -> ArcCommand:
        """Wheel command towards unit ``target`` (3,) (the desired vehicle position ``z_V``, same
        frame as ``q_h_s``); ``target_heading`` (3,): optional desired vehicle x axis there."""
        g = self.gains
        cx, cy, cz = vehicle_axes(q_h_s, side)
        r = [float(c) for c in target]
        n = math.sqrt(_dot(r, r))
        if not n > 0.0 or n - n != 0.0:
            raise ValueError("target must be a finite non-zero 3-vector")
        r = [c / n for c in r]
        d = (r[0] - cz[0], r[1] - cz[1], r[2] - cz[2])
        # Eq. 21: r^r = R_h_v^T (r − z_V)
        rx, ry, rz = _dot(cx, d), _dot(cy, d), _dot(cz, d)
        theta = math.acos(max(-1.0, min(1.0, rz + 1.0)))  # Eq. 23
        phi = math.atan2(ry, rx)
        if self._holding and theta > 2.0 * g.reach_tol:
            self._holding = False
        if not self._holding and theta < g.reach_tol:
            self._holding = True
        herr = math.nan
        if self._holding:
            wf = 0.0
            if target_heading is None:
                ws, phase = 0.0, Phase.DONE
            else:
                h = [float(c) for c in target_heading]
                herr = math.atan2(_dot(cy, h), _dot(cx, h))
                if abs(herr) < g.heading_tol:
                    ws, phase = 0.0, Phase.DONE
                else:
                    ws, phase = g.k_h * herr, Phase.ALIGN
        else:
            wf = g.k_f * theta if abs(phi) < g.phi_th else 0.0  # Eq. 24
            ws = g.k_s * phi if theta > g.theta_th else 0.0  # Eq. 25
            phase = Phase.DRIVE if wf > 0.0 else Phase.STEER
        wf = min(wf, g.max_forward)
        ws = max(-g.max_steer, min(g.max_steer, ws))
        wl, wr = body_to_wheel(wf, ws, self.spec)  # Eq. 26
        m = max(abs(wl), abs(wr))
        lim = self.spec.wheel_speed_max
        if m > lim:
            k = lim / m
            wl, wr, wf, ws = wl * k, wr * k, wf * k, ws * k
        return ArcCommand(wf, ws, wl, wr, theta, phi, herr, phase)
