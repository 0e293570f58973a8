"""The refinement's inner loop: a response table's field and Jacobian, component-major.

:mod:`.refine` evaluates one array's field (and its Jacobian) at the 42 sensors three to five
times per frame, and the start grid at 32 (heading, gap) starts.  At a few hundred points every
numpy call costs more than its arithmetic, and a call whose innermost axis is short (the 3
components, the 4 cell corners) costs 3–5× one whose innermost axis is the sensors.  So this
kernel keeps the *sensors last* everywhere ("structure of arrays"): directions come in as
``x, y, z`` of shape ``(n, s)`` (n arrays, s sensors), results go out as ``(3, …, n, s)``.

The table (:class:`.response_model.ResponseModel`) is re-laid out once per model
(:func:`kernel_of`, cached on the model): ``(n_gap · n_theta · W, 3)`` float32 rows of
``(B_x, B_y, B_z)`` with each θ row padded by its φ columns 0 and 1 (``W = n_phi + 2``), so the
four corners of the cell whose first corner has flat index ``i`` are ``i, i + 1, i + W,
i + W + 1`` — no wrap logic, one gather of 16 rows (4 gap nodes × 4 corners) per sensor, turned
component-major for the arithmetic.  Whole rows rather than one gather per component: a frame's
first lookup runs on a table the network has just evicted from the caches, and a row's three
components share a cache line (a third of the lines; measured ≈ 3 % of a cold frame).  That
costs one more copy of the table in memory (7.9 MB for the shipped one).  The start grid reads
the table at its four fixed gaps (interpolated once, :meth:`FitKernel.slices`, 1.6 MB) with each
cell's 4 gaps × 3 components in one row, so one gather per cell corner serves all the grid's
gaps.

Where the time goes (a cold one-array frame, ``bench/bench_localizer.py`` ``cold_split``): the
LM's three field + Jacobian evaluations and its final field evaluation are ≈ 40 % of the
refinement, its bookkeeping ≈ 25 %, the start grid ≈ 12 %.  Each evaluation is ≈ 60 numpy calls
on arrays of 42–2,000 elements, so the cost is the calls, not the arithmetic: fusing them by
broadcasting (the Jacobian's ``Σ D ⊗ E``, the gap and corner weights as one matrix) or laying the
short axes out differently measured no faster here, and is not done.

The interpolant is the one of :meth:`.ResponseModel.lookup` — bilinear in (θ, φ), cubic Hermite in
the gap (:meth:`.ResponseModel._gap_weights`) — with the bilinear sums factored
(``r0 = a + f_φ (b − a)``, ``B = r0 + f_θ (r1 − r0)``: the same numbers to rounding), and its
derivatives as in :meth:`.ResponseModel.lookup_grad`.  ``tests/test_localizer_refine.py`` checks
both against the lookup assembled the long way and against central differences.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.linalg.lapack import dgesv as _gesv

from .response_model import ResponseModel

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


class FitKernel:
    """Component-major lookups on one :class:`.ResponseModel` (module docstring)."""

    def __init__(self, model: ResponseModel) -> None:
        self.model = model
        v = model.values  # (n_gap, n_theta, n_phi, 3) float32
        pad = np.concatenate([v, v[:, :, :2]], axis=2)  # φ columns 0, 1 again after the last
        self.width = model.n_phi + 2
        self.table = np.ascontiguousarray(pad.reshape(-1, 3))  # cell-major, components adjacent
        self.gap_stride = model.n_theta * self.width
        self.corners = np.array([0, 1, self.width, self.width + 1])  # θ0φ0, θ0φ1, θ1φ0, θ1φ1
        self._slices: dict[tuple[float, ...], NDArray[np.float32]] = {}

    # ------------------------------------------------------------------ cells
    def theta(self, z: F64) -> tuple[I64, F64]:
        """θ row and fraction of directions with components ``z`` (any shape; clipped to ±1)."""
        m = self.model
        zc = np.minimum(z, 1.0)
        np.maximum(zc, -1.0, out=zc)
        ut = np.interp(np.arccos(zc), m._theta_rad, m._theta_idx)
        it = ut.astype(np.int64)
        np.minimum(it, m.n_theta - 2, out=it)
        ft: F64 = ut - it
        return it, ft

    def phi(self, x: F64, y: F64) -> tuple[I64, F64]:
        """φ column (0 … n_phi: n_phi is column 0 again, padded) and fraction."""
        m = self.model
        up = np.arctan2(y, x)
        up *= m._inv_dphi
        np.mod(up, m.n_phi, out=up)
        ip = up.astype(np.int64)  # up ≥ 0: truncation is the floor
        fp: F64 = up - ip
        return ip, fp

    def _gather(self, it: I64, ip: I64, gi: I64) -> F64:
        """The 16 values (4 gap nodes ``gi (n, 4)`` × 4 corners) of each point's cell, per
        component: ``(3, n, 4 gap nodes, 4 corners · s)``."""
        n, ns = it.shape
        cell = it * self.width
        cell += ip
        base = (gi * self.gap_stride)[:, :, None] + self.corners  # (n, gap node, corner)
        idx = base[..., None] + cell[:, None, None, :]  # (n, 4, 4, s)
        # one gather of whole (x, y, z) rows (a third of the cache lines of a per-component
        # gather: a frame's first lookup runs on a table the network has just evicted), then
        # component-major for the arithmetic
        out: F64 = self.table.take(idx.ravel(), axis=0).T.reshape(3, n, 4, 4 * ns)
        return out

    # ------------------------------------------------------------------ LM kernel
    def field_jacobian(self, x: F64, y: F64, z: F64, gap: F64, gap_unit: float = 1.0) -> F64:
        """Field and Jacobian ``(3, 5, n, s)`` at unit directions with components ``x, y, z``
        ``(n, s)`` (array frame) and one gap per array ``gap (n,)`` (m): ``[c, q]`` is component c
        (array frame, T) of ``∂B/∂ω_x, ∂B/∂ω_y, ∂B/∂ω_z`` (rad; the array frame turned by
        ``R ← R Exp(ω)``, the sensor fixed), ``∂B/∂gap`` (per ``gap_unit`` m) and ``B``.

        With ``dB/dv = B_θ e_θᵀ + B_φ' e_φᵀ`` (``B_φ' = ∂B/∂φ / sin θ``), ``e_θᵀ[v]× = −e_φᵀ`` and
        ``e_φᵀ[v]× = e_θᵀ``:  ``∂B/∂ω = −[B]× + B_φ' e_θᵀ − B_θ e_φᵀ``."""
        m = self.model
        n, ns = z.shape
        it, ft = self.theta(z)
        ip, fp = self.phi(x, y)
        gi, wg = m._gap_weights(gap, True)  # (n, 4), (n, 2, 4): value, d/dgap
        C = np.matmul(wg, self._gather(it, ip, gi)).reshape(3, n, 2, 4, ns)
        a, b, c, d = C[:, :, :, 0], C[:, :, :, 1], C[:, :, :, 2], C[:, :, :, 3]
        dab = b - a
        dcd = d - c
        fp1 = fp[:, None]
        r0 = fp1 * dab
        r0 += a  # θ0 row, bilinear in φ
        dr = fp1 * dcd
        dr += c  # θ1 row …
        dr -= r0  # … minus θ0 row
        Bv = ft[:, None] * dr
        Bv += r0  # (3, n, 2, s): B, ∂B/∂gap
        B = Bv[:, :, 0]
        st = np.sqrt(np.maximum(1.0 - z * z, 1e-12))
        inv_st = 1.0 / st
        Bt = dr[:, :, 0] * m._inv_dth.take(it)  # ∂B/∂θ
        dab0 = dab[:, :, 0]
        Bp = dcd[:, :, 0] - dab0
        Bp *= ft
        Bp += dab0
        Bp *= m._inv_dphi * inv_st  # ∂B/∂φ / sin θ
        out = np.empty((3, 5, n, ns))
        o0, o1 = out[:, 0], out[:, 1]
        zs = z * inv_st
        np.multiply(Bp, x * zs, out=o0)  # B_φ' e_θ …
        np.multiply(Bp, y * zs, out=o1)
        np.multiply(Bp, -st, out=out[:, 2])
        o0 += Bt * (y * inv_st)  # … − B_θ e_φ, e_φ = (−y, x, 0) / sin θ
        o1 -= Bt * (x * inv_st)
        bx, by, bz = B
        w01, w02, w10, w12, w20, w21 = (
            out[0, 1],
            out[0, 2],
            out[1, 0],
            out[1, 2],
            out[2, 0],
            out[2, 1],
        )
        w01 += bz  # −[B]×
        w02 -= by
        w10 -= bz
        w12 += bx
        w20 += by
        w21 -= bx
        np.multiply(Bv[:, :, 1], gap_unit, out=out[:, 3])
        out[:, 4] = B
        return out

    def field(self, x: F64, y: F64, z: F64, gap: F64) -> F64:
        """Field ``(3, n, s)`` (T, array frame) at directions ``x, y, z (n, s)``, gaps ``(n,)``."""
        m = self.model
        n, ns = z.shape
        it, ft = self.theta(z)
        ip, fp = self.phi(x, y)
        gi, wg = m._gap_weights(gap, False)
        C = np.matmul(wg, self._gather(it, ip, gi)).reshape(3, n, 4, ns)
        return _bilinear(C[:, :, 0], C[:, :, 1], C[:, :, 2], C[:, :, 3], ft, fp)

    # ------------------------------------------------------------------ start grid
    def slices(self, gaps: tuple[float, ...]) -> NDArray[np.float32]:
        """The table at fixed gaps, cell-major ``(n_theta · W, len(gaps) · 3)`` float32: the gap
        interpolation done once (cached) for the start grid, each cell's gaps and components in
        one row (one gather per cell corner reads them all)."""
        if gaps not in self._slices:
            gi, w = self.model._gap_weights(np.asarray(gaps, dtype=np.float64), False)
            per = self.table.reshape(-1, self.gap_stride, 3)  # (gap node, cell, xyz)
            sl = np.einsum("gk,gkpc->pgc", w[:, 0], per[gi]).astype(np.float32)
            self._slices[gaps] = np.ascontiguousarray(sl).reshape(self.gap_stride, -1)
        return self._slices[gaps]

    def start_field(self, it: I64, ft: F64, x: F64, y: F64, gaps: tuple[float, ...]) -> F64:
        """Field ``(h, s, len(gaps), 3)`` (T, array frame) for the start grid: ``s`` sensors with
        θ row/fraction ``it, ft (s,)`` (the same under every heading) seen from ``h`` headings,
        ``x, y (h, s)``, at each of ``gaps`` (:meth:`slices`; bilinear in θ, φ as
        :meth:`.ResponseModel.lookup`)."""
        ip, fp = self.phi(x, y)
        nh, ns = x.shape
        cell = it * self.width
        cell = cell + ip  # (h, s)
        idx = cell[..., None] + self.corners  # (h, s, corner)
        vals = self.slices(gaps).take(idx.ravel(), axis=0).astype(np.float64)
        v = vals.reshape(nh, ns, 4, -1)  # (h, s, corner, gap · xyz)
        out = _bilinear(v[:, :, 0], v[:, :, 1], v[:, :, 2], v[:, :, 3], ft[:, None], fp[..., None])
        return out.reshape(nh, ns, len(gaps), 3)


def _bilinear(a: F64, b: F64, c: F64, d: F64, ft: F64, fp: F64) -> F64:
    """``(1 − f_θ)[(1 − f_φ) a + f_φ b] + f_θ[(1 − f_φ) c + f_φ d]`` (corners θ0φ0, θ0φ1, θ1φ0,
    θ1φ1), factored."""
    r0 = b - a
    r0 *= fp
    r0 += a
    r1 = d - c
    r1 *= fp
    r1 += c
    r1 -= r0
    r1 *= ft
    r1 += r0
    return r1


def kernel_of(model: ResponseModel) -> FitKernel:
    """The model's :class:`FitKernel` (built once, kept on the model)."""
    k: FitKernel | None = model.__dict__.get("_fit_kernel")
    if k is None:
        k = FitKernel(model)
        model.__dict__["_fit_kernel"] = k
    return k


# ---------------------------------------------------------------------- per-array 3 × 3 maths
# Plain Python per row: a frame has one to a dozen arrays, where the dozen numpy calls of the
# vectorised forms cost more than the arithmetic.


def solve_small(A: F64, b: F64) -> F64 | None:
    """``A⁻¹ b`` by LAPACK's gesv (LU, partial pivoting: what ``np.linalg.solve`` calls, without
    its ≈ 9 µs of wrapping), None when ``A`` is singular."""
    _, _, x, info = _gesv(A, b)
    return None if info != 0 else np.asarray(x)


def clip_inplace(x: F64, lim: float) -> None:
    """``x`` clipped to ``[−lim, lim]`` in place (two ufuncs; ``np.clip`` costs 5× here)."""
    np.minimum(x, lim, out=x)
    np.maximum(x, -lim, out=x)


def expm_rows(w: F64) -> F64:
    """Rotation matrices ``(n, 3, 3)`` of rotation vectors ``w (n, 3)`` (Rodrigues,
    ``I + sin θ/θ [w]× + (1 − cos θ)/θ² [w]×²``).

    Plain Python per row: ``n`` is the number of arrays of a frame (≤ 12), where the dozen numpy
    calls of the vectorised form cost more than the arithmetic."""
    out = np.empty((len(w), 3, 3))
    for i, (x, y, z) in enumerate(w.tolist()):
        out[i] = _expm3(x, y, z)
    return out


def _expm3(x: float, y: float, z: float) -> tuple[tuple[float, float, float], ...]:
    """The rotation matrix (3 rows) of one rotation vector (rad), Rodrigues in plain Python."""
    th = math.sqrt(x * x + y * y + z * z)
    if th < 1e-8:
        a, b = 1.0, 0.5
    else:
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / (th * th)
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    return (
        (1.0 - b * (yy + zz), b * xy - a * z, b * xz + a * y),
        (b * xy + a * z, 1.0 - b * (xx + zz), b * yz - a * x),
        (b * xz - a * y, b * yz + a * x, 1.0 - b * (xx + yy)),
    )


def vehicle_rows(p: F64, heading: F64) -> F64:
    """``R_n_v (k, 3, 3)`` of arrays at unit vectors ``p (k, 3)`` with headings ``(k,)`` rad:
    x = cos ψ n + sin ψ e, y = p × x = sin ψ n − cos ψ e, z = p (:func:`basis_rows`); plain
    Python per row, as :func:`expm_rows`."""
    rows = []
    hs = np.asarray(heading, dtype=np.float64)
    for (x, y, z), h in zip(p.tolist(), hs.tolist(), strict=True):
        if abs(z) > 1.0 - 1e-12:  # a pole: the reference turns to x
            n, e = basis_ref_rows(p)
            cv, sv = np.cos(hs)[:, None], np.sin(hs)[:, None]
            R = np.empty((len(p), 3, 3))
            R[:, :, 0] = cv * n + sv * e
            R[:, :, 1] = sv * n - cv * e
            R[:, :, 2] = p
            return R
        nx, ny, nz = -z * x, -z * y, 1.0 - z * z
        inv = 1.0 / math.sqrt(nx * nx + ny * ny + nz * nz)
        nx, ny, nz, ex, ey = nx * inv, ny * inv, nz * inv, -y * inv, x * inv
        c, s = math.cos(h), math.sin(h)
        rows.append(
            (
                (c * nx + s * ex, s * nx - c * ex, x),
                (c * ny + s * ey, s * ny - c * ey, y),
                (c * nz, s * nz, z),
            )
        )
    return np.array(rows).reshape(len(p), 3, 3)


def heading_rows(p: F64, x: F64) -> F64:
    """Heading (rad, ``(k,)``) of vehicle x axes ``x (k, 3)`` at ``p (k, 3)``
    (:func:`~freesn_agent.frames.heading_of` with :func:`basis_rows`): ``atan2(x · e, x · n)``,
    plain Python per row (east is ``(−p_y, p_x, 0)/|·|``, north ``(−p_z p_x, −p_z p_y,
    1 − p_z²)/|·|``, the same norm)."""
    out = []
    for (px, py, pz), (xx, xy, xz) in zip(p.tolist(), x.tolist(), strict=True):
        if abs(pz) > 1.0 - 1e-12:  # a pole: the reference turns to x
            n, e = basis_ref_rows(p)
            vec: F64 = np.arctan2((x * e).sum(axis=1), (x * n).sum(axis=1))
            return vec
        # the common factor 1/|·| of n and e cancels in atan2
        out.append(math.atan2(xy * px - xx * py, xz * (1.0 - pz * pz) - pz * (xx * px + xy * py)))
    return np.array(out)


def frame_rows(p: F64) -> F64:
    """``[n e p] (k, 3, 3)``: the columns north, east (:func:`basis_rows`) and ``p`` of unit
    vectors ``p (k, 3)``, plain Python per row."""
    rows = []
    for x, y, z in p.tolist():
        if abs(z) > 1.0 - 1e-12:
            n, e = basis_ref_rows(p)
            out: F64 = np.stack([n, e, p], axis=2)
            return out
        nx, ny, nz = -z * x, -z * y, 1.0 - z * z
        inv = 1.0 / math.sqrt(nx * nx + ny * ny + nz * nz)
        rows.append(((nx * inv, -y * inv, x), (ny * inv, x * inv, y), (nz * inv, 0.0, z)))
    return np.array(rows)


def rotate_step(R: F64, w: tuple[float, float, float]) -> F64:
    """``R Exp(w)`` for one rotation ``R (1, 3, 3)`` and a rotation vector ``w`` (rad):
    :func:`expm_rows` and the product in plain Python (the LM's step for one array)."""
    (e00, e01, e02), (e10, e11, e12), (e20, e21, e22) = _expm3(*w)
    rows = []
    for r0, r1, r2 in R[0].tolist():
        rows.append(
            (
                r0 * e00 + r1 * e10 + r2 * e20,
                r0 * e01 + r1 * e11 + r2 * e21,
                r0 * e02 + r1 * e12 + r2 * e22,
            )
        )
    return np.array([rows])


def basis_rows(p: F64) -> tuple[F64, F64]:
    """:func:`~freesn_agent.frames.tangent_basis` of unit vectors ``p (k, 3)`` (north, east).

    Away from the poles north is ``(z − p_z p)/|·|`` and east ``n × p = (z × p)/|·|``
    ``= (−p_y, p_x, 0)/|·|``; at a pole the reference is x (:func:`basis_ref_rows`).  Plain Python
    per row, as :func:`expm_rows`."""
    n, e = np.empty_like(p), np.zeros_like(p)
    for i, (x, y, z) in enumerate(p.tolist()):
        if abs(z) > 1.0 - 1e-12:
            return basis_ref_rows(p)
        nx, ny, nz = -z * x, -z * y, 1.0 - z * z
        inv = 1.0 / math.sqrt(nx * nx + ny * ny + nz * nz)
        n[i] = (nx * inv, ny * inv, nz * inv)
        e[i, 0], e[i, 1] = -y * inv, x * inv
    return n, e


def basis_ref_rows(p: F64) -> tuple[F64, F64]:
    """:func:`basis_rows` with a reference vector per row (z, or x at a pole)."""
    polar = np.abs(p[:, 2]) > 1.0 - 1e-12
    ref = np.zeros_like(p)
    ref[:, 2] = 1.0
    ref[polar] = (1.0, 0.0, 0.0)
    n = ref - (p * ref).sum(axis=1, keepdims=True) * p
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    e = np.empty_like(p)  # n × p
    e[:, 0] = n[:, 1] * p[:, 2] - n[:, 2] * p[:, 1]
    e[:, 1] = n[:, 2] * p[:, 0] - n[:, 0] * p[:, 2]
    e[:, 2] = n[:, 0] * p[:, 1] - n[:, 1] * p[:, 0]
    return n, e
