"""Spherical grid of the node's magnetometer array (paper Sec. III-A, Fig. 4a).

42 sensor *sites* — the 12 vertices of a regular icosahedron and its 30 edge midpoints, projected to
the unit sphere — split the sphere into 80 spherical triangles :math:`T_k` (each icosahedron face
into four), with 120 edges.  Positions are unit vectors in the node frame ``N_i``.

Orientation of the icosahedron in ``N_i``: site 0 at +z, site 11 at −z, the upper ring of five
vertices at latitude +atan(1/2) and longitudes 0°, 72°, …, the lower ring at −atan(1/2) and 36°,
108°, ….  Sites 12…41 are edge midpoints, edges sorted by their vertex pair.

Triangle types (the paper: "two base types", classified by symmetry):

* ``CORNER`` (type 0, 60 triangles): one icosahedron vertex and two edge midpoints.  Isosceles;
  its symmetry group is the mirror through the icosahedron vertex.
* ``CENTRE`` (type 1, 20 triangles): three edge midpoints, the middle of an icosahedron face.
  Equilateral, with the face's 3-fold symmetry.

The two differ in area (CENTRE 0.1799 sr, CORNER 0.1495 sr) and in sensor geometry (a CORNER
triangle has one 5-valent vertex), which is why the localizer gets the type as a one-hot feature.

Triangle vertices are ordered counter-clockwise seen from outside (``p1·(p2×p3) > 0``); for a
CORNER triangle the icosahedron vertex comes first.

Everything is vectorised: points ``(..., 3)``, SAC ``(..., 3)``, triangle indices ``(...)``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import cache
from typing import Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

CORNER: Final = 0
CENTRE: Final = 1
N_TYPES: Final = 2
GRID_VERSION: Final = "icosa42-80-v1"


def spherical_area(p1: ArrayLike, p2: ArrayLike, p3: ArrayLike) -> F64:
    """Signed area (sr) of spherical triangles with unit-vector vertices ``(..., 3)`` — Eq. 2.

    ``2·atan(p1·(p2×p3) / (1 + p1·p2 + p2·p3 + p3·p1))``, written with ``atan2`` so that it stays
    right for triangles up to a hemisphere.  Positive for counter-clockwise vertices.
    """
    a = np.asarray(p1, dtype=np.float64)
    b = np.asarray(p2, dtype=np.float64)
    c = np.asarray(p3, dtype=np.float64)
    num = np.sum(a * np.cross(b, c), axis=-1)
    den = 1.0 + np.sum(a * b, axis=-1) + np.sum(b * c, axis=-1) + np.sum(c * a, axis=-1)
    out: F64 = 2.0 * np.arctan2(num, den)
    return out


@dataclass(frozen=True, eq=False)
class SphericalGrid:
    """The 42-site / 80-triangle grid.  Build it with :func:`grid` (cached)."""

    sites: F64  # (42, 3) unit vectors, node frame
    triangles: I64  # (80, 3) site indices, counter-clockwise from outside
    types: I64  # (80,) CORNER or CENTRE
    edges: I64  # (120, 2) site index pairs, i < j, sorted
    areas: F64  # (80,) A_k (sr), Eq. 2
    edge_normals: F64  # (80, 3, 3) unit normals of the great circles p2×p3, p3×p1, p1×p2
    adjacency_edge: I64  # (80, 3): triangle across the edge opposite vertex v
    adjacency_vertex: tuple[tuple[int, ...], ...]  # per triangle: all others sharing a vertex

    @property
    def n_sites(self) -> int:
        return int(self.sites.shape[0])

    @property
    def n_triangles(self) -> int:
        return int(self.triangles.shape[0])

    @property
    def one_hot_types(self) -> F64:
        """``(80, N_TYPES)`` one-hot triangle types (localizer features, Fig. 5a)."""
        out: F64 = np.eye(N_TYPES)[self.types]
        return out

    @property
    def vertex_positions(self) -> F64:
        """``(80, 3, 3)``: the unit vectors p_k1, p_k2, p_k3 of each triangle."""
        out: F64 = self.sites[self.triangles]
        return out

    def edge_adjacency_matrix(self) -> F64:
        """``(80, 80)`` symmetric 0/1 matrix of triangles sharing an edge."""
        a = np.zeros((self.n_triangles, self.n_triangles))
        rows = np.repeat(np.arange(self.n_triangles), 3)
        a[rows, self.adjacency_edge.ravel()] = 1.0
        return a

    def vertex_adjacency_matrix(self) -> F64:
        """``(80, 80)`` symmetric 0/1 matrix of triangles sharing at least one vertex."""
        a = np.zeros((self.n_triangles, self.n_triangles))
        for k, nb in enumerate(self.adjacency_vertex):
            a[k, list(nb)] = 1.0
        return a

    def digest(self) -> str:
        """Short hash of the geometry: models record it and refuse a different grid."""
        h = hashlib.sha256()
        h.update(GRID_VERSION.encode())
        h.update(np.round(self.sites, 12).tobytes())
        h.update(self.triangles.astype(np.int64).tobytes())
        h.update(self.types.astype(np.int64).tobytes())
        return h.hexdigest()[:16]

    # ------------------------------------------------------------------ SAC (Eq. 1, 3–5)

    def cart_to_sac(self, p: ArrayLike, k: ArrayLike) -> F64:
        """SAC μ_k ``(..., 3)`` of unit vectors ``p`` ``(..., 3)`` w.r.t. triangles ``k`` — Eq. 1.

        μ_k = [A_k1, A_k2, A_k3] / A_k with A_k1 = area(p, p_k2, p_k3) etc. (Eq. 2).  The
        components sum to 1; all are ≥ 0 iff ``p`` lies inside T_k.
        """
        p = np.asarray(p, dtype=np.float64)
        v = self.sites[self.triangles[np.asarray(k)]]  # (..., 3 vertices, 3)
        v1, v2, v3 = v[..., 0, :], v[..., 1, :], v[..., 2, :]
        a1 = spherical_area(p, v2, v3)
        a2 = spherical_area(p, v3, v1)
        a3 = spherical_area(p, v1, v2)
        sub = np.stack([a1, a2, a3], axis=-1)
        out: F64 = sub / np.sum(sub, axis=-1, keepdims=True)
        return out

    def sac_to_cart(self, mu: ArrayLike, k: ArrayLike) -> F64:
        """Unit vectors ``(..., 3)`` from SAC ``mu`` ``(..., 3)`` in triangles ``k`` — Eq. 3–5.

        Solves D p = b with D = [p2×p3; p3×p1; p1×p2] − tan(A_k μ/2)·1ᵀ ∘ [p2+p3; p3+p1; p1+p2]
        and b = tan(A_k μ/2) ∘ [1+p2·p3; 1+p3·p1; 1+p1·p2], then renormalises (μ from a network
        need not sum to 1 exactly; renormalising projects the solution back onto the sphere).
        """
        mu = np.asarray(mu, dtype=np.float64)
        k = np.asarray(k)
        v = self.sites[self.triangles[k]]
        v1, v2, v3 = v[..., 0, :], v[..., 1, :], v[..., 2, :]
        crosses = np.stack([np.cross(v2, v3), np.cross(v3, v1), np.cross(v1, v2)], axis=-2)
        sums = np.stack([v2 + v3, v3 + v1, v1 + v2], axis=-2)
        dots = 1.0 + np.stack(
            [np.sum(v2 * v3, -1), np.sum(v3 * v1, -1), np.sum(v1 * v2, -1)], axis=-1
        )
        t = np.tan(0.5 * self.areas[k][..., None] * mu)  # (..., 3)
        d = crosses - t[..., :, None] * sums  # (..., 3, 3)
        b = t * dots
        p = np.linalg.solve(d, b[..., None])[..., 0]
        out: F64 = p / np.linalg.norm(p, axis=-1, keepdims=True)
        return out

    # ------------------------------------------------------------------ point location

    def locate(self, p: ArrayLike) -> I64:
        """Index ``(...)`` of the triangle holding each unit vector ``p`` ``(..., 3)``.

        A point is inside T_k when it is on the inner side of the three great circles bounding
        it.  Each point is assigned to the triangle with the largest minimum margin
        (``min_e p·n_e``, the sine of the angular distance to the nearest edge), so every point
        gets exactly one triangle; on a border the margins tie at 0 and the lower index wins
        (``argmax`` takes the first maximum), which is deterministic.
        """
        p = np.asarray(p, dtype=np.float64)
        flat = p.reshape(-1, 3)
        margins = np.einsum("nc,kec->nke", flat, self.edge_normals).min(axis=-1)  # (n, 80)
        k: I64 = np.argmax(margins, axis=-1).astype(np.int64)
        return k.reshape(p.shape[:-1])


_SITE_WEIGHTS = np.left_shift(np.int64(1), np.arange(42, dtype=np.int64))  # 2^m, m = 0 … 41


def site_bits(mask: NDArray[np.bool_]) -> int:
    """The 42-site mask ``(42,)`` bool as an integer with bit ``m`` set where ``mask[m]`` (the
    reports' ``sensor_ok``): one dot product, no loop over the sites."""
    return int(np.asarray(mask, dtype=np.int64) @ _SITE_WEIGHTS)


def _icosahedron() -> F64:
    lat = np.arctan(0.5)
    verts = [np.array([0.0, 0.0, 1.0])]
    for i in range(5):
        lon = np.deg2rad(72.0 * i)
        verts.append(np.array([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)]))
    for i in range(5):
        lon = np.deg2rad(36.0 + 72.0 * i)
        verts.append(np.array([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), -np.sin(lat)]))
    verts.append(np.array([0.0, 0.0, -1.0]))
    return np.array(verts)


@cache
def grid() -> SphericalGrid:
    """Build (once) and return the 42-site / 80-triangle grid."""
    ico = _icosahedron()
    n = len(ico)
    d = np.linalg.norm(ico[:, None] - ico[None], axis=-1)
    edge_len = np.min(d[d > 1e-9])
    is_edge = np.abs(d - edge_len) < 1e-9
    ico_edges = [(i, j) for i in range(n) for j in range(i + 1, n) if is_edge[i, j]]
    faces = []
    for i in range(n):
        for j in range(i + 1, n):
            for k in range(j + 1, n):
                if is_edge[i, j] and is_edge[j, k] and is_edge[i, k]:
                    a, b, c = i, j, k
                    if np.dot(ico[a], np.cross(ico[b], ico[c])) < 0:
                        b, c = c, b
                    faces.append((a, b, c))
    assert len(ico_edges) == 30 and len(faces) == 20
    mid_index = {e: n + i for i, e in enumerate(ico_edges)}
    mids = np.array([ico[i] + ico[j] for i, j in ico_edges])
    mids /= np.linalg.norm(mids, axis=-1, keepdims=True)
    sites = np.vstack([ico, mids])

    def m(i: int, j: int) -> int:
        return mid_index[(min(i, j), max(i, j))]

    tris: list[tuple[int, int, int]] = []
    types: list[int] = []
    for a, b, c in faces:
        mab, mbc, mca = m(a, b), m(b, c), m(c, a)
        tris += [(a, mab, mca), (b, mbc, mab), (c, mca, mbc)]
        types += [CORNER] * 3
    for a, b, c in faces:
        tris.append((m(a, b), m(b, c), m(c, a)))
        types.append(CENTRE)
    triangles = np.array(tris, dtype=np.int64)
    v = sites[triangles]
    areas = spherical_area(v[:, 0], v[:, 1], v[:, 2])
    normals = np.stack(
        [np.cross(v[:, 1], v[:, 2]), np.cross(v[:, 2], v[:, 0]), np.cross(v[:, 0], v[:, 1])],
        axis=1,
    )
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)

    edge_owner: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for k, t in enumerate(tris):
        for vtx in range(3):
            i, j = t[(vtx + 1) % 3], t[(vtx + 2) % 3]  # edge opposite vertex vtx
            edge_owner.setdefault((min(i, j), max(i, j)), []).append((k, vtx))
    adj = np.full((len(tris), 3), -1, dtype=np.int64)
    for owners in edge_owner.values():
        assert len(owners) == 2
        (k1, v1), (k2, v2) = owners
        adj[k1, v1] = k2
        adj[k2, v2] = k1
    by_site: dict[int, set[int]] = {}
    for k, t in enumerate(tris):
        for s in t:
            by_site.setdefault(s, set()).add(k)
    adj_v = tuple(
        tuple(sorted(set().union(*(by_site[s] for s in t)) - {k})) for k, t in enumerate(tris)
    )
    edges = np.array(sorted(edge_owner), dtype=np.int64)
    return SphericalGrid(
        sites=sites,
        triangles=triangles,
        types=np.array(types, dtype=np.int64),
        edges=edges,
        areas=areas,
        edge_normals=normals,
        adjacency_edge=adj,
        adjacency_vertex=adj_v,
    )
