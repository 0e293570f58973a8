"""Fig. 16: the top node's marker position trajectories and orientation as ZYX Euler angles
from the left path, the right path and the optimised configuration (Alg. 1, Eq. 20) against
the truth, in the root node's horizontal frame H_r.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from freesn_agent import quat

from . import figure, fmt, save

#: rows of Table IV drawn, with their line styles
ROWS = {
    "left_path": ("left path", "tab:orange", "-"),
    "right_path": ("right path", "tab:green", "-"),
    "optimised": ("optimised", "tab:blue", "-"),
}


def numbers(res: dict[str, Any]) -> dict[str, Any]:
    """The Table IV numbers of ``res`` (``freesn eval fusion`` JSON) the figure shows."""
    out: dict[str, Any] = {
        k: {m: res[k][m] for m in ("position_rms_mm", "orientation_rms_deg")} for k in ROWS
    }
    out["samples"] = res["samples"]
    out["estimates_source"] = res["estimates_source"]
    return out


def trajectories(traces: dict[str, Any], res: dict[str, Any], path: Path) -> Path:
    """Write Fig. 16 from ``traces`` (:func:`freesn_lab.fusion.evaluate.evaluate`'s, first
    world) with the numbers of ``res``."""
    t = np.asarray(traces["t"], dtype=float)
    t = t - t[0] if t.size else t
    nums = numbers(res)
    fig = figure(12.0, 7.0)
    axes = fig.subplots(2, 3, sharex=True)
    p_true, q_true = traces["truth"]
    e_true = np.degrees(np.array([quat.euler_zyx(q) for q in q_true])).reshape(-1, 3)
    for k, lab in enumerate("xyz"):
        ax = axes[0][k]
        ax.plot(t, 1e3 * p_true[:, k], color="black", lw=2.0, label="truth")
        for name, (label, colour, ls) in ROWS.items():
            if name in traces:
                ax.plot(t, 1e3 * traces[name][0][:, k], color=colour, ls=ls, lw=1.0, label=label)
        ax.set_ylabel(f"{lab} (mm, H_r)")
        ax.grid(True, alpha=0.3)
    for k, lab in enumerate(("yaw α", "pitch β", "roll γ")):
        ax = axes[1][k]
        ax.plot(t, e_true[:, k], color="black", lw=2.0, label="truth")
        for name, (label, colour, ls) in ROWS.items():
            if name in traces:
                e = np.degrees(np.array([quat.euler_zyx(q) for q in traces[name][1]]))
                ax.plot(t, e.reshape(-1, 3)[:, k], color=colour, ls=ls, lw=1.0, label=label)
        ax.set_ylabel(f"{lab} (°, ZYX)")
        ax.set_xlabel("simulated time (s)")
        ax.grid(True, alpha=0.3)
    axes[0][0].legend(loc="best", fontsize=8)
    rows = ", ".join(
        f"{ROWS[k][0]} {fmt(v['position_rms_mm'])} mm / {fmt(v['orientation_rms_deg'])}°"
        for k, v in nums.items()
        if k in ROWS
    )
    fig.suptitle(
        f"Node {traces.get('top_node', '?')} marker pose (Fig. 16-like, simulated, estimates: "
        f"{nums['estimates_source']}, {nums['samples']} samples)\nRMS: {rows}"
    )
    return save(fig, path, nums)
