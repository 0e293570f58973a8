"""Replay a strut's logged filter inputs (:mod:`.strut_log`) through the agent's filters offline
and compare the estimates, and the accuracy they report, with the truth (issue 13).

For every IMU sample of one strut the replay calls :class:`freesn_agent.strut.StrutFilters` — the
same object the strut agent runs — with the logged inputs, then measures against the truth:

* ``axis``: the angle (deg) between the estimated strut axis ``H ẑ_S`` and the true one, in the
  reference node's *own* H frame (the node's estimated ``q_h_n`` composed with the true ``q_w_n``:
  the frame every consumer of the strut's estimate uses; the world's H differs from it by the
  node's integrated tilt error);
* ``psi``: ψ (deg) against the yaw difference of the two nodes' own H frames;
* ``z_psi``: the normalised error ``(ψ̂ − ψ) / σ_ψ`` with σ_ψ the variance the strut would report
  (:func:`freesn_agent.filters.covariance.strut_accuracy`): an honest σ gives RMS ≈ 1.

Run ``python -m freesn_lab.filters.strut_replay LOG.npz --strut 4`` (JSON per time window).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent import quat
from freesn_agent.angles import wrap_angle
from freesn_agent.filters.strut import Correction
from freesn_agent.filters.strut_pair import YAW_MEASUREMENT_NOISE, SideInput, StrutFilters
from freesn_agent.ids import Side

F64 = NDArray[np.float64]
Vec3 = tuple[float, float, float]


def _t3(v: F64) -> tuple[float, float, float]:
    return float(v[0]), float(v[1]), float(v[2])


def _t4(v: F64) -> tuple[float, float, float, float]:
    return float(v[0]), float(v[1]), float(v[2]), float(v[3])


def own_h(q_w_n: F64, q_h_n: F64) -> F64:
    """``(4,)`` the node's own H frame in W: the true ``q_w_n`` with the node's estimate
    ``q_h_n`` taken out (``q_w_h = q_w_n ⊗ q_h_n*``)."""
    return quat.normalize(quat.mul(q_w_n, quat.conj(q_h_n)))


def yaw_of(q: F64) -> float:
    """Rotation (rad) about z of ``q``'s x axis (the yaw of a near-level rotation)."""
    x = quat.rotate(q, [1.0, 0.0, 0.0])
    return math.atan2(float(x[1]), float(x[0]))


@dataclass
class ReplayResult:
    """Per-sample arrays of one replay (time s, errors deg, σ deg; NaN where not defined)."""

    t: F64
    axis_err: F64
    psi_err: F64
    psi_sigma: F64
    axis_sigma: F64
    logged_psi_err: F64

    def window(self, t0: float, t1: float) -> dict[str, Any]:
        """RMS figures over ``t0 ≤ t < t1`` (s)."""
        m = (self.t >= t0) & (self.t < t1)

        def rms(a: F64) -> float | None:
            v = a[m & np.isfinite(a)]
            return None if v.size == 0 else round(float(np.sqrt(np.mean(v * v))), 3)

        z = self.psi_err / self.psi_sigma
        za = self.axis_err / self.axis_sigma
        return {
            "t": [round(t0, 1), round(t1, 1)],
            "axis_rms_deg": rms(self.axis_err),
            "axis_sigma_deg": rms(self.axis_sigma),
            "axis_z_rms": rms(za),
            "psi_rms_deg": rms(self.psi_err),
            "psi_mean_deg": (
                None
                if not np.any(m & np.isfinite(self.psi_err))
                else round(float(np.nanmean(self.psi_err[m])), 3)
            ),
            "psi_sigma_deg": rms(self.psi_sigma),
            "psi_z_rms": rms(z),
            "logged_psi_rms_deg": rms(self.logged_psi_err),
        }


def _others(log: Mapping[str, F64], strut: int) -> dict[Side, list[tuple[Vec3, ...]]]:
    """Per side and sample of ``strut``: the other arrays its node had located then (from the
    other struts' logs at the nearest sample; what the node's report listed)."""
    ids = sorted({int(k[1:].split("_")[0]) for k in log if k.startswith("s") and k.endswith("_t")})
    t = np.asarray(log[f"s{strut}_t"])
    out: dict[Side, list[tuple[Vec3, ...]]] = {}
    cols = []
    for s2 in ids:
        for side2 in Side:
            if s2 == strut:
                continue
            k2 = f"s{s2}_{side2.name.lower()}"
            t2 = np.asarray(log[f"s{s2}_t"])
            j = np.clip(np.searchsorted(t2, t), 0, t2.size - 1)
            ok = np.asarray(log[f"{k2}_p_age"])[j] < 0.2
            cols.append((np.asarray(log[f"{k2}_node"])[j], ok, np.asarray(log[f"{k2}_p_n"])[j]))
    for side in Side:
        node = np.asarray(log[f"s{strut}_{side.name.lower()}_node"])
        rows: list[tuple[Vec3, ...]] = []
        for i in range(t.size):
            rows.append(
                tuple(
                    _t3(p[i])
                    for n2, ok, p in cols
                    if ok[i] and n2[i] == node[i] and node[i] >= 0 and np.isfinite(p[i][0])
                )
            )
        out[side] = rows
    return out


def replay(
    log: Mapping[str, F64],
    strut: int,
    accel_tilt: float,
    correction: Correction = Correction.HEADING,
    **filter_kw: Any,
) -> ReplayResult:
    """Run strut ``strut``'s logged inputs through :class:`StrutFilters` as the strut agent
    configures it (``filter_kw`` override its arguments) and measure the estimates against the
    truth (module doc)."""

    def a(k: str) -> F64:
        return np.asarray(log[f"s{strut}_{k}"], dtype=np.float64)

    t = a("t")
    n = t.size
    kw = {"yaw_measurement_noise": YAW_MEASUREMENT_NOISE, **filter_kw}
    f = StrutFilters(correction=correction, **kw)
    out = {k: np.full(n, np.nan) for k in ("axis", "psi", "psig", "axsig", "lpsi")}
    acc, gyr, whl = a("accel"), a("gyro"), a("wheels").reshape(n, 2, 2)
    sides = {
        s: {
            k: a(f"{s.name.lower()}_{k}")
            for k in ("node", "node_q", "node_w", "p_n", "p_age", "q_w_n")
        }
        for s in Side
    }
    others = _others(log, strut)
    q_w_s, ypsi = a("q_w_s"), a("yaw_diff")
    prev = None
    for i in range(n):
        dt = 0.01 if prev is None else t[i] - prev
        prev = t[i]
        ins: dict[Side, SideInput | None] = {}
        for s in Side:
            d = sides[s]
            if d["node"][i] < 0:
                ins[s] = None
                continue
            q, p = d["node_q"][i], d["p_n"][i]
            ins[s] = SideInput(
                int(d["node"][i]),
                _t4(q) if np.isfinite(q[0]) else None,
                _t3(d["node_w"][i]),
                _t3(p) if np.isfinite(p[0]) else None,
                float(d["p_age"][i]),
                others[s][i],
            )
        if dt <= 0.0:
            continue
        res = f.update(gyr[i], acc[i], whl[i], ins, dt)
        if res is None:
            continue
        ref = res.reference
        d = sides[ref]
        h_ref = own_h(d["q_w_n"][i], d["node_q"][i])
        q_h_s_true = quat.mul(quat.conj(h_ref), q_w_s[i])
        z_true = quat.rotate(q_h_s_true, [0.0, 0.0, 1.0])
        z_est = np.asarray(res.z_est_h)
        out["axis"][i] = math.degrees(quat.central_angle(z_est, z_true))
        cov, yv = f.accuracy(res.q_h_s, accel_tilt, ins)
        # the axis error's σ: the rotation-vector covariance projected across the axis
        pm = np.array(
            [[cov[0], cov[1], cov[2]], [cov[1], cov[3], cov[4]], [cov[2], cov[4], cov[5]]]
        )
        proj = np.eye(3) - np.outer(z_true, z_true)
        out["axsig"][i] = math.degrees(math.sqrt(max(float(np.trace(proj @ pm @ proj)), 0.0)))
        lo, up = sides[Side.LOWER], sides[Side.UPPER]
        if f.yaw_diff is not None and ins[Side.LOWER] is not None and ins[Side.UPPER] is not None:
            h_lo = own_h(lo["q_w_n"][i], lo["node_q"][i])
            h_up = own_h(up["q_w_n"][i], up["node_q"][i])
            psi = yaw_of(quat.mul(quat.conj(h_lo), h_up))
            out["psi"][i] = math.degrees(wrap_angle(f.yaw_diff - psi))
            if np.isfinite(ypsi[i]):
                out["lpsi"][i] = math.degrees(wrap_angle(float(ypsi[i]) - psi))
            if yv is not None:
                out["psig"][i] = math.degrees(math.sqrt(yv))
    return ReplayResult(t, out["axis"], out["psi"], out["psig"], out["axsig"], out["lpsi"])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log")
    ap.add_argument("--strut", type=int, default=4)
    ap.add_argument("--window", type=float, default=20.0, help="s per reported window")
    ap.add_argument("--accel-tilt-deg", type=float, default=0.1)
    ap.add_argument("--paper", action="store_true", help="the paper's Eq. 12 correction")
    a = ap.parse_args(argv)
    log = dict(np.load(a.log))
    corr = Correction.PAPER if a.paper else Correction.HEADING
    r = replay(log, a.strut, math.radians(a.accel_tilt_deg), corr)
    t0, t1 = float(r.t[0]), float(r.t[-1])
    edges = np.arange(t0, t1 + a.window, a.window)
    rows = [r.window(float(x), float(y)) for x, y in itertools.pairwise(edges)]
    print(json.dumps({"strut": a.strut, "all": r.window(t0, t1 + 1), "windows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
