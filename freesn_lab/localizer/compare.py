"""Two localizer models on the same frames, and whether the candidate may replace the shipped one.

    python -m freesn_lab.localizer.compare --candidate new.onnx [--shipped models/localizer.onnx]

Frames are exactly those of ``freesn eval localizer`` (:mod:`.evaluate`: the same seeds, unseen
struts 100–102 of population 1, nodes of their own, calibrated as the agent calibrates): the
nominal cases at :data:`.evaluate.ARRAY_COUNTS` (no dead sensors and 1–3 dead) and every
robustness condition (:data:`.conditions.ROBUSTNESS`), plus :data:`EXTRA` (a residual offset of
1 mT that calibration did not remove).  Each set is generated once and given to both models, so
the difference is the model's alone.  Only the network is compared (the refinement after it is
the same code for both; ``freesn eval localizer`` reports it).

Rule (:func:`decide`): the candidate ships only if it is no worse nominally — RMS within
:data:`RMS_TOL_DEG` and F1 within :data:`F1_TOL` of the shipped model at 1, 5 and 12 arrays —
and better under the model errors: a lower summed RMS over :data:`MODEL_ERRORS` with no
condition's F1 lower by more than :data:`F1_TOL`.

``--hybrid`` also runs the hybrid (network + refinement + residual search, whose count of
arrays at 12 depends on the network's) for both models on the same frames — ``freesn eval
localizer``'s cases and robustness suite, self-calibrated rows included, without table-LM,
oracle and CRLB (:func:`compare_hybrid`) — and checks the issue's targets on both
(:mod:`.targets`).  Those targets decide what ships (``LOCALIZER_TRAINING.md``, "Shipping
rule"); :func:`decide` stays as the network-only report.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np

from freesn_agent.localizer.model import Localizer

from .conditions import NOMINAL, ROBUSTNESS, Condition
from .datafile import LocalizerData
from .evaluate import ARRAY_COUNTS, EVAL_SEED, EVAL_STRUTS, ROBUST_STRUTS, _metrics, case_data

RMS_TOL_DEG = 0.05
F1_TOL = 0.005
GATE_ARRAYS = (1, 5, 12)
#: conditions beyond the evaluation's own suite (seeds after it)
EXTRA: tuple[Condition, ...] = (
    Condition("residual offset 1 mT (not calibrated away)", offset_mT=1.0, calibrate=False),
)
#: the conditions that are model errors (the nominal row and the detector-guarded one are not)
MODEL_ERRORS = (
    "shell saturation kappa x0.5",
    "array offset 0.5 mm",
    "array tilt 2 deg",
    "sensor offset 0.5 mT, uncalibrated",
    "sensor offset 2 mT, uncalibrated",
    "1-3 stuck sensors",
    "residual offset 1 mT (not calibrated away)",
)


def _run(loc: Localizer, d: LocalizerData) -> dict[str, Any]:
    dead = d.dead if d.dead is not None else np.zeros((len(d), 42), dtype=bool)
    dets = loc.locate_batch(d.readings.astype(np.float64), dead)
    return _metrics([x.p_n for x in dets], d)


def compare(
    candidate: str,
    shipped: str | None = None,
    samples: int = 300,
    robust_samples: int = 300,
    arrays: tuple[int, ...] = ARRAY_COUNTS,
    seed: int = EVAL_SEED,
    log: Any = None,
) -> dict[str, Any]:
    """Metrics of both models per case and condition (module docstring) and :func:`decide`."""
    models = {
        "shipped": Localizer.load(shipped, threads=1),
        "candidate": Localizer.load(candidate, threads=1),
    }
    out: dict[str, Any] = {"cases": {}, "robustness": {}}
    for ci, n in enumerate(arrays):
        for dead in (False, True):
            cond = Condition("nominal", dead=-3) if dead else NOMINAL
            d = case_data(cond, n, samples, seed + 10 * ci + 5 * dead, EVAL_STRUTS)
            name = f"{n}-array{'s' if n > 1 else ''}" + (", 1-3 dead sensors" if dead else "")
            out["cases"][name] = {k: _run(m, d) for k, m in models.items()} | {"arrays": n}
            if log is not None:
                log(json.dumps({name: out["cases"][name]}))
    for j, cond in enumerate(ROBUSTNESS + EXTRA):
        d = case_data(cond, 1, robust_samples, seed + 500 + j, ROBUST_STRUTS)
        out["robustness"][cond.name] = {k: _run(m, d) for k, m in models.items()}
        if log is not None:
            log(json.dumps({cond.name: out["robustness"][cond.name]}))
    out["decision"] = decide(out)
    return out


def compare_hybrid(
    candidate: str,
    shipped: str | None = None,
    samples: int = 300,
    robust_samples: int = 300,
    arrays: tuple[int, ...] = ARRAY_COUNTS,
    selfcal: bool = True,
    log: Any = None,
) -> dict[str, Any]:
    """Network and hybrids of both models on the evaluation's frames (:func:`.evaluate.evaluate`
    with no table-LM, oracle or CRLB), as :func:`.evaluate.summary`, and :func:`.targets.check`
    on each."""
    from . import targets
    from .evaluate import evaluate, summary

    out: dict[str, Any] = {}
    for name, model in (("shipped", shipped), ("candidate", candidate)):
        res = evaluate(
            model,
            samples,
            0,
            0,
            arrays,
            robust_samples,
            log=log,
            selfcal=selfcal,
            robust_baseline_frames=0,
        )
        summ = summary(res, f"compare_hybrid({model or 'shipped'})")
        checks = targets.check(summ)
        out[name] = {**summ, "targets_failed": targets.failures(checks), "targets": checks}
    return out


def decide(res: dict[str, Any]) -> dict[str, Any]:
    """The shipping rule of the module docstring on :func:`compare`'s result."""
    nominal_ok = True
    reasons: list[str] = []
    for name, row in res["cases"].items():
        if row["arrays"] not in GATE_ARRAYS or "dead" in name:
            continue
        s, c = row["shipped"], row["candidate"]
        if c["rms_deg"] > s["rms_deg"] + RMS_TOL_DEG:
            nominal_ok = False
            reasons.append(f"{name}: RMS {c['rms_deg']} > {s['rms_deg']} + {RMS_TOL_DEG}")
        if c["f1"] < s["f1"] - F1_TOL:
            nominal_ok = False
            reasons.append(f"{name}: F1 {c['f1']} < {s['f1']} − {F1_TOL}")
    rows = [res["robustness"][k] for k in MODEL_ERRORS if k in res["robustness"]]
    rms_s = float(sum(r["shipped"]["rms_deg"] for r in rows))
    rms_c = float(sum(r["candidate"]["rms_deg"] for r in rows))
    f1_ok = all(r["candidate"]["f1"] >= r["shipped"]["f1"] - F1_TOL for r in rows)
    better = rms_c < rms_s and f1_ok
    if not better:
        reasons.append(f"model errors: summed RMS {rms_c:.3f} vs {rms_s:.3f}, F1 ok {f1_ok}")
    return {
        "ship": bool(nominal_ok and better),
        "nominal_ok": nominal_ok,
        "better_under_model_errors": better,
        "model_error_rms_sum_deg": {"shipped": round(rms_s, 4), "candidate": round(rms_c, 4)},
        "reasons": reasons,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--candidate", required=True, help="ONNX model to judge")
    p.add_argument("--shipped", default=None, help="ONNX model to beat (default: the shipped one)")
    p.add_argument("--samples", type=int, default=300)
    p.add_argument("--robust-samples", type=int, default=300)
    p.add_argument("--out", default=None, help="write the JSON result here too")
    p.add_argument(
        "--hybrid",
        action="store_true",
        help="also the hybrid of both models and the issue's targets (compare_hybrid)",
    )
    p.add_argument("--no-selfcal", action="store_true", help="--hybrid without self-calibration")
    a = p.parse_args(argv)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    res = compare(a.candidate, a.shipped, a.samples, a.robust_samples, log=log)
    if a.hybrid:
        res["hybrid"] = compare_hybrid(
            a.candidate,
            a.shipped,
            a.samples,
            a.robust_samples,
            selfcal=not a.no_selfcal,
            log=log,
        )
    text = json.dumps(res, indent=2)
    if a.out:
        with open(a.out, "w", encoding="utf-8") as fh:
            fh.write(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
