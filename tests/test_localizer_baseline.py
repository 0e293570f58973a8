"""The table-LM baseline counts arrays by the fit (model-order selection), not by a peak rule:
planted 1-, 3- and 6-array frames are counted right, and on a small seeded set its F1 reaches a
floor that the former peak rule misses."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from freesn_lab.localizer import baselines as bl
from freesn_lab.localizer.conditions import NOMINAL, Condition, case
from freesn_lab.localizer.order_select import loo_gain, robust_cost_per_sensor
from freesn_lab.localizer.train import match_metrics

# struts, population and nodes of the tests' own (neither the evaluation's nor the selection's)
STRUTS = (400, 401)
VARIATION_SEED = 4
NODES = 2


@pytest.fixture(scope="module")
def models() -> bl.Models:
    return bl.Models(VARIATION_SEED)


def _frames(cond: Condition, n: int, samples: int, seed: int) -> Any:
    return case(cond, n, samples, seed, STRUTS, VARIATION_SEED, NODES, min_separation_deg=55.0)


def _estimates(models: bl.Models, d: Any, method: Any) -> list[Any]:
    ref = bl.hybrid_refiner(models.nominal)
    dead = d.dead if d.dead is not None else np.zeros((len(d), 42), dtype=bool)
    r = d.readings.astype(np.float64)
    return [
        method(ref, r[i], bl.usable(r[i], dead[i]), lambda p, i=i: models.identify(p, d, i))
        for i in range(len(d))
    ]


@pytest.mark.parametrize(("n", "seed"), [(1, 4201), (3, 4203), (6, 4206)])
def test_counts_planted_arrays(models: bl.Models, n: int, seed: int) -> None:
    d = _frames(NOMINAL, n, 4, seed)
    est = _estimates(models, d, bl.table_lm)
    assert [len(e) for e in est] == [n] * 4
    m = match_metrics(est, d)
    assert m["fp"] == 0 and m["fn"] == 0
    # every array found where it is: within 0.5° (the oracle's RMS here is ≈ 0.07°)
    assert m["max_deg"] < 0.5


@pytest.mark.slow
def test_f1_floor_the_peak_rule_misses(models: bl.Models) -> None:
    """Four arrays, without and with 1–3 dead sensors, 16 frames each (seeded): F1 ≥ 0.99 by
    the fit; the peak rule (3 mT, 40°) loses weak arrays and stays under that floor."""
    tp = fp = fn = 0
    tp0 = fp0 = fn0 = 0
    for cond, seed in ((NOMINAL, 4224), (Condition("dead", dead=-3), 4214)):
        d = _frames(cond, 4, 16, seed)
        m = match_metrics(_estimates(models, d, bl.table_lm), d)
        m0 = match_metrics(_estimates(models, d, bl.table_lm_peaks), d)
        tp, fp, fn = tp + m["tp"], fp + m["fp"], fn + m["fn"]
        tp0, fp0, fn0 = tp0 + m0["tp"], fp0 + m0["fp"], fn0 + m0["fn"]
    f1 = 2 * tp / (2 * tp + fp + fn)
    f1_peaks = 2 * tp0 / (2 * tp0 + fp0 + fn0)
    assert f1 >= 0.99
    assert f1_peaks < 0.99


def test_gain_leaves_out_one_sensor() -> None:
    """A change on one sensor alone (a stuck or spiking sensor) gains nothing; a pattern over
    several sensors keeps all but its best sensor's gain."""
    before = np.zeros(42)
    before[7] = 1e4
    after = np.zeros(42)
    assert loo_gain(before, after) == 0.0
    before[[3, 4, 5]] = 100.0
    assert loo_gain(before, after) == pytest.approx(300.0)


def test_robust_cost_is_the_refiner_weighting() -> None:
    """White noise of the refiner's σ costs ≈ 1 per axis; a 1 mT error beyond the Huber knee
    costs linearly (2c|r| − c²)."""
    ref = bl.hybrid_refiner(bl.Models(VARIATION_SEED).nominal)
    s = ref.settings
    rng = np.random.default_rng(7)
    sig = np.sqrt(np.array([s.noise_xy, s.noise_xy, s.noise_z]) ** 2 + s.offset_sigma**2)
    meas = rng.normal(size=(4000, 3)) * sig
    use = np.ones((4000, 3), dtype=bool)
    c = robust_cost_per_sensor(s, meas, use, np.zeros((4000, 3)))
    assert c.mean() == pytest.approx(3.0, rel=0.05)
    one = np.zeros((1, 3))
    one[0, 0] = 1e-3
    got = robust_cost_per_sensor(s, one, np.ones((1, 3), dtype=bool), np.zeros((1, 3)))[0]
    a = 1e-3 / sig[0]
    assert got == pytest.approx(2 * s.huber * a - s.huber**2, rel=1e-9)
