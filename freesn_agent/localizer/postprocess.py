"""Post-processing of the network output (paper Sec. III-B, Fig. 5c).

The network gives, per triangle T_k, an existence probability C_k and a SAC μ_k (``(80, 4)``:
``[C, μ1, μ2, μ3]``).  A triangle is a *candidate* when ``C_k ≥ threshold`` (0.9, as the paper);
its μ_k becomes a unit vector by Eq. 3–5 (``grid().sac_to_cart``); non-maximum suppression then
keeps, greedily by descending C, only candidates at least ``min_angle`` away from every candidate
already kept — this merges the double detections a magnet array makes when its centre lies near
a triangle border.

**Deviation from the paper**: ``min_angle`` is 45°, not Sec. III-B's 55°.  55° is also the
smallest separation of two arrays on a node; two arrays near it have estimates a little less than
55° apart about half of the time, and NMS at 55° drops one — on the held-out selection struts
(``freesn_lab/localizer/nms_select.py``, shipped model) 12 of 1,500 arrays at 5 arrays per node
(F1 0.996), none at 45° (F1 1.0), with no new false detection in any case without stuck
sensors; border duplicates point at the same centre, within a few degrees.  45° is the largest
angle of that sweep with no such loss.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache

import numpy as np
from numpy.typing import NDArray

from ..grid import grid

F64 = NDArray[np.float64]

DEFAULT_THRESHOLD = 0.9
DEFAULT_MIN_ANGLE = math.radians(45.0)  # NMS; the paper's 55° see the module docstring


@dataclass(frozen=True)
class Detections:
    """Magnet arrays found in one frame: ``p_n`` ``(n, 3)`` unit vectors (node frame N_i),
    ``score`` ``(n,)`` existence probability C_k, ``triangle`` ``(n,)`` the T_k it came from.
    Sorted by descending score."""

    p_n: F64
    score: F64
    triangle: NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.score.shape[0])


@cache
def _sac_tables() -> tuple[F64, F64, F64, F64]:
    """Per-triangle constants of Eq. 4–5: crosses, sums (80,3,3), dots (80,3), areas (80,)."""
    g = grid()
    v = g.vertex_positions
    v1, v2, v3 = v[:, 0], v[:, 1], v[:, 2]
    crosses = np.stack([np.cross(v2, v3), np.cross(v3, v1), np.cross(v1, v2)], axis=-2)
    sums = np.stack([v2 + v3, v3 + v1, v1 + v2], axis=-2)
    dots = 1.0 + np.stack([np.sum(v2 * v3, -1), np.sum(v3 * v1, -1), np.sum(v1 * v2, -1)], axis=-1)
    return crosses, sums, dots, g.areas.copy()


def sac_to_cart(mu: F64, k: NDArray[np.int64]) -> F64:
    """Eq. 3–5 for SAC ``mu`` ``(n, 3)`` in triangles ``k`` ``(n,)``: unit vectors ``(n, 3)``.

    Same maths as ``grid().sac_to_cart`` with the per-triangle constants cached (the grid method
    rebuilds them on every call, which dominates at the few candidates of one frame).
    """
    crosses, sums, dots, areas = _sac_tables()
    t = np.tan(0.5 * areas[k][:, None] * mu)
    d = crosses[k] - t[:, :, None] * sums[k]
    p = np.linalg.solve(d, (t * dots[k])[..., None])[..., 0]
    out: F64 = p / np.linalg.norm(p, axis=-1, keepdims=True)
    return out


def nms(p: F64, score: F64, min_angle: float = DEFAULT_MIN_ANGLE) -> NDArray[np.int64]:
    """Indices of the kept candidates, by descending score (greedy NMS on central angle).

    ``p`` ``(n, 3)`` unit vectors, ``score`` ``(n,)``.  A candidate is suppressed when it lies
    within ``min_angle`` (rad) of a higher-scored kept one.
    """
    order = np.argsort(-score, kind="stable")
    if len(order) <= 1:
        return order.astype(np.int64)
    cos_min = math.cos(min_angle)
    dots = p[order] @ p[order].T
    keep: list[int] = []
    for i in range(len(order)):
        if all(dots[i, j] < cos_min for j in keep):
            keep.append(i)
    return order[np.array(keep, dtype=np.int64)]


def decode(
    out: NDArray[np.floating],
    threshold: float = DEFAULT_THRESHOLD,
    min_angle: float = DEFAULT_MIN_ANGLE,
) -> Detections:
    """Detections from one network output ``(80, 4)`` = ``[C_k, μ_k]`` per triangle."""
    c = out[:, 0]
    k = np.flatnonzero(c >= threshold)
    if k.size == 0:
        return Detections(np.zeros((0, 3)), np.zeros(0), np.zeros(0, dtype=np.int64))
    mu = out[k, 1:].astype(np.float64)
    p = sac_to_cart(mu, k)
    s = c[k].astype(np.float64)
    keep = nms(p, s, min_angle) if k.size > 1 else np.zeros(1, dtype=np.int64)
    return Detections(p[keep], s[keep], k[keep].astype(np.int64))
