"""The lab's side of self-calibration: the table sets a node calibrates with, simulated
calibration frames, and exact strut tables.

    python -m freesn_lab.localizer.selfcal kappa-set --out DIR/kappa-set.npz
    python -m freesn_lab.localizer.selfcal tilt-set --out DIR/tilt-set.npz
    python -m freesn_lab.localizer.selfcal strut --strut 100 --side lower --shift-mm 0.5 \\
        --out-dir STATE/struts

* :func:`kappa_set` — the nominal array's table (folded, cut at the attached range as the
  shipped ``models/response.npz``) for shells whose saturation capacity κ is
  :data:`KAPPA_SCALES` × nominal; the scale-1 table *is* the shipped one.  The grid is a design
  choice, not tuned on any evaluation: ×1.3–1.4 steps over 0.4–1.3 (the capacity κ·t·B_s of a
  real 0.8 mm low-carbon shell is uncertain by about that much, ``freesn_sim/PHYSICS.md``).
  The node's choice: :mod:`freesn_agent.localizer.shell_cal`.
* :func:`tilt_set` — the nominal array's table and its tilts by ±:data:`TILT_DELTA_DEG` about
  the array's x and y axes (:func:`.conditions.moved_table`): the derivatives the strut array
  fit uses (:mod:`freesn_agent.localizer.array_cal`).
* :func:`station_frames` — calibration frames of one connector steering in place at a few
  stations on a node (paper Sec. IV-B: a differential-drive vehicle with opposite wheel speeds
  turns about its centre), with the node's sensor errors and zero-field calibration.
* :func:`calibrate_strut` — network → refinement with the strut's current table → the joint
  array fit → the baked table; :func:`strut_table` the simulator's exact table of the fitted
  array (lab only: a node has no simulator).

Each table costs ≈ 13 s of one core (l_max 160, 20 gaps); all are cached on disk
(``FREESN_SIM_CACHE``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent.frames import vehicle_matrix
from freesn_agent.grid import grid
from freesn_agent.ids import Side
from freesn_agent.localizer.array_cal import ArrayFit, TiltSet, bake, fit_array
from freesn_agent.localizer.calibration import MagCalibration
from freesn_agent.localizer.options import DEFAULT_RESPONSE
from freesn_agent.localizer.response_model import ResponseModel
from freesn_agent.localizer.shell_cal import KappaSet, NodeResponse, calibration_refiner
from freesn_agent.localizer.strut_tables import table_name
from freesn_agent.quat import random as random_quat
from freesn_agent.quat import to_matrix
from freesn_agent.spec import SPEC
from freesn_sim.field import EARTH_FIELD_W
from freesn_sim.response import ResponseTable, attached_height_range, response_table
from freesn_sim.sensors import Mlx90393ArrayModel
from freesn_sim.shell import ShellModel, ShellParams
from freesn_sim.variation import StrutVariation

from .conditions import _motion, _rot, calibrate_nodes, make_nodes, moved_table
from .response_file import GAP_MAX, from_table

F64 = NDArray[np.float64]
KAPPA_SCALES = (0.4, 0.55, 0.75, 1.0, 1.3)
TILT_DELTA_DEG = 2.0


def shell_at(scale: float) -> ShellModel:
    """The default shell with its saturation capacity factor κ × ``scale``."""
    p = ShellParams()
    if scale == 1.0:
        return ShellModel(p)
    return ShellModel(ShellParams(**{**asdict(p), "capacity_factor": p.capacity_factor * scale}))


def kappa_set(scales: tuple[float, ...] = KAPPA_SCALES) -> KappaSet:
    """Module docstring; the scale-1 member is the shipped response file (settings included)."""
    shipped = ResponseModel.load(DEFAULT_RESPONSE)
    models = []
    for s in scales:
        if s == 1.0:
            models.append(shipped)
            continue
        t = response_table(StrutVariation.nominal(), Side.LOWER, shell_at(s))
        m = from_table(t, fold=True, gap_max=GAP_MAX)
        m.meta = {**shipped.meta, "kappa_scale": s}
        models.append(m)
    return KappaSet(np.asarray(scales), models)


def tilt_set(delta_deg: float = TILT_DELTA_DEG, shell: ShellModel | None = None) -> TiltSet:
    """Module docstring (unfolded tables, cut at the attached range)."""
    sh = shell or ShellModel()
    var = StrutVariation.nominal()
    nominal = from_table(response_table(var, Side.LOWER, sh), fold=False, gap_max=GAP_MAX)
    d = math.radians(delta_deg)
    tilted = []
    for axis in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])):
        for sign in (1.0, -1.0):
            t = moved_table(var, Side.LOWER, sh, _rot(axis, sign * d), np.zeros(3))
            tilted.append(from_table(t, fold=False, gap_max=GAP_MAX))
    return TiltSet(nominal, tilted, d)


def strut_table(
    strut_id: int,
    variation_seed: int,
    side: Side,
    shell: ShellModel | None = None,
    fit: ArrayFit | None = None,
) -> ResponseModel:
    """A strut connector's exact table (unfolded), with the array moved as ``fit`` found."""
    sh = shell or ShellModel()
    var = StrutVariation.draw(strut_id, variation_seed)
    if fit is None:
        t = response_table(var, side, sh)
    else:
        R = _rot_vec(np.array([fit.tilt_rad[0], fit.tilt_rad[1], 0.0]))
        shift = np.array([fit.shift_mm[0], fit.shift_mm[1], 0.0]) * 1e-3
        t = moved_table(var, side, sh, R, shift)
    return from_table(t, fold=False, gap_max=GAP_MAX, strut=[strut_id, variation_seed, int(side)])


def _rot_vec(w: F64) -> F64:
    a = float(np.linalg.norm(w))
    return np.eye(3) if a == 0.0 else _rot(w / a, a)


def corrected(model: ResponseModel, node: NodeResponse) -> ResponseModel:
    """``model`` with the node's shell correction added (as :class:`StrutTables` does)."""
    return model.with_values(model.values + node.correction)


def planted_motion(
    strut_id: int, variation_seed: int, side: Side, shift_mm: float, tilt_deg: float
) -> dict[str, list[float]]:
    """The robustness suite's planted array motion (:func:`.conditions._motion`) as shift (mm,
    array-frame x, y, z — z includes the lift that keeps a tilted face off the shell) and tilt
    rotation vector (deg, x, y)."""
    R, shift = _motion(StrutVariation.draw(strut_id, variation_seed), side, shift_mm, tilt_deg)
    ang = math.acos(min(1.0, max(-1.0, (np.trace(R) - 1.0) / 2.0)))
    if ang > 0:
        axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
        w = axis / np.linalg.norm(axis) * ang
    else:
        w = np.zeros(3)
    return {
        "shift_mm": [round(float(x) * 1e3, 4) for x in shift],
        "tilt_deg": [round(math.degrees(float(x)), 4) for x in w[:2]],
    }


# ---------------------------------------------------------------------------------- frames


@dataclass
class StationFrames:
    """Calibration frames of one connector steering in place (module docstring)."""

    readings: F64  # (N, 42, 3) T, calibrated as the agent calibrates
    dead: NDArray[np.bool_]  # (N, 42)
    station: NDArray[np.int64]  # (N,)
    p_n: F64  # (N, 3) truth (evaluation only)
    heading: F64  # (N,) truth
    gap: F64  # (N,) truth (m)


def station_frames(
    table: ResponseTable,
    variation: StrutVariation,
    side: Side,
    node: Mlx90393ArrayModel,
    cal: MagCalibration | None,
    shell: ShellModel,
    stations: int,
    headings: int,
    rng: np.random.Generator,
) -> StationFrames:
    """``stations × headings`` frames: at each station a random position, magnet height and
    node attitude (the node stands still), the headings evenly spaced over a full turn from a
    random start; readings quantised by ``node`` and corrected by its calibration ``cal``."""
    sites = grid().sites
    lo, hi = attached_height_range(SPEC)
    off = variation.height_offset[int(side)]
    t1 = float(shell.T[1])
    out_r, out_s, out_p, out_h, out_g = [], [], [], [], []
    for k in range(stations):
        p = rng.normal(size=3)
        p /= np.linalg.norm(p)
        gap = max(0.0, float(rng.uniform(lo, hi)) + off)
        R_w_n = to_matrix(random_quat(1, rng))[0]
        earth = t1 * (R_w_n.T @ np.asarray(EARTH_FIELD_W))
        psi = float(rng.uniform(-math.pi, math.pi)) + 2 * math.pi * np.arange(headings) / headings
        psi = (psi + math.pi) % (2 * math.pi) - math.pi
        R = vehicle_matrix(np.broadcast_to(p, (headings, 3)), psi)  # (H, 3, 3)
        v = np.einsum("hji,mj->hmi", R, sites).reshape(-1, 3)
        bv = table.lookup(v, np.full(len(v), gap)).reshape(headings, 42, 3)
        b = np.einsum("hij,hmj->hmi", R, bv) + earth
        r = node.codes(b) * node.lsb
        out_r.append(cal.apply(r) if cal is not None else r)
        out_s += [k] * headings
        out_p.append(np.broadcast_to(p, (headings, 3)))
        out_h.append(psi)
        out_g += [gap] * headings
    readings = np.concatenate(out_r)
    dead = ~np.isfinite(readings).all(axis=2)
    if cal is not None:
        dead |= cal.mask[None]
    return StationFrames(
        readings,
        dead,
        np.asarray(out_s, dtype=np.int64),
        np.concatenate(out_p),
        np.concatenate(out_h),
        np.asarray(out_g),
    )


def starts(
    loc: Any, base: ResponseModel, readings: F64, dead: NDArray[np.bool_]
) -> tuple[NDArray[np.bool_], F64, F64, F64]:
    """Per frame the network's strongest detection refined with ``base`` (no truth):
    ``(ok (N,), p (N, 3), heading (N,), gap (N,))``; ``ok`` False where nothing was detected."""
    ref = calibration_refiner(base)
    n = len(readings)
    ok = np.zeros(n, dtype=bool)
    p, h, g = np.zeros((n, 3)), np.zeros(n), np.zeros(n)
    for i in range(n):
        det = loc.locate(readings[i], dead[i])
        if len(det) == 0:
            continue
        j = int(np.argmax(det.score)) if det.score is not None else 0
        alive = np.isfinite(readings[i]).all(axis=1) & ~dead[i]
        f = ref.fit(readings[i], alive, det.p_n[j : j + 1], [base])
        ok[i], p[i], h[i], g[i] = True, f.p_n[0], f.heading[0], f.gap[0]
    return ok, p, h, g


def calibrate_strut(
    loc: Any, base: ResponseModel, tilts: TiltSet, fr: StationFrames
) -> tuple[ArrayFit, ResponseModel]:
    """Network → refinement → joint array fit (:func:`fit_array`) → baked table."""
    ok, p, h, g = starts(loc, base, fr.readings, fr.dead)
    alive = ~fr.dead[ok]
    st = fr.station[ok]
    _, st = np.unique(st, return_inverse=True)
    fit = fit_array(base, tilts, fr.readings[ok], alive, st, p[ok], h[ok], g[ok])
    return fit, bake(base, tilts, fit)


# ---------------------------------------------------------------------------------- CLI


def _cmd_strut(a: argparse.Namespace) -> dict[str, Any]:
    from freesn_agent.localizer.model import Localizer

    side = Side[a.side.upper()]
    var = StrutVariation.draw(a.strut, a.variation_seed)
    shell = ShellModel()
    truth = moved_table(var, side, shell, *_motion(var, side, a.shift_mm, a.tilt_deg))
    rng = np.random.default_rng([0x5E1F, a.seed])
    node = make_nodes(rng, 1)[0]
    cal = calibrate_nodes([node], rng, shell)[0]
    fr = station_frames(truth, var, side, node, cal, shell, a.stations, a.headings, rng)
    t0 = time.process_time()
    base = strut_table(a.strut, a.variation_seed, side, shell)
    tilts = tilt_set()
    t1 = time.process_time()
    loc = Localizer.load(threads=1)
    fit, table = calibrate_strut(loc, base, tilts, fr)
    t2 = time.process_time()
    out = Path(a.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / table_name(a.strut, side)
    table.meta["command"] = "python -m freesn_lab.localizer.selfcal " + " ".join(sys.argv[1:])
    table.save(path)
    return {
        "written": str(path),
        "planted": planted_motion(a.strut, a.variation_seed, side, a.shift_mm, a.tilt_deg),
        "fit": fit.to_dict(),
        "cpu_s": {"tables": round(t1 - t0, 1), "fit_and_bake": round(t2 - t1, 1)},
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m freesn_lab.localizer.selfcal", description=__doc__.splitlines()[0]
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    k = sub.add_parser("kappa-set", help="the node shell calibration's table set")
    k.add_argument("--out", required=True)
    t = sub.add_parser("tilt-set", help="the strut array calibration's tilt tables")
    t.add_argument("--out", required=True)
    s = sub.add_parser("strut", help="calibrate a (simulated) moved strut array, write its table")
    s.add_argument("--strut", type=int, default=100)
    s.add_argument("--variation-seed", type=int, default=1)
    s.add_argument("--side", choices=["lower", "upper"], default="lower")
    s.add_argument("--shift-mm", type=float, default=0.5)
    s.add_argument("--tilt-deg", type=float, default=0.0)
    s.add_argument("--stations", type=int, default=4)
    s.add_argument("--headings", type=int, default=12)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out-dir", required=True)
    a = p.parse_args(argv)
    if a.cmd == "kappa-set":
        kappa_set().save(a.out, command="python -m freesn_lab.localizer.selfcal kappa-set")
        res: dict[str, Any] = {"out": a.out, "scales": list(KAPPA_SCALES)}
    elif a.cmd == "tilt-set":
        tilt_set().save(a.out, delta_deg=TILT_DELTA_DEG)
        res = {"out": a.out, "delta_deg": TILT_DELTA_DEG}
    else:
        res = _cmd_strut(a)
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
