"""Strut array self-calibration: a connector's magnet array shifted or tilted in its holder.

A strut's calibrated table (:mod:`.strut_tables`) holds its array as it was when it was made; an
array knocked in its holder afterwards (shifted ``s`` in its own plane, tilted ``t`` about an
axis in its plane) makes that table wrong: 0.39° / 0.85° hybrid RMS at 0.5 mm / 2°
(``models/localizer.json``), and the oracle — LM from the truth — is no better (0.49° / 0.71°).

**Why poses free per frame are not enough.**  The shell is spherically symmetric, so an array
turned about the node's centre by ``ω`` is the nominal array at another pose.  Such a turn moves
the array's centre by ``c·ω`` (``c`` its distance from the node's centre) *and* tilts it by
``ω``; hence a shift ``s`` is exactly the pose turned by ``ω = (−s_y, s_x)/c`` plus a tilt
``−ω`` relative to the local normal.  Fitting each frame's pose freely absorbs the turn: only
the *relative* tilt ``τ = t − ω`` shows in the field, and the shift — the very bias the
evaluation measures (0.5 mm at c ≈ 66 mm is 0.44°) — is invisible.

**What pins it: steering in place.**  A differential-drive vehicle that turns on the spot (left
and right wheels opposite, forward speed 0 in the paper's wheel-speed relation of Sec. IV-B)
keeps its centre — the connector's true ``p_n`` — where it is, while its heading changes.  An
array offset in the vehicle's frame then traces a circle about that centre; frames of one such
*station* share ``p_n``.  The joint fit (:func:`fit_array`, ``scipy.optimize.least_squares``):

* shared by all frames: ``s_x, s_y`` (mm) and ``t_x, t_y`` (rad) in the array frame V;
* per station: ``p_n`` (2 tangent angles) and a uniform background (3, Earth's field through
  the shell and the calibration's residual);
* per frame: heading ψ and gap g;
* model (the pose turned by ``ω`` exactly, the relative tilt to second order):
  ``b_V = Q·T_τ(Qᵀ v)``, ``Q = Exp(ω)``, ``T_τ = T + Σ_k τ_k D_k + ½ τ_k² C_k`` — ``T`` the
  strut's table, ``D_k``, ``C_k`` central differences of the nominal array's table tilted by
  ±δ about V's x and y axes (:class:`TiltSet`, made by the lab: ``python -m
  freesn_lab.localizer.selfcal tilt-set``);
* residuals of every usable axis, normalised by ``σ² = σ_noise² + σ_offset² + (ε·|b_meas|)²``
  (the refinement's noise model on the measured field), Huber loss (knee 3σ); the Jacobian by
  grouped finite differences over its sparsity (each frame sees the shared parameters, its
  station's and its own).

The starts come from the refinement of each frame with the strut's current table.  The fit
returns the parameters with their standard errors (Gauss–Newton covariance scaled by the
residual's reduced χ²).  :func:`bake` turns them into the strut's new table (unfolded) for
``<state>/struts/strut-<id>-<side>.npz``; the lab can instead rebuild it exactly with the
simulator (:func:`freesn_lab.localizer.selfcal.strut_table`).

Frames and cost: 4 stations × 12 headings (48 frames, a full turn in 30° steps at each) on a
calibrated node recover a planted 0.5 mm shift to ≤ 0.02 mm and a 2° tilt to ≤ 0.12° per
component, and leave an unmoved array at ≤ 0.004 mm / 0.02°
(``freesn_lab.localizer.selfcal_eval``; ``tests/test_localizer_selfcal.py`` with 3 × 8 frames);
5–9 s of one core here per connector (finite-difference Jacobian over the sparsity: ≈ 11
residual evaluations each, one stacked table gather per evaluation).
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from ..errors import ConfigError
from ..frames import frames as sensor_frames
from ..frames import tangent_basis, vehicle_matrix
from ..grid import grid
from ..spec import SPEC
from .refine import RefineSettings
from .response_model import ResponseModel, grid_args, read_table_file

F64 = NDArray[np.float64]
B64 = NDArray[np.bool_]
FORMAT = "freesn-tilt-set-v1"
N_GLOBAL = 4  # s_x, s_y (mm), t_x, t_y (rad)
N_STATION = 5  # two tangent angles of p_n (rad), background (3, µT)
N_FRAME = 2  # heading (rad), gap (mm)


def _expm(w: F64) -> F64:
    """Rotation matrices ``(..., 3, 3)`` of rotation vectors ``w (..., 3)`` (Rodrigues)."""
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = np.zeros((*w.shape[:-1], 3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    safe = np.maximum(th, 1e-12)
    a = np.where(th < 1e-8, 1.0, np.sin(safe) / safe)
    b = np.where(th < 1e-8, 0.5, (1.0 - np.cos(safe)) / safe**2)
    out: F64 = np.eye(3) + a * K + b * (K @ K)
    return out


def centre_distance(gap: F64) -> F64:
    """Distance (m) of the array's centre from the node's centre at ``gap`` (m): the pivot of
    the simulator's rigid array motion (shell radius + gap + half a magnet)."""
    out: F64 = SPEC.node_radius + np.asarray(gap, dtype=np.float64) + 0.5 * SPEC.magnet.height
    return out


@dataclass
class TiltSet:
    """The nominal array's table and its tilts by ±``delta`` (rad) about V's x and y axes."""

    nominal: ResponseModel  # unfolded in memory (any stored form)
    tilted: list[ResponseModel]  # (+x, −x, +y, −y), unfolded
    delta: float  # rad

    def __post_init__(self) -> None:
        if len(self.tilted) != 4:
            raise ConfigError("tilt set: need four tilted tables (+x, −x, +y, −y)")
        shape = self.nominal.values.shape
        if any(m.values.shape != shape for m in self.tilted):
            raise ConfigError("tilt set: tables of different shapes")
        t0 = self.nominal.values.astype(np.float64)
        d = self.delta
        tp = [m.values.astype(np.float64) for m in self.tilted]
        #: ∂T/∂τ_k and ∂²T/∂τ_k² (T per rad, per rad²), k = x, y: central differences
        self.first = [(tp[2 * k] - tp[2 * k + 1]) / (2 * d) for k in range(2)]
        self.second = [(tp[2 * k] - 2 * t0 + tp[2 * k + 1]) / d**2 for k in range(2)]

    def models_for(self, base: ResponseModel) -> list[ResponseModel]:
        """``[T, D_x, D_y, C_x, C_y]`` as response models on ``base``'s grid (``T = base``)."""
        if base.values.shape != self.nominal.values.shape:
            raise ConfigError(
                f"tilt set: strut table shape {base.values.shape} differs from "
                f"{self.nominal.values.shape}"
            )
        out = [base]
        for v in (*self.first, *self.second):
            out.append(base.with_values(v, meta={}))
        return out

    def save(self, path: str | Path, **meta: Any) -> None:
        vals = np.stack([self.nominal.values, *(m.values for m in self.tilted)])
        info = {**meta, **self.nominal.grid_meta(), "fold": False, "format": FORMAT}
        info["delta_rad"] = self.delta
        with open(path, "wb") as fh:
            np.savez(
                fh,
                values=vals,
                gap_m=self.nominal.gap,
                meta=np.array(json.dumps(info, default=str)),
            )

    @classmethod
    def load(cls, path: str | Path) -> TiltSet:
        vals, gap, meta, _ = read_table_file(path, "tilt set", FORMAT)
        if len(vals) != 5:
            raise ConfigError(f"{path}: {len(vals)} tables, a tilt set has 5")
        grid = grid_args(meta, path)  # saved unfolded ("fold": False)
        ms = [ResponseModel(v, gap, *grid) for v in vals]
        if "delta_rad" not in meta:
            raise ConfigError(f"{path}: meta: missing 'delta_rad'")
        return cls(ms[0], ms[1:], float(meta["delta_rad"]))


@dataclass
class ArrayFit:
    """Result of :func:`fit_array`."""

    shift_mm: F64  # (2,) array-frame x, y
    tilt_rad: F64  # (2,) rotation vector about V's x, y
    shift_se_mm: F64  # (2,) standard errors
    tilt_se_rad: F64  # (2,)
    p_n: F64  # (S, 3) station centres
    heading: F64  # (N,) rad
    gap: F64  # (N,) m
    cost_start: float  # robust cost with zero shift and tilt (poses fitted)
    cost: float
    frames: int
    stations: int
    nfev: int
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def tilt_deg(self) -> F64:
        out: F64 = np.degrees(self.tilt_rad)
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "shift_mm": [round(float(x), 4) for x in self.shift_mm],
            "shift_se_mm": [round(float(x), 4) for x in self.shift_se_mm],
            "tilt_deg": [round(float(x), 4) for x in self.tilt_deg],
            "tilt_se_deg": [round(float(math.degrees(x)), 4) for x in self.tilt_se_rad],
            "frames": self.frames,
            "stations": self.stations,
            "cost_start": round(self.cost_start, 2),
            "cost": round(self.cost, 2),
            "nfev": self.nfev,
        }


class _Problem:
    """Residuals of the joint fit (module docstring) over a parameter vector."""

    def __init__(
        self,
        models: list[ResponseModel],
        readings: F64,
        use: B64,
        station: NDArray[np.int64],
        p0: F64,
        settings: RefineSettings,
    ) -> None:
        self.models = models
        self.n = len(readings)
        self.S = int(station.max()) + 1
        self.station = station
        self.use = use  # (N, 42, 3)
        meas = np.where(use, readings, 0.0)
        self.meas = meas
        s = settings
        noise = np.array([s.noise_xy, s.noise_xy, s.noise_z]) ** 2 + s.offset_sigma**2
        sig2 = noise + s.rel_error**2 * (meas * meas).sum(axis=-1, keepdims=True)
        self.inv_sig = np.where(use, 1.0 / np.sqrt(sig2), 0.0)
        self.sites = grid().sites
        self.R_m_n = np.transpose(sensor_frames().R_n_m, (0, 2, 1))
        self.p0 = p0  # (S, 3)
        self.n0, self.e0 = tangent_basis(p0)
        self.gmax = min(m.gap_max for m in models)
        #: the five tables side by side, ``(cells, 15)``: one gather serves all of them
        self._stack = np.concatenate([m._flat for m in models], axis=1)

    def lookup(self, v: F64, gap: F64) -> F64:
        """``[T, D_x, D_y, C_x, C_y]`` at directions ``v (n, s, 3)`` (array frame), one gap per
        row ``gap (n,)``: ``(n, s, 5, 3)`` — the interpolation of
        :meth:`.ResponseModel.lookup` (bilinear in θ, φ, cubic Hermite in the gap)."""
        m0 = self.models[0]
        n, ns = v.shape[:2]
        _, _, ft, fp, idx4 = m0._cells(v)
        gi, wg = m0._gap_weights(gap, False)
        idx = idx4[:, :, None, :] + (gi * (m0.n_theta * m0.n_phi))[:, None, :, None]
        C = np.einsum("ng,nsgck->nsck", wg[:, 0], self._stack[idx])  # (n, s, corner, 15)
        w = (m0._wt0 + ft[..., None] * m0._wt1) * (m0._wp0 + fp[..., None] * m0._wp1)
        out: F64 = np.einsum("nsc,nsck->nsk", w, C).reshape(n, ns, 5, 3)
        return out

    def unpack(self, x: F64) -> tuple[F64, F64, F64, F64, F64, F64]:
        S, n = self.S, self.n
        g = x[:N_GLOBAL]
        st = x[N_GLOBAL : N_GLOBAL + N_STATION * S].reshape(S, N_STATION)
        fr = x[N_GLOBAL + N_STATION * S :].reshape(n, N_FRAME)
        rho = st[:, 0:1] * self.e0 + st[:, 1:2] * self.n0  # tangent rotation vector
        P = np.einsum("sij,sj->si", _expm(rho), self.p0)
        return g, P, st[:, 2:] * 1e-6, fr[:, 0], np.clip(fr[:, 1] * 1e-3, 0.0, self.gmax), st

    def predict(self, x: F64) -> F64:
        """Sensor-frame field ``(N, 42, 3)`` (T) at parameters ``x``."""
        g, P, bg, psi, gap, _ = self.unpack(x)
        s_mm, t = g[:2], g[2:4]
        c = centre_distance(gap)  # (N,)
        omega = np.zeros((self.n, 3))
        omega[:, 0] = -s_mm[1] * 1e-3 / c
        omega[:, 1] = s_mm[0] * 1e-3 / c
        tau = t[None, :] - omega[:, :2]  # (N, 2) relative tilt
        R = vehicle_matrix(P[self.station], psi) @ _expm(omega)  # (N, 3, 3) R_eff
        v = np.matmul(self.sites[None], R)  # (N, 42, 3) directions in the array frame
        L = self.lookup(v, gap)
        T, Dx, Dy, Cx, Cy = (L[:, :, k] for k in range(5))
        bv = (
            T
            + tau[:, 0, None, None] * Dx
            + tau[:, 1, None, None] * Dy
            + 0.5 * tau[:, 0, None, None] ** 2 * Cx
            + 0.5 * tau[:, 1, None, None] ** 2 * Cy
        )
        bn = np.matmul(bv, np.transpose(R, (0, 2, 1)))  # (N, 42, 3) node frame
        bn = bn + bg[self.station][:, None, :]
        out: F64 = np.einsum("mij,nmj->nmi", self.R_m_n, bn)
        return out

    def residuals(self, x: F64) -> F64:
        out: F64 = ((self.predict(x) - self.meas) * self.inv_sig).ravel()
        return out

    def sparsity(self) -> Any:
        S, n = self.S, self.n
        A = lil_matrix((n * 126, N_GLOBAL + N_STATION * S + N_FRAME * n), dtype=np.int8)
        for i in range(n):
            rows = slice(126 * i, 126 * (i + 1))
            A[rows, :N_GLOBAL] = 1
            s0 = N_GLOBAL + N_STATION * int(self.station[i])
            A[rows, s0 : s0 + N_STATION] = 1
            f0 = N_GLOBAL + N_STATION * S + N_FRAME * i
            A[rows, f0 : f0 + N_FRAME] = 1
        return A


def _unwrap(psi: F64, station: NDArray[np.int64]) -> F64:
    """Headings with the half-turn branch made continuous within each station (frames in time
    order, steps under 90°: a vehicle steering in place turns smoothly; the array's field is
    nearly symmetric under a half turn, so each frame's own fit may land on either branch)."""
    out = np.array(psi, dtype=np.float64)
    for k in np.unique(station):
        idx = np.flatnonzero(station == k)
        for a, b in itertools.pairwise(idx):
            d = (out[b] - out[a] + math.pi) % (2 * math.pi) - math.pi
            if abs(d) > math.pi / 2:
                out[b] -= math.copysign(math.pi, d)
    return out


def _solve(
    prob: _Problem, x0: F64, huber: float, free_global: bool, max_nfev: int
) -> tuple[Any, F64]:
    """``least_squares`` on ``prob`` from ``x0`` (shared parameters held at ``x0`` unless
    ``free_global``); returns the solution and the full parameter vector."""
    sparsity = prob.sparsity().tocsc()
    free = np.ones(len(x0), dtype=bool)
    if not free_global:
        free[:N_GLOBAL] = False

    def res(y: F64) -> F64:
        x = x0.copy()
        x[free] = y
        return prob.residuals(x)

    sol = least_squares(
        res,
        x0[free],
        jac_sparsity=sparsity[:, free],
        loss="huber",
        f_scale=huber,
        x_scale="jac",
        max_nfev=max_nfev,
        ftol=1e-6,
        xtol=1e-6,
    )
    x = x0.copy()
    x[free] = sol.x
    return sol, x


def _robust(z: F64, huber: float) -> float:
    a = np.sqrt(z)
    return float(np.sum(np.where(a > huber, 2 * huber * a - huber**2, z)))


def fit_array(
    base: ResponseModel,
    tilts: TiltSet,
    readings: F64,
    alive: B64,
    station: Sequence[int] | NDArray[np.int64],
    p_start: F64,
    heading_start: F64,
    gap_start: F64,
    settings: RefineSettings | None = None,
    huber: float = 3.0,
) -> ArrayFit:
    """Joint fit of one connector's array shift and tilt (module docstring).

    ``readings (N, 42, 3)`` T calibrated frames of one array on one node in time order,
    ``alive (N, 42)``, ``station (N,)`` which steer-in-place station each frame belongs to
    (0..S−1), starts per frame ``p_start (N, 3)``, ``heading_start (N,)`` rad, ``gap_start
    (N,)`` m (the refinement's fit with ``base``, the strut's current table).

    The half-turn branch of the headings is made continuous within each station
    (:func:`_unwrap`); each station's branch is the one its own frames fit better (its own
    shift and tilt free, which a half turn negates for the symmetric part of the field); then
    all frames are fitted jointly, and each station is tried on its other branch with the
    joint shift and tilt (flipped, and everything refitted, when its frames fit better there).
    Cost: one or two joint fits and 3·S one-station fits."""
    s = settings or RefineSettings.from_meta(base.meta)
    r = np.asarray(readings, dtype=np.float64)
    st = np.asarray(station, dtype=np.int64)
    if r.ndim != 3 or r.shape[1:] != (42, 3) or len(st) != len(r) or len(r) < 4:
        raise ConfigError(f"array calibration: need ≥ 4 frames (N, 42, 3), got {r.shape}")
    S = int(st.max()) + 1
    if set(st.tolist()) != set(range(S)):
        raise ConfigError("array calibration: station indices must be 0..S−1")
    fin = np.isfinite(r)
    use = fin & np.asarray(alive, dtype=bool)[:, :, None] & (np.abs(np.where(fin, r, 0)) < s.clip)
    p0 = np.stack([np.asarray(p_start)[st == k].mean(axis=0) for k in range(S)])
    p0 /= np.linalg.norm(p0, axis=1, keepdims=True)
    # each frame's start heading, re-expressed in the station centre's tangent basis
    n_f, e_f = tangent_basis(np.asarray(p_start, dtype=np.float64))
    x_f = np.cos(heading_start)[:, None] * n_f + np.sin(heading_start)[:, None] * e_f
    n_s, e_s = tangent_basis(p0[st])
    psi0 = _unwrap(np.arctan2((x_f * e_s).sum(axis=1), (x_f * n_s).sum(axis=1)), st)
    gap_mm = np.asarray(gap_start, dtype=np.float64) * 1e3
    models = tilts.models_for(base)

    def start_vector(sel: NDArray[np.bool_], n_st: int, psi: F64) -> F64:
        x = np.zeros(N_GLOBAL + N_STATION * n_st + N_FRAME * int(sel.sum()))
        fr = x[N_GLOBAL + N_STATION * n_st :].reshape(-1, N_FRAME)
        fr[:, 0], fr[:, 1] = psi[sel], gap_mm[sel]
        return x

    # 1. each station alone, on both half-turn branches, its own shift and tilt free: the
    # branch with the lower cost (the strut's own variation is not symmetric under a half turn)
    for k in range(S):
        sel = st == k
        pk = _Problem(
            models, r[sel], use[sel], np.zeros(int(sel.sum()), np.int64), p0[k : k + 1], s
        )
        costs = []
        for flip in (0.0, math.pi):
            _, xk0 = _solve(pk, start_vector(sel, 1, psi0 + flip), huber, False, 20)
            solk, _ = _solve(pk, xk0, huber, True, 30)
            costs.append(_robust(solk.fun**2, huber))
        if costs[1] < costs[0]:
            psi0[sel] += math.pi
    # 2. all frames jointly (poses first, shift and tilt at 0, then everything); a station
    # whose own frames could not tell the branches apart takes the one consistent with the rest
    prob = _Problem(models, r, use, st, p0, s)

    def joint(psi: F64) -> tuple[float, Any, Any, F64, int]:
        sol0, x1 = _solve(prob, start_vector(np.ones(len(r), bool), S, psi), huber, False, 30)
        sol, xs_ = _solve(prob, x1, huber, True, 60)
        return _robust(sol.fun**2, huber), sol0, sol, xs_, int(sol0.nfev + sol.nfev)

    best = joint(psi0)
    nfev = best[4]
    if S > 1:
        # each station on its other branch, its poses alone refitted with the joint shift and
        # tilt: flipped (and all refitted) when that fits its frames better
        r_best = best[2].fun.reshape(len(r), 126)
        g_best = best[3][:N_GLOBAL]
        flipped = np.zeros(S, dtype=bool)
        for k in range(S):
            sel = st == k
            pk = _Problem(
                models, r[sel], use[sel], np.zeros(int(sel.sum()), np.int64), p0[k : k + 1], s
            )
            xk = start_vector(sel, 1, psi0 + math.pi)
            xk[:N_GLOBAL] = g_best
            solk, _ = _solve(pk, xk, huber, False, 30)
            nfev += int(solk.nfev)
            flipped[k] = _robust(solk.fun**2, huber) < _robust(r_best[sel].ravel() ** 2, huber)
        if flipped.any():
            psi1 = psi0.copy()
            psi1[flipped[st]] += math.pi
            alt = joint(psi1)
            nfev += alt[4]
            if alt[0] < best[0]:
                best, psi0 = alt, psi1
    _, sol0, sol, xs, _ = best
    cost0 = _robust(sol0.fun**2, huber)
    g, P, _, psi, gap, _ = prob.unpack(xs)
    # standard errors of the shared parameters: Gauss–Newton covariance (robust weights at
    # the solution), scaled by the reduced χ²
    J = sol.jac.toarray() if hasattr(sol.jac, "toarray") else np.asarray(sol.jac)
    a = np.abs(sol.fun)
    w = np.where(a > huber, huber / np.maximum(a, 1e-12), 1.0)
    used = use.ravel()
    Jw = J[used] * np.sqrt(w[used])[:, None]
    dof = max(int(used.sum()) - len(sol.x), 1)
    chi2 = float(np.sum(w[used] * sol.fun[used] ** 2)) / dof
    try:
        cov = np.linalg.pinv(Jw.T @ Jw)[:N_GLOBAL, :N_GLOBAL] * chi2
        se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:
        se = np.full(N_GLOBAL, np.nan)
    return ArrayFit(
        shift_mm=g[:2].copy(),
        tilt_rad=g[2:4].copy(),
        shift_se_mm=se[:2],
        tilt_se_rad=se[2:4],
        p_n=P,
        heading=psi,
        gap=gap,
        cost_start=cost0,
        cost=_robust(sol.fun**2, huber),
        frames=len(r),
        stations=S,
        nfev=nfev,
        info={"chi2_reduced": round(chi2, 3), "status": int(sol.status)},
    )


def bake(base: ResponseModel, tilts: TiltSet, fit: ArrayFit, **meta: Any) -> ResponseModel:
    """The strut's new table (unfolded) with the fitted shift and tilt: the model of
    :func:`fit_array` sampled on ``base``'s grid, gap layer by gap layer."""
    models = tilts.models_for(base)
    theta = base._theta_rad.copy()
    theta[0], theta[-1] = 1e-4, math.pi - 1e-4
    phi = np.radians(np.arange(base.n_phi) * base.dphi)
    T_, P_ = np.meshgrid(theta, phi, indexing="ij")
    v0 = np.stack([np.sin(T_) * np.cos(P_), np.sin(T_) * np.sin(P_), np.cos(T_)], -1).reshape(-1, 3)
    out = np.empty_like(base.values)
    for i, g in enumerate(base.gap):
        c = float(centre_distance(np.asarray(g)))
        omega = np.array([-fit.shift_mm[1] * 1e-3 / c, fit.shift_mm[0] * 1e-3 / c, 0.0])
        tau = fit.tilt_rad - omega[:2]
        Q = _expm(omega)
        v = v0 @ Q  # Qᵀ v, rows
        gg = np.array([float(g)])
        T, Dx, Dy, Cx, Cy = (m._eval(v[None], gg, False)[0][0] for m in models)
        bv = T + tau[0] * Dx + tau[1] * Dy + 0.5 * tau[0] ** 2 * Cx + 0.5 * tau[1] ** 2 * Cy
        out[i] = (bv @ Q.T).reshape(base.n_theta, base.n_phi, 3)
    info = {**base.meta, **meta, "array_calibration": fit.to_dict()}
    info.pop("refine", None)
    return base.with_values(out, meta=info)
