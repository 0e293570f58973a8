"""The targets of issue 14 checked on an evaluation summary (:func:`.evaluate.summary`).

* nominal (no dead sensors): hybrid RMS ≤ :data:`NOMINAL_HYBRID_RMS_DEG` at 1 / 5 / 12 arrays
  and F1 ≥ :data:`NOMINAL_F1` at every array count evaluated;
* every robustness condition of :data:`ROBUST_ROWS` (after calibration where the condition is
  an offset; the agent's stuck detector on): RMS ≤ :data:`ROBUST_RMS_FACTOR` × the same
  estimator's nominal row and F1 ≥ :data:`ROBUST_F1`, for the network and for the hybrid (the
  hybrid on the ``", self-calibrated"`` row where the evaluation has one: a shell or array error
  is for the node to measure, ``LOCALIZER_TRAINING.md``);
* the hybrid never worse than the network alone (RMS, every case and condition).

Sans-IO: a dict in, a list of checks out; :mod:`.compare` runs the evaluations.
"""

from __future__ import annotations

from typing import Any

NOMINAL_HYBRID_RMS_DEG = {1: 0.2, 5: 0.4, 12: 0.6}
NOMINAL_F1 = 0.999
ROBUST_RMS_FACTOR = 2.0
ROBUST_F1 = 0.99
#: robustness rows that the targets count (uncalibrated offsets and stuck chips without the
#: detector are reported, not targets)
ROBUST_ROWS = (
    "shell saturation kappa x0.5",
    "array offset 0.5 mm",
    "array tilt 2 deg",
    "sensor offset 0.5 mT, calibrated",
    "sensor offset 2 mT, calibrated",
    "1-3 stuck sensors, stuck detector",
)
SELFCAL_SUFFIX = ", self-calibrated"


def _check(what: str, value: float, limit: float, upper: bool = True) -> dict[str, Any]:
    ok = value <= limit if upper else value >= limit
    return {"what": what, "value": round(value, 4), "limit": round(limit, 4), "ok": bool(ok)}


def check(summary: dict[str, Any]) -> list[dict[str, Any]]:
    """Every target of the module docstring on ``summary`` (cases keyed ``"1-array"``,
    ``"12-arrays"`` …; robustness keyed by condition); rows the summary lacks are skipped."""
    out: list[dict[str, Any]] = []
    cases = summary.get("cases", {})
    for name, row in cases.items():
        if "dead" in name or "hybrid" not in row:
            continue
        n = int(name.split("-")[0])
        if n in NOMINAL_HYBRID_RMS_DEG:
            out.append(
                _check(f"{name}: hybrid RMS°", row["hybrid"]["rms_deg"], NOMINAL_HYBRID_RMS_DEG[n])
            )
        out.append(_check(f"{name}: hybrid F1", row["hybrid"]["f1"], NOMINAL_F1, upper=False))
    rob = summary.get("robustness", {})
    nominal = rob.get("nominal")
    if nominal is not None:
        for est in ("network", "hybrid"):
            for cond in ROBUST_ROWS:
                row = rob.get(cond + SELFCAL_SUFFIX if est == "hybrid" else cond)
                if est == "hybrid" and row is None:
                    row = rob.get(cond)
                if row is None or est not in row:
                    continue
                lim = ROBUST_RMS_FACTOR * nominal[est]["rms_deg"]
                out.append(_check(f"{cond}: {est} RMS° ≤ 2 × nominal", row[est]["rms_deg"], lim))
                out.append(_check(f"{cond}: {est} F1", row[est]["f1"], ROBUST_F1, upper=False))
    for section in (cases, rob):
        for name, row in section.items():
            if "hybrid" in row and "network" in row:
                out.append(
                    _check(
                        f"{name}: hybrid RMS° ≤ network",
                        row["hybrid"]["rms_deg"],
                        row["network"]["rms_deg"],
                    )
                )
    return out


def failures(checks: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The checks of :func:`check` that failed."""
    return [c for c in checks if not c["ok"]]
