"""Spherical grid (Sec. III-A): counts, areas (Eq. 2), SAC (Eq. 1, 3-5), point location."""

from __future__ import annotations

import numpy as np
import pytest

from freesn_agent.grid import CENTRE, CORNER, grid, spherical_area
from tests.helpers import random_unit


def lhuilier_area(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Independent spherical excess from side lengths (L'Huilier's theorem)."""

    def side(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        return np.arctan2(np.linalg.norm(np.cross(u, v), axis=-1), np.sum(u * v, axis=-1))

    x, y, z = side(b, c), side(c, a), side(a, b)
    s = 0.5 * (x + y + z)
    t = np.tan(s / 2) * np.tan((s - x) / 2) * np.tan((s - y) / 2) * np.tan((s - z) / 2)
    return 4.0 * np.arctan(np.sqrt(t))


def test_counts_and_euler() -> None:
    g = grid()
    assert g.sites.shape == (42, 3)
    assert g.triangles.shape == (80, 3)
    assert g.edges.shape == (120, 2)
    assert g.n_sites - len(g.edges) + g.n_triangles == 2
    np.testing.assert_allclose(np.linalg.norm(g.sites, axis=1), 1.0, atol=1e-15)
    assert np.sum(g.types == CORNER) == 60 and np.sum(g.types == CENTRE) == 20


def test_areas_sum_to_4pi_and_match_lhuilier() -> None:
    g = grid()
    assert abs(g.areas.sum() - 4 * np.pi) < 1e-12
    assert np.all(g.areas > 0)  # counter-clockwise from outside
    v = g.vertex_positions
    np.testing.assert_allclose(g.areas, lhuilier_area(v[:, 0], v[:, 1], v[:, 2]), atol=1e-12)
    # two base types, each congruent within its type
    for t in (CORNER, CENTRE):
        a = g.areas[g.types == t]
        assert np.ptp(a) < 1e-12


def test_eq2_matches_lhuilier_on_random_triangles(rng: np.random.Generator) -> None:
    # random small-to-medium triangles, oriented counter-clockwise
    a = random_unit(rng, 5000)
    b = a + 0.6 * rng.standard_normal((5000, 3))
    c = a + 0.6 * rng.standard_normal((5000, 3))
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    flip = np.sum(a * np.cross(b, c), axis=1) < 0
    b[flip], c[flip] = c[flip].copy(), b[flip].copy()
    np.testing.assert_allclose(spherical_area(a, b, c), lhuilier_area(a, b, c), atol=1e-12)


def test_adjacency() -> None:
    g = grid()
    e = g.edge_adjacency_matrix()
    assert np.array_equal(e, e.T) and np.all(e.sum(1) == 3) and np.all(np.diag(e) == 0)
    v = g.vertex_adjacency_matrix()
    assert np.array_equal(v, v.T) and np.all(v >= e)
    for k in range(80):
        for nb in g.adjacency_edge[k]:
            assert len(set(g.triangles[k]) & set(g.triangles[nb])) == 2
        for nb in g.adjacency_vertex[k]:
            assert len(set(g.triangles[k]) & set(g.triangles[nb])) >= 1
    # a corner triangle touches a 5-valent vertex, a centre triangle only 6-valent ones
    assert {len(a) for k, a in enumerate(g.adjacency_vertex) if g.types[k] == CENTRE} == {12}


def test_sac_round_trip_and_properties(rng: np.random.Generator) -> None:
    g = grid()
    p = random_unit(rng, 20_000)
    k = g.locate(p)
    mu = g.cart_to_sac(p, k)
    np.testing.assert_allclose(mu.sum(axis=1), 1.0, atol=1e-12)
    assert mu.min() >= -1e-12
    back = g.sac_to_cart(mu, k)
    err = np.arctan2(np.linalg.norm(np.cross(p, back), axis=1), np.sum(p * back, axis=1))
    assert err.max() < 1e-12


def test_sac_of_vertices_and_centroid() -> None:
    g = grid()
    k = np.arange(80)
    for v in range(3):
        mu = g.cart_to_sac(g.sites[g.triangles[:, v]], k)
        np.testing.assert_allclose(mu, np.eye(3)[np.full(80, v)], atol=1e-12)
    mu = np.full((80, 3), 1 / 3)
    p = g.sac_to_cart(mu, k)
    assert np.all(g.locate(p) == k)


def test_sac_negative_outside_triangle() -> None:
    g = grid()
    # the centroid of the neighbour across edge 0 has a negative first SAC in triangle 0
    nb = g.adjacency_edge[0, 0]
    c = g.sites[g.triangles[nb]].sum(0)
    c /= np.linalg.norm(c)
    mu = g.cart_to_sac(c, 0)
    assert mu[0] < 0 and abs(mu.sum() - 1) < 1e-12


def test_locate_exactly_one_and_deterministic_on_borders(rng: np.random.Generator) -> None:
    g = grid()
    p = random_unit(rng, 10_000)
    k = g.locate(p)
    inside = np.einsum("nc,nec->ne", p, g.edge_normals[k]) >= -1e-15
    assert inside.all()
    # interior points are in no other triangle
    margins = np.einsum("nc,kec->nke", p, g.edge_normals).min(-1)
    assert np.all((margins > 1e-12).sum(1) <= 1)
    # border points (edge midpoints of grid edges, the sites themselves) get the same answer twice
    a, b = g.sites[g.edges[:, 0]], g.sites[g.edges[:, 1]]
    mid = (a + b) / np.linalg.norm(a + b, axis=1, keepdims=True)
    for pts in (mid, g.sites):
        k1, k2 = g.locate(pts), g.locate(pts.copy())
        assert np.array_equal(k1, k2)
        own = np.einsum("nc,nec->ne", pts, g.edge_normals[k1]).min(1)
        assert np.all(own > -1e-12)


def test_locate_shapes() -> None:
    g = grid()
    p = np.tile(g.sites[:4], (2, 1, 1))
    assert g.locate(p).shape == (2, 4)
    assert g.locate(g.sites[0]).shape == ()


def test_digest_stable() -> None:
    assert grid().digest() == grid().digest()
    assert len(grid().digest()) == 16


@pytest.mark.parametrize("k", [0, 61, 79])
def test_sac_to_cart_inverts_noisy_sac_onto_sphere(k: int) -> None:
    g = grid()
    p = g.sac_to_cart(np.array([0.5, 0.3, 0.25]), k)  # does not sum to 1
    assert abs(np.linalg.norm(p) - 1) < 1e-14
