"""Export the response model the agent's refinement stage loads (``models/response.npz``).

    python -m freesn_lab.localizer.response_file --out models/response.npz

:func:`from_table` turns a simulator :class:`freesn_sim.response.ResponseTable` into the agent's
:class:`freesn_agent.localizer.response_model.ResponseModel` — unchanged (a calibrated strut),
or folded to φ ∈ [0°, 90°] and cut at the attached gap range (the nominal array, the shipped
file).  The export then chooses the refinement's acceptance threshold on a *selection set* of its
own (:data:`SELECT_STRUTS` of population :data:`SELECT_VARIATION_SEED`, nodes of seed
:data:`SELECT_SEED`, 1, 2 and 5 arrays, without and with 1–3 dead sensors; the evaluation,
:mod:`.evaluate`, uses other struts, another population and other nodes and never this set):
``max_rms`` is the 99th percentile of the normalised residual of in-model fits (calibrated
readings, nominal physics, the network's detections), so that about 1 % of good fits fall back
to the network; ``max_move_deg`` (how far a fit may move from the network's answer) is the value
of a small grid that minimises the hybrid's RMS on the same set.  The choice, its inputs and the
command are recorded in the file's ``meta``.  The residual search's gate
(``meta["search"]``, :mod:`.residual_select`) is kept from the file being replaced; re-run
``python -m freesn_lab.localizer.residual_select`` after a change of the refinement settings.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from freesn_agent.errors import ConfigError
from freesn_agent.ids import Side
from freesn_agent.localizer.refine import RefineSettings
from freesn_agent.localizer.response_model import ResponseModel, fold_table
from freesn_sim.response import GENERATOR, ResponseTable, response_table
from freesn_sim.shell import ShellModel
from freesn_sim.variation import StrutVariation

#: the shipped table stops here (m): ATTACH_HEIGHT_MAX 5 mm + the 0.5 mm height tolerance
GAP_MAX = 0.007
SELECT_STRUTS = (200, 201, 202)
SELECT_VARIATION_SEED = 2
SELECT_SEED = 5000
SELECT_NODES = 4


def from_table(
    table: ResponseTable, fold: bool = False, gap_max: float | None = None, **meta: Any
) -> ResponseModel:
    """The agent-side model of a simulator table (module docstring)."""
    tg = table.tgrid
    gap = tg.gap
    vals = table.values
    if gap_max is not None:
        n = int(np.searchsorted(gap, gap_max - 1e-12, side="left")) + 1
        gap, vals = gap[:n], vals[:n]
    if fold:
        vals = fold_table(vals, tg.dphi)
    return ResponseModel(
        np.asarray(vals, dtype=np.float32),
        np.asarray(gap, dtype=np.float64),
        tg.theta_split,
        tg.dtheta_fine,
        tg.dtheta_coarse,
        tg.dphi,
        fold,
        dict(meta),
    )


def nominal_model(shell: ShellModel | None = None) -> ResponseModel:
    """The nominal strut's compact model (what ships), from the default shell model."""
    sh = shell or ShellModel()
    t = response_table(StrutVariation.nominal(), Side.LOWER, sh)
    return from_table(
        t,
        fold=True,
        gap_max=GAP_MAX,
        generator=GENERATOR,
        strut="nominal",
        shell=dict(vars(sh.params)),
        source="freesn_sim.response.response_table(StrutVariation.nominal(), LOWER, ShellModel())",
    )


def strut_model(
    strut_id: int, variation_seed: int, side: Side, shell: ShellModel | None = None
) -> ResponseModel:
    """A calibrated strut connector's model (unfolded: the variation breaks the symmetry)."""
    sh = shell or ShellModel()
    var = StrutVariation.draw(strut_id, variation_seed)
    t = response_table(var, side, sh)
    return from_table(t, fold=False, gap_max=GAP_MAX, strut=[strut_id, variation_seed, int(side)])


def record_selection(
    model: ResponseModel,
    path: str | Path,
    key: str,
    settings: dict[str, Any],
    selection: dict[str, Any],
    command: str,
) -> dict[str, Any]:
    """Write a selection script's choice into the response file ``path``: ``meta[key]`` updated
    with ``settings``, ``meta[key + "_selection"]`` = ``selection`` plus the ``command`` that
    made it (``refit_select``'s key is ``refine``, kept as ``refit_selection`` for old files);
    returns ``{"out", "bytes"}`` for the script's JSON."""
    model.meta[key] = {**model.meta.get(key, {}), **settings}
    sel_key = "refit_selection" if key == "refine" else f"{key}_selection"
    model.meta[sel_key] = {**selection, "command": command}
    model.save(path)
    return {"out": str(path), "bytes": Path(path).stat().st_size}


def select_settings(model: ResponseModel, frames: int = 300, log: Any = None) -> dict[str, Any]:
    """``max_rms`` and ``max_move_deg`` from the selection set (module docstring); returns the
    record for ``meta``."""
    from freesn_agent.localizer.model import Localizer
    from freesn_agent.localizer.refine import Refiner

    from .conditions import NOMINAL, Condition, case

    loc = Localizer.load(threads=1)
    ref = Refiner(model, replace(RefineSettings(), max_rms=math.inf, max_move_deg=math.inf))
    rows: list[tuple[str, float, float, float, float]] = []  # subset, rms, move, err net, err fit
    t0 = time.perf_counter()
    subsets = [(n, dead) for n in (1, 2, 5) for dead in (False, True)]
    for j, (n_arrays, dead) in enumerate(subsets):
        cond = Condition("nominal", dead=-3) if dead else NOMINAL
        d = case(
            cond,
            n_arrays,
            max(3, frames // len(subsets)),
            SELECT_SEED + j,
            SELECT_STRUTS,
            SELECT_VARIATION_SEED,
            SELECT_NODES,
        )
        name = f"{n_arrays}{' dead' if dead else ''}"
        for i in range(len(d)):
            r = d.readings[i].astype(np.float64)
            mask = d.dead[i] if d.dead is not None else np.zeros(42, dtype=bool)
            det = loc.locate(r, mask)
            if not len(det):
                continue
            f = ref.fit(r, np.isfinite(r).all(axis=1) & ~mask, det.p_n)
            t = d.p_n[i, : int(d.n_arrays[i])]
            for q in range(len(det)):
                c_net = det.p_n[q] @ t.T
                jt = int(np.argmax(c_net))
                ang = [
                    math.degrees(math.acos(min(1.0, float(a @ b))))
                    for a, b in ((f.p_n[q], det.p_n[q]), (det.p_n[q], t[jt]), (f.p_n[q], t[jt]))
                ]
                rows.append((name, float(f.rms_near[q]), ang[0], ang[1], ang[2]))
        if log is not None:
            el = round(time.perf_counter() - t0, 1)
            log(json.dumps({"selection": name, "fits": len(rows), "elapsed_s": el}))
    a = np.array([r[1:] for r in rows])
    q99 = float(np.percentile(a[:, 0], 99))
    ok_rms = a[:, 0] <= q99
    grid = (2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0)
    score = {}
    for mv in grid:
        ok = ok_rms & (a[:, 1] <= mv)
        err = np.where(ok, a[:, 3], a[:, 2])
        score[mv] = float(np.sqrt(np.mean(err**2)))
    best_move = min(grid, key=lambda mv: (round(score[mv], 4), mv))
    by = {
        name: round(float(np.percentile([r[1] for r in rows if r[0] == name], 99)), 3)
        for name in dict.fromkeys(r[0] for r in rows)
    }
    return {
        "max_rms": round(q99, 3),
        "max_move_deg": best_move,
        "selection": {
            "rule": "max_rms = 99th percentile of the normalised residual RMS near each "
            "detection (in-model: nominal physics, calibrated nodes; all subsets pooled); "
            "max_move_deg = the limit on the grid that minimises the hybrid's RMS there",
            "struts": list(SELECT_STRUTS),
            "variation_seed": SELECT_VARIATION_SEED,
            "seed": SELECT_SEED,
            "nodes": SELECT_NODES,
            "subsets": [f"{n} arrays{', 1-3 dead' if dd else ''}" for n, dd in subsets],
            "fits": len(a),
            "rms_p50": round(float(np.median(a[:, 0])), 3),
            "rms_p99": round(q99, 3),
            "rms_p99_by_subset": by,
            "hybrid_rms_deg_by_max_move": {str(k): round(v, 4) for k, v in score.items()},
            "network_rms_deg": round(float(np.sqrt(np.mean(a[:, 2] ** 2))), 4),
        },
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m freesn_lab.localizer.response_file", description=__doc__.splitlines()[0]
    )
    p.add_argument("--out", default="models/response.npz")
    p.add_argument(
        "--select-frames", type=int, default=300, help="selection-set frames (0: keep defaults)"
    )
    a = p.parse_args(argv)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    model = nominal_model()
    settings = RefineSettings().to_dict()
    if a.select_frames > 0:
        sel = select_settings(model, a.select_frames, log)
        settings["max_rms"] = sel["max_rms"]
        settings["max_move_deg"] = sel["max_move_deg"]
        model.meta["selection"] = sel["selection"]
    model.meta["refine"] = settings
    old = Path(a.out)
    if old.is_file():  # the residual search's gate (.residual_select) survives a re-export
        with contextlib.suppress(ConfigError):
            prev = ResponseModel.load(old).meta
            for key in ("search", "search_selection"):
                if key in prev:
                    model.meta[key] = prev[key]
    model.meta["command"] = (
        "python -m freesn_lab.localizer.response_file "
        f"--out {a.out} --select-frames {a.select_frames}"
    )
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    model.save(a.out)
    print(
        json.dumps(
            {
                "out": a.out,
                "bytes": Path(a.out).stat().st_size,
                "refine": settings,
                "selection": model.meta.get("selection"),
            },
            indent=2,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
