"""Domain randomisation of localizer training data: the model errors a real node has.

The nominal simulator (:mod:`.dataset`) draws poses, strut manufacturing variation and per-node
sensor errors; everything else — the shell's saturation, its permeability and thickness, the
magnet grade, where each array sits in its holder, the sensors' gain and misalignment spread,
offsets left after calibration, stuck chips — is fixed there at its nominal value.  A *world*
(:class:`World`) draws all of those once: one shell, one magnet grade, its own nodes; each
strut connector in it gets its own shift and tilt.  :func:`generate_randomised` spreads samples
over ``n_worlds`` worlds; ``LOCALIZER_TRAINING.md`` (next to this file) lists every range with
its source and says why it was chosen.

Cost: one world costs two response tables per strut (≈ 15 s CPU each at the default grid and
l_max 160); the tables are cached on disk (:func:`.conditions.perturbed_table`), the frames
themselves are table lookups.

The held-out *selection set* (:func:`selection_data`: struts :data:`SELECT_STRUTS` of variation
population :data:`SELECT_VARIATION_SEED`, worlds and nodes of its own) is what training uses to
pick a checkpoint; the evaluation (:mod:`.evaluate`: struts 100–102, population 1) never sees it,
and the selection set never sees the evaluation's struts or nodes.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from freesn_agent.ids import Side
from freesn_agent.spec import SPEC, ModuleSpec
from freesn_sim.response import ResponseTable, TableGrid
from freesn_sim.sensors import DEFAULT_PARAMS, Mlx90393ArrayModel, SensorParams
from freesn_sim.shell import ShellModel, ShellParams
from freesn_sim.variation import StrutVariation

from .conditions import perturbed_table
from .datafile import LocalizerData
from .dataset import generate

#: struts / variation population of the selection set (neither training nor evaluation uses them)
SELECT_STRUTS = (300, 301, 302)
SELECT_VARIATION_SEED = 3
SELECT_SEED = 7000

_SALT = 0xD0_4A14  # separates the world draws from every other use of a seed


@dataclass(frozen=True)
class Ranges:
    """Ranges of the randomised model errors (uniform unless marked log-uniform); sources in
    ``LOCALIZER_TRAINING.md``."""

    kappa_scale: tuple[float, float] = (0.4, 1.6)  # × ShellParams.capacity_factor, log-uniform
    mu_r: tuple[float, float] = (200.0, 3000.0)  # shell relative permeability, log-uniform
    thickness_m: tuple[float, float] = (0.0007, 0.0009)  # shell sheet thickness (m)
    remanence_T: tuple[float, float] = (1.28, 1.48)  # magnet grade N42 (min) … N52 (max), T
    shift_mm: tuple[float, float] = (0.0, 0.7)  # array shift in its holder, per connector
    tilt_deg: tuple[float, float] = (0.0, 3.0)  # array tilt in its holder, per connector
    gain_sigma: tuple[float, float] = (0.01, 0.03)  # per-axis sensitivity error 1σ, per node
    misalign_deg: tuple[float, float] = (0.5, 1.5)  # per-axis misalignment 1σ, per node
    residual_offset_T: float = 1.0e-3  # offset left after calibration, per-sample magnitude max
    residual_share: float = 0.6  # share of samples with a residual offset
    stuck_share: float = 0.15  # share of samples with 1–3 stuck sensors (random codes)

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


RANGES = Ranges()


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


@dataclass(frozen=True)
class World:
    """One draw of the model errors (module docstring); ``seed`` fixes the per-connector and
    per-node draws made from it."""

    seed: int
    kappa_scale: float
    mu_r: float
    thickness_m: float
    remanence_T: float
    gain_sigma: float
    misalign_deg: float
    ranges: Ranges = RANGES

    @staticmethod
    def draw(seed: int, ranges: Ranges = RANGES) -> World:
        r = ranges
        rng = np.random.default_rng([_SALT, int(seed)])
        return World(
            seed=int(seed),
            kappa_scale=_log_uniform(rng, *r.kappa_scale),
            mu_r=_log_uniform(rng, *r.mu_r),
            thickness_m=float(rng.uniform(*r.thickness_m)),
            remanence_T=float(rng.uniform(*r.remanence_T)),
            gain_sigma=float(rng.uniform(*r.gain_sigma)),
            misalign_deg=float(rng.uniform(*r.misalign_deg)),
            ranges=ranges,
        )

    def spec(self, spec: ModuleSpec = SPEC) -> ModuleSpec:
        """``spec`` with this world's shell thickness (the node radius stays: a is r_n − t)."""
        return replace(spec, shell_thickness=self.thickness_m)

    def shell(self, spec: ModuleSpec = SPEC) -> ShellModel:
        p = ShellParams()
        p = replace(p, mu_r=self.mu_r, capacity_factor=p.capacity_factor * self.kappa_scale)
        return ShellModel(p, self.spec(spec))

    def sensor_params(self, base: SensorParams = DEFAULT_PARAMS) -> SensorParams:
        return replace(
            base, mlx_gain_sigma=self.gain_sigma, mlx_misalign=math.radians(self.misalign_deg)
        )

    def connector_motion(self, variation: StrutVariation, side: Side) -> tuple[float, float]:
        """``(shift_mm, tilt_deg)`` of one connector's array in this world (deterministic; the
        directions come from :func:`.conditions.perturbed_table`)."""
        rng = np.random.default_rng(
            [_SALT, self.seed, variation.seed & 0xFFFFFFFF, variation.strut_id + 1, int(side)]
        )
        return float(rng.uniform(*self.ranges.shift_mm)), float(rng.uniform(*self.ranges.tilt_deg))

    def table(
        self,
        variation: StrutVariation,
        side: Side,
        shell: ShellModel | None,
        spec: ModuleSpec,
        tgrid: TableGrid,
    ) -> ResponseTable:
        """A connector's table in this world (the ``table_fn`` of :func:`.dataset.generate`):
        the strut's own variation with every magnet at this world's grade, moved in its
        holder."""
        shift, tilt = self.connector_motion(variation, side)
        scale = self.remanence_T / spec.magnet.remanence
        v = replace(variation, remanence_scale=variation.remanence_scale * scale)
        return perturbed_table(v, side, shell, spec, tgrid, shift, tilt)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        del d["ranges"]
        return d


def concat_padded(parts: Sequence[LocalizerData], meta: dict[str, Any]) -> LocalizerData:
    """Samples of ``parts`` (any array counts: per-array fields NaN / −1 padded) as one set."""
    a = max(p.max_arrays for p in parts)

    def pad(x: Any, fill: Any) -> Any:
        if x.shape[1] == a:
            return x
        shape = (x.shape[0], a - x.shape[1], *x.shape[2:])
        return np.concatenate([x, np.full(shape, fill, dtype=x.dtype)], axis=1)

    def cat(name: str, fill: Any = None) -> Any:
        vals = [getattr(p, name) for p in parts]
        if any(v is None for v in vals):
            return None
        return np.concatenate([pad(v, fill) if fill is not None else v for v in vals])

    return LocalizerData(
        readings=cat("readings"),
        p_n=cat("p_n", np.nan),
        n_arrays=cat("n_arrays"),
        triangle=cat("triangle", -1),
        sac=cat("sac", np.nan),
        magnet_height=cat("magnet_height", np.nan),
        heading=cat("heading", np.nan),
        strut_id=cat("strut_id", -1),
        dead=cat("dead"),
        meta=meta,
        side=cat("side", -1),
        node=cat("node"),
        stuck=cat("stuck"),
    )


def _split(n: int, shares: Sequence[float]) -> list[int]:
    """``n`` split by ``shares`` (sum 1) into integers summing to ``n``."""
    edges = np.round(np.cumsum([0.0, *shares]) * n).astype(int)
    edges[-1] = n
    return [int(b - a) for a, b in itertools.pairwise(edges)]


def generate_world(
    world: World,
    n_samples: int,
    strut_ids: Sequence[int],
    variation_seed: int,
    seed: int,
    multi_share: float = 0.5,
    n_nodes: int = 4,
    spec: ModuleSpec = SPEC,
    **kw: Any,
) -> LocalizerData:
    """``n_samples`` frames of one world: a share ``1 − multi_share`` with one array, the rest
    with 2–5; of both, :attr:`Ranges.stuck_share` with 1–3 stuck sensors; residual offsets on
    :attr:`Ranges.residual_share` (:func:`.dataset.generate` does the rest)."""
    r = world.ranges
    wspec = world.spec(spec)
    shell = world.shell(spec)
    node_rng = np.random.default_rng([_SALT, world.seed, 1])
    params = world.sensor_params()
    nodes = [Mlx90393ArrayModel(node_rng, params) for _ in range(n_nodes)]
    n_stuck = _split(n_samples, [1.0 - r.stuck_share, r.stuck_share])[1]
    n_single, n_multi = _split(n_samples - n_stuck, [1.0 - multi_share, multi_share])
    common: dict[str, Any] = {
        "strut_ids": strut_ids,
        "variation_seed": variation_seed,
        "shell": shell,
        "nodes": nodes,
        "spec": wspec,
        "table_fn": world.table,
        "residual_offset_T": r.residual_offset_T,
        "residual_share": r.residual_share,
        **kw,
    }
    cache: dict[tuple[int, int, int], ResponseTable] = {}

    def table(
        v: StrutVariation, side: Side, sh: ShellModel | None, sp: ModuleSpec, tg: TableGrid
    ) -> ResponseTable:  # the world's tables, once per call (the parts share them)
        key = (v.strut_id, v.seed, int(side))
        if key not in cache:
            cache[key] = world.table(v, side, sh, sp, tg)
        return cache[key]

    common["table_fn"] = table
    parts = []
    if n_single:
        parts.append(generate(n_single, n_arrays=1, seed=seed, **common))
    if n_multi:
        parts.append(generate(n_multi, n_arrays=(2, 5), seed=seed + 1, **common))
    for j, n in enumerate(_split(n_stuck, [1 / 3, 1 / 3, 1 / 3])):
        if n:
            arrays = (1, 5) if multi_share > 0 else 1
            parts.append(
                generate(n, n_arrays=arrays, seed=seed + 2 + j, stuck_sensors=j + 1, **common)
            )
    return concat_padded(parts, {"world": world.to_dict(), "parts": [p.meta for p in parts]})


def generate_randomised(
    n_samples: int,
    strut_ids: Sequence[int],
    variation_seed: int,
    seed: int,
    n_worlds: int = 12,
    struts_per_world: int = 2,
    multi_share: float = 0.5,
    ranges: Ranges = RANGES,
    **kw: Any,
) -> LocalizerData:
    """``n_samples`` frames spread evenly over ``n_worlds`` worlds (:meth:`World.draw` with seeds
    ``seed``, ``seed + 1``, …); world ``w`` uses ``struts_per_world`` struts of ``strut_ids`` in
    turn (so the tables stay at ``2 · n_worlds · struts_per_world``)."""
    struts = list(strut_ids)
    parts = []
    worlds = []
    for w, n in enumerate(_split(n_samples, [1.0 / n_worlds] * n_worlds)):
        world = World.draw(seed + w, ranges)
        worlds.append(world.to_dict())
        k = min(struts_per_world, len(struts))
        ids = [struts[(w * k + i) % len(struts)] for i in range(k)]
        if n:
            parts.append(
                generate_world(
                    world, n, ids, variation_seed, 10 * (seed + w), multi_share=multi_share, **kw
                )
            )
    meta = {
        "generator": "freesn_lab.localizer.randomise.generate_randomised",
        "n_samples": int(n_samples),
        "seed": int(seed),
        "n_worlds": int(n_worlds),
        "struts_per_world": int(struts_per_world),
        "strut_ids": struts,
        "variation_seed": int(variation_seed),
        "multi_share": float(multi_share),
        "ranges": ranges.to_dict(),
        "worlds": worlds,
    }
    return concat_padded(parts, meta)


def selection_data(samples: int = 1200, seed: int = SELECT_SEED) -> LocalizerData:
    """The held-out selection set (module docstring): half nominal physics (struts 300, 301),
    half randomised (two worlds of their own, strut 302); one array in half of each half, 2–5 in
    the rest."""
    n_nom = samples // 2
    n1 = n_nom // 2
    kw: dict[str, Any] = {"variation_seed": SELECT_VARIATION_SEED, "n_nodes": 4}
    nominal = [
        generate(n1, n_arrays=1, strut_ids=SELECT_STRUTS[:2], seed=seed, **kw),
        generate(n_nom - n1, n_arrays=(2, 5), strut_ids=SELECT_STRUTS[:2], seed=seed + 1, **kw),
    ]
    dr = generate_randomised(
        samples - n_nom,
        SELECT_STRUTS[2:],
        SELECT_VARIATION_SEED,
        seed + 100,
        n_worlds=2,
        struts_per_world=1,
    )
    return concat_padded(
        [*nominal, dr],
        {"selection_set": {"samples": samples, "seed": seed}, "parts": [p.meta for p in nominal]}
        | {"randomised": dr.meta},
    )
