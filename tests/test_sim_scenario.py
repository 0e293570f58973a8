"""Scenarios: shipped TOML files load and build; validation names the field."""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from freesn_agent import quat
from freesn_agent.errors import ConfigError
from freesn_agent.ids import Side
from freesn_agent.spec import SPEC
from freesn_sim.scenario import (
    helix_waypoints,
    list_scenarios,
    load_scenario,
    parse_scenario,
)

SHIPPED = ["fig9", "five-struts", "reconfigure", "single-strut", "tetrahedron", "triangle"]


def _doc(name: str) -> dict[str, Any]:
    text = resources.files("freesn_sim").joinpath(f"scenarios/{name}.toml").read_text()
    return tomllib.loads(text)


def test_list_scenarios() -> None:
    # the behaviour demonstrations (fig17, fig18) are shipped with their own tests
    assert set(SHIPPED) <= set(list_scenarios()) and list_scenarios() == sorted(list_scenarios())


@pytest.mark.parametrize("name", SHIPPED)
def test_every_scenario_loads_and_builds(name: str) -> None:
    sc = load_scenario(name)
    assert sc.name == name and sc.description
    w = sc.build_world(seed=3)
    assert w.closure_residual() <= 1e-9
    assert w.node_ids == sorted(n.id for n in sc.nodes)
    assert w.strut_ids == sorted(s.id for s in sc.struts)
    for c in sc.connections:
        assert w.connection(c.strut, c.side) == c.node
        if c.p_n is not None:
            np.testing.assert_allclose(w.p_n(c.strut, c.side), c.p_n, atol=1e-9)
        if c.heading is not None:
            assert w.heading(c.strut, c.side) == pytest.approx(c.heading, abs=1e-9)
    for n in sc.nodes:
        assert w.is_fixed("node", n.id) == n.fixed
    # connectors on one node keep the minimum central angle (Sec. II-C)
    for nid in w.node_ids:
        ps = [w.p_n(s, sd) for s, sd in w.connectors_on(nid)]
        for i in range(len(ps)):
            for j in range(i):
                assert quat.central_angle(ps[i], ps[j]) >= SPEC.min_connector_angle - 1e-9
    for m in (m for m in sc.motions if m.kind == "vehicle"):
        assert w.connection(m.strut, m.side) == m.node
        np.testing.assert_allclose(np.linalg.norm(m.waypoints, axis=1), 1.0, atol=1e-12)
    # a second build with the same seed is identical; the variation follows the seed
    w2 = sc.build_world(seed=3)
    for s in w.strut_ids:
        np.testing.assert_array_equal(w.q_w_s(s), w2.q_w_s(s))
        assert w.variation(s).key() == w2.variation(s).key()


def test_scenario_contents_follow_the_paper() -> None:
    tri = load_scenario("triangle")
    assert tri.fixed_nodes == [1, 2]
    w = tri.build_world()
    assert w.edges() == [(1, 1, 2), (2, 1, 3), (3, 2, 3)]
    five = load_scenario("five-struts")
    assert len(five.struts) == 5 and len(five.motions) == 4
    fig9 = load_scenario("fig9").build_world()
    assert len(fig9.strut_ids) == 7 and len(fig9.node_ids) == 4
    assert [e for e in fig9.edges() if None in e] == [(6, 2, None)]  # virtual node V6
    tet = load_scenario("tetrahedron").build_world()
    assert len(tet.strut_ids) == 7 and len(tet.node_ids) == 4
    single = load_scenario("single-strut")
    (helix,) = single.motions
    polar = np.degrees(np.arccos(helix.waypoints[:, 2]))
    assert polar[0] == pytest.approx(20.0) and polar[-1] == pytest.approx(80.0)


def test_helix_waypoints() -> None:
    wp = helix_waypoints(10.0, 70.0, 2.0, 9, 30.0)
    assert wp.shape == (9, 3)
    np.testing.assert_allclose(np.linalg.norm(wp, axis=1), 1.0)
    np.testing.assert_allclose(
        wp[0], [math.sin(math.radians(10)) * math.cos(math.radians(30)),
                math.sin(math.radians(10)) * math.sin(math.radians(30)),
                math.cos(math.radians(10))],
    )  # fmt: skip


def test_variation_seed_and_nominal() -> None:
    sc = load_scenario("fig9")
    a, b = sc.build_world(seed=1), sc.build_world(seed=2)
    assert a.variation(1).key() == (1, 1) and b.variation(1).key() == (1, 2)
    nom = sc.build_world(seed=1, nominal=True)
    assert nom.variation(1).is_nominal


def _err(doc: dict[str, Any]) -> str:
    with pytest.raises(ConfigError) as exc:
        parse_scenario(doc, "bad.toml")
    return str(exc.value)


def test_unknown_key_named() -> None:
    d = _doc("triangle")
    d["nodes"][1]["colour"] = "red"
    msg = _err(d)
    assert msg.startswith("bad.toml: nodes[1].colour: unknown key")
    d = _doc("triangle")
    d["gravity"] = 9.81
    assert _err(d).startswith("bad.toml: gravity: unknown key")
    d = _doc("single-strut")
    d["motions"][0]["helix"]["speed"] = 1
    assert "motions[0].helix.speed: unknown key" in _err(d)


def test_strut_side_attached_twice_named() -> None:
    d = _doc("triangle")
    d["connections"].append({"strut": 2, "side": "upper", "node": 2})
    msg = _err(d)
    assert "connections[6].side" in msg and "attached twice" in msg and "connections[3]" in msg


def test_connection_point_off_sphere_named() -> None:
    d = _doc("five-struts")
    d["connections"][0]["p_n"] = [0.0, 0.0, 1.2]
    msg = _err(d)
    assert "connections[0].p_n: not on the unit sphere" in msg and "1.2" in msg


def test_unknown_ids_named() -> None:
    d = _doc("triangle")
    d["connections"][3]["node"] = 9
    assert "connections[3].node: unknown node id 9" in _err(d)
    d = _doc("triangle")
    d["connections"][0]["strut"] = 42
    assert "connections[0].strut: unknown strut id 42" in _err(d)
    d = _doc("triangle")
    d["motions"][0]["strut"] = 7
    assert "motions[0].strut: unknown strut id 7" in _err(d)
    d = _doc("triangle")
    d["nodes"][2]["id"] = 1
    assert "nodes[2].id: node id 1 used twice" in _err(d)


@pytest.mark.parametrize(
    ("edit", "expect"),
    [
        (lambda d: d["nodes"][2].update(position=[0.0985, 0.0, 0.5]), "connections[3].node"),
        (lambda d: d["connections"][1].update(heading_deg=5.0), "connections[1].heading_deg"),
        (lambda d: d["connections"][2].update(side="top"), "connections[2].side: must be"),
        (lambda d: d["connections"][2].update(p_n=[1.0, 0.0, 0.0]), "connections[2].p_n: points"),
        (lambda d: d["struts"][0].update(magnet_height=[0.02, 0.0]), "struts[0].magnet_height[0]"),
        (lambda d: d["struts"][0].update(magnet_height=[0.009, 0.0]), "it would detach"),
        (lambda d: d["nodes"][0].update(fixed="yes"), "nodes[0].fixed: must be true or false"),
        (lambda d: d["nodes"][0].pop("position"), "nodes[0].position: missing"),
        (lambda d: d["nodes"][0].update(position=[0, 0]), "nodes[0].position: must be a list"),
        (lambda d: d["motions"][0].update(dwell_s=-1), "motions[0].dwell_s: must be positive"),
        (lambda d: d["motions"][0]["waypoints"].__setitem__(2, [0, 0, 3]), "waypoints[2]"),
        (lambda d: d["struts"][1].update(position=[0, 0, 0]), "struts[1].position"),
        (lambda d: d.pop("description"), "description: missing"),
    ],
)
def test_validation_messages_name_the_field(edit: Any, expect: str) -> None:
    d = _doc("triangle")
    edit(d)
    assert expect in _err(d)


def test_motion_of_a_free_connector_rejected() -> None:
    d = _doc("single-strut")
    d["motions"][0]["side"] = "upper"
    assert "motions[0].side: strut 1 upper is not attached" in _err(d)
    d = _doc("single-strut")
    d["motions"][0]["waypoints"] = [[0.0, 0.0, 1.0]]
    assert "motions[0]: give exactly one of waypoints, helix, circle" in _err(d)


def test_one_sided_connection_needs_p_n_and_clearance() -> None:
    d = _doc("five-struts")
    d["connections"][1].pop("polar_deg")
    assert "connections[1].polar_deg: missing" in _err(d)
    d = _doc("five-struts")
    del d["connections"][1]["polar_deg"], d["connections"][1]["azimuth_deg"]
    assert "connections[1].p_n: missing" in _err(d)
    d = _doc("five-struts")
    d["connections"][2]["polar_deg"] = 20.0  # 20° from the centre strut: too close
    sc = parse_scenario(d, "bad.toml")
    with pytest.raises(ConfigError, match=r"connections\[2\] \(strut 3 lower\).*minimum 55"):
        sc.build_world()


def test_heading_on_the_upper_side_places_the_strut() -> None:
    d = _doc("triangle")
    del d["connections"][2]["heading_deg"]  # strut 2 lower
    d["connections"][3]["heading_deg"] = 25.0  # strut 2 upper, on node 3
    w = parse_scenario(d, "ok.toml").build_world()
    assert w.heading(2, Side.UPPER) == pytest.approx(math.radians(25.0), abs=1e-9)
    np.testing.assert_allclose(w.p_n(2, Side.UPPER), [-0.5, 0.0, -math.sqrt(3) / 2], atol=1e-9)


def test_load_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"no such shipped scenario or file.*shipped: .*fig9"):
        load_scenario("nope")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(ConfigError, match=r"bad\.toml: not valid TOML"):
        load_scenario(bad)
    good = tmp_path / "mine.toml"
    good.write_text(resources.files("freesn_sim").joinpath("scenarios/triangle.toml").read_text())
    assert load_scenario(good).name == "triangle"


def test_strut_with_no_connection_needs_a_pose() -> None:
    d = _doc("single-strut")
    d["struts"].append({"id": 2})
    assert "struts[1]: strut 2 has no connection" in _err(d)
    d["struts"][1].update(position=[0.3, 0.0, 0.3], orientation_deg=[0.0, 90.0, 0.0])
    w = parse_scenario(d, "ok.toml").build_world()
    np.testing.assert_allclose(w.strut_position(2), [0.3, 0.0, 0.3])
    np.testing.assert_allclose(
        quat.rotate(w.q_w_s(2), [0.0, 0.0, 1.0]), [1.0, 0.0, 0.0], atol=1e-12
    )
    assert w.connection(2, Side.LOWER) is None


def test_rotated_node_connections_follow_the_geometry() -> None:
    d = _doc("triangle")
    d["nodes"][2]["orientation_deg"] = [30.0, 10.0, -20.0]  # the top node, ZYX
    w = parse_scenario(d, "ok.toml").build_world()
    r = w.r_w_n(3)
    np.testing.assert_allclose(
        quat.euler_zyx(w.q_w_n(3)), np.radians([30.0, 10.0, -20.0]), atol=1e-12
    )
    for s, other in ((2, 1), (3, 2)):
        u = w.node_position(other) - w.node_position(3)
        np.testing.assert_allclose(r @ w.p_n(s, Side.UPPER), u / np.linalg.norm(u), atol=1e-9)
    # H frame: yaw of the node, so the node's orientation in H has no yaw left
    assert w.psi_h(3) == pytest.approx(math.radians(30.0))
    assert quat.euler_zyx(w.q_h_n(3))[0] == pytest.approx(0.0, abs=1e-12)


def test_world_api_rejects_unknown_ids() -> None:
    w = load_scenario("triangle").build_world()
    with pytest.raises(ValueError, match="unknown node id 9"):
        w.node_position(9)
    with pytest.raises(ValueError, match="unknown strut id 9"):
        w.set_wheel_speeds(9, Side.LOWER, 0.0, 0.0)
    with pytest.raises(ValueError, match="kind must be"):
        w.set_fixed("wheel", 1, True)


def test_motion_kinds_validated() -> None:
    d = _doc("reconfigure")
    sc = parse_scenario(d, "reconfigure.toml")
    assert [m.kind for m in sc.motions] == ["magnet", "vehicle", "magnet", "remove", "replace"]
    assert sc.motions[1].toward_node == 4 and sc.motions[1].waypoints.shape == (0, 3)
    assert sc.motions[0].height_m == pytest.approx(0.009) and sc.motions[2].wait_s == 5.0
    bad = _doc("reconfigure")
    bad["motions"][0]["kind"] = "teleport"
    assert "motions[0].kind: must be one of" in _err(bad)
    bad = _doc("reconfigure")
    bad["motions"][0]["height_m"] = 0.02
    assert "motions[0].height_m: 0.02 m outside the Table I range" in _err(bad)
    bad = _doc("reconfigure")
    bad["motions"][1]["toward_node"] = 1
    assert "motions[1].toward_node: 1: must be another node" in _err(bad)
    bad = _doc("reconfigure")
    bad["motions"][3]["side"] = "lower"
    assert "motions[3].side: unknown key" in _err(bad)
    bad = _doc("reconfigure")
    del bad["motions"][0]["height_m"]
    assert "motions[0].height_m: missing" in _err(bad)
