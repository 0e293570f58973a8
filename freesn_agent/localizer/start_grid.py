"""The refinement's start grid: each array's best (heading, gap) before Levenberg–Marquardt.

Step 1 of :meth:`.refine.Refiner.refine` (module docstring of :mod:`.refine`): each array starts at
the network's ``p_n`` with the heading ψ and gap g of the best of a small grid —
:attr:`~.refine.RefineSettings.headings` headings over 180° (the nominal array's field is
symmetric under a half turn; twice as many over 360° for a calibrated, asymmetric table) times
:attr:`~.refine.RefineSettings.gaps_mm` — judged by the robust cost of the LM's noise model
(``σ² = σ_noise² + σ_offset² + (ε|B̂|)²``, each normalised square capped at ``(10 c_Huber)²``)
on the usable axes of the sensors within :attr:`~.refine.RefineSettings.near_deg` of the array.

A sensor's polar angle in the array frame is ``arccos(s · p)`` under every heading, so its θ cell
is found once; only φ turns with the heading (:meth:`.fit_kernel.FitKernel.start_field`, on the
table interpolated once at the grid's gaps).  The cost is evaluated with the (heading, gap)
candidates as the last axis, ``(sensor, axis, h · g)``, so that every numpy call runs over the 32
candidates rather than over 3 axes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from .fit_kernel import frame_rows as _frames
from .fit_kernel import kernel_of
from .response_model import ResponseModel

if TYPE_CHECKING:
    from .refine import RefineSettings

F64 = NDArray[np.float64]
B64 = NDArray[np.bool_]

#: the start grid: headings (rad), ``[cos sin; sin −cos]`` per heading ``(2h, 2)``,
#: ``M (h, 3, 3)`` with ``[n e p] M = R_n_v``, gaps (m)
Grid = tuple[F64, F64, F64, tuple[float, ...]]


class StartGrid:
    """Best (heading, gap) per array (module docstring) for a refiner's settings and sensors:
    ``sites (42, 3)`` unit vectors, ``R_m_n (42, 3, 3)`` node → sensor frames, ``noise (3,)``
    T² per sensor axis (white noise and residual offset)."""

    def __init__(self, settings: RefineSettings, sites: F64, R_m_n: F64, noise: F64) -> None:
        self.settings = settings
        self.sites = sites
        self.R_m_n = R_m_n
        self._sites_t = np.ascontiguousarray(sites.T)  # (3, 42)
        self._noise = noise
        self._cos_near = math.cos(math.radians(settings.near_deg))
        self._e2_cap = (10.0 * settings.huber) ** 2
        self._grids: dict[bool, Grid] = {}

    def best(
        self, meas: F64, use: B64, p0: F64, models: Sequence[ResponseModel]
    ) -> tuple[F64, F64]:
        """Best heading ``(k,)`` rad and gap ``(k,)`` m of ``k`` arrays at unit vectors ``p0
        (k, 3)`` with response ``models[j]``, on readings ``meas`` — ``(42, 3)`` T sensor frames,
        or ``(k, 42, 3)``: array j judged on ``meas[j]`` (the readings minus the other arrays'
        fields) — and usable axes ``use (42, 3)``.

        All arrays in one pass over the (array, near sensor) pairs: the pairs' costs, then one
        sum per array (``np.add.reduceat``)."""
        s = self.settings
        hs, CS, M, gaps = self.grid(all(m.fold for m in models))
        nh, ng, k = len(hs), len(gaps), len(p0)
        F = _frames(p0)  # (k, 3, 3) columns north, east, p
        A3 = np.matmul(np.swapaxes(F, 1, 2), self._sites_t)  # (k, 3, 42): s·n, s·e, s·p
        near = A3[:, 2] > self._cos_near  # (k, 42)
        J, S = np.nonzero(near)  # the (array, sensor) pairs, array by array
        abz = A3[J, :, S]  # (P, 3)
        # x_V = cos H n + sin H e, y_V = p × x_V = sin H n − cos H e:  (2h, P)
        vxy = CS @ abz[:, :2].T
        m0 = models[0]
        if all(m is m0 for m in models):
            kern = kernel_of(m0)
            it, ft = kern.theta(abz[:, 2])
            bv = kern.start_field(it, ft, vxy[:nh], vxy[nh:], gaps)  # (h, P, g, 3) array frames
        else:
            bv = np.empty((nh, len(J), ng, 3))
            for mdl in {id(m): m for m in models}.values():
                sel = np.flatnonzero([models[j] is mdl for j in J.tolist()])
                kern = kernel_of(mdl)
                it, ft = kern.theta(abz[sel, 2])
                bv[:, sel] = kern.start_field(it, ft, vxy[:nh, sel], vxy[nh:, sel], gaps)
        # to the sensor frames: Q = R_m_n [n e p] M_H  (h, P, 3, 3)
        Q = np.matmul(np.matmul(self.R_m_n.take(S, axis=0), F.take(J, axis=0))[None], M[:, None])
        fs = np.matmul(bv, np.swapaxes(Q, -1, -2))  # (h, P, g, 3)
        # the (heading, gap) candidates last, (P, 3, h · g): every operation below then runs over
        # 32 contiguous candidates (with the sensors' axes innermost each would be a loop of 3)
        fc = np.ascontiguousarray(fs.transpose(1, 3, 0, 2)).reshape(len(J), 3, -1)
        b2 = (fc * fc).sum(axis=1)  # |B̂|² (P, h · g)
        b2 *= s.rel_error**2
        e2 = fc - (meas.take(S, axis=0) if meas.ndim == 2 else meas[J, S])[:, :, None]
        e2 *= e2
        e2 /= b2[:, None] + self._noise[:, None]  # σ² = σ_noise² + σ_offset² + (ε|B̂|)²
        np.minimum(e2, self._e2_cap, out=e2)  # robust …
        e2 *= use.take(S, axis=0)[:, :, None]  # … on the usable axes only
        per_pair = e2.sum(axis=1)  # (P, h · g)
        if k == 1:
            cost = per_pair.sum(axis=0)[None]
        elif len(J) == 0:
            cost = np.zeros((k, nh * ng))
        else:
            n_near = near.sum(axis=1)
            first = np.concatenate([[0], np.cumsum(n_near)[:-1]])
            cost = np.add.reduceat(per_pair, np.minimum(first, max(len(J) - 1, 0)), axis=0)
            cost[n_near == 0] = 0.0  # no near sensor (reduceat would repeat a row)
        best = np.argmin(cost, axis=1)  # candidate h · n_gaps + g per array
        hs_best: F64 = hs[best // ng]
        g_best: F64 = np.asarray(gaps)[best % ng]
        return hs_best, g_best

    def grid(self, symmetric: bool) -> Grid:
        """The start grid (cached): headings ``(h,)`` rad, ``CS (2h, 2)`` mapping a sensor's
        ``(s·n, s·e)`` to its ``x_V`` (rows ``:h``) and ``y_V`` (rows ``h:``) components,
        ``M (h, 3, 3)`` and the gaps (m) — over 180° for a symmetric table; every heading with
        every gap."""
        if symmetric not in self._grids:
            s = self.settings
            nh = s.headings if symmetric else 2 * s.headings
            hs: F64 = np.arange(nh, dtype=np.float64) * (
                (math.pi if symmetric else 2 * math.pi) / nh
            )
            gaps = tuple(g * 1e-3 for g in s.gaps_mm)
            c, sn = np.cos(hs), np.sin(hs)
            CS = np.concatenate([np.stack([c, sn], 1), np.stack([sn, -c], 1)])  # (2h, 2)
            M = np.zeros((nh, 3, 3))  # [n e p] M = R_n_v: x = cos H n + sin H e, y = p × x
            M[:, 0, 0] = np.cos(hs)
            M[:, 1, 1] = -np.cos(hs)
            M[:, 1, 0] = M[:, 0, 1] = np.sin(hs)
            M[:, 2, 2] = 1.0
            self._grids[symmetric] = (hs, CS, M, gaps)
        return self._grids[symmetric]
