"""The refinement's robust refit (freesn_agent.localizer.refit): stuck sensors the detector has
not flagged no longer send a good fit back to the network's answer."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from freesn_agent.localizer.options import DEFAULT_RESPONSE
from freesn_agent.localizer.postprocess import Detections
from freesn_agent.localizer.refine import Refiner
from freesn_agent.localizer.refit import outlier_sensors
from freesn_agent.localizer.response_model import ResponseModel
from freesn_lab.localizer import baselines as bl
from freesn_lab.localizer.conditions import NOMINAL, case


@pytest.fixture(scope="module")
def shipped() -> ResponseModel:
    return ResponseModel.load(DEFAULT_RESPONSE)


def _planted(d: object, rng: np.random.Generator, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame ``i`` with 2 of its 6 strongest sensors stuck at a random code (±20 mT per axis,
    not masked: the HAL cannot tell), and a start 2° off the truth (the network's role)."""
    r = d.readings[i].astype(np.float64).copy()  # type: ignore[attr-defined]
    t = d.p_n[i, :1]  # type: ignore[attr-defined]
    strong = np.argsort(-np.linalg.norm(r, axis=1))[:6]
    bad = rng.choice(strong, 2, replace=False)
    r[bad] = rng.uniform(-0.02, 0.02, (2, 3))
    ax = np.cross(t[0], rng.normal(size=3))
    ax /= np.linalg.norm(ax)
    p0 = math.cos(math.radians(2.0)) * t + math.sin(math.radians(2.0)) * ax
    return r, p0


def test_refit_keeps_the_fit_with_planted_stuck_sensors(shipped: ResponseModel) -> None:
    d = case(NOMINAL, 1, 30, 4711, (100,), 1, 8)  # calibrated frames, unseen strut, new nodes
    models = bl.Models(1)
    on = bl.hybrid_refiner(shipped)  # the shipped settings, the refit included
    assert on.settings.refit_iter > 0
    off = Refiner(shipped, replace(on.settings, refit_iter=0))
    rng = np.random.default_rng(11)
    acc: dict[str, list[bool]] = {"on": [], "off": []}
    err: list[float] = []
    for i in range(len(d)):
        r, p0 = _planted(d, rng, i)
        alive = bl.usable(r, d.dead[i] if d.dead is not None else None)
        det = Detections(p0, np.ones(1), np.zeros(1, dtype=np.int64))
        mods = models.identify(p0, d, i)
        for name, ref in (("on", on), ("off", off)):
            out = ref.refine(r, alive, det, mods)
            assert ref.last is not None
            acc[name].append(bool(ref.last.ok[0]))
            if name == "on" and ref.last.ok[0]:
                err.append(math.degrees(math.acos(min(1.0, float(out.p_n[0] @ d.p_n[i, 0])))))
    # the stuck codes blow up the residual: without the refit every fit falls back (2° off) …
    assert sum(acc["off"]) <= 2, acc["off"]
    # … with it most are kept, and what is kept is the fit without the liars (≈ 0.1°)
    assert sum(acc["on"]) >= 25, acc["on"]
    e = np.array(err)
    assert float(np.sqrt(np.mean(e**2))) < 0.2 and float(e.max()) < 0.8, e


def test_outliers_single_out_the_stuck_sensor(shipped: ResponseModel) -> None:
    """At a fit that holds, a stuck code is hundreds of σ off and honest sensors are not."""
    d = case(NOMINAL, 1, 6, 4711, (100,), 1, 8)
    ref = bl.hybrid_refiner(shipped)
    models = bl.Models(1)
    rng = np.random.default_rng(3)
    for i in range(len(d)):
        r = d.readings[i].astype(np.float64).copy()
        alive = bl.usable(r, d.dead[i] if d.dead is not None else None)
        t = d.p_n[i, :1]
        mods = models.identify(t, d, i)
        fit = ref.fit(r, alive, t, mods, max_iter=10)
        meas, use = ref._usable(r, alive)
        clean = outlier_sensors(ref, meas, use, fit)
        m = int(np.argsort(-np.linalg.norm(r, axis=1))[1])  # the second strongest sensor
        r[m] = rng.uniform(-0.02, 0.02, 3)
        meas, use = ref._usable(r, alive)
        e = outlier_sensors(ref, meas, use, fit)
        assert float(np.max(clean)) < 10.0, clean
        assert e[m] > 20.0 and np.delete(e, m).max() == pytest.approx(np.delete(clean, m).max())
