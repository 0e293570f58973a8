"""The node agent's localizer with the close-pair refit (``freesn_agent.localizer.pairs``).

CPU per frame (one core, onnxruntime) of ``Localizer.locate`` on frames of 1, 2 and 3 arrays
56–60° apart (the evaluation's struts, the lab's placement ``freesn_lab.localizer.pull``):

* ``network``: the network and post-processing alone (``pair_refit = false``);
* ``cold``: with a cold pair refit (a localizer shared by several nodes, i.i.d. frames);
* ``stream``: the agent's setting, warm starts on a node's frame stream (each pose held for 20
  frames, fresh sensor noise).

One array never reaches the refit (nothing to pair with): its row measures the check's cost.
Budget (docs/ARCHITECTURE.md): the localizer pipeline ≤ 1 ms per frame.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

import numpy as np

from freesn_agent.localizer.model import Localizer
from freesn_agent.localizer.pairs import PairRefit
from freesn_lab.localizer.pull import REST_HEIGHTS, frames

HOLD = 20  # frames per pose in the stream


def _stats(lat: list[float]) -> dict[str, float]:
    a = np.asarray(lat)
    return {
        "mean_ms": round(1e3 * float(a.mean()), 4),
        "p50_ms": round(1e3 * float(np.median(a)), 4),
        "p99_ms": round(1e3 * float(np.percentile(a, 99)), 4),
    }


def run() -> dict[str, Any]:
    net = Localizer.load(threads=1, backend="onnxruntime")
    out: dict[str, Any] = {}
    rng = np.random.default_rng(13)
    for n in (1, 2, 3):
        d = frames((56.0, 60.0), n, 40, 8800 + n, False, "dataset", REST_HEIGHTS)
        r = d.readings.astype(np.float64)
        assert d.dead is not None
        row: dict[str, Any] = {}
        for name, loc in (
            ("network", net),
            ("cold", replace(net, pairs=PairRefit(warm_deg=0.0))),
            ("stream", replace(net, pairs=PairRefit(warm_deg=3.0))),
        ):
            lat: list[float] = []
            hold = HOLD if name == "stream" else 1
            for i in range(len(d)):
                for _ in range(hold):
                    x = r[i] + rng.normal(0.0, 1.5e-6, r[i].shape)
                    t0 = time.process_time_ns()
                    loc.locate(x, d.dead[i])
                    lat.append((time.process_time_ns() - t0) / 1e9)
            row[name] = _stats(lat)
        out[f"{n}_arrays"] = row
    out["target"] = "pipeline <= 1 ms per frame (docs/ARCHITECTURE.md)"
    return out
