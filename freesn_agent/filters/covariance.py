"""The accuracy a strut reports with its estimates (``StrutReport.q_h_s_cov`` / ``yaw_var``).

The coordinator weights Eq. 20 by these (``freesn_coordinator.fusion.ModuleEstimates``), so they
come from the filters' structure and their inputs' stated accuracy, never from a truth:

* **Attitude** (strut filter, :class:`~freesn_agent.filters.strut.StrutFilter` with the heading
  correction): gravity alone sets the tilt, so the error about H's horizontal axes is the
  accelerometer's tilt error ``σ_a`` (its bias over g: :class:`~.bias.AccelNormBias` states it);
  the localisation vector sets only the rotation about H's vertical, through the azimuth of the
  strut axis's horizontal projection, which an axis error δ across the vertical turns by
  ``δ / ‖proj‖`` (Eq. 18/19's geometry), so::

      P = diag(σ_a², σ_a², σ_ψ²),   σ_ψ² = (σ_loc² + σ_node² sin² e) / ‖proj‖²

  in H (rotation vector ε, q̂ = exp(ε) ⊗ q; e the strut's elevation, ``σ_node`` the reference
  node's tilt error, which rotates the measured axis by δ × z).  The heading correction's slow
  gain averages the localizer's white noise; ``σ_loc`` is its systematic per-axis part.
* **Attitude, the paper's correction** (Eq. 12): Madgwick's step drives ``½‖f_g‖² + ½‖f_z‖²``
  to its minimum; linearised about the truth with the attitude error φ (H frame),
  ``f_g ≈ e_z × φ − a`` (a: the accelerometer's tilt error) and ``f_z ≈ φ × z − ε`` (ε: the
  measured axis's error, localizer + the reference node's tilt δ × z).  The fixed point is the
  least-squares ``φ* = A⁺ b`` with ``A = [[e_z]×; −[z]×]``, so ``P = A⁺ cov(b) A⁺ᵀ``
  (:func:`paper_attitude_covariance`; the localisation pulls the tilt, so a raw accelerometer's
  error is shared with the localizer's).
* **ψ** (yaw-difference filter, Eq. 16–19): the filter's own P, plus the same systematic term at
  both contacts (P averages white errors only)::

      σ²_ψ = P + 2 (σ²_loc + σ²_node sin² e) / ‖proj‖²

Both are capped at π² (no information) where the axis is near vertical.

**Arrays near the localizer's limit** (:class:`ContactError`, :func:`contact_error`).  The
node's localizer tells arrays apart down to 55° (Sec. III-B), but short of ≈60° it pulls two
neighbouring arrays' directions towards each other.  On the physics world's fig18 rolling run
(seed 2, 36k located contacts of 14 connectors, ``freesn_lab.filters.strut_log``) the error
*across* the direction of the nearest other array stays 0.6–0.65° per axis at any separation,
while the error *towards* it has RMS 0.46° at a measured separation of 59–60°, 1.04° at 58–59°,
1.41° at 57–58°, 2.02° at 56–57° and 2.96° at 55–56° — and is steady over a roll (a bias, not
noise: strut 4's lower array sat 2.4–3.0° off for 150 s).  So a contact's error is
anisotropic, ``Σ = σ_loc² (I − z zᵀ) + (σ_t² − σ_loc²) u uᵀ`` with ``u`` the tangent towards the
nearest other array and ``σ_t² = σ_loc² + (k_pull·max(0, θ_pull − θ))²`` (θ the measured
separation; θ_pull = 60°, k_pull = 0.6 fit the table above), and the azimuth terms above use
``aᵀ Σ a`` (``a`` the horizontal tangent along which the azimuth turns) instead of ``σ_loc²``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..quat import rotate3
from .common import VecLike
from .strut import Correction

Vec3 = tuple[float, float, float]

__all__ = [
    "LOCALIZER_SIGMA",
    "RAW_ACCEL_TILT",
    "ContactError",
    "attitude_covariance",
    "contact_error",
    "paper_attitude_covariance",
    "strut_accuracy",
    "upper_triangle",
    "yaw_variance",
]

#: 1σ per axis (rad) of the shipped localizer's direction error on the node's own path:
#: ``freesn eval filters`` measures z_meas 0.68° RMS (hard case, single strut) = 0.48° per axis
LOCALIZER_SIGMA = math.radians(0.5)
MAX_VAR = math.pi**2
#: tilt error (rad) of an uncalibrated MPU6050: zero-g offset 1σ ≈ 20 mg (datasheet ±50 mg X/Y,
#: ±80 mg Z taken as ≈3σ), atan(0.02) = 1.15°
RAW_ACCEL_TILT = math.atan(0.02)


#: measured separation (rad) under which the localizer pulls two arrays together (module doc)
PULL_ONSET = math.radians(60.0)
#: extra error (rad) towards the nearest other array per radian of separation short of PULL_ONSET
PULL_SLOPE = 0.6


@dataclass(frozen=True, slots=True)
class ContactError:
    """Systematic error of one located array (module doc): ``sigma`` (rad) per axis, and
    ``sigma_toward`` (rad) along ``toward`` — the unit tangent in the node's H frame, at the
    measured axis, towards the nearest other array on that node (None: isotropic)."""

    sigma: float = LOCALIZER_SIGMA
    toward: Vec3 | None = None
    sigma_toward: float = LOCALIZER_SIGMA

    def variance_along(self, a: Vec3) -> float:
        """Error variance (rad²) along the unit tangent ``a`` (H frame)."""
        v = self.sigma * self.sigma
        if self.toward is not None:
            c = a[0] * self.toward[0] + a[1] * self.toward[1] + a[2] * self.toward[2]
            v += (self.sigma_toward**2 - v) * c * c
        return v


def contact_error(
    p_n: VecLike, others: Sequence[VecLike], q_h_n: VecLike, sigma: float = LOCALIZER_SIGMA
) -> ContactError:
    """:class:`ContactError` of the array at ``p_n`` (3,) (node frame, unit) given the other
    arrays the same node located, ``others`` (k, 3), and the node's ``q_h_n`` (4,)."""
    px, py, pz = (float(c) for c in p_n)
    best, bx, by, bz = -2.0, 0.0, 0.0, 0.0
    for o in others:
        ox, oy, oz = (float(c) for c in o)
        n = math.sqrt(ox * ox + oy * oy + oz * oz)
        if not n > 0.0:
            continue
        d = (px * ox + py * oy + pz * oz) / n
        if d > best:
            best, bx, by, bz = d, ox / n, oy / n, oz / n
    if best <= -1.0:
        return ContactError(sigma)
    theta = math.acos(min(1.0, best))
    ux, uy, uz = bx - best * px, by - best * py, bz - best * pz  # tangent at p towards it
    un = math.sqrt(ux * ux + uy * uy + uz * uz)
    if not un > 1e-9:
        return ContactError(sigma, None, math.hypot(sigma, PULL_SLOPE * PULL_ONSET))
    toward = rotate3(q_h_n, (ux / un, uy / un, uz / un))
    excess = PULL_SLOPE * max(0.0, PULL_ONSET - theta)
    return ContactError(sigma, toward, math.hypot(sigma, excess))


def _axis_terms(
    z_h: Vec3, loc: float, node: float, contact: ContactError | None = None
) -> tuple[float, float]:
    """``(‖proj‖², σ_az² + σ_node² sin² e)`` of a strut axis ``z_h`` in H (need not be unit):
    ``σ_az²`` the localisation error variance along the azimuth tangent (``σ_loc²`` without a
    ``contact``)."""
    zx, zy, zz = z_h
    n2 = zx * zx + zy * zy + zz * zz
    if not n2 > 0.0:
        return 0.0, loc * loc
    m2 = (zx * zx + zy * zy) / n2
    az = loc * loc
    if contact is not None:
        h = math.hypot(zx, zy)
        az = contact.variance_along((-zy / h, zx / h, 0.0)) if h > 0.0 else contact.sigma**2
    return m2, az + node * node * (1.0 - m2)


def attitude_covariance(
    z_h: tuple[float, float, float],
    accel_tilt: float,
    loc: float = LOCALIZER_SIGMA,
    node_tilt: float | None = None,
    contact: ContactError | None = None,
) -> tuple[tuple[float, float, float], ...]:
    """(3, 3) covariance (rad²) of the strut attitude error in H at axis ``z_h`` (module doc).

    ``accel_tilt`` (rad): the strut accelerometer's tilt error; ``loc`` (rad): the localizer's
    systematic per-axis error; ``node_tilt`` (rad): the reference node's tilt error (default
    ``accel_tilt``, the same accelerometer type); ``contact``: the reference array's
    :class:`ContactError` (replaces ``loc``).
    """
    nt = accel_tilt if node_tilt is None else node_tilt
    m2, per = _axis_terms(z_h, loc, nt, contact)
    s_psi = MAX_VAR if m2 <= per / MAX_VAR else min(per / m2, MAX_VAR)
    a2 = accel_tilt * accel_tilt
    return ((a2, 0.0, 0.0), (0.0, a2, 0.0), (0.0, 0.0, s_psi))


def _skew(v: tuple[float, float, float]) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def paper_attitude_covariance(
    z_h: tuple[float, float, float],
    accel_tilt: float,
    loc: float = LOCALIZER_SIGMA,
    node_tilt: float | None = None,
    contact: ContactError | None = None,
) -> tuple[tuple[float, float, float], ...]:
    """(3, 3) covariance (rad²) of the Eq. 12 strut filter's attitude error in H at axis ``z_h``
    (the fixed point of the module docstring; arguments as :func:`attitude_covariance`)."""
    nt = accel_tilt if node_tilt is None else node_tilt
    z = np.asarray(z_h, dtype=np.float64)
    z = z / np.linalg.norm(z)
    ph = np.diag([1.0, 1.0, 0.0])  # tilts are rotations about horizontal axes
    zx = _skew((float(z[0]), float(z[1]), float(z[2])))
    a = np.vstack([_skew((0.0, 0.0, 1.0)), -zx])
    cov_b = np.zeros((6, 6))
    cov_b[:3, :3] = accel_tilt**2 * ph
    if contact is not None:
        loc = contact.sigma
    cov_b[3:, 3:] = loc**2 * (np.eye(3) - np.outer(z, z)) + nt**2 * (zx @ ph @ zx.T)
    if contact is not None and contact.toward is not None:
        u = np.asarray(contact.toward, dtype=np.float64)
        u = u - z * float(z @ u)  # tangent at the estimated axis
        cov_b[3:, 3:] += (contact.sigma_toward**2 - loc**2) * np.outer(u, u)
    k = np.linalg.pinv(a)
    p = k @ cov_b @ k.T
    p = 0.5 * (p + p.T)
    # near vertical the pseudo-inverse amplifies the heading part without bound (1/cos² of the
    # elevation, times a pulled contact's σ): cap every principal variance at MAX_VAR, the
    # "not observed" value :func:`attitude_covariance` reports, so the matrix stays PSD and
    # within the wire's range (StrutReport.q_h_s_cov, |entry| ≤ 10 rad²)
    if np.trace(p) > MAX_VAR:  # λ_max ≤ trace (PSD): the eigen-decomposition only when it may bite
        lam, vec = np.linalg.eigh(p)
        if lam.max() > MAX_VAR:
            p = (vec * np.clip(lam, 0.0, MAX_VAR)) @ vec.T
    return tuple((float(r[0]), float(r[1]), float(r[2])) for r in p)


def yaw_variance(
    kf_variance: float,
    z_h: tuple[float, float, float],
    loc: float = LOCALIZER_SIGMA,
    node_tilt: float = 0.0,
    max_var: float = MAX_VAR,
    contacts: Sequence[tuple[ContactError, Vec3]] = (),
) -> float:
    """ψ variance (rad²): the yaw filter's P plus the systematic part of both contacts at axis
    ``z_h`` (either node's H: both are level, the elevation is the same).  ``contacts``: the
    two arrays' :class:`ContactError` each with the axis measured in its own node's H (replace
    ``loc``)."""
    if contacts:
        m2, per = 1.0, 0.0
        for ce, z in contacts:
            m2_c, per_c = _axis_terms(z, loc, node_tilt, ce)
            m2, per = min(m2, m2_c), per + per_c
    else:
        m2, per = _axis_terms(z_h, loc, node_tilt)
        per *= 2.0
    if m2 <= per / max_var or not kf_variance >= 0.0:
        return max_var
    return float(min(kf_variance + per / m2, max_var))


Sym6 = tuple[float, float, float, float, float, float]


def upper_triangle(p: tuple[tuple[float, float, float], ...]) -> Sym6:
    """``(xx, xy, xz, yy, yz, zz)`` of a symmetric 3×3 (the wire order of ``q_h_s_cov``)."""
    return (p[0][0], p[0][1], p[0][2], p[1][1], p[1][2], p[2][2])


def strut_accuracy(
    q_h_s: tuple[float, float, float, float],
    accel_tilt: float,
    yaw_kf_variance: float | None,
    correction: Correction = Correction.HEADING,
    loc: float = LOCALIZER_SIGMA,
    contact: ContactError | None = None,
    yaw_contacts: Sequence[tuple[ContactError, Vec3]] = (),
) -> tuple[Sym6, float | None]:
    """``(q_h_s_cov upper triangle, yaw_var or None)`` for a ``StrutReport`` (module doc).

    ``accel_tilt`` (rad): the accelerometers' tilt error (:data:`RAW_ACCEL_TILT` for a raw part;
    a calibrated one: its residual bias over g, e.g. :attr:`~.bias.AccelNormBias.sigma_bias`);
    ``yaw_kf_variance``: the yaw filter's P (None when ψ is not estimated); ``correction``: the
    strut filter's (:func:`attitude_covariance` or :func:`paper_attitude_covariance`);
    ``contact``: the reference array's :class:`ContactError`; ``yaw_contacts``: both arrays'
    with their measured axes (:func:`yaw_variance`).
    """
    w, x, y, z = q_h_s
    z_h = (2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y))
    model = attitude_covariance if correction is Correction.HEADING else paper_attitude_covariance
    cov = upper_triangle(model(z_h, accel_tilt, loc, None, contact))
    yv = (
        None
        if yaw_kf_variance is None
        else yaw_variance(yaw_kf_variance, z_h, loc, accel_tilt, MAX_VAR, yaw_contacts)
    )
    return cov, yv
