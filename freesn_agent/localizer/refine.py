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
   differently, an array knocked out of its holder, an uncalibrated sensor offset …);
4. **refits** a frame with rejected arrays once (:mod:`.refit`): without the few sensors whose
   residual is an outlier (a stuck chip the detector has not flagged) and with more iterations
   (a network answer ≈ 5° off), judged by stricter limits of its own; more outliers than a node
   has faulty chips, and the fallback stands.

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
(:meth:`.fit_kernel.FitKernel.field_jacobian`) with the sensors as the last axis of every array
(component-major: a numpy call whose innermost axis is 3 or 4 long costs several times one over
the 42 sensors), residual rows numbered component-major so the Jacobian is one gather, ``take``
for gathers, LAPACK's gesv without numpy's wrapper, plain Python for the per-array 3 × 3 maths
(:func:`.fit_kernel.vehicle_rows`, :func:`.fit_kernel.rotate_step`, …), what depends on the
usable axes alone computed once per mask (:meth:`Refiner._plan`); the start grid
(:mod:`.start_grid`) finds each sensor's θ cell once (it does not depend on the heading).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..frames import frames
from ..grid import grid
from .fit_kernel import clip_inplace as _clip
from .fit_kernel import expm_rows as _expm
from .fit_kernel import heading_rows as _heading
from .fit_kernel import kernel_of
from .fit_kernel import rotate_step as _rotate_step
from .fit_kernel import solve_small as _solve
from .fit_kernel import vehicle_rows as _vehicle
from .postprocess import Detections
from .refit import refit
from .response_model import ResponseModel
from .start_grid import StartGrid

F64 = NDArray[np.float64]
B64 = NDArray[np.bool_]

#: normalised residuals are capped here in the acceptance statistic: one stuck sensor near an
#: array must not reject a fit that many sensors confirm
_CAP = 10.0
#: a step below these (rad: the tilts ω_x, ω_y, the heading ω_z) has converged
_CONVERGED = np.array([1e-4, 1e-4, 1e-3])
#: :func:`_groups`' mask when one model serves every array (never indexed)
_ALL = np.zeros(0, dtype=bool)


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
    # the robust second fit of rejected arrays (:mod:`.refit`; 0 iterations: none); defaults
    # as the lab chose them (``freesn_lab.localizer.refit_select``, ``meta["refit_selection"]``)
    refit_iter: int = 10  # LM iterations of the refit
    refit_outlier: float = 30.0  # σ: a sensor near the array beyond this is left out …
    refit_drop: int = 3  # … at most this many per array (more: the model does not hold)
    refit_move_deg: float = 10.0  # the refit's move limit from the network's answer …
    refit_max_rms: float = 3.0  # … and its residual limit (a second look: stricter than max_rms)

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
    # the Jacobian (not normalised, ``(4k + 3, rows)``: parameters × the usable axes ``jac_rows``,
    # numbered component-major ``c · 42 + sensor``) at positions ``jac_p``, kept for the next
    # frame's warm step (:meth:`Refiner.refine`), and how many frames it served
    jac: F64 | None = None
    jac_rows: NDArray[np.int64] | None = None
    jac_p: F64 | None = None
    jac_age: int = 0
    R: F64 | None = None  # (k, 3, 3) R_n_v of the arrays (else rebuilt from p_n and heading)
    pred: F64 | None = None  # (42, 3) T sensor frames: the fitted field, background included


def _rot(fit: Fit) -> F64:
    """``R_n_v (k, 3, 3)`` of a fit's arrays."""
    return fit.R if fit.R is not None else _vehicle(fit.p_n, fit.heading)


def _groups(models: Sequence[ResponseModel]) -> list[tuple[ResponseModel, B64]]:
    """Arrays sharing a response model: ``[(model, mask)]``; one model for every array (the
    usual case) gives ``[(model, empty mask)]`` — the callers then take all arrays at once."""
    m0 = models[0]
    if all(m is m0 for m in models):
        return [(m0, _ALL)]
    ids = [id(m) for m in models]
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
        # component-major copies for the kernels (:mod:`.fit_kernel`: sensors last)
        self._sites_t = np.ascontiguousarray(self.sites.T)  # (3, 42)
        self._Rmn_t = np.ascontiguousarray(np.transpose(self.R_m_n, (1, 2, 0)))  # [i, j, s]
        #: ∂(R_m_n u)/∂u of the 126 sensor axes, numbered component-major (c · 42 + s): (3, 126)
        self._du = np.ascontiguousarray(np.transpose(self.R_m_n, (2, 1, 0)).reshape(3, 126))
        s = self.settings
        self._noise = np.array([s.noise_xy, s.noise_xy, s.noise_z]) ** 2 + s.offset_sigma**2
        self._noise_t = np.repeat(self._noise, 42)  # (126,) per sensor axis, component-major
        self._cos_near = math.cos(math.radians(s.near_deg))
        mm = s.max_move_deg  # may be ∞ (no limit)
        self._cos_move = math.cos(math.radians(mm)) if mm < 180.0 else -math.inf
        self._starts = StartGrid(s, self.sites, self.R_m_n, self._noise)
        self._offsets: dict[int, NDArray[np.int64]] = {}
        self._plans: dict[tuple[bytes, int], tuple[Any, ...]] = {}  # :meth:`_plan`
        self.last: Fit | None = None  # diagnostics of the last refine() call
        self._prev: Fit | None = None  # accepted fits of the last call (warm starts)
        self._prev_models: list[int] = []  # id() of their response models

    # ------------------------------------------------------------------ model
    def _models(self, models: Sequence[ResponseModel | None] | None, k: int) -> list[ResponseModel]:
        if models is None:
            return [self.model] * k
        return [m if m is not None else self.model for m in models]

    def _directions(self, R: F64) -> tuple[F64, F64, F64]:
        """Sensor directions in each array frame, ``Rᵀ s``: components ``x, y, z (n, 42)``."""
        v = np.matmul(np.swapaxes(R, 1, 2), self._sites_t)  # (n, 3, 42)
        return v[:, 0], v[:, 1], v[:, 2]

    def _array_fields(self, R: F64, gap: F64, models: Sequence[ResponseModel]) -> F64:
        """Each array's field in its own frame ``(3, n, 42)`` at the 42 sensors, for rotations
        ``R (n, 3, 3)`` (R_n_v) and gaps ``(n,)`` m; one kernel call per response model."""
        x, y, z = self._directions(R)
        groups = _groups(models)
        if len(groups) == 1:
            bv: F64 = kernel_of(groups[0][0]).field(x, y, z, gap)
            return bv
        bv = np.empty((3, len(R), 42))
        for mdl, sel in groups:
            bv[:, sel] = kernel_of(mdl).field(x[sel], y[sel], z[sel], gap[sel])
        return bv

    def _node_fields(self, R: F64, gap: F64, models: Sequence[ResponseModel]) -> F64:
        """Node-frame field ``(n, 3, 42)`` of ``n`` arrays with rotations ``R (n, 3, 3)``
        (R_n_v) and gaps ``(n,)`` m at the 42 sensors."""
        bv = self._array_fields(R, gap, models)
        out: F64 = np.matmul(R, np.swapaxes(bv, 0, 1))  # R bv
        return out

    def _field(self, R: F64, gap: F64, models: Sequence[ResponseModel]) -> F64:
        """Node-frame field ``(n, 42, 3)`` of ``n`` arrays with rotations ``R (n, 3, 3)`` (R_n_v)
        at the 42 sensors."""
        out: F64 = np.swapaxes(self._node_fields(R, gap, models), 1, 2)
        return out

    def _sensor_field(self, R: F64, gap: F64, models: Sequence[ResponseModel]) -> F64:
        """The arrays' summed field in the sensor frames, component-major ``(3, 42)``."""
        bv = self._array_fields(R, gap, models)
        Q = np.matmul(np.swapaxes(R, 1, 2)[None], self._Rmn_t[:, None])  # R_m_n R (i, a, c, s)
        out: F64 = np.einsum("iacs,cas->is", Q, bv)
        return out

    def _field_grad(self, R: F64, gap: F64, models: Sequence[ResponseModel]) -> F64:
        """Sensor-frame field and Jacobian, component-major ``(3, 5, n, 42)``: ``[i, q, a, s]``
        is sensor s's axis i of ``∂B/∂(ω_x, ω_y, ω_z, gap mm)`` (q < 4) and of ``B`` (q = 4) of
        array a, ``R ← R Exp(ω)`` (rotation in the array frame: ω_x, ω_y tilt p_n towards
        −y_V / +x_V, ω_z turns the heading; :meth:`.fit_kernel.FitKernel.field_jacobian`)."""
        x, y, z = self._directions(R)
        groups = _groups(models)
        if len(groups) == 1:
            G = kernel_of(groups[0][0]).field_jacobian(x, y, z, gap, 1e-3)  # (3, 5, n, 42)
        else:
            G = np.empty((3, 5, len(R), 42))
            for mdl, sel in groups:
                G[:, :, sel] = kernel_of(mdl).field_jacobian(x[sel], y[sel], z[sel], gap[sel], 1e-3)
        # array frame → sensor frame m: Q = R_m_n R, Q[i, a, c, s]
        Q = np.matmul(np.swapaxes(R, 1, 2)[None], self._Rmn_t[:, None])
        out: F64 = np.einsum("iacs,cqas->iqas", Q, G)
        return out

    def field_and_jacobian(
        self, p: F64, heading: F64, gap: F64, models: Sequence[ResponseModel | None] | None = None
    ) -> tuple[F64, F64]:
        """Sensor-frame field ``(k, 42, 3)`` of ``k`` arrays at ``(p, heading, gap)`` and its
        Jacobian ``(k, 42, 3, 4)`` with respect to (rotation about the array's x, y, z axes in
        rad — x and y move ``p_n`` on the sphere —, gap in mm)."""
        g = np.asarray(gap, float)
        G = self._field_grad(
            _vehicle(p, np.asarray(heading, float)), g, self._models(models, len(p))
        )
        return np.transpose(G[:, 4], (1, 2, 0)), np.transpose(G[:, :4], (2, 3, 0, 1))

    # ------------------------------------------------------------------ fit
    def _start(
        self, meas: F64, use: B64, p0: F64, models: Sequence[ResponseModel]
    ) -> tuple[F64, F64]:
        """Best (heading, gap) per array on the start grid (:class:`.start_grid.StartGrid`)."""
        return self._starts.best(meas, use, p0, models)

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
        meas, use = self._usable(readings, alive)
        p0 = p0 / np.sqrt(np.einsum("ij,ij->i", p0, p0))[:, None]
        n_iter = max_iter if max_iter is not None else s.max_iter + s.iter_per_array * (k - 1)
        if heading0 is not None and gap0 is not None:
            R0 = _vehicle(p0, np.asarray(heading0, float))
            return self._lm(meas, use, R0, np.asarray(gap0, float), mods, n_iter)
        h0, g0 = self._start(meas, use, p0, mods)
        heading0 = h0 if heading0 is None else np.asarray(heading0, dtype=np.float64)
        gap0 = g0 if gap0 is None else np.asarray(gap0, dtype=np.float64)
        fit = self._lm(meas, use, _vehicle(p0, heading0), gap0, mods, n_iter)
        bad = fit.rms_near > s.restart_rms
        if k > 1 and bad.any():
            # a start spoiled by a neighbour's field: start those arrays again on the readings
            # minus the other arrays' fitted fields, then fit everything again
            others = self._field(_rot(fit), fit.gap, mods)  # (k, 42, 3) node frame
            jb = np.flatnonzero(bad)
            rest = others.sum(axis=0) - others[jb] + self._bg(fit.background)  # (b, 42, 3)
            clean = meas - np.matmul(self.R_m_n, rest[..., None])[..., 0]  # per bad array
            for fold in (True, False):  # one start grid per table kind, as for one array
                sel = [i for i, j in enumerate(jb.tolist()) if mods[j].fold == fold]
                if sel:
                    js = jb[sel]
                    hj, gj = self._start(clean[sel], use, fit.p_n[js], [mods[j] for j in js])
                    fit.heading[js], fit.gap[js] = hj, gj
            R1 = _vehicle(fit.p_n, fit.heading)
            again = self._lm(meas, use, R1, fit.gap, mods, n_iter)
            if again.cost < fit.cost:
                fit = again
        # an asymmetric (calibrated) array's field is nearly symmetric under a half turn: the
        # start grid cannot tell ψ from ψ + π at the network's position — try the other branch
        # of each such array (the others held at their fit) and keep it if the frame fits better
        for ja in [i for i, m in enumerate(mods) if not m.fold]:
            R2 = _rot(fit).copy()
            R2[ja, :, :2] *= -1.0  # ψ + π: x and y turn over, p stays
            alt = self._lm(meas, use, R2, fit.gap, mods, n_iter)
            if alt.cost < fit.cost:
                fit = alt
        return fit

    def _usable(self, readings: F64, alive: B64) -> tuple[F64, B64]:
        """Readings with NaN as 0 and the usable axes ``(42, 3)``: finite, alive, not clipped."""
        fin = np.isfinite(readings)
        meas = np.where(fin, readings, 0.0)
        use: B64 = fin & alive[:, None] & (np.abs(meas) < self.settings.clip)
        return meas, use

    def _bg(self, u: F64) -> F64:
        return np.broadcast_to(u, (42, 3))

    def _lm(
        self,
        meas: F64,
        use: B64,
        R0: F64,
        gap0: F64,
        mods: Sequence[ResponseModel],
        n_iter: int,
    ) -> Fit:
        """Levenberg–Marquardt from rotations ``R0 (k, 3, 3)`` (R_n_v) and gaps ``gap0 (k,)`` m
        (see :meth:`fit`).  Residual rows are the usable sensor axes, component-major."""
        s = self.settings
        k = len(R0)
        gmax = min(m.gap_max for m in mods)
        R = R0
        gap = np.minimum(np.maximum(np.asarray(gap0, dtype=np.float64), 0.0), gmax)
        u = np.zeros(3)
        rows, sens, noise_r, jidx, Jr0, n_use = self._plan(use, k)
        meas_r = meas.T.ravel().take(rows)
        eps2, c_h = s.rel_error**2, s.huber
        lam = 1e-3
        best: tuple[Any, ...] | None = None  # cost, R, gap, u, J, r, w, J not normalised, pred
        it = 0
        final = False  # the last evaluation needs no Jacobian
        for it in range(1, n_iter + 2):
            final = final or it > n_iter
            if final:
                bs = self._sensor_field(R, gap, mods)  # (3, 42)
            else:
                G = self._field_grad(R, gap, mods)
                bs = G[:, 4, 0] if k == 1 else G[:, 4].sum(axis=1)
            pred = bs.ravel() + u @ self._du  # (126,) component-major
            pp = pred * pred
            mag2 = pp[:42] + pp[42:84]
            mag2 += pp[84:]  # |B̂|² per sensor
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
                Jr = Jr0.copy()  # (4k + 3, n_obs): per array (ω, gap mm), then u
                G.take(jidx, out=Jr[: 4 * k])
                J = Jr / sig
                best = (cost, R, gap, u, J, r, w, Jr, pred)
            JW = J * w
            A = JW @ J.T
            Ad = A.reshape(-1)[:: len(A) + 1]  # the diagonal (a view)
            Ad *= 1.0 + lam
            Ad += 1e-9
            delta = _solve(A, -(JW @ r))
            if delta is None:
                break
            if k == 1:  # the step below in plain Python (one array: a frame's usual case)
                d0, d1, d2, d3 = delta[:4].tolist()
                w1 = [
                    min(max(d0, -0.05), 0.05),
                    min(max(d1, -0.05), 0.05),
                    min(max(d2, -0.05), 0.05),
                ]
                if abs(w1[0]) < 1e-4 and abs(w1[1]) < 1e-4 and abs(w1[2]) < 1e-3:
                    final = True
                R = _rotate_step(best[1], (w1[0], w1[1], w1[2]))
                gap = np.array([min(max(float(best[2][0]) + d3 * 1e-3, 0.0), gmax)])
            else:
                dx = delta[: 4 * k].reshape(k, 4)
                w3 = dx[:, :3]
                _clip(w3, 0.05)  # ≤ 3° per step
                if (np.abs(w3) < _CONVERGED).all():
                    final = True  # converged to < 0.006°: one last look at the (tiny) step
                R = np.matmul(best[1], _expm(w3))
                gap = np.minimum(np.maximum(best[2] + dx[:, 3] * 1e-3, 0.0), gmax)
            u = best[3] + delta[4 * k :]
        assert best is not None
        cost, R, gap, u, _J, r, _w, Jr, pred = best
        p = R[:, :, 2].copy()
        fit = Fit(p, _heading(p, R[:, :, 0]), gap, u, self._rms_near(p, r, sens, n_use), cost, it)
        fit.jac, fit.jac_rows, fit.jac_p, fit.R = Jr, rows, p, R
        fit.pred = pred.reshape(3, 42).T
        return fit

    def _plan(self, use: B64, k: int) -> tuple[Any, ...]:
        """What the LM derives from the usable axes ``use (42, 3)`` alone, for ``k`` arrays
        (cached: a node's mask rarely changes): the residual rows (usable axes numbered
        component-major ``c · 42 + s``), their sensors, noise variances, the gather indices of the
        Jacobian rows ``(4k, rows)`` into :meth:`_field_grad`'s ``(3, 5, k, 42)`` block, the
        Jacobian template with the background rows ``∂b_s/∂u`` filled, usable axes per sensor."""
        key = (use.tobytes(), k)
        plan = self._plans.get(key)
        if plan is None:
            rows = np.flatnonzero(use.T.ravel())  # c · 42 + s
            sens = rows % 42
            col = (rows // 42) * (5 * k * 42) + sens
            jidx = self._jac_offsets(k)[:, None] + col  # (4k, rows): (a, q) × (c, s)
            Jr0 = np.empty((4 * k + 3, len(rows)))
            Jr0[4 * k :] = self._du.take(rows, axis=1)  # ∂b_s/∂u
            plan = (rows, sens, self._noise_t.take(rows), jidx, Jr0, use.sum(axis=1))
            if len(self._plans) >= 32:
                self._plans.clear()
            self._plans[key] = plan
        return plan

    def _jac_offsets(self, k: int) -> NDArray[np.int64]:
        """Offsets ``(4k,)`` of the Jacobian column (array a, parameter q), ordered a · 4 + q, in
        :meth:`_field_grad`'s ``(3, 5, k, 42)`` block (cached per k)."""
        out = self._offsets.get(k)
        if out is None:
            out = ((np.arange(4) * k)[None, :] + np.arange(k)[:, None]).ravel() * 42
            self._offsets[k] = out
        return out

    def _rms_near(self, p: F64, r: F64, sens: NDArray[np.int64], n_use: NDArray[np.int64]) -> F64:
        """Per array: RMS of the (capped) normalised residuals ``r`` on its near sensors
        (``n_use (42,)``: usable axes per sensor)."""
        res2 = np.bincount(sens, np.minimum(r * r, _CAP * _CAP), 42)
        near = (p @ self._sites_t) > self._cos_near
        out: F64 = np.sqrt((near @ res2) / np.maximum(near @ n_use, 1))
        return out

    def _chord(self, meas: F64, use: B64, prev: Fit, mods: Sequence[ResponseModel]) -> Fit | None:
        """One Gauss–Newton step from the previous frame's fit with its Jacobian (a chord step:
        one table lookup, no derivatives); None when that Jacobian cannot serve (other axes)."""
        s = self.settings
        k = len(prev.p_n)
        rows, sens, noise_r, _, _, n_use = self._plan(use, k)
        if prev.jac is None or prev.jac_rows is None:
            return None
        if rows is not prev.jac_rows and not np.array_equal(rows, prev.jac_rows):
            return None
        R = _rot(prev)
        pred = self._sensor_field(R, prev.gap, mods).ravel() + prev.background @ self._du
        pp = pred * pred
        mag2 = pp[:42] + pp[42:84] + pp[84:]
        sig = np.sqrt(noise_r + s.rel_error**2 * mag2.take(sens))
        r = (pred.take(rows) - meas.T.ravel().take(rows)) / sig
        a = np.abs(r)
        w = s.huber / np.maximum(a, s.huber)
        J = prev.jac / sig
        JW = J * w
        A = JW @ J.T
        A[np.diag_indices_from(A)] *= 1.0 + 1e-3
        delta = _solve(A, -(JW @ r))
        if delta is None:
            return None
        dx = delta[: 4 * k].reshape(k, 4)
        _clip(dx[:, :3], 0.05)
        R = np.matmul(R, _expm(dx[:, :3]))
        gap = np.clip(prev.gap + dx[:, 3] * 1e-3, 0.0, min(m.gap_max for m in mods))
        r_new = r + delta @ J  # the linearised residual after the step
        p = R[:, :, 2].copy()
        an = np.abs(r_new)
        cost = float(np.sum(np.where(an > s.huber, 2 * s.huber * an - s.huber**2, r_new * r_new)))
        fit = Fit(
            p,
            _heading(p, R[:, :, 0]),
            gap,
            prev.background + delta[4 * k :],
            self._rms_near(p, r_new, sens, n_use),
            cost,
            0,
        )
        fit.jac, fit.jac_rows, fit.jac_p, fit.jac_age = prev.jac, rows, prev.jac_p, prev.jac_age + 1
        fit.R = R
        return fit

    def accept(
        self,
        fit: Fit,
        p_net: F64,
        max_move_deg: float | None = None,
        max_rms: float | None = None,
    ) -> B64:
        """Per array: does the fit hold (residual, move, gap range; module docstring)?
        ``max_move_deg`` / ``max_rms`` override the settings' limits (the refit's: :mod:`.refit`).
        """
        s = self.settings
        rms_lim = s.max_rms if max_rms is None else max_rms
        cos_move = np.sum(fit.p_n * p_net, axis=1)  # moved ≤ max_move_deg ⟺ cos ≥ cos(max)
        cos_lim = self._cos_move
        if max_move_deg is not None:
            cos_lim = math.cos(math.radians(max_move_deg)) if max_move_deg < 180.0 else -math.inf
        gmax = self.model.gap_max
        ok: B64 = (
            np.isfinite(fit.rms_near)
            & (fit.rms_near <= rms_lim)
            & (cos_move >= cos_lim)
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
                meas, use = self._usable(r, alive)
                same = len(j) == len(prev.p_n) and bool(np.all(j == np.arange(len(j))))
                if same and prev.jac is not None and prev.jac_p is not None:
                    drift = float(np.min(np.sum(prev.p_n * prev.jac_p, axis=1)))
                    if prev.jac_age < s.chord_frames and drift > math.cos(math.radians(0.5)):
                        fit = self._chord(meas, use, prev, mods)
                if fit is None:  # a warm start: the previous fit's rotations and gaps
                    R0 = _rot(prev)[j]
                    fit = self._lm(meas, use, R0, prev.gap[j], mods, s.warm_iter)
        if fit is None:
            fit = self.fit(r, alive, det.p_n, mods)
        fit.ok = self.accept(fit, det.p_n)
        if not fit.ok.all() and s.refit_iter > 0:  # rejected arrays: one robust refit (.refit)
            fit = refit(self, r, alive, fit, det.p_n, mods) or fit
        self.last = fit
        self._prev = _subset(fit, fit.ok) if fit.ok.any() else None
        self._prev_models = [id(m) for m, ok in zip(mods, fit.ok.tolist(), strict=True) if ok]
        p = np.where(fit.ok[:, None], fit.p_n, det.p_n)
        return Detections(p, det.score, det.triangle)


def _subset(fit: Fit, sel: B64) -> Fit:
    if sel.all():
        return fit
    out = Fit(
        fit.p_n[sel], fit.heading[sel], fit.gap[sel], fit.background, fit.rms_near[sel], fit.cost, 0
    )
    out.R = fit.R[sel] if fit.R is not None else None
    return out
