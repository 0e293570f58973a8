"""Evaluation frames with the errors a real node has: calibration, model errors, faults.

A :class:`Condition` describes what differs between the world the frames come from and the model
the estimators know (the training simulator and its response tables):

* ``kappa_scale``: the shell's saturation calibration factor κ (``ShellParams.capacity_factor``,
  1.5) times this — the real shell saturating differently from the model;
* ``shift_mm`` / ``tilt_deg``: every connector array shifted in its own plane / tilted about an
  axis in its plane (direction drawn per strut connector), e.g. knocked in its holder after the
  strut was calibrated; a tilted array is lifted so that no magnet face comes closer to the shell
  than untilted.  Built by :func:`perturbed_table` (the response-table construction of
  ``freesn_sim.response.ResponseTable.build`` with the array moved rigidly), cached on disk next
  to the simulator's tables;
* ``offset_mT``: a constant offset of this magnitude (random direction) on every sensor of every
  node — magnetised steel near the sensors, or a sensor offset — on top of the chip's own 5 µT;
* ``calibrate``: each node runs the zero-field calibration first
  (:func:`freesn_agent.localizer.calibration.estimate` on 64 frames at a random attitude with no
  connector) and its readings are corrected as the agent corrects them;
* ``stuck`` / ``dead``: sensors per frame returning a fixed random code (the HAL cannot tell) /
  failing their read (NaN, masked); a negative value −n means 1 … n, in equal parts;
* ``stuck_detector``: the agent's :class:`freesn_agent.localizer.calibration.StuckDetector` runs
  on a stream of ``frames`` readings of each frame's pose (fresh noise, re-quantised to the LSB,
  on every live sensor; a stuck chip repeats its code) and its verdict joins the dead mask.

:func:`case` generates frames of one condition (unseen struts, nodes of their own), calibrated
when the condition says so.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent.ids import Side
from freesn_agent.localizer.calibration import MagCalibration, StuckDetector, estimate
from freesn_agent.quat import random as random_quat
from freesn_agent.quat import to_matrix
from freesn_agent.spec import SPEC, ModuleSpec
from freesn_sim.field import EARTH_FIELD_W, ArrayPose, free_field, magnet_layout
from freesn_sim.response import GENERATOR, ResponseTable, TableGrid, _cache_dir
from freesn_sim.sensors import DEFAULT_PARAMS, Mlx90393ArrayModel
from freesn_sim.shell import ShellModel, ShellParams
from freesn_sim.variation import StrutVariation

from .datafile import LocalizerData
from .dataset import generate

F64 = NDArray[np.float64]
CAL_FRAMES = 64


@dataclass(frozen=True)
class Condition:
    name: str
    kappa_scale: float = 1.0
    shift_mm: float = 0.0
    tilt_deg: float = 0.0
    offset_mT: float = 0.0
    calibrate: bool = True
    stuck: int = 0
    dead: int = 0
    stuck_detector: bool = False

    def shell(self) -> ShellModel:
        p = ShellParams()
        if self.kappa_scale != 1.0:
            p = ShellParams(
                **{**asdict(p), "capacity_factor": p.capacity_factor * self.kappa_scale}
            )
        return ShellModel(p)

    @property
    def moved(self) -> bool:
        return self.shift_mm != 0.0 or self.tilt_deg != 0.0


NOMINAL = Condition("nominal")

#: the robustness suite (issue: model errors a real node has), one unseen strut each
ROBUSTNESS: tuple[Condition, ...] = (
    NOMINAL,
    Condition("shell saturation kappa x0.5", kappa_scale=0.5),
    Condition("array offset 0.5 mm", shift_mm=0.5),
    Condition("array tilt 2 deg", tilt_deg=2.0),
    Condition("sensor offset 0.5 mT, uncalibrated", offset_mT=0.5, calibrate=False),
    Condition("sensor offset 0.5 mT, calibrated", offset_mT=0.5),
    Condition("sensor offset 2 mT, uncalibrated", offset_mT=2.0, calibrate=False),
    Condition("sensor offset 2 mT, calibrated", offset_mT=2.0),
    Condition("1-3 stuck sensors", stuck=-3),
    Condition("1-3 stuck sensors, stuck detector", stuck=-3, stuck_detector=True),
)


# ---------------------------------------------------------------------------------- nodes


def make_nodes(rng: np.random.Generator, n: int, offset_T: float = 0.0) -> list[Mlx90393ArrayModel]:
    """``n`` simulated nodes (default sensor errors) with a planted offset of ``offset_T``."""
    nodes = [Mlx90393ArrayModel(rng, DEFAULT_PARAMS) for _ in range(n)]
    if offset_T:
        for nd in nodes:
            v = rng.normal(size=(42, 3))
            nd.offset = nd.offset + offset_T * v / np.linalg.norm(v, axis=1, keepdims=True)
    return nodes


def calibrate_nodes(
    nodes: Sequence[Mlx90393ArrayModel], rng: np.random.Generator, shell: ShellModel
) -> list[MagCalibration]:
    """The agent's zero-field calibration of each node (no connector, one random attitude)."""
    t1 = float(shell.T[1])
    out = []
    for nd in nodes:
        R_w_n = to_matrix(random_quat(1, rng))[0]
        b = np.broadcast_to(t1 * (R_w_n.T @ EARTH_FIELD_W), (42, 3))
        zero = np.stack([nd.codes(b) * nd.lsb for _ in range(CAL_FRAMES)])
        out.append(estimate(zero, module="sim"))
    return out


# ---------------------------------------------------------------------------------- tables


def _rot(axis: F64, angle: float) -> F64:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    out: F64 = np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K
    return out


def _motion(
    variation: StrutVariation, side: Side, shift_mm: float, tilt_deg: float
) -> tuple[F64, F64]:
    """``(R (3, 3), shift (3,) m)`` of one connector's rigid array motion (directions seeded by
    the strut and side, so both estimators and repeated runs see the same array)."""
    rng = np.random.default_rng(
        [0xA77A, variation.seed & 0xFFFFFFFF, variation.strut_id + 1, int(side)]
    )
    a = rng.uniform(0, 2 * math.pi)
    shift = shift_mm * 1e-3 * np.array([math.cos(a), math.sin(a), 0.0])
    b = rng.uniform(0, 2 * math.pi)
    R = _rot(np.array([math.cos(b), math.sin(b), 0.0]), math.radians(tilt_deg))
    if tilt_deg:
        m = SPEC.magnet
        layout, _ = magnet_layout(SPEC)
        ang = np.linspace(0, 2 * math.pi, 16, endpoint=False)
        rim = (
            layout[:, None, :]
            + 0.5 * m.diameter * np.stack([np.cos(ang), np.sin(ang), 0 * ang], -1)[None]
        ).reshape(-1, 3)
        rim[:, 2] = -0.5 * m.height  # the faces towards the shell
        drop = float(np.max(-(rim @ R.T)[:, 2] - 0.5 * m.height))
        shift = shift + np.array([0.0, 0.0, max(drop, 0.0)])
    return R, shift


def perturbed_table(
    variation: StrutVariation,
    side: Side,
    shell: ShellModel | None,
    spec: ModuleSpec = SPEC,
    tgrid: TableGrid | None = None,
    shift_mm: float = 0.0,
    tilt_deg: float = 0.0,
) -> ResponseTable:
    """A connector's response table with its array moved rigidly (module docstring); cached."""
    R, shift = _motion(variation, side, shift_mm, tilt_deg)
    return moved_table(variation, side, shell, R, shift, spec, tgrid)


def moved_table(
    variation: StrutVariation,
    side: Side,
    shell: ShellModel | None,
    R: F64,
    shift: F64,
    spec: ModuleSpec = SPEC,
    tgrid: TableGrid | None = None,
) -> ResponseTable:
    """A connector's response table with its array turned by ``R (3, 3)`` about the array's
    centre and moved by ``shift (3,)`` (m), both in the array frame V: a magnet point ``x``
    goes to ``R (x − c) + c + shift`` (``c`` the array centre at each gap); cached on disk."""
    tg = tgrid or TableGrid()
    R = np.asarray(R, dtype=np.float64)
    shift = np.asarray(shift, dtype=np.float64)
    h = hashlib.sha256()
    h.update(
        json.dumps(
            [GENERATOR, asdict(tg), None if shell is None else asdict(shell.params)],
            sort_keys=True,
            default=str,
        ).encode()
    )
    h.update(json.dumps(asdict(spec), sort_keys=True, default=str).encode())
    for a in (variation.remanence_scale, variation.offset, variation.height_offset, R, shift):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    h.update(np.int64(int(side)).tobytes())
    d = _cache_dir()
    path = d / f"perturbed-{h.hexdigest()[:24]}.npy" if d is not None else None
    shape = (len(tg.gap), len(tg.theta), len(tg.phi), 3)
    if path is not None and path.exists():
        vals = np.load(path, allow_pickle=False)
        if vals.shape == shape:
            return ResponseTable(vals, tg)
    theta = tg.theta.copy()
    theta[0], theta[-1] = 1e-4, math.pi - 1e-4
    phi = tg.phi
    rs = spec.sensor_radius
    T, P = np.meshgrid(theta, phi, indexing="ij")
    pts = rs * np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1).reshape(
        -1, 3
    )
    out = np.empty(shape, dtype=np.float32)
    for i, gap in enumerate(tg.gap):
        pose = ArrayPose(
            np.array([0.0, 0.0, 1.0]), 0.0, float(gap) - variation.side(side)[2], variation, side
        )
        pivot = np.array([0.0, 0.0, spec.node_radius + float(gap) + 0.5 * spec.magnet.height])

        def field(x: F64, pose: ArrayPose = pose, pivot: F64 = pivot) -> F64:
            xv = (x - pivot - shift) @ R + pivot
            b: F64 = free_field([pose], xv, spec) @ R.T
            return b

        b = field(pts).reshape(len(theta), len(phi), 3)
        if shell is not None:
            sp, nrm = shell.surface_points(None)
            br = np.sum(field(sp) * nrm, axis=-1)
            c = shell.correction_coefficients(br.reshape(shell.unit_grid.shape[:2]))
            b = b + shell.field_on_polar_grid(c, rs, theta, phi)
        out[i] = b
    if path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            with open(tmp, "wb") as fh:
                np.save(fh, out)
            os.replace(tmp, path)
        except OSError:
            pass
    return ResponseTable(out, tg)


# ---------------------------------------------------------------------------------- frames


def case(
    cond: Condition,
    n_arrays: int,
    samples: int,
    seed: int,
    struts: Sequence[int],
    variation_seed: int,
    n_nodes: int,
    frame_seed: int | None = None,
    **kw: Any,
) -> LocalizerData:
    """Frames of ``cond`` (module docstring): readings as the agent's localizer would get them
    (calibrated when ``cond.calibrate``; sensors the calibration flags are masked in ``dead``).

    ``seed`` makes the nodes (sensor errors, planted offsets, their zero-field calibration);
    ``frame_seed`` (default ``seed``) the poses and noise: other frames of the *same* nodes —
    the self-calibration's frames, disjoint from the evaluation's (:mod:`.selfcal_eval`)."""
    rng = np.random.default_rng([0xC0DE, seed])
    fseed = seed if frame_seed is None else frame_seed
    shell = cond.shell()
    nodes = make_nodes(rng, n_nodes, cond.offset_mT * 1e-3)
    cals = calibrate_nodes(nodes, rng, shell) if cond.calibrate else None
    table_fn = None
    if cond.moved:

        def table_fn(
            var: StrutVariation, side: Side, sh: ShellModel | None, spec: ModuleSpec, tg: TableGrid
        ) -> ResponseTable:
            return perturbed_table(var, side, sh, spec, tg, cond.shift_mm, cond.tilt_deg)

    common: dict[str, Any] = {
        "n_arrays": n_arrays,
        "strut_ids": struts,
        "variation_seed": variation_seed,
        "shell": shell,
        "nodes": nodes,
        "table_fn": table_fn,
        **kw,
    }
    if cond.stuck < 0 or cond.dead < 0:  # 1..|n| faulty sensors per frame: equal parts
        parts_n = -min(cond.stuck, cond.dead)
        parts = []
        for j in range(parts_n):
            n = samples // parts_n + (j < samples % parts_n)
            n_stuck = j + 1 if cond.stuck < 0 else cond.stuck
            n_dead = j + 1 if cond.dead < 0 else cond.dead
            parts.append(
                generate(n, seed=fseed + j, stuck_sensors=n_stuck, dead_sensors=n_dead, **common)
            )
        d = concat(parts)
        d.meta["variation_seed"] = variation_seed
    else:
        d = generate(
            samples, seed=fseed, stuck_sensors=cond.stuck, dead_sensors=cond.dead, **common
        )
    if cals is not None:
        assert d.node is not None
        r = d.readings.astype(np.float64)
        mask = d.dead.copy() if d.dead is not None else np.zeros((len(d), 42), dtype=bool)
        for j, cal in enumerate(cals):
            sel = d.node == j
            r[sel] = cal.apply(r[sel])
            mask[sel] |= cal.mask
        d.readings = r.astype(np.float32)
        d.dead = mask
    if cond.stuck_detector:
        d.dead = _detect_stuck(d, nodes, rng)
    d.meta = {**d.meta, "condition": asdict(cond)}
    return d


def _detect_stuck(
    d: LocalizerData, nodes: Sequence[Mlx90393ArrayModel], rng: np.random.Generator
) -> NDArray[np.bool_]:
    """The dead mask after the agent's stuck detector ran on each frame's emulated stream."""
    assert d.node is not None
    mask = d.dead.copy() if d.dead is not None else np.zeros((len(d), 42), dtype=bool)
    stuck = d.stuck if d.stuck is not None else np.zeros((len(d), 42), dtype=bool)
    for i in range(len(d)):
        nd = nodes[int(d.node[i])]
        det = StuckDetector()
        r = d.readings[i].astype(np.float64)
        for _ in range(det.frames):
            fresh = r + rng.standard_normal(r.shape) * nd.noise_sigma
            fresh = np.round(fresh / nd.lsb) * nd.lsb
            fresh[stuck[i]] = r[stuck[i]]
            out = det.apply(fresh)
        mask[i] |= ~np.isfinite(out).all(axis=1) & np.isfinite(r).all(axis=1)
    return mask


def concat(parts: list[LocalizerData]) -> LocalizerData:
    """Samples of several parts (same array count) as one data set."""

    def cat(name: str) -> Any:
        vals = [getattr(p, name) for p in parts]
        return None if any(v is None for v in vals) else np.concatenate(vals)

    return LocalizerData(
        readings=cat("readings"),
        p_n=cat("p_n"),
        n_arrays=cat("n_arrays"),
        triangle=cat("triangle"),
        sac=cat("sac"),
        magnet_height=cat("magnet_height"),
        heading=cat("heading"),
        strut_id=cat("strut_id"),
        dead=cat("dead"),
        meta={"parts": [p.meta for p in parts]},
        side=cat("side"),
        node=cat("node"),
        stuck=cat("stuck"),
    )
