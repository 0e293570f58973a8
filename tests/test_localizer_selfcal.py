"""Self-calibration of the response model: the node's shell (κ) and a strut's moved array."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from freesn_agent.errors import ConfigError
from freesn_agent.ids import Side
from freesn_agent.localizer.array_cal import ArrayFit, _unwrap, bake
from freesn_agent.localizer.model import Localizer
from freesn_agent.localizer.refine import Refiner, RefineSettings
from freesn_agent.localizer.response_model import ResponseModel
from freesn_agent.localizer.shell_cal import KappaSet, NodeResponse, choose
from freesn_agent.localizer.strut_tables import StrutTables, table_name
from freesn_lab.localizer.conditions import (
    Condition,
    _motion,
    calibrate_nodes,
    case,
    make_nodes,
    moved_table,
)
from freesn_lab.localizer.datafile import LocalizerData
from freesn_lab.localizer.response_file import GAP_MAX, from_table
from freesn_lab.localizer.selfcal import (
    calibrate_strut,
    kappa_set,
    planted_motion,
    station_frames,
    strut_table,
    tilt_set,
)
from freesn_lab.localizer.train import match_metrics
from freesn_sim.shell import ShellModel
from freesn_sim.variation import StrutVariation

STRUT, POPULATION = 100, 1  # an unseen strut of the evaluation's population


def _tiny(value: float, fold: bool = False) -> ResponseModel:
    """A 5 × 4 direction grid, 3 gaps (for file and bookkeeping tests)."""
    n_phi = 2 if fold else 4
    v = np.full((3, 5, n_phi, 3), value, dtype=np.float32)
    return ResponseModel(v, np.array([0.0, 1e-3, 2e-3]), 60.0, 30.0, 60.0, 90.0, fold)


def _refine_rms(ref: Refiner, d: LocalizerData, models: list[ResponseModel | None] | None) -> float:
    loc = Localizer.load(threads=1)
    est = []
    assert d.dead is not None
    for i in range(len(d.readings)):
        r = d.readings[i].astype(np.float64)
        dead = d.dead[i]
        det = loc.locate(r, dead)
        alive = np.isfinite(r).all(axis=1) & ~dead
        m = None if models is None or len(det) == 0 else [models[i]] * len(det)
        est.append(ref.refine(r, alive, det, m).p_n)
    return float(match_metrics(est, d)["rms_deg"])


# ------------------------------------------------------------------ bookkeeping (fast)


def test_kappa_set_blends_in_log_scale_and_round_trips(tmp_path: Path) -> None:
    ks = KappaSet(np.array([0.5, 1.0, 2.0]), [_tiny(1.0, True), _tiny(2.0, True), _tiny(4.0, True)])
    assert ks.blend(1.0).values.max() == pytest.approx(2.0)
    # halfway in ln s between 1 and 2 (s = √2): halfway between the tables
    assert ks.blend(math.sqrt(2.0)).values.max() == pytest.approx(3.0, rel=1e-6)
    assert ks.blend(10.0).values.max() == pytest.approx(4.0)  # clamped to the set
    ks.save(tmp_path / "k.npz")
    back = KappaSet.load(tmp_path / "k.npz")
    assert np.allclose(back.scales, ks.scales)
    assert np.array_equal(back.models[2].values, ks.models[2].values)
    with pytest.raises(ConfigError, match="increasing"):
        KappaSet(np.array([1.0, 0.5]), [_tiny(1.0), _tiny(2.0)])
    with pytest.raises(ConfigError, match="not found"):
        KappaSet.load(tmp_path / "missing.npz")


def test_node_correction_is_added_to_strut_tables_read_from_disk(tmp_path: Path) -> None:
    nominal, node_model = _tiny(1.0), _tiny(1.25)
    node_model.meta["node_response"] = {"scale": 0.5}
    node_model.save(tmp_path / "node-3.response.npz")
    node = NodeResponse.load(tmp_path / "node-3.response.npz", nominal)
    assert node.scale == 0.5
    assert np.allclose(node.correction, 0.25)
    assert NodeResponse.path_for(tmp_path / "node-3.magcal.json") == tmp_path / (
        "node-3.response.npz"
    )
    _tiny(2.0).save(tmp_path / table_name(7, Side.LOWER))
    got = StrutTables(tmp_path, correction=node.correction).get(7, Side.LOWER)
    assert got is not None and np.allclose(got.values, 2.25)
    plain = StrutTables(tmp_path).get(7, Side.LOWER)
    assert plain is not None and np.allclose(plain.values, 2.0)
    with pytest.raises(ConfigError, match="not a node response"):
        nominal.save(tmp_path / "x.npz")
        NodeResponse.load(tmp_path / "x.npz", nominal)


def test_headings_are_unwrapped_within_a_station() -> None:
    psi = np.radians([10.0, 40.0 + 180.0, 70.0, 100.0 - 180.0, 5.0, 35.0 + 180.0])
    st = np.array([0, 0, 0, 0, 1, 1])
    out = np.degrees(_unwrap(psi, st))
    steps = np.diff(out[:4])
    assert np.allclose((steps + 180) % 360 - 180, 30.0)
    assert ((out[5] - out[4] + 180) % 360 - 180) == pytest.approx(30.0)


# ------------------------------------------------------------------ shell (κ)


@pytest.mark.slow
def test_kappa_self_calibration_picks_the_shell_and_the_hybrid_gains() -> None:
    ks = kappa_set((0.4, 0.55, 0.75, 1.0))  # 0.5 is not a grid point: found by the blend search
    loc = Localizer.load(threads=1)
    got = {}
    for kappa in (0.5, 1.0):
        d = case(Condition("k", kappa_scale=kappa), 1, 16, 4811, (STRUT,), POPULATION, 1)
        r = d.readings.astype(np.float64)
        assert d.dead is not None
        starts = [loc.locate(r[i], d.dead[i]).p_n for i in range(len(d))]
        alive = np.isfinite(r).all(axis=2) & ~d.dead
        got[kappa] = choose(ks, r, alive, starts)
    assert 0.44 <= got[0.5].scale <= 0.56, got[0.5].scale
    assert 0.93 <= got[1.0].scale <= 1.07, got[1.0].scale
    assert got[0.5].costs[0] < got[0.5].costs[-1] / 20  # the nominal table is far off
    # other frames of the mis-modelled node: the hybrid on the node's table beats the nominal
    d = case(Condition("k", kappa_scale=0.5), 1, 20, 4811, (STRUT,), POPULATION, 1, frame_seed=4812)
    shipped = ks.nominal
    s = replace(RefineSettings.from_meta(shipped.meta), warm_deg=0.0)
    before = _refine_rms(Refiner(shipped, s), d, None)
    after = _refine_rms(Refiner(got[0.5].model, s), d, None)
    assert after < 0.5 * before, (after, before)
    assert after < 0.3, after


# ------------------------------------------------------------------ strut array


@pytest.mark.slow
def test_bake_at_the_planted_motion_reproduces_the_moved_table() -> None:
    var, side, sh = StrutVariation.draw(STRUT, POPULATION), Side.LOWER, ShellModel()
    base, tilts = strut_table(STRUT, POPULATION, side, sh), tilt_set()
    for shift_mm, tilt_deg in ((0.5, 0.0), (0.0, 2.0)):
        truth = from_table(
            moved_table(var, side, sh, *_motion(var, side, shift_mm, tilt_deg)),
            fold=False,
            gap_max=GAP_MAX,
        )
        pl = planted_motion(STRUT, POPULATION, side, shift_mm, tilt_deg)
        z = np.zeros(2)
        fit = ArrayFit(
            np.array(pl["shift_mm"][:2]),
            np.radians(pl["tilt_deg"]),
            z,
            z,
            np.zeros((1, 3)),
            z,
            z,
            0.0,
            0.0,
            0,
            0,
            0,
        )
        baked = bake(base, tilts, fit)
        # sensor directions near the array (θ < 50°) at gaps 0–4 mm; the tilted truth is lifted
        # so that no magnet face comes closer to the shell: the same array sits that much higher
        # in the baked table's gap coordinate
        rng = np.random.default_rng(5)
        v = rng.normal(size=(400, 3))
        v[:, 2] = np.abs(v[:, 2]) * 3.0
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        g = rng.uniform(0.0, 4e-3, 400)
        lift = pl["shift_mm"][2] * 1e-3
        want = truth.lookup(v, g)
        err = baked.lookup(v, g + lift) - want
        before = base.lookup(v, g + lift) - want
        assert float(np.sqrt(np.mean(err**2))) < 0.1 * float(np.sqrt(np.mean(before**2)))
        assert float(np.abs(err).max()) < 0.3e-3  # T


@pytest.mark.slow
@pytest.mark.parametrize("shift_mm, tilt_deg", [(0.5, 0.0), (0.0, 2.0)])
def test_strut_calibration_recovers_a_planted_motion_and_helps(
    shift_mm: float, tilt_deg: float
) -> None:
    var, side, sh = StrutVariation.draw(STRUT, POPULATION), Side.LOWER, ShellModel()
    truth = moved_table(var, side, sh, *_motion(var, side, shift_mm, tilt_deg))
    rng = np.random.default_rng([0x5E1F, 3])
    node = make_nodes(rng, 1)[0]
    mcal = calibrate_nodes([node], rng, sh)[0]
    fr = station_frames(truth, var, side, node, mcal, sh, 3, 8, rng)
    base, tilts = strut_table(STRUT, POPULATION, side, sh), tilt_set()
    fit, table = calibrate_strut(Localizer.load(threads=1), base, tilts, fr)
    pl = planted_motion(STRUT, POPULATION, side, shift_mm, tilt_deg)
    # within 0.05 mm and 0.2° per component (the fit's own standard errors are ≈ 0.01 mm and
    # ≈ 0.05°; the rest is the model's second-order tilt and the gap-dependent pivot)
    assert np.allclose(fit.shift_mm, pl["shift_mm"][:2], atol=0.05), (fit.to_dict(), pl)
    assert np.allclose(fit.tilt_deg, pl["tilt_deg"], atol=0.2), (fit.to_dict(), pl)
    assert fit.cost < 0.5 * fit.cost_start
    # evaluation frames of that connector on other nodes: the new table beats the old one
    cond = Condition("moved", shift_mm=shift_mm, tilt_deg=tilt_deg)
    d = case(cond, 1, 40, 4833, (STRUT,), POPULATION, 2)
    assert d.side is not None
    d = d.subset(np.flatnonzero(d.side[:, 0] == int(side))[:14])
    shipped = ResponseModel.load(
        Path(__file__).resolve().parents[1] / "freesn_agent" / "models" / "response.npz"
    )
    ref = Refiner(shipped, replace(RefineSettings.from_meta(shipped.meta), warm_deg=0.0))
    before = _refine_rms(ref, d, [base] * len(d))
    after = _refine_rms(ref, d, [table] * len(d))
    assert after < 0.5 * before, (after, before)


def test_the_agent_refines_on_its_self_calibrated_shell(tmp_path: Path) -> None:
    from freesn_agent.localizer.options import DEFAULT_RESPONSE, load_localizer, parse_options

    class Cfg:
        kind, module_id = "node", 4
        epoch_file = str(tmp_path / "epoch")
        localizer_model, localizer_threshold = "", 0.9

    shipped = ResponseModel.load(DEFAULT_RESPONSE)
    opts = parse_options({"refine": True, "backend": "numpy"}, "node.toml", tmp_path)
    plain = load_localizer(Cfg(), opts)
    assert plain.refiner.model.meta.get("node_response") is None
    assert plain.strut_tables.correction is None
    mine = ResponseModel(
        shipped.stored_values() * np.float32(1.01),
        shipped.gap,
        shipped.theta_split,
        shipped.dtheta_fine,
        shipped.dtheta_coarse,
        shipped.dphi,
        shipped.fold,
        {**shipped.meta, "node_response": {"scale": 0.9}},
    )
    mine.save(tmp_path / "node-4.response.npz")
    loc = load_localizer(Cfg(), opts)
    assert loc.refiner.model.meta["node_response"]["scale"] == 0.9
    assert loc.refiner.settings.max_rms == shipped.meta["refine"]["max_rms"]
    corr = loc.strut_tables.correction
    assert corr is not None and np.allclose(corr, 0.01 * shipped.values, atol=1e-7)


@pytest.mark.slow
def test_calibrate_node_shell_writes_the_node_response(tmp_path: Path) -> None:
    from freesn_agent.calibrate_cli import add_arguments, run
    from freesn_agent.config import load_agent_config
    from freesn_agent.hal import HalContext
    from freesn_agent.localizer.options import load_localizer, localizer_options

    d = case(Condition("k", kappa_scale=0.5), 1, 16, 4811, (STRUT,), POPULATION, 1)

    class Port:  # the node's magnetometers play the recorded frames back
        i = 0

        def magnetometers(self) -> np.ndarray:
            self.i += 1
            out: np.ndarray = d.readings[(self.i - 1) % len(d)].astype(np.float64)
            return out

        def imu(self) -> tuple[np.ndarray, np.ndarray]:
            return np.array([0.0, 0.0, 9.81]), np.zeros(3)

    from freesn_agent.calibrate_shell import calibrate_shell

    kappa_set((0.4, 0.55, 0.75, 1.0)).save(tmp_path / "kappa.npz")
    cfg_path = tmp_path / "node-1.toml"
    cfg_path.write_text(
        '[agent]\nkind = "node"\nid = 1\ncoordinator = "127.0.0.1:7600"\n'
        '[localizer]\nrefine = true\n[magnetometer]\nbackend = "sim"\n[imu]\nbackend = "sim"\n'
    )
    cfg = load_agent_config(cfg_path)
    choice, path = calibrate_shell(
        cfg,
        tmp_path / "kappa.npz",
        frames=16,
        hal_ctx=HalContext(1, "node", sim=Port()),
        sleep=lambda s: None,
    )
    assert path == tmp_path / "node-1.response.npz" and path.is_file()
    assert 0.44 <= choice.scale <= 0.56
    loc = load_localizer(cfg, localizer_options(cfg))
    assert loc.refiner.model.meta["node_response"]["scale"] == pytest.approx(choice.scale, 1e-3)
    # the command line refuses a missing set with one ConfigError
    import argparse

    p = argparse.ArgumentParser()
    add_arguments(p)
    args = p.parse_args(["node", "--config", str(cfg_path), "--shell", str(tmp_path / "no.npz")])
    with pytest.raises(ConfigError, match="not found"):
        run(args)
