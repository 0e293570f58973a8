"""Covariances of the module estimates, from the filters' own outputs and their inputs' accuracy.

The fusion weights each strut by the covariance its estimates carry
(:class:`freesn_coordinator.fusion.ModuleEstimates`).  In the evaluation they come from the
filters, **not from the truth**:

* ψ (yaw-difference Kalman filter, :mod:`freesn_agent.filters.yaw`): its own variance P
  (``YawEstimate.variance``).  P treats each measurement's error as white and averages it away;
  the part that does not average — the localizer's systematic direction error at both contacts
  and both node filters' tilt error — is added from those inputs' documented accuracy, through
  the same geometry the filter uses (Eq. 18/19: an axis error across the vertical, δ_h, turns the
  horizontal projection by δ_h / ‖proj‖)::

      σ²_ψ = P + (σ²_h,f + σ²_h,c) / ‖proj‖²,   σ²_h = σ²_loc + σ²_node sin²e

  (e the strut's elevation: a node tilt rotates the axis by δ × z, whose across-vertical part is
  δ sin e).
* z (strut filter, :mod:`freesn_agent.filters.strut`): the filter outputs no covariance, so the
  one of its fixed point is computed here.  Madgwick's gradient step drives ``½‖f_g‖² + ½‖f_z‖²``
  to its minimum (Eq. 9-12, both terms unit vectors, equal weight); linearised about the truth
  with the attitude error φ (H frame): ``f_g ≈ e_z × φ − a`` (a: the accelerometer's tilt error)
  and ``f_z ≈ φ × z − ε`` (ε: the measured axis' error: localizer direction error + the reference
  node's tilt δ × z).  The fixed point is the least-squares φ* = A⁺ b with A = [[e_z]×; −[z]×],
  so ``P = A⁺ cov(b) A⁺ᵀ``.  The localizer's white noise is averaged by the slow correction
  (β·Δt ≈ 0.01° a sample against ~1° of noise) and left out.

Inputs (:class:`InputAccuracy`, rad, 1σ per axis): ``localizer`` the systematic direction error
of one contact (the filters package's localisation model: smooth bias field of RMS 1.7°, i.e.
1.2° per axis), ``accel_tilt`` and ``node_tilt`` the tilt an accelerometer bias of 0.02 g (the
MPU6050 model's 1σ) gives the strut's and the node's gravity reference: atan(0.02) = 1.15°.
These are specifications of the sensors and of the localizer (what ``freesn eval localizer`` and
the datasheet state), the same for every strut; what differs per strut is the geometry and the
yaw filter's P.  They are not fitted to any run's errors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]

__all__ = ["InputAccuracy", "strut_attitude_covariance", "yaw_variance"]

E_Z = np.array([0.0, 0.0, 1.0])


def _skew(v: F64) -> F64:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


@dataclass(frozen=True)
class InputAccuracy:
    """1σ per axis (rad) of the errors the filters cannot average away (module docstring)."""

    localizer: float = math.radians(1.7) / math.sqrt(2.0)
    accel_tilt: float = math.atan(0.02)
    node_tilt: float = math.atan(0.02)

    @classmethod
    def from_models(cls) -> InputAccuracy:
        """The values of the simulator's sensor model and the filters' localisation model."""
        try:
            from freesn_lab.filters.plant import LocalizationNoise
            from freesn_sim.sensors import DEFAULT_PARAMS

            g0 = 9.80665
            tilt = math.atan(float(DEFAULT_PARAMS.accel_bias) / g0)
            return cls(float(LocalizationNoise.BIAS_RMS) / math.sqrt(2.0), tilt, tilt)
        except (ImportError, AttributeError):  # pragma: no cover - the defaults are the same
            return cls()


def strut_attitude_covariance(z_h: ArrayLike, acc: InputAccuracy) -> F64:
    """(3, 3) covariance (rad²) of the strut filter's attitude error in H at axis ``z_h`` (the
    Eq. 12 filter's fixed point: :func:`freesn_agent.filters.covariance.paper_attitude_covariance`,
    which the strut agent reports)."""
    from freesn_agent.filters.covariance import paper_attitude_covariance

    z = np.asarray(z_h, dtype=np.float64)
    zt = (float(z[0]), float(z[1]), float(z[2]))
    return np.array(paper_attitude_covariance(zt, acc.accel_tilt, acc.localizer, acc.node_tilt))


def yaw_variance(
    kf_variance: float, z_h: ArrayLike, acc: InputAccuracy, max_var: float = math.pi**2
) -> float:
    """ψ variance (rad²): the yaw filter's P plus the systematic part at axis ``z_h`` (either
    node's H: both are level, the elevation is the same)."""
    z = np.asarray(z_h, dtype=np.float64)
    z = z / np.linalg.norm(z)
    m2 = float(z[0] ** 2 + z[1] ** 2)  # ‖proj‖² = cos² e
    sin2 = 1.0 - m2
    per_end = acc.localizer**2 + acc.node_tilt**2 * sin2
    if m2 <= 2.0 * per_end / max_var:
        return max_var
    return float(min(kf_variance + 2.0 * per_end / m2, max_var))
