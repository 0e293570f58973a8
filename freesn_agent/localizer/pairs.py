"""Joint physics refit of arrays near the separation limit (issue 13, fig18's hinge nodes).

Two magnet arrays may sit as close as 55° on a node (paper Sec. III-B).  Below ≈65° the
network's error grows *along* the line between the two, while across that line it grows less;
its mean stays on the truth (there is no pull towards the neighbour: the "pull" once read from a
fig18 strut log came from binning the error by the *measured* separation,
``freesn_lab/localizer/CLOSE_PAIRS.md``).  On the lab's frames
(``python -m freesn_lab.localizer.pull --rest --selection``: two arrays at controlled
separations, the swarm's pose field model with the arrays' interaction through the shell, magnets
resting on the shell, the held-out selection struts) the network's RMS error towards the other
array is 0.97° at 54–55° and 0.69° at 59–60° against 0.57 / 0.47° at 65–70 / 70–75°, and 0.58–0.71°
across it below 60°, with |bias| ≤ 0.06° in every bin.  A joint Levenberg–Marquardt fit of
every array of the frame on the shipped response model (:class:`~.refine.Refiner`, the stage
``refine = true`` runs on every frame) brings both components to 0.26–0.27° below 60°.

:class:`PairRefit` runs that fit only on frames where two detections are closer than
``pair_deg`` (65°: the selection set's network error towards the neighbour is 0.60° at 60–65°
and 0.57° at 65–70°, close to its 0.47° at 70–75°; the fit would help at any separation — that is
``refine = true`` — and this stage spends it where two arrays share the sensors between them),
and keeps the fitted ``p_n`` only of the arrays in such a pair that pass the refiner's
acceptance test (residual, move, gap range); every other array keeps the network's answer, so
the error of lone arrays is unchanged by construction.  The fit is model-agnostic (it uses the
readings and the physics table, not the network: a new network needs nothing regenerated).
Cost on one core here (``bench/bench_localizer_pairs.py``): a cold fit (no state between
frames, for a localizer shared by several nodes) ≈2 ms more per 2-array frame and ≈3 ms per
3-array frame; on a node's frame stream with warm starts (the agent's setting, one stage per
node) the whole frame ≈0.9 / 1.05 ms with the network included.

``[localizer] pair_refit = true`` (default) in the agent's config; ``false`` for the network
alone.  With ``refine = true`` the refiner already fits every array and this stage is not used.
"""

from __future__ import annotations

import math
from dataclasses import replace
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .postprocess import Detections

F64 = NDArray[np.float64]
B64 = NDArray[np.bool_]

#: arrays closer than this (deg) to another detection are refitted (module docstring)
DEFAULT_PAIR_DEG = 65.0


def close_members(p_n: F64, pair_deg: float = DEFAULT_PAIR_DEG) -> B64:
    """Per detection ``p_n (n, 3)`` (unit vectors): is another detection within ``pair_deg``?"""
    n = len(p_n)
    if n < 2:
        return np.zeros(n, dtype=bool)
    c = p_n @ p_n.T
    np.fill_diagonal(c, -2.0)
    out: B64 = c.max(axis=1) > math.cos(math.radians(pair_deg))
    return out


class PairRefit:
    """The close-pair stage of :class:`~.model.Localizer` (module docstring).

    ``refiner``: a :class:`~.refine.Refiner` used as it is; None builds one on the response file
    ``response`` (default the shipped ``models/response.npz``, loaded the first time a frame has
    a close pair, one copy per process) with the file's settings and ``warm_deg``: 0 = cold
    (no state between frames: a localizer shared by several nodes), > 0 = warm starts from the
    previous close-pair frame's fit (one stage per node's frame stream, as the agent's).
    Counters: ``frames`` (frames with a close pair), ``arrays`` (close arrays), ``accepted`` (of
    those, fits kept).
    """

    def __init__(
        self,
        refiner: Any = None,
        pair_deg: float = DEFAULT_PAIR_DEG,
        response: str | Path | None = None,
        warm_deg: float = 0.0,
    ) -> None:
        if not 0.0 < pair_deg < 180.0:
            raise ValueError(f"pair_deg must lie in (0, 180), got {pair_deg}")
        self.pair_deg = float(pair_deg)
        self.warm_deg = float(warm_deg)
        self._response = response
        self._refiner = refiner
        self.frames = 0
        self.arrays = 0
        self.accepted = 0

    @property
    def refiner(self) -> Any:
        """The refiner (built on first use, class docstring)."""
        if self._refiner is None:
            from .options import DEFAULT_RESPONSE
            from .refine import Refiner, RefineSettings

            model = _response_model(str(self._response or DEFAULT_RESPONSE))
            settings = replace(RefineSettings.from_meta(model.meta), warm_deg=self.warm_deg)
            self._refiner = Refiner(model, settings)
        return self._refiner

    def apply(self, readings: F64, alive: B64, det: Detections) -> Detections:
        """``det`` with the close arrays' ``p_n`` replaced by the joint fit where it holds.

        ``readings (42, 3)`` T sensor frames (NaN = no value), ``alive (42,)`` the sensors the
        network used."""
        close = close_members(det.p_n, self.pair_deg)
        if not close.any():
            return det
        ref = self.refiner
        out: Detections = ref.refine(readings, alive, det)
        fit = ref.last
        ok = close if fit is None else close & fit.ok
        self.frames += 1
        self.arrays += int(close.sum())
        self.accepted += int(ok.sum())
        p = np.where(ok[:, None], out.p_n, det.p_n)
        return Detections(p, det.score, det.triangle)


@cache
def _response_model(path: str) -> Any:
    """The :class:`~.response_model.ResponseModel` in ``path`` (read once per process; the
    refiners share it, read-only)."""
    from .response_model import ResponseModel

    return ResponseModel.load(path)
