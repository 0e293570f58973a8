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

from .plant import LocalizationNoise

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
    gains: ArcGains = field(default_factory=ArcGains)


def deg_stats(x: Sequence[float] | F64) -> dict[str, float]:
    """``{"mean", "rms"}`` of angles in rad, reported in degrees."""
    a = np.degrees(np.asarray(x, dtype=float))
    if a.size == 0:
        return {"mean": math.nan, "rms": math.nan}
    return {"mean": float(np.mean(a)), "rms": float(np.sqrt(np.mean(a * a)))}


@dataclass
class StrutRecord:
    """Per-strut error samples (rad) and the controller's per-waypoint errors (rad)."""

    z_meas: list[float] = field(default_factory=list)
    z_est: list[float] = field(default_factory=list)
    geodesic: list[float] = field(default_factory=list)
    euler: list[F64] = field(default_factory=list)
    reached: list[float] = field(default_factory=list)
    reached_est: list[float] = field(default_factory=list)
    timeouts: int = 0
    p_first: F64 | None = None
    variation: list[float] = field(default_factory=list)
    degraded_steps: int = 0
    gyro_steps: int = 0
    steps: int = 0

    def summary(self) -> dict[str, Any]:
        eu = np.abs(np.asarray(self.euler)) if self.euler else np.zeros((0, 3))
        return {
            "z_meas_central_deg": deg_stats(self.z_meas),
            "z_est_central_deg": deg_stats(self.z_est),
            "geodesic_deg": deg_stats(self.geodesic),
            "euler_alpha_deg": deg_stats(eu[:, 0]),
            "euler_beta_deg": deg_stats(eu[:, 1]),
            "euler_gamma_deg": deg_stats(eu[:, 2]),
            "controller": {
                "waypoints_reached": len(self.reached),
                "timeouts": self.timeouts,
                "true_error_at_reach_deg": deg_stats(self.reached),
                "max_true_error_at_reach_deg": (
                    float(np.degrees(max(self.reached))) if self.reached else math.nan
                ),
                "max_estimated_error_at_reach_deg": (
                    float(np.degrees(max(self.reached_est))) if self.reached_est else math.nan
                ),
            },
            "degraded_6axis_fraction": self.degraded_steps / max(self.steps, 1),
            "gyro_fraction": self.gyro_steps / max(self.steps, 1),
        }


#: a localisation source: (world, node_id, [(strut_id, side)]) -> p_n per connector (or None)
Measure = Callable[[Any, int, Sequence[tuple[int, Side]]], list[F64 | None]]


def truth_noise_measure(rng: np.random.Generator) -> Measure:
    """Localisation by ``truth+noise`` (:class:`LocalizationNoise`): one bias field per strut."""
    models: dict[int, LocalizationNoise] = {}

    def measure(world: Any, node_id: int, conns: Sequence[tuple[int, Side]]) -> list[F64 | None]:
        out: list[F64 | None] = []
        for sid, side in conns:
            if sid not in models:
                models[sid] = LocalizationNoise(rng)
            out.append(models[sid].measure(world.p_n(sid, side, node_id)))
        return out

    return measure


def localizer_measure(
    rng: np.random.Generator, localizer: Any, max_assoc_deg: float = 20.0
) -> Measure:
    """Localisation by the shipped model: the world's arrays on the node → ``PoseFieldModel``
    (the magpylib + saturating shell + earth field model, tabulated per strut connector and
    served at any pose; PHYSICS.md) → ``Mlx90393ArrayModel`` readings → ``Localizer``.

    Each connector takes the detection nearest to its true direction within ``max_assoc_deg``
    (the evaluation's data association; on the robot the tracker's identities do this), else
    ``None`` (a missed frame: the filter just predicts).
    """
    from freesn_sim.posefield import PoseFieldModel
    from freesn_sim.sensors import Mlx90393ArrayModel

    field_model = PoseFieldModel()  # one for every node: its tables are per strut connector
    mlx: dict[int, Any] = {}
    cos_max = math.cos(math.radians(max_assoc_deg))

    def measure(world: Any, node_id: int, conns: Sequence[tuple[int, Side]]) -> list[F64 | None]:
        if node_id not in mlx:
            mlx[node_id] = Mlx90393ArrayModel(rng)
        b = field_model.field_at_sensors(world.arrays(node_id), world.r_w_n(node_id))
        readings, dead = mlx[node_id].read(b)
        det = localizer.locate(readings, dead)
        out: list[F64 | None] = []
        for sid, side in conns:
            p_true = world.p_n(sid, side, node_id)
            if len(det) == 0:
                out.append(None)
                continue
            c = det.p_n @ p_true
            k = int(np.argmax(c))
            out.append(np.asarray(det.p_n[k], dtype=float) if c[k] >= cos_max else None)
        return out

    return measure


def _measurement_source(
    rng: np.random.Generator,
) -> tuple[Callable[[], Measure], str, dict[str, Any]]:
    """A factory of measurement callbacks (one per scenario): the shipped localizer when
    ``models/localizer.onnx`` exists, else ``truth+noise``; plus the source name and details."""
    from freesn_agent.localizer.model import Localizer, default_model_path

    path = default_model_path()
    if path.is_file():
        loc = Localizer.load(path)
        return (lambda: localizer_measure(rng, loc)), "localizer", {"model": str(path)}
    return (lambda: truth_noise_measure(rng)), "truth+noise", truth_noise_info()


def truth_noise_info() -> dict[str, Any]:
    return {
        "model": "smooth position-dependent bias field + white tangent noise "
        "(freesn_lab.filters.plant.LocalizationNoise)",
        "bias_rms_deg": math.degrees(LocalizationNoise.BIAS_RMS),
        "white_sigma_per_axis_deg": math.degrees(LocalizationNoise.WHITE_SIGMA),
    }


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
) -> dict[int, StrutRecord]:
    """Closed loop on ``world`` for the lower vehicles of ``struts`` on fixed node ``node_id``.

    ``waypoints[strut]``: ``(k, 3)`` targets in the node's H frame (struts without entry stay
    still); ``dwell[strut]``: seconds to pause at each reached waypoint.
    """
    from freesn_sim.sensors import DEFAULT_PARAMS, Mpu6050Model, WheelEncoder

    sp = DEFAULT_PARAMS if sensor_params is None else sensor_params
    cfg = cfg or LoopConfig()
    dt = cfg.dt
    side = Side.LOWER
    node_imu = Mpu6050Model(rng, sp)
    imu = {j: Mpu6050Model(rng, sp) for j in struts}
    enc = {j: (WheelEncoder(rng, sp), WheelEncoder(rng, sp)) for j in struts}
    cpr = float(enc[struts[0]][0].cpr)
    node_f = NodeFilter(gain=cfg.node_gain)
    sf = {j: StrutFilter(gain=cfg.strut_gain, omega_th=cfg.omega_th, spec=spec) for j in struts}
    ctrl = {j: ArcController(cfg.gains, spec) for j in struts}
    pids = {j: (WheelPid(cpr), WheelPid(cpr)) for j in struts}
    motors = {j: (_Motor(spec, cfg.motor_tau), _Motor(spec, cfg.motor_tau)) for j in struts}
    recs = {j: StrutRecord() for j in struts}
    last = dict.fromkeys(struts, (0, 0))
    wp_i = dict.fromkeys(struts, 0)
    wp_t = dict.fromkeys(struts, 0.0)
    hold = dict.fromkeys(struts, 0.0)
    moving = [j for j in struts if j in waypoints and len(waypoints[j]) > 0]
    bias_n = np.zeros(3)
    bias_s = {j: np.zeros(3) for j in struts}
    n_cal = 0
    t = 0.0
    step = 0
    for j in struts:  # encoder start counts
        a = world.wheel_angles(j, side)
        last[j] = (enc[j][0].update(a[0]), enc[j][1].update(a[1]))
    while t < max_time_s:
        done = all(wp_i[j] >= len(waypoints[j]) for j in moving)
        if done and t > cfg.settle_s + 1.0:
            break
        world.step(dt)
        t += dt
        step += 1
        calibrating = t <= cfg.settle_s
        g_n, a_n = node_imu.read(world.omega_n(node_id), world.specific_force_n(node_id), dt)
        if calibrating:
            n_cal += 1
            bias_n += (g_n - bias_n) / n_cal
        ne = node_f.update(g_n - bias_n, a_n, dt)
        q_h_n = ne.q_h_n
        loc = step % cfg.loc_every == 0
        meas = measure(world, node_id, [(j, side) for j in struts]) if loc else []
        for k, j in enumerate(struts):
            g_s, a_s = imu[j].read(world.omega_s(j), world.specific_force_s(j), dt)
            if calibrating:
                bias_s[j] += (g_s - bias_s[j]) / n_cal
            ang = world.wheel_angles(j, side)
            cl, cr = enc[j][0].update(ang[0]), enc[j][1].update(ang[1])
            k_rad = 2.0 * math.pi / cpr / dt
            wheels = ((cl - last[j][0]) * k_rad, (cr - last[j][1]) * k_rad)
            last[j] = (cl, cr)
            p = meas[k] if loc else None
            z_h = None if p is None else z_meas_h(p, side, q_h_n)
            est = sf[j].update(g_s - bias_s[j], a_s, wheels, q_h_n, g_n - bias_n, z_h, dt, side)
            q_true = world.q_h_s(j, node_id)
            z_true = quat.rotate(q_true, [0.0, 0.0, 1.0])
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
                    cmd = ctrl[j].command(est.q_h_s, target, side)
                    wp_t[j] += dt
                    if cmd.done:
                        r.reached.append(float(quat.central_angle(z_true, target)))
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
            world.set_wheel_speeds(j, side, wl, wr)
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
) -> dict[str, Any]:
    """Table II on the ``single-strut`` scenario (helix of Fig. 14)."""
    sc, world = _scenario("single-strut", seed)
    m = sc.motions[0]
    recs = run_world(
        world, m.node, [m.strut], {m.strut: m.waypoints}, {m.strut: m.dwell_s},
        measure or truth_noise_measure(rng), rng, cfg, max_time_s=max_time_s,
        sensor_params=sensor_params,
    )  # fmt: skip
    return recs[m.strut].summary()


def five_struts(
    rng: np.random.Generator,
    seed: int = 0,
    cfg: LoopConfig | None = None,
    sensor_params: Any = None,
    max_time_s: float = 1e9,
    measure: Measure | None = None,
) -> dict[str, Any]:
    """Table III on the ``five-struts`` scenario: centre strut still, four struts on loops."""
    sc, world = _scenario("five-struts", seed)
    node = sc.motions[0].node
    struts = sorted(s.id for s in sc.struts)
    wps = {m.strut: m.waypoints for m in sc.motions}
    dw = {m.strut: m.dwell_s for m in sc.motions}
    recs = run_world(
        world, node, struts, wps, dw, measure or truth_noise_measure(rng), rng, cfg,
        max_time_s=max_time_s, sensor_params=sensor_params,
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


def evaluate(
    seed: int = 0,
    cfg: LoopConfig | None = None,
    accel_bias_mg: float | None = None,
    max_time_s: float = 1e9,
) -> dict[str, Any]:
    """The whole evaluation as one JSON-able dict.

    ``accel_bias_mg``: 1σ accelerometer bias (mg) of every MPU6050, overriding the simulator's
    default (which models an *uncalibrated* part); e.g. 2 mg for factory-calibrated IMUs.
    """
    import dataclasses

    from freesn_sim.sensors import DEFAULT_PARAMS

    sp = DEFAULT_PARAMS
    if accel_bias_mg is not None:
        sp = dataclasses.replace(DEFAULT_PARAMS, accel_bias=accel_bias_mg * 1e-3 * 9.80665)
    rng = np.random.default_rng(seed)
    cfg = cfg or LoopConfig()
    make, source, info = _measurement_source(rng)
    return {
        "measurement_source": source,
        "measurement_model": info,
        "plant": "freesn_sim.world.World (scenarios single-strut, five-struts), "
        "freesn_sim.sensors Mpu6050Model/WheelEncoder",
        "imu": {
            "accel_bias_sigma_mg": sp.accel_bias / 9.80665 * 1e3,
            "gyro_bias_sigma_deg_s": math.degrees(sp.gyro_bias),
            "gyro_bias_calibrated_at_rest_s": cfg.settle_s,
            "encoder_cpr": sp.encoder_cpr,
        },
        "filter": {
            "strut_gain": cfg.strut_gain,
            "node_gain": cfg.node_gain,
            "omega_th": cfg.omega_th,
            "dt_s": cfg.dt,
            "localisation_hz": 1.0 / (cfg.dt * cfg.loc_every),
        },
        "seed": seed,
        "single_strut": single_strut(rng, seed, cfg, sp, max_time_s, make()),
        "five_struts": five_struts(rng, seed, cfg, sp, max_time_s, make()),
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--accel-bias-mg",
        type=float,
        default=None,
        help="1σ accelerometer bias in mg (default: the simulator's uncalibrated MPU6050)",
    )
    p.add_argument(
        "--max-time",
        type=float,
        default=1e9,
        help="stop each scenario after this many simulated seconds (default: run to the end)",
    )


def run(args: argparse.Namespace) -> int:
    if args.seed < 0:
        raise ConfigError("--seed must be >= 0")
    if args.accel_bias_mg is not None and not args.accel_bias_mg >= 0.0:
        raise ConfigError("--accel-bias-mg must be >= 0")
    if not args.max_time > 0.0:
        raise ConfigError("--max-time must be > 0")
    res = evaluate(args.seed, accel_bias_mg=args.accel_bias_mg, max_time_s=args.max_time)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        s = res["single_strut"]
        print(f"measurement source: {res['measurement_source']}")
        for k in ("z_meas_central_deg", "z_est_central_deg", "geodesic_deg", "euler_alpha_deg",
                  "euler_beta_deg", "euler_gamma_deg"):  # fmt: skip
            print(f"  {k:22s} mean {s[k]['mean']:6.2f}  rms {s[k]['rms']:6.2f}")
        for ps in res["five_struts"]["per_strut"]:
            print(
                f"  strut {ps['strut']}: z_meas rms {ps['z_meas_central_deg']['rms']:.2f}  "
                f"geodesic rms {ps['geodesic_deg']['rms']:.2f}"
            )
    return 0
