"""Residual search: arrays the network missed, found in the field the refined arrays leave over.

At 12 arrays per node the shipped GCN (paper Sec. III-B) misses about 3 % of the arrays — all of
them weak ones (magnets lifted 4–5 mm, 1–4 mT at the nearest sensor) beside strong neighbours —
and it does not fire for them at any threshold (the C_k of the triangle holding a missed array
has a median of 0.18).  The physics explains them: after :meth:`.refine.Refiner.refine`, the
modelled field of the refined arrays and the fitted uniform background is subtracted from the
frame,

    r_m = b_m − Σ_j B̂_m(p_j, ψ_j, g_j) − R_m_n u                     (sensor frames, T),

and where ``r`` still holds a strut-array-shaped signal, that is an array.  :meth:`ResidualSearch.
extend`:

1. **gate** — only when some usable sensor (not clipped, not dead) at least ``gate_sep_deg``
   from every detection keeps ``|r_m| ≥ gate_T`` is anything more done (a frame that the
   refined arrays explain costs one table lookup).  Every direction is within 20.9° of one of
   the 42 sensors and arrays are ≥ 55° apart, so the sensor nearest a missed array is ≥ 34°
   from the others: 30° keeps it and leaves out the model error next to the refined arrays;
2. **propose** — the network runs again on the residual frame (clipped and dead sensors masked):
   with the strong arrays removed, a weak one is a lone array, what the network finds best.
   Proposals within ``min_sep_deg`` (the NMS angle, :mod:`.postprocess`) of a detection are
   dropped: there ``r`` is the refined array's own model error — except near a detection whose
   fit the refinement *rejected* (its field stays in ``r``): the nearest proposal restarts it
   (a network answer 10–20° off, further than a fit may move, mostly next to dead sensors);
3. **fit** — each proposal is started with the refiner's heading × gap grid *on the residual*
   (a matched filter over the response model, :meth:`.refine.Refiner._start`), then every array
   of the frame is fitted jointly by the refiner's Levenberg–Marquardt;
4. **accept** — by the refinement's own test (:meth:`.refine.Refiner.accept`: normalised
   residual RMS near the array ≤ ``max_rms``, moved ≤ ``max_move_deg`` from the proposal, gap
   inside the table).  A proposal that fails is dropped; the frame's other arrays keep the
   positions they had unless the joint fit accepts them too (it usually improves them, since the
   missed array's field no longer pulls on them).

The gate threshold is chosen on the lab's selection set (``freesn_lab.localizer.residual_select``:
the largest gate that changes no count of the open search, halved), never on the evaluation's
frames, and travels in the response file's ``meta["search"]``; the acceptance test is the
refinement's (``meta["refine"]``).  The search needs a refinement stage (no model, no
residual).  Cost: ``bench/bench_localizer.py`` (``pipeline_refined``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .postprocess import Detections
from .refine import Fit, Refiner, _rot
from .response_model import ResponseModel

F64 = NDArray[np.float64]
B64 = NDArray[np.bool_]


@dataclass(frozen=True)
class SearchSettings:
    """Gate, proposal and limits of the residual search (module docstring)."""

    gate_T: float = 0.5e-3  # T: |r_m| on some usable sensor before the network runs again …
    gate_sep_deg: float = 30.0  # … among the sensors this far from every detection
    min_sep_deg: float = 45.0  # proposals this close to a detection are its model error
    max_new: int = 3  # at most this many arrays added per frame

    @classmethod
    def from_meta(cls, meta: dict[str, Any]) -> SearchSettings:
        """Settings recorded in a response file's ``meta["search"]`` (defaults elsewhere)."""
        d = meta.get("search", {}) if isinstance(meta, dict) else {}
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class SearchResult:
    """What :meth:`ResidualSearch.extend` did to one frame (diagnostics)."""

    gated: bool = False  # the residual passed the gate (the network ran again)
    proposed: int = 0  # proposals far enough from every detection
    added: int = 0  # proposals accepted
    max_residual_T: float = 0.0  # max |r_m| over the usable sensors of the gate


class ResidualSearch:
    """The residual search for a :class:`~.refine.Refiner` (module docstring).

    ``network(readings (42, 3), dead (42,)) -> Detections`` is the localizer's network +
    post-processing without refinement (:meth:`.model.Localizer.detect`)."""

    def __init__(self, refiner: Refiner, settings: SearchSettings | None = None) -> None:
        self.refiner = refiner
        self.settings = settings or SearchSettings.from_meta(refiner.model.meta)
        self._cos_sep = math.cos(math.radians(self.settings.min_sep_deg))
        self._cos_gate = math.cos(math.radians(self.settings.gate_sep_deg))
        self.last = SearchResult()

    def residual(
        self, readings: F64, fit: Fit, models: list[ResponseModel] | None, ok: B64 | None = None
    ) -> F64:
        """``r (42, 3)`` (T, sensor frames; NaN readings → 0): the readings minus the field of
        the fit's arrays (those with ``ok``, default all) and its background."""
        ref = self.refiner
        k = len(fit.p_n)
        sel = np.ones(k, dtype=bool) if ok is None else ok
        meas = np.where(np.isfinite(readings), readings, 0.0)
        if sel.all() and fit.pred is not None:  # the fit's own prediction: no lookup
            out: F64 = meas - fit.pred
            return out
        mods = ref._models(models, k)
        f = np.broadcast_to(fit.background, (42, 3)).copy()
        if sel.any():
            R = _rot(fit)[sel]
            f += ref._field(R, fit.gap[sel], [m for m, s in zip(mods, sel, strict=True) if s]).sum(
                axis=0
            )
        out = meas - np.matmul(ref.R_m_n, f[..., None])[..., 0]
        return out

    def extend(
        self,
        network: Any,
        readings: F64,
        alive: B64,
        det: Detections,
        refined: Detections,
        models: list[ResponseModel | None] | None = None,
    ) -> tuple[Detections, list[ResponseModel | None] | None]:
        """The refined detections plus the arrays found in the residual (module docstring).

        ``det`` the network's detections, ``refined`` what :meth:`Refiner.refine` made of them
        (its :attr:`~.refine.Refiner.last` fit is used), ``models`` their response models as
        given to :meth:`Refiner.refine`.  Returns the detections (new ones appended, with the
        residual network's scores) and the models (None — the refiner's default — for a new
        array: its strut is not identified yet).

        A detection whose fit the refinement rejected keeps its field in the residual; the
        proposal nearest to it (within ``min_sep_deg``) replaces its start in the joint fit and
        its position when the joint fit passes the test there (a network answer 10–20° off, where
        a fit would have to move further than ``max_move_deg``)."""
        ref = self.refiner
        s = self.settings
        fit = ref.last
        self.last = res = SearchResult()
        n = len(det)
        if fit is None or len(fit.p_n) != n:
            return refined, models
        rs = ref.settings
        r = np.asarray(readings, dtype=np.float64)
        fin = np.isfinite(r)
        use = fin & alive[:, None] & (np.abs(np.where(fin, r, 0.0)) < rs.clip)
        usable: B64 = np.asarray(use.all(axis=1), dtype=bool)
        ok = fit.ok if len(fit.ok) == n else np.ones(n, dtype=bool)
        resid = self.residual(r, fit, ref._models(models, n), ok)
        gate = usable.copy()
        if ok.any():  # leave out the model error next to the arrays whose field was subtracted
            gate &= np.all(ref.sites @ refined.p_n[ok].T < self._cos_gate, axis=1)
        mag = np.linalg.norm(resid, axis=1)
        res.max_residual_T = float(np.max(mag[gate], initial=0.0))
        if res.max_residual_T < s.gate_T:
            return refined, models
        res.gated = True
        prop = network(np.where(usable[:, None], resid, np.nan), ~usable)
        if len(prop) == 0:
            return refined, models
        # each proposal: new (far from every detection), a restart of the nearest rejected
        # detection, or the model error of an accepted one (dropped)
        cos = prop.p_n @ refined.p_n.T if n else np.zeros((len(prop), 0))
        near = np.argmax(cos, axis=1) if n else np.zeros(len(prop), dtype=np.int64)
        close = cos[np.arange(len(prop)), near] >= self._cos_sep if n else np.zeros(len(prop), bool)
        new = np.flatnonzero(~close)[: s.max_new]
        restart: dict[int, int] = {}  # detection -> proposal
        for q in np.flatnonzero(close):
            j = int(near[q])
            if not ok[j] and j not in restart:
                restart[j] = int(q)
        res.proposed = len(new) + len(restart)
        if res.proposed == 0:
            return refined, models
        seeds = np.concatenate([np.array(list(restart.values()), dtype=np.int64), new])
        p_seed = prop.p_n[seeds]
        h_seed, g_seed = ref._start(resid, use, p_seed, [ref.model] * len(seeds))
        p0, h0, g0 = fit.p_n.copy(), fit.heading.copy(), fit.gap.copy()
        start = refined.p_n.copy()
        for i, j in enumerate(restart):
            p0[j], h0[j], g0[j], start[j] = p_seed[i], h_seed[i], g_seed[i], p_seed[i]
        m = len(restart)
        p0 = np.concatenate([p0, p_seed[m:]])
        h0 = np.concatenate([h0, h_seed[m:]])
        g0 = np.concatenate([g0, g_seed[m:]])
        start = np.concatenate([start, p_seed[m:]])
        mods_all: list[ResponseModel | None] = [*ref._models(models, n), *([None] * len(new))]
        k = len(p0)
        joint = ref.fit(r, alive, p0, mods_all, h0, g0, rs.max_iter + rs.iter_per_array * (k - 1))
        good = ref.accept(joint, start)
        new_ok = good[n:]
        fixed = np.array([good[j] for j in restart], dtype=bool)
        res.added = int(new_ok.sum()) + int(fixed.sum())
        if res.added == 0:
            return refined, models
        # a detection takes the joint fit where that passes; else what the refinement gave
        p_old = np.where(good[:n, None], joint.p_n[:n], refined.p_n)
        sel = np.flatnonzero(new_ok)
        out = Detections(
            np.concatenate([p_old, joint.p_n[n:][sel]]),
            np.concatenate([refined.score, prop.score[new][sel]]),
            np.concatenate([refined.triangle, prop.triangle[new][sel]]),
        )
        out_models = None if models is None else [*models, *([None] * len(sel))]
        return out, out_models
