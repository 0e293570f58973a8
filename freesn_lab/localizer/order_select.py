"""Table-LM with model-order selection by the fit: how many arrays, from the readings alone.

The table-LM baseline (:func:`.baselines.table_lm`) uses no network and no truth.  Counting the
arrays by a peak rule on ``|b|`` (a threshold and a separation) cannot be right: a weak array
(magnets lifted 4–5 mm, 1–3 mT at its nearest sensor) beside strong ones reads less than a strong
array's side lobes.  Here the count is chosen by the fit itself, forward selection on the
residual field (the idea of the agent's residual search, :mod:`freesn_agent.localizer.residual`,
with the strongest residual sensor in place of the network as the proposer):

1. **propose** — the usable sensor with the largest residual ``|r_m| = |b_m − B̂_m|`` (the
   readings minus the field and background of the arrays fitted so far; a sensor with a clipped
   axis counts as strong) at least :attr:`OrderSettings.sep_deg` from every fitted array;
   the search ends when it is below :attr:`OrderSettings.add_T` or below
   :attr:`OrderSettings.floor_factor` × the median residual on the sensors near the fitted
   arrays (offsets left on every sensor are no arrays);
2. **start** — one array at that sensor's direction, fitted alone to the residual on the
   sensors within :attr:`OrderSettings.local_deg` by Levenberg–Marquardt
   (:meth:`freesn_agent.localizer.refine.Refiner.fit`, the agent's LM on the response table)
   from four heading starts (0°, 90°, 180°, 270°; gap 1 mm), the lowest robust cost kept; again
   with the strut's own table once the fit says which array it is;
3. **accept** by the drop of the robust cost ``χ² = Σ ρ(r/σ)`` (Huber ρ, the refiner's noise
   model ``σ² = σ_n² + σ_o² + (ε|B̂|)²``) on the new array's near sensors *without the one that
   drops most* (:func:`loo_gain`: an array is a pattern over several sensors, a stuck sensor is
   one), at least :attr:`OrderSettings.min_gain`; the fit must stay within
   :attr:`OrderSettings.wander_deg` of its sensor and ``sep_deg`` from the other arrays.  A
   proposal on a fitted array restarts that array from it, or keeps both when the pair
   explains the frame better (the old fit sat between two arrays).  A rejected proposal
   excludes its sensor; :attr:`OrderSettings.max_rejects` in a row end the search (an accepted
   array clears the exclusions: every residual changed);
4. **fit jointly** — after each accepted array, every array from the sequential fits (the
   newest restarted alone if its fit stays poor), kept when it explains the frame better; an
   array that slides onto another (closer than ``sep_deg``) is rejected instead — two arrays
   soaking up one array's model error;
5. **polish** — a last joint fit with every array's identified table, poor fits restarted from
   the live sensors around them (a dead sensor under an array), every array tried at heading
   + 180° (+ 90°, 270° when poor); the count does not change here.

The thresholds ``add_T`` and ``min_gain`` are chosen on a held-out selection set
(:func:`select`: struts 200–202 of population 2, nodes of their own, never the evaluation's;
``python -m freesn_lab.localizer.order_select``) and recorded in :data:`CHOICE_RECORD`.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent.grid import grid
from freesn_agent.localizer.refine import Fit, Refiner, RefineSettings
from freesn_agent.localizer.response_model import ResponseModel

F64 = NDArray[np.float64]
B64 = NDArray[np.bool_]
ModelsFor = Callable[[F64], Sequence[ResponseModel]]


@dataclass(frozen=True)
class OrderSettings:
    """Proposal, start and acceptance of the forward selection (module docstring)."""

    add_T: float = 1.5e-3  # T: smallest residual |r_m| that proposes an array
    min_gain: float = 0.0  # robust-cost drop without the best sensor to accept it
    sep_deg: float = 45.0  # proposals this far from every fitted array (arrays are ≥ 55° apart)
    turn_rms: float = 1.5  # the last fit tries other headings of arrays with rms_near above
    local_deg: float = 40.0  # a proposal is fitted alone on the sensors this near its start
    wide_deg: float = 35.0  # the last restart of a poor fit also starts from sensors this near
    wander_deg: float = 45.0  # a proposal's fit stays this close to its sensor (a dead sensor
    # under the array: the nearest live ones are ≈ 35° away)
    max_arrays: int = 12
    max_rejects: int = 3  # rejected proposals in a row before the search stops
    starts_deg: tuple[float, ...] = (0.0, 90.0, 180.0, 270.0)
    gap0_mm: float = 1.0
    iter_single: int = 20  # LM iterations of a proposal alone on the residual
    iter_joint: int = 8  # … of the joint fit after each proposal
    iter_polish: int = 20  # … of the last joint fit
    rounds: int = 2  # search rounds: a further one on the polished frame's residual
    floor_factor: float = 2.0  # a proposal's |r_m| ≥ this × the median |r_m| near fitted arrays

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["starts_deg"] = list(self.starts_deg)
        return out


#: the choice of :func:`select` (module docstring) and its record: 14 subsets (1, 2, 5, 12
#: arrays without and with 1–3 dead sensors; the robustness conditions the target covers, one
#: array each), summed F1 per ``"add_mT/min_gain"``.  Lower thresholds lose nothing in-model but
#: add arrays where the shell's κ is off (κ × 0.5: F1 0.87 at 0.5 mT, 0.95 at 1.5, 1.0 at 2.0);
#: higher ones lose weak arrays (5 arrays: 0.98 at 2.0 mT).  The second search round is kept
#: because it does not lower the summed F1 at the chosen setting (``f1_sum_two_rounds``).
#: ``floor_factor`` 2 (chosen after, on the same set's seeds: 12 arrays with 1–3 dead sensors
#: and a 2 mT offset left uncalibrated, 20 frames each): F1 0.983 / 0.80 at 2, 0.966 / 0.86 at 3,
#: 0.983 / 0.29 without a floor (and 550 ms per frame searching offsets for arrays).
CHOICE = OrderSettings(add_T=0.0015, min_gain=0.0, rounds=2)
CHOICE_RECORD: dict[str, Any] = {
    "command": "python -m freesn_lab.localizer.order_select --samples 20",
    "rule": "highest summed F1 over the subsets, ties to the larger threshold and gain",
    "struts": [200, 201, 202],
    "variation_seed": 2,
    "nodes": 4,
    "seed": 5300,
    "samples_per_subset": 20,
    "f1_sum_by_setting": {
        "0.5/0": 13.8283,
        "1.0/0": 13.872,
        "1.5/0": 13.9137,
        "2.0/0": 13.9023,
        "2.5/0": 13.7614,
        "0.5/300": 13.8329,
        "1.0/300": 13.8075,
        "1.5/300": 13.8353,
        "2.0/300": 13.8344,
        "2.5/300": 13.7072,
    },
    "f1_sum_two_rounds": 13.9659,
    "rounds": 2,
}


# ---------------------------------------------------------------------------------- noise model


def robust_cost_per_sensor(s: RefineSettings, meas: F64, use: B64, pred: F64) -> F64:
    """Per sensor ``(42,)`` the refiner's robust cost ``Σ_axes ρ(r/σ)`` of ``pred − meas``
    (both ``(42, 3)`` T, sensor frames; unusable axes count 0): Huber ρ with knee
    ``s.huber``, ``σ² = σ_noise² + σ_offset² + (ε |pred_m|)²`` (:mod:`~freesn_agent.localizer.
    refine`'s weighting)."""
    noise = np.array([s.noise_xy, s.noise_xy, s.noise_z]) ** 2 + s.offset_sigma**2
    mag2 = np.einsum("ij,ij->i", pred, pred)[:, None]
    sig = np.sqrt(noise[None, :] + s.rel_error**2 * mag2)
    a = np.abs(pred - meas) / sig
    c = s.huber
    rho = np.where(a <= c, a * a, 2.0 * c * a - c * c)
    out: F64 = np.where(use, rho, 0.0).sum(axis=1)
    return out


def loo_gain(before: F64, after: F64) -> float:
    """The cost drop ``Σ_m (before_m − after_m)`` without the sensor that gains most."""
    d = before - after
    return float(d.sum() - d.max())


# ---------------------------------------------------------------------------------- the fit


@dataclass
class Step:
    """One proposal of the search (diagnostics and the selection's replay)."""

    peak_T: float  # |r_m| of the proposing sensor
    gain: float  # :func:`loo_gain` of the joint fit
    accepted: bool
    p_n: F64  # (k, 3) the arrays after this step (when accepted)
    share: float = 1.0  # the gain as a share of the near sensors' cost before


@dataclass
class Result:
    p_n: F64  # (k, 3)
    fit: Fit | None
    steps: list[Step]
    #: per proposal, its ``|r_m|`` and the arrays fitted before it: a run with a larger
    #: ``add_T`` stops at the first proposal below it with those arrays (:func:`stopped_at`)
    snapshots: list[tuple[float, F64]] = field(default_factory=list)


def stopped_at(res: Result, add_T: float) -> F64:
    """The arrays ``(k, 3)`` a run with threshold ``add_T`` (≥ the run's own) ends with: the
    same decisions until the first proposal under ``add_T`` (the threshold only stops the
    search); positions before the last joint fit."""
    for peak, P in res.snapshots:
        if peak < add_T:
            return P
    return res.p_n


class TableLM:
    """Table-LM with model-order selection (module docstring) on a :class:`Refiner`."""

    def __init__(self, ref: Refiner, settings: OrderSettings | None = None) -> None:
        self.ref = ref
        self.settings = settings or CHOICE
        self.sites = grid().sites

    def _usable(self, readings: F64, alive: B64) -> tuple[F64, B64, B64]:
        """``(meas (42, 3) NaN→0, use (42, 3) usable axes, clipped (42,) a live axis at the
        limit)``, as the refiner decides them."""
        fin = np.isfinite(readings)
        meas = np.where(fin, readings, 0.0)
        lim = np.abs(meas) >= self.ref.settings.clip
        use: B64 = fin & alive[:, None] & ~lim
        clipped: B64 = np.asarray((fin & lim).any(axis=1) & alive, dtype=bool)
        return meas, use, clipped

    def _single(
        self, resid: F64, use: B64, alive: B64, p: F64, model: ResponseModel
    ) -> tuple[Fit, float]:
        """One array alone on the residual from the heading starts, on the sensors within
        :attr:`OrderSettings.local_deg` of ``p`` (the field of arrays not fitted yet pulls
        less there): ``(fit, cost)``."""
        s = self.settings
        rr = np.where(use, resid, np.nan)
        local = alive & (self.sites @ p > math.cos(math.radians(s.local_deg)))
        best: Fit | None = None
        for h in s.starts_deg:
            f = self.ref.fit(
                rr,
                local,
                p[None],
                [model],
                np.array([math.radians(h)]),
                np.array([s.gap0_mm * 1e-3]),
                s.iter_single,
            )
            if best is None or f.cost < best.cost:
                best = f
        assert best is not None
        return best, best.cost

    def _restart(
        self,
        readings: F64,
        alive: B64,
        use: B64,
        meas: F64,
        fit: Fit,
        mods: Sequence[ResponseModel],
        wide: bool = False,
    ) -> Fit:
        """Arrays whose fit stays poor (``rms_near`` above the refiner's ``restart_rms``) started
        again alone on the readings minus the other arrays' fitted fields (four heading starts;
        ``wide``, the last pass: also from every live sensor within
        :attr:`OrderSettings.wide_deg` of it — a start from a side lobe when the sensor under the
        array is dead; else only the newest array), then every array jointly; the better frame
        kept."""
        bad = np.flatnonzero(fit.rms_near > self.ref.settings.restart_rms)
        if not wide:  # during the search: the newest array only (the last pass does all)
            bad = bad[bad == len(fit.p_n) - 1]
        if (len(fit.p_n) < 2 and not wide) or len(bad) == 0:
            return fit
        assert fit.pred is not None
        b, _ = self.ref.field_and_jacobian(fit.p_n, fit.heading, fit.gap, mods)  # (k, 42, 3)
        H, G, P = fit.heading.copy(), fit.gap.copy(), fit.p_n.copy()
        cos_wide = math.cos(math.radians(self.settings.wide_deg))
        for j in bad.tolist():
            rest = meas - (fit.pred - b[j])
            starts = [P[j]]
            if wide:
                near = (self.sites @ P[j] > cos_wide) & alive
                starts += list(self.sites[near])
            best: Fit | None = None
            best_c = math.inf
            for p0 in starts:  # compared on every sensor (the local sets differ)
                one, _ = self._single(rest, use, alive, p0, mods[j])
                assert one.pred is not None
                c = float(robust_cost_per_sensor(self.ref.settings, rest, use, one.pred).sum())
                if c < best_c:
                    best, best_c = one, c
            assert best is not None
            P[j], H[j], G[j] = best.p_n[0], best.heading[0], best.gap[0]
        again = self.ref.fit(readings, alive, P, mods, H, G, self.settings.iter_joint)
        return again if again.cost < fit.cost else fit

    def _turn(self, readings: F64, alive: B64, fit: Fit, mods: Sequence[ResponseModel]) -> Fit:
        """Each array tried at its heading + 180° (and + 90°, 270° when its fit stays poor,
        ``rms_near`` above :attr:`OrderSettings.turn_rms`) from the frame's fit, all arrays
        refitted jointly; the lowest cost kept (an array's field is nearly symmetric under a
        half turn, and its four starts were judged before its neighbours were fitted)."""
        s = self.settings
        poor = fit.rms_near > s.turn_rms
        for j in range(len(fit.p_n)):
            for dh in (math.pi, 0.5 * math.pi, -0.5 * math.pi) if poor[j] else (math.pi,):
                H = fit.heading.copy()
                H[j] += dh
                alt = self.ref.fit(readings, alive, fit.p_n, mods, H, fit.gap, s.iter_joint)
                if alt.cost < fit.cost:
                    fit = alt
        return fit

    def run(
        self,
        readings: F64,
        alive: B64,
        models_for: ModelsFor,
        settings: OrderSettings | None = None,
    ) -> Result:
        """Arrays in ``readings (42, 3)`` (T, sensor frames; NaN = no value) with usable
        sensors ``alive (42,)``; ``models_for(p (k, 3))`` gives each array's response model.
        Returns their unit vectors ``(k, 3)`` (node frame), the last fit and the steps."""
        s = settings or self.settings
        ref = self.ref
        meas, use, clipped = self._usable(np.asarray(readings, dtype=np.float64), alive)
        cos_sep = math.cos(math.radians(s.sep_deg))
        cos_near = math.cos(math.radians(ref.settings.near_deg))
        cos_wander = math.cos(math.radians(s.wander_deg))
        P = np.zeros((0, 3))
        H = np.zeros(0)
        G = np.zeros(0)
        pred = np.zeros((42, 3))  # the arrays' fields and backgrounds so far, sensor frames
        excluded = ~alive.copy()
        steps: list[Step] = []
        snapshots: list[tuple[float, F64]] = []
        rejects = restarts = 0
        fit: Fit | None = None
        for rnd in range(s.rounds):
            # a further round searches the polished frame's residual (clearer than the
            # sequential one: a weak array beside strong ones, a dead sensor under an array)
            n_before = len(P)
            if rnd > 0:
                excluded, rejects = ~alive, 0
            proposals = 0
            while (
                len(P) < s.max_arrays and rejects < s.max_rejects and proposals < 4 * s.max_arrays
            ):
                proposals += 1
                resid = np.where(use, meas - pred, 0.0)
                mag = np.sqrt(np.einsum("ij,ij->i", resid, resid))
                mag = np.where(clipped, np.maximum(mag, ref.settings.clip), mag)
                free = ~excluded
                if len(P):
                    free &= np.all(self.sites @ P.T < cos_sep, axis=1)
                # the residual floor around the fitted arrays: a peak must stand out of it
                # (offsets left on every sensor — an uncalibrated node — are no arrays)
                floor = 0.0
                if len(P):
                    around = np.any(self.sites @ P.T > cos_near, axis=1) & use.all(axis=1)
                    floor = float(np.median(mag[around])) if around.any() else 0.0
                mag = np.where(free, mag, 0.0)
                m = int(np.argmax(mag))
                snapshots.append((float(mag[m]), P.copy()))
                if mag[m] < max(s.add_T, s.floor_factor * floor):
                    break
                site = self.sites[m]
                m0 = models_for(site[None])[0]
                one, _ = self._single(resid, use, alive, site, m0)
                m1 = models_for(one.p_n)[0]
                if m1 is not m0:  # the strut's own table (asymmetric): start again from the fit
                    one, _ = self._single(resid, use, alive, one.p_n[0], m1)
                assert one.pred is not None
                # the gain on the new array's near sensors, without the one that gains most
                near = self.sites @ one.p_n[0] > cos_near
                before = robust_cost_per_sensor(ref.settings, meas, use, pred)[near]
                after = robust_cost_per_sensor(ref.settings, meas, use, pred + one.pred)[near]
                gain = loo_gain(before, after) if near.sum() > 1 else 0.0
                # … as a share of what there was to explain there (an array explains its own
                # field almost wholly; a model error's residual only in part)
                share = gain / max(loo_gain(before, np.zeros_like(before)), 1e-12)
                p1 = one.p_n[0]
                apart = bool(np.all(P @ p1 < cos_sep)) if len(P) else True
                ok = gain >= s.min_gain and apart and float(site @ p1) >= cos_wander
                steps.append(Step(float(mag[m]), gain, ok, np.concatenate([P, one.p_n]), share))
                if not ok and not apart and gain >= s.min_gain and restarts < s.max_arrays:
                    restarts += 1
                    # the proposal lands on a fitted array: that fit may be the wrong one (a start
                    # pulled by neighbours not fitted then) — restart it from the proposal
                    j = int(np.argmax(P @ p1))
                    P2, H2, G2 = P.copy(), H.copy(), G.copy()
                    P2[j], H2[j], G2[j] = p1, one.heading[0], one.gap[0]
                    mods = list(models_for(P2))
                    alt = ref.fit(readings, alive, P2, mods, H2, G2, s.iter_joint)
                    # … or keep both: the old fit may sit between two arrays
                    P3 = np.concatenate([P, one.p_n])
                    mods3 = list(models_for(P3))
                    H3, G3 = np.concatenate([H, one.heading]), np.concatenate([G, one.gap])
                    both = ref.fit(readings, alive, P3, mods3, H3, G3, s.iter_joint)
                    both = self._restart(readings, alive, use, meas, both, mods3, wide=True)
                    assert alt.pred is not None and both.pred is not None
                    now = robust_cost_per_sensor(ref.settings, meas, use, pred)
                    c_alt = robust_cost_per_sensor(ref.settings, meas, use, alt.pred)
                    c_both = robust_cost_per_sensor(ref.settings, meas, use, both.pred)
                    if (
                        _apart(both.p_n, cos_sep)
                        and loo_gain(now, c_both) >= s.min_gain
                        and (c_both.sum() < c_alt.sum())
                    ):
                        P, H, G, pred = both.p_n, both.heading, both.gap, both.pred
                        excluded, rejects = ~alive, 0
                        continue
                    if c_alt.sum() < now.sum():
                        P, H, G, pred = alt.p_n, alt.heading, alt.gap, alt.pred
                        continue  # the freed sensor may now propose the array the old fit hid
                if not ok:
                    excluded[m] = True
                    rejects += 1
                    continue
                last = (P, H, G, pred)
                P = np.concatenate([P, one.p_n])
                H = np.concatenate([H, one.heading])
                G = np.concatenate([G, one.gap])
                pred = pred + one.pred
                if len(P) > 1 and s.iter_joint > 0:
                    # every array jointly from the sequential fits; kept when it explains the frame
                    # better (the next proposal is made on its residual)
                    mods = list(models_for(P))
                    joint = ref.fit(readings, alive, P, mods, H, G, s.iter_joint)
                    joint = self._restart(readings, alive, use, meas, joint, mods)
                    assert joint.pred is not None
                    if not _apart(joint.p_n, cos_sep):
                        # the new array slid onto another: two arrays soaking up one array's
                        # model error, not two arrays
                        P, H, G, pred = last
                        excluded[m] = True
                        rejects += 1
                        continue
                    c_seq = robust_cost_per_sensor(ref.settings, meas, use, pred).sum()
                    c_joint = robust_cost_per_sensor(ref.settings, meas, use, joint.pred).sum()
                    if c_joint <= c_seq:
                        P, H, G, pred = joint.p_n, joint.heading, joint.gap, joint.pred
                # a new array changes every residual: rejected sensors may propose again
                excluded, rejects = ~alive, 0
            if rnd > 0 and len(P) == n_before:
                break
            if len(P) and s.iter_polish > 0:
                # the joint fit of every array from the sequential one (positions only: the count
                # is decided)
                mods = list(models_for(P))
                fit = ref.fit(readings, alive, P, mods, H, G, s.iter_polish)
                fit = self._restart(readings, alive, use, meas, fit, mods, wide=True)
                fit = self._turn(readings, alive, fit, mods)
                seq = robust_cost_per_sensor(ref.settings, meas, use, pred).sum()
                assert fit.pred is not None
                better = robust_cost_per_sensor(ref.settings, meas, use, fit.pred).sum() <= seq
                if better and _apart(fit.p_n, cos_sep):
                    P, H, G, pred = fit.p_n, fit.heading, fit.gap, fit.pred
        return Result(P, fit, steps, snapshots)


def _apart(p: F64, cos_sep: float) -> bool:
    """Are the unit vectors ``p (k, 3)`` pairwise further apart than ``arccos(cos_sep)``?"""
    c = p @ p.T
    return bool(np.all(c[np.triu_indices(len(c), 1)] < cos_sep))


# ---------------------------------------------------------------------------------- selection

SEED = 5300
#: the selection grid: the proposal threshold (mT) and the acceptance gain
ADD_MT = (0.5, 1.0, 1.5, 2.0, 2.5)
MIN_GAINS = (0.0, 300.0)


def selection_subsets() -> tuple[tuple[str, Any, int], ...]:
    """The selection set's subsets: the evaluation's kinds of frame (module docstring)."""
    from .conditions import NOMINAL, ROBUSTNESS, Condition

    dead = Condition("nominal", dead=-3)
    rows: list[tuple[str, Any, int]] = [
        (f"{n} arrays{', 1-3 dead' if c is dead else ''}", c, n)
        for n in (1, 2, 5, 12)
        for c in (NOMINAL, dead)
    ]
    # the robustness suite's conditions (one array) that the target covers: in-model after
    # calibration, or a model error the estimator should survive (not the uncalibrated offsets
    # and the undetected stuck sensors: faults no estimator here is asked to count through)
    for c in ROBUSTNESS[1:]:
        if "uncalibrated" in c.name or c.name == "1-3 stuck sensors":
            continue
        rows.append((c.name, c, 1))
    return tuple(rows)


def _identify(models: Any, d: Any, i: int) -> ModelsFor:
    def f(p: F64) -> Sequence[ResponseModel]:
        out: Sequence[ResponseModel] = models.identify(p, d, i)
        return out

    return f


def select(samples: int = 20, log: Any = None) -> dict[str, Any]:
    """``(add_T, min_gain)`` on the selection set: one run per gain at the lowest threshold,
    each larger threshold read off it exactly (:func:`stopped_at`); the rule: the highest
    summed F1 over the subsets, ties to the larger threshold and gain (fewer false arrays off
    the set)."""
    from . import baselines as bl
    from .residual_select import _frames
    from .response_file import SELECT_NODES, SELECT_STRUTS, SELECT_VARIATION_SEED
    from .train import match_metrics

    models = bl.Models(SELECT_VARIATION_SEED)
    tl = TableLM(bl.hybrid_refiner(models.nominal))
    t0 = time.perf_counter()
    per: dict[str, dict[str, float]] = {}
    for j, (name, cond, n) in enumerate(selection_subsets()):
        d = _frames(cond, n, samples, SEED + j)
        dead = d.dead if d.dead is not None else np.zeros((len(d), 42), dtype=bool)
        r = d.readings.astype(np.float64)
        row: dict[str, float] = {}
        for g in MIN_GAINS:
            st = replace(CHOICE, add_T=min(ADD_MT) * 1e-3, min_gain=g, rounds=1)
            runs = [
                tl.run(r[i], bl.usable(r[i], dead[i]), _identify(models, d, i), st)
                for i in range(len(d))
            ]
            for a in ADD_MT:
                est = [stopped_at(x, a * 1e-3) for x in runs]
                row[f"{a}/{g:.0f}"] = round(match_metrics(est, d)["f1"], 4)
        per[name] = row
        if log is not None:
            el = round(time.perf_counter() - t0, 1)
            log(json.dumps({"subset": name, "f1": row, "elapsed_s": el}))
    keys = list(next(iter(per.values())))
    total = {k: sum(r[k] for r in per.values()) for k in keys}
    best = max(keys, key=lambda k: (round(total[k], 4), *map(float, k.split("/"))))
    a, g = map(float, best.split("/"))
    # the further search round (a structural choice, not a threshold): kept only if it does
    # not lower the summed F1 at the chosen setting
    two = replace(CHOICE, add_T=a * 1e-3, min_gain=g, rounds=2)
    per2: dict[str, float] = {}
    for j, (name, cond, n) in enumerate(selection_subsets()):
        d = _frames(cond, n, samples, SEED + j)
        dead = d.dead if d.dead is not None else np.zeros((len(d), 42), dtype=bool)
        r = d.readings.astype(np.float64)
        est = [
            tl.run(r[i], bl.usable(r[i], dead[i]), _identify(models, d, i), two).p_n
            for i in range(len(d))
        ]
        per2[name] = round(match_metrics(est, d)["f1"], 4)
    rounds = 2 if sum(per2.values()) >= total[best] else 1
    if log is not None:
        log(json.dumps({"rounds_2_f1": per2, "rounds": rounds}))
    return {
        "add_T": a * 1e-3,
        "min_gain": g,
        "rounds": rounds,
        "selection": {
            "rule": "highest summed F1 over the subsets, ties to the larger threshold and gain",
            "thresholds_mT": list(ADD_MT),
            "gains": list(MIN_GAINS),
            "struts": list(SELECT_STRUTS),
            "variation_seed": SELECT_VARIATION_SEED,
            "nodes": SELECT_NODES,
            "seed": SEED,
            "samples_per_subset": samples,
            "f1_sum_by_setting": {k: round(v, 4) for k, v in total.items()},
            "f1_by_subset": {k: v[best] for k, v in per.items()},
            "f1_by_subset_two_rounds": per2,
            "f1_sum_two_rounds": round(sum(per2.values()), 4),
        },
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m freesn_lab.localizer.order_select", description=__doc__.splitlines()[0]
    )
    p.add_argument("--samples", type=int, default=20, help="frames per subset")
    a = p.parse_args(argv)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    print(json.dumps(select(a.samples, log), indent=2))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
