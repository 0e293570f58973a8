"""``freesn eval filters``: Table II (single strut, helix of Fig. 14) and Table III (five struts).

Runs on the simulated world (``freesn_sim``: the kinematic ``World``, scenarios, sensor models) a
closed loop per strut as on the robot (Fig. 8, Fig. 10): the node filter feeds ``q_h_n``; the
localisation result becomes ``z_meas_h`` (Sec. IV-A); the strut filter fuses it with the strut
IMU (``Mpu6050Model``) and the wheel odometry (``WheelEncoder`` counts); the shortest-arc controller
drives the vehicle through the scenario's waypoints on the *estimate*; a wheel PID per wheel
closes the speed loop on the encoder counts through a first-order N20 motor model (the world
takes wheel speeds).  Errors against the world's ground truth:

* ``z_meas_central_deg`` / ``z_est_central_deg``: central angle of ``H z̄_S`` / ``H ẑ_S`` to the
  true strut axis in the true H, at every localisation sample;
* ``geodesic_deg``: Huynh's geodesic between estimated and true ``q_h_s`` (ref. [60]);
* ``euler_*_deg``: absolute differences of the ZYX Euler angles (α yaw, β pitch, γ roll);
* ``controller``: true central angle between the strut and each waypoint when the controller
  declares it reached (and the same angle measured on the estimate).

The first ``settle_s`` seconds are not scored; the modules stand still during them and the
agents take the gyro bias as the mean gyro reading (the usual power-on calibration).

Measurement source: the shipped localizer (``models/localizer.onnx``) on the simulated field and
MLX90393 readings when the model exists, else ``truth+noise``
(:class:`~freesn_lab.filters.plant.LocalizationNoise`); the JSON says which.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent import quat
from freesn_agent.control.arc import ArcController, ArcGains
from freesn_agent.control.pid import WheelPid
from freesn_agent.errors import ConfigError
from freesn_agent.filters.node import NodeFilter
from freesn_agent.filters.strut import StrutFilter, z_meas_h
from freesn_agent.ids import Side
from freesn_agent.spec import SPEC, ModuleSpec

from .base import MovingRig, qconj, qmul, qrot
from .cases import CASES, DEFAULT_CASES, HARD, HARD_UNCALIBRATED, PAPER, Case, calibrate_imu_model
from .measure import (
    Measure,
    localizer_measure,
    truth_noise_info,
    truth_noise_measure,
)
from .plant import WheelPlant
from .records import StrutRecord, deg_stats

__all__ = [
    "CASES",
    "DEFAULT_CASES",
    "HARD",
    "HARD_UNCALIBRATED",
    "PAPER",
    "Case",
    "calibrate_imu_model",
    "deg_stats",
    "localizer_measure",
    "truth_noise_info",
    "truth_noise_measure",
]

F64 = NDArray[np.float64]


@dataclass
class LoopConfig:
    """Rates and gains of the closed loop."""

    dt: float = 0.01  # s, IMU / filter / control period (100 Hz)
    loc_every: int = 5  # localisation every 5th step (20 Hz)
    settle_s: float = 2.0  # s still at the start (gyro-bias calibration), not scored
    waypoint_timeout_s: float = 90.0
    motor_tau: float = 0.05  # s, first-order N20 motor model between PID duty and wheel speed
    strut_gain: float = 0.005
    node_gain: float = 0.02
    omega_th: float = 0.02
    odometry_memory: float = 60.0  # s, online odometry-parameter fit (0: nominal Eq. 7)
    correction: str = "heading"  # strut filter: "heading" (gravity owns tilt) or "paper" (Eq. 12)
    heading_gain: float = 0.5  # 1/s, k_ψ of the heading correction
    accel_bias_online: bool = True  # AccelNormBias on every IMU (gravity's norm)
    gains: ArcGains = field(default_factory=ArcGains)


class _Motor:
    """First-order motor: speed → duty·ω_max with time constant τ (N20 gear motor, assumed)."""

    def __init__(self, spec: ModuleSpec, tau: float) -> None:
        self.w = 0.0
        self.wmax = spec.wheel_speed_max
        self.tau = tau

    def step(self, duty: float, dt: float) -> float:
        self.w += (duty * self.wmax - self.w) * (1.0 - math.exp(-dt / self.tau))
        return self.w


def run_world(
    world: Any,
    node_id: int,
    struts: Sequence[int],
    waypoints: dict[int, F64],
    dwell: dict[int, float],
    measure: Measure,
    rng: np.random.Generator,
    cfg: LoopConfig | None = None,
    spec: ModuleSpec = SPEC,
    max_time_s: float = 1e9,
    sensor_params: Any = None,
    case: Case = PAPER,
    record: dict[int, list[tuple[Any, ...]]] | None = None,
) -> dict[int, StrutRecord]:
    """Closed loop on ``world`` for the lower vehicles of ``struts`` on node ``node_id``.

    ``waypoints[strut]``: ``(k, 3)`` targets in the node frame N (the scenario's H frame at
    the start: N = H on the paper's fixed level node; struts without entry stay still);
    ``dwell[strut]``: seconds to pause at each reached waypoint; ``case``: the base motion,
    the wheels' errors and the IMU calibration (:class:`Case`).  ``record`` (optional): per
    strut, every step's ``(gyro − bias, calibrated accel, estimated q_h_s, true q_h_s, z_meas_h or
    None, rate relative to H ω_S − R_s_h ω_H)`` — the filter's own input and output, for
    comparisons with other filters on the same data.
    """

    from freesn_agent.calibrate_imu import gyro_bias_at_rest
    from freesn_agent.filters.bias import AccelNormBias
    from freesn_sim.sensors import DEFAULT_PARAMS, Mpu6050Model, WheelEncoder

    sp = DEFAULT_PARAMS if sensor_params is None else sensor_params
    cfg = cfg or LoopConfig()
    dt = cfg.dt
    side = Side.LOWER
    rig = MovingRig(world, node_id, list(struts), dataclasses.replace(
        case.base, start_s=float(world.time) + cfg.settle_s))  # fmt: skip
    node_imu = Mpu6050Model(rng, sp)
    imu = {j: Mpu6050Model(rng, sp) for j in struts}
    acal: dict[int | None, Any] = {}
    if case.imu_calibrated:
        for key, model in [(None, node_imu), *imu.items()]:
            acal[key] = calibrate_imu_model(model, dt)
            drift = case.accel_drift_mg * 1e-3 * 9.80665
            model.accel_bias = model.accel_bias + rng.normal(0.0, drift, 3)

    online = {key: AccelNormBias() for key in [None, *struts]} if cfg.accel_bias_online else {}

    def accel(key: int | None, a: F64, g: F64) -> F64:
        c = acal.get(key)
        a = a if c is None else np.asarray(c.accel(a))
        est = online.get(key)
        return a if est is None else a - np.asarray(est.update(dt, g, a))

    enc = {j: (WheelEncoder(rng, sp), WheelEncoder(rng, sp)) for j in struts}
    wheels_true = {j: WheelPlant(case.odometry, rng, spec) for j in struts}
    cpr = float(enc[struts[0]][0].cpr)
    node_f = NodeFilter(gain=cfg.node_gain)
    sf = {
        j: StrutFilter(
            gain=cfg.strut_gain, omega_th=cfg.omega_th, spec=spec,
            odometry_memory=cfg.odometry_memory, correction=cfg.correction,
            heading_gain=cfg.heading_gain,
        )
        for j in struts
    }  # fmt: skip
    ctrl = {j: ArcController(cfg.gains, spec) for j in struts}
    pids = {j: (WheelPid(cpr), WheelPid(cpr)) for j in struts}
    motors = {j: (_Motor(spec, cfg.motor_tau), _Motor(spec, cfg.motor_tau)) for j in struts}
    recs = {j: StrutRecord() for j in struts}
    last = dict.fromkeys(struts, (0, 0))
    wp_i = dict.fromkeys(struts, 0)
    wp_t = dict.fromkeys(struts, 0.0)
    hold = dict.fromkeys(struts, 0.0)
    moving = [j for j in struts if j in waypoints and len(waypoints[j]) > 0]
    still_n: list[F64] = []
    still_s: dict[int, list[F64]] = {j: [] for j in struts}
    bias_n = np.zeros(3)
    bias_s = {j: np.zeros(3) for j in struts}
    t = 0.0
    step = 0
    for j in struts:  # encoder start counts
        a = wheels_true[j].angle
        last[j] = (enc[j][0].update(a[0]), enc[j][1].update(a[1]))
    while t < max_time_s:
        done = all(wp_i[j] >= len(waypoints[j]) for j in moving)
        if done and t > cfg.settle_s + 1.0:
            break
        rig.step(dt)
        t += dt
        step += 1
        calibrating = t <= cfg.settle_s
        g_n, a_n = node_imu.read(rig.omega_n(node_id), rig.specific_force_n(node_id), dt)
        a_n = accel(None, a_n, g_n - bias_n)
        if calibrating:  # gyro bias at rest (the agents' power-on calibration)
            still_n.append(g_n)
            bias_n = gyro_bias_at_rest(still_n, math.inf)[0] if len(still_n) >= 10 else g_n
        ne = node_f.update(g_n - bias_n, a_n, dt)
        q_h_n = ne.q_h_n
        loc = step % cfg.loc_every == 0
        meas: list[F64 | None] = []
        if loc:
            pred: list[F64 | None] = []
            for j in struts:  # where the filters believe each connector is (pose search)
                q = sf[j].q
                pred.append(None if q is None else qrot(qconj(np.asarray(q_h_n)),
                            qrot(np.asarray(q), np.array([0.0, 0.0, 1.0]))))  # fmt: skip
            meas = measure(rig, node_id, [(j, side) for j in struts], predicted=pred)
        for k, j in enumerate(struts):
            g_s, a_s = imu[j].read(rig.omega_s(j), rig.specific_force_s(j), dt)
            a_s = accel(j, a_s, g_s - bias_s[j])
            if calibrating:
                still_s[j].append(g_s)
                bias_s[j] = (
                    gyro_bias_at_rest(still_s[j], math.inf)[0] if len(still_s[j]) >= 10 else g_s
                )
            ang = wheels_true[j].angle
            cl, cr = enc[j][0].update(ang[0]), enc[j][1].update(ang[1])
            k_rad = 2.0 * math.pi / cpr / dt
            wheels = ((cl - last[j][0]) * k_rad, (cr - last[j][1]) * k_rad)
            last[j] = (cl, cr)
            p = meas[k] if loc else None
            z_h = None if p is None else z_meas_h(p, side, q_h_n)
            est = sf[j].update(g_s - bias_s[j], a_s, wheels, q_h_n, g_n - bias_n, z_h, dt, side)
            q_true = rig.q_h_s(j, node_id)
            if record is not None:  # the rate relative to H: ω_S − R_s_h ω_H, H turning with
                # the vertical part of the node's rate (on the estimates)
                w_h = np.array([0.0, 0.0, qrot(np.asarray(q_h_n), g_n - bias_n)[2]])
                g_rel = g_s - bias_s[j] - qrot(qconj(np.asarray(est.q_h_s)), w_h)
                record.setdefault(j, []).append(
                    (g_s - bias_s[j], a_s, est.q_h_s, q_true, z_h, g_rel)
                )
            z_true = qrot(q_true, np.array([0.0, 0.0, 1.0]))
            r = recs[j]
            if not calibrating:
                r.steps += 1
                r.degraded_steps += int(est.degraded)
                r.gyro_steps += int(est.omega_source == 1)
                r.geodesic.append(float(quat.geodesic_angle(est.q_h_s, q_true)))
                de = quat.euler_zyx(est.q_h_s) - quat.euler_zyx(q_true)
                r.euler.append((de + math.pi) % (2.0 * math.pi) - math.pi)
                if z_h is not None:
                    r.z_meas.append(float(quat.central_angle(z_h, z_true)))
                    r.z_est.append(float(quat.central_angle(est.z_est_h, z_true)))
            if p is not None:
                if r.p_first is None:
                    r.p_first = p
                elif j not in moving:
                    r.variation.append(float(quat.central_angle(p, r.p_first)))
            # controller on the estimate (Fig. 10), wheel PIDs on the encoder counts
            wl_t = wr_t = 0.0
            if j in moving and not calibrating and wp_i[j] < len(waypoints[j]):
                target = waypoints[j][wp_i[j]]
                if hold[j] > 0.0:
                    hold[j] -= dt
                else:
                    # targets in N (Sec. V-A allows N in place of H; N = H on the paper's
                    # level node): the strut in N from the two filters' estimates
                    q_n_s = qmul(qconj(np.asarray(q_h_n)), np.asarray(est.q_h_s))
                    cmd = ctrl[j].command(q_n_s, target, side)
                    wp_t[j] += dt
                    if cmd.done:
                        z_true_n = rig.p_n(j, side, node_id)
                        r.reached.append(float(quat.central_angle(z_true_n, target)))
                        r.reached_est.append(cmd.theta)
                        wp_i[j] += 1
                        wp_t[j] = 0.0
                        hold[j] = dwell.get(j, 0.0)
                        ctrl[j].reset()
                    elif wp_t[j] > cfg.waypoint_timeout_s:
                        r.timeouts += 1
                        wp_i[j] += 1
                        wp_t[j] = 0.0
                        ctrl[j].reset()
                    else:
                        wl_t, wr_t = cmd.wheel_left, cmd.wheel_right
            ol = pids[j][0].update(wl_t, cl, dt)
            orr = pids[j][1].update(wr_t, cr, dt)
            wl = motors[j][0].step(ol.command, dt)
            wr = motors[j][1].step(orr.command, dt)
            rig.set_wheel_speeds(j, side, *wheels_true[j].step(wl, wr, dt))
    for j in struts:
        recs[j].odometry_scale = sf[j].odometry_scale
        recs[j].slip_s = wheels_true[j].slip_time
    return recs


def _scenario(name: str, seed: int) -> tuple[Any, Any]:
    from freesn_sim.scenario import load_scenario

    sc = load_scenario(name)
    return sc, sc.build_world(seed=seed)


def single_strut(
    rng: np.random.Generator,
    seed: int = 0,
    cfg: LoopConfig | None = None,
    sensor_params: Any = None,
    max_time_s: float = 1e9,
    measure: Measure | None = None,
    case: Case = PAPER,
) -> dict[str, Any]:
    """Table II on the ``single-strut`` scenario (helix of Fig. 14)."""
    sc, world = _scenario("single-strut", seed)
    m = sc.motions[0]
    recs = run_world(
        world, m.node, [m.strut], {m.strut: m.waypoints}, {m.strut: m.dwell_s},
        measure or truth_noise_measure(rng), rng, cfg, max_time_s=max_time_s,
        sensor_params=sensor_params, case=case,
    )  # fmt: skip
    return recs[m.strut].summary()


def five_struts(
    rng: np.random.Generator,
    seed: int = 0,
    cfg: LoopConfig | None = None,
    sensor_params: Any = None,
    max_time_s: float = 1e9,
    measure: Measure | None = None,
    case: Case = PAPER,
) -> dict[str, Any]:
    """Table III on the ``five-struts`` scenario: centre strut still, four struts on loops."""
    sc, world = _scenario("five-struts", seed)
    node = sc.motions[0].node
    struts = sorted(s.id for s in sc.struts)
    wps = {m.strut: m.waypoints for m in sc.motions}
    dw = {m.strut: m.dwell_s for m in sc.motions}
    recs = run_world(
        world, node, struts, wps, dw, measure or truth_noise_measure(rng), rng, cfg,
        max_time_s=max_time_s, sensor_params=sensor_params, case=case,
    )  # fmt: skip
    movers = [j for j in struts if j in wps]
    still = [j for j in struts if j not in wps]
    per = []
    for j in movers:
        s = recs[j].summary()
        per.append(
            {
                "strut": j,
                "z_meas_central_deg": s["z_meas_central_deg"],
                "z_est_central_deg": s["z_est_central_deg"],
                "geodesic_deg": s["geodesic_deg"],
                "controller": s["controller"],
            }
        )

    def cat(key: str) -> list[float]:
        return [x for j in movers for x in getattr(recs[j], key)]

    out: dict[str, Any] = {
        "per_strut": per,
        "overall": {
            "z_meas_central_deg": deg_stats(cat("z_meas")),
            "z_est_central_deg": deg_stats(cat("z_est")),
            "geodesic_deg": deg_stats(cat("geodesic")),
        },
    }
    for j in still:
        c = recs[j].summary()
        out.setdefault("still_struts", []).append(
            {
                "strut": j,
                "measurement_variation_deg": deg_stats(recs[j].variation),
                "geodesic_deg": c["geodesic_deg"],
                "degraded_6axis_fraction": c["degraded_6axis_fraction"],
            }
        )
    return out


def _measurement_source(
    rng: np.random.Generator, source: str
) -> tuple[Callable[[], Measure], dict[str, Any]]:
    """A factory of measurement callbacks (one per scenario) for ``source`` (``"localizer"``:
    the node path of :class:`~.measure.TrackedLocalizer` around ``models/localizer.onnx``;
    ``"truth+noise"``) and its details."""
    if source == "truth+noise":
        return (lambda: truth_noise_measure(rng)), truth_noise_info()
    from freesn_agent.localizer.model import Localizer, default_model_path

    path = default_model_path()
    if not path.is_file():
        raise ConfigError(f"{path}: no shipped localizer model (use --source truth+noise)")
    loc = Localizer.load(path)
    made: list[Any] = []

    def make() -> Measure:
        m = localizer_measure(rng, loc)
        made.append(m)
        return m

    info = {
        "model": str(path),
        "path": "PoseFieldModel -> Mlx90393ArrayModel -> NodeCore (localizer, tracker); "
        "identities by pose search, bit decoding before the first estimate",
        "stats": made,  # replaced by the counts after the run
    }
    return make, info


def _one_case(
    case: Case,
    seed: int,
    cfg: LoopConfig,
    sp: Any,
    max_time_s: float,
    source: str,
    observe: Callable[[str, str, Measure], Measure] | None = None,
) -> dict[str, Any]:
    rng = np.random.default_rng(seed)  # every case: the same sensor draws
    make, info = _measurement_source(rng, source)

    def measure(scenario: str) -> Measure:  # --plot: freesn_lab.plots.filters records it
        m = make()
        return m if observe is None else observe(case.name, scenario, m)

    out: dict[str, Any] = {
        "case": case.describe(),
        "single_strut": single_strut(rng, seed, cfg, sp, max_time_s, measure("single"), case),
        "five_struts": five_struts(rng, seed, cfg, sp, max_time_s, measure("five"), case),
    }
    if "stats" in info:
        out["localizer_stats"] = [m.stats for m in info["stats"]]
    return out


def evaluate(
    seed: int = 0,
    cfg: LoopConfig | None = None,
    accel_bias_mg: float | None = None,
    max_time_s: float = 1e9,
    source: str = "localizer",
    cases: Sequence[str] = DEFAULT_CASES,
    observe: Callable[[str, str, Measure], Measure] | None = None,
) -> dict[str, Any]:
    """The whole evaluation as one JSON-able dict.

    Keys (stable): ``measurement_source``, ``measurement_model``, ``plant``, ``imu``,
    ``filter``, ``seed``, ``single_strut`` / ``five_struts`` (the first case of ``cases``, by
    default the harder one).  Added: ``case`` (that case's set-up), ``cases`` (every case run:
    ``{name: {"case", "single_strut", "five_struts", "localizer_stats"}}``, ``"paper"`` being the
    paper's set-up), ``localizer_stats`` (per scenario: frames, fixes, misses, identities given by
    ``decoded`` / ``pose_search``, ``far_fixes``), ``cpu_s`` (process CPU time).
    ``accel_bias_mg``: 1σ accelerometer bias (mg) of every MPU6050 before calibration,
    overriding the simulator's default (an *uncalibrated* part).
    """
    import time

    from freesn_sim.sensors import DEFAULT_PARAMS

    t0 = time.process_time()
    sp = DEFAULT_PARAMS
    if accel_bias_mg is not None:
        sp = dataclasses.replace(DEFAULT_PARAMS, accel_bias=accel_bias_mg * 1e-3 * 9.80665)
    cfg = cfg or LoopConfig()
    if not cases or any(c not in CASES for c in cases):
        raise ConfigError(f"cases must be among {sorted(CASES)}, got {list(cases)}")
    if source not in ("localizer", "truth+noise"):
        raise ConfigError(f"source must be 'localizer' or 'truth+noise', got {source!r}")
    _, info = _measurement_source(np.random.default_rng(0), source)
    info.pop("stats", None)
    from freesn_sim.progress import Progress

    runs = {}
    with Progress(len(cases), "eval filters", unit="cases") as prog:
        for c in cases:
            runs[c] = _one_case(CASES[c], seed, cfg, sp, max_time_s, source, observe)
            prog.advance()
    first = runs[cases[0]]
    return {
        "measurement_source": source,
        "measurement_model": info,
        "plant": "freesn_sim.world.World (scenarios single-strut, five-struts) on "
        "freesn_lab.filters.base.MovingRig, wheels through freesn_lab.filters.plant.WheelPlant, "
        "freesn_sim.sensors Mpu6050Model/WheelEncoder",
        "imu": {
            "accel_bias_sigma_mg": sp.accel_bias / 9.80665 * 1e3,
            "gyro_bias_sigma_deg_s": math.degrees(sp.gyro_bias),
            "gyro_bias_calibrated_at_rest_s": cfg.settle_s,
            "accel_six_position_calibrated": CASES[cases[0]].imu_calibrated,
            "encoder_cpr": sp.encoder_cpr,
        },
        "filter": {
            "strut_gain": cfg.strut_gain,
            "node_gain": cfg.node_gain,
            "omega_th": cfg.omega_th,
            "odometry_memory_s": cfg.odometry_memory,
            "strut_correction": cfg.correction,
            "heading_gain": cfg.heading_gain,
            "accel_bias_online": cfg.accel_bias_online,
            "dt_s": cfg.dt,
            "localisation_hz": 1.0 / (cfg.dt * cfg.loc_every),
        },
        "seed": seed,
        "case": first["case"],
        "single_strut": first["single_strut"],
        "five_struts": first["five_struts"],
        "localizer_stats": first.get("localizer_stats"),
        "cases": runs,
        "cpu_s": time.process_time() - t0,
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--plot", default=None, metavar="DIR", help="write Figs. 14/15-like PNGs into DIR"
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--accel-bias-mg",
        type=float,
        default=None,
        help="1σ accelerometer bias in mg before calibration (default: the simulator's "
        "uncalibrated MPU6050)",
    )
    p.add_argument(
        "--max-time",
        type=float,
        default=1e9,
        help="stop each scenario after this many simulated seconds (default: run to the end)",
    )
    p.add_argument(
        "--source",
        choices=["localizer", "truth+noise"],
        default="localizer",
        help="localisation: the node path with the shipped model (default) or truth+noise",
    )
    p.add_argument(
        "--correction",
        choices=["heading", "paper"],
        default="heading",
        help="strut filter: heading (gravity owns the tilt, default) or paper (Eq. 12)",
    )
    p.add_argument(
        "--case",
        choices=["all", *CASES],
        default="all",
        help="hard (tilting moving node, slip, odometry errors), paper (fixed level node), "
        "hard-uncalibrated (ablation: raw accelerometers) or all = hard and paper (default)",
    )


def run(args: argparse.Namespace) -> int:
    if args.seed < 0:
        raise ConfigError("--seed must be >= 0")
    if args.accel_bias_mg is not None and not args.accel_bias_mg >= 0.0:
        raise ConfigError("--accel-bias-mg must be >= 0")
    if not args.max_time > 0.0:
        raise ConfigError("--max-time must be > 0")
    cases = DEFAULT_CASES if args.case == "all" else (args.case,)
    plots = None
    if args.plot is not None:  # the figures (freesn_lab.plots.filters) record the run
        from freesn_lab.plots.filters import FilterFigures

        plots = FilterFigures(args.plot)
    cfg = LoopConfig(correction=getattr(args, "correction", "heading"))
    res = evaluate(
        args.seed, cfg, accel_bias_mg=args.accel_bias_mg, max_time_s=args.max_time,
        source=args.source, cases=cases, observe=plots,
    )  # fmt: skip
    if plots is not None:
        plots.write(res)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(f"measurement source: {res['measurement_source']}  (cpu {res['cpu_s']:.0f} s)")
    for name, c in res["cases"].items():
        s = c["single_strut"]
        print(f"case {name}: single strut")
        for k in ("z_meas_central_deg", "z_est_central_deg", "geodesic_deg", "euler_alpha_deg",
                  "euler_beta_deg", "euler_gamma_deg"):  # fmt: skip
            print(f"  {k:22s} mean {s[k]['mean']:6.2f}  rms {s[k]['rms']:6.2f}")
        for ps in c["five_struts"]["per_strut"]:
            print(
                f"  strut {ps['strut']}: z_meas rms {ps['z_meas_central_deg']['rms']:.2f}  "
                f"geodesic rms {ps['geodesic_deg']['rms']:.2f}"
            )
    return 0
