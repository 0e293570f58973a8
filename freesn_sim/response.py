"""Response tables of one connector's array: the field at the sensor radius by (θ, φ, gap).

The field of one array at the sensor radius depends only on the sensor's direction in the array's
own frame and on the gap, because the shell is spherically symmetric.  Two table families hold it
(shell model applied, free-space part from magpylib), per strut connector:

* :class:`ResponseTable` on a :class:`TableGrid` — the localizer datasets'
  (``freesn_lab.localizer.dataset``): bilinear in (θ, φ), cubic in the gap; superposing tables
  leaves out the interaction of arrays through the shell's saturation.
* :class:`ConnectorResponse` on a :class:`MotionGrid` — the pose field model's
  (:mod:`freesn_sim.posefield`): tricubic, plus the tables of the first-order interaction through
  the saturation (PHYSICS.md, "Field model for moving connectors").

The earth's field enters through the l = 1 transmission T_1 (linear regime, 45 µT ≪ saturation).
Tables are cached on disk if ``FREESN_SIM_CACHE`` names a directory (default
``~/.cache/freesn_sim``; ``FREESN_SIM_CACHE=`` empty disables it) — response tables also in
memory — keyed by a hash of everything they depend on, so equal inputs give byte-identical results
with or without a cache.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import json
import math
import os
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.special import roots_legendre

from freesn_agent.ids import Side
from freesn_agent.spec import SPEC, ModuleSpec

from .field import ArrayPose, free_field
from .shell import ShellModel
from .variation import StrutVariation

F64 = NDArray[np.float64]

#: keys the table cache and is recorded in dataset metadata; bump when the physics changes (the
#: string keeps the name of the module the tables were first built in, so caches stay valid)
GENERATOR = "freesn_sim.dataset v2"

#: Highest magnet height (m) at which a connector is taken to stay attached.  Assumed: half of
#: the lifter's upper range (Table I, 10 mm); Fig. 2a shows the attraction falling steeply with
#: distance and the connector detaches "by retracting the magnets until the magnetic attraction is
#: small enough" (Sec. II-B).  The world's detach threshold (KINEMATICS.md) should match it.
ATTACH_HEIGHT_MAX = 0.005


def attached_height_range(spec: ModuleSpec = SPEC) -> tuple[float, float]:
    """``(min, max)`` magnet height (m) of an attached connector: Table I minimum to
    :data:`ATTACH_HEIGHT_MAX`."""
    return (spec.magnet_height_min, min(ATTACH_HEIGHT_MAX, spec.magnet_height_max))


def _two_step_nodes(x_max: float, x_split: float, d1: float, d2: float) -> F64:
    """Nodes 0, d1, …, x_split (step d1) then x_split + d2, …, x_max (step d2)."""
    n1 = round(x_split / d1)
    n2 = round((x_max - x_split) / d2)
    out: F64 = np.concatenate([np.arange(n1) * d1, x_split + np.arange(n2 + 1) * d2])
    return out


def _two_step_index(x: F64, x_split: float, d1: float, d2: float) -> F64:
    """Continuous index of ``x`` into :func:`_two_step_nodes`."""
    n1 = round(x_split / d1)
    out: F64 = np.where(x < x_split, x / d1, n1 + (x - x_split) / d2)
    return out


@dataclass(frozen=True)
class TableGrid:
    """Sampling of a :class:`ResponseTable`: θ (deg) fine near the array, coarse beyond; φ (deg)
    uniform; gap (m) fine near contact, where saturation sets in, coarse beyond.

    The defaults keep the table within ≈ 1e-3 of the direct model's largest sensor field
    (``tests/test_sim_dataset.py``; ``bench/bench_sim_dataset.py`` reports the error).
    """

    theta_split: float = 60.0
    dtheta_fine: float = 0.5
    dtheta_coarse: float = 2.0
    dphi: float = 2.0
    # gap segments (end m, step m): saturation sets in sharply as the magnets approach the shell
    gap_segments: tuple[tuple[float, float], ...] = (
        (0.001, 0.000125),
        (0.002, 0.00025),
        (0.004, 0.0005),
        (0.011, 0.001),  # Table I 10 mm + the height-offset tolerance
    )

    @property
    def theta(self) -> F64:
        t = _two_step_nodes(180.0, self.theta_split, self.dtheta_fine, self.dtheta_coarse)
        out: F64 = np.deg2rad(t)
        return out

    @property
    def phi(self) -> F64:
        out: F64 = np.deg2rad(np.arange(round(360.0 / self.dphi)) * self.dphi)
        return out

    @property
    def gap(self) -> F64:
        nodes = [0.0]
        for end, step in self.gap_segments:
            n = max(1, round((end - nodes[-1]) / step))
            nodes += list(nodes[-1] + (end - nodes[-1]) * np.arange(1, n + 1) / n)
        return np.array(nodes)

    def theta_index(self, theta: F64) -> F64:
        """Continuous index into :attr:`theta` for angles ``theta`` (rad)."""
        return _two_step_index(
            np.rad2deg(theta), self.theta_split, self.dtheta_fine, self.dtheta_coarse
        )


class ResponseTable:
    """Field ``(n_gap, n_theta, n_phi, 3)`` (T) of one connector's array at the sensor radius.

    Coordinates: θ, φ are the polar angles of the sensor direction in the array frame V
    (z = p_n, x = the vehicle's x); components are along V's axes; the gap is
    ``max(0, magnet_height + height_offset)`` (:meth:`freesn_sim.field.ArrayPose.gap`).
    Build with :meth:`build`; look up with :meth:`lookup`.
    """

    def __init__(self, values: NDArray[np.float32], tgrid: TableGrid) -> None:
        self.values = values
        self.tgrid = tgrid
        self._flat = values.reshape(-1, 3)
        self.n_gap, self.n_theta, self.n_phi = values.shape[:3]
        self._gap_nodes = tg_nodes = tgrid.gap
        if len(tg_nodes) != self.n_gap or self.n_gap < 2:
            raise ValueError("ResponseTable: values do not match the grid's gap nodes")

    @staticmethod
    def build(
        variation: StrutVariation,
        side: Side,
        shell: ShellModel | None,
        spec: ModuleSpec = SPEC,
        tgrid: TableGrid | None = None,
    ) -> ResponseTable:
        """Compute the table (≈ 1 s CPU per gap value at l_max = 160 on one core)."""
        tg = tgrid or TableGrid()
        theta = tg.theta.copy()
        theta[0] = 1e-4  # the pole itself is singular in (θ, φ); 1e-4 rad = 5.3 µm at r_s
        theta[-1] = math.pi - 1e-4
        phi = tg.phi
        rs = spec.sensor_radius
        T, P = np.meshgrid(theta, phi, indexing="ij")
        pts = rs * np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1)
        pts = pts.reshape(-1, 3)
        z = np.array([0.0, 0.0, 1.0])
        out = np.empty((len(tg.gap), len(theta), len(phi), 3), dtype=np.float32)
        for i, gap in enumerate(tg.gap):
            # array frame = node frame here: p_n = +z, heading 0 gives R_n_v = I
            pose = ArrayPose(z, 0.0, float(gap) - variation.side(side)[2], variation, side)
            b = free_field([pose], pts, spec).reshape(len(theta), len(phi), 3)
            if shell is not None:
                sp, nrm = shell.surface_points(None)
                br = np.sum(free_field([pose], sp, spec) * nrm, axis=-1)
                c = shell.correction_coefficients(br.reshape(shell.unit_grid.shape[:2]))
                b = b + shell.field_on_polar_grid(c, rs, theta, phi)
            out[i] = b
        return ResponseTable(out, tg)

    def lookup(self, v: F64, gap: F64) -> F64:
        """Field ``(N, 3)`` (T, array frame) at unit directions ``v (N, 3)`` (array frame) and
        gaps ``gap (N,)`` (m).  Bilinear in (θ, φ), cubic Hermite in the gap; gaps beyond the
        table's range are clamped to it (callers check)."""
        tg = self.tgrid
        theta = np.arccos(np.clip(v[:, 2], -1.0, 1.0))
        phi = np.arctan2(v[:, 1], v[:, 0])
        ut = tg.theta_index(theta)
        it = np.clip(np.floor(ut).astype(np.int64), 0, self.n_theta - 2)
        ft = np.clip(ut - it, 0.0, 1.0)
        up = np.mod(np.rad2deg(phi) / tg.dphi, self.n_phi)
        ip = np.floor(up).astype(np.int64) % self.n_phi
        fp = up - np.floor(up)
        ip1 = (ip + 1) % self.n_phi
        gn = self._gap_nodes
        ig = np.clip(np.searchsorted(gn, gap, side="right") - 1, 0, self.n_gap - 2)
        # cubic Hermite on the non-uniform gap nodes with central-difference slopes
        # (Catmull-Rom where the nodes are uniform); nodes ig-1, ig, ig+1, ig+2, clamped
        i0, i1 = np.maximum(ig - 1, 0), ig
        i2, i3 = ig + 1, np.minimum(ig + 2, self.n_gap - 1)
        h = gn[i2] - gn[i1]
        s = np.clip((np.clip(gap, 0.0, gn[-1]) - gn[i1]) / h, 0.0, 1.0)
        s2, s3 = s * s, s * s * s
        h00, h10 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s
        h01, h11 = -2 * s3 + 3 * s2, s3 - s2
        ca = h10 * h / (gn[i2] - gn[i0])
        cb = h11 * h / (gn[i3] - gn[i1])
        wg = (-ca, h00 - cb, h01 + ca, cb)
        gidx = (i0, i1, i2, i3)
        nt, npz = self.n_theta, self.n_phi
        acc = np.zeros((len(v), 3))
        for g, w in zip(gidx, wg, strict=True):
            base_g = g * nt
            for dt, wt in ((0, 1.0 - ft), (1, ft)):
                row = (base_g + it + dt) * npz
                b = (1.0 - fp)[:, None] * self._flat[row + ip] + fp[:, None] * self._flat[row + ip1]
                acc += (w * wt)[:, None] * b
        return acc


# ---------------------------------------------------------------------- table cache

_MEM_CACHE: dict[str, ResponseTable] = {}


def _cache_dir() -> Path | None:
    v = os.environ.get("FREESN_SIM_CACHE")
    if v is None:
        return Path.home() / ".cache" / "freesn_sim"
    return Path(v) if v else None


def _cache_key(
    head: str,
    variation: StrutVariation,
    side: Side,
    shell: ShellModel | None,
    spec: ModuleSpec,
    grid: Any,
) -> str:
    """24 hex digits of SHA-256 over everything a cached table depends on: ``head`` (generator
    version, code hash), the spec, the grid dataclass, the shell parameters, side, variation."""
    h = hashlib.sha256()
    h.update(head.encode())
    h.update(json.dumps(asdict(spec), sort_keys=True, default=str).encode())
    h.update(json.dumps(asdict(grid), sort_keys=True).encode())
    h.update(json.dumps(None if shell is None else asdict(shell.params), sort_keys=True).encode())
    h.update(np.int64(int(side)).tobytes())
    for a in (variation.remanence_scale, variation.offset, variation.height_offset):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return h.hexdigest()[:24]


def _table_key(
    variation: StrutVariation, side: Side, shell: ShellModel | None, spec: ModuleSpec, tg: TableGrid
) -> str:
    return _cache_key(GENERATOR, variation, side, shell, spec, tg)


def _save_atomic(path: Path, write: Any) -> None:
    """``write(fh)`` into ``path`` through a temporary file and a rename (concurrent readers
    never see half a file); a cache that cannot be written is only slower."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        with open(tmp, "wb") as fh:
            write(fh)
        os.replace(tmp, path)
    except OSError:
        pass


def response_table(
    variation: StrutVariation,
    side: Side,
    shell: ShellModel | None,
    spec: ModuleSpec = SPEC,
    tgrid: TableGrid | None = None,
) -> ResponseTable:
    """:meth:`ResponseTable.build`, cached in memory and on disk (module docstring)."""
    tg = tgrid or TableGrid()
    key = _table_key(variation, side, shell, spec, tg)
    if key in _MEM_CACHE:
        return _MEM_CACHE[key]
    d = _cache_dir()
    path = d / f"table-{key}.npy" if d is not None else None
    table = None
    if path is not None and path.exists():
        try:
            vals = np.load(path, allow_pickle=False)
            if vals.shape == (len(tg.gap), len(tg.theta), len(tg.phi), 3):
                table = ResponseTable(vals, tg)
        except (OSError, ValueError):
            table = None
    if table is None:
        table = ResponseTable.build(variation, side, shell, spec, tg)
        if path is not None:
            values = table.values
            _save_atomic(path, lambda fh: np.save(fh, values))
    _MEM_CACHE[key] = table
    return table


# ---------------------------------------------------------------------- connector responses
#: keys the connector-response cache with the code of field.py, shell.py and this file; bump
#: when the tables' layout or meaning changes
MOTION_GENERATOR = "freesn_sim.response connector v1"

#: gap nodes (end m, step m) of the connector tables: the whole lifter range (Table I 10 mm plus
#: the ±0.5 mm height-offset tolerance); PHYSICS.md measures their interpolation error
MOTION_GAPS: tuple[tuple[float, float], ...] = ((0.001, 0.00025), (0.002, 0.0005), (0.011, 0.001))

N_MOMENTS = 6  #: moments φ_m of the interaction (:func:`moments`)


def moments(x: F64, y: F64) -> F64:
    """Monomials ``(6, ...)`` 1, x, y, x², xy, y² of tangent coordinates ``x, y`` (rad):
    ``(x, y) = θ (cos φ, sin φ)`` with θ, φ the polar angles in the array frame."""
    one = np.ones_like(x)
    out: F64 = np.stack([one, x, y, x * x, x * y, y * y])
    return out


@dataclass(frozen=True)
class MotionGrid:
    """Sampling of a :class:`ConnectorResponse` (the tables share the gap nodes; PHYSICS.md):
    ``field`` tricubic, ``load`` and ``interaction`` bilinear in angle; ``stencil_radius`` (rad)
    and ``stencil_rings``: where an external field is sampled over the patch (1 + 3r(r+1)
    points); ``window`` (rad): cosine taper of the patch kernels."""

    field: TableGrid = TableGrid(
        dtheta_fine=1.0, dtheta_coarse=3.0, dphi=3.0, gap_segments=MOTION_GAPS
    )
    load: TableGrid = TableGrid(
        dtheta_fine=2.0, dtheta_coarse=2.0, dphi=4.0, gap_segments=MOTION_GAPS
    )
    interaction: TableGrid = TableGrid(
        dtheta_fine=2.0, dtheta_coarse=6.0, dphi=6.0, gap_segments=MOTION_GAPS
    )
    stencil_radius: float = 0.4
    stencil_rings: int = 4
    window: tuple[float, float] = (0.5, 0.8)

    def __post_init__(self) -> None:
        segs = {self.field.gap_segments, self.load.gap_segments, self.interaction.gap_segments}
        if len(segs) != 1:
            raise ValueError("MotionGrid: the three tables must share their gap nodes")
        if len(self.field.phi) % 2:
            raise ValueError("MotionGrid: the field grid needs an even number of φ nodes")
        if not 0.0 < self.window[0] < self.window[1] <= math.pi:
            raise ValueError("MotionGrid: window must satisfy 0 < start < end ≤ π")

    @property
    def gap(self) -> F64:
        """Gap nodes (m)."""
        return self.field.gap

    def stencil(self) -> tuple[F64, F64]:
        """Stencil of the interaction: tangent coordinates ``(M, 2)`` (rad) and unit vectors
        ``(M, 3)`` in the array frame; the centre plus ring k = 1…r of 6k points at radius
        ``stencil_radius · k / r`` (odd rings turned by half a step)."""
        t, p = [0.0], [0.0]
        r = self.stencil_rings
        for k in range(1, r + 1):
            n = 6 * k
            t += [self.stencil_radius * k / r] * n
            p += list((np.arange(n) + 0.5 * (k % 2)) * 2.0 * math.pi / n)
        th, ph = np.array(t), np.array(p)
        xy: F64 = np.stack([th * np.cos(ph), th * np.sin(ph)], axis=-1)
        u: F64 = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
        return xy, u


def _polar_points(tg: TableGrid, radius: float) -> tuple[F64, F64, F64]:
    """``(θ, φ, points (nθ·nφ, 3))`` of a table grid at ``radius`` (m); θ = 0 and π are moved
    by 1e-4 rad, where the polar grid is singular (5 nm at the sensor radius)."""
    theta = tg.theta.copy()
    theta[0], theta[-1] = 1e-4, math.pi - 1e-4
    phi = tg.phi
    T, P = np.meshgrid(theta, phi, indexing="ij")
    pts = radius * np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1)
    return theta, phi, pts.reshape(-1, 3)


def _pole_rows(a: NDArray[np.float32]) -> None:
    """Replace the rows θ = 0 and π of a table ``(n_gap, nθ, nφ, ...)`` (sampled 1e-4 rad off
    the pole, 5.3 µm at the sensor radius, where the near field changes by up to 0.5 % around
    the ring) by their mean over φ: the pole value to second order, the same for every φ."""
    for i in (0, -1):
        a[:, i] = a[:, i].mean(axis=1, keepdims=True)


def saturation_fraction(x: F64) -> tuple[F64, F64]:
    """``(s, ds/dx)`` of the shell's saturation fraction ``s = tanh(x)/x`` at ``x = D/d_c``
    (:meth:`freesn_sim.shell.ShellModel.correction_coefficients`; series near 0)."""
    small = np.abs(x) < 1e-4
    xs = np.where(small, 1.0, x)
    t = np.tanh(xs)
    s = np.where(np.abs(x) < 1e-6, 1.0 - x * x / 3.0, np.tanh(x) / np.where(x == 0, 1.0, x))
    ds = np.where(small, -2.0 * x / 3.0, (xs * (1.0 - t * t) - t) / (xs * xs))
    return s, ds


class ConnectorResponse:
    """One strut connector's tables for the pose field model, array at the pole (p_n = +z,
    heading 0: array frame = table frame), on a :class:`MotionGrid`; float32, SI units.

    * ``field (n_gap, nθ, nφ, 3)`` T: field at the sensor radius (free space + shell) in the
      array frame, as :class:`ResponseTable` but on ``mgrid.field``.
    * ``load (n_gap, nθ, nφ, 2)`` T: the linear sheet's shielding ``d`` and load ``D``
      (``shell.py``) of this array on the shell r = a, on ``mgrid.load``.
    * ``inter (n_gap, nθ, nφ, 2, 6, 3)`` T/T: field at the sensor radius of the harmonic
      extension of ``K_q φ_m`` on ``mgrid.interaction``: K_1 = 1 − s(D) (the saturated patch
      passes an external shielding ``d_ext`` unshielded), K_2 = −s'(D)·d (an external load
      ``D_ext`` shifts the saturation), windowed; φ_m from :func:`moments`.
    * ``proj (n_gap, 2, 6, M)``: maps an external ``(d_ext, D_ext)`` sampled at the stencil to
      its moments, least squares weighted by ∫|K_q| over each stencil point's cell.

    ``inter`` and ``proj`` (the patch response) are built only with ``patch_response=True``
    (else their first axis is empty); the pose field model takes them from the nominal array.
    Build with :meth:`build` (or the cached :func:`connector_response`).
    """

    def __init__(
        self,
        field: NDArray[np.float32],
        load: NDArray[np.float32],
        inter: NDArray[np.float32],
        proj: F64,
        mgrid: MotionGrid,
    ) -> None:
        mg, ng = mgrid, len(mgrid.gap)
        npatch = len(inter)
        for name, a, shape in (
            ("field", field, (ng, len(mg.field.theta), len(mg.field.phi), 3)),
            ("load", load, (ng, len(mg.load.theta), len(mg.load.phi), 2)),
            ("inter", inter, (npatch, len(mg.interaction.theta), len(mg.interaction.phi), 2, 6, 3)),
            ("proj", proj, (npatch, 2, N_MOMENTS, len(mg.stencil()[0]))),
        ):
            if a.shape != shape or npatch not in (0, ng):
                raise ValueError(f"ConnectorResponse: {name} has shape {a.shape}, want {shape}")
        self.field, self.load, self.inter, self.proj = field, load, inter, proj
        self.mgrid = mg
        self.patch_response = npatch > 0

    @property
    def nbytes(self) -> int:
        return int(self.field.nbytes + self.load.nbytes + self.inter.nbytes + self.proj.nbytes)

    @staticmethod
    def build(
        variation: StrutVariation,
        side: Side,
        shell: ShellModel | None,
        spec: ModuleSpec = SPEC,
        mgrid: MotionGrid | None = None,
        patch_response: bool = True,
    ) -> ConnectorResponse:
        """Compute the tables: one shell solve per gap node (≈ 0.9 s CPU at l_max 160 with the
        patch response, 0.6 s without; 0.35 s at 96, one core).  ``shell`` None: free space
        (no load, no interaction)."""
        mg = mgrid or MotionGrid()
        gaps = mg.gap
        ng = len(gaps)
        npatch = ng if patch_response else 0
        rs = spec.sensor_radius
        fth, fph, fpts = _polar_points(mg.field, rs)
        lth, lph, lunit = _polar_points(mg.load, 1.0)
        ith, iph, _ = _polar_points(mg.interaction, rs)
        st_xy, _st_u = mg.stencil()
        field = np.empty((ng, len(fth), len(fph), 3), dtype=np.float32)
        load = np.zeros((ng, len(lth), len(lph), 2), dtype=np.float32)
        inter = np.zeros((npatch, len(ith), len(iph), 2, N_MOMENTS, 3), dtype=np.float32)
        proj = np.zeros((npatch, 2, N_MOMENTS, len(st_xy)))
        off = variation.side(side)[2]
        z = np.array([0.0, 0.0, 1.0])
        poses = [ArrayPose(z, 0.0, float(g) - off, variation, side) for g in gaps]
        for i, pose in enumerate(poses):
            field[i] = free_field([pose], fpts, spec).reshape(field.shape[1:])
        if shell is None:
            _pole_rows(field)
            return ConnectorResponse(field, load, inter, proj, mg)

        sat = shell.params.saturation and patch_response
        u = shell.unit_grid  # (nθ, nφ, 3), computation frame = array frame
        cos_t = np.clip(u[..., 2], -1.0, 1.0)
        th_g = np.arccos(cos_t)
        ph_g = np.arctan2(u[..., 1], u[..., 0])
        xg, yg = th_g * np.cos(ph_g), th_g * np.sin(ph_g)
        w0, w1 = mg.window
        win = np.clip((w1 - th_g) / (w1 - w0), 0.0, 1.0)
        win = 0.5 - 0.5 * np.cos(math.pi * win)
        mom_g = moments(xg, yg)  # (6, nθ, nφ)
        area = np.repeat(roots_legendre(shell.params.l_max + 1)[1][:, None], u.shape[1], 1)
        area = area * (2.0 * math.pi / u.shape[1])
        # Voronoi cells of the stencil points on the quadrature grid (tangent coordinates)
        r_cell = mg.stencil_radius * (1.0 + 0.5 / mg.stencil_rings)
        in_disc = th_g < r_cell
        pxy = np.stack([xg[in_disc], yg[in_disc]], axis=-1)
        cell = np.argmin(((pxy[:, None, :] - st_xy[None, :, :]) ** 2).sum(-1), axis=1)
        phi_st = moments(st_xy[:, 0], st_xy[:, 1]).T  # (M, 6)
        T, al = shell.T[:, None], shell.alpha[:, None]
        kappa = float(shell.alpha[-1] - shell.T[-1])  # high-order limit of α_l − T_l
        sp, nrm = shell.surface_points(None)
        c_corr, c_lin, c_rest, c_int, br_load = [], [], [], [], []
        for i, pose in enumerate(poses):
            br = np.sum(free_field([pose], sp, spec) * nrm, axis=-1).reshape(u.shape[:2])
            c_corr.append(shell.correction_coefficients(br))
            c_free = shell.analyse(br)
            c_lin.append(c_free * T)
            c_rest.append(c_free * (al - T - kappa))
            bl = np.sum(free_field([pose], shell.a * lunit, spec) * lunit, axis=-1)
            br_load.append(bl.reshape(len(lth), len(lph)))
            if not sat:
                continue
            d = br - shell.synthesise_grid(c_free * T)
            s, ds = saturation_fraction(shell.synthesise_grid(c_free * (al - T)) / shell.capacity)
            kern = np.stack([(1.0 - s) * win, -ds / shell.capacity * d * win])  # (2, nθ, nφ)
            c = shell.analyse(kern[:, None] * mom_g[None])  # (2, 6, L+1, L+1)
            c[..., 0, :] = 0.0
            c_int.append(c)
            for q in range(2):
                wq = np.bincount(cell, weights=(np.abs(kern[q]) * area)[in_disc],
                                 minlength=len(st_xy))  # fmt: skip
                sw = np.sqrt(wq)
                proj[i, q] = np.linalg.pinv(phi_st * sw[:, None]) * sw[None, :]
        field += shell.field_on_polar_grid(np.stack(c_corr), rs, fth, fph).astype(np.float32)
        # the load on the shell, written so that the near-singular free-space part stays exact:
        # d = B_r − Σ T_l B_r,l and D = κ B_r + Σ (α_l − T_l − κ) B_r,l (radial part at r → a)
        r_a, lu = shell.a * (1.0 - 1e-9), lunit.reshape(len(lth), len(lph), 3)
        lin = np.sum(shell.field_on_polar_grid(np.stack(c_lin), r_a, lth, lph) * lu, axis=-1)
        rest = np.sum(shell.field_on_polar_grid(np.stack(c_rest), r_a, lth, lph) * lu, axis=-1)
        brl = np.stack(br_load)
        load[..., 0] = brl - lin
        load[..., 1] = kappa * brl + rest
        if sat:
            g = shell.field_on_polar_grid(np.stack(c_int), rs, ith, iph)  # (ng, 2, 6, nθ, nφ, 3)
            inter[:] = np.moveaxis(g, (1, 2), (3, 4))
        for a in (field, load, inter):
            _pole_rows(a)
        return ConnectorResponse(field, load, inter, proj, mg)


def _is_docstring(stmt: ast.stmt) -> bool:
    return (
        isinstance(stmt, ast.Expr)
        and isinstance(stmt.value, ast.Constant)
        and isinstance(stmt.value.value, str)
    )


@functools.cache
def _source_hash() -> str:
    """Hash of the code of the modules the connector tables come from: their syntax trees
    without docstrings, so that editing a comment or a docstring keeps the cache."""
    from . import field as _field
    from . import shell as _shell

    h = hashlib.sha256()
    for mod in (_field, _shell, sys.modules[__name__]):
        tree = ast.parse(Path(mod.__file__ or "").read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            body = getattr(node, "body", None)
            if isinstance(body, list) and body and _is_docstring(body[0]):
                node.body = body[1:] or [ast.Pass()]  # type: ignore[attr-defined]
        h.update(ast.dump(tree, annotate_fields=False).encode())
    return h.hexdigest()


def connector_key(
    variation: StrutVariation,
    side: Side,
    shell: ShellModel | None,
    spec: ModuleSpec = SPEC,
    mgrid: MotionGrid | None = None,
    patch_response: bool = True,
) -> str:
    """Cache key of a :class:`ConnectorResponse`: everything it depends on (generator, code of
    the physics modules, spec, grid, shell parameters, side, the strut's variation, whether the
    patch response is in it)."""
    mg = mgrid or MotionGrid()
    head = f"{MOTION_GENERATOR} patch={patch_response}" + _source_hash()
    return _cache_key(head, variation, side, shell, spec, mg)


def connector_response(
    variation: StrutVariation,
    side: Side,
    shell: ShellModel | None,
    spec: ModuleSpec = SPEC,
    mgrid: MotionGrid | None = None,
    cache_dir: str | Path | None = None,
    patch_response: bool = True,
) -> ConnectorResponse:
    """:meth:`ConnectorResponse.build`, cached on disk: in ``cache_dir`` if given, else in
    ``FREESN_SIM_CACHE`` (module docstring), one ``connector-<key>.npz`` (≈ 10 MB) per connector.
    Not cached in memory: :class:`freesn_sim.posefield.PoseFieldModel` holds its tables."""
    mg = mgrid or MotionGrid()
    key = connector_key(variation, side, shell, spec, mg, patch_response)
    d = Path(cache_dir) if cache_dir is not None else _cache_dir()
    path = d / f"connector-{key}.npz" if d is not None else None
    resp = None
    if path is not None and path.exists():
        try:
            with np.load(path, allow_pickle=False) as z:
                resp = ConnectorResponse(z["field"], z["load"], z["inter"], z["proj"], mg)
        except (OSError, ValueError, KeyError):
            resp = None
    if resp is None:
        resp = ConnectorResponse.build(variation, side, shell, spec, mg, patch_response)
        if path is not None:
            r = resp
            _save_atomic(
                path,
                lambda fh: np.savez(fh, field=r.field, load=r.load, inter=r.inter, proj=r.proj),
            )
    return resp
