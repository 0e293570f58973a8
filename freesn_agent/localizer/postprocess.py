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
    rebuilds them on every call, which dominates at the few candidates of one frame).  Up to
    :data:`_SCALAR_MAX` candidates (a frame's usual count) each 3 × 3 system is solved in plain
    Python by Cramer's rule — ``p = (b₁ r₂×r₃ + b₂ r₃×r₁ + b₃ r₁×r₂) / (r₁ · r₂×r₃)`` for the rows
    ``r`` of D — where numpy's batched solve costs more in call overhead than the arithmetic.
    """
    if 0 < len(k) <= _SCALAR_MAX:
        out = _sac_scalar(mu, k)
        if out is not None:
            return out
    crosses, sums, dots, areas = _sac_tables()
    t = np.tan(0.5 * areas[k][:, None] * mu)
    d = crosses[k] - t[:, :, None] * sums[k]
    p = np.linalg.solve(d, (t * dots[k])[..., None])[..., 0]
    res: F64 = p / np.linalg.norm(p, axis=-1, keepdims=True)
    return res


#: candidates up to which :func:`sac_to_cart` solves in plain Python
_SCALAR_MAX = 16


@cache
def _sac_lists() -> list[tuple[list[list[float]], list[list[float]], list[float], float]]:
    """:func:`_sac_tables` as Python lists per triangle (crosses, sums, dots, area)."""
    crosses, sums, dots, areas = _sac_tables()
    return list(zip(crosses.tolist(), sums.tolist(), dots.tolist(), areas.tolist(), strict=True))


def _sac_scalar(mu: F64, k: NDArray[np.int64]) -> F64 | None:
    """:func:`sac_to_cart` by Cramer's rule per candidate; None if a system is singular (the
    batched solve then raises, as it always did)."""
    tab = _sac_lists()
    out = np.empty((len(k), 3))
    for i, (kk, m) in enumerate(zip(k.tolist(), mu.tolist(), strict=True)):
        C, S, dt, area = tab[kk]
        h = 0.5 * area
        t = (math.tan(h * m[0]), math.tan(h * m[1]), math.tan(h * m[2]))
        (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = (
            (C[j][0] - t[j] * S[j][0], C[j][1] - t[j] * S[j][1], C[j][2] - t[j] * S[j][2])
            for j in range(3)
        )
        y0, y1, y2 = t[0] * dt[0], t[1] * dt[1], t[2] * dt[2]
        # cofactor columns r₂×r₃, r₃×r₁, r₁×r₂ of the rows a, b, c
        bc = (b1 * c2 - b2 * c1, b2 * c0 - b0 * c2, b0 * c1 - b1 * c0)
        ca = (c1 * a2 - c2 * a1, c2 * a0 - c0 * a2, c0 * a1 - c1 * a0)
        ab = (a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0)
        det = a0 * bc[0] + a1 * bc[1] + a2 * bc[2]
        if det == 0.0:
            return None
        x = [(y0 * bc[c] + y1 * ca[c] + y2 * ab[c]) / det for c in range(3)]
        inv = 1.0 / math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
        out[i] = (x[0] * inv, x[1] * inv, x[2] * inv)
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
    dots = (p[order] @ p[order].T).tolist()
    keep: list[int] = []
    for i, row in enumerate(dots):
        if all(row[j] < cos_min for j in keep):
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
