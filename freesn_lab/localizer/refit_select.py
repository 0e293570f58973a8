"""Choose the robust refit's move limit on the selection set, and write it into the response file.

    python -m freesn_lab.localizer.refit_select --model freesn_agent/models/localizer.onnx \\
        --response freesn_agent/models/response.npz

The refit (:mod:`freesn_agent.localizer.refit`) fits a rejected array once more, without the
sensors whose residual is an outlier (> ``refit_outlier`` σ, at most ``refit_drop``), for
``refit_iter`` iterations, and accepts it within ``refit_move_deg`` of the network's answer.
``refit_drop`` is the largest number of faulty sensors the issue's conditions plant (3) and
``refit_iter`` enough to converge from a 5° start (the LM's step is ≤ 2.9°); neither is tuned.
``refit_outlier``, ``refit_move_deg`` and ``refit_max_rms`` are chosen on the grid
:data:`OUTLIERS_SIGMA` × :data:`MOVES_DEG` × :data:`REFIT_RMS`, with the network that ships
(``--model``: the move limit depends on how far off it can be).  The rule: **among the triples
under which no model-error subset gets worse than without the refit, the one that minimises
the hybrid's RMS pooled over the in-model subsets** (ties: the larger threshold, the smaller
move, the smaller residual limit; no such triple: no refit).

Selection set (never the evaluation's): struts :data:`.response_file.SELECT_STRUTS` of
population :data:`.response_file.SELECT_VARIATION_SEED`, nodes of their own (seed :data:`SEED`),
refined with the strut's calibrated table (``hybrid``) and with the nominal one
(``hybrid_nominal``).  In-model subsets (the model holds for the sensors that work): 1 and 5
arrays, 1–3 dead sensors; 1–3 stuck sensors with and without the agent's stuck detector.
Model-error subsets (the model does not hold: the refit must leave the fallback alone): shell
κ × 0.5, arrays tilted 2° or shifted 0.5 mm, an uncalibrated 0.5 mT per-sensor offset.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from freesn_agent.localizer.model import Localizer
from freesn_agent.localizer.refine import Refiner
from freesn_agent.localizer.refit import refit
from freesn_agent.localizer.response_model import ResponseModel

from . import baselines as bl
from .conditions import Condition, case
from .response_file import SELECT_NODES, SELECT_STRUTS, SELECT_VARIATION_SEED, record_selection
from .train import matched_errors

SEED = 5200
FRAMES = 150
#: grids: the outlier threshold (σ) and the refit's move limit (deg)
OUTLIERS_SIGMA = (20.0, 30.0, 50.0, 100.0)
MOVES_DEG = (6.0, 8.0, 10.0, 15.0)
#: the refit's residual limit (normalised RMS; the first fit's ``max_rms`` is 3.9)
REFIT_RMS = (1.0, 1.5, 2.0, 3.0)
IN_MODEL: tuple[tuple[str, Condition, int], ...] = (
    ("1 array, 1-3 dead", Condition("nominal", dead=-3), 1),
    ("5 arrays, 1-3 dead", Condition("nominal", dead=-3), 5),
    ("1-3 stuck", Condition("stuck", stuck=-3), 1),
    ("1-3 stuck, stuck detector", Condition("stuck det", stuck=-3, stuck_detector=True), 1),
)
MODEL_ERROR: tuple[tuple[str, Condition, int], ...] = (
    ("kappa x0.5", Condition("kappa", kappa_scale=0.5), 1),
    ("tilt 2 deg", Condition("tilt", tilt_deg=2.0), 1),
    ("shift 0.5 mm", Condition("shift", shift_mm=0.5), 1),
    ("offset 0.5 mT, uncalibrated", Condition("off", offset_mT=0.5, calibrate=False), 1),
)
Pair = tuple[float, float, float]  # (refit_outlier σ, refit_move_deg, refit_max_rms)


def _errors(est: list[Any], d: Any) -> np.ndarray:
    """Matched central-angle errors (deg) of ``est`` on ``d``."""
    return matched_errors(est, d)[1]


def run_subset(
    loc: Localizer,
    base: Refiner,
    variants: dict[Pair, Refiner],
    models: bl.Models,
    d: Any,
    calibrated: bool,
) -> tuple[list[Any], list[Any], dict[Pair, list[Any]]]:
    """Per frame the network's ``p_n``, the refinement's without a refit (``base``: refinement
    only, no residual search — the refit changes the refinement's answers, the search starts
    from them) and, per pair, with the refit (:func:`~freesn_agent.localizer.refit.refit` on
    ``base``'s first fit with that pair's settings)."""
    dead = d.dead if d.dead is not None else np.zeros((len(d), 42), dtype=bool)
    r = d.readings.astype(np.float64)
    dets = loc.locate_batch(r, dead)
    net: list[Any] = []
    hyb: list[Any] = []
    out: dict[Pair, list[Any]] = {k: [] for k in variants}
    for i, det in enumerate(dets):
        net.append(det.p_n)
        if len(det) == 0:
            hyb.append(det.p_n)
            for v in out.values():
                v.append(det.p_n)
            continue
        mods = models.identify(det.p_n, d, i) if calibrated else None
        alive = bl.usable(r[i], dead[i])
        p0 = base.refine(r[i], alive, det, mods).p_n
        hyb.append(p0)
        fit = base.last
        assert fit is not None
        mm = base._models(mods, len(det))
        for key, ref in variants.items():
            again = refit(ref, r[i], alive, fit, det.p_n, mm) if not fit.ok.all() else None
            out[key].append(
                p0 if again is None else np.where(again.ok[:, None], again.p_n, det.p_n)
            )
    return net, hyb, out


def _sha256(model: str | None) -> str:
    """The ONNX file's sha256 (the shipped one for None)."""
    from freesn_agent.localizer.model import default_model_path

    return hashlib.sha256(Path(model or default_model_path()).read_bytes()).hexdigest()


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e**2))) if len(e) else 0.0


def select(model: str | None, nominal: ResponseModel, log: Any = None) -> dict[str, Any]:
    """The refit's outlier threshold and move limit, and their record (module docstring)."""
    loc = Localizer.load(model, threads=1)
    models = bl.Models(SELECT_VARIATION_SEED)
    s0 = bl.hybrid_refiner(nominal).settings
    base = Refiner(nominal, replace(s0, refit_iter=0))
    pairs = [(o, m, q) for o in OUTLIERS_SIGMA for m in MOVES_DEG for q in REFIT_RMS]
    variants = {
        (o, m, q): Refiner(nominal, replace(s0, refit_outlier=o, refit_move_deg=m, refit_max_rms=q))
        for o, m, q in pairs
    }
    t0 = time.perf_counter()
    rows: dict[str, Any] = {}
    pooled_base: list[np.ndarray] = []
    pooled: dict[Pair, list[np.ndarray]] = {k: [] for k in pairs}
    worse: dict[Pair, list[str]] = {k: [] for k in pairs}
    for j, (name, cond, n) in enumerate(IN_MODEL + MODEL_ERROR):
        d = case(
            cond,
            n,
            FRAMES,
            SEED + j,
            SELECT_STRUTS,
            SELECT_VARIATION_SEED,
            SELECT_NODES,
            min_separation_deg=55.0,
        )
        in_model = j < len(IN_MODEL)
        for calibrated in (True, False):
            key = f"{name}, {'hybrid' if calibrated else 'hybrid_nominal'}"
            net, hyb, out = run_subset(loc, base, variants, models, d, calibrated)
            e0 = _errors(hyb, d)
            row: dict[str, Any] = {
                "frames": len(d),
                "in_model": in_model,
                "network_rms_deg": round(_rms(_errors(net, d)), 4),
                "no_refit_rms_deg": round(_rms(e0), 4),
                "refit_rms_deg": {},
            }
            if in_model:
                pooled_base.append(e0)
            for k in pairs:
                e = _errors(out[k], d)
                row["refit_rms_deg"][f"{k[0]:g}σ {k[1]:g}° {k[2]:g}"] = round(_rms(e), 4)
                if in_model:
                    pooled[k].append(e)
                elif _rms(e) > _rms(e0) + 1e-9:
                    worse[k].append(key)
            rows[key] = row
            if log is not None:
                el = round(time.perf_counter() - t0, 1)
                log(json.dumps({"subset": key, **row, "elapsed_s": el}, ensure_ascii=False))
    base_rms = round(_rms(np.concatenate(pooled_base)), 4)
    score = {k: round(_rms(np.concatenate(pooled[k])), 4) for k in pairs}
    allowed = [k for k in pairs if not worse[k] and score[k] < base_rms]
    best = min(allowed, key=lambda k: (score[k], -k[0], k[1], k[2])) if allowed else None
    return {
        "refit_iter": s0.refit_iter if best is not None else 0,
        "refit_outlier": best[0] if best is not None else s0.refit_outlier,
        "refit_move_deg": best[1] if best is not None else s0.refit_move_deg,
        "refit_max_rms": best[2] if best is not None else s0.refit_max_rms,
        "refit_drop": s0.refit_drop,
        "selection": {
            "rule": "(refit_outlier, refit_move_deg, refit_max_rms) = the grid triple minimising "
            "the hybrid's RMS pooled over the in-model subsets, among those under which no "
            "model-error subset gets worse than without the refit (ties: larger threshold, "
            "smaller move, smaller residual limit; none: no refit, refit_iter 0)",
            "model": model or "shipped",
            "model_sha256": _sha256(model),
            "struts": list(SELECT_STRUTS),
            "variation_seed": SELECT_VARIATION_SEED,
            "seed": SEED,
            "nodes": SELECT_NODES,
            "frames_per_subset": FRAMES,
            "outliers_sigma": list(OUTLIERS_SIGMA),
            "moves_deg": list(MOVES_DEG),
            "refit_rms": list(REFIT_RMS),
            "in_model_rms_deg_no_refit": base_rms,
            "in_model_rms_deg_by_pair": {
                f"{k[0]:g}σ {k[1]:g}° {k[2]:g}": v for k, v in score.items()
            },
            "model_error_subsets_worse_by_pair": {
                f"{k[0]:g}σ {k[1]:g}° {k[2]:g}": v for k, v in worse.items() if v
            },
            "subsets": rows,
        },
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m freesn_lab.localizer.refit_select", description=__doc__.splitlines()[0]
    )
    p.add_argument("--model", default=None, help="ONNX network the refit is chosen for")
    p.add_argument("--response", default="freesn_agent/models/response.npz")
    p.add_argument("--dry-run", action="store_true", help="print the choice, write nothing")
    a = p.parse_args(argv)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    nominal = ResponseModel.load(a.response)
    sel = select(a.model, nominal, log)
    keys = ("refit_iter", "refit_outlier", "refit_move_deg", "refit_max_rms", "refit_drop")
    chosen = {k: sel[k] for k in keys}
    out: dict[str, Any] = {"refine": chosen, "selection": sel["selection"]}
    if not a.dry_run:
        cmd = (
            f"python -m freesn_lab.localizer.refit_select --model {a.model} --response {a.response}"
        )
        out |= record_selection(nominal, a.response, "refine", chosen, sel["selection"], cmd)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
