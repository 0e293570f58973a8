"""Figs. 14 and 15 from ``freesn eval filters``: what the localisation and the strut filters
did during the run, recorded through the measurement callback.

:class:`MeasureTrace` wraps a scenario's measurement callback (``freesn_lab.filters.measure``):
at every localisation step it records the simulated time, each connector's measured position
``p`` (what the loop got, node frame N), the filters' prediction of it (the strut filter's z axis
in N, as the pose search uses it: the estimate of the step before) and the truth (``p_n`` and
``q_h_s`` of the rig).  Nothing in the loop changes: the callback's answers are passed through.

* Fig. 14 (single strut): (b) the unit position vector trajectories — truth, measured, estimated
  — on the sphere; the central-angle error of each over time; (c) the true strut orientation as
  ZYX Euler angles over time.  The title carries the run's Table II numbers.
* Fig. 15 (five struts): (b) the still centre strut's measurement variation over time — the
  central angle between each measurement and the first one, exactly the samples of the JSON's
  ``measurement_variation_deg``; (c) the measured trajectories of the four moving struts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent import quat

from . import figure, fmt, save

F64 = NDArray[np.float64]


@dataclass
class ConnectorTrace:
    """One connector's records, one row per localisation step: ``t`` (n,) s, ``meas`` /
    ``pred`` / ``true`` (n, 3) unit vectors in N (NaN rows: no measurement / no estimate yet),
    ``q_h_s`` (n, 4) the true strut orientation in H."""

    t: list[float] = field(default_factory=list)
    meas: list[F64] = field(default_factory=list)
    pred: list[F64] = field(default_factory=list)
    true: list[F64] = field(default_factory=list)
    q_h_s: list[F64] = field(default_factory=list)

    def arrays(self) -> tuple[F64, F64, F64, F64, F64]:
        return (
            np.asarray(self.t, dtype=float),
            np.asarray(self.meas, dtype=float).reshape(-1, 3),
            np.asarray(self.pred, dtype=float).reshape(-1, 3),
            np.asarray(self.true, dtype=float).reshape(-1, 3),
            np.asarray(self.q_h_s, dtype=float).reshape(-1, 4),
        )


_NAN3 = np.full(3, np.nan)


class MeasureTrace:
    """A measurement callback recording what passes through it (module docstring)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.struts: dict[int, ConnectorTrace] = {}

    def __call__(
        self, rig: Any, node_id: int, conns: Any, predicted: Any = None
    ) -> list[F64 | None]:
        out: list[F64 | None] = self.inner(rig, node_id, conns, predicted=predicted)
        pred = list(predicted) if predicted is not None else [None] * len(conns)
        t = float(rig.time)
        for (sid, side), p, pr in zip(conns, out, pred, strict=True):
            rec = self.struts.setdefault(int(sid), ConnectorTrace())
            rec.t.append(t)
            rec.meas.append(_NAN3 if p is None else np.asarray(p, dtype=float))
            rec.pred.append(_NAN3 if pr is None else np.asarray(pr, dtype=float))
            rec.true.append(np.asarray(rig.p_n(sid, side, node_id), dtype=float))
            rec.q_h_s.append(np.asarray(rig.q_h_s(sid, node_id), dtype=float))
        return out


def _angle_deg(a: F64, b: F64) -> F64:
    out: F64 = np.degrees(quat.central_angle(a, b))
    return out


def variation_deg(trace: ConnectorTrace) -> F64:
    """The central angles (°) between each measurement after the first and the first one — the
    samples of ``five_struts.still_struts[].measurement_variation_deg``."""
    _, meas, _, _, _ = trace.arrays()
    ok = np.isfinite(meas).all(axis=1)
    m = meas[ok]
    if len(m) < 2:
        return np.zeros(0)
    return _angle_deg(m[1:], np.broadcast_to(m[0], m[1:].shape))


def _zoom(ax: Any, *pts: F64) -> None:
    """3D limits around the finite points (unit sphere units), at least ±0.3 wide."""
    a = np.concatenate([p[np.isfinite(p).all(axis=1)] for p in pts] or [np.zeros((1, 3))])
    if not len(a):
        return
    c = 0.5 * (a.max(axis=0) + a.min(axis=0))
    h = max(0.3, 0.5 * float(np.max(a.max(axis=0) - a.min(axis=0))) + 0.05)
    ax.set_xlim(c[0] - h, c[0] + h)
    ax.set_ylim(c[1] - h, c[1] + h)
    ax.set_zlim(c[2] - h, c[2] + h)


def _sphere(ax: Any) -> None:
    u, v = np.mgrid[0 : 2 * math.pi : 40j, 0 : math.pi : 20j]
    ax.plot_wireframe(np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v), color="0.85", lw=0.3)
    ax.set_xlabel("x (N)")
    ax.set_ylabel("y (N)")
    ax.set_zlabel("z (N)")
    ax.set_box_aspect((1, 1, 1))


def single_strut_numbers(summary: dict[str, Any]) -> dict[str, Any]:
    """The Table II numbers (° RMS) of one single-strut summary that Fig. 14 shows."""
    keys = (
        "z_meas_central_deg",
        "z_est_central_deg",
        "geodesic_deg",
        "euler_alpha_deg",
        "euler_beta_deg",
        "euler_gamma_deg",
    )
    return {k: summary[k]["rms"] for k in keys if k in summary}


def fig14(trace: MeasureTrace, summary: dict[str, Any], path: Path, case: str) -> Path:
    """Write Fig. 14 for the single strut of ``trace`` with the JSON ``summary``'s numbers."""
    (sid,) = list(trace.struts)[:1]
    t, meas, pred, true, q = trace.struts[sid].arrays()
    t = t - t[0]
    nums = {"case": case, "strut": sid, **single_strut_numbers(summary)}
    fig = figure(14.0, 5.5)
    ax3 = fig.add_subplot(1, 3, 1, projection="3d")
    _sphere(ax3)
    ax3.plot(*true.T, color="black", lw=1.5, label="truth")
    ax3.plot(*meas.T, color="tab:red", lw=0.6, label="measured (localizer)")
    ax3.plot(*pred.T, color="tab:blue", lw=0.8, label="estimated (strut filter)")
    _zoom(ax3, true, meas, pred)
    ax3.legend(loc="upper left", fontsize=7)
    ax3.set_title("(b) unit position vector trajectories")
    ax = fig.add_subplot(1, 3, 2)
    ax.plot(t, _angle_deg(meas, true), color="tab:red", lw=0.6, label="measured")
    ax.plot(t, _angle_deg(pred, true), color="tab:blue", lw=0.8, label="estimated")
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("central-angle error to the truth (°)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("axis error")
    axe = fig.add_subplot(1, 3, 3)
    e = np.degrees(quat.euler_zyx(q)).reshape(-1, 3)
    for k, lab in enumerate(("α yaw", "β pitch", "γ roll")):
        axe.plot(t, e[:, k], color=f"C{k}", lw=1.0, label=lab)
    axe.set_xlabel("simulated time (s)")
    axe.set_ylabel("true strut orientation, ZYX Euler (°, H)")
    axe.grid(True, alpha=0.3)
    axe.legend(fontsize=8)
    axe.set_title("(c) orientation")
    fig.suptitle(
        f"Single strut {sid} (Fig. 14-like, simulated, case {case}); RMS: z_meas "
        f"{fmt(nums.get('z_meas_central_deg'))}°, z_est {fmt(nums.get('z_est_central_deg'))}°, "
        f"geodesic {fmt(nums.get('geodesic_deg'))}°, Euler α/β/γ "
        f"{fmt(nums.get('euler_alpha_deg'))}/{fmt(nums.get('euler_beta_deg'))}/"
        f"{fmt(nums.get('euler_gamma_deg'))}°"
    )
    return save(fig, path, nums)


def five_struts_numbers(res: dict[str, Any]) -> dict[str, Any]:
    """The Table III numbers of a five-struts result that Fig. 15 shows."""
    still = res.get("still_struts", [])
    return {
        "still": [
            {"strut": s["strut"], **{k: s["measurement_variation_deg"][k] for k in ("mean", "rms")}}
            for s in still
        ],
        "moving": {str(p["strut"]): p["z_meas_central_deg"]["rms"] for p in res["per_strut"]},
    }


def fig15(trace: MeasureTrace, res: dict[str, Any], path: Path, case: str) -> Path:
    """Write Fig. 15 for the five-struts ``trace`` with the JSON ``res``'s numbers."""
    nums = {"case": case, **five_struts_numbers(res)}
    still = [s["strut"] for s in nums["still"]]
    fig = figure(13.0, 5.5)
    ax = fig.add_subplot(1, 2, 1)
    for sid in still:
        tr = trace.struts[sid]
        t, meas, _, _, _ = tr.arrays()
        ok = np.isfinite(meas).all(axis=1)
        ax.plot(t[ok][1:] - t[0], variation_deg(tr), lw=0.8, label=f"strut {sid}")
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("central angle to the first measurement (°)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("(b) still strut: measurement variation")
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    _sphere(ax3)
    for sid, tr in sorted(trace.struts.items()):
        if sid in still:
            continue
        _, meas, _, _, _ = tr.arrays()
        ax3.plot(*meas.T, lw=0.7, label=f"strut {sid} ({fmt(nums['moving'].get(str(sid)))}°)")
    ax3.legend(loc="upper left", fontsize=7)
    ax3.set_title("(c) measured trajectories of the moving struts (z_meas RMS)")
    var = ", ".join(
        f"strut {s['strut']} mean {fmt(s['mean'], 3)}° RMS {fmt(s['rms'], 3)}°"
        for s in nums["still"]
    )
    fig.suptitle(f"Five struts (Fig. 15-like, simulated, case {case}); variation: {var}")
    return save(fig, path, nums)


class FilterFigures:
    """``freesn eval filters --plot DIR``: the ``observe`` hook of
    :func:`freesn_lab.filters.evaluate.evaluate` (one :class:`MeasureTrace` per case and
    scenario), then :meth:`write` with the run's JSON: ``fig14_<case>.png`` and
    ``fig15_<case>.png`` per case."""

    def __init__(self, directory: str) -> None:
        from . import out_dir

        self.dir = out_dir(directory)
        self.traces: dict[tuple[str, str], MeasureTrace] = {}

    def __call__(self, case: str, scenario: str, measure: Any) -> MeasureTrace:
        tr = MeasureTrace(measure)
        self.traces[(case, scenario)] = tr
        return tr

    def write(self, res: dict[str, Any]) -> list[Path]:
        out: list[Path] = []
        for case, c in res["cases"].items():
            single = self.traces.get((case, "single"))
            five = self.traces.get((case, "five"))
            if single is not None and single.struts:
                out.append(fig14(single, c["single_strut"], self.dir / f"fig14_{case}.png", case))
            if five is not None and five.struts:
                out.append(fig15(five, c["five_struts"], self.dir / f"fig15_{case}.png", case))
        return out
