"""Fair references for the localizer evaluation: table-LM, hybrid, oracle, CRLB with nuisances.

All fits use the agent's own fitting code (:class:`freesn_agent.localizer.refine.Refiner`) on
response models from the simulator's tables (:mod:`.response_file`):

* **table-LM** (:func:`table_lm`): no network, no truth.  Arrays are counted by the fit itself
  (:mod:`.order_select`): forward selection on the residual field — the strongest residual
  sensor proposes an array, fitted alone to the residual by Levenberg–Marquardt from four heading
  starts (0°, 90°, 180°, 270°; gap 1 mm), kept when it lowers the robust χ² on its near sensors
  (without the single best one) by the gain chosen on the selection set, then every array
  jointly; the old peak rule (:func:`table_lm_peaks`: greedy peaks of ``|b|`` above
  :data:`PEAK_T`, :data:`PEAK_SEP_DEG` apart, one joint fit) is kept for comparison;
* **hybrid**: the network's detections refined by :meth:`Refiner.refine` (fallback per
  detection);
* **oracle** (:func:`oracle`): LM started at the *true* pose with the true strut's table: the floor
  set by noise and the node's sensor errors for an estimator that knows the physics;
* **CRLB** (:func:`crlb`): ``sqrt`` of the angle block of ``(Jᵀ Σ⁻¹ J)⁻¹`` at the true pose, all
  arrays' (rotation, gap) and the background jointly, J the analytic Jacobian of the true strut's
  table, clipped and dead axes left out; three covariances ``Σ`` (nuisance parameters with
  Gaussian priors, linearised: the hybrid / Bayesian bound of a random nuisance):
  ``white`` — MLX90393 noise + quantisation LSB²/12; ``sensor`` — plus per-axis gain 1 %,
  misalignment 0.5° (small rotation of each sensor frame) and a 5 µT residual offset per axis
  (``freesn_sim.sensors.SensorParams``: the node's errors after calibration); ``strut`` — plus the
  manufacturing variation of the strut (the empirical covariance of the training struts' fields
  around the nominal one: the 8 training struts of :mod:`.train_cli`, both sides): the
  bound for an estimator that uses the nominal model.

Which table is "the strut's own" (hybrid, table-LM, oracle): the strut a detection belongs to is
known to the node once the identification (paper Sec. III-C) has decoded it; the evaluation takes
it from the ground truth (nearest true array within 10°; a detection near none gets the nominal
model).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace
from functools import cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent.grid import grid
from freesn_agent.ids import Side
from freesn_agent.localizer.options import DEFAULT_RESPONSE
from freesn_agent.localizer.refine import Refiner, RefineSettings
from freesn_agent.localizer.response_model import ResponseModel
from freesn_sim.sensors import DEFAULT_PARAMS, mlx_lsb
from freesn_sim.variation import StrutVariation

from .datafile import LocalizerData
from .order_select import CHOICE, CHOICE_RECORD, OrderSettings, TableLM
from .response_file import nominal_model, strut_model

F64 = NDArray[np.float64]

#: the former table-LM's peak rule (:func:`table_lm_peaks`), chosen on the selection set
#: (:func:`select_peaks` over 0.5–5 mT and 35–50°, 300 frames of 1, 2 and 5 arrays of struts
#: 200–202: F1 0.974 at 3 mT / 40°)
PEAK_T = 3.0e-3
PEAK_SEP_DEG = 40.0
LM_STARTS_DEG = (0.0, 90.0, 180.0, 270.0)
LM_ITER = 20
MATCH_DEG = 10.0


class Models:
    """Response models: the shipped nominal one (``models/response.npz``) and calibrated ones per
    (strut, variation population, side)."""

    def __init__(self, variation_seed: int) -> None:
        # the shipped file: the simulator's nominal table (the same numbers, tested) with the
        # refinement settings the lab chose on its selection set
        self.nominal = ResponseModel.load(DEFAULT_RESPONSE)
        self.variation_seed = variation_seed
        self._cache: dict[tuple[int, int], ResponseModel] = {}

    def strut(self, strut_id: int, side: int) -> ResponseModel:
        key = (int(strut_id), int(side))
        if key not in self._cache:
            self._cache[key] = strut_model(key[0], self.variation_seed, Side(key[1]))
        return self._cache[key]

    def true_models(
        self, keys: Sequence[tuple[int, int]], d: LocalizerData, i: int
    ) -> list[ResponseModel]:
        """The tables of the true arrays ``keys`` ``[(strut, side)]`` of frame ``i`` as the
        node knows them (oracle, CRLB): the calibrated strut tables."""
        return [self.strut(s, sd) for s, sd in keys]

    def identify(self, p: F64, d: LocalizerData, i: int) -> list[ResponseModel]:
        """Per estimate ``p (n, 3)``: the table of the true array it belongs to (docstring)."""
        k = int(d.n_arrays[i])
        if len(p) == 0 or k == 0 or d.strut_id is None or d.side is None:
            return [self.nominal] * len(p)
        ang = np.degrees(np.arccos(np.clip(p @ d.p_n[i, :k].T, -1.0, 1.0)))
        j = np.argmin(ang, axis=1)
        return [
            self.strut(int(d.strut_id[i, jj]), int(d.side[i, jj]))
            if ang[n, jj] <= MATCH_DEG
            else self.nominal
            for n, jj in enumerate(j)
        ]


def usable(readings: F64, dead: NDArray[np.bool_] | None) -> NDArray[np.bool_]:
    alive = np.asarray(np.isfinite(readings).all(axis=1))
    if dead is not None:
        alive = alive & ~dead
    out: NDArray[np.bool_] = alive
    return out


# ---------------------------------------------------------------------------------- table-LM


def peaks(readings: F64, alive: NDArray[np.bool_], thr: float, sep_deg: float) -> F64:
    """Unit vectors ``(k, 3)`` of the strongest sensors: ``|b| ≥ thr``, ``sep_deg`` apart."""
    sites = grid().sites
    mag = np.where(alive, np.linalg.norm(np.nan_to_num(readings), axis=1), 0.0)
    cos_sep = math.cos(math.radians(sep_deg))
    picked: list[int] = []
    for m in np.argsort(-mag):
        if mag[m] < thr:
            break
        if all(sites[m] @ sites[q] < cos_sep for q in picked):
            picked.append(int(m))
    return sites[picked]


def table_lm(
    ref: Refiner,
    readings: F64,
    alive: NDArray[np.bool_],
    models_for: Any,
    settings: OrderSettings | None = None,
) -> F64:
    """Table-LM estimates ``(k, 3)`` (module docstring: model-order selection by the fit,
    :class:`.order_select.TableLM`); ``models_for(p (k, 3))`` gives each array's response
    model."""
    return TableLM(ref, settings).run(readings, alive, models_for).p_n


def table_lm_settings() -> dict[str, Any]:
    """What ``freesn eval localizer`` records of the table-LM: the order selection's settings
    and how they were chosen (:data:`.order_select.CHOICE`, :data:`.order_select.CHOICE_RECORD`)."""
    return {"order_selection": CHOICE.to_dict(), "chosen": CHOICE_RECORD}


def table_lm_peaks(
    ref: Refiner,
    readings: F64,
    alive: NDArray[np.bool_],
    models_for: Any,
    thr: float = PEAK_T,
    sep_deg: float = PEAK_SEP_DEG,
) -> F64:
    """The former table-LM (module docstring): arrays counted by the peak rule, started there
    with the table identified at the peak; ``models_for(p0)`` gives each start's model."""
    p0 = peaks(readings, alive, thr, sep_deg)
    if len(p0) == 0:
        return p0
    mods = models_for(p0)
    best = None
    for h in LM_STARTS_DEG:
        f = ref.fit(
            readings,
            alive,
            p0,
            mods,
            np.full(len(p0), math.radians(h)),
            np.full(len(p0), 1e-3),
            LM_ITER + 2 * (len(p0) - 1),
        )
        if best is None or f.cost < best.cost:
            best = f
    assert best is not None
    out: F64 = best.p_n
    return out


def select_peaks(
    frames: Sequence[tuple[F64, NDArray[np.bool_], F64]], seps: Sequence[float] = (45.0,)
) -> tuple[float, float, float]:
    """``(thr, sep, F1)`` maximising the peak count F1 (within 25° of a truth) on selection
    frames ``(readings, alive, truth (k, 3))``."""
    best = (PEAK_T, PEAK_SEP_DEG, -1.0)
    for thr in (0.5e-3, 1e-3, 2e-3, 3e-3, 5e-3):
        for sep in seps:
            tp = fp = fn = 0
            for r, a, t in frames:
                p = peaks(r, a, thr, sep)
                if len(p) and len(t):
                    from scipy.optimize import linear_sum_assignment

                    ang = np.degrees(np.arccos(np.clip(p @ t.T, -1, 1)))
                    rr, cc = linear_sum_assignment(ang)
                    ok = int((ang[rr, cc] <= 25.0).sum())
                else:
                    ok = 0
                tp += ok
                fp += len(p) - ok
                fn += len(t) - ok
            f1 = 2 * tp / max(2 * tp + fp + fn, 1)
            if f1 > best[2]:
                best = (thr, sep, f1)
    return best


# ---------------------------------------------------------------------------------- oracle


def true_pose(d: LocalizerData, i: int) -> tuple[F64, F64, F64, list[tuple[int, int]]]:
    """``(p (k, 3), heading (k,), gap (k,) m, [(strut, side)])`` of frame ``i``."""
    k = int(d.n_arrays[i])
    assert d.heading is not None and d.magnet_height is not None
    assert d.strut_id is not None and d.side is not None
    vs = int(d.meta.get("variation_seed", d.meta.get("parts", [{}])[0].get("variation_seed", 0)))
    keys = [(int(d.strut_id[i, j]), int(d.side[i, j])) for j in range(k)]
    off = np.array([StrutVariation.draw(s, vs).height_offset[sd] for s, sd in keys])
    gap = np.maximum(0.0, d.magnet_height[i, :k] + off)
    return d.p_n[i, :k], d.heading[i, :k], gap, keys


def oracle(
    ref: Refiner, readings: F64, alive: NDArray[np.bool_], pose: Any, mods: list[ResponseModel]
) -> F64:
    p, h, g, _ = pose
    out: F64 = ref.fit(readings, alive, p, mods, h, g, 20).p_n
    return out


# ---------------------------------------------------------------------------------- CRLB


@cache
def _strut_deltas_models() -> tuple[ResponseModel, list[ResponseModel]]:
    from .train_cli import TRAIN_STRUTS, TRAIN_VARIATION_SEED

    nom = nominal_model()
    others = [strut_model(s, TRAIN_VARIATION_SEED, side) for s in TRAIN_STRUTS for side in Side]
    return nom, others


def _sigma_white() -> F64:
    lxy, lz = mlx_lsb(0, 1)
    p = DEFAULT_PARAMS
    noise = np.array([p.mlx_noise_xy, p.mlx_noise_xy, p.mlx_noise_z])
    out: F64 = noise**2 + np.array([lxy, lxy, lz]) ** 2 / 12.0
    return out


def crlb(
    ref: Refiner,
    readings: F64,
    alive: NDArray[np.bool_],
    pose: Any,
    mods: list[ResponseModel],
) -> dict[str, F64]:
    """Per array the angle bound (rad, ``(k,)``) under each covariance of the docstring."""
    p, h, g, _ = pose
    k = len(p)
    b, J = ref.field_and_jacobian(p, h, g, mods)  # (k, 42, 3), (k, 42, 3, 4)
    btot = b.sum(axis=0)  # (42, 3) sensor frames, without the background
    Jfull = np.concatenate(
        [np.transpose(J, (1, 2, 0, 3)).reshape(126, 4 * k), ref.R_m_n.reshape(126, 3)], axis=1
    )
    fs = 0.98 * min(DEFAULT_PARAMS.mlx_full_scale, 32767 * mlx_lsb(0, 1)[0])
    use = (np.isfinite(readings) & alive[:, None] & (np.abs(btot) < fs)).ravel()
    pr = DEFAULT_PARAMS
    white = np.diag(np.tile(_sigma_white(), 42))
    # gain (diag σ_g² b²), misalignment (σ_m² (|b|² I − b bᵀ) per sensor), offset (σ_o² I)
    gain = np.diag((pr.mlx_gain_sigma * btot.ravel()) ** 2)
    mis = np.zeros((126, 126))
    for m in range(42):
        bm = btot[m]
        mis[3 * m : 3 * m + 3, 3 * m : 3 * m + 3] = pr.mlx_misalign**2 * (
            bm @ bm * np.eye(3) - np.outer(bm, bm)
        )
    sensor = white + gain + mis + np.eye(126) * pr.mlx_offset**2
    # strut variation: empirical covariance of (strut − nominal) fields of the training struts
    nom, others = _strut_deltas_models()
    fn, _ = ref.field_and_jacobian(p, h, g, [nom] * k)
    strut = np.zeros((126, 126))
    for j in range(k):
        d = np.stack(
            [
                (
                    ref.field_and_jacobian(p[j : j + 1], h[j : j + 1], g[j : j + 1], [o])[0][0]
                    - fn[j]
                ).ravel()
                for o in others
            ]
        )
        strut += d.T @ d / len(others)
    out = {}
    for name, cov in (("white", white), ("sensor", sensor), ("strut", sensor + strut)):
        Ju = Jfull[use]
        C = cov[np.ix_(use, use)]
        F = Ju.T @ np.linalg.solve(C, Ju)
        V = np.linalg.pinv(F)
        dv = np.diag(V)[: 4 * k].reshape(k, 4)
        out[name] = np.sqrt(np.maximum(dv[:, 0] + dv[:, 1], 0.0))
    return out


def hybrid_refiner(model: ResponseModel, settings: RefineSettings | None = None) -> Refiner:
    """The agent's refiner (the shipped settings) without warm starts (i.i.d. frames)."""
    s = settings or RefineSettings.from_meta(model.meta)
    return Refiner(model, replace(s, warm_deg=0.0))
