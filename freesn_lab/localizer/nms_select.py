"""The NMS angle and detection threshold of the post-processing, chosen on the selection set.

    python -m freesn_lab.localizer.nms_select [--model FILE]

Sec. III-B suppresses candidates within 55° of a stronger one — the same angle as the smallest
separation of two arrays on a node (the generator's and the evaluation's ``min_separation_deg``).
Two arrays close to that separation then have estimates that are, about half of the time, a
little *less* than 55° apart, and NMS drops one of them: a false negative that no network can
avoid.  The duplicates NMS is there for — one array firing in two or three triangles next to a
border — point at the same centre (the labels train neighbours to point at it, ``train.py``),
within a few degrees.  So the angle should lie well below the smallest array separation and well
above the duplicates' spread.

This script measures F1 / RMS / FP / FN of a model on frames of the held-out selection struts
(:data:`.randomise.SELECT_STRUTS` 300–301, population 3; never the evaluation's) for a grid of
angles and thresholds: one array with and without 1–3 dead sensors, 1–3 stuck sensors, 5 and 12
arrays.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

import numpy as np

from freesn_agent.localizer.model import Localizer
from freesn_agent.localizer.postprocess import decode

from .conditions import NOMINAL, Condition, case
from .evaluate import _icosahedral_positions
from .randomise import SELECT_STRUTS, SELECT_VARIATION_SEED
from .train import match_metrics

ANGLES_DEG = (55.0, 45.0, 40.0, 35.0, 30.0)
THRESHOLDS = (0.9, 0.8, 0.7, 0.5)
SEED = 9100

CASES: tuple[tuple[str, Condition, int], ...] = (
    ("1-array", NOMINAL, 1),
    ("1-array, 1-3 dead", Condition("dead", dead=-3), 1),
    ("1-array, 1-3 stuck", Condition("stuck", stuck=-3), 1),
    ("5-arrays", NOMINAL, 5),
    ("12-arrays", NOMINAL, 12),
)


def sweep(model: str | None = None, samples: int = 300) -> dict[str, Any]:
    """Metrics per case, threshold and angle (module docstring)."""
    loc = Localizer.load(model)
    out: dict[str, Any] = {}
    for j, (name, cond, n) in enumerate(CASES):
        args = (cond, n, samples, SEED + j, SELECT_STRUTS[:2], SELECT_VARIATION_SEED, 4)
        if n >= 10:
            with _icosahedral_positions():
                d = case(*args, min_separation_deg=55.0)
        else:
            d = case(*args, min_separation_deg=55.0)
        raw = loc.raw(d.readings.astype(np.float64), d.dead)
        rows = {}
        for thr in THRESHOLDS:
            for ang in ANGLES_DEG:
                m = match_metrics([decode(o, thr, math.radians(ang)).p_n for o in raw], d)
                rows[f"{thr}/{ang:.0f}"] = {
                    "rms_deg": round(m["rms_deg"], 4),
                    "f1": round(m["f1"], 4),
                    "fp": m["fp"],
                    "fn": m["fn"],
                }
        out[name] = rows
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=None)
    p.add_argument("--samples", type=int, default=300)
    a = p.parse_args(argv)
    res = sweep(a.model, a.samples)
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
