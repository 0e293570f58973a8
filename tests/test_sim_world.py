"""World kinematics: rolling by Eq. 7, closure, slip, lifters, attach/detach, and the split of
``freesn_sim.world`` (closure solver on hand-made arrays, SO(3) kernels, the read-only view).

Equation and section numbers refer to Tu & Lam, "Configuration Identification for a Freeform
Modular Self-reconfigurable Robot – FreeSN"."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from freesn_agent import quat
from freesn_agent.frames import vehicle_matrix
from freesn_agent.ids import Side
from freesn_agent.spec import SPEC
from freesn_sim.scenario import load_scenario
from freesn_sim.vehicle import (
    body_to_wheel,
    eq7_matrix,
    eq26_matrix,
    relative_rate,
    slip_weights,
    wheel_to_body,
)
from freesn_sim.world import World, WorldView, closure

LIM = SPEC.wheel_speed_max
D = 2.0 * SPEC.strut_reach
E_Z = np.array([0.0, 0.0, 1.0])


def _single(p_n: np.ndarray, heading: float, side: Side = Side.LOWER) -> World:
    w = World()
    w.add_node(1, [0.0, 0.0, 0.25], quat.from_axis_angle([1.0, 2.0, 0.5], 0.7), fixed=True)
    w.add_strut(1)
    w.place_strut(1, side, 1, p_n, heading)
    w.attach(1, side, 1)
    return w


def _random_steps(w: World, n: int, dt: float, seed: int, hold: int = 25) -> tuple[float, float]:
    """``n`` steps with random wheel commands within ±LIM, redrawn every ``hold`` steps; returns
    (worst closure residual m, mean RMS slip speed m/s)."""
    rng = np.random.default_rng(seed)
    worst, slip = 0.0, 0.0
    for k in range(n):
        if k % hold == 0:
            for s in w.strut_ids:
                for sd in Side:
                    w.set_wheel_speeds(s, sd, *rng.uniform(-LIM, LIM, 2))
        r = w.step(dt)
        worst = max(worst, r.closure_residual)
        slip += r.slip_speed_rms / n
    return worst, slip


def _edge_lengths_ok(w: World) -> float:
    """Independent closure check: max |p_S − p_N − σ l z_S| over all attachments (m)."""
    worst = 0.0
    for s, lo, up in w.edges():
        z = quat.rotate(w.q_w_s(s), E_Z)
        for side, n in ((Side.LOWER, lo), (Side.UPPER, up)):
            if n is None:
                continue
            d = w.strut_position(s) - w.node_position(n) - side.z_sign * w.reach(s, side) * z
            worst = max(worst, float(np.linalg.norm(d)))
    return worst


def test_eq7_eq26_inverse_and_values() -> None:
    k, ki = eq7_matrix(), eq26_matrix()
    np.testing.assert_allclose(k @ ki, np.eye(2), atol=1e-12)
    s = math.sqrt(4 * SPEC.node_radius**2 - SPEC.wheel_interval**2)
    # equal wheel speeds: pure forward motion, ω_f = 2 r_w ω / sqrt(4 r_n² − l_w²)
    np.testing.assert_allclose(wheel_to_body([1.0, 1.0]), [2 * SPEC.wheel_radius / s, 0.0])
    # opposite wheel speeds: pure steering, ω_s = 2 r_w ω / l_w (right wheel forward = left turn)
    np.testing.assert_allclose(
        wheel_to_body([-1.0, 1.0]), [0.0, 2 * SPEC.wheel_radius / SPEC.wheel_interval]
    )
    rng = np.random.default_rng(3)
    w = rng.uniform(-LIM, LIM, (50, 2))
    np.testing.assert_allclose(body_to_wheel(wheel_to_body(w)), w, atol=1e-12)
    # slip metric: Σ_wheels |Δω × c_w|² for a random Δω equals |W Δω|²
    a = s / 2
    c = np.array([[0.0, SPEC.wheel_interval / 2, a], [0.0, -SPEC.wheel_interval / 2, a]])
    dw = rng.standard_normal(3)
    direct = sum(float(np.sum(np.cross(dw, cw) ** 2)) for cw in c)
    assert direct == pytest.approx(float(np.sum((slip_weights() * dw) ** 2)), rel=1e-12)


@pytest.mark.parametrize("side", [Side.LOWER, Side.UPPER])
def test_rolling_matches_analytic_motion(side: Side) -> None:
    """Constant wheel speeds on a fixed node: R_N_V(t) = R_N_V(0) · exp(t [0, ω_f, ω_s]×)."""
    p0 = np.array([0.3, -0.2, 0.9])
    p0 /= np.linalg.norm(p0)
    w = _single(p0, 0.4, side)
    r0 = w.r_n_v(1, side)
    cmd = (1.3, 0.4)
    w.set_wheel_speeds(1, side, *cmd)
    dt, n = 0.01, 400
    for _ in range(n):
        rep = w.step(dt)
    assert rep.closure_residual < 1e-12
    om = relative_rate(np.array(cmd))
    expect = quat.mul(quat.from_matrix(r0), quat.from_rotvec(om * n * dt))
    assert quat.geodesic_angle(expect, w.q_n_v(1, side)) < 1e-10
    # the analytic path is a circle on the sphere: p_n stays at a constant angle from the axis
    assert abs(float(np.linalg.norm(w.p_n(1, side))) - 1.0) < 1e-12
    # strut radial at the reach: centre = node + l · R_W_N p_n
    centre = w.node_position(1) + w.reach(1, side) * (w.r_w_n(1) @ w.p_n(1, side))
    np.testing.assert_allclose(w.strut_position(1), centre, atol=1e-12)
    # no slip: encoders (true wheel angles) equal the rolled angle
    sl = w.slip(1, side)
    assert np.max(np.abs(sl.wheel)) < 1e-9 and abs(sl.lateral) < 1e-12
    np.testing.assert_allclose(w.wheel_angles(1, side), np.array(cmd) * n * dt, rtol=1e-12)
    # body rate of the strut: Eq. 13, [0, ω_f, ω_s] lower / [0, −ω_f, −ω_s] upper (node fixed)
    sign = 1.0 if side is Side.LOWER else -1.0
    np.testing.assert_allclose(w.omega_s(1), sign * om * np.array([1, 1, 1]), atol=1e-9)


def test_forward_motion_follows_great_circle_at_eq7_rate() -> None:
    w = _single(np.array([1.0, 0.0, 0.0]), 0.0)  # heading 0 = towards the node's +z
    w.set_wheel_speeds(1, Side.LOWER, 2.0, 2.0)
    omega_f = float(wheel_to_body([2.0, 2.0])[0])
    dt, n = 0.02, 50
    for _ in range(n):
        w.step(dt)
    ang = omega_f * n * dt
    np.testing.assert_allclose(
        w.p_n(1, Side.LOWER), [math.cos(ang), 0.0, math.sin(ang)], atol=1e-12
    )
    assert w.heading(1, Side.LOWER) == pytest.approx(0.0, abs=1e-9)


def test_commands_clipped_to_table_i() -> None:
    w = _single(np.array([0.0, 0.0, 1.0]), 0.0)
    w.set_wheel_speeds(1, Side.LOWER, 100.0, -100.0)
    np.testing.assert_allclose(w.wheel_speeds(1, Side.LOWER), [LIM, -LIM])
    w.set_magnet_height(1, Side.LOWER, -1.0)
    assert w.magnet_height_command(1, Side.LOWER) == SPEC.magnet_height_min


@pytest.mark.parametrize(
    ("name", "unfix", "rigid"),
    [("triangle", (), False), ("tetrahedron", (), True), ("tetrahedron", (2, 3), False)],
)
@pytest.mark.slow
def test_closure_after_1000_random_steps(name: str, unfix: tuple[int, ...], rigid: bool) -> None:
    """As shipped (the tetrahedron's base held: rigid, only spins) and with the tetrahedron
    held at node 1 only, so that the whole structure turns about it."""
    w = load_scenario(name).build_world(seed=0)
    for n in unfix:
        w.set_fixed("node", n, False)
    start = {n: w.node_position(n) for n in w.node_ids}
    worst, slip = _random_steps(w, 1000, 0.02, seed=11)
    assert worst <= 1e-9
    assert _edge_lengths_ok(w) <= 1e-9
    # random commands disagree with each other: the closure forces slip, and things moved
    assert slip > 1e-3
    moved = max(float(np.linalg.norm(w.node_position(n) - start[n])) for n in w.node_ids)
    assert moved < 1e-12 if rigid else moved > 1e-3
    for n in w.node_ids:
        if w.is_fixed("node", n):
            np.testing.assert_array_equal(w.node_position(n), start[n])
    # every connector still sits on its sphere at the reach distance, and the struts are radial
    for s, lo, up in w.edges():
        if lo is not None and up is not None:
            d = w.node_position(up) - w.node_position(lo)
            assert float(np.linalg.norm(d)) == pytest.approx(
                w.reach(s, Side.LOWER) + w.reach(s, Side.UPPER), abs=1e-9
            )


def test_bottom_strut_between_fixed_nodes_can_only_spin() -> None:
    w = load_scenario("triangle").build_world(seed=0)
    z0 = quat.rotate(w.q_w_s(1), E_Z)
    w.set_wheel_speeds(1, Side.LOWER, LIM, LIM)  # asks to roll forward: impossible
    for _ in range(50):
        w.step(0.02)
    np.testing.assert_allclose(quat.rotate(w.q_w_s(1), E_Z), z0, atol=1e-12)
    sl = w.slip(1, Side.LOWER).wheel
    assert np.all(sl > 0.9 * LIM * 1.0)  # (almost) the whole commanded second slipped


def test_consistent_commands_do_not_slip() -> None:
    """Both vehicles of the triangle's bottom strut steer the strut about its own axis at the same
    rate (the upper vehicle's z is flipped, so it steers the other way): no slip."""
    w = load_scenario("triangle").build_world(seed=0)
    w.set_wheel_speeds(1, Side.LOWER, -1.0, 1.0)
    w.set_wheel_speeds(1, Side.UPPER, 1.0, -1.0)
    q0 = w.q_w_s(1)
    for _ in range(100):
        rep = w.step(0.01)
    assert rep.slip_speed_rms < 1e-12
    omega_s = float(wheel_to_body([-1.0, 1.0])[1])
    expect = quat.mul(q0, quat.from_rotvec(np.array([0.0, 0.0, omega_s * 1.0])))
    assert quat.geodesic_angle(expect, w.q_w_s(1)) < 1e-9
    for sd in Side:
        assert np.max(np.abs(w.slip(1, sd).wheel)) < 1e-9


def test_detach_when_magnets_raised_then_wheels_do_nothing() -> None:
    w = _single(np.array([0.0, 0.6, 0.8]), 0.0)
    w.set_magnet_height(1, Side.LOWER, SPEC.magnet_height_max)
    t_need = w.detach_height / SPEC.lifter_speed  # rated speed, Table I
    events: list[str] = []
    while w.time < t_need + 0.05:
        events += w.step(0.01).events
    assert events == ["detach 1 lower 1"]
    assert w.connection(1, Side.LOWER) is None
    assert w.magnet_height(1, Side.LOWER) >= w.detach_height
    pos, q = w.strut_position(1), w.q_w_s(1)
    w.set_wheel_speeds(1, Side.LOWER, LIM, -LIM)
    for _ in range(20):
        w.step(0.01)
    np.testing.assert_array_equal(w.strut_position(1), pos)
    np.testing.assert_array_equal(w.q_w_s(1), q)


def _approach_world(upper_height: float) -> World:
    """Strut 1 on fixed node 1 at p_n = +x, heading 0 (rolling forward tilts it towards +z);
    node 2 fixed 2 l_S away in the direction 4° above the strut's axis."""
    w = World()
    w.add_node(1, [0.0, 0.0, 0.25], fixed=True)
    ang = math.radians(4.0)
    w.add_node(2, [D * math.cos(ang), 0.0, 0.25 + D * math.sin(ang)], fixed=True)
    w.add_strut(1, magnet_height=(0.0, upper_height))
    w.place_strut(1, Side.LOWER, 1, np.array([1.0, 0.0, 0.0]), 0.0)
    w.attach(1, Side.LOWER, 1)
    return w


def test_attach_when_free_connector_reaches_a_node() -> None:
    w = _approach_world(0.0)
    assert w.gap(1, Side.UPPER, 2) > w.attach_distance
    w.set_wheel_speeds(1, Side.LOWER, 1.0, 1.0)
    events: list[str] = []
    for _ in range(500):
        rep = w.step(0.01)
        events += rep.events
        if events:
            break
    assert events == ["attach 1 upper 2"]
    assert rep.closure_residual <= 1e-9
    assert w.connection(1, Side.UPPER) == 2
    # attached between two fixed nodes: exactly radial to both, rolling now only slips
    d = w.node_position(2) - w.node_position(1)
    np.testing.assert_allclose(quat.rotate(w.q_w_s(1), E_Z), d / np.linalg.norm(d), atol=1e-9)
    z = quat.rotate(w.q_w_s(1), E_Z)
    for _ in range(20):
        w.step(0.01)
    np.testing.assert_allclose(quat.rotate(w.q_w_s(1), E_Z), z, atol=1e-12)
    assert w.slip(1, Side.LOWER).wheel.min() > 0.1


def test_no_attach_with_magnets_raised_until_lowered() -> None:
    w = _approach_world(0.006)  # above attach_height (5 mm): passes by without attaching
    w.set_wheel_speeds(1, Side.LOWER, 1.0, 1.0)
    gaps = [w.gap(1, Side.UPPER, 2)]
    for _ in range(400):  # roll until the free connector is as close as it gets, then stop
        assert not w.step(0.01).events
        gaps.append(w.gap(1, Side.UPPER, 2))
        if gaps[-1] > gaps[-2]:
            break
    assert min(gaps) < 1e-3 and w.connection(1, Side.UPPER) is None
    # the node sees the hovering array: not attached, but within 5 mm of its surface
    assert w.arrays(2) == []
    ((sid, side, gap),) = w.nearby_connectors(2, 0.005)
    assert (sid, side) == (1, Side.UPPER) and gap < 1e-3
    (arr,) = w.arrays(2, free_within=0.005)
    assert arr.side is Side.UPPER and arr.magnet_height == pytest.approx(0.006 + gap)
    d = w.strut_position(1) - w.node_position(2)
    np.testing.assert_allclose(arr.p_n, d / np.linalg.norm(d), atol=1e-12)
    w.set_wheel_speeds(1, Side.LOWER, 0.0, 0.0)
    w.set_magnet_height(1, Side.UPPER, 0.0)
    events: list[str] = []
    for _ in range(300):
        events += w.step(0.01).events
    assert events == ["attach 1 upper 2"]
    assert w.magnet_height(1, Side.UPPER) <= w.attach_height


def test_attach_refused_too_close_to_another_connector() -> None:
    w = World()
    w.add_node(1, [0.0, 0.0, 0.25], fixed=True)
    for s, az in ((1, 0.0), (2, 30.0)):
        w.add_strut(s)
        a = math.radians(az)
        w.place_strut(s, Side.LOWER, 1, np.array([math.cos(a), math.sin(a), 0.0]), 0.0)
    w.attach(1, Side.LOWER, 1)
    with pytest.raises(ValueError, match="minimum 55"):
        w.attach(2, Side.LOWER, 1)
    with pytest.raises(ValueError, match="attached to node 1"):
        w.attach(1, Side.LOWER, 1)


def test_negative_magnet_height_lengthens_and_moves_top_node() -> None:
    w = load_scenario("triangle").build_world(seed=0)
    top0 = w.node_position(3)
    w.set_magnet_height(2, Side.LOWER, -0.005)
    stalled: list[tuple[int, Side]] = []
    for _ in range(700):  # 0.87 mm/s: 5 mm in 5.75 s
        stalled += w.step(0.01).stalled
    assert not stalled
    assert w.magnet_height(2, Side.LOWER) == pytest.approx(-0.005)
    d = np.linalg.norm(w.node_position(3) - w.node_position(1))
    assert d == pytest.approx(D + 0.005, abs=1e-9)
    assert np.linalg.norm(w.node_position(3) - top0) > 1e-3
    assert w.closure_residual() <= 1e-9


def test_lifter_between_fixed_nodes_stalls() -> None:
    w = load_scenario("triangle").build_world(seed=0)
    w.set_magnet_height(1, Side.LOWER, -0.005)
    rep = w.step(0.1)
    assert rep.stalled == ((1, Side.LOWER),)
    assert w.magnet_height(1, Side.LOWER) == 0.0
    assert rep.closure_residual <= 1e-9
    # raising the magnets of an attached connector is free (the wheels carry the strut)
    w.set_magnet_height(1, Side.LOWER, 0.004)
    for _ in range(10):
        rep = w.step(0.1)
    assert not rep.stalled and w.magnet_height(1, Side.LOWER) == pytest.approx(0.00087)


def test_ground_truth_frames_and_imu_truth() -> None:
    w = load_scenario("triangle").build_world(seed=0)
    for _ in range(3):
        w.step(0.01)
    for n in w.node_ids:  # at rest: upright nodes, H = N, specific force = +g up
        np.testing.assert_allclose(w.q_h_n(n), quat.IDENTITY, atol=1e-12)
        np.testing.assert_allclose(w.specific_force_n(n), [0, 0, 9.81], atol=1e-9)
    assert w.yaw_diff(2) == pytest.approx(0.0, abs=1e-12)
    # H z axis is vertical whatever the node does; z_h of strut 2 = its axis in node 1's H frame
    np.testing.assert_allclose(quat.rotate(w.q_w_h(3), E_Z), E_Z, atol=1e-15)
    np.testing.assert_allclose(w.z_h(2), [0.5, 0.0, math.sqrt(3) / 2], atol=1e-12)
    assert w.reference_node(3) == 2
    arrays = w.arrays(1)
    assert [(a.side, round(a.magnet_height, 6)) for a in arrays] == [
        (Side.LOWER, 0.0),
        (Side.LOWER, 0.0),
    ]
    np.testing.assert_allclose(arrays[1].p_n, w.p_n(2, Side.LOWER))
    np.testing.assert_allclose(
        vehicle_matrix(arrays[1].p_n, np.asarray(arrays[1].heading)),
        w.r_n_v(2, Side.LOWER),
        atol=1e-12,
    )
    assert arrays[1].variation.strut_id == 2


def test_snapshot_is_plain_and_matches_queries() -> None:
    w = load_scenario("fig9").build_world(seed=0)
    w.set_wheel_speeds(4, Side.LOWER, 1.0, 0.5)
    w.step(0.05)
    snap = json.loads(json.dumps(w.snapshot()))
    assert snap["time"] == pytest.approx(0.05)
    assert [n["id"] for n in snap["nodes"]] == w.node_ids
    s6 = next(s for s in snap["struts"] if s["id"] == 6)
    assert s6["connectors"][1] == {
        "side": "upper",
        "node": None,
        "p_n": None,
        "heading": None,
        "magnet_height": 0.003,
        "wheel_angles": [0.0, 0.0],
        "wheel_slip": [0.0, 0.0],
        "lateral_slip": 0.0,
    }
    s4 = next(s for s in snap["struts"] if s["id"] == 4)
    np.testing.assert_allclose(s4["q_w_s"], w.q_w_s(4))
    np.testing.assert_allclose(s4["connectors"][0]["p_n"], w.p_n(4, Side.LOWER))
    np.testing.assert_allclose(s4["connectors"][0]["wheel_angles"], [0.05, 0.025])


def test_h_frame_follows_vertical_rotation_of_a_node() -> None:
    """A vertical fixed strut; a free node on its upper connector steered by the upper vehicle
    turns about the vertical: ψ_H follows at the steering rate, q_h_n stays identity."""
    w = World()
    w.add_node(1, [0.0, 0.0, 0.1], fixed=True)
    w.add_node(2, [0.0, 0.0, 0.1 + D])
    w.add_strut(1)
    w.place_strut(1, Side.LOWER, 1, np.array([0.0, 0.0, 1.0]), 0.0)
    w.attach(1, Side.LOWER, 1)
    w.attach(1, Side.UPPER, 2)
    w.set_fixed("strut", 1, True)
    w.set_wheel_speeds(1, Side.UPPER, -1.0, 1.0)
    omega_s = float(wheel_to_body([-1.0, 1.0])[1])
    for _ in range(100):
        w.step(0.01)
    assert w.psi_h(2) == pytest.approx(omega_s * 1.0, abs=1e-9)
    np.testing.assert_allclose(w.q_h_n(2), quat.IDENTITY, atol=1e-9)
    np.testing.assert_allclose(w.omega_n(2), [0.0, 0.0, omega_s], atol=1e-9)
    assert w.yaw_diff(1) == pytest.approx(omega_s * 1.0, abs=1e-9)
    assert np.max(np.abs(w.slip(1, Side.UPPER).wheel)) < 1e-9


def test_settle_rejects_impossible_closure() -> None:
    w = World()
    w.add_node(1, [0.0, 0.0, 0.0], fixed=True)
    w.add_node(2, [D + 0.002, 0.0, 0.0], fixed=True)  # 2 mm too far for the strut
    w.add_strut(1)
    w.place_strut(1, Side.LOWER, 1, np.array([1.0, 0.0, 0.0]), 0.0)
    w.attach(1, Side.LOWER, 1)
    q0, p0 = w.q_w_s(1), w.strut_position(1)
    with pytest.raises(ValueError, match="cannot be closed"):
        w.attach(1, Side.UPPER, 2, tolerance=0.005)
    assert w.connection(1, Side.UPPER) is None
    np.testing.assert_array_equal(w.q_w_s(1), q0)  # the failed attempt left no trace
    np.testing.assert_array_equal(w.strut_position(1), p0)


def test_fig9_free_structure_stays_closed_with_virtual_node() -> None:
    w = load_scenario("fig9").build_world(seed=0)
    worst, slip = _random_steps(w, 300, 0.02, seed=5)
    assert worst <= 1e-9 and _edge_lengths_ok(w) <= 1e-9 and slip > 1e-3
    assert w.connection(6, Side.UPPER) is None  # V6 stays virtual (magnets at 3 mm, no node)
    # the free strut follows node 2 rigidly: radial at the reach
    centre = w.node_position(2) + w.reach(6, Side.LOWER) * (w.r_w_n(2) @ w.p_n(6, Side.LOWER))
    np.testing.assert_allclose(w.strut_position(6), centre, atol=1e-12)


def test_arrays_feed_the_field_model() -> None:
    """World → field model: the strongest free-space field is at the sensor nearest p_n."""
    from freesn_sim.field import free_field, sensor_points

    w = load_scenario("single-strut").build_world(seed=0, nominal=True)
    pts = sensor_points()
    b = free_field(w.arrays(1), pts)
    nearest = int(np.argmax(pts @ w.p_n(1, Side.LOWER)))
    assert int(np.argmax(np.linalg.norm(b, axis=1))) == nearest


def test_yaw_diff_agrees_with_eq18_after_motion() -> None:
    """ψ_S from the truth equals Eq. 18 applied to the strut axis seen from both H frames."""
    w = load_scenario("triangle").build_world(seed=0)
    _random_steps(w, 200, 0.02, seed=8)
    for s in (2, 3):
        lo, up = w.connection(s, Side.LOWER), w.connection(s, Side.UPPER)
        zf, zc = w.z_h(s, lo), w.z_h(s, up)
        pf, pc = zf * [1, 1, 0], zc * [1, 1, 0]  # Eq. 19
        pf, pc = pf / np.linalg.norm(pf), pc / np.linalg.norm(pc)
        z_t = math.atan2(float(np.cross(pc, pf)[2]), float(pc @ pf))  # Eq. 18
        assert z_t == pytest.approx(w.yaw_diff(s), abs=1e-12)
    assert abs(w.yaw_diff(2)) > 1e-4  # the top node did turn


def test_feasible_hinge_swing_of_the_triangle_rolls_without_slip() -> None:
    """Commands computed (Eq. 26) for a rigid swing of the triangle about its base edge at
    0.2 rad/s: no slip, exact closure, the top node on the analytic circle."""
    sc = load_scenario("triangle")
    w = sc.build_world(seed=0)
    for s in (2, 3):  # re-seat the lower vehicles facing ±y (heading 90°), as a controller would
        w.detach(s, Side.UPPER)
        w.detach(s, Side.LOWER)
        lo = 1 if s == 2 else 2
        w.place_strut(s, Side.LOWER, lo, w.p_n(s, Side.LOWER, lo), math.radians(90.0))
        w.attach(s, Side.LOWER, lo, settle=False)
        w.attach(s, Side.UPPER, 3, settle=False)
    w.settle()
    rate, e = 0.2, np.array([1.0, 0.0, 0.0])  # hinge axis = base edge (node 1 -> node 2)
    for s in (2, 3):
        e_v = w.r_n_v(s, Side.LOWER).T @ e  # nodes 1, 2 are upright: N = W
        assert abs(e_v[0]) < 1e-12  # facing ±y: the swing has no sideways component
        w.set_wheel_speeds(s, Side.LOWER, *body_to_wheel(rate * e_v[1:]))
    top0 = w.node_position(3) - w.node_position(1)
    dt, n = 0.01, 100
    for _ in range(n):
        rep = w.step(dt)
        assert rep.closure_residual <= 1e-9 and rep.slip_speed_rms < 1e-9
    a = rate * n * dt
    rot = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    np.testing.assert_allclose(w.node_position(3) - w.node_position(1), rot @ top0, atol=1e-9)
    for s, sd in ((2, Side.LOWER), (2, Side.UPPER), (3, Side.LOWER), (3, Side.UPPER)):
        assert np.max(np.abs(w.slip(s, sd).wheel)) < 1e-7
    # the top node turned with the struts: its H frame yawed by the vertical part (0 here)
    np.testing.assert_allclose(w.omega_n(3), w.r_w_n(3).T @ (rate * e), atol=1e-9)


# ---------------------------------------------------------------- the closure solver on its own
L = SPEC.strut_reach  # reach at magnet height 0
#: hand-made triangle: module rows 0-2 nodes 1-3, rows 3-5 struts 1-3 (1: 1→2, 2: 1→3, 3: 2→3)
TRI_ATT = [
    (s, sd, n)
    for s, lo, up in ((1, 1, 2), (2, 1, 3), (3, 2, 3))
    for sd, n in ((Side.LOWER, lo), (Side.UPPER, up))
]


def _triangle_arrays(tilt: float) -> tuple[closure.Topology, np.ndarray, np.ndarray]:
    """Topology, orientations ``(6, 3, 3)`` and positions ``(6, 3)`` of a triangle on fixed nodes
    1, 2 (``2L`` apart) with free node 3; the two upper struts' axes are ``tilt`` rad off their
    edges (about different axes) and node 3 and the struts sit at rough guesses."""
    h = math.sqrt(3.0) * L
    nodes = np.array([[0.0, 0.0, 0.1], [2 * L, 0.0, 0.1], [L, 0.0, 0.1 + h]])
    r = np.zeros((6, 3, 3))
    r[:3] = np.eye(3)
    p = np.zeros((6, 3))
    p[:3] = nodes
    p[2] += [0.004, -0.003, 0.002]  # a wrong guess for the free node: positions get solved
    for k, (lo, up, axis) in enumerate(
        ((0, 1, None), (0, 2, [0.0, 1.0, 0.0]), (1, 2, [1.0, 1.0, 0.0]))
    ):
        d = nodes[up] - nodes[lo]
        q = quat.from_two_vectors(E_Z, d / np.linalg.norm(d))
        if axis is not None:
            q = quat.mul(quat.from_axis_angle(axis, tilt), q)
        r[3 + k] = quat.to_matrix(q)
        p[3 + k] = nodes[lo] + 0.5 * d + 0.002
    fixed = np.array([True, True, False, False, False, False])
    is_node = np.array([True, True, True, False, False, False])
    t = closure.build_topology(TRI_ATT, {1: 3, 2: 4, 3: 5}, {1: 0, 2: 1, 3: 2}, fixed, is_node)
    return t, r, p


def _attachment_residual(t: closure.Topology, r: np.ndarray, p: np.ndarray) -> float:
    """Independent check of (C1) in ``freesn_sim.world.closure``: max over attachments of
    |p_S − p_N − σ L z_S| (m)."""
    d = p[t.a_s] - p[t.a_n] - (t.sigma * L)[:, None] * r[t.a_s, :, 2]
    return float(np.max(np.linalg.norm(d, axis=1)))


def test_closure_projection_closes_a_hand_made_triangle() -> None:
    t, r0, p0 = _triangle_arrays(math.radians(3.0))
    assert t.u.shape[1] == 2  # the loop plus the base strut between the two fixed nodes
    assert list(t.rot) == [2, 3, 4, 5] and t.n_rot_nodes == 1
    before = _attachment_residual(t, r0, p0)
    assert before > 5e-3  # the tilted struts really are open
    r_in, p_in = r0.copy(), p0.copy()
    r, p, res = closure.project(t, r0, p0, np.full(len(t.att), L))
    np.testing.assert_array_equal(r0, r_in)  # sans-IO: the inputs are untouched
    np.testing.assert_array_equal(p0, p_in)
    assert res <= 1e-12
    assert _attachment_residual(t, r, p) <= 1e-12
    np.testing.assert_array_equal(p[:2], p0[:2])  # fixed nodes stay where they are
    np.testing.assert_array_equal(r[:3], r0[:3])  # node orientations are not projected
    np.testing.assert_allclose(
        np.swapaxes(r, 1, 2) @ r, np.broadcast_to(np.eye(3), r.shape), atol=1e-14
    )
    # the closed triangle is equilateral: node 3 is 2L from both fixed nodes
    for n in (0, 1):
        assert float(np.linalg.norm(p[2] - p[n])) == pytest.approx(2 * L, abs=1e-12)
    # a single Gauss-Newton iteration is not enough from 3° (the test can fail): more are needed
    _, _, res1 = closure.project(t, r0, p0, np.full(len(t.att), L), max_iter=1)
    assert 1e-12 < res1 < before


def _slip_objective(
    t: closure.Topology, r: np.ndarray, omega: np.ndarray, cmd: np.ndarray
) -> float:
    """Independent contact-slip objective: Σ_a |W^(1/2) (R_W_Vᵀ (ω_S − ω_N) − (0, ω_f, ω_s))|²
    (Eq. 7) for world-frame rates ``omega`` of the rows ``t.rot`` (fixed modules: 0)."""
    idx = {int(row): k for k, row in enumerate(t.rot)}
    w = slip_weights(SPEC)
    total = 0.0
    for a, (_, sd, _) in enumerate(t.att):
        om_s = omega[idx[int(t.a_s[a])]] if int(t.a_s[a]) in idx else np.zeros(3)
        om_n = omega[idx[int(t.a_n[a])]] if int(t.a_n[a]) in idx else np.zeros(3)
        r_w_v = r[t.a_s[a]] if sd is Side.LOWER else r[t.a_s[a]] @ np.diag([1.0, -1.0, -1.0])
        err = w * (r_w_v.T @ (om_s - om_n) - relative_rate(cmd[a]))
        total += float(err @ err)
    return total


def test_solve_rates_is_the_least_slip_rate_that_keeps_cycles_closed() -> None:
    t, r0, p0 = _triangle_arrays(math.radians(3.0))
    lengths = np.full(len(t.att), L)
    r, _, _ = closure.project(t, r0, p0, lengths)
    rng = np.random.default_rng(4)
    cmd = rng.uniform(-LIM, LIM, (len(t.att), 2))
    omega = closure.solve_rates(t, r, lengths, cmd, slip_weights(SPEC), SPEC)
    assert omega.shape == (len(t.rot), 3)
    assert float(np.linalg.norm(omega)) > 1e-2  # the commands do move things
    jac = closure.closure_jac(t, r[t.a_s, :, 2], lengths)
    drift = jac @ omega[t.n_rot_nodes :].ravel()  # d(Uᵀ b)/dt, m/s
    assert float(np.max(np.abs(drift))) < 1e-13
    # a rate of the same size but not from the solver would open the cycles: the bound can fail
    other = rng.standard_normal(omega.shape) * float(np.linalg.norm(omega) / np.sqrt(omega.size))
    assert float(np.max(np.abs(jac @ other[t.n_rot_nodes :].ravel()))) > 1e-4
    # optimal: no closure-consistent perturbation lowers the slip objective
    best = _slip_objective(t, r, omega, cmd)
    assert best > 1e-3  # random commands disagree: there is slip to minimise
    proj = np.eye(jac.shape[1]) - np.linalg.pinv(jac) @ jac  # onto the null space of jac
    for _ in range(20):
        d = rng.standard_normal(omega.shape)
        d[t.n_rot_nodes :] = (proj @ d[t.n_rot_nodes :].ravel()).reshape(-1, 3)
        assert float(np.max(np.abs(jac @ d[t.n_rot_nodes :].ravel()))) < 1e-12
        assert _slip_objective(t, r, omega + 1e-3 * d, cmd) > best


def test_so3_kernels_agree_with_quat() -> None:
    """The world's local exp/log (kept for speed) against freesn_agent.quat, small to near-π."""
    rng = np.random.default_rng(9)
    dirs = rng.standard_normal((40, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-9, 5e-7, 2e-6], np.geomspace(1e-4, 3.1, 36)])
    rv = dirs * angles[:, None]
    r = closure.exp_so3(rv)
    np.testing.assert_allclose(r, quat.to_matrix(quat.from_rotvec(rv)), atol=2e-15)
    np.testing.assert_allclose(closure.log_so3(r), rv, atol=1e-12)  # incl. the > 3 rad fallback
    np.testing.assert_allclose(closure.log_so3(r), quat.to_rotvec(quat.from_matrix(r)), atol=1e-12)
    v = rng.standard_normal((5, 3))
    np.testing.assert_allclose(
        closure.skew(v) @ dirs[:5, :, None], np.cross(v, dirs[:5])[:, :, None]
    )


def test_least_squares_and_min_norm() -> None:
    rng = np.random.default_rng(2)
    a = rng.standard_normal((9, 4))
    b = rng.standard_normal(9)
    np.testing.assert_allclose(
        closure.least_squares(a, b), np.linalg.lstsq(a, b, rcond=None)[0], atol=1e-10
    )
    w = rng.standard_normal((3, 7))
    x = closure.min_norm(w, b[:3])
    np.testing.assert_allclose(w @ x, b[:3], atol=1e-10)
    np.testing.assert_allclose(x, np.linalg.pinv(w) @ b[:3], atol=1e-10)


# ---------------------------------------------------------------- the read-only view
#: what World adds to WorldView: building, connections, commands, settle and step — nothing else
MUTATORS = {
    "add_node", "add_strut", "place_strut", "attach", "detach", "set_fixed", "settle", "carry",
    "set_wheel_speeds", "set_magnet_height", "step", "view",
    "DEFAULT_ATTACH_DISTANCE", "DEFAULT_ATTACH_HEIGHT", "DEFAULT_DETACH_HEIGHT",
    "DEFAULT_CLOSURE_TOL",
}  # fmt: skip


def test_world_view_is_read_only_and_live() -> None:
    public = {n for n in dir(World) if not n.startswith("_")}
    reads = {n for n in dir(WorldView) if not n.startswith("_")}
    # and the truth token: the kinematic World's own steps keep it (a view's reader has none)
    assert public - reads == MUTATORS | {"truth_token"}
    assert not reads & MUTATORS
    w = load_scenario("triangle").build_world(seed=0)
    v = w.view()
    assert isinstance(v, WorldView) and not isinstance(v, World)
    assert not hasattr(v, "step") and not hasattr(v, "set_wheel_speeds")
    w.set_wheel_speeds(2, Side.LOWER, 1.0, 0.5)
    for _ in range(5):
        w.step(0.02)
    assert v.time == w.time == pytest.approx(0.1)
    np.testing.assert_array_equal(v.q_w_n(3), w.q_w_n(3))
    assert v.snapshot() == w.snapshot()
    pos = v.node_position(3)
    pos[:] = 0.0  # views hand out copies
    assert float(np.linalg.norm(w.node_position(3))) > 0.1
    with pytest.raises(AttributeError):
        v.time = 3.0  # type: ignore[misc]
