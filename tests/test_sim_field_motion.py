"""The pose field model (freesn_sim.posefield): any connector pose from per-connector tables.

Tables here are coarse (l_max 64, 9 gap nodes, 2°/6° × 4° angles; ≈ 2 s per connector) and the
disk cache is off.  The direct model at l_max 64 has its own discretisation error near contact
(it depends on the computation frame: up to 5 % at contact, PHYSICS.md), so random poses are
compared from a 1.5 mm gap up, and contact is compared for an array at the pole of the direct
model's computation frame, where both discretise alike.  Tolerance: the model's target, per
sensor max(1 % of |B|, 2 LSB of the MLX90393 at GAIN_SEL 0, RES 1).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from freesn_agent.frames import heading_of
from freesn_agent.grid import grid
from freesn_agent.ids import Side
from freesn_agent.quat import from_axis_angle, to_matrix
from freesn_sim.field import R_N_C, ArrayPose, NodeFieldModel
from freesn_sim.posefield import PoseFieldModel
from freesn_sim.response import (
    ConnectorResponse,
    MotionGrid,
    TableGrid,
    connector_key,
    connector_response,
    saturation_fraction,
)
from freesn_sim.sensors import mlx_lsb
from freesn_sim.shell import ShellModel, ShellParams
from freesn_sim.variation import StrutVariation

GAPS = ((0.001, 0.0005), (0.003, 0.001), (0.011, 0.002))
COARSE = MotionGrid(
    field=TableGrid(dtheta_fine=2.0, dtheta_coarse=6.0, dphi=4.0, gap_segments=GAPS),
    load=TableGrid(dtheta_fine=3.0, dtheta_coarse=3.0, dphi=6.0, gap_segments=GAPS),
    interaction=TableGrid(dtheta_fine=3.0, dtheta_coarse=6.0, dphi=6.0, gap_segments=GAPS),
)
SHELL = ShellModel(ShellParams(l_max=64))
VAR1, VAR2 = StrutVariation.draw(1, 0), StrutVariation.draw(2, 0)
LSB2 = 2.0 * mlx_lsb(0, 1)[0]  # 3.0 µT


def ratio(model: np.ndarray, direct: np.ndarray) -> np.ndarray:
    """Per-sensor error over the target max(1 % of |B|, 2 LSB)."""
    e = np.linalg.norm(model - direct, axis=1)
    out: np.ndarray = e / np.maximum(0.01 * np.linalg.norm(direct, axis=1), LSB2)
    return out


pytestmark = pytest.mark.usefixtures("no_disk_cache")


@pytest.fixture(scope="module")
def model() -> PoseFieldModel:
    m = PoseFieldModel(shell=SHELL, mgrid=COARSE)
    m.prepare([(VAR1, Side.LOWER), (VAR2, Side.UPPER)])
    return m


@pytest.fixture(scope="module")
def direct() -> NodeFieldModel:
    return NodeFieldModel(shell=SHELL)


def _random_pose(rng: np.random.Generator, h: float, var: StrutVariation, side: Side) -> ArrayPose:
    p = rng.standard_normal(3)
    return ArrayPose(p / np.linalg.norm(p), float(rng.uniform(-math.pi, math.pi)), h, var, side)


def test_matches_direct_model_at_random_poses(
    model: PoseFieldModel, direct: NodeFieldModel
) -> None:
    rng = np.random.default_rng(11)
    for h in (0.002, 0.0035, 0.005, 0.008):
        pose = _random_pose(rng, h, VAR1, Side.LOWER)
        R = np.linalg.qr(rng.standard_normal((3, 3)))[0]
        r = ratio(model.field_at_sensors([pose], R), direct.field_at_sensors([pose], R))
        assert r.max() < 1.0, (h, r.max())  # measured 0.05-0.48


def test_matches_direct_model_at_contact_in_a_common_frame(
    model: PoseFieldModel, direct: NodeFieldModel
) -> None:
    p = R_N_C[:, 2]
    hd = float(heading_of(p, R_N_C[:, 0]))
    for h in (-0.004, 0.0, 0.0007, 0.0013, 0.0025):  # gaps 0 (touching) … 2 mm
        pose = ArrayPose(p, hd, h, VAR1, Side.LOWER)
        r = ratio(model.field_at_sensors([pose]), direct.field_at_sensors([pose]))
        assert r.max() < 0.7, (h, r.max())  # measured ≤ 0.25


def test_interaction_through_the_saturation(model: PoseFieldModel, direct: NodeFieldModel) -> None:
    """Two arrays 55° apart at contact: the field is not the sum of the single-array fields;
    the model's first-order interaction reproduces the difference."""
    rng = np.random.default_rng(1)
    Rb = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    a = math.radians(55.0)
    A = ArrayPose(Rb @ [0.0, 0.0, 1.0], 0.0, 0.0, VAR1, Side.LOWER)
    B = ArrayPose(Rb @ [math.sin(a), 0.0, math.cos(a)], 1.5708, 0.0, VAR2, Side.UPPER)

    def interaction(m: PoseFieldModel | NodeFieldModel) -> np.ndarray:
        out: np.ndarray = (
            m.field_at_sensors([A, B]) - m.field_at_sensors([A]) - m.field_at_sensors([B])
        )
        return out

    want, got = interaction(direct), interaction(model)
    big = float(np.linalg.norm(want, axis=1).max())
    assert big > 15e-6  # ≈ 27 µT: beyond 2 LSB, and beyond 1 % of the field at some sensor
    assert float(np.linalg.norm(got - want, axis=1).max()) < 0.25 * big  # measured 0.06
    model.interaction = False
    try:  # superposition only: what is left is the earth's field, counted once, minus twice
        earth = SHELL.T[1] * model.earth_field_n(None)
        assert np.allclose(interaction(model), -earth, rtol=0.0, atol=1e-12)
    finally:
        model.interaction = True


def test_rotation_equivariance(model: PoseFieldModel) -> None:
    """Rotating the node's whole configuration by an icosahedral rotation Q (which maps the 42
    sensor sites onto each other) rotates the field: B'(Q s) = Q B(s)."""
    sites = grid().sites
    Q = to_matrix(from_axis_angle(sites[0], 2.0 * math.pi / 5.0))
    qs = sites @ Q.T
    perm = np.argmax(qs @ sites.T, axis=1)  # site i goes to site perm[i]
    assert np.allclose(sites[perm], qs, atol=1e-9)
    rng = np.random.default_rng(5)
    poses = [
        ArrayPose(sites[3], 0.4, 0.0, VAR1, Side.LOWER),
        ArrayPose(sites[20], -2.0, 0.003, VAR2, Side.UPPER),
    ]
    R_w_n = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    rot = []
    for pz in poses:
        Rv = Q @ pz.R_n_v()
        rot.append(ArrayPose(Rv[:, 2], float(heading_of(Rv[:, 2], Rv[:, 0])), pz.magnet_height,
                             pz.variation, pz.side))  # fmt: skip
    b = model.field_at_sensors(poses, R_w_n)
    b_rot = model.field_at_sensors(rot, R_w_n @ Q.T)  # the earth's field turns with the node
    assert np.allclose(b_rot[perm], b @ Q.T, rtol=0.0, atol=1e-9)  # float32 tables: ≈ 1e-10
    assert float(np.abs(b).max()) > 1e-2  # a real field, not zeros


def test_moving_connector_is_continuous_without_rebuild(model: PoseFieldModel) -> None:
    """A connector driving 30° along a great circle while turning and lifting its magnets from
    1 mm to 6 mm: the field changes smoothly (no jumps at table cells), no table is built.
    (Below contact the true field has a kink: it stops changing once the magnets touch.)"""
    n0 = model.n_connectors
    t = np.linspace(0.0, 1.0, 301)
    ang = math.radians(30.0) * t
    u0 = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    e = np.cross(u0, [1.0, 0.0, 0.0])
    e /= np.linalg.norm(e)
    path = np.cos(ang)[:, None] * u0 + np.sin(ang)[:, None] * e
    nodes = [[ArrayPose(p, 0.7 + 0.5 * k, 0.001 + 0.005 * k, VAR1, Side.LOWER)]
             for p, k in zip(path, t, strict=True)]  # fmt: skip
    b = model.field_at_sensors_many(nodes)
    assert model.n_connectors == n0
    d1 = np.abs(np.diff(b, axis=0)).max(axis=(1, 2))
    d2 = np.abs(np.diff(b, n=2, axis=0)).max(axis=(1, 2))
    assert float(d1.max()) < 0.05 * float(np.abs(b).max())  # 0.1° steps: ≤ 5 % of the field
    assert float(d2.max()) < 0.25 * float(d1.max())  # no kinks: second differences small
    one = np.stack([model.field_at_sensors(nodes[k]) for k in (0, 150, 300)])
    assert np.allclose(one, b[[0, 150, 300]], rtol=0.0, atol=1e-12)  # batch = one at a time


def test_swarm_field_at_5mm_lift_matches_direct(direct: NodeFieldModel) -> None:
    """The fake swarm's field tables at a 5 mm lift (the old tables extrapolated linearly from
    the 0.35 mm identification swing: 22 mT where the field is 2.3 mT)."""
    from freesn_sim.scenario import load_scenario
    from freesn_sim.swarm.fields import FieldTables

    w = load_scenario("single-strut").build_world(seed=0)
    node = w.node_ids[0]
    (sid, side), *_ = w.connectors_on(node)
    h0 = w.magnet_height(sid, side)
    ft = FieldTables(w, l_max=64, mgrid=COARSE)
    b0 = ft.field_n(node)
    assert ft.field_n(node) is not b0 and np.array_equal(ft.field_n(node), b0)  # the memo
    w.set_magnet_height(sid, side, h0 + 0.005)
    for _ in range(400):  # the lifter runs at 0.87 mm/s
        w.step(0.02)
    assert w.magnet_height(sid, side) == pytest.approx(h0 + 0.005, abs=1e-6)
    b = ft.field_n(node)
    ref = direct.field_at_sensors(w.arrays(node), w.r_w_n(node))
    assert ratio(b, ref).max() < 1.0
    assert float(np.linalg.norm(b0, axis=1).max()) > 3.0 * float(np.linalg.norm(b, axis=1).max())


def test_free_space_earth_and_beyond_the_tables() -> None:
    """Free space: the tables are magpylib's field; the earth's field passes the shell with T_1;
    an array beyond the tables' 11 mm goes to the direct model."""
    rng = np.random.default_rng(4)
    be = (1e-5, 2e-5, -3e-5)
    fast = PoseFieldModel(shell=False, earth_field_w=be, mgrid=COARSE)
    slow = NodeFieldModel(shell=False, earth_field_w=be)
    R = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    poses = [
        ArrayPose(grid().sites[3], 0.4, 0.001, VAR1, Side.LOWER),
        ArrayPose(grid().sites[20], -2.0, 0.003, VAR1, Side.UPPER),
        ArrayPose(grid().sites[30], 1.0, 0.02, VAR1, Side.UPPER),  # beyond the tables: direct
    ]
    a, b = fast.field_at_sensors(poses, R), slow.field_at_sensors(poses, R)
    assert np.max(np.abs(a - b)) < 5e-3 * np.max(np.abs(b))
    fs = PoseFieldModel(shell=SHELL, earth_field_w=be, mgrid=COARSE)
    ds = NodeFieldModel(shell=SHELL, earth_field_w=be)
    assert np.allclose(fs.field_at_sensors([], R), ds.field_at_sensors([], R), atol=1e-11)
    many = fs.field_at_sensors_many([[], []], [R, np.eye(3)])
    assert np.allclose(many[1], fs.field_at_sensors([], None), atol=0.0)


def test_kernels_reproduce_the_shell_model() -> None:
    """The tables' saturation kernel is the shell model's: -s(D)·d analysed equals
    ShellModel.correction_coefficients."""
    sh = ShellModel(ShellParams(l_max=32))
    sp, nrm = sh.surface_points(None)
    from freesn_sim.field import free_field

    pose = ArrayPose(np.array([0.0, 0.0, 1.0]), 0.3, 0.0, VAR1, Side.LOWER)
    br = np.sum(free_field([pose], sp) * nrm, axis=-1).reshape(sh.unit_grid.shape[:2])
    c = sh.analyse(br)
    d = br - sh.synthesise_grid(c * sh.T[:, None])
    s, _ = saturation_fraction(sh.synthesise_grid(c * (sh.alpha - sh.T)[:, None]) / sh.capacity)
    mine = sh.analyse(-s * d)
    mine[..., 0, :] = 0.0
    assert np.allclose(mine, sh.correction_coefficients(br), rtol=0.0, atol=1e-12)
    x = np.array([-3.0, -0.5, -1e-5, 0.0, 2e-5, 0.7, 4.0])
    h = 1e-6
    num = (saturation_fraction(x + h)[0] - saturation_fraction(x - h)[0]) / (2 * h)
    assert np.allclose(saturation_fraction(x)[1], num, atol=1e-6)


def test_connector_cache_on_disk(tmp_path: Path) -> None:
    g2 = ((0.011, 0.0055),)
    tiny = MotionGrid(
        field=TableGrid(dtheta_fine=6.0, dtheta_coarse=12.0, dphi=12.0, gap_segments=g2),
        load=TableGrid(dtheta_fine=12.0, dtheta_coarse=12.0, dphi=12.0, gap_segments=g2),
        interaction=TableGrid(dtheta_fine=12.0, dtheta_coarse=12.0, dphi=12.0, gap_segments=g2),
    )
    sh = ShellModel(ShellParams(l_max=16))
    a = connector_response(VAR1, Side.LOWER, sh, mgrid=tiny, cache_dir=tmp_path)
    files = list(tmp_path.glob("connector-*.npz"))
    assert len(files) == 1
    b = connector_response(VAR1, Side.LOWER, sh, mgrid=tiny, cache_dir=tmp_path)  # read back
    for k in ("field", "load", "inter", "proj"):
        assert np.array_equal(getattr(a, k), getattr(b, k))
    c = ConnectorResponse.build(VAR1, Side.LOWER, sh, mgrid=tiny)
    assert np.array_equal(a.field, c.field) and np.array_equal(a.inter, c.inter)
    keys = {
        connector_key(VAR1, Side.LOWER, sh, mgrid=tiny),
        connector_key(VAR1, Side.UPPER, sh, mgrid=tiny),
        connector_key(VAR2, Side.LOWER, sh, mgrid=tiny),
        connector_key(VAR1, Side.LOWER, ShellModel(ShellParams(l_max=17)), mgrid=tiny),
        connector_key(VAR1, Side.LOWER, None, mgrid=tiny),
    }
    assert len(keys) == 5
