"""A second, robust fit for the arrays the refinement's acceptance test rejected.

:meth:`.refine.Refiner.refine` keeps the network's ``p_n`` for an array whose fit fails the test
(residual RMS near it, move from the network's answer, gap range).  Two in-model causes make a
fit fail where the response model does hold for the sensors that work:

* **sensors that lie** — a stuck chip the detector has not (yet) flagged repeats an old code;
  its normalised residual is hundreds of σ where its neighbours' are ≈ 1, and the capped
  residual RMS near the array rises past ``max_rms`` (the Huber weights of the LM keep the
  *fit* good; the *statistic* still counts it);
* **a start far off** — with the strongest sensors under an array dead or stuck the network can be
  ≈ 5° off; from there the LM's few iterations (``max_iter``, steps ≤ 2.9°) stop short and the fit
  that would converge lies beyond ``max_move_deg``.

:func:`refit` first finds the sensors that lie: from the first fit (its rotations, gaps and
background) it leaves out, one at a time and the worst first, the sensors near a rejected array
whose largest normalised residual exceeds ``refit_outlier`` (σ: ``|b̂_m − b_m| / σ_m`` per axis,
σ as in :mod:`.refine`), each followed by ``max_iter`` LM iterations — a stuck sensor pulls the
fit and with it its neighbours' residuals: the worst is the liar, the next ones may be honest.
At most ``refit_drop`` in the frame: more outliers near the rejected arrays than the faulty
chips a node plausibly has (at the first fit, or left after that many) means the model does not
hold there, and there is no refit — which also keeps a mis-modelled frame cheap (no LM at all).
Then it fits the frame afresh without them (:meth:`.refine.Refiner.fit`: the start grid at the
network's answers, for ``refit_iter`` iterations — a start ≈ 5° off needs them; the first fit's
heading and gap were pulled by the liars, and continuing from them can end in another minimum
of a weak array).
The result is judged by the refinement's test (on the sensors kept) with the refit's own limits:
the residual RMS ``refit_max_rms`` (a second look at a frame that failed once must be stricter
than ``max_rms``: a fit that only just failed on a model error passes after a few more
iterations) and the move ``refit_move_deg``.  The refit replaces the first fit only when every
array accepted before is still accepted and more arrays are.  A stuck chip's code is hundreds of
σ off (a random code against a field known to 2 %); a model error — a tilted array, a shell that
saturates differently — leaves 10–25σ on the strongest sensors, which the threshold must not
drop (an array fitted without its strongest sensors absorbs the model error as a pose error).

The thresholds are the lab's, chosen on its selection set (``freesn_lab.localizer.refit_select``)
and recorded in the response file's ``meta["refine"]``; the evaluation never chooses them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from .fit_kernel import vehicle_rows as _vehicle
from .response_model import ResponseModel

if TYPE_CHECKING:
    from .refine import Fit, Refiner

F64 = NDArray[np.float64]
B64 = NDArray[np.bool_]


def outlier_sensors(ref: Refiner, meas: F64, use: B64, fit: Fit) -> F64:
    """Per sensor ``(42,)``: the largest normalised residual over its usable axes (0 where none is
    usable), ``|b̂ − b| / σ`` with ``σ² = σ_noise² + σ_offset² + (ε|b̂|)²`` (the LM's weights)."""
    assert fit.pred is not None
    s = ref.settings
    pred = fit.pred  # (42, 3) sensor frames, background included
    mag2 = np.einsum("ij,ij->i", pred, pred)
    sig = np.sqrt(ref._noise[None, :] + s.rel_error**2 * mag2[:, None])
    e = np.where(use, np.abs(pred - meas) / sig, 0.0)
    out: F64 = e.max(axis=1)
    return out


def refit(
    ref: Refiner,
    readings: F64,
    alive: B64,
    fit: Fit,
    p_net: F64,
    mods: Sequence[ResponseModel],
) -> Fit | None:
    """The robust second fit of the module docstring, or None when it does not do better.

    ``readings (42, 3)`` T sensor frames and ``alive (42,)`` as given to :meth:`Refiner.refine`,
    ``fit`` the first fit with ``fit.ok`` set, ``p_net (k, 3)`` the network's answers."""
    s = ref.settings
    if s.refit_iter <= 0 or fit.pred is None or fit.ok.all():
        return None
    meas, use = ref._usable(readings, alive)
    near = np.any((ref.sites @ fit.p_n[~fit.ok].T) > ref._cos_near, axis=1)  # (42,)
    e = np.where(near, outlier_sensors(ref, meas, use, fit), 0.0)
    budget = s.refit_drop
    if int(np.count_nonzero(e > s.refit_outlier)) > budget:
        return None  # more outliers than faulty sensors: the model does not hold here
    drop = np.zeros(42, dtype=bool)
    cur = fit
    for n_drop in range(budget + 1):
        worst = int(np.argmax(e))
        if e[worst] <= s.refit_outlier:
            break
        if n_drop == budget:
            return None
        drop[worst] = True  # the worst sensor first: it pulls the fit and its neighbours' residuals
        kept: B64 = use & ~drop[:, None]
        cur = ref._lm(meas, kept, _rot_of(cur), cur.gap, mods, s.max_iter)
        e = np.where(near & ~drop, outlier_sensors(ref, meas, kept, cur), 0.0)
    # the liars known, a fresh fit from the network's answers without them (the first fit's
    # heading and gap were pulled by the liars: continuing from them can end in another minimum)
    k = len(p_net)
    n_iter = s.refit_iter + s.iter_per_array * (k - 1)
    again = ref.fit(readings, alive & ~drop, p_net, mods, max_iter=n_iter)
    again.ok = ref.accept(again, p_net, s.refit_move_deg, s.refit_max_rms)
    if bool(np.all(again.ok[fit.ok])) and int(again.ok.sum()) > int(fit.ok.sum()):
        return again
    return None


def _rot_of(fit: Fit) -> F64:
    out: F64 = fit.R if fit.R is not None else _vehicle(fit.p_n, fit.heading)
    return out
