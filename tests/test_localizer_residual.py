"""Residual search: arrays the network misses at 12 per node are found in the field the refined
arrays leave over, and none is invented where the model does not hold."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from freesn_agent.localizer.model import Localizer
from freesn_agent.localizer.options import DEFAULT_RESPONSE
from freesn_agent.localizer.postprocess import Detections
from freesn_agent.localizer.residual import ResidualSearch, SearchSettings
from freesn_agent.localizer.response_model import ResponseModel
from freesn_lab.localizer import baselines as bl
from freesn_lab.localizer.conditions import NOMINAL, Condition, case
from freesn_lab.localizer.evaluate import _icosahedral_positions
from freesn_lab.localizer.train import matched_errors


@pytest.fixture(scope="module")
def shipped() -> ResponseModel:
    return ResponseModel.load(DEFAULT_RESPONSE)


@pytest.fixture(scope="module")
def loc() -> Localizer:
    return Localizer.load(threads=1)


def _weakest_dropped(det: Detections, r: np.ndarray) -> Detections:
    """``det`` without its weakest array (smallest |b| at the sensor nearest it): a network miss
    as the shipped networks make them at 12 arrays (weak arrays beside strong neighbours)."""
    from freesn_agent.grid import grid

    near = np.argmax(det.p_n @ grid().sites.T, axis=1)
    keep = np.ones(len(det), dtype=bool)
    keep[int(np.argmin(np.linalg.norm(np.nan_to_num(r[near]), axis=1)))] = False
    return Detections(det.p_n[keep], det.score[keep], det.triangle[keep])


def _run(loc: Localizer, shipped: ResponseModel, d: Any, hide: bool = False) -> dict[str, Any]:
    """(tp, fp, fn) and matched RMS before and after the search (nominal table), and counts;
    ``hide``: the network's weakest detection of each frame is dropped first (a planted miss)."""
    ref = bl.hybrid_refiner(shipped)
    srch = ResidualSearch(ref)
    before, after = [], []
    gated = added = 0
    for i in range(len(d.readings)):
        r = d.readings[i].astype(np.float64)
        dead = d.dead[i]
        alive = bl.usable(r, dead)
        det = loc.locate(r, dead)
        if hide and len(det) > 1:
            det = _weakest_dropped(det, r)
        if len(det) == 0:
            before.append(det.p_n)
            after.append(det.p_n)
            continue
        out = ref.refine(r, alive, Detections(det.p_n, det.score, det.triangle))
        got, _ = srch.extend(loc.detect, r, alive, det, out)
        before.append(out.p_n)
        after.append(got.p_n)
        gated += srch.last.gated
        added += srch.last.added
    e0, e1 = matched_errors(before, d)[1:], matched_errors(after, d)[1:]
    return {
        "before": e0[1],
        "after": e1[1],
        "rms_before": float(np.sqrt(np.mean(e0[0] ** 2))),
        "rms_after": float(np.sqrt(np.mean(e1[0] ** 2))),
        "gated": gated,
        "added": added,
    }


def test_search_settings_travel_in_the_response_file(shipped: ResponseModel) -> None:
    s = SearchSettings.from_meta(shipped.meta)
    assert "search" in shipped.meta and s.gate_T == shipped.meta["search"]["gate_T"]
    assert 0.0 < s.gate_T <= 1e-3 and s.min_sep_deg == 45.0
    sel = shipped.meta["search_selection"]
    assert sel["struts"] == [200, 201, 202]  # chosen on the selection set, not the evaluation's


@pytest.mark.slow
def test_search_finds_the_arrays_the_network_misses_at_12(
    loc: Localizer, shipped: ResponseModel
) -> None:
    """12 arrays on a node (unseen struts, new nodes): the network misses a few % of them (the
    first shipped network ≈ 3 %; the second none on these frames: its weakest detection of each
    frame is dropped, as that network's misses were, so that there is something to find)."""
    with _icosahedral_positions():
        d = case(NOMINAL, 12, 40, 4801, (100, 101, 102), 1, 8, min_separation_deg=55.0)
    m = _run(loc, shipped, d, hide=True)
    tp0, fp0, fn0 = m["before"]
    tp1, fp1, fn1 = m["after"]
    assert fn0 >= 30, m  # a miss in (nearly) every frame
    # nominal table (the strut not identified yet): all but a few; none invented
    assert fn1 <= 0.1 * fn0 and fp1 == fp0 == 0 and tp1 == tp0 + fn0 - fn1, m
    assert m["rms_after"] < m["rms_before"], m  # the joint fit no longer pulls on the others


def test_search_costs_a_lookup_and_adds_nothing_on_explained_frames(
    loc: Localizer, shipped: ResponseModel
) -> None:
    d = case(NOMINAL, 2, 30, 4802, (100, 101), 1, 8, min_separation_deg=55.0)
    m = _run(loc, shipped, d)
    assert m["added"] == 0 and m["after"] == m["before"] and m["before"][1:] == (0, 0), m
    assert m["gated"] <= 6, m  # the nominal model explains most frames below the gate


@pytest.mark.slow
def test_search_invents_no_array_where_the_model_does_not_hold(
    loc: Localizer, shipped: ResponseModel
) -> None:
    # 2 mT per-sensor offsets left uncalibrated, 3 arrays
    d = case(Condition("off", offset_mT=2.0, calibrate=False), 3, 20, 4803, (100,), 1, 8)
    m = _run(loc, shipped, d)
    assert m["after"][1] <= m["before"][1] and m["after"][0] >= m["before"][0], m
    # a field 40 % stronger than the model, 5 arrays
    d = case(NOMINAL, 5, 20, 4804, (100, 101), 1, 8, min_separation_deg=55.0)
    d.readings = d.readings * np.float32(1.4)
    m = _run(loc, shipped, d)
    assert m["after"][1] <= m["before"][1] and m["after"][0] >= m["before"][0], m


@pytest.mark.slow
def test_search_invents_no_array_when_the_shell_saturates_differently(
    loc: Localizer, shipped: ResponseModel
) -> None:
    """κ × 0.5 (new tables for strut 100: ≈ 1 min the first time), 5 arrays."""
    d = case(Condition("kappa", kappa_scale=0.5), 5, 30, 4805, (100,), 1, 8)
    m = _run(loc, shipped, d)
    assert m["after"][1] == m["before"][1] and m["after"][0] == m["before"][0], m
