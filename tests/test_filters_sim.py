"""Filters and controllers on the simulated world (freesn_sim): slip, closed loop, evaluation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from freesn_agent import quat
from freesn_agent.control import ArcController, WheelPid
from freesn_agent.filters import OmegaSource, StrutFilter, z_meas_h
from freesn_agent.ids import Side
from freesn_lab.filters.evaluate import LoopConfig, run_world, single_strut, truth_noise_measure
from freesn_sim.scenario import load_scenario
from freesn_sim.sensors import WheelEncoder


def test_gyrodometry_takes_the_gyro_when_the_world_makes_the_wheels_slip() -> None:
    """Triangle: strut 1 joins the two fixed bottom nodes, so its lower vehicle cannot drive
    forward; commanding it to makes the wheels slip (the world's closure).  Gyrodometry must use
    the gyro; odometry alone (Ω_th = ∞) believes the strut rolls and drifts off."""
    errs = {}
    for th in (0.02, math.inf):
        w = load_scenario("triangle").build_world(seed=0)
        sid, nid = 1, w.connection(1, Side.LOWER)
        assert nid is not None and w.is_fixed("node", nid)
        f = StrutFilter(gain=0.005, omega_th=th, q0=w.q_h_s(sid, nid))
        enc = (WheelEncoder(), WheelEncoder())
        ang = w.wheel_angles(sid, Side.LOWER)
        last = (enc[0].update(ang[0]), enc[1].update(ang[1]))
        dt = 0.01
        w.set_wheel_speeds(sid, Side.LOWER, 1.0, 1.0)  # forward: impossible here
        srcs = []
        worst = 0.0
        for k in range(300):
            w.step(dt)
            ang = w.wheel_angles(sid, Side.LOWER)
            c = (enc[0].update(ang[0]), enc[1].update(ang[1]))
            rpc = enc[0].rad_per_count / dt
            wheels = ((c[0] - last[0]) * rpc, (c[1] - last[1]) * rpc)
            last = c
            z = None
            if k % 5 == 4:
                z = z_meas_h(w.p_n(sid, Side.LOWER, nid), Side.LOWER, w.q_h_n(nid))
            e = f.update(
                w.omega_s(sid),
                w.specific_force_s(sid),
                wheels,
                w.q_h_n(nid),
                w.omega_n(nid),
                z,
                dt,
            )
            srcs.append(e.omega_source)
            err = math.degrees(float(quat.geodesic_angle(np.array(e.q_h_s), w.q_h_s(sid, nid))))
            worst = max(worst, err)
        slip = w.slip(sid, Side.LOWER)
        assert np.all(np.abs(slip.wheel) > 2.0)  # the wheels turned ~3 rad without rolling
        if th == 0.02:
            assert sum(s is OmegaSource.GYRO for s in srcs[5:]) >= 0.95 * len(srcs[5:])
        errs[th] = worst
    assert errs[0.02] < 0.1
    assert errs[math.inf] > 5.0


def test_controller_and_wheel_pid_reach_waypoints_in_the_world() -> None:
    """Truth feedback: arc controller → wheel PIDs on encoder counts → first-order motor → world
    wheel speeds; every waypoint of the first part of the helix is reached within Θ_reach."""
    sc = load_scenario("single-strut")
    w = sc.build_world(seed=0)
    m = sc.motions[0]
    ctrl = ArcController()
    enc = (WheelEncoder(), WheelEncoder())
    pid = (WheelPid(enc[0].cpr), WheelPid(enc[1].cpr))
    speed = [0.0, 0.0]
    dt, tau = 0.01, 0.05
    for target in m.waypoints[1:6]:
        ctrl.reset()
        for _ in range(4000):
            cmd = ctrl.command(w.q_h_s(m.strut, m.node), target, m.side)
            if cmd.done:
                break
            ang = w.wheel_angles(m.strut, m.side)
            duty = [
                pid[i].update((cmd.wheel_left, cmd.wheel_right)[i], enc[i].update(ang[i]), dt)
                for i in range(2)
            ]
            for i in range(2):
                speed[i] += (duty[i].command * w.spec.wheel_speed_max - speed[i]) * (
                    1 - math.exp(-dt / tau)
                )
            w.set_wheel_speeds(m.strut, m.side, speed[0], speed[1])
            w.step(dt)
        assert cmd.done
        err = float(quat.central_angle(w.z_h(m.strut, m.node), target))
        assert err <= ctrl.gains.reach_tol + 1e-9


@pytest.mark.slow
def test_closed_loop_on_the_world_beats_the_raw_measurement() -> None:
    """40 simulated seconds of the Table II loop (estimate-driven controller, the simulated IMU and
    encoder models, truth+noise localisation): z estimate better than the raw measurement."""
    cfg = LoopConfig()
    r = single_strut(np.random.default_rng(3), 0, cfg, max_time_s=40.0)
    assert r["controller"]["waypoints_reached"] >= 2
    tol = math.degrees(cfg.gains.reach_tol)
    assert r["controller"]["max_estimated_error_at_reach_deg"] <= tol + 1e-9
    assert r["z_est_central_deg"]["rms"] < 0.7 * r["z_meas_central_deg"]["rms"]
    assert set(r) >= {
        "z_meas_central_deg",
        "z_est_central_deg",
        "geodesic_deg",
        "euler_alpha_deg",
        "euler_beta_deg",
        "euler_gamma_deg",
    }
    assert r["geodesic_deg"]["rms"] < 10.0


def test_still_struts_and_measure_interface() -> None:
    """A still strut (five-struts centre, vertical → 6-axis: its yaw is unobservable) reports the
    degradation and keeps its axis; the measurement callback gives one unit vector a connector."""
    sc = load_scenario("five-struts")
    w = sc.build_world(seed=0)
    rng = np.random.default_rng(0)
    meas = truth_noise_measure(rng)
    out = meas(w, 1, [(1, Side.LOWER), (2, Side.LOWER)])
    assert len(out) == 2
    assert all(p is not None and abs(np.linalg.norm(p) - 1.0) < 1e-12 for p in out)
    recs = run_world(w, 1, [1], {}, {}, meas, rng, LoopConfig(), max_time_s=8.0)
    s = recs[1].summary()
    assert s["degraded_6axis_fraction"] > 0.9  # the centre strut is vertical
    assert s["z_est_central_deg"]["rms"] < s["z_meas_central_deg"]["rms"]


class _FixedLocalizer:
    """Stands in for the ONNX model in the wiring test: fixed detections, records its input."""

    def __init__(self, p_n: np.ndarray) -> None:
        self.p_n = p_n
        self.seen: list[tuple[np.ndarray, np.ndarray]] = []

    def locate(self, readings: np.ndarray, dead: np.ndarray) -> object:
        from freesn_agent.localizer.postprocess import Detections

        self.seen.append((readings, dead))
        n = len(self.p_n)
        return Detections(self.p_n, np.ones(n), np.zeros(n, dtype=np.int64))


@pytest.mark.slow
def test_localizer_measurement_wiring_and_tracker_identities() -> None:
    """Field model + MLX90393 readings reach the localizer (through NodeCore); new tracks take
    the identity the decoder would find (nearest connector within 10°), and from then on each
    connector takes its track's fix wherever it points — no truth gate."""
    from freesn_lab.filters.measure import TrackedLocalizer

    sc = load_scenario("five-struts")
    w = sc.build_world(seed=0)
    p1, p2 = w.p_n(1, Side.LOWER, 1), w.p_n(2, Side.LOWER, 1)
    near2 = quat.rotate(quat.from_axis_angle([0.0, 0.0, 1.0], math.radians(3.0)), p2)
    loc = _FixedLocalizer(np.stack([near2, p1]))
    meas = TrackedLocalizer(np.random.default_rng(0), loc)
    conns = [(2, Side.LOWER), (1, Side.LOWER), (3, Side.LOWER)]
    out = meas(w, 1, conns)
    readings, dead = loc.seen[0]
    assert readings.shape == (42, 3) and dead.shape == (42,)
    # the arrays on the node make a field far above the earth's ~50 µT at the nearest sensors
    assert np.nanmax(np.linalg.norm(readings, axis=1)) > 1e-3
    assert out[0] is not None and np.allclose(out[0], near2)
    assert out[1] is not None and np.allclose(out[1], p1)
    assert out[2] is None  # strut 3 is 90° away from every detection
    assert meas.stats["decoded"] == 2
    # strut 2's detection walks away 5° a frame (inside the tracker's gate): its identity stays
    axis = np.cross(p2, [0.0, 0.0, 1.0])
    for k in range(1, 7):
        w.step(0.05)
        moved = quat.rotate(quat.from_axis_angle(axis, math.radians(5.0 * k)), near2)
        loc.p_n = np.stack([moved, p1])
        out = meas(w, 1, conns, predicted=[None, None, None])
        assert out[0] is not None and np.allclose(out[0], moved)
    assert out[0] is not None and quat.central_angle(out[0], p2) > math.radians(25.0)
    assert meas.stats["far_fixes"] >= 1 and meas.stats["decoded"] == 2


def test_moving_rig_still_equals_the_world_and_moving_keeps_h_consistent() -> None:
    """A still base is the world itself; on a tilting, turning base the node filter fed with the
    rig's exact IMU truth follows the rig's H frame (its yaw rule is the filter's)."""
    from freesn_agent.filters import NodeFilter
    from freesn_lab.filters.base import BaseMotion, MovingRig

    sc = load_scenario("single-strut")
    w0, w1 = sc.build_world(seed=0), sc.build_world(seed=0)
    still = MovingRig(w1, 1, [1], BaseMotion(0.0, yaw_amp=0.0, sway_amp=0.0))
    for _ in range(50):
        w0.set_wheel_speeds(1, Side.LOWER, 0.5, 0.8)
        still.set_wheel_speeds(1, Side.LOWER, 0.5, 0.8)
        w0.step(0.01)
        still.step(0.01)
    assert np.allclose(still.q_h_s(1, 1), w0.q_h_s(1, 1), atol=1e-12)
    assert np.allclose(still.omega_s(1), w0.omega_s(1), atol=1e-9)
    # the world applies its integrated (re-orthonormalised every 256 steps) matrix, the rig the
    # unit quaternion: 1e-3 relative apart
    assert np.allclose(still.specific_force_s(1), w0.specific_force_s(1), rtol=1e-3)
    w = sc.build_world(seed=0)
    rig = MovingRig(w, 1, [1], BaseMotion(ramp_s=2.0))
    f = NodeFilter(gain=0.02)
    worst = tilt = 0.0
    for k in range(3000):
        rig.step(0.01)
        e = f.update(rig.omega_n(1), rig.specific_force_n(1), 0.01)
        if k > 200:
            worst = max(worst, float(quat.geodesic_angle(np.array(e.q_h_n), rig.q_h_n(1))))
        tilt = max(tilt, float(quat.central_angle(quat.rotate(rig.q_w_n(1), [0, 0, 1]), [0, 0, 1])))
    assert math.degrees(tilt) > 10.0  # the node really tilted
    assert math.degrees(worst) < 0.5


def test_wheel_plant_radius_error_and_slip() -> None:
    """3 % larger wheels: the vehicle rolls 3 % more than the encoders' nominal odometry says;
    slip episodes take rolling away only while driving."""
    from freesn_agent.control.kinematics import wheel_to_body
    from freesn_lab.filters.plant import OdometryErrors, WheelPlant

    rng = np.random.default_rng(2)
    p = WheelPlant(OdometryErrors((1.03, 1.03)), rng)
    wl, wr = p.step(1.0, 1.0, 0.01)
    assert wheel_to_body(wl, wr)[0] == pytest.approx(1.03 * wheel_to_body(1.0, 1.0)[0])
    assert np.allclose(p.angle, [0.01, 0.01])
    q = WheelPlant(OdometryErrors(slip_rate_hz=50.0, slip_loss=0.5, slip_yaw=0.0), rng)
    assert q.step(0.0, 0.0, 0.01) == (0.0, 0.0) and q.slip_time == 0.0
    f = [wheel_to_body(*q.step(1.0, 1.0, 0.01))[0] for _ in range(200)]
    assert q.slip_time > 0.5
    assert min(f) == pytest.approx(0.5 * max(f))
