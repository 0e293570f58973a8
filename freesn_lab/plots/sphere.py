"""Fig. 13: the localisation error of an evaluation set over the sphere of array positions.

Polar plot in the node frame: the angle is the azimuth φ of the true array centre ``p_n``, the
radius its polar angle θ from the node's z axis (0° at the top, 90° at the equator, 180° at the
bottom); the colour is the central-angle error (°).  As in the paper, the high-error points are
drawn last, above the low-error ones.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import figure, fmt, save

F64 = NDArray[np.float64]


def error_over_sphere(
    p_true: F64, err_deg: F64, numbers: dict[str, Any], path: Path, title: str
) -> Path:
    """Write Fig. 13 for ``p_true`` (k, 3) unit vectors (node frame) with errors ``err_deg``
    (k,) °; ``numbers`` (``rms_deg``, ``p95_deg``, ``f1``, ``samples`` of the run's JSON) go in
    the title and the PNG's text chunk."""
    p = np.asarray(p_true, dtype=float).reshape(-1, 3)
    e = np.asarray(err_deg, dtype=float).reshape(-1)
    order = np.argsort(e)  # high errors on top
    p, e = p[order], e[order]
    theta = np.degrees(np.arccos(np.clip(p[:, 2], -1.0, 1.0)))
    phi = np.arctan2(p[:, 1], p[:, 0])
    fig = figure(7.0, 6.0)
    ax = fig.add_subplot(projection="polar")
    sc = ax.scatter(phi, theta, c=e, s=12, cmap="viridis", vmin=0.0)
    ax.set_rlim(0.0, 180.0)
    ax.set_rticks([30, 60, 90, 120, 150])
    ax.set_rlabel_position(112.5)
    ax.set_xlabel("azimuth φ of the array centre (°, node frame); radius: polar angle θ (°)")
    cb = fig.colorbar(sc, ax=ax, shrink=0.8, pad=0.1)
    cb.set_label("central-angle error (°)")
    ax.set_title(
        f"{title}\nRMS {fmt(numbers.get('rms_deg'), 3)}°, p95 {fmt(numbers.get('p95_deg'), 3)}°, "
        f"F1 {fmt(numbers.get('f1'), 3)}, {len(e)} matched arrays of {numbers.get('samples')} "
        "frames"
    )
    return save(fig, path, numbers)
