"""Localizer pipeline speed: raw 42×3 readings → unit vectors, one thread, batch 1.

Frames: simulated, calibrated nodes, unseen struts (``freesn_lab.localizer.evaluate``): 1–5
arrays for the network, one array for the pipeline budget.  Every latency is process CPU time
(``time.process_time_ns``) per call, the two backends timed interleaved in the same run (the
reference machine is shared), so ``numpy_over_onnxruntime`` is a same-run ratio.

* ``backends``: ``Localizer.locate`` (features + network + threshold/SAC/NMS) and the network alone
  per backend (``onnxruntime``, ``numpy``), frames/s (1 / mean), p50, p99;
* ``pipeline_refined``: features + network + NMS + refinement on the shipped response model
  (``models/response.npz``), one array — ``cold_iid_frames``: i.i.d. frames, every detection
  started from the grid; ``stream``: a node's frame stream (each pose held for 20 frames, fresh
  noise), a detection starting from the previous frame's fit (``lm``: the first frames of a
  pose) or taking one chord step with its Jacobian (``chord``: steady state), as on a node;
  ``cold_iid_with_search``: the cold frames again with the residual search after the refinement
  (``freesn_agent.localizer.residual``: what ``refine = true`` runs on a node); ``twelve_arrays``:
  cold frames of 12 arrays on a node, refinement without and with the search; ``five_arrays``:
  cold frames of 5 arrays, refined (onnxruntime);
* ``cold_split``: where a cold one-array frame's time goes — features, network, post-processing
  (threshold, Eq. 3–5, NMS) and refinement, each timed alone on the same frames (onnxruntime),
  and the refinement's two parts: the start grid and the Levenberg–Marquardt iterations from its
  best start (with the number of field evaluations, the last without a Jacobian);
* ``table_lm``: the physics baseline of the evaluation (no network), for scale.

Budget (docs/ARCHITECTURE.md, issue 14): pipeline ≥ 1,000 frames/s on one core, p99 ≤ 2 ms; the
numpy backend within 2× of onnxruntime.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

import numpy as np

from freesn_agent.localizer.features import features
from freesn_agent.localizer.fit_kernel import vehicle_rows
from freesn_agent.localizer.model import Localizer
from freesn_agent.localizer.options import DEFAULT_RESPONSE
from freesn_agent.localizer.postprocess import decode
from freesn_agent.localizer.refine import Refiner, RefineSettings
from freesn_agent.localizer.residual import ResidualSearch
from freesn_agent.localizer.response_model import ResponseModel
from freesn_lab.localizer import baselines as bl
from freesn_lab.localizer.conditions import NOMINAL, case
from freesn_lab.localizer.evaluate import (
    EVAL_NODES,
    EVAL_STRUTS,
    EVAL_VARIATION_SEED,
    _icosahedral_positions,
)


def _cpu(fn: Any, args: list[Any]) -> np.ndarray:
    out = np.empty(len(args))
    for i, a in enumerate(args):
        t0 = time.process_time_ns()
        fn(*a)
        out[i] = time.process_time_ns() - t0
    return out / 1e9


def _stats(lat: np.ndarray) -> dict[str, float]:
    return {
        "frames_per_s": round(1.0 / float(lat.mean())),
        "p50_ms": round(1e3 * float(np.median(lat)), 4),
        "p99_ms": round(1e3 * float(np.percentile(lat, 99)), 4),
    }


def _dead(d: Any, i: int) -> np.ndarray:
    return d.dead[i] if d.dead is not None else np.zeros(42, dtype=bool)


def run() -> dict[str, Any]:
    multi = case(NOMINAL, 1, 400, 4242, EVAL_STRUTS, EVAL_VARIATION_SEED, EVAL_NODES)
    multi5 = case(NOMINAL, 5, 200, 4243, EVAL_STRUTS, EVAL_VARIATION_SEED, EVAL_NODES)
    frames = [
        (d.readings[i].astype(np.float64), _dead(d, i))
        for d in (multi, multi5)
        for i in range(len(d))
    ]
    ort = Localizer.load(threads=1, backend="onnxruntime")
    npy = Localizer.load(threads=1, backend="numpy")
    for loc in (ort, npy):  # warm-up
        for f in frames[:50]:
            loc.locate(*f)
    lat: dict[str, list[np.ndarray]] = {k: [] for k in ("ort", "npy", "ort_net", "npy_net")}
    feats = [(features(f[0][None], f[1][None], ort.norm)[0],) for f in frames]
    for c0 in range(0, len(frames), 100):  # interleaved blocks: the same load for both
        blk = frames[c0 : c0 + 100]
        fb = feats[c0 : c0 + 100]
        lat["ort"].append(_cpu(ort.locate, blk))
        lat["npy"].append(_cpu(npy.locate, blk))
        lat["ort_net"].append(_cpu(ort.engine.run, fb))
        lat["npy_net"].append(_cpu(npy.engine.run, fb))
    L = {k: np.concatenate(v) for k, v in lat.items()}
    out: dict[str, Any] = {
        "frames": len(frames),
        "arrays_per_frame": "1 (400) + 5 (200)",
        "threads": 1,
        "backends": {
            "onnxruntime": {"pipeline": _stats(L["ort"]), "network": _stats(L["ort_net"])},
            "numpy": {"pipeline": _stats(L["npy"]), "network": _stats(L["npy_net"])},
            "numpy_over_onnxruntime": round(float(L["npy_net"].mean() / L["ort_net"].mean()), 3),
        },
    }
    t0 = time.process_time()
    ort.locate_batch(np.stack([f[0] for f in frames]), np.stack([f[1] for f in frames]))
    out["batched_frames_per_s"] = round(len(frames) / (time.process_time() - t0))

    # ---- refinement, one array
    model = ResponseModel.load(DEFAULT_RESPONSE)
    base = RefineSettings.from_meta(model.meta)
    one = frames[:400]
    rng = np.random.default_rng(7)
    # a frame stream: each pose held for 20 frames (1 s at 20 Hz), fresh noise (σ 2 µT)
    stream = [(f[0] + rng.normal(0.0, 2e-6, f[0].shape), f[1]) for f in one[:40] for _ in range(20)]
    for name in ("onnxruntime", "numpy"):
        loc = Localizer.load(threads=1, backend=name)
        net = _cpu(loc.locate, stream)
        loc.refiner = Refiner(model, replace(base, warm_deg=0.0))
        cold = _cpu(loc.locate, one)
        loc.search = ResidualSearch(loc.refiner)
        cold_s = _cpu(loc.locate, one)
        loc.search = None
        warm_ref = Refiner(model, replace(base, warm_deg=3.0))
        loc.refiner = warm_ref
        kinds: dict[str, list[float]] = {}
        for f in stream:
            t0 = time.process_time_ns()
            loc.locate(*f)
            dt = (time.process_time_ns() - t0) / 1e9
            it = warm_ref.last.iterations if warm_ref.last is not None else -1
            kinds.setdefault("chord" if it == 0 else "lm", []).append(dt)
        warm = np.array([x for v in kinds.values() for x in v])
        out.setdefault("pipeline_refined", {})[name] = {
            "network_only_same_frames": _stats(net),
            "cold_iid_frames": _stats(cold),
            "cold_iid_with_search": _stats(cold_s),
            "stream": {
                **_stats(warm),
                "chord_frames": len(kinds.get("chord", [])),
                "chord": _stats(np.array(kinds["chord"])) if "chord" in kinds else None,
                "lm_frames": len(kinds.get("lm", [])),
            },
            "stream_over_network": round(float(warm.mean() / net.mean()), 3),
        }
    # ---- the cold pipeline's parts, each alone on the same one-array frames
    loc = Localizer.load(threads=1, backend="onnxruntime")
    refiner = Refiner(model, replace(base, warm_deg=0.0))
    x1 = [(features(f[0][None], f[1][None], loc.norm)[0],) for f in one]
    alive1 = [~f[1] & np.isfinite(f[0]).all(axis=1) for f in one]
    raw1 = [(loc.engine.run(x[0])[0], loc.threshold, loc.min_angle) for x in x1]
    det1 = [decode(*r) for r in raw1]
    parts = {
        "features": _cpu(lambda r, d: features(r[None], d[None], loc.norm), one),
        "network": _cpu(loc.engine.run, x1),
        "postprocess": _cpu(decode, raw1),
        "refinement": _cpu(
            refiner.refine, [(f[0], a, d) for f, a, d in zip(one, alive1, det1, strict=True)]
        ),
    }
    # the refinement's own parts on the same frames: the start grid, then Levenberg–Marquardt
    # from the grid's best start (what Refiner.fit runs for one array of a nominal table)
    s_ = refiner.settings
    prep = []
    for f, a, d in zip(one, alive1, det1, strict=True):
        if len(d) == 0:
            continue
        meas, use = refiner._usable(f[0], a)
        p0 = d.p_n / np.linalg.norm(d.p_n, axis=1, keepdims=True)
        prep.append((meas, use, p0, [model] * len(p0)))
    starts = [refiner._start(*q) for q in prep]
    n_iter = [s_.max_iter + s_.iter_per_array * (len(q[2]) - 1) for q in prep]
    lm_args = [
        (q[0], q[1], vehicle_rows(q[2], h), g, q[3], n)
        for q, (h, g), n in zip(prep, starts, n_iter, strict=True)
    ]
    out["cold_split"] = {
        **{k: round(1e3 * float(v.mean()), 4) for k, v in parts.items()},
        "refinement_start_grid": round(1e3 * float(_cpu(refiner._start, prep).mean()), 4),
        "refinement_lm": round(1e3 * float(_cpu(refiner._lm, lm_args).mean()), 4),
        "lm_evaluations_mean": round(
            float(np.mean([refiner._lm(*a).iterations for a in lm_args])), 3
        ),
        "unit": "ms per frame (mean, process CPU)",
    }
    # ---- 12 arrays on a node, cold frames: refinement without / with the residual search
    with _icosahedral_positions():
        d12 = case(
            NOMINAL,
            12,
            60,
            4244,
            EVAL_STRUTS,
            EVAL_VARIATION_SEED,
            EVAL_NODES,
            min_separation_deg=55.0,
        )
    f12 = [(d12.readings[i].astype(np.float64), _dead(d12, i)) for i in range(len(d12))]
    loc = Localizer.load(threads=1, backend="onnxruntime")
    loc.refiner = Refiner(model, replace(base, warm_deg=0.0))
    r12 = _cpu(loc.locate, f12)
    loc.search = ResidualSearch(loc.refiner)
    s12 = _cpu(loc.locate, f12)
    out["twelve_arrays"] = {"refined": _stats(r12), "refined_and_search": _stats(s12)}
    # ---- 5 arrays on a node (the network's 5-array frames above), cold frames, refined
    loc.search = None
    out["five_arrays"] = {"refined": _stats(_cpu(loc.locate, frames[400:]))}
    # ---- table-LM, for scale (one array)
    models = bl.Models(EVAL_VARIATION_SEED)
    ref = bl.hybrid_refiner(models.nominal)

    def lm_frame(r: np.ndarray, dead: np.ndarray) -> None:
        bl.table_lm(ref, r, bl.usable(r, dead), lambda p: [models.nominal] * len(p))

    lm = _cpu(lm_frame, one[:40])
    out["table_lm_1_array"] = _stats(lm)
    out["model_bytes"] = ort.path.stat().st_size
    out["response_bytes"] = DEFAULT_RESPONSE.stat().st_size
    out["target"] = ">= 1000 frames/s, p99 <= 2 ms (pipeline, 1 array); numpy <= 2x onnxruntime"
    return out
