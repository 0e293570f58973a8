"""Choose the residual search's gate on the selection set, and write it into the response file.

    python -m freesn_lab.localizer.residual_select --response freesn_agent/models/response.npz

The search (:mod:`freesn_agent.localizer.residual`) runs the network again only when the field
the refined arrays leave over exceeds ``gate_T`` on a sensor away from them.  The gate decides
cost, not what is found: a frame under the gate is one a lower gate would have searched.  So one
pass per frame with the gate open records the search's answer and the frame's gate statistic,
and every gate on the grid :data:`GATES_MT` is scored from it.  The rule: the **largest gate
that loses no array the open search finds** (equal TP and FP counts on every in-model subset),
halved for margin.

Selection set (never the evaluation's): struts :data:`.response_file.SELECT_STRUTS` of
population :data:`.response_file.SELECT_VARIATION_SEED`, nodes of their own (seed
:data:`SEED`), 5 and 12 arrays on a node (12 as a jittered icosahedron, as the evaluation
places them), without and with 1–3 dead sensors, each refined with the strut's calibrated table
(``hybrid``) and with the nominal one (``hybrid_nominal``).  Model-error subsets (shell κ × 0.5,
arrays tilted 2° and shifted 0.5 mm, 5 arrays) check that the search adds no false array when
the model does not hold; their counts are recorded with the choice.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import numpy as np

from freesn_agent.localizer.model import Localizer
from freesn_agent.localizer.postprocess import Detections
from freesn_agent.localizer.residual import ResidualSearch, SearchSettings
from freesn_agent.localizer.response_model import ResponseModel

from . import baselines as bl
from .conditions import NOMINAL, Condition, case
from .response_file import SELECT_NODES, SELECT_STRUTS, SELECT_VARIATION_SEED, record_selection
from .train import matched_errors

SEED = 5100
#: gate grid (mT); 0 = always search
GATES_MT = (0.0, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5)
SUBSETS: tuple[tuple[str, Condition, int], ...] = (
    ("5 arrays", NOMINAL, 5),
    ("5 arrays, 1-3 dead", Condition("nominal", dead=-3), 5),
    ("12 arrays", NOMINAL, 12),
    ("12 arrays, 1-3 dead", Condition("nominal", dead=-3), 12),
)
MODEL_ERROR: tuple[tuple[str, Condition, int], ...] = (
    ("kappa x0.5, 5 arrays", Condition("shell saturation kappa x0.5", kappa_scale=0.5), 5),
    ("tilt 2 deg, 5 arrays", Condition("array tilt 2 deg", tilt_deg=2.0), 5),
    ("shift 0.5 mm, 5 arrays", Condition("array offset 0.5 mm", shift_mm=0.5), 5),
)


def _frames(cond: Condition, n: int, samples: int, seed: int) -> Any:
    from .evaluate import _icosahedral_positions

    kw: dict[str, Any] = {"min_separation_deg": 55.0}
    args = (cond, n, samples, seed, SELECT_STRUTS, SELECT_VARIATION_SEED, SELECT_NODES)
    if n >= 10:
        with _icosahedral_positions():
            return case(*args, **kw)
    return case(*args, **kw)


def _counts(est: list[Any], d: Any) -> tuple[int, int, int]:
    return matched_errors(est, d)[2]


def run_subset(
    loc: Localizer, models: bl.Models, d: Any, calibrated: bool
) -> tuple[list[Any], list[Any], list[float], int]:
    """Per frame: the refined detections, the searched ones (gate open), the gate statistic;
    and the number of arrays the search added or restarted."""
    ref = bl.hybrid_refiner(models.nominal)
    srch = ResidualSearch(ref, SearchSettings(gate_T=0.0))
    dead = d.dead if d.dead is not None else np.zeros((len(d), 42), dtype=bool)
    r = d.readings.astype(np.float64)
    dets = loc.locate_batch(r, dead)
    before, after, stat = [], [], []
    added = 0
    for i, det in enumerate(dets):
        alive = bl.usable(r[i], dead[i])
        if len(det) == 0:
            before.append(det.p_n)
            after.append(det.p_n)
            stat.append(0.0)
            continue
        mods = models.identify(det.p_n, d, i) if calibrated else None
        out = ref.refine(r[i], alive, Detections(det.p_n, det.score, det.triangle), mods)
        got, _ = srch.extend(loc.detect, r[i], alive, det, out, mods)  # type: ignore[arg-type]
        before.append(out.p_n)
        after.append(got.p_n)
        stat.append(srch.last.max_residual_T)
        added += srch.last.added
    return before, after, stat, added


def select(samples: int = 150, log: Any = None) -> dict[str, Any]:
    """The gate and its record (module docstring)."""
    loc = Localizer.load(threads=1)
    models = bl.Models(SELECT_VARIATION_SEED)
    t0 = time.perf_counter()
    rows: dict[str, Any] = {}
    lost_by_gate = dict.fromkeys(GATES_MT, 0)
    for j, (name, cond, n) in enumerate(SUBSETS + MODEL_ERROR):
        d = _frames(cond, n, samples, SEED + j)
        for calibrated in (True, False):
            key = f"{name}, {'hybrid' if calibrated else 'hybrid_nominal'}"
            before, after, stat, added = run_subset(loc, models, d, calibrated)
            tp0, fp0, fn0 = _counts(before, d)
            tp1, fp1, fn1 = _counts(after, d)
            row: dict[str, Any] = {
                "frames": len(d),
                "refined_tp_fp_fn": [tp0, fp0, fn0],
                "searched_tp_fp_fn": [tp1, fp1, fn1],
                "added": added,
            }
            if (name, cond, n) in SUBSETS:
                for g in GATES_MT:
                    est = [
                        a if s >= g * 1e-3 else b
                        for a, b, s in zip(after, before, stat, strict=True)
                    ]
                    tp, fp, _ = _counts(est, d)
                    lost_by_gate[g] += abs(tp - tp1) + abs(fp - fp1)
                row["searched_share_by_gate_mT"] = {
                    str(g): round(float(np.mean(np.array(stat) >= g * 1e-3)), 3) for g in GATES_MT
                }
            rows[key] = row
            if log is not None:
                el = round(time.perf_counter() - t0, 1)
                log(json.dumps({"subset": key, **row, "elapsed_s": el}))
    ok = [g for g in GATES_MT if lost_by_gate[g] == 0]
    gate_mt = 0.5 * max(ok)
    return {
        "gate_T": round(gate_mt * 1e-3, 6),
        "selection": {
            "rule": "the largest gate on the grid that changes no TP/FP count of the open "
            "search on the in-model subsets, halved",
            "struts": list(SELECT_STRUTS),
            "variation_seed": SELECT_VARIATION_SEED,
            "seed": SEED,
            "nodes": SELECT_NODES,
            "gates_mT": list(GATES_MT),
            "changed_counts_by_gate_mT": {str(g): v for g, v in lost_by_gate.items()},
            "subsets": rows,
        },
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m freesn_lab.localizer.residual_select", description=__doc__.splitlines()[0]
    )
    p.add_argument("--response", default="freesn_agent/models/response.npz")
    p.add_argument("--samples", type=int, default=150, help="frames per subset")
    p.add_argument("--dry-run", action="store_true", help="print the choice, write nothing")
    a = p.parse_args(argv)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    sel = select(a.samples, log)
    settings = {**SearchSettings().to_dict(), "gate_T": sel["gate_T"]}
    out = {"search": settings, "selection": sel["selection"]}
    if not a.dry_run:
        model = ResponseModel.load(a.response)
        model.meta["search"] = {}  # replaced whole, as before
        cmd = (
            "python -m freesn_lab.localizer.residual_select "
            f"--response {a.response} --samples {a.samples}"
        )
        out |= record_selection(model, a.response, "search", settings, sel["selection"], cmd)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
