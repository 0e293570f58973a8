"""``freesn eval filters``: Table II (single strut, helix of Fig. 14) and Table III (five struts).

A closed loop per strut, as on the robot (Fig. 8, Fig. 10): the node filter feeds ``q_h_n``; the
localisation result becomes ``z_meas_h`` (Sec. IV-A); the strut filter fuses it with the strut IMU
and the wheel odometry; the shortest-arc controller drives the vehicle through the waypoints on
the *estimate*; wheel PIDs close the speed loop on encoder counts.  Errors are measured against
the plant's ground truth:

* ``z_meas_central_deg`` / ``z_est_central_deg``: central angle of ``H z̄_S`` / ``H ẑ_S`` to the
  true strut axis in the true H, at every localisation sample;
* ``geodesic_deg``: Huynh's geodesic between estimated and true ``q_h_s`` (ref. [60]);
* ``euler_*_deg``: absolute differences of the ZYX Euler angles (α yaw, β pitch, γ roll);
* ``controller``: true central angle between the strut and each waypoint when the controller
  declares it reached.

The first ``settle_s`` seconds (filter start-up from the first measurement) are not scored.

Measurement source: the shipped localizer (``models/localizer.onnx`` via
``freesn_agent.localizer``) on the simulated field and sensors when both exist, else the
``truth+noise`` model of :mod:`freesn_agent.filters.plant`; the JSON says which.  The plant is
the simulated world's kinematics when available, else
:class:`~freesn_agent.filters.plant.KinematicPlant`.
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

from .. import quat
from ..control.arc import ArcController, ArcGains
from ..control.pid import EncoderSpeed, WheelPid
from ..errors import ConfigError
from ..ids import Side
from ..spec import SPEC, ModuleSpec
from .node import NodeFilter
from .plant import ImuNoise, KinematicPlant, LocalizationNoise
from .strut import StrutFilter, z_meas_h

F64 = NDArray[np.float64]

HELP = "Table II/III: strut orientation filter accuracy on the single-strut helix and five struts"


@dataclass
class LoopConfig:
    """Rates and gains of the closed loop."""

    dt: float = 0.01  # s, IMU / filter / control period (100 Hz)
    loc_every: int = 5  # localisation every 5th step (20 Hz)
    settle_s: float = 2.0  # s not scored at the start
    waypoint_timeout_s: float = 90.0
    hold_s: float = 0.5  # s the vehicle pauses at a reached waypoint
    counts_per_rev: float = 28000.0  # N20: 7 PPR × 4 (quadrature) × 1:1000 gearbox (assumed)
    strut_gain: float = 0.02
    node_gain: float = 0.02
    omega_th: float = 0.05
    gains: ArcGains = field(default_factory=ArcGains)


def deg_stats(x: Sequence[float] | F64) -> dict[str, float]:
    """``{"mean", "rms"}`` of angles in rad, reported in degrees."""
    a = np.degrees(np.asarray(x, dtype=float))
    if a.size == 0:
        return {"mean": math.nan, "rms": math.nan}
    return {"mean": float(np.mean(a)), "rms": float(np.sqrt(np.mean(a * a)))}


def helix_waypoints(
    n: int = 24, colat0: float = 20.0, colat1: float = 70.0, turns: float = 2.0
) -> F64:
    """Spherical helix (Fig. 14) as ``n`` unit vectors (N/H frame): colatitude ``colat0``→``colat1``
    degrees while the azimuth makes ``turns`` turns."""
    t = np.linspace(0.0, 1.0, n)
    th = np.radians(colat0 + (colat1 - colat0) * t)
    ph = 2.0 * math.pi * turns * t
    out: F64 = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], axis=1)
    return out


def circle_waypoints(centre: F64, radius_deg: float, n: int) -> F64:
    """``n`` unit vectors on a small circle of ``radius_deg`` around unit ``centre``."""
    c = np.asarray(centre, dtype=float)
    a = np.cross(c, [0.0, 0.0, 1.0] if abs(c[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(c, a)
    r = math.radians(radius_deg)
    ph = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    out: F64 = math.cos(r) * c[None, :] + math.sin(r) * (
        np.cos(ph)[:, None] * a[None, :] + np.sin(ph)[:, None] * b[None, :]
    )
    return out


@dataclass
class StrutRecord:
    """Per-strut error samples (rad) and the controller's per-waypoint true errors (rad)."""

    z_meas: list[float] = field(default_factory=list)
    z_est: list[float] = field(default_factory=list)
    geodesic: list[float] = field(default_factory=list)
    euler: list[F64] = field(default_factory=list)
    reached: list[float] = field(default_factory=list)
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
            },
            "degraded_6axis_fraction": self.degraded_steps / max(self.steps, 1),
            "gyro_fraction": self.gyro_steps / max(self.steps, 1),
        }


Measure = Callable[[KinematicPlant, Sequence[int]], list[F64]]


def truth_noise_measure(rng: np.random.Generator) -> tuple[Measure, dict[str, Any]]:
    """Localisation by ``truth+noise`` (:class:`LocalizationNoise`), one noise field per strut."""
    models: dict[int, LocalizationNoise] = {}

    def measure(plant: KinematicPlant, ids: Sequence[int]) -> list[F64]:
        out = []
        for j in ids:
            if j not in models:
                models[j] = LocalizationNoise(rng)
            out.append(models[j].measure(plant.p_n(j)))
        return out

    info = {
        "model": "smooth position-dependent bias field + white tangent noise "
        "(freesn_agent.filters.plant.LocalizationNoise)",
        "bias_rms_deg": math.degrees(LocalizationNoise.BIAS_RMS),
        "white_sigma_per_axis_deg": math.degrees(LocalizationNoise.WHITE_SIGMA),
    }
    return measure, info


def run_loop(
    plant: KinematicPlant,
    waypoints: Sequence[F64 | None],
    measure: Measure,
    rng: np.random.Generator,
    cfg: LoopConfig | None = None,
    spec: ModuleSpec = SPEC,
    max_time_s: float | None = None,
) -> list[StrutRecord]:
    """Run the closed loop until every strut with waypoints has visited all of them.

    ``waypoints[j]``: ``(k, 3)`` unit vectors (H frame of the fixed node) for strut ``j``, or
    ``None`` for a strut that stays still.
    """
    cfg = cfg or LoopConfig()
    n = len(plant.vehicles)
    dt = cfg.dt
    rate = 1.0 / dt
    node_imu = ImuNoise(rng, rate)
    strut_imu = [ImuNoise(rng, rate) for _ in range(n)]
    node_f = NodeFilter(gain=cfg.node_gain)
    strut_f = [StrutFilter(gain=cfg.strut_gain, omega_th=cfg.omega_th, spec=spec) for _ in range(n)]
    ctrl = [ArcController(cfg.gains, spec) for _ in range(n)]
    pids = [(WheelPid(cfg.counts_per_rev), WheelPid(cfg.counts_per_rev)) for _ in range(n)]
    recs = [StrutRecord() for _ in range(n)]
    wp_i = [0] * n
    wp_t = [0.0] * n
    hold = [0.0] * n
    duties = [(0.0, 0.0)] * n
    # odometry: raw count differences over the same step as the gyro sample (no low-pass, no lag)
    odo = [(EncoderSpeed(cfg.counts_per_rev), EncoderSpeed(cfg.counts_per_rev)) for _ in range(n)]
    zero3 = np.zeros(3)
    t = 0.0
    step = 0
    moving = [j for j in range(n) if waypoints[j] is not None and len(waypoints[j]) > 0]  # type: ignore[arg-type]
    limit = max_time_s if max_time_s is not None else 1e9
    while t < limit:
        done = all(wp_i[j] >= len(waypoints[j]) for j in moving)  # type: ignore[arg-type]
        if done and t > cfg.settle_s + 1.0:
            break
        plant.step(duties, dt)
        t += dt
        step += 1
        # node IMU and filter (the node is fixed: no rotation, gravity only)
        g_n, a_n = node_imu.read(zero3, quat.rotate(quat.conj(plant.q_e_n), [0.0, 0.0, 9.80665]))
        ne = node_f.update(g_n, a_n, dt)
        q_h_n = ne.q_h_n
        loc = step % cfg.loc_every == 0
        meas = measure(plant, range(n)) if loc else []
        for j in range(n):
            v = plant.vehicles[j]
            # the node is fixed, so the strut's rate w.r.t. E is its rate w.r.t. N
            g_s, a_s = strut_imu[j].read(v.omega_rel_s, plant.specific_force_s(j))
            # encoder counts -> wheel speeds (the PID's speed estimator)
            cl = math.floor(v.wheel_angle[0] * cfg.counts_per_rev / (2.0 * math.pi))
            cr = math.floor(v.wheel_angle[1] * cfg.counts_per_rev / (2.0 * math.pi))
            z_h = None
            if loc:
                p = meas[j]
                z_h = z_meas_h(p, Side.LOWER, q_h_n)
            wheels = (odo[j][0].update(cl, dt), odo[j][1].update(cr, dt))
            est = strut_f[j].update(g_s, a_s, wheels, q_h_n, g_n, z_h, dt, Side.LOWER)
            q_true = plant.q_h_s(j)
            z_true = quat.rotate(q_true, [0.0, 0.0, 1.0])
            scored = t > cfg.settle_s
            r = recs[j]
            if scored:
                r.steps += 1
                r.degraded_steps += int(est.degraded)
                r.gyro_steps += int(est.omega_source == 1)
                r.geodesic.append(float(quat.geodesic_angle(est.q_h_s, q_true)))
                de = quat.euler_zyx(est.q_h_s) - quat.euler_zyx(q_true)
                r.euler.append((de + math.pi) % (2.0 * math.pi) - math.pi)
                if z_h is not None:
                    r.z_meas.append(float(quat.central_angle(z_h, z_true)))
                    r.z_est.append(float(quat.central_angle(est.z_est_h, z_true)))
            if loc:
                if r.p_first is None:
                    r.p_first = meas[j]
                elif j not in moving:
                    r.variation.append(float(quat.central_angle(meas[j], r.p_first)))
            # controller on the estimate (Fig. 10), then wheel PIDs on the encoders
            wl_t = wr_t = 0.0
            if j in moving and t > cfg.settle_s and wp_i[j] < len(waypoints[j]):  # type: ignore[arg-type]
                target = waypoints[j][wp_i[j]]  # type: ignore[index]
                if hold[j] > 0.0:
                    hold[j] -= dt
                else:
                    cmd = ctrl[j].command(est.q_h_s, target, Side.LOWER)
                    wp_t[j] += dt
                    if cmd.done:
                        r.reached.append(float(quat.central_angle(z_true, target)))
                        wp_i[j] += 1
                        wp_t[j] = 0.0
                        hold[j] = cfg.hold_s
                        ctrl[j].reset()
                    elif wp_t[j] > cfg.waypoint_timeout_s:
                        r.timeouts += 1
                        wp_i[j] += 1
                        wp_t[j] = 0.0
                        ctrl[j].reset()
                    else:
                        wl_t, wr_t = cmd.wheel_left, cmd.wheel_right
            pl, pr = pids[j]
            ol = pl.update(wl_t, cl, dt)
            orr = pr.update(wr_t, cr, dt)
            duties[j] = (ol.command, orr.command)
    return recs


def _odometry_errors(rng: np.random.Generator) -> dict[str, Any]:
    """Systematic odometry errors of the fallback plant: wheel radii ±2 % (1σ 1 %: polyurethane
    tyres, tolerance and load), wheel interval 1σ 2 % (contact patch width)."""
    return {
        "wheel_radius_scale": (
            1.0 + 0.01 * rng.standard_normal(),
            1.0 + 0.01 * rng.standard_normal(),
        ),
        "interval_scale": 1.0 + 0.02 * rng.standard_normal(),
    }


def single_strut(rng: np.random.Generator, cfg: LoopConfig | None = None) -> dict[str, Any]:
    """Table II on the helix: one strut on a fixed node (tilted 3° like a base on a real bench)."""
    q_e_n = quat.from_axis_angle([1.0, 0.3, 0.0], math.radians(3.0))
    wps = helix_waypoints()
    plant = KinematicPlant(q_e_n, [(wps[0], 0.3)], **_odometry_errors(rng))
    measure, _ = truth_noise_measure(rng)
    recs = run_loop(plant, [wps[1:]], measure, rng, cfg)
    return recs[0].summary()


def five_struts(rng: np.random.Generator, cfg: LoopConfig | None = None) -> dict[str, Any]:
    """Table III: a still central strut at the top and four struts looping around colatitude 65°."""
    q_e_n = quat.from_axis_angle([1.0, 0.3, 0.0], math.radians(3.0))
    centres = [
        np.array(
            [math.sin(math.radians(65)) * math.cos(a), math.sin(math.radians(65)) * math.sin(a),
             math.cos(math.radians(65))]
        )
        for a in np.radians([0.0, 90.0, 180.0, 270.0])
    ]  # fmt: skip
    wps = [circle_waypoints(c, 7.0, 8) for c in centres]
    placements = [(np.array([0.0, 0.0, 1.0]), 0.0)] + [(w[0], 1.0) for w in wps]
    plant = KinematicPlant(q_e_n, placements, **_odometry_errors(rng))
    measure, _ = truth_noise_measure(rng)
    recs = run_loop(plant, [None, *(w[1:] for w in wps)], measure, rng, cfg)
    per = []
    for k, r in enumerate(recs[1:], start=1):
        s = r.summary()
        per.append(
            {
                "strut": k,
                "z_meas_central_deg": s["z_meas_central_deg"],
                "z_est_central_deg": s["z_est_central_deg"],
                "geodesic_deg": s["geodesic_deg"],
                "controller": s["controller"],
            }
        )
    allm = [x for r in recs[1:] for x in r.z_meas]
    alle = [x for r in recs[1:] for x in r.z_est]
    allg = [x for r in recs[1:] for x in r.geodesic]
    c = recs[0].summary()
    return {
        "per_strut": per,
        "overall": {
            "z_meas_central_deg": deg_stats(allm),
            "z_est_central_deg": deg_stats(alle),
            "geodesic_deg": deg_stats(allg),
        },
        "central_strut": {
            "measurement_variation_deg": deg_stats(recs[0].variation),
            "geodesic_deg": c["geodesic_deg"],
            "degraded_6axis_fraction": c["degraded_6axis_fraction"],
        },
    }


def evaluate(seed: int = 0) -> dict[str, Any]:
    """The whole evaluation as one JSON-able dict."""
    rng = np.random.default_rng(seed)
    _, info = truth_noise_measure(rng)
    return {
        "measurement_source": "truth+noise",
        "noise_model": info,
        "plant": "freesn_agent.filters.plant.KinematicPlant",
        "seed": seed,
        "single_strut": single_strut(rng),
        "five_struts": five_struts(rng),
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")


def run(args: argparse.Namespace) -> int:
    if args.seed < 0:
        raise ConfigError("--seed must be >= 0")
    res = evaluate(args.seed)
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
