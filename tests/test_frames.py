"""Sensor and vertex frames (Fig. 4b) and the install table."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from freesn_agent.frames import build_frames, frames, load_install_table
from freesn_agent.grid import grid


def test_sensor_frames_orthonormal_and_inward() -> None:
    f = frames()
    r = f.R_n_m
    np.testing.assert_allclose(
        np.einsum("mji,mjk->mik", r, r), np.broadcast_to(np.eye(3), r.shape), atol=1e-14
    )
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-14)
    np.testing.assert_allclose(r[:, :, 2], -grid().sites, atol=1e-15)  # z towards the centre


def test_install_direction_points_at_neighbour() -> None:
    g = grid()
    toward, _ = load_install_table()
    x = frames().R_n_m[:, :, 0]
    d = g.sites[toward] - g.sites
    assert np.all(np.sum(x * d, axis=1) > 0)
    assert np.allclose(np.sum(x * g.sites, axis=1), 0.0, atol=1e-15)


def test_vertex_frames_x_on_bisector_into_triangle() -> None:
    g = grid()
    f = frames()
    for k in (0, 33, 79):
        for v in range(3):
            m = g.triangles[k, v]
            r_n_p = f.R_n_m[m] @ f.R_p_m[k, v].T  # vertex frame -> node frame
            x = r_n_p[:, 0]
            others = g.sites[g.triangles[k, [(v + 1) % 3, (v + 2) % 3]]]
            t = others - np.outer(others @ g.sites[m], g.sites[m])
            t /= np.linalg.norm(t, axis=1, keepdims=True)
            # equal angle to both edges, pointing inside
            assert abs(x @ t[0] - x @ t[1]) < 1e-12 and x @ t[0] > 0
            np.testing.assert_allclose(r_n_p[:, 2], -g.sites[m], atol=1e-14)


def test_sensor_to_vertex_is_frame_independent(rng: np.random.Generator) -> None:
    """A node-frame field seen in the vertex frames does not depend on the install table."""
    g = grid()
    b_n = rng.standard_normal((5, 42, 3))
    a = frames()
    toward, _ = load_install_table()
    b = build_frames(g, toward, rng.uniform(-np.pi, np.pi, 42))
    fa = a.sensor_to_vertex(a.node_to_sensor(b_n))
    fb = b.sensor_to_vertex(b.node_to_sensor(b_n))
    np.testing.assert_allclose(fa, fb, atol=1e-12)
    assert fa.shape == (5, 80, 3, 3)


def test_bad_install_table_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "t.csv"
    p.write_text("site,toward_site,offset_deg\n0,41,0\n")
    with pytest.raises(ValueError, match="not a grid neighbour"):
        load_install_table(p)
    p.write_text("site,toward\n0,12\n")
    with pytest.raises(ValueError, match="header"):
        load_install_table(p)
    p.write_text("site,toward_site,offset_deg\n0,12,0\n")
    with pytest.raises(ValueError, match="missing sites"):
        load_install_table(p)


def test_vehicle_matrix_and_heading(rng: np.random.Generator) -> None:
    from freesn_agent.frames import heading_of, vehicle_matrix
    from tests.helpers import random_unit

    p = random_unit(rng, 500)
    p[0] = [0, 0, 1]
    p[1] = [0, 0, -1]
    h = rng.uniform(-np.pi, np.pi, 500)
    r = vehicle_matrix(p, h)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    np.testing.assert_allclose(r[..., 2], p, atol=1e-15)
    np.testing.assert_allclose(heading_of(p, r[..., 0]), h, atol=1e-12)
