"""Domain randomisation (freesn_lab/localizer/randomise.py), fine-tuning from an exported model,
and the shipping rule of freesn_lab/localizer/compare.py."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from freesn_agent.ids import Side
from freesn_agent.localizer.features import features
from freesn_agent.localizer.model import Localizer
from freesn_lab.localizer import randomise as rz
from freesn_lab.localizer.compare import decide
from freesn_lab.localizer.dataset import generate
from freesn_lab.localizer.evaluate import EVAL_STRUTS, EVAL_VARIATION_SEED
from freesn_lab.localizer.train import (
    LocalizerNet,
    TrainConfig,
    export_onnx,
    load_onnx_weights,
    train,
)
from freesn_lab.localizer.train_cli import TRAIN_STRUTS, TRAIN_VARIATION_SEED
from freesn_sim.shell import ShellModel, ShellParams
from freesn_sim.variation import StrutVariation
from tests.helpers import FAST_TABLE_GRID

SHELL = ShellModel(ShellParams(l_max=64))
FAST = FAST_TABLE_GRID


pytestmark = pytest.mark.usefixtures("no_disk_cache")


def test_residual_offset_is_off_by_default_and_bounded_when_on() -> None:
    kw = {"strut_ids": [0], "seed": 3, "shell": False, "n_nodes": 2, "tgrid": FAST}
    ref = generate(60, **kw)  # type: ignore[arg-type]
    same = generate(60, residual_offset_T=0.0, **kw)  # type: ignore[arg-type]
    assert np.array_equal(ref.readings, same.readings)  # nominal data unchanged
    off = generate(60, residual_offset_T=1e-3, residual_share=1.0, **kw)  # type: ignore[arg-type]
    # same poses and noise (the offset has its own stream): the difference is the offset, seen
    # through the sensor's gain and misalignment and re-quantised
    diff = np.linalg.norm(off.readings.astype(np.float64) - ref.readings, axis=-1)  # (60, 42)
    clean = np.max(np.abs(ref.readings), axis=-1) < 0.045  # away from the 50 mT clip
    per_sample = np.array([np.median(d[c]) for d, c in zip(diff, clean, strict=True)])
    assert per_sample.max() <= 1.05e-3
    assert 0.35e-3 <= per_sample.mean() <= 0.65e-3  # U[0, 1 mT]: mean 0.5 mT
    spread = np.array([np.ptp(d[c]) for d, c in zip(diff, clean, strict=True)])
    assert np.all(spread <= 0.1 * per_sample + 1e-5)  # one magnitude per sample
    half = generate(400, residual_offset_T=1e-3, residual_share=0.5, **kw)  # type: ignore[arg-type]
    ref4 = generate(400, **kw)  # type: ignore[arg-type]
    hit = np.median(np.linalg.norm(half.readings - ref4.readings, axis=-1), axis=1) > 2e-5
    assert 0.4 <= hit.mean() <= 0.6


def test_worlds_are_deterministic_and_inside_their_ranges() -> None:
    r = rz.RANGES
    worlds = [rz.World.draw(s) for s in range(200)]
    assert rz.World.draw(7) == worlds[7]
    k = np.array([w.kappa_scale for w in worlds])
    assert r.kappa_scale[0] <= k.min() and k.max() <= r.kappa_scale[1]
    assert np.mean(k < 0.8) == pytest.approx(0.5, abs=0.1)  # log-uniform: median √(0.4·1.6)
    for name in ("mu_r", "thickness_m", "remanence_T", "gain_sigma", "misalign_deg"):
        v = np.array([getattr(w, name) for w in worlds])
        lo, hi = getattr(r, name)
        assert lo <= v.min() and v.max() <= hi and np.ptp(v) > 0.5 * (hi - lo), name
    w = worlds[0]
    sh = w.shell()
    assert sh.params.mu_r == w.mu_r and sh.spec.shell_thickness == w.thickness_m
    assert sh.params.capacity_factor == pytest.approx(1.5 * w.kappa_scale)
    var = StrutVariation.draw(0, 0)
    shift, tilt = w.connector_motion(var, Side.LOWER)
    assert (shift, tilt) == w.connector_motion(var, Side.LOWER)
    assert (shift, tilt) != w.connector_motion(var, Side.UPPER)


def test_world_tables_scale_with_the_magnet_grade_in_free_space() -> None:
    w = replace(rz.World.draw(1), remanence_T=1.47)
    weak = replace(w, remanence_T=1.30)
    var = StrutVariation.draw(2, 0)
    from freesn_agent.spec import SPEC

    a = w.table(var, Side.UPPER, None, SPEC, FAST).values
    b = weak.table(var, Side.UPPER, None, SPEC, FAST).values
    np.testing.assert_allclose(b, a * (1.30 / 1.47), rtol=1e-5, atol=1e-9)


def test_held_out_sets_are_disjoint() -> None:
    assert not set(rz.SELECT_STRUTS) & set(EVAL_STRUTS)
    assert not set(rz.SELECT_STRUTS) & set(TRAIN_STRUTS)
    assert len({rz.SELECT_VARIATION_SEED, EVAL_VARIATION_SEED, TRAIN_VARIATION_SEED}) == 3


@pytest.mark.slow
def test_randomised_data_mix(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(rz.World, "shell", lambda self, spec=None: SHELL)  # fast shell
    d = rz.generate_randomised(300, [0, 1, 2], 0, 5, n_worlds=2, struts_per_world=1, tgrid=FAST)
    assert len(d) == 300 and d.max_arrays == 5
    assert d.stuck is not None and d.strut_id is not None
    assert np.mean(d.stuck.any(axis=1)) == pytest.approx(rz.RANGES.stuck_share, abs=0.02)
    single = d.n_arrays == 1
    assert 0.4 <= single.mean() <= 0.65  # half single-array, plus part of the stuck samples
    assert set(np.unique(d.strut_id[d.strut_id >= 0])) == {0, 1}  # one strut per world
    assert len(d.meta["worlds"]) == 2 and d.meta["ranges"]["kappa_scale"] == [0.4, 1.6]
    assert np.all(np.isfinite(d.readings))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = generate(300, strut_ids=(0,), seed=11, shell=False, tgrid=FAST)
    res = train(d, TrainConfig(epochs=1, width=16, gcn_layers=2, threads=1, seed=3))
    path = tmp_path_factory.mktemp("loc") / "tiny.onnx"
    export_onnx(res, path, {"dataset": {"source": "test", "samples": len(d)}})
    return path


def test_weights_load_back_from_onnx(tiny: Path, rng: np.random.Generator) -> None:
    import torch

    net = LocalizerNet(16, 2)
    load_onnx_weights(net, tiny)  # raises if the outputs differ from onnxruntime
    loc = Localizer.load(tiny)
    r = rng.normal(0.0, 3e-3, (3, 42, 3))
    x, _ = features(r, None, loc.norm)
    with torch.no_grad():
        got = net.eval()(torch.tensor(x, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(got, loc.raw(r), atol=1e-5)
    with pytest.raises(ValueError, match=r"weight matrices|shape"):
        load_onnx_weights(LocalizerNet(16, 3), tiny)


def test_fine_tuning_keeps_the_best_epoch_on_the_selection_set(tiny: Path) -> None:
    d = generate(200, strut_ids=(0,), seed=12, shell=False, tgrid=FAST)
    cfg = TrainConfig(epochs=2, width=16, gcn_layers=2, threads=1, seed=4, init=str(tiny))
    res = train(d.subset(np.arange(150)), cfg, select=d.subset(np.arange(150, 200)))
    assert res.norm.to_dict() == Localizer.load(tiny).norm.to_dict()  # normalisation kept
    assert res.select_epoch in (0, 1, 2) and "rms_deg" in res.select_metrics
    from freesn_lab.localizer.train import _score

    scores = [
        _score({"rms_deg": h["select_rms_deg"], "f1": h["select_f1"]}, cfg) for h in res.history
    ]
    assert _score(res.select_metrics, cfg) <= min(scores) + 1e-12


def _row(rms: float, f1: float) -> dict[str, float]:
    return {"rms_deg": rms, "f1": f1}


def test_shipping_rule() -> None:
    def res(nom_c: float, nom_f1: float, err_c: float) -> dict[str, object]:
        cases = {
            f"{n}-arrays": {
                "arrays": n,
                "shipped": _row(0.5, 1.0),
                "candidate": _row(nom_c, nom_f1),
            }
            for n in (1, 5, 12)
        }
        rob = {
            "shell saturation kappa x0.5": {
                "shipped": _row(1.2, 1.0),
                "candidate": _row(err_c, 1.0),
            },
            "1-3 stuck sensors": {"shipped": _row(2.0, 0.5), "candidate": _row(err_c, 0.9)},
        }
        return {"cases": cases, "robustness": rob}

    assert decide(res(0.54, 0.996, 0.8))["ship"]
    assert not decide(res(0.56, 1.0, 0.8))["ship"]  # nominal RMS +0.06°
    assert not decide(res(0.5, 0.994, 0.8))["ship"]  # nominal F1 −0.006
    out = decide(res(0.5, 1.0, 1.7))  # no better under model errors (3.4 vs 3.2)
    assert not out["ship"] and out["nominal_ok"] and not out["better_under_model_errors"]
