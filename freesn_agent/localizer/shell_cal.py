"""Node response self-calibration: how this node's shell saturates, from its own frames.

The refinement (:mod:`.refine`) fits each array with a response table built for the *nominal*
shell (``freesn_sim/PHYSICS.md``: 0.8 mm low-carbon steel, μ_r 1000, saturation capacity
``d_c = κ·2·t·B_s/ρ`` with κ = 1.5).  A real shell differs — its steel's permeability and
saturation, its thickness — and all of these act through one number to first order, the flux
the sheet can divert before it saturates, i.e. κ·t·B_s: with κ × 0.5 the nominal table is so
wrong that even a fit started at the true pose misses by 0.58° (``models/localizer.json``,
oracle) and the hybrid falls back to the network on 84 % of the frames.

**What is estimated.**  One scale ``s`` of the shell's capacity (κ·t·B_s relative to nominal),
from ``N`` ordinary frames of the node with connectors attached at unknown poses: a
:class:`KappaSet` holds the nominal array's table at a few scales (made by the lab,
``python -m freesn_lab.localizer.selfcal kappa-set``); :func:`kappa_costs` fits every frame
with every table — the refiner's Levenberg–Marquardt, poses free per frame, started at the
network's detections — and sums a robust residual that is the same for every candidate
(each axis normalised by ``σ² = σ_noise² + σ_offset² + (ε·|b_measured|)²`` — the *measured*
field, so that a table predicting larger fields does not buy itself larger tolerances — Huber
knee 3σ, as in the refinement).  :func:`choose` takes the grid's best scale, then searches
the interval between its neighbours (bounded Brent in ``ln s``) over blends of the two
enclosing tables, linear in ``ln s`` (:meth:`KappaSet.blend`), and keeps the best.  The cost is
far from parabolic: at contact (gap 0, where most attached arrays sit) the shell saturates and
a 10 % error in the capacity costs ×8 in residual, so the grid alone is not enough — and the
blend of 0.4 and 0.55 at 0.5 is within 3 % in cost of the exact κ × 0.5 table (0.3 mT of
82 mT at most in the values).

**What it changes.**  The node's table (:class:`NodeResponse`, ``node-<id>.response.npz`` next
to the zero-field calibration ``node-<id>.magcal.json``) replaces the shipped nominal one as the
refiner's model, and its difference from the nominal table is added to every identified
strut's table (:class:`.strut_tables.StrutTables` ``correction``): the strut's manufacturing
variation and the node's shell are nearly independent corrections of the nominal field.

**Cost.**  One fit per frame and candidate: 40 frames of one array take ≈ 2 s of one core here
(5 grid tables and ≈ 12 blends; ``freesn calibrate node --shell`` prints it); 15–40 frames
suffice (``tests/test_localizer_selfcal.py``; LOCALIZER_TRAINING.md, "Self-calibration").

File (``.npz``, no pickles): a :class:`~.response_model.ResponseModel` file whose ``meta``
carries ``node_response`` = {``scale``, ``scales``, ``costs``, ``frames``, ``created``,
``module``}.  A kappa set is one ``.npz``: ``values (m, n_gap, n_theta, n_phi|quadrant, 3)``
float32, ``gap_m``, ``scales``, ``meta`` (the grid of :meth:`.ResponseModel.grid_meta`).
"""

from __future__ import annotations

import datetime
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize_scalar

from ..errors import ConfigError
from .refine import Refiner, RefineSettings
from .response_model import ResponseModel, grid_args, read_table_file

F64 = NDArray[np.float64]
B64 = NDArray[np.bool_]
FORMAT = "freesn-kappa-set-v1"
#: LM iterations per calibration fit (more than the stream's 3: the start may be 1° off)
CAL_ITER = 8


@dataclass
class KappaSet:
    """Response tables of the nominal array for shells of capacity ``scales`` × nominal."""

    scales: F64  # (m,) increasing, one of them 1.0 (the shipped table's shell)
    models: list[ResponseModel]  # (m,) same grid

    def __post_init__(self) -> None:
        self.scales = np.asarray(self.scales, dtype=np.float64)
        if len(self.scales) != len(self.models) or len(self.scales) < 2:
            raise ConfigError("kappa set: need ≥ 2 scales, one table each")
        if np.any(np.diff(self.scales) <= 0) or np.any(self.scales <= 0):
            raise ConfigError(f"kappa set: scales must be positive, increasing: {self.scales}")
        shapes = {m.values.shape for m in self.models}
        if len(shapes) != 1:
            raise ConfigError(f"kappa set: tables of different shapes {shapes}")

    @property
    def nominal(self) -> ResponseModel:
        """The table at scale 1 (the shipped table's shell)."""
        j = int(np.argmin(np.abs(np.log(self.scales))))
        if not math.isclose(float(self.scales[j]), 1.0, rel_tol=1e-9):
            raise ConfigError("kappa set: no table at scale 1.0")
        return self.models[j]

    def blend(self, scale: float, meta: dict[str, Any] | None = None) -> ResponseModel:
        """The table at ``scale``: linear in ``ln s`` between the two enclosing tables (clamped
        to the set's range)."""
        x = np.log(self.scales)
        xs = min(max(math.log(scale), float(x[0])), float(x[-1]))
        j = min(max(int(np.searchsorted(x, xs)) - 1, 0), len(x) - 2)
        w = (xs - x[j]) / (x[j + 1] - x[j])
        a, b = self.models[j], self.models[j + 1]
        vals = ((1.0 - w) * a.values + w * b.values).astype(np.float32)
        if a.fold:  # keep the compact form: a blend of symmetric tables is symmetric
            vals = np.ascontiguousarray(vals[:, :, : round(90.0 / a.dphi) + 1])
        return a.with_values(vals, fold=a.fold, meta={**self.nominal.meta, **(meta or {})})

    def save(self, path: str | Path, **meta: Any) -> None:
        m0 = self.models[0]
        vals = np.stack([m.stored_values() for m in self.models])
        info = {**meta, **m0.grid_meta(), "format": FORMAT, "refine": m0.meta.get("refine", {})}
        info["nominal_meta"] = self.nominal.meta
        with open(path, "wb") as fh:
            np.savez(
                fh,
                values=vals,
                gap_m=m0.gap,
                scales=self.scales,
                meta=np.array(json.dumps(info, default=str)),
            )

    @classmethod
    def load(cls, path: str | Path) -> KappaSet:
        vals, gap, meta, more = read_table_file(
            path,
            "kappa set",
            FORMAT,
            "python -m freesn_lab.localizer.selfcal kappa-set",
            ("scales",),
        )
        scales = np.asarray(more["scales"], dtype=np.float64)
        nominal_meta = dict(meta.get("nominal_meta", {}))
        grid = grid_args(meta, path)
        models = [
            ResponseModel(v, gap, *grid, {**nominal_meta, "kappa_scale": float(s)})
            for v, s in zip(vals, scales, strict=True)
        ]
        return cls(scales, models)


def calibration_refiner(model: ResponseModel) -> Refiner:
    """A refiner for calibration fits: the file's settings, no warm starts, no acceptance
    limits (every frame counts), :data:`CAL_ITER` iterations."""
    s = RefineSettings.from_meta(model.meta)
    return Refiner(
        model,
        replace(s, warm_deg=0.0, max_rms=math.inf, max_move_deg=math.inf, max_iter=CAL_ITER),
    )


def frame_cost(refiner: Refiner, fit: Any, readings: F64, use: B64) -> float:
    """Robust cost of a fit's predicted field against ``readings (42, 3)`` on the usable axes
    ``use (42, 3)``, normalised by the *measured* field (module docstring)."""
    s = refiner.settings
    meas = np.where(use, readings, 0.0)
    noise = np.array([s.noise_xy, s.noise_xy, s.noise_z]) ** 2 + s.offset_sigma**2
    sig2 = noise + s.rel_error**2 * (meas * meas).sum(axis=1, keepdims=True)
    r = (fit.pred - meas) / np.sqrt(sig2)
    a = np.abs(r[use])
    c = s.huber
    return float(np.sum(np.where(a > c, 2 * c * a - c * c, a * a)))


def kappa_costs(
    models: Sequence[ResponseModel],
    readings: F64,
    alive: B64,
    starts: Sequence[F64],
) -> F64:
    """Summed robust cost ``(m,)`` of ``N`` frames under each candidate table.

    ``readings (N, 42, 3)`` T (calibrated: offsets removed; NaN = no value), ``alive (N, 42)``
    usable sensors, ``starts[i] (k_i, 3)`` the network's detections of frame i (frames without
    one are skipped).  Each frame is fitted afresh with each table (poses free per frame)."""
    out = np.zeros(len(models))
    for j, mdl in enumerate(models):
        ref = calibration_refiner(mdl)
        for i, p0 in enumerate(starts):
            if len(p0) == 0:
                continue
            r = readings[i]
            fin = np.isfinite(r)
            use = fin & alive[i][:, None] & (np.abs(np.where(fin, r, 0.0)) < ref.settings.clip)
            fit = ref.fit(r, alive[i], np.asarray(p0, dtype=np.float64))
            out[j] += frame_cost(ref, fit, np.where(fin, r, 0.0), use)
    return out


@dataclass
class KappaChoice:
    scale: float  # chosen capacity scale (κ̂ / κ_nominal)
    model: ResponseModel  # the node's table at that scale
    costs: F64  # (m,) summed cost per candidate of the set
    cost: float  # summed cost of the chosen table
    frames: int  # frames that had a detection


def choose(
    kset: KappaSet,
    readings: F64,
    alive: B64,
    starts: Sequence[F64],
    module: str = "",
    xatol: float = 0.01,
) -> KappaChoice:
    """Self-calibrate one node's shell scale from its frames (module docstring)."""
    costs = kappa_costs(kset.models, readings, alive, starts)
    n = sum(1 for p in starts if len(p))
    if n == 0:
        raise ConfigError("shell self-calibration: no frame with a detected array")
    x = np.log(kset.scales)
    j = int(np.argmin(costs))
    scale, model, cost = float(kset.scales[j]), kset.models[j], float(costs[j])
    # the cost is far from parabolic in ln s near contact (saturation): a bounded 1-D search
    # over the blends between the grid best's neighbours (Brent, ≈ 10–15 cost evaluations)
    lo, hi = float(x[max(j - 1, 0)]), float(x[min(j + 1, len(x) - 1)])
    memo: dict[float, float] = {}

    def f(xs: float) -> float:
        if xs not in memo:
            memo[xs] = float(kappa_costs([kset.blend(math.exp(xs))], readings, alive, starts)[0])
        return memo[xs]

    res = minimize_scalar(f, bounds=(lo, hi), method="bounded", options={"xatol": xatol})
    xs = float(res.x)
    if f(xs) < cost:
        scale, model, cost = math.exp(xs), kset.blend(math.exp(xs)), f(xs)
    now = datetime.datetime.now(datetime.UTC).replace(microsecond=0)
    info = {
        "scale": round(scale, 5),
        "scales": [float(s) for s in kset.scales],
        "costs": [round(float(c), 2) for c in costs],
        "search": {f"{math.exp(k):.4f}": round(v, 2) for k, v in sorted(memo.items())},
        "cost": round(cost, 2),
        "frames": n,
        "module": module,
        "created": now.isoformat().replace("+00:00", "Z"),
    }
    out = kset.blend(scale) if model is kset.models[j] else model
    out.meta = {**kset.nominal.meta, "node_response": info}
    return KappaChoice(scale, out, costs, cost, n)


class NodeResponse:
    """A node's self-calibrated table (``node-<id>.response.npz``) and its correction of the
    strut tables (module docstring)."""

    def __init__(self, model: ResponseModel, nominal: ResponseModel) -> None:
        if model.values.shape != nominal.values.shape:
            raise ConfigError(
                f"node response: table shape {model.values.shape} differs from the nominal "
                f"{nominal.values.shape}"
            )
        self.model = model
        #: (n_gap, n_theta, n_phi, 3) T: node table − nominal table, added to strut tables
        self.correction: NDArray[np.float32] = (model.values - nominal.values).astype(np.float32)

    @property
    def scale(self) -> float:
        return float(self.model.meta.get("node_response", {}).get("scale", 1.0))

    @staticmethod
    def path_for(magcal_path: Path) -> Path:
        """``node-<id>.response.npz`` next to ``node-<id>.magcal.json``."""
        name = magcal_path.name.removesuffix(".magcal.json")
        return magcal_path.with_name(name + ".response.npz")

    @classmethod
    def load(cls, path: str | Path, nominal: ResponseModel) -> NodeResponse:
        m = ResponseModel.load(path)
        if "node_response" not in m.meta:
            raise ConfigError(f"{path}: not a node response file (no meta.node_response)")
        return cls(m, nominal)


def load_node_response(cfg: Any, opts: Any, nominal: ResponseModel) -> NodeResponse | None:
    """The node's :class:`NodeResponse` next to its offsets file (``node-<id>.response.npz``),
    or None when the shell was not self-calibrated (the agent refines on ``nominal``)."""
    from .options import calibration_path

    if not all(hasattr(cfg, k) for k in ("kind", "module_id", "epoch_file")):
        return None  # a config built in code without a module identity: nowhere to look
    cal_path = calibration_path(cfg, opts)[0]
    if cal_path is None:
        return None
    path = NodeResponse.path_for(cal_path)
    return NodeResponse.load(path, nominal) if path.is_file() else None
