"""Localizer datasets from the simulator: ``freesn sim dataset``.

A sample is one node with ``n`` connector arrays on it: positions uniform on the sphere (at least
``min_separation_deg`` apart), headings uniform, magnet heights uniform in the attached range,
each array one connector (side) of a strut drawn from ``strut_ids``; the node's world attitude is
uniform (it sets the earth's field in the node frame).  The 42×3 readings go through
:class:`freesn_sim.sensors.Mlx90393ArrayModel` of one of ``n_nodes`` simulated nodes.

Speed: a sample interpolates the single-array :class:`freesn_sim.response.ResponseTable` of each
array instead of solving the shell model, and superposes the arrays linearly (the interaction of
two arrays through the shell's saturation is left out; ``tests/test_sim_dataset.py`` measures the
difference).  Tables are cached (:func:`freesn_sim.response.response_table`), so equal inputs give
byte-identical datasets with or without a cache.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent.errors import ConfigError
from freesn_agent.frames import vehicle_matrix
from freesn_agent.grid import grid
from freesn_agent.ids import Side
from freesn_agent.quat import random as random_quat
from freesn_agent.quat import to_matrix
from freesn_agent.spec import SPEC, ModuleSpec
from freesn_sim.field import EARTH_FIELD_W
from freesn_sim.progress import Progress
from freesn_sim.response import (
    GENERATOR,
    ResponseTable,
    TableGrid,
    attached_height_range,
    response_table,
)
from freesn_sim.sensors import DEFAULT_PARAMS, Mlx90393ArrayModel, SensorParams
from freesn_sim.shell import ShellModel
from freesn_sim.variation import StrutVariation

from .datafile import LocalizerData, labels_from_p_n

F64 = NDArray[np.float64]

# ---------------------------------------------------------------------- sampling


def random_unit(rng: np.random.Generator, n: int) -> F64:
    """``n`` unit vectors uniform on the sphere ``(n, 3)``."""
    v = rng.standard_normal((n, 3))
    out: F64 = v / np.linalg.norm(v, axis=1, keepdims=True)
    return out


def draw_positions(
    rng: np.random.Generator, counts: NDArray[np.int64], min_sep: float, max_arrays: int
) -> F64:
    """``(M, A, 3)`` positions (NaN padded): ``counts[i]`` uniform unit vectors per sample, any
    two at least ``min_sep`` rad apart (random sequential addition, restarting a sample that
    jams)."""
    m = len(counts)
    out = np.full((m, max_arrays, 3), np.nan)
    out[:, 0] = random_unit(rng, m)
    cos_max = math.cos(min_sep)
    for i in np.flatnonzero(counts > 1):
        n = int(counts[i])
        for _attempt in range(1000):
            pts = [out[i, 0]]
            tries = 0
            while len(pts) < n and tries < 2000:
                tries += 1
                c = random_unit(rng, 1)[0]
                if all(float(np.dot(c, q)) <= cos_max for q in pts):
                    pts.append(c)
            if len(pts) == n:
                out[i, :n] = np.array(pts)
                break
            out[i, 0] = random_unit(rng, 1)[0]
        else:  # pragma: no cover - only for packings that are nearly impossible
            raise ConfigError(
                f"n_arrays: cannot place {n} arrays {math.degrees(min_sep):.0f}° apart"
            )
    return out


@contextlib.contextmanager
def positions_drawn_by(draw: Callable[..., F64]) -> Iterator[None]:
    """Within the block, :func:`draw_positions` is ``draw`` (same signature) — for the lab's
    controlled placements (the evaluation's icosahedra, the close-pair study); restored after."""
    global draw_positions
    orig = draw_positions
    draw_positions = draw
    try:
        yield
    finally:
        draw_positions = orig


def icosahedral_positions(
    rng: np.random.Generator, counts: NDArray[np.int64], max_arrays: int, jitter_deg: float = 3.0
) -> F64:
    """``(M, A, 3)`` positions (NaN padded): ``counts[i]`` ≤ 12 distinct vertices of a randomly
    rotated icosahedron, each moved by ≤ ``jitter_deg`` in a random tangent direction.

    Random sequential addition (:func:`draw_positions`) jams near the 55° packing limit with 10
    or more arrays; icosahedron vertices are 63.4° apart, so a 3° jitter keeps any two ≥ 57°
    apart.  The same draw as the evaluation's 10–12-array cases (``evaluate.case_data``).
    """
    from freesn_agent.quat import random as random_quat

    if np.any(counts > 12):
        raise ConfigError("icosahedral placement holds at most 12 arrays")
    m = len(counts)
    out = np.full((m, max_arrays, 3), np.nan)
    ico = grid().sites[:12]  # the grid's first 12 sites are the icosahedron's vertices
    R = to_matrix(random_quat(m, rng))
    for i in range(m):
        n = int(counts[i])
        v = ico[rng.permutation(12)[:n]] @ R[i].T
        j = rng.normal(0.0, 1.0, v.shape)
        j -= np.sum(j * v, axis=1, keepdims=True) * v  # tangent to the sphere at v
        j *= (
            math.radians(jitter_deg) * rng.random((n, 1)) / np.linalg.norm(j, axis=1, keepdims=True)
        )
        v = v + j
        out[i, :n] = v / np.linalg.norm(v, axis=1, keepdims=True)
    return out


def _parse_counts(n_arrays: int | tuple[int, int]) -> tuple[int, int]:
    if isinstance(n_arrays, int | np.integer):
        lo = hi = int(n_arrays)
    else:
        lo, hi = (int(x) for x in n_arrays)
    if not 1 <= lo <= hi <= 12:
        raise ConfigError(f"n_arrays must lie in 1..12 (min ≤ max), got {n_arrays}")
    return lo, hi


def generate(
    n_samples: int,
    n_arrays: int | tuple[int, int] = 1,
    strut_ids: Sequence[int] = (0, 1, 2, 3, 4),
    seed: int = 0,
    min_separation_deg: float = 55.0,
    height_range: tuple[float, float] | None = None,
    dead_sensors: int = 0,
    stuck_sensors: int = 0,
    shell: bool | ShellModel = True,
    n_nodes: int = 1,
    variation_seed: int = 0,
    sensor_params: SensorParams = DEFAULT_PARAMS,
    gain_sel: int = 0,
    res: int = 1,
    earth_field_w: Sequence[float] = tuple(EARTH_FIELD_W),
    spec: ModuleSpec = SPEC,
    tgrid: TableGrid | None = None,
    chunk: int = 4096,
    nodes: Sequence[Mlx90393ArrayModel] | None = None,
    table_fn: Callable[..., ResponseTable] | None = None,
    residual_offset_T: float = 0.0,
    residual_share: float = 1.0,
    placement: str = "random",
) -> LocalizerData:
    """Simulate ``n_samples`` localizer samples (module docstring); returns :class:`LocalizerData`.

    ``n_arrays``: arrays per sample, an int or ``(min, max)`` drawn uniformly per sample.
    ``strut_ids``: the strut population (variations from ``(strut_id, variation_seed)``); arrays
    in one sample belong to different struts when there are enough struts.  ``height_range``:
    magnet heights (m), default :func:`attached_height_range`.  ``dead_sensors`` /
    ``stuck_sensors``: sensors per sample with an I2C error (NaN, ``dead`` mask) / a stuck code.
    ``shell``: ``True`` (default model), ``False`` (free space) or a :class:`ShellModel`.
    ``n_nodes``: simulated nodes whose per-sensor errors the samples share (round-robin by rng);
    ``nodes``: use these sensor models instead (the evaluation plants offsets in them and
    calibrates them; ``n_nodes`` is then ``len(nodes)``).  ``table_fn``: builds a connector's table
    instead of :func:`freesn_sim.response.response_table` (same arguments; the robustness suite's
    shifted and tilted arrays).  ``residual_offset_T`` (default 0: none): a share
    ``residual_share`` of the samples gets a constant field disturbance at every sensor, random
    direction per sensor, magnitude uniform in ``[0, residual_offset_T]`` per sample — the offset
    left after calibration (magnetised steel, offset drift; :mod:`.randomise`).  ``placement``:
    ``"random"`` (random sequential addition ``min_separation_deg`` apart) or ``"icosahedral"``
    (:func:`icosahedral_positions`, for 6–12 arrays; ``min_separation_deg`` unused).  The result
    records the connector side and node of every sample and depends only on the arguments
    (byte-identical files for equal arguments).
    """
    if n_samples < 1:
        raise ConfigError(f"n_samples must be ≥ 1, got {n_samples}")
    lo, hi = _parse_counts(n_arrays)
    struts = [int(s) for s in strut_ids]
    if not struts or any(s < 0 for s in struts):
        raise ConfigError(f"strut_ids must be non-empty and ≥ 0, got {strut_ids}")
    hr = attached_height_range(spec) if height_range is None else tuple(height_range)
    if not (spec.magnet_height_min <= hr[0] <= hr[1] <= spec.magnet_height_max):
        raise ConfigError(
            f"height_range {hr} must lie within Table I's "
            f"[{spec.magnet_height_min}, {spec.magnet_height_max}] m"
        )
    if not 0 <= dead_sensors + stuck_sensors <= 42:
        raise ConfigError("dead_sensors + stuck_sensors must lie in 0..42")
    if nodes is not None:
        n_nodes = len(nodes)
    if n_nodes < 1:
        raise ConfigError(f"n_nodes must be ≥ 1, got {n_nodes}")
    if residual_offset_T < 0.0 or not 0.0 <= residual_share <= 1.0:
        raise ConfigError("residual_offset_T must be ≥ 0 and residual_share in [0, 1]")
    if placement not in ("random", "icosahedral"):
        raise ConfigError(f"placement must be 'random' or 'icosahedral', got {placement!r}")
    if shell is True:
        shell_model: ShellModel | None = ShellModel(spec=spec)
    elif shell is False:
        shell_model = None
    else:
        shell_model = shell
    tg = tgrid or TableGrid()

    ss = np.random.SeedSequence(int(seed))
    # a fourth stream (drawn only with residual offsets) leaves the first three unchanged
    r_pose, r_node, r_fault, r_resid = (np.random.default_rng(s) for s in ss.spawn(4))
    m = int(n_samples)
    # ---- ground truth draws (all vectorised, fixed order) ----
    counts = r_pose.integers(lo, hi + 1, m) if hi > lo else np.full(m, lo, dtype=np.int64)
    if placement == "icosahedral":
        p_n = icosahedral_positions(r_pose, counts, hi)
    else:
        p_n = draw_positions(r_pose, counts, math.radians(min_separation_deg), hi)
    heading = r_pose.uniform(-math.pi, math.pi, (m, hi))
    height = r_pose.uniform(hr[0], hr[1], (m, hi))
    if len(struts) >= hi:
        keys = r_pose.random((m, len(struts)))
        strut_idx = np.argsort(keys, axis=1)[:, :hi]  # distinct struts per sample
    else:
        strut_idx = r_pose.integers(0, len(struts), (m, hi))
    sides = r_pose.integers(0, 2, (m, hi))
    q_w_n = random_quat(m, r_pose)
    node_of = r_pose.integers(0, n_nodes, m)
    slots = np.arange(hi)[None, :] < counts[:, None]
    p_n[~slots] = np.nan
    heading[~slots] = np.nan
    height[~slots] = np.nan
    strut_arr = np.where(slots, np.asarray(struts)[strut_idx], -1)

    # ---- nodes and tables ----
    if nodes is None:
        nodes = [
            Mlx90393ArrayModel(r_node, sensor_params, gain_sel=gain_sel, res=res)
            for _ in range(n_nodes)
        ]
    build = table_fn or response_table
    variations = {s: StrutVariation.draw(s, variation_seed, spec) for s in set(strut_arr[slots])}
    tables: dict[tuple[int, int], ResponseTable] = {}
    want = [
        (s, side)
        for s in sorted(variations)
        for side in (Side.LOWER, Side.UPPER)
        if np.any((strut_arr == s) & (sides == int(side)))
    ]
    with Progress(len(want), "dataset: response tables", unit="tables") as prog:
        for s, side in want:
            tables[(s, int(side))] = build(variations[s], side, shell_model, spec, tg)
            prog.advance()
    t1 = float(shell_model.T[1]) if shell_model is not None else 1.0
    b_earth_w = np.asarray(earth_field_w, dtype=np.float64)

    sites = grid().sites  # (42, 3)
    readings = np.empty((m, 42, 3), dtype=np.float32)
    dead = np.zeros((m, 42), dtype=bool)
    stuck = np.zeros((m, 42), dtype=bool)
    prog = Progress(m, "dataset: frames", unit="frames")
    for c0 in range(0, m, chunk):
        c1 = min(m, c0 + chunk)
        n = c1 - c0
        R_w_n = to_matrix(q_w_n[c0:c1])  # (n, 3, 3)
        b = np.broadcast_to(
            t1 * np.einsum("nji,j->ni", R_w_n, b_earth_w)[:, None, :], (n, 42, 3)
        ).copy()
        for a in range(hi):
            sl = slots[c0:c1, a]
            if not sl.any():
                continue
            idx = np.flatnonzero(sl)
            R = vehicle_matrix(p_n[c0 + idx, a], heading[c0 + idx, a])  # (k, 3, 3)
            v = np.einsum("kji,mj->kmi", R, sites)  # sensor directions in the array frame
            for key, table in tables.items():
                sel = (strut_arr[c0 + idx, a] == key[0]) & (sides[c0 + idx, a] == key[1])
                if not sel.any():
                    continue
                k = idx[sel]
                off = variations[key[0]].height_offset[key[1]]
                gap = np.maximum(0.0, height[c0 + k, a] + off)
                vv = v[sel].reshape(-1, 3)
                bv = table.lookup(vv, np.repeat(gap, 42)).reshape(len(k), 42, 3)
                b[k] += np.einsum("kij,kmj->kmi", R[sel], bv)
        if residual_offset_T > 0.0:
            # residual offset after calibration: a per-sample constant field at each sensor
            hit = r_resid.random(n) < residual_share
            mag = r_resid.uniform(0.0, residual_offset_T, n) * hit
            b += mag[:, None, None] * random_unit(r_resid, n * 42).reshape(n, 42, 3)
        # ---- sensors ----
        out = np.empty((n, 42, 3))
        for j, node in enumerate(nodes):
            sel = node_of[c0:c1] == j
            if sel.any():
                out[sel] = node.codes(b[sel]) * node.lsb
        if dead_sensors or stuck_sensors:
            perm = np.argsort(r_fault.random((n, 42)), axis=1)
            dmask = np.zeros((n, 42), dtype=bool)
            np.put_along_axis(dmask, perm[:, :dead_sensors], True, axis=1)
            if stuck_sensors:
                smask = np.zeros((n, 42), dtype=bool)
                np.put_along_axis(
                    smask, perm[:, dead_sensors : dead_sensors + stuck_sensors], True, axis=1
                )
                lsb = nodes[0].lsb
                code = r_fault.integers(nodes[0].code_min, nodes[0].code_max + 1, (n, 42, 3))
                out = np.where(smask[:, :, None], code * lsb, out)
                stuck[c0:c1] = smask
            out[dmask] = np.nan
            dead[c0:c1] = dmask
        readings[c0:c1] = out.astype(np.float32)
        prog.advance(n)
    prog.close()

    tri, sac = labels_from_p_n(p_n)
    meta: dict[str, Any] = {
        "generator": GENERATOR,
        "seed": int(seed),
        "n_samples": m,
        "n_arrays": [lo, hi],
        "strut_ids": struts,
        "variation_seed": int(variation_seed),
        "min_separation_deg": float(min_separation_deg),
        "placement": placement,
        "height_range_m": [float(hr[0]), float(hr[1])],
        "dead_sensors": int(dead_sensors),
        "stuck_sensors": int(stuck_sensors),
        "residual_offset_T": float(residual_offset_T),
        "residual_share": float(residual_share),
        "n_nodes": int(n_nodes),
        "shell": None if shell_model is None else asdict(shell_model.params),
        "mlx": {"gain_sel": gain_sel, "res": res},
        "sensor_params": asdict(sensor_params),
        "earth_field_w_T": [float(x) for x in b_earth_w],
        "table_grid": asdict(tg),
    }
    return LocalizerData(
        readings=readings,
        p_n=p_n,
        n_arrays=counts.astype(np.int64),
        triangle=tri,
        sac=sac,
        magnet_height=height,
        heading=heading,
        strut_id=strut_arr.astype(np.int64),
        dead=dead,
        meta=meta,
        side=np.where(slots, sides, -1).astype(np.int64),
        node=node_of.astype(np.int64),
        stuck=stuck,
    )
