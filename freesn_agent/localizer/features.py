"""Localizer input features (paper Sec. III-B, Fig. 5a).

Per spherical triangle T_k (80 of them) the network sees ``N_FEATURES = 14`` numbers:

=========  =====================================================================================
index      meaning
=========  =====================================================================================
0 … 8      the readings of the triangle's three vertex sensors (vertex order of
           ``grid().triangles``), each rotated from its sensor frame M_m into the vertex frame
           P_kv (``frames().sensor_to_vertex``) and normalised (below); vertex v → 3v … 3v+2
9 … 11     *alive* flag of each vertex sensor: 1 = the reading is used, 0 = dead/NaN (masked)
12 … 13    one-hot triangle type (``grid().one_hot_types``: CORNER, CENTRE)
=========  =====================================================================================

**Normalisation** (constants live in the model metadata, :class:`Normalisation`): a reading b
(T, per axis, vertex frame) becomes ``asinh(b / b0) · scale``.  The field spans ~4 decades across
the sphere (µT on the far side, the MLX90393's clipping limit next to a magnet array), the asinh is
linear below ``b0`` and logarithmic above it, so both ends stay visible to the network.  ``scale``
makes the training features unit-RMS.

**Dead sensors** (HAL mask or NaN): the three components are set to 0 and the alive flag to 0.
Training drops random sensors the same way (:mod:`.train`), so the network learns to read the
flag rather than mistaking a silent sensor for a far-away field.

Speed: the rotation of all 42 readings into the 240 vertex frames is one ``(126 × 720)`` matmul
with a precomputed matrix (the same numbers as ``frames().sensor_to_vertex``, tested), the
asinh and masking are elementwise — ~10 µs per frame here.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import ConfigError
from ..frames import frames
from ..grid import grid

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

N_SITES = 42
N_TRIANGLES = 80
N_FEATURES = 14  # 9 readings + 3 alive flags + 2 one-hot types


@dataclass(frozen=True)
class Normalisation:
    """``feature = asinh(b / b0) · scale`` (b in tesla, vertex frame)."""

    b0: float = 1.0e-3  # T
    scale: float = 1.0

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "asinh", "b0_T": self.b0, "scale": self.scale}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normalisation:
        if d.get("kind") != "asinh":
            raise ConfigError(f"normalisation kind {d.get('kind')!r} is not supported ('asinh')")
        try:
            return cls(b0=float(d["b0_T"]), scale=float(d["scale"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"normalisation: missing or bad field {exc}") from None


@cache
def _tensors() -> tuple[F64, NDArray[np.int64], F32]:
    """(rotation matrix (126, 720), triangle sites (80, 3), one-hot types (80, 2))."""
    g, fr = grid(), frames()
    w = np.zeros((N_SITES, 3, N_TRIANGLES, 3, 3))
    # out[k, v, i] = sum_j R_p_m[k, v, i, j] * b[tri[k, v], j]
    for k in range(N_TRIANGLES):
        for v in range(3):
            w[g.triangles[k, v], :, k, v, :] += fr.R_p_m[k, v].T
    return (
        w.reshape(N_SITES * 3, N_TRIANGLES * 9),
        g.triangles.copy(),
        g.one_hot_types.astype(np.float32),
    )


def check_readings(readings: ArrayLike, batch: bool) -> F64:
    """``readings`` as float64 ``(B, 42, 3)``; :class:`ConfigError` on a wrong shape."""
    r = np.asarray(readings, dtype=np.float64)
    want = "(B, 42, 3)" if batch else "(42, 3)"
    if batch:
        ok = r.ndim == 3 and r.shape[1:] == (N_SITES, 3)
    else:
        ok = r.shape == (N_SITES, 3)
        r = r[None]
    if not ok:
        raise ConfigError(f"readings must have shape {want} (tesla, sensor frames), got {r.shape}")
    return r


def check_mask(dead_mask: ArrayLike | None, n: int) -> NDArray[np.bool_] | None:
    """``dead_mask`` as bool ``(n, 42)`` (True = dead) or None; ConfigError on a wrong shape."""
    if dead_mask is None:
        return None
    m = np.asarray(dead_mask, dtype=bool)
    if m.shape == (N_SITES,):
        m = m[None] if n == 1 else np.broadcast_to(m, (n, N_SITES))  # one frame: a plain view
    if m.shape != (n, N_SITES):
        raise ConfigError(f"dead_mask must have shape (42,) or ({n}, 42), got {m.shape}")
    return m


def features(
    readings: F64, dead: NDArray[np.bool_] | None, norm: Normalisation
) -> tuple[F32, NDArray[np.bool_]]:
    """Features ``(B, 80, 14)`` float32 of readings ``(B, 42, 3)`` T in sensor frames.

    ``dead`` ``(B, 42)`` bool or None.  Non-finite readings count as dead.  Returns the features
    and the alive mask ``(B, 42)`` actually used.
    """
    w, tri, onehot = _tensors()
    b = readings.shape[0]
    alive: NDArray[np.bool_] = np.asarray(np.isfinite(readings).all(axis=-1))
    if dead is not None:
        alive &= ~dead
    r = readings.reshape(b, N_SITES * 3)
    if not alive.all():
        r = np.where(np.repeat(alive, 3, axis=1), r, 0.0)
    # Fig. 5a: rotate into the vertex frames (one matmul), then normalise (asinh, metadata)
    rot = (r * (1.0 / norm.b0)) @ w
    out = np.empty((b, N_TRIANGLES, N_FEATURES), dtype=np.float32)
    out[..., :9] = (np.arcsinh(rot) * norm.scale).reshape(b, N_TRIANGLES, 9)
    out[..., 9:12] = alive[:, tri]
    out[..., 12:] = onehot
    return out, alive
