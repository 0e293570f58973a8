"""``freesn eval fusion``: Table IV (node relative pose, Sec. VI-E, Fig. 16) in simulation.

The simulator's ``triangle`` scenario: nodes 1 (base, root) and 2 fixed, node 3 on top; strut 1
joins the base nodes (1 -> 2), strut 2 is the left path (1 -> 3), strut 3 the right path
(2 -> 3).  The lower vehicles of struts 2 and 3 follow the scenario's swing waypoints (shortest-arc
controller of :mod:`freesn_agent.control.arc`, fed with the world's true strut orientation so that
the trajectory is the scenario's whatever the estimates), which rocks node 3 about the base edge.

Every ``sample_s`` the module estimates are formed and node 3's pose in the root's H frame is
estimated (Table IV): Alg. 1 over the *left* path (spanning tree {1, 2}), Alg. 1 over the *right*
path (tree {1, 3}: 1 -> 2 -> 3), and the Eq. 20 optimisation (warm-started from the previous
sample) weighted by the covariances the estimates carry; ``optimised_uniform_weights`` is Eq. 20
with the one global weight set.  Errors against the world's truth: node position Euclidean error
(RMS, mm) and node orientation geodesic error (RMS, °) of node 3, the only moving node, as the
paper's node marker; the node centre stands for the marker.

*Bound* (``bound``): at every sample the Cramér–Rao bound of node 3's position
(:mod:`.bound`) at the true configuration under the error model the estimates state (their
covariances), reported as ``sqrt(mean trace)``; ``optimised_over_bound`` and
``bound_over_best_path`` compare it with the optimised and the better single-path error.
``calibration`` checks the stated model against the estimates' actual errors (per strut: RMS
error against the stated σ; mean normalised squared error (NEES), 2 for the axis and 1 for ψ if
the covariances are right).  ``bound_calibrated`` is the bound of the error model the estimates
actually have: the stated covariances with their level set by the measured pooled NEES (two
scalars, axis and ψ; the per-strut structure stays the filters'), so the optimiser's ratio to it
says how close the weighted Eq. 20 comes to the best any unbiased estimator can do on these
errors; the scale does not enter the estimator.  A single run has one draw of each contact's
systematic localizer error and of each accelerometer bias, so ``--seeds N`` pools N worlds (the
top-level figures; ``per_seed`` lists each).

*Where the covariances come from* (:mod:`.covariance`): with the filters, from the filters' own
outputs — the yaw filter's variance P plus the systematic error of its inputs (localizer, node
tilt) propagated through Eq. 18/19, and the strut filter's fixed-point attitude covariance from
its inputs' accuracy — never from the truth.  ``optimised_oracle_weights`` re-runs Eq. 20 with
per-strut variances measured from the run's actual errors: truth-derived, so optimistic (it knows
the realisation of the systematic errors); it is not a reachable figure.

Estimate sources (``estimates_source`` in the JSON; ``--source``, default ``auto``):

* ``"filters"`` (``auto`` when :mod:`freesn_agent.filters` imports): the module filters on the
  world's simulated sensors (:class:`.filterbank.FilterBank`); the first ``settle_s`` are not
  scored.  The filters' H frames have their own yaw, so each estimate is turned into the world's
  H_r by the root's yaw offset (:func:`.filterbank.align_to_world`) before scoring;
* ``"truth+noise"``: the world's exact estimates perturbed by
  :class:`freesn_lab.fusion.synthetic.NoiseModel` independently at every sample, carrying that
  model's covariances (exact here: the bound is the model's).

Localisation here is the filters package's ``truth+noise`` localisation model, not the GCN
localizer on the simulated field (that pipeline is evaluated by ``freesn eval localizer``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent import quat
from freesn_agent.angles import wrap_angle
from freesn_agent.errors import ConfigError
from freesn_agent.ids import Side
from freesn_coordinator.fusion import ConfigurationEstimate, ModuleEstimates, build_plan, fuse
from freesn_coordinator.optimise import OptimiseParams, Optimiser
from freesn_coordinator.topology import Topology
from freesn_sim.progress import Progress

from .bound import fusion_bound
from .covariance import InputAccuracy
from .filterbank import (
    FilterBank,
    align_to_world,
    node_gauges,
    world_estimates,
    world_topology,
    world_truth,
)
from .synthetic import NoiseModel, noisy_estimates, with_covariances

F64 = NDArray[np.float64]

__all__ = [
    "EvalConfig",
    "FilterBank",
    "align_to_world",
    "evaluate",
    "world_estimates",
    "world_topology",
    "world_truth",
]

ROOT, TOP = 1, 3
LEFT_WEIGHTS = {1: 0.5, 2: 0.0, 3: 1.0}  # spanning tree {2, 1}: node 3 through strut 2
RIGHT_WEIGHTS = {1: 0.0, 2: 1.0, 3: 0.0}  # spanning tree {1, 3}: node 3 through 1 -> 2 -> 3
ROWS = ("left_path", "right_path", "optimised", "optimised_uniform_weights")


@dataclass
class EvalConfig:
    """Simulation and sampling settings (s)."""

    seed: int = 0
    dt: float = 0.01
    sample_s: float = 0.1
    dwell_s: float | None = None  # per waypoint; default: the scenario's
    max_time_s: float = 120.0
    settle_s: float = 3.0  # filters: held still (gyro bias calibration, convergence), not scored
    noise: NoiseModel = field(default_factory=NoiseModel)
    params: OptimiseParams = field(default_factory=OptimiseParams)
    accuracy: InputAccuracy = field(default_factory=InputAccuracy.from_models)


def _drive(
    world: Any,
    scenario: Any,
    cfg: EvalConfig,
    on_step: Callable[[Any, int], None],
    hold_steps: int = 0,
) -> int:
    """Run the scenario's motions (all vehicles towards waypoint k together) after holding still
    for ``hold_steps``, calling ``on_step(world, k)`` after every step k = 1, 2, ...; returns the
    number of steps."""
    from freesn_agent.control.arc import ArcController

    motions = list(scenario.motions)
    if not motions:
        raise ConfigError(f"scenario {scenario.name!r}: no [[motions]] to drive")
    n_wp = min(len(m.waypoints) for m in motions)
    ctl = [ArcController() for _ in motions]
    nodes = [world.connection(m.strut, m.side) for m in motions]
    dwell = cfg.dwell_s if cfg.dwell_s is not None else max(m.dwell_s for m in motions)
    k = wp = 0
    t_wp = 0.0
    while wp < n_wp and k * cfg.dt < cfg.max_time_s:
        if k < hold_steps:
            for m in motions:
                world.set_wheel_speeds(m.strut, m.side, 0.0, 0.0)
            world.step(cfg.dt)
            k += 1
            on_step(world, k)
            continue
        done = True
        for m, c, nid in zip(motions, ctl, nodes, strict=True):
            cmd = c.command(world.q_h_s(m.strut, nid), m.waypoints[wp], m.side)
            world.set_wheel_speeds(m.strut, m.side, cmd.wheel_left, cmd.wheel_right)
            done = done and cmd.done
        world.step(cfg.dt)
        k += 1
        t_wp += cfg.dt
        if done or t_wp >= dwell:
            wp += 1
            t_wp = 0.0
            for c in ctl:
                c.reset()
        on_step(world, k)
    return k


def _rms(sq: list[float]) -> float:
    return math.sqrt(float(np.mean(sq))) if sq else math.nan


def _row(pos_sq: list[float], ang_sq: list[float]) -> dict[str, float]:
    return {
        "position_rms_mm": round(1e3 * _rms(pos_sq), 3),
        "orientation_rms_deg": round(math.degrees(_rms(ang_sq)), 3),
    }


def _filter_bank(
    world: Any, topo: Topology, rng: np.random.Generator, calib_steps: int
) -> FilterBank | None:
    """The filter bank, or None when :mod:`freesn_agent.filters` is missing or incompatible."""
    try:
        return FilterBank(world, topo, rng, calib_steps=calib_steps)
    except (ImportError, TypeError, AttributeError):
        return None


@dataclass
class _Sample:
    """One scored instant: the estimates, the truth and the gauges needed to compare them."""

    est: ModuleEstimates
    exact: ModuleEstimates  # the world's exact estimates (world H frames)
    gauge: dict[int, float]  # yaw of each node filter's H in the world's H_i (0: truth+noise)
    p_true: F64
    q_true: F64
    ends: dict[int, tuple[int, int]]  # (lower, upper) node of every two-ended strut


@dataclass
class _Run:
    source: str
    topology: Topology
    samples: list[_Sample] = field(default_factory=list)
    sq: dict[str, tuple[list[float], list[float]]] = field(
        default_factory=lambda: {k: ([], []) for k in ROWS}
    )
    bound_sq: list[float] = field(default_factory=list)
    bound_yaw: list[float] = field(default_factory=list)
    residual_max: float = 0.0
    #: the scored instants: world time (s) and the top node's pose per row and in truth
    #: (``"truth"``), position (3,) m and q (4,) in H_r -- what Fig. 16 plots
    times: list[float] = field(default_factory=list)
    poses: dict[str, list[tuple[F64, F64]]] = field(default_factory=dict)


def _rotate_cov(cov: F64, yaw: float) -> F64:
    r = quat.to_matrix(quat.yaw_quat(yaw))
    out: F64 = r @ cov @ r.T
    return out


def _in_world(s: _Sample) -> ModuleEstimates:
    """The exact world estimates carrying the sample's covariances, turned into world frames."""
    cov = {}
    for sid, c in s.est.q_h_s_cov.items():
        ref = s.est.q_h_s[sid][0]
        cov[sid] = _rotate_cov(np.asarray(c), s.gauge.get(ref, 0.0))
    return with_covariances(s.exact, cov, dict(s.est.yaw_var))


def _score(run: _Run, name: str, ce: ConfigurationEstimate, s: _Sample) -> None:
    if run.source == "filters":  # the filters' H frames have their own yaw: into the world's H_r
        p, q = align_to_world(ce, np.asarray(s.exact.q_h_n[ROOT]), np.asarray(s.est.q_h_n[ROOT]))
    else:
        p, q = ce.node_position[TOP], ce.node_orientation[TOP]
    run.sq[name][0].append(float(np.sum((p - s.p_true) ** 2)))
    run.sq[name][1].append(float(quat.geodesic_angle(q, s.q_true)) ** 2)
    run.poses.setdefault(name, []).append((np.asarray(p, dtype=float), np.asarray(q, dtype=float)))


def _run_seed(cfg: EvalConfig, scenario: Any, source: str) -> _Run:
    world = scenario.build_world(seed=cfg.seed)
    topo = world_topology(world)
    if set(topo.struts()) != {1, 2, 3} or ROOT not in topo.nodes() or TOP not in topo.nodes():
        raise ConfigError(
            f"scenario {scenario.name!r}: Table IV needs the triangle's nodes 1-3 and struts 1-3"
        )
    plans = {
        "left_path": build_plan(topo, roots=[ROOT], weights=LEFT_WEIGHTS),
        "right_path": build_plan(topo, roots=[ROOT], weights=RIGHT_WEIGHTS),
    }
    rng = np.random.default_rng(cfg.seed)
    settle_steps = round(cfg.settle_s / cfg.dt)
    bank = _filter_bank(world, topo, rng, settle_steps) if source in ("auto", "filters") else None
    if source == "filters" and bank is None:
        raise ConfigError("--source filters: freesn_agent.filters is not usable here")
    run = _Run("filters" if bank is not None else "truth+noise", topo)
    ends = {
        sid: (lo, up)
        for sid in topo.struts()
        if (lo := topo.attachment(sid, Side.LOWER)) is not None
        and (up := topo.attachment(sid, Side.UPPER)) is not None
    }
    opt = Optimiser(cfg.params)
    opt_uniform = Optimiser(cfg.params)
    every = max(1, round(cfg.sample_s / cfg.dt))
    settle = settle_steps if bank is not None else 0

    def on_step(w: Any, k: int) -> None:
        if bank is not None:
            bank.step(cfg.dt)
        if k % every or k <= settle:
            return
        exact = world_estimates(w, topo)
        if bank is None:
            est = noisy_estimates(exact, rng, cfg.noise, with_covariance=True)
            gauge = dict.fromkeys(topo.nodes(), 0.0)
        elif bank.ready():
            est = bank.estimates(cfg.accuracy)
            gauge = node_gauges(exact.q_h_n, est.q_h_n)
        else:
            return
        p_true, q_true = world_truth(w, ROOT, TOP)
        s = _Sample(est, exact, gauge, p_true, q_true, ends)
        run.samples.append(s)
        run.times.append(float(w.time))
        run.poses.setdefault("truth", []).append((np.asarray(p_true), np.asarray(q_true)))
        for name, plan in plans.items():
            _score(run, name, fuse(plan, est), s)
        res = opt.optimise(plans["left_path"], est)
        _score(run, "optimised", res.estimate, s)
        plain = with_covariances(est, {}, {})
        _score(
            run,
            "optimised_uniform_weights",
            opt_uniform.optimise(plans["left_path"], plain).estimate,
            s,
        )
        run.residual_max = max(run.residual_max, max(c.position_error_initial for c in res.cycles))
        b = fusion_bound(plans["left_path"], _in_world(s), cfg.params)[0]
        run.bound_sq.append(float(np.trace(b.position_cov[TOP])))
        run.bound_yaw.append(b.yaw_var[TOP])

    _drive(world, scenario, cfg, on_step, hold_steps=settle)
    return run


# ------------------------------------------------------------------ calibration
def _errors(s: _Sample) -> dict[int, tuple[F64, F64, float, float]]:
    """Per strut: axis error (2,) and its stated covariance (2, 2) in the tangent basis
    (horizontal, vertical) at the true axis, ψ error and its stated variance — all in the
    estimates' own frames (the truth turned into each filter's gauge)."""
    out = {}
    for sid, (ref, q) in s.est.q_h_s.items():
        z_est = quat.rotate(np.asarray(q), [0.0, 0.0, 1.0])
        z_true = quat.rotate(
            quat.yaw_quat(-s.gauge.get(ref, 0.0)),
            quat.rotate(np.asarray(s.exact.q_h_s[sid][1]), [0.0, 0.0, 1.0]),
        )
        e1 = np.cross([0.0, 0.0, 1.0], z_true)
        e1 /= np.linalg.norm(e1)
        basis = np.stack([e1, np.cross(z_true, e1)], axis=1)
        cov = s.est.q_h_s_cov.get(sid)
        if cov is None:
            continue
        zx = np.cross(np.eye(3), z_est)  # rows e_i × ẑ: ε × ẑ = −[ẑ]× ε
        sig = basis.T @ (zx @ np.asarray(cov) @ zx.T) @ basis
        psi_err, psi_var = math.nan, math.nan
        if sid in s.est.yaw_diff and sid in s.est.yaw_var:
            lo, up = s.ends[sid]
            true = s.exact.yaw_diff[sid] + s.gauge.get(up, 0.0) - s.gauge.get(lo, 0.0)
            psi_err = float(wrap_angle(s.est.yaw_diff[sid] - true))
            psi_var = float(s.est.yaw_var[sid])
        out[sid] = (basis.T @ (z_est - z_true), sig, psi_err, psi_var)
    return out


def _calibration(samples: list[_Sample]) -> dict[str, Any]:
    per: dict[int, dict[str, list[float]]] = {}
    for s in samples:
        for sid, (ez, sig, ep, vp) in _errors(s).items():
            d = per.setdefault(sid, {k: [] for k in ("h", "v", "sh", "sv", "nz", "p", "sp", "np")})
            d["h"].append(ez[0] ** 2)
            d["v"].append(ez[1] ** 2)
            d["sh"].append(sig[0, 0])
            d["sv"].append(sig[1, 1])
            d["nz"].append(float(ez @ np.linalg.solve(sig, ez)))
            if math.isfinite(ep):
                d["p"].append(ep**2)
                d["sp"].append(vp)
                d["np"].append(ep**2 / vp)
    out: dict[str, Any] = {}
    for sid, d in sorted(per.items()):
        row = {
            "axis_rms_deg": [
                round(math.degrees(_rms(d["h"])), 3),
                round(math.degrees(_rms(d["v"])), 3),
            ],
            "axis_stated_deg": [
                round(math.degrees(_rms(d["sh"])), 3),
                round(math.degrees(_rms(d["sv"])), 3),
            ],
            "axis_nees": round(float(np.mean(d["nz"])), 3),
        }
        if d["p"]:
            row |= {
                "yaw_diff_rms_deg": round(math.degrees(_rms(d["p"])), 3),
                "yaw_diff_stated_deg": round(math.degrees(_rms(d["sp"])), 3),
                "yaw_diff_nees": round(float(np.mean(d["np"])), 3),
            }
        out[str(sid)] = row
    nz = [x for d in per.values() for x in d["nz"]]
    npsi = [x for d in per.values() for x in d["np"]]
    out["pooled_axis_nees"] = round(float(np.mean(nz)), 3) if nz else None
    out["pooled_yaw_diff_nees"] = round(float(np.mean(npsi)), 3) if npsi else None
    return out


def _calibrated_bound(
    cfg: EvalConfig, runs: list[_Run], k_axis: float, k_yaw: float
) -> tuple[float, float]:
    """The bound with every stated axis covariance scaled by ``k_axis`` and ψ variance by
    ``k_yaw`` (the measured mean NEES over its expectation): sqrt(mean trace) m, yaw rad."""
    pos, yaw = [], []
    for r in runs:
        plan = build_plan(r.topology, roots=[ROOT], weights=LEFT_WEIGHTS)
        for s in r.samples:
            w = _in_world(s)
            scaled = with_covariances(
                w,
                {k: k_axis * np.asarray(v) for k, v in w.q_h_s_cov.items()},
                {k: k_yaw * v for k, v in w.yaw_var.items()},
            )
            b = fusion_bound(plan, scaled, cfg.params)[0]
            pos.append(float(np.trace(b.position_cov[TOP])))
            yaw.append(b.yaw_var[TOP])
    return _rms(pos), _rms(yaw)


def _oracle(cfg: EvalConfig, run: _Run) -> tuple[list[float], list[float]]:
    """Eq. 20 on the run's samples with per-strut variances from the run's own errors
    (truth-derived: optimistic).  Returns the squared position / orientation errors."""
    acc: dict[int, list[F64]] = {}
    accp: dict[int, list[float]] = {}
    for s in run.samples:
        for sid, (ez, _, ep, _) in _errors(s).items():
            acc.setdefault(sid, []).append(np.outer(ez, ez))
            if math.isfinite(ep):
                accp.setdefault(sid, []).append(ep**2)
    m2 = {sid: np.mean(v, axis=0) for sid, v in acc.items()}
    vp = {sid: float(np.mean(v)) for sid, v in accp.items()}
    plan = build_plan(run.topology, roots=[ROOT], weights=LEFT_WEIGHTS)
    opt = Optimiser(cfg.params)
    out = _Run(run.source, run.topology)
    for s in run.samples:
        cov = {}
        for sid, (_, q) in s.est.q_h_s.items():
            if sid not in m2:
                continue
            z = quat.rotate(np.asarray(q), [0.0, 0.0, 1.0])
            e1 = np.cross([0.0, 0.0, 1.0], z)
            e1 /= np.linalg.norm(e1)
            # axis covariance M across z  <->  attitude covariance about (z × e1, −e1)
            rot = np.stack([np.cross(z, e1), -e1], axis=1)
            cov[sid] = rot @ m2[sid] @ rot.T + 1e-12 * np.outer(z, z)
        est = with_covariances(s.est, cov, {k: v for k, v in vp.items() if k in s.est.yaw_diff})
        _score(out, "optimised", opt.optimise(plan, est).estimate, s)
    return out.sq["optimised"]


def _summary(runs: list[_Run], cfg: EvalConfig) -> dict[str, Any]:
    sq = {k: ([x for r in runs for x in r.sq[k][0]], [x for r in runs for x in r.sq[k][1]])
          for k in ROWS}  # fmt: skip
    rows = {k: _row(*v) for k, v in sq.items()}
    best = min(rows["left_path"]["position_rms_mm"], rows["right_path"]["position_rms_mm"])
    bound_mm = 1e3 * _rms([x for r in runs for x in r.bound_sq])
    out: dict[str, Any] = {
        **rows,
        "bound": {
            "position_rms_mm": round(bound_mm, 3),
            "yaw_rms_deg": round(math.degrees(_rms([x for r in runs for x in r.bound_yaw])), 3),
        },
        "optimised_over_bound": round(rows["optimised"]["position_rms_mm"] / bound_mm, 3),
        "bound_over_best_path": round(bound_mm / best, 3) if best > 0 else None,
        "optimised_over_best_path": (
            round(rows["optimised"]["position_rms_mm"] / best, 3) if best > 0 else None
        ),
        "uniform_over_best_path": (
            round(rows["optimised_uniform_weights"]["position_rms_mm"] / best, 3)
            if best > 0
            else None
        ),
        "samples": sum(len(r.samples) for r in runs),
        "max_cycle_position_disagreement_mm": round(1e3 * max(r.residual_max for r in runs), 3),
    }
    if runs[0].source == "filters":
        oracle = [_oracle(cfg, r) for r in runs]
        out["optimised_oracle_weights"] = _row(
            [x for o in oracle for x in o[0]], [x for o in oracle for x in o[1]]
        )
        cal = _calibration([s for r in runs for s in r.samples])
        out["calibration"] = cal
        if cal["pooled_axis_nees"] and cal["pooled_yaw_diff_nees"]:
            k_axis, k_yaw = cal["pooled_axis_nees"] / 2.0, cal["pooled_yaw_diff_nees"]
            b_pos, b_yaw = _calibrated_bound(cfg, runs, k_axis, k_yaw)
            out["bound_calibrated"] = {
                "position_rms_mm": round(1e3 * b_pos, 3),
                "yaw_rms_deg": round(math.degrees(b_yaw), 3),
                "axis_covariance_scale": round(k_axis, 3),
                "yaw_variance_scale": round(k_yaw, 3),
            }
            out["optimised_over_calibrated_bound"] = round(
                rows["optimised"]["position_rms_mm"] / (1e3 * b_pos), 3
            )
            out["calibrated_bound_over_best_path"] = (
                round(1e3 * b_pos / best, 3) if best > 0 else None
            )
    return out


def evaluate(
    cfg: EvalConfig | None = None,
    scenario_name: str = "triangle",
    source: str = "auto",
    seeds: int = 1,
    traces: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Table IV rows for the triangle; ``source`` is ``"auto"`` (filters when usable),
    ``"filters"`` or ``"truth+noise"``; ``seeds`` worlds from ``cfg.seed`` on, pooled.  See the
    module docstring.  ``traces`` (a dict, filled if given): the first world's scored instants,
    ``"t"`` (n,) s and per row and ``"truth"`` ``(positions (n, 3) m, q (n, 4))`` of the top
    node in H_r (``freesn_lab.plots.fusion``)."""
    if source not in ("auto", "filters", "truth+noise"):
        raise ConfigError(f"source must be auto, filters or truth+noise, got {source!r}")
    if seeds < 1:
        raise ConfigError(f"seeds must be >= 1, got {seeds}")
    from freesn_sim.scenario import load_scenario

    cfg = cfg or EvalConfig()
    scenario = load_scenario(scenario_name)
    runs: list[_Run] = []
    with Progress(seeds, "eval fusion", unit="worlds") as prog:
        for k in range(seeds):
            runs.append(_run_seed(replace(cfg, seed=cfg.seed + k), scenario, source))
            prog.advance()
    if any(not r.samples for r in runs):
        raise ConfigError("no samples: the run is shorter than the filters' settling time")
    out = _summary(runs, cfg)
    if traces is not None:
        traces["t"] = np.asarray(runs[0].times)
        traces["top_node"] = TOP
        for name, pq in runs[0].poses.items():
            traces[name] = (np.array([p for p, _ in pq]), np.array([q for _, q in pq]))
    if seeds > 1:
        out["per_seed"] = [
            {"seed": cfg.seed + k, **{key: v for key, v in _summary([r], cfg).items()
                                      if key not in ("calibration",)}}
            for k, r in enumerate(runs)
        ]  # fmt: skip
    return {
        **out,
        "estimates_source": runs[0].source,
        "seeds": [cfg.seed + k for k in range(seeds)],
        "covariances": (
            "filters: yaw filter variance + systematic input error (Eq. 18/19 geometry); strut "
            "filter fixed-point attitude covariance from its inputs' accuracy (not from truth)"
            if runs[0].source == "filters"
            else "the truth+noise model's own covariances"
        ),
        "noise_model_deg": None
        if runs[0].source == "filters"
        else {
            "node": cfg.noise.node_deg,
            "strut_z": cfg.noise.strut_z_deg,
            "strut": cfg.noise.strut_deg,
            "yaw_diff": cfg.noise.yaw_deg,
        },
        "paper": {
            "left_path": {"position_rms_mm": 13.3, "orientation_rms_deg": 6.0},
            "right_path": {"position_rms_mm": 11.0, "orientation_rms_deg": 4.2},
            "optimised": {"position_rms_mm": 6.0, "orientation_rms_deg": 4.0},
        },
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument("--plot", default=None, metavar="DIR", help="write a Fig. 16-like PNG into DIR")
    p.add_argument("--seed", type=int, default=0, help="world and noise seed (default 0)")
    p.add_argument(
        "--seeds", type=int, default=1, help="pool this many worlds from --seed on (default 1)"
    )
    p.add_argument("--scenario", default="triangle", help="scenario name or TOML path")
    p.add_argument(
        "--dwell", type=float, default=None, help="s per waypoint (default: the scenario's)"
    )
    p.add_argument(
        "--source",
        choices=("auto", "filters", "truth+noise"),
        default="auto",
        help="module estimates: the filters on simulated sensors, or truth plus noise "
        "(default auto: filters when usable)",
    )
    p.add_argument(
        "--max-time", type=float, default=120.0, help="simulated seconds at most (default 120)"
    )


def run(args: argparse.Namespace) -> int:
    if not args.max_time > 0:
        raise ConfigError(f"--max-time must be positive, got {args.max_time}")
    cfg = EvalConfig(seed=args.seed, dwell_s=args.dwell, max_time_s=args.max_time)
    traces: dict[str, Any] | None = {} if args.plot is not None else None
    if args.plot is not None:
        from freesn_lab.plots import out_dir

        out_dir(args.plot)  # a directory that cannot be made fails before the run
    res = evaluate(cfg, args.scenario, args.source, args.seeds, traces)
    if args.plot is not None and traces is not None:
        from freesn_lab.plots import out_dir
        from freesn_lab.plots.fusion import trajectories

        path = trajectories(traces, res, out_dir(args.plot) / "fig16.png")
        print(f"wrote {path}", file=sys.stderr)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(f"Table IV (simulated, estimates: {res['estimates_source']}, {res['samples']} samples)")
    print(f"{'':44s}{'left':>9s}{'right':>9s}{'optim.':>9s}{'uniform':>9s}{'bound':>9s}")
    for key, label in (
        ("position_rms_mm", "Node position Euclidean error (RMS, mm)"),
        ("orientation_rms_deg", "Node orientation geodesic error (RMS, °)"),
    ):
        vals = [res[r][key] for r in ROWS]
        bound = res["bound"]["position_rms_mm"] if key == "position_rms_mm" else math.nan
        print(f"{label:44s}" + "".join(f"{v:9.2f}" for v in [*vals, bound]))
    print(f"optimised / bound {res['optimised_over_bound']}, bound / better path "
          f"{res['bound_over_best_path']}, optimised / better path "
          f"{res['optimised_over_best_path']}")  # fmt: skip
    return 0
