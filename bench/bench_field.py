"""The pose field model (freesn_sim.posefield) against the direct model (NodeFieldModel).

Validation: seeded random configurations — single arrays at heights over the whole Table I range
(−15 … 10 mm, contact included), nodes with 2–5 arrays ≥ 55° apart, and pairs at the closest
allowed spacing (55°, both touching) — with the earth's field and a random node attitude; the
direct model at its default l_max 160.  Per sensor the error over the target
max(1 % of |B|, 2 LSB of the MLX90393 at GAIN_SEL 0, RES 1 = 3.0 µT): max, p99, median; with the
first-order interaction and superposition alone.  Speed: CPU time per node frame, one BLAS and
one magpylib thread, for a 10-node × 5-array swarm in one call and for single-node calls, and the
direct model's on the same configurations (the speed-up is a same-run ratio).  The connector
tables come from ``FREESN_SIM_CACHE`` (built the first time, ≈ 8 s CPU each plus 15 s once for the
shared patch response); one of each is built fresh to time the build.
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from typing import Any

import numpy as np


def _stats(r: np.ndarray) -> dict[str, float]:
    return {
        "max": round(float(r.max()), 4),
        "p99": round(float(np.percentile(r, 99)), 4),
        "median": round(float(np.median(r)), 5),
    }


def run() -> dict[str, Any]:
    import magpylib

    from freesn_agent.ids import Side
    from freesn_sim import response
    from freesn_sim.field import ArrayPose, NodeFieldModel
    from freesn_sim.posefield import PoseFieldModel
    from freesn_sim.sensors import mlx_lsb
    from freesn_sim.shell import ShellModel
    from freesn_sim.variation import StrutVariation

    threads = magpylib.defaults.threads
    magpylib.defaults.threads = 1
    shell = ShellModel()
    lsb2 = 2.0 * mlx_lsb(0, 1)[0]
    rng = np.random.default_rng(2024)
    struts = [StrutVariation.draw(s, 0) for s in range(5)]

    def unit() -> np.ndarray:
        v = rng.standard_normal(3)
        out: np.ndarray = v / np.linalg.norm(v)
        return out

    def spaced(n: int) -> list[np.ndarray]:
        while True:
            pts = [unit()]
            for _ in range(4000):
                if len(pts) == n:
                    return pts
                c = unit()
                if all(float(c @ q) <= math.cos(math.radians(55.0)) for q in pts):
                    pts.append(c)

    def pose(p: np.ndarray, h: float, k: int) -> ArrayPose:
        return ArrayPose(p, float(rng.uniform(-math.pi, math.pi)), h, struts[k % 5],
                         Side(int(rng.integers(0, 2))))  # fmt: skip

    cases: list[tuple[str, list[ArrayPose]]] = []
    heights = [-0.015, -0.002, 0.0, 0.0002, 0.0005, 0.001, *rng.uniform(0.0, 0.010, 18)]
    for k, h in enumerate(heights):
        cases.append(("single", [pose(unit(), float(h), k)]))
    for n in (2, 2, 2, 3, 3, 3, 4, 4, 4, 5, 5, 5):
        hs = [0.0 if rng.random() < 0.4 else float(rng.uniform(-0.003, 0.010)) for _ in range(n)]
        pts = spaced(n)
        cases.append(("multi", [pose(pts[k], hs[k], k) for k in range(n)]))
    a = math.radians(55.0)
    for k in range(4):
        R = np.linalg.qr(rng.standard_normal((3, 3)))[0]
        pair = [R @ np.array([0.0, 0.0, 1.0]), R @ np.array([math.sin(a), 0.0, math.cos(a)])]
        cases.append(("closest_55deg", [pose(p, 0.0, k + j) for j, p in enumerate(pair)]))
    rots = [np.linalg.qr(rng.standard_normal((3, 3)))[0] for _ in cases]

    # ---- tables: a connector's and the shared patch response built fresh (timed), the rest
    # from the cache
    build_cpu, mb = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, var, patch in (
            ("per_connector", struts[0], False),
            ("shared_nominal_with_patch_response", StrutVariation.nominal(), True),
        ):
            c0 = time.process_time()
            r = response.connector_response(var, Side.LOWER, shell, cache_dir=tmp,
                                            patch_response=patch)  # fmt: skip
            build_cpu[name] = round(time.process_time() - c0, 2)
            mb[name] = round(r.nbytes / 1e6, 2)
    model = PoseFieldModel(shell=shell)
    c0 = time.process_time()
    model.prepare((v, side) for v in struts for side in Side)
    prepare_cpu = time.process_time() - c0

    # ---- validation
    direct = NodeFieldModel(shell=shell)
    ratios: dict[str, dict[bool, list[np.ndarray]]] = {}
    abs_err: dict[bool, list[float]] = {True: [], False: []}
    direct_cpu: dict[int, list[float]] = {}
    for (kind, arrays), R in zip(cases, rots, strict=True):
        c0 = time.process_time()
        ref = direct.field_at_sensors(arrays, R)
        direct_cpu.setdefault(len(arrays), []).append(time.process_time() - c0)
        tol = np.maximum(0.01 * np.linalg.norm(ref, axis=1), lsb2)
        for inter in (True, False):
            model.interaction = inter
            e = np.linalg.norm(model.field_at_sensors(arrays, R) - ref, axis=1)
            ratios.setdefault(kind, {True: [], False: []})[inter].append(e / tol)
            abs_err[inter].append(float(e.max()))
    model.interaction = True
    val: dict[str, Any] = {}
    for kind, by in ratios.items():
        val[kind] = {
            "nodes": len(by[True]),
            "with_interaction": _stats(np.concatenate(by[True])),
            "superposition_only": _stats(np.concatenate(by[False])),
        }
    allr = np.concatenate([r for by in ratios.values() for r in by[True]])
    val["all"] = {"sensors": int(allr.size), **_stats(allr)}
    val["max_abs_error_uT"] = {
        "with_interaction": round(max(abs_err[True]) * 1e6, 2),
        "superposition_only": round(max(abs_err[False]) * 1e6, 2),
    }

    # ---- speed: 10 nodes × 5 arrays, one call; single-node calls
    nodes = [[pose(p, float(rng.uniform(-0.002, 0.008)), k) for k, p in enumerate(spaced(5))]
             for _ in range(10)]  # fmt: skip
    nrot = [np.linalg.qr(rng.standard_normal((3, 3)))[0] for _ in nodes]
    model.field_at_sensors_many(nodes, nrot)
    reps = 40
    c0 = time.process_time()
    for _ in range(reps):
        model.field_at_sensors_many(nodes, nrot)
    swarm_frame = (time.process_time() - c0) / reps

    def per_call(arrays: list[list[ArrayPose]], n: int) -> float:
        c0 = time.process_time()
        for _ in range(n):
            for arr, R in zip(arrays, nrot, strict=True):
                model.field_at_sensors(arr, R)
        return (time.process_time() - c0) / n / len(arrays)

    node_call_5 = per_call(nodes, 10)
    node_call_1 = per_call([arr[:1] for arr in nodes], 10)
    c0 = time.process_time()
    for _ in range(3):
        direct.field_at_sensors(nodes[0], nrot[0])
    direct_5 = (time.process_time() - c0) / 3

    # ---- the fake swarm's static fast path (FieldTables memo) on five-struts, l_max 160
    from freesn_sim.scenario import load_scenario
    from freesn_sim.swarm.fields import FieldTables

    w = load_scenario("five-struts").build_world(seed=0)
    node = w.node_ids[0]
    fast: dict[str, float] = {}
    out = {}
    for memo in (True, False):
        ft = FieldTables(w, l_max=160, memo=memo)
        ft.prepare()
        out[memo] = ft.field_n(node)
        c0 = time.process_time()
        for _ in range(200):
            ft.field_n(node)
        fast["memo_hit" if memo else "no_memo"] = (time.process_time() - c0) / 200
    magpylib.defaults.threads = threads
    per_node = swarm_frame / len(nodes)
    return {
        "target": "per sensor max(1 % of |B|, 2 LSB = 3.0 µT); ratios are error / target",
        "validation_l_max": shell.params.l_max,
        "validation": val,
        "swarm_10_nodes_x_5_arrays": {
            "cpu_ms_per_swarm_frame": round(swarm_frame * 1e3, 2),
            "cpu_ms_per_node_frame": round(per_node * 1e3, 3),
            "node_frames_per_cpu_s": round(1.0 / per_node),
            "core_fraction_at_20Hz": round(20.0 * swarm_frame, 3),
        },
        "single_node_call_cpu_ms": {
            "1_array": round(node_call_1 * 1e3, 3),
            "5_arrays": round(node_call_5 * 1e3, 3),
        },
        "direct_cpu_s_per_node_frame": {
            "1_array": round(float(np.median(direct_cpu[1])), 3),
            "5_arrays": round(direct_5, 3),
        },
        "speedup_vs_direct": {
            "5_arrays_swarm_call": round(direct_5 / per_node),
            "5_arrays_node_call": round(direct_5 / node_call_5),
            "1_array_node_call": round(float(np.median(direct_cpu[1])) / node_call_1),
        },
        "swarm_field_tables_five_struts_cpu_ms_per_read": {
            "memo_hit": round(fast["memo_hit"] * 1e3, 4),
            "no_memo": round(fast["no_memo"] * 1e3, 4),
            "max_abs_difference_T": float(np.abs(out[True] - out[False]).max()),
        },
        "table_build_cpu_s": build_cpu,
        "table_mb": mb,
        "model_table_mb_10_connectors": round(model.nbytes / 1e6, 1),
        "tables_prepare_cpu_s_10_connectors": round(prepare_cpu, 2),
        "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
    }
