"""The refinement's plain-Python row helpers, its cached residual plan and its start grid
(``freesn_agent.localizer.fit_kernel``, ``Refiner._plan`` / ``Refiner._start``) against the
project's vectorised references."""

from __future__ import annotations

import math

import numpy as np
import pytest

from freesn_agent.frames import heading_of, tangent_basis, vehicle_matrix
from freesn_agent.localizer import fit_kernel as fk
from freesn_agent.localizer.options import DEFAULT_RESPONSE
from freesn_agent.localizer.refine import Refiner
from freesn_agent.localizer.response_model import ResponseModel
from freesn_lab.localizer.conditions import NOMINAL, case

from .helpers import random_unit


@pytest.fixture(scope="module")
def shipped() -> ResponseModel:
    return ResponseModel.load(DEFAULT_RESPONSE)


def _points(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    p = random_unit(rng, 12)
    return p, rng.uniform(-math.pi, math.pi, len(p))


@pytest.mark.parametrize("pole", [None, 1.0, -1.0])
def test_row_helpers_match_the_frames_module(pole: float | None) -> None:
    """``frame_rows``, ``vehicle_rows``, ``heading_rows`` against ``freesn_agent.frames`` (with a
    pole in the batch: the reference turns to x there), ``rotate_step`` against ``R Exp(w)``."""
    rng = np.random.default_rng(21)
    p, h = _points(rng)
    if pole is not None:
        p[3] = (0.0, 0.0, pole)
    n, e = tangent_basis(p)
    np.testing.assert_allclose(fk.frame_rows(p), np.stack([n, e, p], axis=2), rtol=0, atol=1e-15)
    R = fk.vehicle_rows(p, h)
    np.testing.assert_allclose(R, vehicle_matrix(p, h), rtol=0, atol=1e-15)
    np.testing.assert_allclose(fk.heading_rows(p, R[:, :, 0]), h, rtol=0, atol=1e-13)
    np.testing.assert_allclose(
        fk.heading_rows(p, R[:, :, 0]), heading_of(p, R[:, :, 0]), rtol=0, atol=1e-13
    )
    for w in ([0.01, -0.03, 0.05], [0.0, 0.0, 0.0], [1e-9, 0.0, -2e-9]):
        got = fk.rotate_step(R[:1], (w[0], w[1], w[2]))
        want = R[:1] @ fk.expm_rows(np.array([w]))
        assert got.shape == (1, 3, 3)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)


def test_gap_weights_rows(shipped: ResponseModel) -> None:
    """The Hermite gap weights: partition of unity, exact at the nodes, a derivative that matches
    central differences, repeated gaps reused, and empty input."""
    g = np.array([0.0, 0.0012, 0.0012, shipped.gap_max, 0.0033])
    gi, w = shipped._gap_weights(g, True)
    assert gi.shape == (5, 4) and w.shape == (5, 2, 4)
    np.testing.assert_allclose(w[:, 0].sum(axis=1), 1.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(w[:, 1].sum(axis=1), 0.0, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(w[1], w[2])
    node = shipped.gap[3]
    gi1, w1 = shipped._gap_weights(np.array([node]), False)
    np.testing.assert_allclose(w1[0, 0] @ (gi1[0] == 3), 1.0, rtol=0, atol=1e-12)
    d = 1e-8
    _, wp = shipped._gap_weights(g[[1, 4]] + d, False)
    _, wm = shipped._gap_weights(g[[1, 4]] - d, False)
    np.testing.assert_allclose((wp - wm)[:, 0] / (2 * d), w[[1, 4], 1], rtol=1e-5, atol=1e-3)
    gi0, w0 = shipped._gap_weights(np.zeros(0), True)
    assert gi0.shape == (0, 4) and w0.shape == (0, 2, 4)


def _start_reference(ref: Refiner, meas: np.ndarray, use: np.ndarray, p: np.ndarray) -> int:
    """The start grid's best candidate (h · n_gaps + g) written the long way: every candidate's
    sensor-frame field at the near sensors through ``ResponseModel.lookup``."""
    s = ref.settings
    hs, _, _, gaps = ref._starts.grid(True)
    near = np.flatnonzero(ref.sites @ p > math.cos(math.radians(s.near_deg)))
    cost = []
    for h in hs:
        R = vehicle_matrix(p, h)
        v = ref.sites[near] @ R  # sensor directions in the array frame
        for g in gaps:
            b_v = ref.model.lookup(v, np.full(len(near), g))
            b_m = np.einsum("sij,jk,sk->si", ref.R_m_n[near], R, b_v)
            sig2 = ref._noise + s.rel_error**2 * (b_m * b_m).sum(axis=1, keepdims=True)
            e2 = np.minimum((b_m - meas[near]) ** 2 / sig2, (10.0 * s.huber) ** 2)
            cost.append(float((e2 * use[near]).sum()))
    return int(np.argmin(cost))


def test_start_grid_and_cached_plan_on_frames(shipped: ResponseModel) -> None:
    """The start grid picks the candidate of the long-way reference on simulated frames (the
    grid's float32 slices agree with the lookup to 1e-6, so only near-ties may differ: none here);
    a fit with a dead sensor after fits without gives the answer of a fresh refiner (the cached
    residual plan follows the mask)."""
    d = case(NOMINAL, 1, 12, 808, (100,), 1, 8)
    ref = Refiner(shipped)
    hs, _, _, gaps = ref._starts.grid(True)
    for i in range(len(d)):
        meas, use = ref._usable(d.readings[i].astype(float), np.ones(42, dtype=bool))
        p = d.p_n[i][:1]
        h, g = ref._start(meas, use, p, [shipped])
        want = _start_reference(ref, meas, use, p[0])
        assert (h[0], g[0]) == (hs[want // len(gaps)], gaps[want % len(gaps)])
    r = d.readings[0].astype(float)
    alive = np.ones(42, dtype=bool)
    ref.fit(r, alive, d.p_n[0][:1])
    dead = alive.copy()
    dead[int(np.argmax(ref.sites @ d.p_n[0][0]))] = False  # the sensor nearest the array
    got = ref.fit(r, dead, d.p_n[0][:1])
    fresh = Refiner(shipped).fit(r, dead, d.p_n[0][:1])
    np.testing.assert_array_equal(got.p_n, fresh.p_n)
    np.testing.assert_array_equal(got.rms_near, fresh.rms_near)
    assert got.jac_rows is not None and len(got.jac_rows) == 123
    assert len(ref._plans) == 2


def test_start_grid_batches_the_arrays(shipped: ResponseModel) -> None:
    """The start grid over several arrays at once (one reading for all, or one per array, and
    two response models) picks for each array what it picks for that array alone."""
    from freesn_agent.localizer.response_model import unfold_table

    d = case(NOMINAL, 5, 6, 809, (100,), 1, 8)
    ref = Refiner(shipped)
    other = shipped.with_values(unfold_table(shipped.stored_values(), shipped.dphi) * 1.05)
    other.fold = True  # the same symmetric grid, another table: a second kernel
    assert int(np.min(d.n_arrays)) >= 3
    for i in range(len(d)):
        meas, use = ref._usable(d.readings[i].astype(float), np.ones(42, dtype=bool))
        p = d.p_n[i][: int(d.n_arrays[i])]
        rng = np.random.default_rng(i)
        per = meas[None] + rng.normal(0.0, 2e-5, (len(p), 42, 3))
        for models in (
            [shipped] * len(p),
            [shipped, other] * (len(p) // 2) + [shipped] * (len(p) % 2),
        ):
            for m_in in (meas, per):
                h, g = ref._start(m_in, use, p, models)
                for j in range(len(p)):
                    mj = m_in if m_in.ndim == 2 else m_in[j]
                    hj, gj = ref._start(mj, use, p[j : j + 1], [models[j]])
                    assert (h[j], g[j]) == (hj[0], gj[0]), (i, j)
