"""The node's 0.8 mm low-carbon-steel shell: linear multipole transmission plus saturation.

Model (PHYSICS.md, "Shell"): the field inside the shell (r < a) is harmonic, so it is fixed by its
normal component ``B_r`` on the inner surface r = a (an interior Neumann problem).  The model
computes that normal flux density from the free-space source field in two steps:

1. **Linear shell** (Bidinosti & Martin, AIP Advances 4, 047135, 2014, Eq. for a source outside a
   thick spherical shell of relative permeability μ): each multipole order l of the outside
   source's field is multiplied inside by

       T_l = (2l+1)² μ / [(lμ+l+1)((l+1)μ+l) − l(l+1)(μ−1)² (a/b)^(2l+1)].

   For l = 1 this is the classic spherical-shield factor 9μ / [(2μ+1)(μ+2) − 2(μ−1)²(a/b)³]
   (e.g. Jackson, *Classical Electrodynamics*, 3rd ed., Sec. 5.12).

2. **Saturation** (thin-sheet flux capacity): the linear sheet carries away, sideways, the normal
   flux density ``D = Σ_l (α_l − T_l) B_r,free,l`` — the flux arriving at its outer surface (the
   incident field concentrated by α_l, → (2l+1)/l for a high-μ shell: the magnetic mirror, see
   :func:`shell_response`) minus what it transmits.  Around a pole patch of radius ρ the sheet
   can carry at most ``2π ρ t B_s`` through the patch perimeter, so it can take up at most
   ``d_c = κ · 2 t B_s / ρ`` (t thickness, B_s saturation flux density, ρ the magnet radius, κ a
   calibration factor).  Where the load exceeds that, only the fraction
   ``s = tanh(D/d_c) / (D/d_c)`` of the linear shielding ``d = B_r,free − B_r,lin`` happens; the
   rest passes as through saturated (μ_diff ≈ 1) steel:

       B_r,in(a) = B_r,free(a) − s · (B_r,free(a) − B_r,lin(a)).

   For |D| ≪ d_c (the earth's field, far sensors) this is the linear shell to O((D/d_c)²); for
   |D| ≫ d_c (under the magnets) s → d_c/|D| and the steel is nearly transparent.  μ → 1 gives
   T_l = α_l = 1: D = d = 0, free space.  The incident field is sampled at the inner radius a;
   at the 5 mm pole scale the 0.8 mm to the outer surface matters little, sub-mm structure is
   smoothed.

The interior field is then the harmonic (Neumann) extension of ``B_r,in(a)``: per order l,
``B = −∇Φ`` with ``Φ_lm = −(a/l) c_lm (r/a)^l Y_lm``.  It is curl- and divergence-free by
construction; the monopole (l = 0, net flux) is dropped because div B = 0.

Numerics: ``B_r`` is sampled on a Gauss–Legendre × uniform-longitude grid of the sphere r = a
(``l_max + 1`` latitudes × ``2 l_max + 2`` longitudes) in a *computation frame* C, transformed
with an FFT in longitude and a Legendre quadrature in latitude (orthonormal associated Legendre
functions from scipy).  At the sensor radius order l is damped by (r_s/a)^(l−1) = 0.895^(l−1), so
truncation alone would leave ≈ 2e-8 of the highest order at l_max 160.  At contact the saturated
field converges more slowly because the surface function has sub-mm structure that aliases on
the quadrature grid; the error shows as a dependence on the computation frame: the nearest
sensor at contact reads 38.34–38.69 mT over four frames at l_max 128, within 47 µT (0.12 %) at
160 (the default) and within 7 µT at 200.  The μ = 1 model equals magpylib to ≈ 1e-8 T because
the free-space part is kept exact (see :meth:`ShellModel.correction_coefficients`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray
from scipy.special import assoc_legendre_p_all, roots_legendre

from freesn_agent.spec import SPEC, ModuleSpec

F64 = NDArray[np.float64]
C128 = NDArray[np.complex128]


def transmission(l: F64 | int, mu: float, a: float, b: float) -> F64:
    """Linear-shell transmission T_l (Bidinosti & Martin 2014) for orders ``l`` (array or int).

    Source outside a shell of relative permeability ``mu``, inner radius ``a``, outer ``b`` (m);
    T_l multiplies the order-l part of the field everywhere inside r < a.
    """
    ll = np.asarray(l, dtype=np.float64)
    num = (2.0 * ll + 1.0) ** 2 * mu
    den = (ll * mu + ll + 1.0) * ((ll + 1.0) * mu + ll) - ll * (ll + 1.0) * (mu - 1.0) ** 2 * (
        a / b
    ) ** (2.0 * ll + 1.0)
    out: F64 = num / den
    return out


def shell_response(l: int, mu: float, a: float, b: float) -> tuple[float, float]:
    """``(T_l, α_l)`` of a linear shell for an outside source of order ``l`` ≥ 1.

    Solves the four interface conditions (continuity of the potential and of μ ∂Φ/∂r at r = a
    and r = b) for the potentials ``Φ = r^l + e r^-(l+1)`` (r > b), ``f r^l + g r^-(l+1)``
    (a < r < b), ``T r^l`` (r < a).  ``T_l`` equals :func:`transmission`; ``α_l`` is the normal
    flux density just outside the shell over the incident one, the *flux concentration* the
    sheet has to carry away: 1 for μ = 1, → (2l+1)/l for μ → ∞ (3 for a uniform field, 2 for
    local sources, the magnetic mirror of a high-μ surface).
    """
    x = a / b  # radii in units of b
    lf = float(l)
    m = np.array(
        [
            [1.0, -1.0, -1.0, 0.0],  # Φ continuous at b: 1 + e = f + g
            [-(lf + 1), -mu * lf, mu * (lf + 1), 0.0],  # μ∂Φ/∂r at b: l − (l+1)e = μ(l f − (l+1) g)
            [0.0, x**lf, x ** (-lf - 1), -(x**lf)],  # Φ continuous at a
            [0.0, mu * lf * x ** (lf - 1), -mu * (lf + 1) * x ** (-lf - 2), -lf * x ** (lf - 1)],
        ]
    )
    rhs = np.array([-1.0, -lf, 0.0, 0.0])
    e, _f, _g, t = np.linalg.solve(m, rhs)
    alpha = 1.0 - (lf + 1.0) / lf * e
    return float(t), float(alpha)


@dataclass(frozen=True)
class ShellParams:
    """Parameters of the shell model, each with its source (PHYSICS.md, "Shell")."""

    # Relative permeability of the unsaturated low-carbon steel.  Cold-rolled low-carbon sheet
    # (DC01/AISI 1008-1010) has μ_r ≈ 200-300 initial and 1,000-3,000 maximum (e.g. ASM Handbook
    # vol. 2, soft magnetic steels); 1,000 is a mid value used throughout ANCHORS.md.
    mu_r: float = 1000.0
    # Saturation flux density of low-carbon steel: J_s of iron 2.15 T; 1010 steel reaches
    # ≈ 2.0 T at H ≈ 20 kA/m (ASM Handbook vol. 2).
    b_sat: float = 2.0
    # Pole patch radius ρ in d_c = κ·2·t·B_s/ρ: the magnet radius (Table I, D = 10 mm).
    pole_radius: float = 0.005
    # Calibration factor κ of the flux capacity d_c = κ·2·t·B_s/ρ.  κ = 1 is the bare perimeter
    # argument; it puts 63 mT on the nearest sensor at contact, beyond the MLX90393's 50 mT.
    # κ = 1.5 (d_c = 0.96 T) is calibrated so that the nearest sensor stays within range at every
    # attached height (38.6 mT at contact), as the paper's working node implies; PHYSICS.md says
    # why the real shell probably leaks more.
    capacity_factor: float = 1.5
    saturation: bool = True  # False: the linear shell only (for tests and comparison)
    l_max: int = 160  # highest multipole order kept (see module docstring)


class ShellModel:
    """The shell model for one node (spherically symmetric, so one instance serves any frame).

    Call :meth:`interior_coefficients` with the free-space ``B_r`` sampled at
    :meth:`surface_points`, then :meth:`field_at` / :meth:`field_on_polar_grid` to evaluate the
    field inside the shell.  :meth:`interior_field` does both for a source given as a function.
    """

    def __init__(self, params: ShellParams | None = None, spec: ModuleSpec = SPEC) -> None:
        self.params = params if params is not None else ShellParams()
        self.spec = spec
        self.a = spec.shell_inner_radius
        self.b = spec.node_radius
        lm = self.params.l_max
        if lm < 2:
            raise ValueError("ShellParams.l_max must be ≥ 2")
        if self.params.mu_r < 1.0:
            raise ValueError("ShellParams.mu_r must be ≥ 1")
        self.l = np.arange(lm + 1, dtype=np.float64)
        self.T = transmission(self.l, self.params.mu_r, self.a, self.b)  # (L+1,)
        # flux concentration α_l at the outer surface (l = 0 carries no flux: 1)
        self.alpha = np.ones(lm + 1)
        for l in range(1, lm + 1):
            self.alpha[l] = shell_response(l, self.params.mu_r, self.a, self.b)[1]
        x, w = roots_legendre(lm + 1)
        self._x = x  # cos θ of the latitude nodes
        self._w = w
        self.n_phi = 2 * lm + 2
        self._phi = 2.0 * math.pi * np.arange(self.n_phi) / self.n_phi
        p = assoc_legendre_p_all(lm, lm, x, norm=True)[0]  # (L+1, 2L+1, nθ)
        # orthonormal in x on [-1, 1]; keep m ≥ 0 and zero the l < m entries
        self._P = np.ascontiguousarray(p[:, : lm + 1, :])  # (l, m, j)
        # the Fourier coefficient of longitude-order m for a real function: G_m + conj at -m
        self._sm = np.where(np.arange(lm + 1) == 0, 1.0, 2.0)

    # ------------------------------------------------------------------ constants
    @property
    def capacity(self) -> float:
        """d_c (T): normal flux density the sheet can divert before saturating (see docstring)."""
        p = self.params
        return p.capacity_factor * 2.0 * self.spec.shell_thickness * p.b_sat / p.pole_radius

    @cached_property
    def unit_grid(self) -> F64:
        """Unit vectors ``(nθ, nφ, 3)`` of the surface grid in the computation frame."""
        st = np.sqrt(1.0 - self._x**2)
        return np.stack(
            [
                st[:, None] * np.cos(self._phi)[None, :],
                st[:, None] * np.sin(self._phi)[None, :],
                np.repeat(self._x[:, None], self.n_phi, axis=1),
            ],
            axis=-1,
        )

    def surface_points(self, R_n_c: F64 | None = None) -> tuple[F64, F64]:
        """Surface grid on r = a: ``(points (nθ·nφ, 3) m, normals (nθ·nφ, 3))`` in the NODE frame.

        ``R_n_c`` rotates the computation frame into the node frame (identity if None).
        """
        u = self.unit_grid.reshape(-1, 3)
        if R_n_c is not None:
            u = u @ np.asarray(R_n_c).T
        return self.a * u, u

    # ------------------------------------------------------------------ transforms
    def analyse(self, g: F64) -> C128:
        """Coefficients ``c[..., l, m]`` (m ≥ 0) of real surface functions ``g (..., nθ, nφ)``."""
        gm = np.fft.rfft(g, axis=-1)[..., : self.params.l_max + 1] / self.n_phi  # (..., j, m)
        out: C128 = np.einsum("lmj,j,...jm->...lm", self._P, self._w, gm)
        return out

    def synthesise_grid(self, c: C128) -> F64:
        """Surface function ``(..., nθ, nφ)`` on the quadrature grid from coefficients."""
        gm = np.einsum("lmj,...lm->...jm", self._P, c)  # (..., j, m)
        out: F64 = np.fft.irfft(gm * self.n_phi, n=self.n_phi, axis=-1)
        return out

    def correction_coefficients(self, br_free: F64) -> C128:
        """Coefficients of the shell's correction to the normal field on r = a.

        ``br_free (..., nθ, nφ)`` is the free-space ``B_r(a)`` (T) on the surface grid.  Returns
        the coefficients of ``B_r,in(a) − B_r,free(a) = −s · d`` with the linear shielding
        ``d = B_r,free − Σ_l T_l B_r,free,l`` and the saturation fraction
        ``s = tanh(D / d_c) / (D / d_c)`` of the sheet's load ``D = Σ_l (α_l − T_l) B_r,free,l``
        (``s = 1``: linear shell; the module docstring explains it).  The interior field is the
        free-space field plus the harmonic extension of this correction; writing it as a
        correction keeps the near-singular free-space part exact (magpylib).
        """
        c_free = self.analyse(br_free)
        d = br_free - self.synthesise_grid(c_free * self.T[:, None])
        if self.params.saturation:
            load = self.synthesise_grid(c_free * (self.alpha - self.T)[:, None]) / self.capacity
            small = np.abs(load) < 1e-6
            s = np.where(small, 1.0 - load**2 / 3.0, np.tanh(load) / np.where(small, 1.0, load))
            corr = -s * d
        else:
            corr = -d
        c = self.analyse(corr)
        c[..., 0, :] = 0.0
        return c

    # ------------------------------------------------------------------ evaluation
    def _radial_factors(self, rho: F64) -> tuple[F64, F64]:
        """``(ρ^(l−1), ρ^(l−1)/l)`` for l ≥ 1, zero for l = 0; ``rho (n,)`` → ``(L+1, n)``."""
        if np.any(rho >= 1.0):
            raise ValueError("shell model: evaluation points must lie inside the shell (r < a)")
        l = self.l[:, None]
        f = np.where(l >= 1.0, rho[None, :] ** np.maximum(l - 1.0, 0.0), 0.0)
        return f, np.where(l >= 1.0, f / np.maximum(l, 1.0), 0.0)

    def field_at(self, c: C128, points_c: F64) -> F64:
        """Field ``(..., n, 3)`` (T, computation frame) at points ``(n, 3)`` (m, comp. frame)."""
        pts = np.asarray(points_c, dtype=np.float64).reshape(-1, 3)
        r = np.linalg.norm(pts, axis=-1)
        # the centre is a coordinate singularity only: evaluate 1 nm away, off the polar axis
        tiny = r < 1e-9
        if np.any(tiny):
            pts = pts.copy()
            pts[tiny] = 1e-9 * np.array([0.4242640687, 0.5656854249, 0.7071067812])
            r = np.linalg.norm(pts, axis=-1)
        u = pts / r[:, None]
        z = np.clip(u[:, 2], -1.0, 1.0)
        st = np.sqrt(np.maximum(1.0 - z * z, 1e-300))
        phi = np.arctan2(u[:, 1], u[:, 0])
        lm = self.params.l_max
        pd = assoc_legendre_p_all(lm, lm, z, norm=True, diff_n=1)
        p, dp = pd[0][:, : lm + 1], pd[1][:, : lm + 1]  # (l, m, n), d/dz
        f_r, f_t = self._radial_factors(r / self.a)
        m = np.arange(lm + 1)
        e = self._sm[:, None] * np.exp(1j * m[:, None] * phi[None, :])  # (m, n)
        br = np.real(np.einsum("...lm,lmn,ln,mn->...n", c, p, f_r, e))
        cf = c[..., :, :, None] * f_t[:, None, :]  # (..., l, m, n)
        bt = np.real(np.einsum("...lmn,lmn,mn->...n", cf, dp, e)) * (-st)
        bp = np.real(np.einsum("...lmn,lmn,mn->...n", cf, p, 1j * m[:, None] * e)) / st
        ct, cp = np.cos(phi), np.sin(phi)
        rhat = u
        that = np.stack([z * ct, z * cp, -st], axis=-1)
        phat = np.stack([-cp, ct, np.zeros_like(ct)], axis=-1)
        out: F64 = br[..., None] * rhat + bt[..., None] * that + bp[..., None] * phat
        return out

    def field_on_polar_grid(self, c: C128, radius: float, theta: F64, phi: F64) -> F64:
        """Field ``(..., nt, nphi, 3)`` (T, comp. frame Cartesian) on a (θ, φ) grid at ``radius``.

        Separable evaluation for response tables; θ must avoid exactly 0 and π (use ≥ 1e-4 rad).
        """
        theta = np.asarray(theta, dtype=np.float64)
        phi = np.asarray(phi, dtype=np.float64)
        st = np.sin(theta)
        lm = self.params.l_max
        p, dp = self._legendre_cached(theta)  # (l, m, t)
        f_r, f_t = self._radial_factors(np.array([radius / self.a]))
        m = np.arange(lm + 1)
        e = self._sm[:, None] * np.exp(1j * m[:, None] * phi[None, :])  # (m, k)
        ar = np.einsum("...lm,lmt->...mt", c * f_r[:, 0][:, None], p)
        ct_ = c * f_t[:, 0][:, None]
        at = np.einsum("...lm,lmt->...mt", ct_, dp) * (-st)
        ap = np.einsum("...lm,lmt->...mt", ct_, p) / st
        br = np.real(np.einsum("...mt,mk->...tk", ar, e))
        bt = np.real(np.einsum("...mt,mk->...tk", at, e))
        bp = np.real(np.einsum("...mt,mk->...tk", ap, 1j * m[:, None] * e))
        T, P = np.meshgrid(theta, phi, indexing="ij")
        sT, cT, sP, cP = np.sin(T), np.cos(T), np.sin(P), np.cos(P)
        rhat = np.stack([sT * cP, sT * sP, cT], axis=-1)
        that = np.stack([cT * cP, cT * sP, -sT], axis=-1)
        phat = np.stack([-sP, cP, np.zeros_like(cP)], axis=-1)
        out: F64 = br[..., None] * rhat + bt[..., None] * that + bp[..., None] * phat
        return out

    def _legendre_cached(self, theta: F64) -> tuple[F64, F64]:
        """``(P̄, dP̄/dz)`` ``(L+1, L+1, t)`` at ``cos θ``, cached for the last θ grid."""
        key = theta.tobytes()
        cached = getattr(self, "_leg_cache", None)
        if cached is not None and cached[0] == key:
            return cached[1], cached[2]
        lm = self.params.l_max
        pd = assoc_legendre_p_all(lm, lm, np.cos(theta), norm=True, diff_n=1)
        p = np.ascontiguousarray(pd[0][:, : lm + 1])
        dp = np.ascontiguousarray(pd[1][:, : lm + 1])
        self._leg_cache = (key, p, dp)
        return p, dp

    def interior_field(
        self,
        source: Callable[[F64], F64],
        points_n: F64,
        R_n_c: F64 | None = None,
    ) -> F64:
        """Field ``(n, 3)`` (T, node frame) inside the shell at ``points_n (n, 3)`` (m, node frame).

        ``source(points (k, 3)) -> B (k, 3)`` gives the free-space field (node frame) of all
        outside sources.  ``R_n_c`` (3, 3): computation frame → node frame; pick it so that no
        evaluation point lies on the computation frame's z axis.
        """
        R = np.eye(3) if R_n_c is None else np.asarray(R_n_c, dtype=np.float64)
        pts, nrm = self.surface_points(R)
        b = source(pts)
        br = np.sum(b * nrm, axis=-1).reshape(self.unit_grid.shape[:2])
        c = self.correction_coefficients(br)
        p_n = np.asarray(points_n, dtype=np.float64).reshape(-1, 3)
        out: F64 = source(p_n) + self.field_at(c, p_n @ R) @ R.T
        return out
