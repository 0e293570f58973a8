"""Physics refinement after the network: per-detection Levenberg–Marquardt on a response model.

The GCN (paper Sec. III-B, Eq. 1–6) gives the number of arrays and where they are to ≈ 0.5–1.5°;
a fit of the field model to the 42 readings can do better *when the model holds*.  For each frame
:meth:`Refiner.refine` takes the detections as they leave NMS and

1. **starts** each array at the network's ``p_n`` with the heading ψ and gap g (magnets to shell)
   of the best of a small grid (:attr:`RefineSettings.headings` headings over 180° — the nominal
   array's field is symmetric under a half turn; 360° for a calibrated, asymmetric table — times
   :attr:`RefineSettings.gaps_mm`), judged on the sensors within
   :attr:`RefineSettings.near_deg` of the detection;
2. **fits** all arrays of the frame jointly — per array its rotation (which moves ``p_n`` and ψ)
   and g, plus a uniform background field (Earth's field through the shell, residual offsets) —
   by Levenberg–Marquardt with the analytic Jacobian of the table's interpolant, on the readings
   in the sensor frames, each axis weighted by ``σ² = σ_noise² + σ_offset² + (ε·|B̂_m|)²``: white
   noise, the residual offset after calibration and a relative model error ε (sensor gain 1 %,
   misalignment 0.5°, the strut's manufacturing variation; :class:`RefineSettings`), with Huber
   weights (knee 3σ) against stuck sensors; dead and clipped axes are left out.  With several
   arrays, an array whose fit stays poor is started again on the readings minus the others'
   fitted fields; an asymmetric (calibrated) array is also fitted from ψ + π, the better kept;
3. **checks** each array: the RMS of the normalised residuals (each capped at 10σ) on its near
   sensors must stay below :attr:`RefineSettings.max_rms` and the fit must stay within
   :attr:`RefineSettings.max_move_deg` of the network's answer (and inside the table's gap range);
   otherwise the network's ``p_n`` is kept — the model does not hold there (a shell that saturates
   differently, an array knocked out of its holder, an uncalibrated sensor offset …).

On a frame stream (``warm_deg > 0``, the agent's setting) a detection within ``warm_deg`` of the
previous frame's accepted fit starts from it, without the grid, for ``warm_iter`` iterations; when
the same arrays were all accepted in the previous frame and have moved less than 0.5° since their
Jacobian was computed, a single Gauss–Newton step with that Jacobian (one table lookup, no
derivatives) serves instead, for up to ``chord_frames`` frames.

The threshold ``max_rms`` in the shipped ``models/response.npz`` was chosen by the lab on a
selection set of its own (``freesn_lab.localizer.response_file``: the 99th percentile of the
residual on in-model frames; the evaluation never uses that set).  The response model is data
(:class:`~.response_model.ResponseModel`); the agent imports no simulator.  Cost per frame:
``bench/bench_localizer.py`` (``pipeline_refined``; ``cold_split`` splits the start grid from the
iterations).  At one to a few arrays a frame is a few hundred numpy calls on arrays of ~100
elements, so the inner loop is written for the call count: one fused field + Jacobian kernel
(:meth:`.ResponseModel.field_jacobian`), ``take`` for gathers, LAPACK's gesv without numpy's
wrapper, plain Python for the per-array 3 × 3 maths (:func:`_basis`, :func:`_expm`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.linalg.lapack import dgesv as _gesv

from ..frames import frames
from ..grid import grid
from .postprocess import Detections
from .response_model import ResponseModel

F64 = NDArray[np.float64]
B64 = NDArray[np.bool_]

#: normalised residuals are capped here in the acceptance statistic: one stuck sensor near an
#: array must not reject a fit that many sensors confirm
_CAP = 10.0


@dataclass(frozen=True)
class RefineSettings:
    """Noise model, start grid and acceptance test of the refinement (module docstring)."""

    noise_xy: float = 1.5e-6  # T, MLX90393 white noise per axis (freesn_sim SensorParams)
    noise_z: float = 2.5e-6  # T
    offset_sigma: float = 10e-6  # T per axis: residual offset after calibration (Earth's turn)
    rel_error: float = 0.02  # ε: gain 1 %, misalignment 0.5°, strut variation
    clip: float = 0.048  # T: axes at or beyond this read the MLX90393's limit, left out
    huber: float = 3.0  # robust weight knee, in σ
    max_iter: int = 3  # LM iterations for one array …
    iter_per_array: int = 1  # … plus this many per further array of the frame
    headings: int = 8  # start grid over 180° (fold tables) or 16 over 360° (unfolded)
    gaps_mm: tuple[float, ...] = (0.0, 1.0, 2.5, 4.5)
    near_deg: float = 45.0  # sensors judging one array's start and fit
    restart_rms: float = 2.5  # several arrays: start again an array whose fit is worse than this
    max_rms: float = 3.0  # accept a fit when the normalised residual RMS near it is below this
    max_move_deg: float = 3.0  # … and it moved less than this from the network's answer
    warm_deg: float = 0.0  # > 0: start from the previous frame's fit within this (tracking)
    warm_iter: int = 1  # LM iterations from a warm start …
    chord_frames: int = 10  # … then up to this many frames of one chord step each (its Jacobian)

    @classmethod
    def from_meta(cls, meta: dict[str, Any]) -> RefineSettings:
        """Settings recorded in a response file's ``meta["refine"]`` (defaults elsewhere)."""
        d = meta.get("refine", {}) if isinstance(meta, dict) else {}
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        if "gaps_mm" in known:
            known["gaps_mm"] = tuple(float(g) for g in known["gaps_mm"])
        return cls(**known)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["gaps_mm"] = list(self.gaps_mm)
        return out


#: the start grid: headings, gap index and gap per start, [n e p] → R_n_v per start, gaps (m)
_Grid = tuple[F64, NDArray[np.int64], F64, F64, tuple[float, ...]]


@dataclass
class Fit:
    """Result of :meth:`Refiner.fit` for ``k`` arrays."""

    p_n: F64  # (k, 3)
    heading: F64  # (k,) rad
    gap: F64  # (k,) m
    background: F64  # (3,) T node frame
    rms_near: F64  # (k,) normalised residual RMS on each array's near sensors
    cost: float  # robust cost of the whole frame
    iterations: int
    ok: B64 = field(default_factory=lambda: np.zeros(0, dtype=bool))  # (k,) passed the test
    # the Jacobian (not normalised) of the usable axes ``jac_rows`` at positions ``jac_p``, kept
    # for the next frame's warm step (:meth:`Refiner.refine`), and how many frames it served
    jac: F64 | None = None
    jac_rows: NDArray[np.int64] | None = None
    jac_p: F64 | None = None
    jac_age: int = 0
    R: F64 | None = None  # (k, 3, 3) R_n_v of the arrays (else rebuilt from p_n and heading)
    pred: F64 | None = None  # (42, 3) T sensor frames: the fitted field, background included


def _solve(A: F64, b: F64) -> F64 | None:
    """``A⁻¹ b`` by LAPACK's gesv (LU, partial pivoting: what ``np.linalg.solve`` calls, without
    its ≈ 9 µs of wrapping), None when ``A`` is singular."""
    _, _, x, info = _gesv(A, b)
    return None if info != 0 else np.asarray(x)


def _clip(x: F64, lim: float) -> None:
    """``x`` clipped to ``[−lim, lim]`` in place (two ufuncs; ``np.clip`` costs 5× here)."""
    np.minimum(x, lim, out=x)
    np.maximum(x, -lim, out=x)


def _expm(w: F64) -> F64:
    """Rotation matrices ``(n, 3, 3)`` of rotation vectors ``w (n, 3)`` (Rodrigues,
    ``I + sin θ/θ [w]× + (1 − cos θ)/θ² [w]×²``).

    Plain Python per row: ``n`` is the number of arrays of a frame (≤ 12), where the dozen numpy
    calls of the vectorised form cost more than the arithmetic."""
    out = np.empty((len(w), 3, 3))
    for i, (x, y, z) in enumerate(w.tolist()):
        th = math.sqrt(x * x + y * y + z * z)
        if th < 1e-8:
            a, b = 1.0, 0.5
        else:
            a, b = math.sin(th) / th, (1.0 - math.cos(th)) / (th * th)
        xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
        out[i] = (
            (1.0 - b * (yy + zz), b * xy - a * z, b * xz + a * y),
            (b * xy + a * z, 1.0 - b * (xx + zz), b * yz - a * x),
            (b * xz - a * y, b * yz + a * x, 1.0 - b * (xx + yy)),
        )
    return out


def _rot(fit: Fit) -> F64:
    """``R_n_v (k, 3, 3)`` of a fit's arrays."""
    if fit.R is not None:
        return fit.R
    n, e = _basis(fit.p_n)
    c, s = np.cos(fit.heading)[:, None], np.sin(fit.heading)[:, None]
    R = np.empty((len(fit.p_n), 3, 3))
    R[:, :, 0] = c * n + s * e
    R[:, :, 1] = s * n - c * e
    R[:, :, 2] = fit.p_n
    return R


def _heading(p: F64, x: F64) -> F64:
    """Heading (rad, ``(k,)``) of vehicle x axes ``x (k, 3)`` at ``p (k, 3)``
    (:func:`~freesn_agent.frames.heading_of` with :func:`_basis`)."""
    n, e = _basis(p)
    out: F64 = np.arctan2((x * e).sum(axis=1), (x * n).sum(axis=1))
    return out


def _basis(p: F64) -> tuple[F64, F64]:
    """:func:`~freesn_agent.frames.tangent_basis` of unit vectors ``p (k, 3)`` (north, east).

    Away from the poles north is ``(z − p_z p)/|·|`` and east ``n × p = (z × p)/|·|``
    ``= (−p_y, p_x, 0)/|·|``; at a pole the reference is x (:func:`_basis_ref`).  Plain Python
    per row, as :func:`_expm`."""
    n, e = np.empty_like(p), np.zeros_like(p)
    for i, (x, y, z) in enumerate(p.tolist()):
        if abs(z) > 1.0 - 1e-12:
            return _basis_ref(p)
        nx, ny, nz = -z * x, -z * y, 1.0 - z * z
        inv = 1.0 / math.sqrt(nx * nx + ny * ny + nz * nz)
        n[i] = (nx * inv, ny * inv, nz * inv)
        e[i, 0], e[i, 1] = -y * inv, x * inv
    return n, e


def _basis_ref(p: F64) -> tuple[F64, F64]:
    """:func:`_basis` with a reference vector per row (z, or x at a pole)."""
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


def _groups(models: Sequence[ResponseModel]) -> list[tuple[ResponseModel, B64]]:
    """Arrays sharing a response model: ``[(model, mask)]``."""
    ids = [id(m) for m in models]
    if all(i == ids[0] for i in ids):
        return [(models[0], np.ones(len(ids), dtype=bool))]
    out = []
    for i in dict.fromkeys(ids):
        sel = np.array([j == i for j in ids])
        out.append((models[ids.index(i)], sel))
    return out


class Refiner:
    """Refinement stage for :class:`~.model.Localizer` (``refiner=``; module docstring).

    ``model`` is the response model used for every detection unless :meth:`refine` is given a
    model per detection (a strut whose response was calibrated, identified by the decoder).
    """

    def __init__(self, model: ResponseModel, settings: RefineSettings | None = None) -> None:
        self.model = model
        self.settings = settings or RefineSettings.from_meta(model.meta)
        self.sites = grid().sites  # (42, 3)
        self.R_n_m = frames().R_n_m  # (42, 3, 3)
        self.R_m_n = np.ascontiguousarray(np.transpose(self.R_n_m, (0, 2, 1)))
        s = self.settings
        self._noise = np.array([s.noise_xy, s.noise_xy, s.noise_z]) ** 2 + s.offset_sigma**2
        self._noise_flat = np.tile(self._noise, 42)  # (126,) per sensor axis
        self._cos_near = math.cos(math.radians(s.near_deg))
        self._e2_cap = (10.0 * s.huber) ** 2
        self._grids: dict[bool, _Grid] = {}
        self.last: Fit | None = None  # diagnostics of the last refine() call
        self._prev: Fit | None = None  # accepted fits of the last call (warm starts)
        self._prev_models: list[int] = []  # id() of their response models

    # ------------------------------------------------------------------ model
    def _models(self, models: Sequence[ResponseModel | None] | None, k: int) -> list[ResponseModel]:
        if models is None:
            return [self.model] * k
        return [m if m is not None else self.model for m in models]

    def _field(
        self,
        R: F64,
        gap: F64,
        models: Sequence[ResponseModel],
        sensors: NDArray[np.int64] | None = None,
    ) -> F64:
        """Node-frame field ``(n, s, 3)`` of ``n`` arrays with rotations ``R (n, 3, 3)`` (R_n_v)
        at the sensors ``sensors`` (default all 42)."""
        sites = self.sites if sensors is None else self.sites[sensors]
        v = np.matmul(sites, R)  # (n, s, 3): Rᵀ s, sensor directions in each array frame
        groups = _groups(models)
        if len(groups) == 1:
            bv = groups[0][0]._eval(v, gap, False)[0]
        else:
            bv = np.empty(v.shape)
            for mdl, sel in groups:
                bv[sel] = mdl._eval(v[sel], gap[sel], False)[0]
        out: F64 = np.matmul(bv, np.transpose(R, (0, 2, 1)))  # R bv
        return out

    def _field_grad(self, R: F64, gap: F64, models: Sequence[ResponseModel]) -> tuple[F64, F64]:
        """Sensor-frame field ``(n, 42, 3)`` of each array and its Jacobian ``(n, 42, 3, 4)``
        with respect to ``(ω_x, ω_y, ω_z, gap mm)``, ``R ← R Exp(ω)`` (rotation in the array
        frame: ω_x, ω_y tilt p_n towards −y_V / +x_V, ω_z turns the heading;
        :meth:`.ResponseModel.field_jacobian`)."""
        v = np.matmul(self.sites, R)  # (n, 42, 3)
        groups = _groups(models)
        if len(groups) == 1:
            M = groups[0][0].field_jacobian(v, gap, 1e-3)  # (n, 42, 3, 5), gap per mm
        else:
            M = np.empty((len(R), 42, 3, 5))
            for mdl, sel in groups:
                M[sel] = mdl.field_jacobian(v[sel], gap[sel], 1e-3)
        Q = np.matmul(self.R_m_n[None], R[:, None])  # (n, 42, 3, 3): array frame -> sensor m
        QM = np.matmul(Q, M)
        return QM[..., 4], QM[..., :4]

    def field_and_jacobian(
        self, p: F64, heading: F64, gap: F64, models: Sequence[ResponseModel | None] | None = None
    ) -> tuple[F64, F64]:
        """Sensor-frame field ``(k, 42, 3)`` of ``k`` arrays at ``(p, heading, gap)`` and its
        Jacobian ``(k, 42, 3, 4)`` with respect to (rotation about the array's x, y, z axes in
        rad — x and y move ``p_n`` on the sphere —, gap in mm)."""
        fit = Fit(
            p, np.asarray(heading, float), np.asarray(gap, float), np.zeros(3), p[:, 0], 0.0, 0
        )
        return self._field_grad(_rot(fit), fit.gap, self._models(models, len(p)))

    # ------------------------------------------------------------------ fit
    def _start(
        self, meas: F64, use: B64, p0: F64, models: Sequence[ResponseModel]
    ) -> tuple[F64, F64]:
        """Best (heading, gap) per array on the start grid, judged on its near sensors."""
        s = self.settings
        H, K, G, M, gaps = self._grid(all(m.fold for m in models))
        n_, e_ = _basis(p0)
        F = np.stack([n_, e_, p0], axis=2)  # (k, 3, 3) columns north, east, p
        out_h, out_g = np.empty(len(p0)), np.empty(len(p0))
        for j, p in enumerate(p0):
            near = np.flatnonzero((self.sites @ p) > self._cos_near)
            R = np.matmul(F[j], M)  # vehicle_matrix(p, H): x = c n + s e, y = p × x
            v = np.matmul(self.sites.take(near, axis=0), R)  # (c, s, 3) sensor directions
            bv = models[j].lookup_slices(v, K, gaps)  # (c, s, 3) array frames
            f = np.matmul(bv, np.transpose(R, (0, 2, 1)))  # (c, s, 3) node frame
            fs = np.matmul(self.R_m_n.take(near, axis=0), f[..., None])[..., 0]
            sig2 = self._noise + (s.rel_error**2) * (fs * fs).sum(-1, keepdims=True)
            e2 = np.minimum((fs - meas.take(near, axis=0)) ** 2 / sig2, self._e2_cap)  # robust
            best = int(np.argmin((e2 * use.take(near, axis=0)).sum(axis=(1, 2))))
            out_h[j], out_g[j] = H[best], G[best]
        return out_h, out_g

    def _grid(self, symmetric: bool) -> _Grid:
        """The start grid (cached): headings ``H``, gap index ``K`` and gap ``G`` (m) per start,
        ``M (starts, 3, 3)`` with ``[n e p] M = R_n_v`` (x = cos H n + sin H e, y = p × x) and
        the gaps (m) — over 180° for a symmetric table."""
        if symmetric not in self._grids:
            s = self.settings
            nh = s.headings if symmetric else 2 * s.headings
            hs = np.arange(nh) * ((math.pi if symmetric else 2.0 * math.pi) / nh)
            gaps = tuple(g * 1e-3 for g in s.gaps_mm)
            gs = np.asarray(gaps)
            H = np.repeat(hs, len(gs))
            K = np.tile(np.arange(len(gs)), nh)  # start gaps: the table sliced there once
            M = np.zeros((len(H), 3, 3))
            M[:, 0, 0] = np.cos(H)
            M[:, 1, 1] = -np.cos(H)
            M[:, 1, 0] = M[:, 0, 1] = np.sin(H)
            M[:, 2, 2] = 1.0
            self._grids[symmetric] = (H, K, gs[K], M, gaps)
        return self._grids[symmetric]

    def fit(
        self,
        readings: F64,
        alive: B64,
        p0: F64,
        models: Sequence[ResponseModel | None] | None = None,
        heading0: F64 | None = None,
        gap0: F64 | None = None,
        max_iter: int | None = None,
    ) -> Fit:
        """Fit ``k`` arrays to ``readings (42, 3)`` (T, sensor frames) from positions ``p0 (k, 3)``.

        ``alive (42,)`` marks usable sensors.  Without ``heading0``/``gap0`` the start comes from
        the grid (module docstring).  ``models[i]`` is array i's response (default the
        refiner's).  Levenberg–Marquardt with the analytic Jacobian of the table interpolant."""
        s = self.settings
        k = len(p0)
        mods = self._models(models, k)
        fin = np.isfinite(readings)
        meas = np.where(fin, readings, 0.0)
        use = fin & alive[:, None] & (np.abs(meas) < s.clip)
        p0 = p0 / np.linalg.norm(p0, axis=1, keepdims=True)
        n_iter = max_iter if max_iter is not None else s.max_iter + s.iter_per_array * (k - 1)
        if heading0 is not None and gap0 is not None:
            return self._lm(
                meas, use, p0, np.asarray(heading0, float), np.asarray(gap0, float), mods, n_iter
            )
        h0, g0 = self._start(meas, use, p0, mods)
        heading0 = h0 if heading0 is None else np.asarray(heading0, dtype=np.float64)
        gap0 = g0 if gap0 is None else np.asarray(gap0, dtype=np.float64)
        fit = self._lm(meas, use, p0, heading0, gap0, mods, n_iter)
        bad = fit.rms_near > s.restart_rms
        if k > 1 and bad.any():
            # a start spoiled by a neighbour's field: start those arrays again on the readings
            # minus the other arrays' fitted fields, then fit everything again
            others = self._field(_rot(fit), fit.gap, mods)  # (k, 42, 3) node frame
            for j in np.flatnonzero(bad):
                rest = others.sum(axis=0) - others[j] + self._bg(fit.background)
                clean = meas - np.matmul(self.R_m_n, rest[..., None])[..., 0]
                hj, gj = self._start(clean, use, fit.p_n[j : j + 1], [mods[j]])
                fit.heading[j], fit.gap[j] = hj[0], gj[0]
            again = self._lm(meas, use, fit.p_n, fit.heading, fit.gap, mods, n_iter)
            if again.cost < fit.cost:
                fit = again
        # an asymmetric (calibrated) array's field is nearly symmetric under a half turn: the
        # start grid cannot tell ψ from ψ + π at the network's position — try the other branch
        # of each such array (the others held at their fit) and keep it if the frame fits better
        for ja in [i for i, m in enumerate(mods) if not m.fold]:
            h = fit.heading.copy()
            h[ja] += np.pi
            alt = self._lm(meas, use, fit.p_n, h, fit.gap, mods, n_iter)
            if alt.cost < fit.cost:
                fit = alt
        return fit

    def _bg(self, u: F64) -> F64:
        return np.broadcast_to(u, (42, 3))

    def _lm(
        self,
        meas: F64,
        use: B64,
        p0: F64,
        heading0: F64,
        gap0: F64,
        mods: Sequence[ResponseModel],
        n_iter: int,
    ) -> Fit:
        """Levenberg–Marquardt from ``(p0, heading0, gap0)`` (see :meth:`fit`)."""
        s = self.settings
        k = len(p0)
        gmax = min(m.gap_max for m in mods)
        n_, e_ = _basis(p0)
        c, sh = np.cos(heading0)[:, None], np.sin(heading0)[:, None]
        R = np.empty((k, 3, 3))
        R[:, :, 0] = c * n_ + sh * e_
        R[:, :, 1] = sh * n_ - c * e_
        R[:, :, 2] = p0
        gap = np.clip(np.asarray(gap0, dtype=np.float64), 0.0, gmax)
        u = np.zeros(3)
        rows = np.flatnonzero(use.ravel())
        sens = rows // 3
        meas_r = meas.ravel()[rows]
        noise_r = self._noise_flat.take(rows)
        Rmn = self.R_m_n.reshape(126, 3)
        Jr0 = np.zeros((len(rows), 4 * k + 3))
        Jr0[:, 4 * k :] = Rmn.take(rows, axis=0)  # ∂b_s/∂u
        eps2, c_h = s.rel_error**2, s.huber
        lam = 1e-3
        best: tuple[Any, ...] | None = None  # cost, R, gap, u, J, r, w, J not normalised, pred
        it = 0
        final = False  # the last evaluation needs no Jacobian
        for it in range(1, n_iter + 2):
            final = final or it > n_iter
            if final:
                f = self._field(R, gap, mods)  # node frame
                bs = np.matmul(self.R_m_n, f.sum(axis=0)[..., None])[None, ..., 0]
            else:
                bs, Jb = self._field_grad(R, gap, mods)
            pred = bs.sum(axis=0).ravel() + Rmn @ u  # (126,)
            mag2 = (pred * pred).reshape(42, 3).sum(axis=1)
            sig = np.sqrt(noise_r + eps2 * mag2.take(sens))
            r = (pred.take(rows) - meas_r) / sig
            a = np.abs(r)
            ex = np.maximum(a - c_h, 0.0)  # Huber: r² inside the knee, 2c|r| − c² beyond
            cost = float(r @ r - ex @ ex)
            if best is not None and cost > best[0]:  # rejected: back to the best, more damping
                lam *= 4.0
                cost, R, gap, u, J, r, w, _, _ = best
                if final:
                    break
            elif final:
                assert best is not None  # the first evaluation is never the final one
                best = (cost, R, gap, u, best[4], r, np.ones_like(r), best[7], pred)
                break
            else:
                lam = max(lam / 3.0, 1e-7)
                w = c_h / np.maximum(a, c_h)  # Huber weights: 1 inside the knee, c/|r| beyond
                Jr = Jr0.copy()  # (n_obs, 4k + 3): per array (ω, gap mm), then u
                Jr[:, : 4 * k] = np.transpose(Jb, (1, 2, 0, 3)).reshape(126, 4 * k).take(rows, 0)
                J = Jr / sig[:, None]
                best = (cost, R, gap, u, J, r, w, Jr, pred)
            JW = J * w[:, None]
            A = J.T @ JW
            Ad = A.reshape(-1)[:: len(A) + 1]  # the diagonal (a view)
            Ad *= 1.0 + lam
            Ad += 1e-9
            delta = _solve(A, -(JW.T @ r))
            if delta is None:
                break
            dx = delta[: 4 * k].reshape(k, 4)
            _clip(dx[:, :3], 0.05)  # ≤ 3° per step
            adx = np.abs(dx)
            if adx[:, :2].max() < 1e-4 and adx[:, 2].max() < 1e-3:
                final = True  # converged to < 0.006°: one last look at the (tiny) step
            R = np.matmul(best[1], _expm(dx[:, :3]))
            gap = np.minimum(np.maximum(best[2] + dx[:, 3] * 1e-3, 0.0), gmax)
            u = best[3] + delta[4 * k :]
        assert best is not None
        cost, R, gap, u, _J, r, _w, Jr, pred = best
        p = R[:, :, 2].copy()
        fit = Fit(p, _heading(p, R[:, :, 0]), gap, u, self._rms_near(p, r, sens, use), cost, it)
        fit.jac, fit.jac_rows, fit.jac_p, fit.R, fit.pred = Jr, rows, p, R, pred.reshape(42, 3)
        return fit

    def _rms_near(self, p: F64, r: F64, sens: NDArray[np.int64], use: B64) -> F64:
        """Per array: RMS of the (capped) normalised residuals ``r`` on its near sensors."""
        res2 = np.bincount(sens, np.minimum(r * r, _CAP * _CAP), 42)
        near = (p @ self.sites.T) > self._cos_near
        out: F64 = np.sqrt((near @ res2) / np.maximum(near @ use.sum(axis=1), 1))
        return out

    def _chord(self, meas: F64, use: B64, prev: Fit, mods: Sequence[ResponseModel]) -> Fit | None:
        """One Gauss–Newton step from the previous frame's fit with its Jacobian (a chord step:
        one table lookup, no derivatives); None when that Jacobian cannot serve (other axes)."""
        rows = np.flatnonzero(use.ravel())
        if prev.jac is None or prev.jac_rows is None or not np.array_equal(rows, prev.jac_rows):
            return None
        s = self.settings
        k = len(prev.p_n)
        R = _rot(prev)
        f = self._field(R, prev.gap, mods)
        Rmn = self.R_m_n.reshape(126, 3)
        pred = np.matmul(self.R_m_n, f.sum(axis=0)[..., None]).ravel() + Rmn @ prev.background
        sens = rows // 3
        mag2 = (pred.reshape(42, 3) ** 2).sum(axis=1)
        noise_r = self._noise_flat.take(rows)
        sig = np.sqrt(noise_r + s.rel_error**2 * mag2[sens])
        r = (pred[rows] - meas.ravel()[rows]) / sig
        a = np.abs(r)
        w = s.huber / np.maximum(a, s.huber)
        J = prev.jac / sig[:, None]
        JW = J * w[:, None]
        A = J.T @ JW
        A[np.diag_indices_from(A)] *= 1.0 + 1e-3
        delta = _solve(A, -(JW.T @ r))
        if delta is None:
            return None
        dx = delta[: 4 * k].reshape(k, 4)
        np.clip(dx[:, :3], -0.05, 0.05, out=dx[:, :3])
        R = np.matmul(R, _expm(dx[:, :3]))
        gap = np.clip(prev.gap + dx[:, 3] * 1e-3, 0.0, min(m.gap_max for m in mods))
        r_new = r + J @ delta  # the linearised residual after the step
        p = R[:, :, 2].copy()
        an = np.abs(r_new)
        cost = float(np.sum(np.where(an > s.huber, 2 * s.huber * an - s.huber**2, r_new * r_new)))
        fit = Fit(
            p,
            _heading(p, R[:, :, 0]),
            gap,
            prev.background + delta[4 * k :],
            self._rms_near(p, r_new, sens, use),
            cost,
            0,
        )
        fit.jac, fit.jac_rows, fit.jac_p, fit.jac_age = prev.jac, rows, prev.jac_p, prev.jac_age + 1
        fit.R = R
        return fit

    def accept(self, fit: Fit, p_net: F64) -> B64:
        """Per array: does the fit hold (residual, move, gap range; module docstring)?"""
        s = self.settings
        move = np.degrees(np.arccos(np.clip(np.sum(fit.p_n * p_net, axis=1), -1.0, 1.0)))
        gmax = self.model.gap_max
        ok: B64 = (
            np.isfinite(fit.rms_near)
            & (fit.rms_near <= s.max_rms)
            & (move <= s.max_move_deg)
            & (fit.gap < gmax - 1e-4)
        )
        return ok

    def refine(
        self,
        readings: F64,
        alive: B64,
        det: Detections,
        models: Sequence[ResponseModel | None] | None = None,
    ) -> Detections:
        """Detections with each ``p_n`` refined where the fit holds (module docstring).

        ``readings (42, 3)`` T sensor frames (NaN = no value), ``alive (42,)`` the sensors the
        network used; ``models`` optionally one response per detection (None = the default).
        With ``settings.warm_deg > 0`` a detection within that angle of one of the previous
        call's accepted fits starts from it (heading, gap, position) with ``warm_iter``
        iterations and no start grid — for a node's frame stream (use one refiner per node)."""
        if len(det) == 0:
            self._prev = None
            return det
        r = np.asarray(readings, dtype=np.float64)
        s = self.settings
        fit = None
        prev = self._prev
        mods = self._models(models, len(det))
        if s.warm_deg > 0.0 and prev is not None:
            cosang = det.p_n @ prev.p_n.T  # (n, m)
            j = np.argmax(cosang, axis=1)
            near = cosang[np.arange(len(det)), j] >= math.cos(math.radians(s.warm_deg))
            # a warm start only with the model each array had (a table that changed — a track
            # just identified — may flip the heading by π: start that frame from the grid)
            same_models = [id(m) for m in mods] == [self._prev_models[q] for q in j.tolist()]
            if near.all() and same_models and len(set(j.tolist())) == len(j):
                same = len(j) == len(prev.p_n) and bool(np.all(j == np.arange(len(j))))
                if same and prev.jac is not None and prev.jac_p is not None:
                    drift = float(np.min(np.sum(prev.p_n * prev.jac_p, axis=1)))
                    if prev.jac_age < s.chord_frames and drift > math.cos(math.radians(0.5)):
                        fin = np.isfinite(r)
                        meas = np.where(fin, r, 0.0)
                        use = fin & alive[:, None] & (np.abs(meas) < s.clip)
                        fit = self._chord(meas, use, prev, mods)
                if fit is None:
                    fit = self.fit(
                        r, alive, prev.p_n[j], mods, prev.heading[j], prev.gap[j], s.warm_iter
                    )
        if fit is None:
            fit = self.fit(r, alive, det.p_n, mods)
        fit.ok = self.accept(fit, det.p_n)
        self.last = fit
        self._prev = _subset(fit, fit.ok) if fit.ok.any() else None
        self._prev_models = [id(m) for m, ok in zip(mods, fit.ok, strict=True) if ok]
        p = np.where(fit.ok[:, None], fit.p_n, det.p_n)
        return Detections(p, det.score, det.triangle)


def _subset(fit: Fit, sel: B64) -> Fit:
    if sel.all():
        return fit
    return Fit(
        fit.p_n[sel], fit.heading[sel], fit.gap[sel], fit.background, fit.rms_near[sel], fit.cost, 0
    )
