"""A connector array's field at the sensor radius, shipped as data (``models/response.npz``).

The refinement stage (:mod:`.refine`) fits each detection with a field model; the agent may not
import the simulator, so the model travels as a table produced by the lab
(``python -m freesn_lab.localizer.response_file``, from ``freesn_sim.response.ResponseTable``:
the saturating-shell model of ``freesn_sim/PHYSICS.md``).  A table holds the field
``B (n_gap, n_theta, n_phi, 3)`` (T) of one array at the sensor radius as a function of the
sensor's direction (θ, φ) in the array's own frame V (z = p_n, x = the vehicle's x) and of the gap
(magnets to shell, m); components along V's axes.  The shell is spherically symmetric, so these
three coordinates are all there is.

Lookup: bilinear in (θ, φ), cubic Hermite in the gap (central-difference slopes on the
non-uniform gap nodes) — the interpolation of ``ResponseTable.lookup``, so a table exported
unchanged gives the same numbers (``tests/test_localizer_refine.py``) — written as one gather of
the 16 corner values per point.  The refinement's inner loop (field and Jacobian, the start
grid) runs the same interpolant on a re-laid-out copy of the table (:mod:`.fit_kernel`).

**Compact form** (``fold = True``): the nominal array (2 × 4 magnets, the middle four against the
outer four, symmetric in x and y) has a field mirror-symmetric in both vehicle axes —
``B(−x, y, z) = (−B_x, B_y, B_z)``, ``B(x, −y, z) = (B_x, −B_y, B_z)`` — so only φ ∈ [0°, 90°] is
stored and the sign of the components restored at lookup; the shipped table also stops at the
gap where a connector is no longer attached (6 mm: ``ATTACH_HEIGHT_MAX`` 5 mm + the 0.5 mm
height tolerance).  That is 1.9 MB instead of 9.4 MB.  A calibrated strut's table is not
symmetric and is stored unfolded.

File (``.npz``, no pickles): ``values`` float32, ``gap_m`` float64, ``meta`` 0-d JSON string with
``format`` (= :data:`FORMAT`), ``theta_split_deg``, ``dtheta_fine_deg``, ``dtheta_coarse_deg``,
``dphi_deg``, ``fold``, ``sensor_radius_m`` and free-form provenance (generator, shell and strut
parameters, command) and the refinement settings chosen on the lab's selection set
(``refine``: see :class:`.refine.RefineSettings`).
"""

from __future__ import annotations

import bisect
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..errors import ConfigError

F64 = NDArray[np.float64]
FORMAT = "freesn-response-v1"


@dataclass
class ResponseModel:
    """One array's response table (module docstring)."""

    values: NDArray[np.float32]  # (n_gap, n_theta, n_phi, 3) T
    gap: F64  # (n_gap,) m, increasing, gap[0] = 0
    theta_split: float = 60.0  # deg
    dtheta_fine: float = 0.5  # deg
    dtheta_coarse: float = 2.0  # deg
    dphi: float = 2.0  # deg
    fold: bool = False
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        v = np.ascontiguousarray(self.values, dtype=np.float32)
        if v.ndim != 4 or v.shape[3] != 3 or v.shape[0] != len(self.gap) or len(self.gap) < 2:
            raise ConfigError(
                f"response table: shape {v.shape} does not match {len(self.gap)} gaps"
            )
        if self.fold:  # stored as one quadrant: unfold in memory (4 × the size, no sign logic)
            want_q = round(90.0 / self.dphi) + 1
            if v.shape[2] != want_q:
                raise ConfigError(f"response table: {v.shape[2]} φ nodes, grid gives {want_q}")
            v = unfold_table(v, self.dphi)
        self.values = v
        self.gap = np.asarray(self.gap, dtype=np.float64)
        self.n_gap, self.n_theta, self.n_phi = v.shape[:3]
        n1 = round(self.theta_split / self.dtheta_fine)
        n2 = round((180.0 - self.theta_split) / self.dtheta_coarse)
        if n1 + n2 + 1 != self.n_theta:
            raise ConfigError(f"response table: {self.n_theta} θ nodes, grid gives {n1 + n2 + 1}")
        want_phi = round(360.0 / self.dphi)
        if want_phi != self.n_phi:
            raise ConfigError(f"response table: {self.n_phi} φ nodes, grid gives {want_phi}")
        self._n1 = n1
        self._flat = v.reshape(-1, 3)
        self.gap_max = float(self.gap[-1])
        nodes = np.concatenate(
            [
                np.arange(n1) * self.dtheta_fine,
                self.theta_split + np.arange(n2 + 1) * self.dtheta_coarse,
            ]
        )
        self._theta_rad = np.radians(nodes)
        self._theta_idx = np.arange(self.n_theta, dtype=np.float64)
        self._dth_fine = math.radians(self.dtheta_fine)
        self._dth_coarse = math.radians(self.dtheta_coarse)
        self._inv_dphi = 1.0 / math.radians(self.dphi)
        self._row_offsets = np.array([0, 1, self.n_phi, self.n_phi + 1])
        # corner offsets by φ index (θ0 φ0, θ0 φ1, θ1 φ0, θ1 φ1): φ1 wraps at the last column;
        # index n_phi (φ rounded up to 360°) is column 0 of the same θ row
        corners = np.tile(self._row_offsets, (self.n_phi + 1, 1))
        corners[self.n_phi - 1, 1::2] -= self.n_phi
        corners[self.n_phi] -= self.n_phi
        self._corners = corners
        #: 1 / (θ step) per θ row (rad⁻¹)
        self._inv_dth = np.where(
            np.arange(self.n_theta - 1) < n1, 1.0 / self._dth_fine, 1.0 / self._dth_coarse
        )
        self._gap_list = [float(g) for g in self.gap]
        # bilinear weights per corner (θ0 φ0, θ0 φ1, θ1 φ0, θ1 φ1): w = (a0 + f·a1)
        self._wt0, self._wt1 = np.array([1.0, 1.0, 0.0, 0.0]), np.array([-1.0, -1.0, 1.0, 1.0])
        self._wp0, self._wp1 = np.array([1.0, 0.0, 1.0, 0.0]), np.array([-1.0, 1.0, -1.0, 1.0])

    # ------------------------------------------------------------------ lookup
    def _gap_weights(self, gap: F64, grad: bool) -> tuple[NDArray[np.int64], F64]:
        """Gap node indices ``(n, 4)`` and Hermite weights ``(n, 1|2, 4)`` (value[, d/dgap]).

        Plain Python per row: ``n`` is the number of arrays in a frame (≤ 12), where a dozen
        numpy calls on arrays of one element cost more than the arithmetic."""
        gn = self._gap_list
        last = self.n_gap - 1
        n = len(gap)
        gi = np.empty((n, 4), dtype=np.int64)
        w = np.empty((n, 2 if grad else 1, 4))
        done: dict[float, int] = {}
        for j, g0 in enumerate(gap.tolist()):
            if g0 in done:  # the start grid repeats a few gaps over many headings
                gi[j], w[j] = gi[done[g0]], w[done[g0]]
                continue
            done[g0] = j
            g = min(max(g0, 0.0), self.gap_max)
            i = min(max(bisect.bisect_right(gn, g) - 1, 0), last - 1)
            i0, i3 = max(i - 1, 0), min(i + 2, last)
            x0, x1, x2, x3 = gn[i0], gn[i], gn[i + 1], gn[i3]
            h = x2 - x1
            t = min(max((g - x1) / h, 0.0), 1.0)
            ra, rb = h / (x2 - x0), h / (x3 - x1)
            t2 = t * t
            t3 = t2 * t
            h10, h11 = t3 - 2 * t2 + t, t3 - t2
            gi[j] = (i0, i, i + 1, i3)
            w[j, 0] = (
                -h10 * ra,
                2 * t3 - 3 * t2 + 1 - h11 * rb,
                3 * t2 - 2 * t3 + h10 * ra,
                h11 * rb,
            )
            if grad:
                d10, d11 = 3 * t2 - 4 * t + 1, 3 * t2 - 2 * t
                w[j, 1] = (
                    -d10 * ra / h,
                    (6 * (t2 - t) - d11 * rb) / h,
                    (6 * (t - t2) + d10 * ra) / h,
                    d11 * rb / h,
                )
        return gi, w

    def _cells(self, v: F64) -> tuple[F64, NDArray[np.int64], F64, F64, NDArray[np.int64]]:
        """Table cells of directions ``v (..., 3)``: ``z``, θ row, θ and φ fractions and the flat
        indices ``(..., 4)`` of the cell's corners (θ0 φ0, θ0 φ1, θ1 φ0, θ1 φ1; φ wraps)."""
        z = v[..., 2]
        ut = np.interp(
            np.arccos(np.maximum(np.minimum(z, 1.0), -1.0)), self._theta_rad, self._theta_idx
        )
        it = np.minimum(ut.astype(np.int64), self.n_theta - 2)
        ft = ut - it
        up = np.mod(np.arctan2(v[..., 1], v[..., 0]) * self._inv_dphi, self.n_phi)
        ip = up.astype(np.int64)  # up ≥ 0: truncation is the floor (up may round to n_phi)
        fp: F64 = up - ip
        idx4: NDArray[np.int64] = self._corners.take(ip, axis=0)  # corner offsets, φ wrapped
        idx4 += (it * self.n_phi + ip)[..., None]
        return z, it, ft, fp, idx4

    def _eval(self, v: F64, gap: F64, grad: bool) -> tuple[F64, ...]:
        """At directions ``v (n, s, 3)`` with one gap per row ``gap (n,)``: the field ``B (n, s,
        3)``; with ``grad`` also ``∂B/∂θ``, ``∂B/∂φ / sin θ``, ``e_θ``, ``e_φ`` (each ``(n, s,
        3)``) and ``∂B/∂gap``."""
        n, ns = v.shape[:2]
        z, it, ft, fp, idx4 = self._cells(v)
        gi, wg = self._gap_weights(gap, grad)
        idx = idx4[:, :, None, :] + (gi * (self.n_theta * self.n_phi))[:, None, :, None]
        vals = self._flat.take(idx.ravel(), axis=0).reshape(
            n, ns, 4, 12
        )  # (n, s, gap, corner × xyz)
        C = np.matmul(wg[:, None], vals).reshape(n, ns, -1, 4, 3)  # (n, s, 1|2, corner, xyz)
        # bilinear corner weights, corners (θ0 φ0, θ0 φ1, θ1 φ0, θ1 φ1)
        wt = self._wt0 + ft[..., None] * self._wt1  # (n, s, 4)
        wp = self._wp0 + fp[..., None] * self._wp1
        if not grad:
            B = np.matmul((wt * wp)[..., None, :], C[:, :, 0])[:, :, 0]
            return (B,)
        W = np.empty((n, ns, 4, 4))
        W[..., 0, :] = wt * wp  # value
        dth = np.where(it < self._n1, self._dth_fine, self._dth_coarse)
        W[..., 1, :] = (self._wt1 / dth[..., None]) * wp  # ∂/∂θ
        st = np.sqrt(np.maximum(1.0 - z * z, 1e-12))
        W[..., 2, :] = wt * (self._wp1 * self._inv_dphi / st[..., None])  # ∂/∂φ / sin θ
        out = np.matmul(W[..., :3, :], C[:, :, 0])  # (n, s, 3, 3): B, B_θ, B_φ/sinθ
        Bg = np.matmul(W[..., :1, :], C[:, :, 1])[:, :, 0]
        B, Bt, Bp = out[..., 0, :], out[..., 1, :], out[..., 2, :]
        e_t = v * (z / st)[..., None]
        e_t[..., 2] = -st
        e_p = np.empty_like(v)
        e_p[..., 0] = -v[..., 1] / st
        e_p[..., 1] = v[..., 0] / st
        e_p[..., 2] = 0.0
        return B, Bt, Bp, e_t, e_p, Bg

    def lookup(self, v: F64, gap: F64) -> F64:
        """Field ``(N, 3)`` (T, array frame) at unit directions ``v (N, 3)`` (array frame) and
        gaps ``gap (N,)`` (m, clamped to the table's range)."""
        v = np.asarray(v, dtype=np.float64)
        out: F64 = self._eval(v[:, None, :], np.asarray(gap, dtype=np.float64), False)[0][:, 0]
        return out

    def lookup_grad(self, v: F64, gap: F64) -> tuple[F64, F64, F64]:
        """``(B (N, 3), dB/dv (N, 3, 3), dB/dgap (N, 3))`` at ``v``, ``gap`` (as :meth:`lookup`).

        ``dB/dv[n, c, :]`` is the gradient of component c with respect to the direction v,
        tangent to the sphere (the derivative of the bilinear interpolant, constant in each cell):
        ``∂_θ B e_θ + ∂_φ B e_φ / sin θ``.
        """
        v = np.asarray(v, dtype=np.float64)
        B, Bt, Bp, e_t, e_p, Bg = (
            a[:, 0] for a in self._eval(v[:, None, :], np.asarray(gap, dtype=np.float64), True)
        )
        D = Bt[:, :, None] * e_t[:, None, :] + Bp[:, :, None] * e_p[:, None, :]
        return B, D, Bg

    # ------------------------------------------------------------------ file
    def grid_meta(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "theta_split_deg": self.theta_split,
            "dtheta_fine_deg": self.dtheta_fine,
            "dtheta_coarse_deg": self.dtheta_coarse,
            "dphi_deg": self.dphi,
            "fold": self.fold,
        }

    def stored_values(self) -> NDArray[np.float32]:
        """The values as the file keeps them (one quadrant of φ when ``fold``)."""
        if not self.fold:
            return self.values
        out: NDArray[np.float32] = np.ascontiguousarray(
            self.values[:, :, : round(90.0 / self.dphi) + 1]
        )
        return out

    def with_values(
        self,
        values: NDArray[np.floating[Any]],
        *,
        fold: bool = False,
        meta: dict[str, Any] | None = None,
    ) -> ResponseModel:
        """A table on this one's grid (gaps, θ/φ steps) with other ``values`` (same layout;
        ``fold``: the compact symmetric form) and ``meta`` (default: a copy of this one's)."""
        return replace(
            self,
            values=np.asarray(values, dtype=np.float32),
            fold=fold,
            meta=dict(self.meta) if meta is None else meta,
        )

    def save(self, path: str | Path) -> None:
        meta = {**self.meta, **self.grid_meta()}
        with open(path, "wb") as fh:
            np.savez(
                fh, values=self.stored_values(), gap_m=self.gap, meta=np.array(json.dumps(meta))
            )

    @classmethod
    def load(cls, path: str | Path) -> ResponseModel:
        """Read a response file; one ConfigError naming the file if it is missing or bad."""
        values, gap, meta, _ = read_table_file(
            path, "response model", FORMAT, "python -m freesn_lab.localizer.response_file"
        )
        grid = grid_args(meta, path)
        try:
            return cls(values, gap, *grid, meta)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None


def read_table_file(
    path: str | Path,
    what: str,
    fmt: str,
    export: str | None = None,
    extra: Sequence[str] = (),
) -> tuple[NDArray[np.float32], F64, dict[str, Any], dict[str, NDArray[Any]]]:
    """``(values, gap_m, meta, {key: array for key in extra})`` of an ``.npz`` table file
    (a response model, or a set of them: the shell's κ set, an array's tilt set) whose
    ``meta["format"]`` is ``fmt``; one ConfigError naming the file and what it should be
    (``what``; ``export``: the command that writes one, named when the file is missing)."""
    p = Path(path)
    if export is not None and not p.is_file():
        raise ConfigError(f"{what} {p} not found (export one: {export})")
    try:
        with np.load(p, allow_pickle=False) as z:
            values = np.asarray(z["values"], dtype=np.float32)
            gap = np.asarray(z["gap_m"], dtype=np.float64)
            meta = json.loads(str(z["meta"]))
            more = {k: np.asarray(z[k]) for k in extra}
    except (OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{p}: not a {what} file: {exc}") from None
    if meta.get("format") != fmt:
        raise ConfigError(f"{p}: format {meta.get('format')!r} is not {fmt!r}")
    return values, gap, meta, more


def grid_args(meta: dict[str, Any], path: str | Path) -> tuple[float, float, float, float, bool]:
    """``(theta_split, dtheta_fine, dtheta_coarse, dphi, fold)`` of a table file's ``meta``
    (:meth:`ResponseModel.grid_meta`); ConfigError naming the file and a missing key."""
    try:
        return (
            float(meta["theta_split_deg"]),
            float(meta["dtheta_fine_deg"]),
            float(meta["dtheta_coarse_deg"]),
            float(meta["dphi_deg"]),
            bool(meta["fold"]),
        )
    except KeyError as exc:
        raise ConfigError(f"{path}: meta: missing {exc}") from None


def unfold_table(quadrant: NDArray[np.floating], dphi: float) -> NDArray[np.float32]:
    """The full φ range ``(..., 360/dphi, 3)`` of a quadrant φ ∈ [0°, 90°] ``(..., 90/dphi + 1,
    3)`` of a mirror-symmetric array (module docstring: the signs of B_x, B_y)."""
    q = round(90.0 / dphi)
    n = 4 * q
    j = np.arange(n)
    a = np.where(j <= q, j, np.where(j <= 2 * q, 2 * q - j, np.where(j <= 3 * q, j - 2 * q, n - j)))
    sx = np.where((j > q) & (j < 3 * q), -1.0, 1.0)
    sy = np.where(j > 2 * q, -1.0, 1.0)
    out = quadrant[..., a, :] * np.stack([sx, sy, np.ones(n)], axis=1)
    return np.ascontiguousarray(out, dtype=np.float32)


def fold_table(values: NDArray[np.floating], dphi: float) -> NDArray[np.float32]:
    """φ ∈ [0°, 90°] of a full table ``(..., n_phi, 3)`` sampled every ``dphi`` from 0°, averaged
    over the four mirror images (exact for a symmetric array: module docstring)."""
    n = values.shape[-2]
    q = round(90.0 / dphi)
    if q * 4 != n or not math.isclose(q * dphi, 90.0):
        raise ValueError(f"cannot fold {n} φ nodes of {dphi}° into quadrants")
    j = np.arange(q + 1)
    a = values[..., j, :]
    b = values[..., (2 * q - j) % n, :] * np.array([-1.0, 1.0, 1.0])  # φ → 180° − φ
    c = values[..., (-j) % n, :] * np.array([1.0, -1.0, 1.0])  # φ → −φ
    d = values[..., (2 * q + j) % n, :] * np.array([-1.0, -1.0, 1.0])  # φ → 180° + φ
    out: NDArray[np.float32] = (0.25 * (a + b + c + d)).astype(np.float32)
    return out
