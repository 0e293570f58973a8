"""The second retrain's training mix (issue 14): 6–12-array frames with icosahedral placement
(freesn_lab/localizer/dataset.py), per-sample loss weights (train.py, train_cli.py), and the
issue's targets on an evaluation summary (targets.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from freesn_agent.errors import ConfigError
from freesn_lab.localizer import targets
from freesn_lab.localizer.dataset import generate, icosahedral_positions
from freesn_lab.localizer.randomise import concat_padded
from freesn_lab.localizer.train import TrainConfig, train
from freesn_lab.localizer.train_cli import randomised_mask, simulate
from tests.helpers import FAST_TABLE_GRID

FAST = FAST_TABLE_GRID


pytestmark = pytest.mark.usefixtures("no_disk_cache")


def _min_separation_deg(p: np.ndarray) -> float:
    c = p @ p.T
    np.fill_diagonal(c, -1.0)
    return math.degrees(math.acos(min(1.0, float(c.max()))))


def test_icosahedral_positions_are_unit_distinct_and_57_deg_apart() -> None:
    counts = np.array([6, 12, 9, 1, 12])
    a = icosahedral_positions(np.random.default_rng(3), counts, 12)
    b = icosahedral_positions(np.random.default_rng(3), counts, 12)
    np.testing.assert_array_equal(a, b)  # seeded
    for i, n in enumerate(counts):
        p = a[i, :n]
        np.testing.assert_allclose(np.linalg.norm(p, axis=1), 1.0, atol=1e-12)
        assert np.all(np.isnan(a[i, n:]))
        if n > 1:
            # vertices 63.43° apart, each moved ≤ 3°: ≥ 57.4°
            assert 57.4 <= _min_separation_deg(p) <= 63.5
    with pytest.raises(ConfigError, match="at most 12"):
        icosahedral_positions(np.random.default_rng(0), np.array([13]), 13)


def test_dense_frames_in_the_generator_and_the_training_mix() -> None:
    d = generate(
        40, (6, 12), strut_ids=(0,), seed=2, shell=False, tgrid=FAST, placement="icosahedral"
    )
    assert d.meta["placement"] == "icosahedral" and d.max_arrays == 12
    assert d.n_arrays.min() >= 6 and d.n_arrays.max() <= 12 and len(set(d.n_arrays)) >= 4
    assert min(_min_separation_deg(d.p_n[i, : d.n_arrays[i]]) for i in range(len(d))) >= 57.4
    with pytest.raises(ConfigError, match="placement"):
        generate(5, shell=False, tgrid=FAST, placement="hexagonal")


def test_randomised_mask_marks_the_last_part() -> None:
    a = generate(30, strut_ids=(0,), seed=1, shell=False, tgrid=FAST)
    b = generate(20, n_arrays=(2, 3), strut_ids=(0, 1), seed=2, shell=False, tgrid=FAST)
    mix = concat_padded([a, b], {"randomised_samples": 20})
    m = randomised_mask(mix)
    assert m.shape == (50,) and not m[:30].any() and m[30:].all()
    assert not randomised_mask(a).any()


@pytest.mark.slow
def test_simulate_takes_the_dense_share_from_the_nominal_frames(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import freesn_lab.localizer.dataset as ds

    real = ds.generate
    monkeypatch.setattr(  # the training struts with a fast table grid and no shell
        ds, "generate", lambda *a, **k: real(*a, **{**k, "shell": False, "tgrid": FAST})
    )
    d = simulate(200, 0, multi_share=0.5, dense_share=0.25)
    dense = d.n_arrays >= 6
    assert int(dense.sum()) == 50  # 25 % of the 200 nominal frames
    assert int((d.n_arrays == 1).sum()) == 75  # half of the other 150
    assert not randomised_mask(d).any()


def _tiny_data() -> object:
    return generate(160, n_arrays=(1, 2), strut_ids=(0,), seed=7, shell=False, tgrid=FAST)


def _weights(res: object) -> list[torch.Tensor]:
    return [p.detach().clone() for p in res.net.parameters()]  # type: ignore[attr-defined]


def test_sample_weight_is_rescaled_to_mean_one_and_changes_the_fit() -> None:
    d = _tiny_data()
    cfg = TrainConfig(epochs=1, width=8, gcn_layers=1, threads=1, seed=5, val_fraction=0.1)
    ref = _weights(train(d, cfg))  # type: ignore[arg-type]
    same = _weights(train(d, cfg, sample_weight=np.full(160, 3.0)))  # type: ignore[arg-type]
    for x, y in zip(ref, same, strict=True):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-6)  # only the mean-1 shape counts
    w = np.where(np.arange(160) % 2 == 0, 1.0, 0.1)
    other = _weights(train(d, cfg, sample_weight=w))  # type: ignore[arg-type]
    assert max(float((x - y).abs().max()) for x, y in zip(ref, other, strict=True)) > 1e-3
    with pytest.raises(ValueError, match="sample_weight"):
        train(d, cfg, sample_weight=np.ones(10))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="sample_weight"):
        train(d, cfg, sample_weight=-np.ones(160))  # type: ignore[arg-type]


def _est(rms: float, f1: float = 1.0) -> dict[str, float]:
    return {"rms_deg": rms, "p95_deg": rms, "f1": f1}


def test_targets_on_a_summary() -> None:
    summ = {
        "cases": {
            "1-array": {"network": _est(0.55), "hybrid": _est(0.1)},
            "12-arrays": {"network": _est(1.5, 0.98), "hybrid": _est(0.61, 0.9995)},
            "12-arrays, 1-3 dead sensors": {"network": _est(2.0), "hybrid": _est(0.3, 0.9)},
        },
        "robustness": {
            "nominal": {"network": _est(0.55), "hybrid": _est(0.1)},
            "shell saturation kappa x0.5": {"network": _est(1.19), "hybrid": _est(1.17)},
            "shell saturation kappa x0.5, self-calibrated": {
                "network": _est(1.19),
                "hybrid": _est(0.13),
            },
            "sensor offset 2 mT, calibrated": {"network": _est(0.56), "hybrid": _est(0.6, 0.98)},
        },
    }
    failed = {c["what"] for c in targets.failures(targets.check(summ))}
    assert failed == {
        "12-arrays: hybrid RMS°",  # 0.61 > 0.6
        "shell saturation kappa x0.5: network RMS° ≤ 2 × nominal",  # 1.19 > 1.10
        "sensor offset 2 mT, calibrated: hybrid RMS° ≤ 2 × nominal",  # 0.6 > 0.2
        "sensor offset 2 mT, calibrated: hybrid F1",  # 0.98 < 0.99
        "sensor offset 2 mT, calibrated: hybrid RMS° ≤ network",  # 0.6 > 0.56
    }
    # the dead-sensor case is not a target; the hybrid κ row is the self-calibrated one
    assert not any("dead" in c["what"] and "F1" in c["what"] for c in targets.check(summ))
