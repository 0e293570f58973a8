"""``freesn eval localizer``: the localizer against fair baselines, and under model errors.

Fresh frames come from the simulator with strut ids :data:`EVAL_STRUTS` of variation population
:data:`EVAL_VARIATION_SEED` and :data:`EVAL_NODES` simulated nodes of their own; neither the
struts, the population nor the nodes were seen in training (:mod:`.train_cli`) or in the
selection set that fixed the refinement's threshold and the table-LM's peak rule
(:mod:`.response_file`: struts 200–202, population 2).  Every node is calibrated first, as the
agent is (:mod:`.conditions`, 64 zero-field frames).  Cases: 1, 2, 5 and 12 arrays on one node
(≥ 55° apart), magnet heights uniform over the attached range, each without and with 1–3 dead
sensors (the HAL's mask is passed on).

Per case and estimator (:mod:`.baselines` defines them): RMS and p95 of the central-angle error
(deg, estimates matched one-to-one to the true arrays within 10°) and F1 of the detections:

* ``network`` — the shipped GCN (the agent's localizer without refinement);
* ``hybrid`` — network + refinement on the *calibrated* strut's response (the identity the
  decoder gives, here from the truth), falling back to the network per detection, then the
  residual search for arrays the network missed (``freesn_agent.localizer.residual``: the
  network again on the field the refined arrays leave over, each proposal accepted only by the
  refinement's residual test; ``found`` counts the arrays it added or restarted);
* ``hybrid_no_search`` — the same without the residual search;
* ``hybrid_nominal`` — network + refinement + residual search on the shipped nominal response
  model (``models/response.npz``: what an agent runs before its struts are calibrated);
* ``table_lm`` — no network, no truth: arrays counted by the fit (:mod:`.order_select`: the
  strongest residual sensor proposes, a robust-χ² gain accepts), LM on the calibrated tables
  from four heading starts (first ``--baseline-frames`` frames);
* ``oracle`` — LM from the true pose on the true table (same frames as table-LM);
* ``crlb_deg`` — the bound with white noise only, with the sensor nuisances (gain, misalignment,
  offset), and with the strut variation on top (first ``--crlb-frames`` frames).

``robustness`` (``--robust-samples`` frames each, one unseen strut, 8 new nodes, one array): the
conditions of :data:`.conditions.ROBUSTNESS` — shell saturation κ × 0.5, arrays shifted 0.5 mm
or tilted 2° in their holders, a per-sensor offset of 0.5 and 2 mT (without and with
calibration), 1–3 stuck sensors — each with RMS, p95, F1 of network, table-LM, hybrid and
hybrid_nominal and the hybrid's fallback share.  The model errors are errors of the world against
everything the estimators know (the tables are those of the nominal physics).  After the nominal,
κ × 0.5, shift and tilt rows comes the same condition ", self-calibrated" (:mod:`.selfcal_eval`:
the node's shell and/or the strut's array calibrated on frames of their own, disjoint from the
evaluated ones; ``--no-selfcal`` leaves these rows out), with what was estimated.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent.errors import ConfigError
from freesn_agent.grid import grid
from freesn_agent.localizer.model import Localizer
from freesn_agent.localizer.postprocess import Detections
from freesn_agent.localizer.residual import ResidualSearch
from freesn_sim.progress import Progress

from . import baselines as bl
from .conditions import NOMINAL, ROBUSTNESS, Condition, case
from .datafile import LocalizerData
from .selfcal_eval import SELFCAL, selfcal_models

EVAL_STRUTS = (100, 101, 102)
ROBUST_STRUTS = (100,)
EVAL_VARIATION_SEED = 1
EVAL_NODES = 8
EVAL_SEED = 1000
ARRAY_COUNTS = (1, 2, 5, 12)
MATCH_DEG = bl.MATCH_DEG

F64 = NDArray[np.float64]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default=None, help="ONNX model (default: the shipped one)")
    p.add_argument("--samples", type=int, default=300, help="frames per case")
    p.add_argument(
        "--baseline-frames", type=int, default=100, help="frames per case for table-LM and oracle"
    )
    p.add_argument("--crlb-frames", type=int, default=30, help="frames per case for the CRLB")
    p.add_argument("--arrays", default="1,2,5,12", help="comma-separated array counts")
    p.add_argument("--robust-samples", type=int, default=300, help="frames per robustness row")
    p.add_argument("--no-robustness", action="store_true", help="skip the robustness suite")
    p.add_argument(
        "--no-selfcal",
        action="store_true",
        help="skip the robustness suite's after-self-calibration rows (.selfcal_eval)",
    )
    p.add_argument("--seed", type=int, default=EVAL_SEED)
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument(
        "--plot", default=None, metavar="DIR", help="write a Fig. 13-like PNG per case into DIR"
    )
    p.add_argument(
        "--record",
        default=None,
        metavar="SIDECAR",
        help="also write the summary into this model sidecar's 'evaluation' (e.g. "
        "models/localizer.json; the ONNX file and its hash are unchanged)",
    )


# ---------------------------------------------------------------------------------- metrics


def _metrics(est: list[F64], d: LocalizerData) -> dict[str, Any]:
    from .train import match_metrics

    m = match_metrics(est, d, MATCH_DEG)
    return {
        "rms_deg": round(m["rms_deg"], 4),
        "p95_deg": round(m["p95_deg"], 4),
        "f1": round(m["f1"], 4),
        "frames": len(est),
    }


@contextlib.contextmanager
def _icosahedral_positions() -> Iterator[None]:
    """Let the simulator place 10–12 arrays as a randomly rotated, jittered icosahedron.

    Its random sequential addition jams near the 55° packing limit (≈ 20 s per 12-array sample
    here); icosahedron vertices are 63.4° apart, a jitter of ≤ 3° each keeps them ≥ 57° apart.
    Only the position draw is replaced (``freesn_lab.localizer.dataset.draw_positions``,
    restored after).
    """
    from freesn_agent.quat import random as random_quat
    from freesn_agent.quat import to_matrix

    from . import dataset as ds

    ico = grid().sites[:12]

    def draw(rng: np.random.Generator, counts: Any, min_sep: float, max_arrays: int) -> F64:
        m = len(counts)
        out = np.full((m, max_arrays, 3), np.nan)
        R = to_matrix(random_quat(m, rng))
        for i in range(m):
            n = int(counts[i])
            v = ico[rng.permutation(12)[:n]] @ R[i].T
            j = rng.normal(0.0, 1.0, v.shape)
            j -= np.sum(j * v, axis=1, keepdims=True) * v
            j *= math.radians(3.0) * rng.random((n, 1)) / np.linalg.norm(j, axis=1, keepdims=True)
            v = v + j
            out[i, :n] = v / np.linalg.norm(v, axis=1, keepdims=True)
        return out

    with ds.positions_drawn_by(draw):
        yield


def case_data(
    cond: Condition, n_arrays: int, samples: int, seed: int, struts: tuple[int, ...]
) -> LocalizerData:
    kw: dict[str, Any] = {"min_separation_deg": 55.0}
    if n_arrays >= 10:
        with _icosahedral_positions():
            return case(
                cond, n_arrays, samples, seed, struts, EVAL_VARIATION_SEED, EVAL_NODES, **kw
            )
    return case(cond, n_arrays, samples, seed, struts, EVAL_VARIATION_SEED, EVAL_NODES, **kw)


# ---------------------------------------------------------------------------------- one set


class Evaluator:
    """Runs every estimator on one data set (module docstring)."""

    def __init__(self, model: str | None) -> None:
        self.loc = Localizer.load(model, threads=1)
        self.models = bl.Models(EVAL_VARIATION_SEED)
        self.hybrid = bl.hybrid_refiner(self.models.nominal)
        self.hybrid_nominal = bl.hybrid_refiner(self.models.nominal)
        self.search = ResidualSearch(self.hybrid)
        self.search_nominal = ResidualSearch(self.hybrid_nominal)
        self.lm = bl.hybrid_refiner(self.models.nominal)

    def run(
        self,
        d: LocalizerData,
        baseline_frames: int,
        crlb_frames: int,
        trace: dict[str, Any] | None = None,
    ) -> dict[str, Any]:
        """Every estimator on ``d``; ``trace`` (filled if given): the network's matched true
        positions ``"p_true"`` (k, 3) and errors ``"err_deg"`` (k,) (Fig. 13)."""
        dead = d.dead if d.dead is not None else np.zeros((len(d), 42), dtype=bool)
        r = d.readings.astype(np.float64)
        t0 = time.process_time()
        dets = self.loc.locate_batch(r, dead)
        t_net = time.process_time() - t0
        hyb: list[F64] = []
        hyb0: list[F64] = []
        hyn: list[F64] = []
        fb = fbn = n_det = found = found_n = 0
        t_h = t_hn = t_s = 0.0
        for i, det in enumerate(dets):
            alive = bl.usable(r[i], dead[i])
            if len(det) == 0:
                hyb.append(det.p_n)
                hyb0.append(det.p_n)
                hyn.append(det.p_n)
                continue
            n_det += len(det)
            t0 = time.process_time()
            mods = self.models.identify(det.p_n, d, i)
            out = self.hybrid.refine(r[i], alive, det, mods)
            t1 = time.process_time()
            assert self.hybrid.last is not None
            fb += int((~self.hybrid.last.ok).sum())
            hyb0.append(out.p_n)
            out, _ = self.search.extend(self.loc.detect, r[i], alive, det, out, mods)  # type: ignore[arg-type]
            t2 = time.process_time()
            found += self.search.last.added
            hyb.append(out.p_n)
            out = self.hybrid_nominal.refine(
                r[i], alive, Detections(det.p_n, det.score, det.triangle)
            )
            out, _ = self.search_nominal.extend(self.loc.detect, r[i], alive, det, out)
            t_hn += time.process_time() - t2
            t_h += t1 - t0
            t_s += t2 - t1
            assert self.hybrid_nominal.last is not None
            fbn += int((~self.hybrid_nominal.last.ok).sum())
            found_n += self.search_nominal.last.added
            hyn.append(out.p_n)
        if trace is not None:
            from .train import matched_errors

            trace["p_true"], trace["err_deg"], _ = matched_errors(
                [x.p_n for x in dets], d, MATCH_DEG
            )
        res: dict[str, Any] = {
            "network": _metrics([x.p_n for x in dets], d),
            "hybrid": {
                **_metrics(hyb, d),
                "fallback": round(fb / max(n_det, 1), 4),
                "found": found,
            },
            "hybrid_no_search": {**_metrics(hyb0, d), "fallback": round(fb / max(n_det, 1), 4)},
            "hybrid_nominal": {
                **_metrics(hyn, d),
                "fallback": round(fbn / max(n_det, 1), 4),
                "found": found_n,
            },
            "cpu_ms_per_frame": {
                "network_batched": round(1e3 * t_net / len(d), 3),
                "refine_calibrated": round(1e3 * t_h / len(d), 3),
                "search_calibrated": round(1e3 * t_s / len(d), 3),
                "refine_and_search_nominal": round(1e3 * t_hn / len(d), 3),
            },
        }
        nb = min(baseline_frames, len(d))
        if nb:
            sub = d.subset(slice(0, nb))
            lm: list[F64] = []
            orc: list[F64] = []
            t0 = time.process_time()
            for i in range(nb):
                alive = bl.usable(r[i], dead[i])
                lm.append(
                    bl.table_lm(self.lm, r[i], alive, lambda p, i=i: self.models.identify(p, d, i))
                )
            t_lm = time.process_time() - t0
            for i in range(nb):
                alive = bl.usable(r[i], dead[i])
                pose = bl.true_pose(d, i)
                mods = self.models.true_models(pose[3], d, i)
                orc.append(bl.oracle(self.lm, r[i], alive, pose, mods))
            res["table_lm"] = {**_metrics(lm, sub), "cpu_ms_per_frame": round(1e3 * t_lm / nb, 1)}
            res["oracle"] = _metrics(orc, sub)
            res["on_table_lm_frames"] = {
                "network_rms_deg": _metrics([x.p_n for x in dets[:nb]], sub)["rms_deg"],
                "hybrid_rms_deg": _metrics(hyb[:nb], sub)["rms_deg"],
            }
        nc = min(crlb_frames, len(d))
        if nc:
            acc: dict[str, list[float]] = {"white": [], "sensor": [], "strut": []}
            for i in range(nc):
                pose = bl.true_pose(d, i)
                mods = self.models.true_models(pose[3], d, i)
                c = bl.crlb(self.lm, r[i], bl.usable(r[i], dead[i]), pose, mods)
                for k, v in c.items():
                    acc[k] += list(np.degrees(v))
            res["crlb_deg"] = {
                k: round(float(np.sqrt(np.mean(np.square(v)))), 4) for k, v in acc.items()
            }
            res["crlb_deg"]["frames"] = nc
        return res


# ---------------------------------------------------------------------------------- runs


def evaluate(
    model: str | None = None,
    samples: int = 300,
    baseline_frames: int = 100,
    crlb_frames: int = 30,
    arrays: tuple[int, ...] = ARRAY_COUNTS,
    robust_samples: int = 300,
    seed: int = EVAL_SEED,
    log: Any = None,
    traces: dict[str, Any] | None = None,
    selfcal: bool = True,
    robust_baseline_frames: int | None = None,
) -> dict[str, Any]:
    """All cases and the robustness suite (module docstring).  ``traces`` (filled if given):
    per case name, the network's matched true positions and errors (:meth:`Evaluator.run`).
    ``robust_baseline_frames``: table-LM and oracle frames per robustness row (default: all
    ``robust_samples``; 0 runs only the network and the hybrids, as :mod:`.compare` does)."""
    nb_robust = robust_samples if robust_baseline_frames is None else robust_baseline_frames
    ev = Evaluator(model)
    out: dict[str, Any] = {
        "settings": {
            "struts": list(EVAL_STRUTS),
            "variation_seed": EVAL_VARIATION_SEED,
            "nodes": EVAL_NODES,
            "seed": seed,
            "refine": ev.hybrid.settings.to_dict(),
            "search": ev.search.settings.to_dict(),
            "table_lm": bl.table_lm_settings(),
        },
        "cases": [],
        "robustness": [],
    }
    n_robust = len(ROBUSTNESS) + (sum(c.name in SELFCAL for c in ROBUSTNESS) if selfcal else 0)
    n_cases = 2 * len(arrays) + (n_robust if robust_samples > 0 else 0)
    prog = Progress(n_cases, "eval localizer", unit="cases")
    for ci, n in enumerate(arrays):
        for dead in (False, True):
            cond = Condition("nominal", dead=-3) if dead else NOMINAL
            d = case_data(cond, n, samples, seed + 10 * ci + 5 * dead, EVAL_STRUTS)
            t0 = time.perf_counter()
            name = f"{n}-array{'s' if n > 1 else ''}" + (", 1-3 dead sensors" if dead else "")
            tr: dict[str, Any] | None = None if traces is None else traces.setdefault(name, {})
            row = {
                "case": name,
                "arrays": n,
                "samples": len(d),
                **ev.run(d, baseline_frames, crlb_frames, tr),
                "seconds": round(time.perf_counter() - t0, 1),
            }
            out["cases"].append(row)
            if log is not None:
                log(json.dumps(row))
            prog.advance()
    if robust_samples > 0:
        for j, cond in enumerate(ROBUSTNESS):
            d = case_data(cond, 1, robust_samples, seed + 500 + j, ROBUST_STRUTS)
            t0 = time.perf_counter()
            row = {
                "condition": cond.name,
                "samples": len(d),
                **ev.run(d, nb_robust, 0),
                "seconds": round(time.perf_counter() - t0, 1),
            }
            out["robustness"].append(row)
            if log is not None:
                log(json.dumps(row))
            prog.advance()
            if selfcal and cond.name in SELFCAL:
                row = selfcal_row(ev, cond, d, seed + 500 + j, nb_robust)
                out["robustness"].append(row)
                if log is not None:
                    log(json.dumps(row))
                prog.advance()
    prog.close()
    return out


def selfcal_row(
    ev: Evaluator, cond: Condition, d: LocalizerData, seed: int, baseline_frames: int
) -> dict[str, Any]:
    """The condition's frames ``d`` again after self-calibration (:mod:`.selfcal_eval`)."""
    t0 = time.perf_counter()
    models, info = selfcal_models(ev, cond, seed, ROBUST_STRUTS, EVAL_VARIATION_SEED, EVAL_NODES)
    before = ev.models
    ev.models = models
    try:
        res = ev.run(d, baseline_frames, 0)
    finally:
        ev.models = before
    return {
        "condition": f"{cond.name}, self-calibrated",
        "samples": len(d),
        **res,
        "selfcal": info,
        "seconds": round(time.perf_counter() - t0, 1),
    }


def summary(res: dict[str, Any], command: str) -> dict[str, Any]:
    """The compact form of :func:`evaluate`'s result kept in the model sidecar."""
    keys = ("network", "hybrid", "hybrid_no_search", "hybrid_nominal", "table_lm", "oracle")

    def row(r: dict[str, Any]) -> dict[str, Any]:
        out: dict[str, Any] = {
            k: {m: r[k][m] for m in ("rms_deg", "p95_deg", "f1")} for k in keys if k in r
        }
        for k in ("hybrid", "hybrid_no_search", "hybrid_nominal"):
            if k in r:
                out[k]["fallback"] = r[k]["fallback"]
            if k in r and "found" in r[k]:
                out[k]["found"] = r[k]["found"]
        if "crlb_deg" in r:
            out["crlb_deg"] = r["crlb_deg"]
        if "selfcal" in r:
            out["selfcal"] = r["selfcal"]
        return out

    return {
        "command": command,
        "settings": res["settings"],
        "cases": {r["case"]: row(r) for r in res["cases"]},
        "robustness": {r["condition"]: row(r) for r in res["robustness"]},
    }


def record(res: dict[str, Any], sidecar: str | Path, command: str) -> None:
    """Write :func:`summary` into ``sidecar``'s ``evaluation`` (other keys untouched)."""
    p = Path(sidecar)
    try:
        side = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read the sidecar: {exc}") from None
    side["evaluation"] = summary(res, command)
    p.write_text(json.dumps(side, indent=2, sort_keys=True) + "\n")


def figure_numbers(row: dict[str, Any]) -> dict[str, Any]:
    """The numbers of one case row that its Fig. 13 shows (the network's)."""
    net = row["network"]
    return {
        "case": row["case"],
        "samples": row["samples"],
        **{k: net[k] for k in ("rms_deg", "p95_deg", "f1")},
    }


def plot_cases(res: dict[str, Any], traces: dict[str, Any], directory: str) -> list[Path]:
    """``--plot DIR``: ``fig13_<case>.png`` per case (:mod:`freesn_lab.plots.sphere`)."""
    from freesn_lab.plots import out_dir
    from freesn_lab.plots.sphere import error_over_sphere

    d = out_dir(directory)
    out = []
    for row in res["cases"]:
        tr = traces.get(row["case"])
        if not tr:
            continue
        slug = row["case"].replace(", ", "_").replace(" ", "-")
        title = f"Localizer error over the sphere, {row['case']} (Fig. 13-like, simulated)"
        out.append(
            error_over_sphere(
                tr["p_true"], tr["err_deg"], figure_numbers(row), d / f"fig13_{slug}.png", title
            )
        )
    return out


def run(args: argparse.Namespace) -> int:
    try:
        arrays = tuple(int(a) for a in args.arrays.split(","))
    except ValueError:
        raise ConfigError(
            f"--arrays must be comma-separated integers, got {args.arrays!r}"
        ) from None
    if any(not 1 <= a <= 12 for a in arrays):
        raise ConfigError(f"--arrays values must lie in 1..12, got {arrays}")
    if args.samples < 3:
        raise ConfigError(f"--samples must be >= 3, got {args.samples}")
    if min(args.baseline_frames, args.crlb_frames, args.robust_samples) < 0:
        raise ConfigError("--baseline-frames, --crlb-frames and --robust-samples must be >= 0")

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    traces: dict[str, Any] | None = {} if args.plot is not None else None
    if args.plot is not None:
        from freesn_lab.plots import out_dir

        out_dir(args.plot)  # a directory that cannot be made fails before the run
    res = evaluate(
        args.model,
        args.samples,
        args.baseline_frames,
        args.crlb_frames,
        arrays,
        0 if args.no_robustness else args.robust_samples,
        args.seed,
        log,
        traces,
        not getattr(args, "no_selfcal", False),
    )
    if args.plot is not None and traces is not None:
        for path in plot_cases(res, traces, args.plot):
            log(f"wrote {path}")
    if args.record:
        record(res, args.record, "freesn eval localizer " + " ".join(sys.argv[3:]))
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    est = ("network", "hybrid", "hybrid_nominal", "table_lm", "oracle")
    print(f"{'case':34}" + "".join(f"{e:>22}" for e in est) + f"{'CRLB w/s/strut':>22}")
    for row in res["cases"] + res["robustness"]:
        name = row.get("case", row.get("condition"))
        cells = []
        for e in est:
            m = row.get(e)
            cells.append(f"{m['rms_deg']:.3f}/{m['p95_deg']:.3f}/{m['f1']:.3f}" if m else "-")
        c = row.get("crlb_deg")
        crlb = f"{c['white']:.3f}/{c['sensor']:.3f}/{c['strut']:.3f}" if c else "-"
        print(f"{name:34}" + "".join(f"{x:>22}" for x in cells) + f"{crlb:>22}")
    print("cells: RMS / p95 (deg) / F1", file=sys.stderr)
    return 0
