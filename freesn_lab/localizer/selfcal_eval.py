"""The robustness suite's "after self-calibration" rows (``freesn eval localizer``).

For a condition whose model error a node can calibrate away, the evaluation's frames (the same
frames as the condition's own row) are estimated again after

* **shell** — each of the :data:`.evaluate.EVAL_NODES` nodes self-calibrates its shell scale
  (:func:`freesn_agent.localizer.shell_cal.choose`) on :data:`SHELL_FRAMES` frames of its own
  with connectors at unknown poses: the *same* simulated nodes (sensor errors, zero-field
  calibration) as the evaluation frames, other poses and noise (``frame_seed``), so the
  calibration frames are disjoint from the evaluated ones; the node's table then replaces the
  nominal one and corrects every strut table on that node;
* **strut** — each side of every evaluated strut is re-calibrated
  (:func:`.selfcal.calibrate_strut`) from :data:`STATIONS` × :data:`HEADINGS` frames of it
  steering in place on a separate, calibrated node of its own (seeded apart from the
  evaluation's nodes), and its baked table replaces the strut's factory table on every node.

No estimator sees the truth: the calibrations start from the network's detections; truth is
used only to score.  Nothing here is tuned on the evaluation frames (the kappa grid and the
station layout are fixed in advance; no threshold is chosen).  The row reports, besides the
estimators' metrics, what was estimated (per-node scale, per-side shift and tilt with their
standard errors, the planted values for comparison) and its CPU time.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent.ids import Side
from freesn_agent.localizer.model import Localizer
from freesn_agent.localizer.response_model import ResponseModel
from freesn_agent.localizer.shell_cal import NodeResponse, choose
from freesn_sim.response import response_table
from freesn_sim.variation import StrutVariation

from . import baselines as bl
from .conditions import Condition, calibrate_nodes, case, make_nodes, perturbed_table
from .datafile import LocalizerData
from .selfcal import (
    calibrate_strut,
    corrected,
    kappa_set,
    planted_motion,
    station_frames,
    tilt_set,
)

F64 = NDArray[np.float64]
SHELL_FRAMES = 40  # per node
STATIONS = 4
HEADINGS = 12
SELFCAL_SEED = 7100

#: condition name → what is self-calibrated for its "after self-calibration" row
SELFCAL: dict[str, tuple[str, ...]] = {
    "nominal": ("shell", "strut"),
    "shell saturation kappa x0.5": ("shell",),
    "array offset 0.5 mm": ("strut",),
    "array tilt 2 deg": ("strut",),
}


class SelfCalModels(bl.Models):
    """:class:`.baselines.Models` after self-calibration: per node its shell table and
    correction, per strut side its re-calibrated table."""

    def __init__(
        self,
        base: bl.Models,
        nodes: dict[int, NodeResponse] | None = None,
        struts: dict[tuple[int, int], ResponseModel] | None = None,
    ) -> None:
        self.nominal = base.nominal
        self.variation_seed = base.variation_seed
        self._base = base
        self._cache = {}
        self.nodes = nodes or {}
        self.struts = struts or {}
        self._node_cache: dict[tuple[int, int, int], ResponseModel] = {}

    def strut(self, strut_id: int, side: int) -> ResponseModel:
        key = (int(strut_id), int(side))
        return self.struts.get(key) or self._base.strut(*key)

    def _on_node(self, node: int, strut_id: int, side: int) -> ResponseModel:
        key = (node, int(strut_id), int(side))
        if key not in self._node_cache:
            m = self.strut(strut_id, side)
            nr = self.nodes.get(node)
            self._node_cache[key] = corrected(m, nr) if nr is not None else m
        return self._node_cache[key]

    def true_models(
        self, keys: Sequence[tuple[int, int]], d: LocalizerData, i: int
    ) -> list[ResponseModel]:
        node = int(d.node[i]) if d.node is not None else 0
        return [self._on_node(node, s, sd) for s, sd in keys]

    def identify(self, p: F64, d: LocalizerData, i: int) -> list[ResponseModel]:
        node = int(d.node[i]) if d.node is not None else 0
        nr = self.nodes.get(node)
        default = nr.model if nr is not None else self.nominal
        k = int(d.n_arrays[i])
        if len(p) == 0 or k == 0 or d.strut_id is None or d.side is None:
            return [default] * len(p)
        ang = np.degrees(np.arccos(np.clip(p @ d.p_n[i, :k].T, -1.0, 1.0)))
        j = np.argmin(ang, axis=1)
        return [
            self._on_node(node, int(d.strut_id[i, jj]), int(d.side[i, jj]))
            if ang[n, jj] <= bl.MATCH_DEG
            else default
            for n, jj in enumerate(j)
        ]


def calibrate_shells(
    loc: Localizer,
    cond: Condition,
    seed: int,
    struts: tuple[int, ...],
    variation_seed: int,
    n_nodes: int,
    frames: int = SHELL_FRAMES,
) -> tuple[dict[int, NodeResponse], dict[str, Any]]:
    """Every node's shell self-calibration on frames of its own (module docstring)."""
    kset = kappa_set()
    cal = case(
        cond,
        1,
        frames * n_nodes,
        seed,
        struts,
        variation_seed,
        n_nodes,
        frame_seed=SELFCAL_SEED + seed,
    )
    assert cal.node is not None and cal.dead is not None
    r = cal.readings.astype(np.float64)
    alive = np.isfinite(r).all(axis=2) & ~cal.dead
    t0 = time.process_time()
    starts = [loc.locate(r[i], cal.dead[i]).p_n for i in range(len(cal))]
    out: dict[int, NodeResponse] = {}
    scales = []
    for k in range(n_nodes):
        sel = np.flatnonzero(cal.node == k)
        ch = choose(kset, r[sel], alive[sel], [starts[i] for i in sel], module=f"sim:{k}")
        out[k] = NodeResponse(ch.model, kset.nominal)
        scales.append(round(ch.scale, 4))
    info = {
        "frames_per_node": [int((cal.node == k).sum()) for k in range(n_nodes)],
        "scale_true": cond.kappa_scale,
        "scale_per_node": scales,
        "cpu_s": round(time.process_time() - t0, 1),
    }
    return out, info


def calibrate_struts(
    loc: Localizer, cond: Condition, struts: tuple[int, ...], variation_seed: int, seed: int
) -> tuple[dict[tuple[int, int], ResponseModel], dict[str, Any]]:
    """Every strut side re-calibrated from steer-in-place stations (module docstring)."""
    shell = cond.shell()
    tilts = tilt_set()
    out: dict[tuple[int, int], ResponseModel] = {}
    info: dict[str, Any] = {"stations": STATIONS, "headings": HEADINGS, "sides": {}}
    t_fit = 0.0
    for s in struts:
        var = StrutVariation.draw(s, variation_seed)
        for side in Side:
            if cond.moved:
                truth = perturbed_table(
                    var, side, shell, shift_mm=cond.shift_mm, tilt_deg=cond.tilt_deg
                )
            else:
                truth = response_table(var, side, shell)
            rng = np.random.default_rng([SELFCAL_SEED, seed, s, int(side)])
            node = make_nodes(rng, 1)[0]
            mcal = calibrate_nodes([node], rng, shell)[0]
            fr = station_frames(truth, var, side, node, mcal, shell, STATIONS, HEADINGS, rng)
            base = bl.Models(variation_seed).strut(s, int(side))
            t0 = time.process_time()
            fit, table = calibrate_strut(loc, base, tilts, fr)
            t_fit += time.process_time() - t0
            out[(s, int(side))] = table
            info["sides"][f"{s}-{side.name.lower()}"] = {
                "fit": fit.to_dict(),
                "planted": planted_motion(s, variation_seed, side, cond.shift_mm, cond.tilt_deg),
            }
    info["cpu_s"] = round(t_fit, 1)
    return out, info


def selfcal_models(
    ev: Any,
    cond: Condition,
    seed: int,
    struts: tuple[int, ...],
    variation_seed: int,
    n_nodes: int,
) -> tuple[SelfCalModels, dict[str, Any]]:
    """The models of :data:`SELFCAL`'s calibrations for ``cond`` (``ev``: the
    :class:`.evaluate.Evaluator`, whose network starts the calibrations)."""
    what = SELFCAL[cond.name]
    info: dict[str, Any] = {"calibrated": list(what)}
    nodes = strut_tables = None
    if "shell" in what:
        nodes, info["shell"] = calibrate_shells(ev.loc, cond, seed, struts, variation_seed, n_nodes)
    if "strut" in what:
        strut_tables, info["strut"] = calibrate_struts(ev.loc, cond, struts, variation_seed, seed)
    return SelfCalModels(ev.models, nodes, strut_tables), info
