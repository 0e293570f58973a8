"""The localizer's pull between two arrays near the separation limit (issue 13, fig18).

    python -m freesn_lab.localizer.pull [--samples 300] [--model FILE] [--json]

Frames of two (and three) arrays placed at controlled separations (bins of 1° from 54° to 60°,
then 60–65°, 65–70°, 70–75°), otherwise drawn as the simulator's data sets draw them (random
headings, gaps, struts of a variation population, calibrated nodes: :func:`.conditions.case`
with only the position draw replaced).  Each estimate is matched to its array (nearest, within
``MATCH_DEG``); its error is split, in the tangent plane at the true centre, into the component
*towards the nearest other array* (positive = pulled towards it) and the component across that
direction.  Per separation bin: mean and RMS towards, RMS across, overall RMS, missed arrays.

Two sets: the **report** set (the evaluation's struts, ``EVAL_STRUTS`` of population 1) and the
**selection** set (``SELECT_STRUTS`` of population 3, other seeds) on which a fix is chosen; the
report table never feeds back into a choice.

Stages compared (``--stages``): ``network`` (the network + threshold + SAC + NMS, as shipped, the
simulated swarm's path before issue 13's fix) and ``pairs`` (the node agent's path: the close-pair
refit of :mod:`freesn_agent.localizer.pairs`).  Other views: ``--measured`` (the error binned by
the *measured* separation at a true 60°: the selection effect of the strut-log analysis),
``--diagnose`` (bias of the candidate in the true triangle, of NMS's pick and of the C-weighted
mean of candidates), ``--fig18-start SEED`` (the swarm's fig18 start, per connector).  Findings:
``CLOSE_PAIRS.md`` next to this file.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent.localizer.model import Localizer
from freesn_agent.localizer.postprocess import Detections, decode, sac_to_cart

from . import dataset as ds
from .conditions import NOMINAL, case
from .datafile import LocalizerData
from .evaluate import EVAL_NODES, EVAL_STRUTS, EVAL_VARIATION_SEED
from .randomise import SELECT_STRUTS, SELECT_VARIATION_SEED

F64 = NDArray[np.float64]

#: separation bins (deg), [lo, hi)
BINS_DEG: tuple[tuple[float, float], ...] = (
    (54.0, 55.0),
    (55.0, 56.0),
    (56.0, 57.0),
    (57.0, 58.0),
    (58.0, 59.0),
    (59.0, 60.0),
    (60.0, 65.0),
    (65.0, 70.0),
    (70.0, 75.0),
)
MATCH_DEG = 10.0
#: magnet heights (m) of connectors resting on the shell as in the swarm (its rest height 0.6 mm)
REST_HEIGHTS = (0.0, 0.6e-3)
REPORT_SEED = 13_100
SELECT_SEED = 13_500


def _tangent_towards(p: F64, q: F64) -> F64:
    """Unit tangent at ``p (n, 3)`` along the great circle towards ``q (n, 3)``."""
    t = q - np.sum(p * q, axis=1, keepdims=True) * p
    out: F64 = t / np.linalg.norm(t, axis=1, keepdims=True)
    return out


def _rotate_towards(p: F64, t: F64, angle: F64) -> F64:
    """``p (n, 3)`` moved by ``angle (n,)`` rad along the unit tangents ``t (n, 3)``."""
    a = angle[:, None]
    out: F64 = np.cos(a) * p + np.sin(a) * t
    return out


@contextlib.contextmanager
def placed_positions(sep_deg: tuple[float, float], n_arrays: int) -> Iterator[None]:
    """Let the simulator place arrays at a separation drawn uniformly in ``sep_deg`` (deg).

    Array 0 is uniform on the sphere; array 1 at that separation from it in a random direction;
    with three arrays, array 2 at a separation from array 0 drawn from the same range, in a random
    direction at least ``sep_deg[0]`` from array 1 (rejection).  Only
    ``freesn_lab.localizer.dataset.draw_positions`` is replaced, restored after.
    """
    lo, hi = (math.radians(x) for x in sep_deg)

    def draw(rng: np.random.Generator, counts: Any, min_sep: float, max_arrays: int) -> F64:
        m = len(counts)
        out = np.full((m, max_arrays, 3), np.nan)
        p0 = ds.random_unit(rng, m)
        out[:, 0] = p0
        for i in range(m):
            pts = [p0[i]]
            while len(pts) < int(counts[i]):
                t = ds.random_unit(rng, 1)[0]
                t = _tangent_towards(p0[i : i + 1], t[None])
                c = _rotate_towards(p0[i : i + 1], t, np.array([rng.uniform(lo, hi)]))[0]
                if all(float(np.dot(c, q)) <= math.cos(lo) + 1e-12 for q in pts[1:]):
                    pts.append(c)
            out[i, : len(pts)] = np.array(pts)
        return out

    with ds.positions_drawn_by(draw):
        yield


#: field models of the frames: the data sets' superposition of single-array tables, or the
#: swarm's pose field model (:class:`freesn_sim.posefield.PoseFieldModel`, l_max 96 as
#: ``freesn_sim.swarm.fields.FieldTables``) with or without the arrays' interaction through
#: the shell's saturation
FIELDS = ("dataset", "pose", "pose-linear")

_POSE_MODELS: dict[bool, Any] = {}


def _pose_model(interaction: bool) -> Any:
    from freesn_sim.posefield import PoseFieldModel
    from freesn_sim.shell import ShellModel, ShellParams

    if interaction not in _POSE_MODELS:
        shell = ShellModel(ShellParams(l_max=96))
        _POSE_MODELS[interaction] = PoseFieldModel(shell=shell, interaction=interaction)
    return _POSE_MODELS[interaction]


def frames(
    sep_deg: tuple[float, float],
    n_arrays: int,
    samples: int,
    seed: int,
    selection: bool,
    field: str = "pose",
    height_range: tuple[float, float] | None = None,
) -> LocalizerData:
    """Frames of ``n_arrays`` arrays at separations in ``sep_deg`` (module docstring).

    ``field`` (:data:`FIELDS`): ``"dataset"`` keeps the readings of :func:`.conditions.case`;
    the pose models recompute them from the same truth (positions, headings, heights, struts,
    sides) through the same simulated nodes and their zero-field calibration, with a random node
    attitude per frame for the earth's field.  ``height_range`` (m): magnet heights (default the
    data sets' attached range)."""
    struts, var = (
        (SELECT_STRUTS, SELECT_VARIATION_SEED)
        if selection
        else (
            EVAL_STRUTS,
            EVAL_VARIATION_SEED,
        )
    )
    if field not in FIELDS:
        raise ValueError(f"field must be one of {FIELDS}, got {field!r}")
    kw: dict[str, Any] = {} if height_range is None else {"height_range": height_range}
    with placed_positions(sep_deg, n_arrays):
        d = case(NOMINAL, n_arrays, samples, seed, struts, var, EVAL_NODES, **kw)
    if field == "dataset":
        return d
    return _pose_readings(d, seed, var, field == "pose")


def _pose_readings(d: LocalizerData, seed: int, var: int, interaction: bool) -> LocalizerData:
    """``d`` with its readings recomputed by the pose field model (see :func:`frames`)."""
    from freesn_agent.ids import Side
    from freesn_agent.quat import random as random_quat
    from freesn_agent.quat import to_matrix
    from freesn_sim.field import ArrayPose
    from freesn_sim.variation import StrutVariation

    from .conditions import calibrate_nodes, make_nodes

    # the nodes of conditions.case (same generator, same order of draws)
    rng = np.random.default_rng([0xC0DE, seed])
    shell = NOMINAL.shell()
    nodes = make_nodes(rng, EVAL_NODES, 0.0)
    cals = calibrate_nodes(nodes, rng, shell)
    model = _pose_model(interaction)
    assert d.strut_id is not None and d.side is not None
    assert d.magnet_height is not None and d.heading is not None
    rng_att = np.random.default_rng([0x9011, seed])
    R_w_n = to_matrix(random_quat(len(d), rng_att))
    variations: dict[int, StrutVariation] = {}
    poses = []
    for i in range(len(d)):
        arrays = []
        for a in range(int(d.n_arrays[i])):
            sid = int(d.strut_id[i, a])
            if sid not in variations:
                variations[sid] = StrutVariation.draw(sid, var)
            side = Side(int(d.side[i, a]))
            h = float(d.magnet_height[i, a])
            arrays.append(ArrayPose(d.p_n[i, a], float(d.heading[i, a]), h, variations[sid], side))
        poses.append(arrays)
    b = model.field_at_sensors_many(poses, list(R_w_n))
    assert d.node is not None
    r = np.empty_like(b)
    for j, (nd, cal) in enumerate(zip(nodes, cals, strict=True)):
        sel = d.node == j
        if sel.any():
            r[sel] = cal.apply(nd.codes(b[sel]) * nd.lsb)
    d.readings = r.astype(np.float32)
    d.meta = {**d.meta, "field": "pose" if interaction else "pose-linear"}
    return d


def split_errors(est: Sequence[F64], d: LocalizerData) -> dict[str, F64]:
    """Per true array (flattened over frames): error towards its nearest other array and across
    (rad, signed; NaN when missed), that separation (rad), and whether it was found.

    ``est[i]`` ``(n_i, 3)`` estimates of frame i, matched greedily by nearest angle."""
    tow: list[float] = []
    acr: list[float] = []
    sep: list[float] = []
    fp = 0
    cos_match = math.cos(math.radians(MATCH_DEG))
    for i, e in enumerate(est):
        n = int(d.n_arrays[i])
        p = d.p_n[i, :n]
        cosm = p @ p.T
        np.fill_diagonal(cosm, -2.0)
        nearest = np.argmax(cosm, axis=1)
        dots = p @ e.T if len(e) else np.zeros((n, 0))
        taken: set[int] = set()
        for a in np.argsort(-(dots.max(axis=1) if len(e) else np.zeros(n))):
            q = p[nearest[a]]
            sep.append(math.acos(min(1.0, float(cosm[a, nearest[a]]))))
            j = -1
            if len(e):
                order = np.argsort(-dots[a])
                j = next((int(k) for k in order if int(k) not in taken), -1)
            if j < 0 or dots[a, j] < cos_match:
                tow.append(math.nan)
                acr.append(math.nan)
                continue
            taken.add(j)
            t = _tangent_towards(p[a : a + 1], q[None])[0]
            x = np.cross(p[a], t)
            v = e[j] - p[a]
            tow.append(float(v @ t))
            acr.append(float(v @ x))
        fp += len(e) - len(taken)
    return {
        "towards": np.array(tow),
        "across": np.array(acr),
        "sep": np.array(sep),
        "fp": np.array([fp]),
    }


def summarise(err: dict[str, F64]) -> dict[str, float]:
    """Bias and RMS (deg) of :func:`split_errors` results."""
    t, a = err["towards"], err["across"]
    ok = np.isfinite(t)
    deg = math.degrees
    return {
        "arrays": len(t),
        "missed": int((~ok).sum()),
        "false_pos": int(err["fp"].sum()),
        "bias_towards_deg": round(deg(float(np.mean(t[ok]))), 3) if ok.any() else math.nan,
        "rms_towards_deg": round(deg(math.sqrt(float(np.mean(t[ok] ** 2)))), 3),
        "rms_across_deg": round(deg(math.sqrt(float(np.mean(a[ok] ** 2)))), 3),
        "rms_deg": round(deg(math.sqrt(float(np.mean(t[ok] ** 2 + a[ok] ** 2)))), 3),
    }


def candidate_table(loc: Localizer, d: LocalizerData) -> dict[str, Any]:
    """Where the pull arises: per true array, the error towards the other array of (i) the
    candidate NMS keeps (highest C near it), (ii) the candidate of the triangle that contains
    the true centre, (iii) the C-weighted mean of all its candidates; and how often NMS keeps a
    triangle other than the true one."""
    from freesn_agent.grid import grid

    raw = loc.raw(d.readings.astype(np.float64), d.dead)
    g = grid()
    kept, own, wmean = [], [], []
    other_tri = 0
    n_tot = 0
    cos_match = math.cos(math.radians(MATCH_DEG))
    for i, o in enumerate(raw):
        n = int(d.n_arrays[i])
        p = d.p_n[i, :n]
        k = np.flatnonzero(o[:, 0] >= loc.threshold)
        if len(k) == 0:
            continue
        c = sac_to_cart(o[k, 1:].astype(np.float64), k)
        s = o[k, 0].astype(np.float64)
        true_tri = g.triangle_of(p) if hasattr(g, "triangle_of") else d.triangle[i, :n]
        for a in range(n):
            q = p[1 - a] if n == 2 else p[np.argsort(-(p @ p[a]))[1]]
            t = _tangent_towards(p[a : a + 1], q[None])[0]
            near = (c @ p[a]) >= cos_match
            if not near.any():
                continue
            n_tot += 1
            kn, cn, sn = k[near], c[near], s[near]
            best = int(np.argmax(sn))
            kept.append(float((cn[best] - p[a]) @ t))
            hit = np.flatnonzero(kn == int(true_tri[a]))
            if len(hit):
                own.append(float((cn[hit[0]] - p[a]) @ t))
            if kn[best] != int(true_tri[a]):
                other_tri += 1
            m = (sn[:, None] * cn).sum(0)
            m /= np.linalg.norm(m)
            wmean.append(float((m - p[a]) @ t))
    deg = math.degrees
    return {
        "nms_pick_bias_deg": round(deg(float(np.mean(kept))), 3),
        "true_triangle_bias_deg": round(deg(float(np.mean(own))), 3),
        "true_triangle_found": len(own),
        "weighted_mean_bias_deg": round(deg(float(np.mean(wmean))), 3),
        "nms_kept_other_triangle": other_tri,
        "arrays": n_tot,
    }


Stage = Callable[[Localizer, LocalizerData], list[F64]]


def network_stage(loc: Localizer, d: LocalizerData) -> list[F64]:
    """The shipped path without refinement (the swarm's ``refine = false``)."""
    raw = loc.raw(d.readings.astype(np.float64), d.dead)
    return [decode(o, loc.threshold, loc.min_angle).p_n for o in raw]


def located_stage(loc: Localizer, d: LocalizerData) -> list[F64]:
    """:meth:`Localizer.locate` frame by frame: whatever the localizer is configured to run."""
    r = d.readings.astype(np.float64)
    out = []
    for i in range(len(d)):
        det: Detections = loc.locate(r[i], d.dead[i] if d.dead is not None else None)
        out.append(det.p_n)
    return out


def pairs_stage(loc: Localizer, d: LocalizerData) -> list[F64]:
    """The node agent's path (``[localizer] pair_refit = true``): the network, then the
    close-pair refit (:mod:`freesn_agent.localizer.pairs`) on the shipped response model."""
    from dataclasses import replace

    from freesn_agent.localizer.pairs import PairRefit

    return located_stage(replace(loc, refiner=None, pairs=PairRefit()), d)


STAGES: dict[str, Stage] = {"network": network_stage, "pairs": pairs_stage}


def table(
    stages: dict[str, Stage],
    loc: Localizer,
    samples: int,
    selection: bool,
    counts: Sequence[int] = (2, 3),
    bins: Sequence[tuple[float, float]] = BINS_DEG,
    field: str = "pose",
    height_range: tuple[float, float] | None = None,
) -> dict[str, Any]:
    """Per array count and separation bin, :func:`summarise` of each stage, and its CPU time
    (frames: :func:`frames` with ``field`` and ``height_range``)."""
    out: dict[str, Any] = {}
    base = SELECT_SEED if selection else REPORT_SEED
    for n in counts:
        rows: dict[str, Any] = {}
        for b, sep in enumerate(bins):
            d = frames(sep, n, samples, base + 100 * n + b, selection, field, height_range)
            row: dict[str, Any] = {}
            for name, fn in stages.items():
                t0 = time.process_time()
                est = fn(loc, d)
                dt = time.process_time() - t0
                row[name] = {
                    **summarise(split_errors(est, d)),
                    "cpu_ms_per_frame": dt / len(d) * 1e3,
                }
                row[name]["cpu_ms_per_frame"] = round(row[name]["cpu_ms_per_frame"], 3)
            rows[f"{sep[0]:.0f}-{sep[1]:.0f}"] = row
        out[f"{n}-arrays"] = rows
    return out


def measured_table(
    loc: Localizer,
    samples: int,
    true_deg: tuple[float, float] = (59.5, 60.5),
    field: str = "pose",
    height_range: tuple[float, float] | None = REST_HEIGHTS,
) -> dict[str, Any]:
    """Two arrays at a TRUE separation in ``true_deg`` (a tetrahedron's 60°, as fig18's nodes
    hold most of the time), the network's error towards the other array binned by the MEASURED
    separation (the angle between the two estimates), as the strut-log analysis binned it.

    A measured separation short of the true one selects frames whose errors point at each other,
    so this binning shows a "pull" that the network does not have (compare :func:`table`, binned
    by the true separation)."""
    d = frames(true_deg, 2, samples, REPORT_SEED + 77, False, field, height_range)
    est = network_stage(loc, d)
    tow, meas = [], []
    for i, e in enumerate(est):
        if len(e) != 2:
            continue
        p = d.p_n[i, :2]
        if float(e[0] @ p[0]) < float(e[1] @ p[0]):
            e = e[::-1]
        ms = math.degrees(math.acos(min(1.0, float(e[0] @ e[1]))))
        for a in range(2):
            t = _tangent_towards(p[a : a + 1], p[1 - a][None])[0]
            tow.append(math.degrees(float((e[a] - p[a]) @ t)))
            meas.append(ms)
    tw, ms_a = np.array(tow), np.array(meas)
    out: dict[str, Any] = {}
    for lo in range(55, 66):
        sel = (ms_a >= lo) & (ms_a < lo + 1)
        if sel.sum() >= 10:
            out[f"{lo}-{lo + 1}"] = {
                "n": int(sel.sum()),
                "bias_towards_deg": round(float(tw[sel].mean()), 3),
                "rms_towards_deg": round(math.sqrt(float(np.mean(tw[sel] ** 2))), 3),
            }
    out["all"] = {
        "n": len(tw),
        "bias_towards_deg": round(float(tw.mean()), 3),
        "rms_towards_deg": round(math.sqrt(float(np.mean(tw**2))), 3),
    }
    return out


def fig18_start(seed: int, frames_per_node: int = 20) -> dict[str, Any]:
    """The fig18 start as the swarm builds it (physics world settled, connectors at rest, the
    swarm's field tables and each node's own chips): per node and connector, the mean angle
    (deg) between the truth and the network's / the agent's (pair refit, warm) estimate over
    ``frames_per_node`` frames (fresh sensor noise), and the nearest other connector (deg)."""
    from dataclasses import replace

    from freesn_agent.localizer.pairs import PairRefit
    from freesn_sim.swarm import SwarmOptions
    from freesn_sim.swarm.launcher import Swarm

    opts = SwarmOptions(scenario="fig18", seed=seed, world="physics", calibrate_imu=True)
    sw = Swarm(opts)
    net = Localizer.load()
    out: dict[str, Any] = {}
    for n in sw.world.node_ids:
        truth = np.array([a.p_n for a in sw.world.arrays(n)])
        names = [f"s{sid}-{side.name.lower()}" for sid, side in sw.world.connectors_on(n)]
        agent = replace(net, pairs=PairRefit(warm_deg=3.0))
        err = np.zeros((2, len(truth)))
        for _ in range(frames_per_node):
            r = sw.port.node_magnetometers(n)
            dead: NDArray[np.bool_] = np.asarray(~np.isfinite(r).all(axis=1), dtype=bool)
            r = np.where(dead[:, None], 0.0, r)
            for k, loc in enumerate((net, agent)):
                det = loc.locate(r, dead)
                c = np.clip(det.p_n @ truth.T, -1.0, 1.0).max(axis=0) if len(det) else -1.0
                err[k] += np.degrees(np.arccos(c)) / frames_per_node
        c = truth @ truth.T
        np.fill_diagonal(c, -1.0)
        near = np.degrees(np.arccos(np.clip(c.max(axis=1), -1.0, 1.0)))
        out[f"n{n}"] = {
            nm: {
                "nearest_deg": round(float(near[i]), 1),
                "network_deg": round(float(err[0, i]), 3),
                "agent_deg": round(float(err[1, i]), 3),
            }
            for i, nm in enumerate(names)
        }
    return out


def print_table(res: dict[str, Any], file: Any = sys.stdout) -> None:
    for n, rows in res.items():
        print(f"== {n}", file=file)
        stages = list(next(iter(rows.values())).keys())
        head = "  bin    " + "".join(f"| {s:>34} " for s in stages)
        print(head, file=file)
        print("         " + "| bias→  rms→  rms⊥  rms  miss/fp  " * len(stages), file=file)
        for b, row in rows.items():
            cells = "".join(
                f"| {r['bias_towards_deg']:5.2f} {r['rms_towards_deg']:5.2f} "
                f"{r['rms_across_deg']:5.2f} {r['rms_deg']:5.2f} "
                f"{r['missed']:3d}/{r['false_pos']:<3d}  "
                for r in row.values()
            )
            print(f"  {b:7s}{cells}", file=file)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=None)
    p.add_argument("--samples", type=int, default=300)
    p.add_argument("--selection", action="store_true", help="the selection set (choosing a fix)")
    p.add_argument("--counts", default="2,3")
    p.add_argument("--field", default="pose", choices=FIELDS)
    p.add_argument(
        "--rest", action="store_true", help="magnets at the swarm's rest height (0–0.6 mm)"
    )
    p.add_argument("--stages", default="network,pairs", help=f"of {', '.join(STAGES)}")
    p.add_argument("--diagnose", action="store_true", help="candidate / NMS breakdown")
    p.add_argument("--fig18-start", type=int, metavar="SEED", help="the swarm's fig18 start")
    p.add_argument(
        "--measured", action="store_true", help="true 60°, binned by measured separation"
    )
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    loc = Localizer.load(a.model)
    counts = [int(x) for x in a.counts.split(",")]
    hr = REST_HEIGHTS if a.rest else None
    if a.fig18_start is not None:
        print(json.dumps(fig18_start(a.fig18_start), indent=1))
        return 0
    if a.measured:
        print(json.dumps(measured_table(loc, a.samples, field=a.field), indent=1))
        return 0
    if a.diagnose:
        out = {}
        for sep in BINS_DEG:
            d = frames(sep, 2, a.samples, SELECT_SEED + 7 + int(sep[0]), True, a.field, hr)
            out[f"{sep[0]:.0f}-{sep[1]:.0f}"] = candidate_table(loc, d)
        print(json.dumps(out, indent=1))
        return 0
    stages = {k: STAGES[k] for k in a.stages.split(",")}
    res = table(stages, loc, a.samples, a.selection, counts, BINS_DEG, a.field, hr)
    if a.json:
        print(json.dumps(res, indent=1))
    else:
        print_table(res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
