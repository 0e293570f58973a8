"""The table-LM baseline alone on ``freesn eval localizer``'s frames (a quick look, no network).

    python -m freesn_lab.localizer.baseline_eval [--method order|peaks] [--frames 100]

The same frames as :mod:`.evaluate` (seeds, unseen struts 100–102 of population 1, nodes of
their own, calibrated as the agent calibrates): the nominal cases (1, 2, 5, 12 arrays, without
and with 1–3 dead sensors; the first ``--frames`` frames, as the evaluation's
``--baseline-frames``) and every robustness condition (one array, the first
``--robust-frames``), optionally the after-self-calibration rows (``--selfcal``; the network
starts those calibrations, as in the evaluation).  Per row: RMS, p95, F1, TP/FP/FN and the
baseline's CPU ms per frame.  ``--method peaks`` runs the former peak-rule baseline
(:func:`.baselines.table_lm_peaks`), ``order`` the model-order selection
(:func:`.baselines.table_lm`).  Nothing here chooses anything: it reports.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import numpy as np

from . import baselines as bl
from .conditions import NOMINAL, ROBUSTNESS, Condition
from .datafile import LocalizerData
from .evaluate import (
    ARRAY_COUNTS,
    EVAL_NODES,
    EVAL_SEED,
    EVAL_STRUTS,
    EVAL_VARIATION_SEED,
    MATCH_DEG,
    ROBUST_STRUTS,
    case_data,
)
from .train import match_metrics


def run_rows(d: LocalizerData, models: bl.Models, method: str, frames: int) -> dict[str, Any]:
    """The baseline on the first ``frames`` frames of ``d``: metrics and CPU ms per frame."""
    ref = bl.hybrid_refiner(models.nominal)
    fn = bl.table_lm if method == "order" else bl.table_lm_peaks
    n = min(frames, len(d))
    dead = d.dead if d.dead is not None else np.zeros((len(d), 42), dtype=bool)
    r = d.readings.astype(np.float64)
    t0 = time.process_time()
    est = [
        fn(ref, r[i], bl.usable(r[i], dead[i]), lambda p, i=i: models.identify(p, d, i))
        for i in range(n)
    ]
    t = time.process_time() - t0
    m = match_metrics(est, d.subset(slice(0, n)), MATCH_DEG)
    return {
        "rms_deg": round(m["rms_deg"], 4),
        "p95_deg": round(m["p95_deg"], 4),
        "f1": round(m["f1"], 4),
        "tp_fp_fn": [m["tp"], m["fp"], m["fn"]],
        "frames": n,
        "cpu_ms_per_frame": round(1e3 * t / max(n, 1), 1),
    }


def evaluate_baseline(
    method: str = "order",
    frames: int = 100,
    robust_frames: int = 300,
    arrays: tuple[int, ...] = ARRAY_COUNTS,
    selfcal: bool = False,
    seed: int = EVAL_SEED,
    log: Any = None,
) -> list[dict[str, Any]]:
    """Rows as in the module docstring (the evaluation's seeds)."""
    models = bl.Models(EVAL_VARIATION_SEED)
    rows: list[dict[str, Any]] = []

    def emit(row: dict[str, Any]) -> None:
        rows.append(row)
        if log is not None:
            log(json.dumps(row))

    for ci, n in enumerate(arrays):
        for dead in (False, True):
            cond = Condition("nominal", dead=-3) if dead else NOMINAL
            d = case_data(cond, n, frames, seed + 10 * ci + 5 * dead, EVAL_STRUTS)
            name = f"{n}-array{'s' if n > 1 else ''}" + (", 1-3 dead sensors" if dead else "")
            emit({"case": name, **run_rows(d, models, method, frames)})
    ev = None
    for j, cond in enumerate(ROBUSTNESS):
        d = case_data(cond, 1, robust_frames, seed + 500 + j, ROBUST_STRUTS)
        emit({"condition": cond.name, **run_rows(d, models, method, robust_frames)})
        if selfcal:
            from .evaluate import Evaluator
            from .selfcal_eval import SELFCAL, selfcal_models

            if cond.name not in SELFCAL:
                continue
            ev = ev or Evaluator(None)
            sm, _ = selfcal_models(
                ev, cond, seed + 500 + j, ROBUST_STRUTS, EVAL_VARIATION_SEED, EVAL_NODES
            )
            row = run_rows(d, sm, method, robust_frames)
            emit({"condition": f"{cond.name}, self-calibrated", **row})
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m freesn_lab.localizer.baseline_eval", description=__doc__.splitlines()[0]
    )
    p.add_argument("--method", choices=("order", "peaks"), default="order")
    p.add_argument("--frames", type=int, default=100, help="frames per nominal case")
    p.add_argument("--robust-frames", type=int, default=300, help="frames per robustness row")
    p.add_argument("--arrays", default="1,2,5,12")
    p.add_argument("--selfcal", action="store_true", help="also the self-calibrated rows")
    a = p.parse_args(argv)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    arrays = tuple(int(x) for x in a.arrays.split(","))
    rows = evaluate_baseline(a.method, a.frames, a.robust_frames, arrays, a.selfcal, log=log)
    print(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
