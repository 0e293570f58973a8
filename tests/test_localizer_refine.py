"""Refinement stage: shipped response model, fit, fallback, warm starts, the agent key."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from freesn_agent.errors import ConfigError
from freesn_agent.ids import Side
from freesn_agent.localizer.model import Localizer
from freesn_agent.localizer.options import DEFAULT_RESPONSE, load_localizer, parse_options
from freesn_agent.localizer.postprocess import Detections
from freesn_agent.localizer.refine import Refiner, RefineSettings
from freesn_agent.localizer.response_model import FORMAT, ResponseModel
from freesn_lab.localizer import baselines as bl
from freesn_lab.localizer.conditions import NOMINAL, Condition, case
from freesn_lab.localizer.response_file import from_table, nominal_model, strut_model
from freesn_lab.localizer.train import match_metrics
from freesn_sim.response import response_table
from freesn_sim.shell import ShellModel
from freesn_sim.variation import StrutVariation

from .helpers import random_unit


@pytest.fixture(scope="module")
def shipped() -> ResponseModel:
    return ResponseModel.load(DEFAULT_RESPONSE)


@pytest.fixture(scope="module")
def frames() -> object:
    """Calibrated frames of one unseen strut (evaluation population), one array, 8 new nodes."""
    return case(NOMINAL, 1, 30, 4711, (100,), 1, 8)


def test_response_model_matches_the_simulator_table(shipped: ResponseModel) -> None:
    rng = np.random.default_rng(3)
    v, g = random_unit(rng, 400), rng.uniform(0.0, 0.0055, 400)
    var = StrutVariation.draw(100, 1)
    t = response_table(var, Side.UPPER, ShellModel())
    np.testing.assert_allclose(from_table(t).lookup(v, g), t.lookup(v, g), rtol=0, atol=1e-15)
    nom = response_table(StrutVariation.nominal(), Side.LOWER, ShellModel())
    assert shipped.fold and shipped.meta["format"] == FORMAT
    np.testing.assert_allclose(shipped.lookup(v, g), nom.lookup(v, g), rtol=0, atol=2e-9)
    assert DEFAULT_RESPONSE.stat().st_size < 2_500_000
    # gradients of the interpolant against finite differences
    for m in (shipped, from_table(t)):
        b, dv, bg = m.lookup_grad(v, g)
        tan = random_unit(rng, 400)
        tan -= np.sum(tan * v, 1, keepdims=True) * v
        tan /= np.linalg.norm(tan, axis=1, keepdims=True)
        vp = v + 1e-6 * tan
        vp /= np.linalg.norm(vp, axis=1, keepdims=True)
        num = (m.lookup(vp, g) - b) / 1e-6
        scale = np.abs(num).max(axis=1) + 1e-7
        assert (
            np.percentile(np.abs(num - np.einsum("ncj,nj->nc", dv, tan)).max(1) / scale, 99) < 1e-4
        )
        numg = (m.lookup(v, g + 1e-8) - b) / 1e-8
        assert np.percentile(np.abs(numg - bg).max(1) / (np.abs(numg).max(1) + 1e-9), 99) < 1e-4


def test_response_file_round_trip_and_refusals(tmp_path: Path, shipped: ResponseModel) -> None:
    p = tmp_path / "r.npz"
    shipped.save(p)
    back = ResponseModel.load(p)
    np.testing.assert_array_equal(back.values, shipped.values)
    assert back.meta["refine"] == shipped.meta["refine"]
    sel = shipped.meta["selection"]
    assert sel["struts"] == [200, 201, 202] and sel["fits"] >= 200  # the lab's selection set
    with pytest.raises(ConfigError, match="not found"):
        ResponseModel.load(tmp_path / "missing.npz")
    bad = tmp_path / "bad.npz"
    np.savez(
        bad, values=shipped.values[:2], gap_m=shipped.gap, meta=np.array(json.dumps(shipped.meta))
    )
    with pytest.raises(ConfigError, match="gaps"):
        ResponseModel.load(bad)


def _run(
    loc: Localizer, ref: Refiner, d: object, calibrated: bool
) -> tuple[dict[str, float], dict[str, float], float]:
    models = bl.Models(1)
    net, hyb, fb, n = [], [], 0, 0
    for i in range(len(d.readings)):  # type: ignore[attr-defined]
        r = d.readings[i].astype(np.float64)  # type: ignore[attr-defined]
        dead = d.dead[i]  # type: ignore[attr-defined]
        det = loc.locate(r, dead)
        net.append(det.p_n)
        mods = models.identify(det.p_n, d, i) if calibrated else None  # type: ignore[arg-type]
        out = ref.refine(r, bl.usable(r, dead), det, mods)
        hyb.append(out.p_n)
        if len(det):
            fb += int((~ref.last.ok).sum())  # type: ignore[union-attr]
            n += len(det)
    return match_metrics(net, d), match_metrics(hyb, d), fb / max(n, 1)  # type: ignore[arg-type]


def test_hybrid_beats_the_network_on_calibrated_data(
    frames: object, shipped: ResponseModel
) -> None:
    loc = Localizer.load()
    ref = bl.hybrid_refiner(shipped)
    net, hyb, fb = _run(loc, ref, frames, calibrated=True)  # the strut's own response
    assert hyb["f1"] == net["f1"] == 1.0
    assert hyb["rms_deg"] < 0.35 * net["rms_deg"] and hyb["rms_deg"] < 0.2, (net, hyb)
    assert fb <= 0.05
    _, nom, fb = _run(loc, ref, frames, calibrated=False)  # the shipped nominal model
    assert nom["rms_deg"] < 0.7 * net["rms_deg"] and fb <= 0.1, (net, nom)


def test_hybrid_falls_back_when_the_model_does_not_hold(shipped: ResponseModel) -> None:
    loc = Localizer.load()
    ref = bl.hybrid_refiner(shipped)
    # 2 mT per-sensor offsets left uncalibrated: the residual says the model does not hold
    d = case(Condition("off", offset_mT=2.0, calibrate=False), 1, 20, 4712, (100,), 1, 8)
    net, hyb, fb = _run(loc, ref, d, calibrated=False)
    assert fb >= 0.9 and hyb["rms_deg"] <= net["rms_deg"] * 1.02 + 1e-9, (net, hyb, fb)
    # a field 40 % stronger than the model: mostly absorbed by a smaller gap, partly rejected;
    # either way no worse than the network
    d = case(NOMINAL, 1, 20, 4713, (100,), 1, 8)
    d.readings = d.readings * np.float32(1.4)
    net, hyb, fb = _run(loc, ref, d, calibrated=False)
    assert fb >= 0.5 and hyb["rms_deg"] <= net["rms_deg"] * 1.02 + 1e-9, (net, hyb, fb)


@pytest.mark.slow
def test_hybrid_falls_back_when_the_shell_saturates_differently(shipped: ResponseModel) -> None:
    """κ × 0.5 (the shell's flux capacity halved, new tables: ≈ 1 min the first time)."""
    d = case(Condition("kappa", kappa_scale=0.5), 1, 30, 4714, (100,), 1, 8)
    net, hyb, fb = _run(Localizer.load(), bl.hybrid_refiner(shipped), d, calibrated=True)
    # most fits are refused; the few that pass the residual test are no worse than the network
    assert fb >= 0.75 and hyb["rms_deg"] <= net["rms_deg"] * 1.02 + 1e-9, (net, hyb, fb)


def test_fit_recovers_a_pose_and_warm_starts_agree(frames: object, shipped: ResponseModel) -> None:
    d = frames
    ref = Refiner(strut_model(100, 1, Side(int(d.side[0, 0]))), RefineSettings(max_rms=math.inf))  # type: ignore[attr-defined]
    r = d.readings[0].astype(np.float64)  # type: ignore[attr-defined]
    alive = bl.usable(r, d.dead[0])  # type: ignore[attr-defined]
    pose = bl.true_pose(d, 0)  # type: ignore[arg-type]
    start = pose[0] + np.array([[0.01, -0.008, 0.004]])  # ≈ 0.8° off, no heading/gap known
    f = ref.fit(r, alive, start / np.linalg.norm(start))
    err = math.degrees(math.acos(min(1.0, float(f.p_n[0] @ pose[0][0]))))
    assert err < 0.2 and abs(f.gap[0] - pose[2][0]) < 3e-4, (err, f.gap, pose[2])
    dh = (f.heading[0] - pose[1][0] + math.pi) % (2 * math.pi) - math.pi
    assert abs(dh) < math.radians(5.0)
    # warm starts on a frame stream give the cold answer
    loc = Localizer.load()
    cold = bl.hybrid_refiner(shipped)
    warm = Refiner(shipped, replace(cold.settings, warm_deg=3.0))
    rng = np.random.default_rng(5)
    det = loc.locate(r, d.dead[0])  # type: ignore[attr-defined]
    for _ in range(4):
        rr = r + rng.normal(0.0, 2e-6, r.shape)
        a = cold.refine(rr, alive, Detections(det.p_n, det.score, det.triangle))
        b = warm.refine(rr, alive, Detections(det.p_n, det.score, det.triangle))
        ang = math.degrees(math.acos(min(1.0, float(a.p_n[0] @ b.p_n[0]))))
        assert ang < 0.1  # the chord step vs a full fit: a small fraction of the 0.5° it removes
    assert warm.last is not None and warm.last.iterations <= warm.settings.warm_iter + 1


def test_refine_key_builds_the_refining_localizer(tmp_path: Path) -> None:
    class Cfg:
        localizer_model = ""
        localizer_threshold = 0.9

    opts = parse_options({"refine": True, "backend": "numpy"}, "node.toml", tmp_path)
    loc = load_localizer(Cfg(), opts)
    assert loc.backend == "numpy" and isinstance(loc.refiner, Refiner)
    assert (
        loc.refiner.settings.warm_deg > 0
        and loc.refiner.settings.max_rms
        == ResponseModel.load(DEFAULT_RESPONSE).meta["refine"]["max_rms"]
    )
    with pytest.raises(ConfigError, match="not found"):
        load_localizer(
            Cfg(), parse_options({"refine": True, "response": "nope.npz"}, "n.toml", tmp_path)
        )
    with pytest.raises(ConfigError, match=r"localizer\.refine"):
        parse_options({"refine": "yes"}, "n.toml", tmp_path)
    assert nominal_model().fold


def test_fit_kernels_match_their_references(shipped: ResponseModel) -> None:
    """The LM's fused field + Jacobian (``FitKernel.field_jacobian``) against the lookup and
    its gradient assembled the long way and against central differences; the basis, Rodrigues
    and solve shortcuts against the project's / numpy's / scipy's versions."""
    from scipy.spatial.transform import Rotation

    from freesn_agent.frames import frames as sensor_frames
    from freesn_agent.frames import tangent_basis
    from freesn_agent.grid import grid
    from freesn_agent.localizer import fit_kernel as fk

    rng = np.random.default_rng(11)
    ref = Refiner(shipped)
    k = 6
    p = random_unit(rng, k)
    p[0] = (0.0, 0.0, 1.0)  # a pole: the reference turns to x
    h, g = rng.uniform(-math.pi, math.pi, k), rng.uniform(0.0, 0.0055, k)
    B, J = ref.field_and_jacobian(p, h, g)  # (k, 42, 3), (k, 42, 3, 4)
    n, e = tangent_basis(p)
    np.testing.assert_allclose(np.stack(fk.basis_rows(p)), np.stack([n, e]), rtol=0, atol=1e-15)
    R = np.stack([np.cos(h)[:, None] * n + np.sin(h)[:, None] * e, p], axis=2)
    R = np.concatenate([R[:, :, :1], np.cross(p, R[:, :, 0])[:, :, None], R[:, :, 1:]], axis=2)
    sites, R_n_m = grid().sites, sensor_frames().R_n_m
    Q = np.einsum("sji,ajk->asik", R_n_m, R)  # array frame -> sensor frame (k, 42, 3, 3)

    def field(Rs: np.ndarray, gs: np.ndarray) -> np.ndarray:
        v = np.einsum("sj,ajk->ask", sites, Rs).reshape(-1, 3)
        bv = shipped.lookup(v, np.repeat(gs, 42)).reshape(len(Rs), 42, 3)
        out: np.ndarray = np.einsum("sji,ajk,ask->asi", R_n_m, Rs, bv)
        return out

    np.testing.assert_allclose(B, field(R, g), rtol=0, atol=1e-15)
    # ∂B/∂ω = −[B]× + (dB/dv)[v]× in the array frame, from lookup_grad
    v = np.einsum("sj,ajk->ask", sites, R).reshape(-1, 3)
    b, D, bg = shipped.lookup_grad(v, np.repeat(g, 42))

    def skew(x: np.ndarray) -> np.ndarray:  # [x]× (N, 3, 3)
        out = np.zeros((len(x), 3, 3))
        out[:, 0, 1], out[:, 0, 2], out[:, 1, 2] = -x[:, 2], x[:, 1], -x[:, 0]
        return out - np.transpose(out, (0, 2, 1))

    jw = -skew(b) + D @ skew(v)
    want = np.concatenate([jw, 1e-3 * bg[:, :, None]], axis=2).reshape(k, 42, 3, 4)
    ok = (1.0 - v[:, 2] ** 2 > 1e-6).reshape(k, 42)  # not at the array's pole (θ = 0: e_θ, e_φ)
    np.testing.assert_allclose(J[ok], (Q @ want)[ok], rtol=0, atol=1e-12 * np.abs(J).max())
    # central differences of the interpolant (piecewise: a few cells are crossed)
    eps = 1e-7
    for c in range(4):
        d = np.zeros((k, 3))
        if c < 3:
            d[:, c] = eps
            num = (field(R @ fk.expm_rows(d), g) - field(R @ fk.expm_rows(-d), g)) / (2 * eps)
        else:
            num = (field(R, g + 1e-3 * eps) - field(R, g - 1e-3 * eps)) / (2 * eps)
        err = np.abs(num - J[..., c]).max(axis=2) / (np.abs(J[..., c]).max(axis=2) + 1e-7)
        assert np.percentile(err, 95) < 1e-4, (c, np.percentile(err, 95))
    w = rng.normal(0.0, 0.3, (20, 3))
    w[0] = 0.0
    np.testing.assert_allclose(
        fk.expm_rows(w), Rotation.from_rotvec(w).as_matrix(), rtol=0, atol=1e-15
    )
    A = rng.normal(size=(7, 7))
    A = A @ A.T + np.eye(7)
    rhs = rng.normal(size=7)
    x = fk.solve_small(A, rhs)
    assert x is not None
    np.testing.assert_allclose(x, np.linalg.solve(A, rhs), rtol=1e-12, atol=0)
    assert fk.solve_small(np.zeros((3, 3)), np.ones(3)) is None


def test_component_major_kernels_match_the_lookup(shipped: ResponseModel) -> None:
    """The refinement's re-laid-out tables (``fit_kernel``): the field, the start grid's lookup at
    its fixed gaps and the Jacobian's gap column agree with ``ResponseModel.lookup`` (folded and
    unfolded tables, φ across the wrap at 360°, θ at both poles)."""
    from freesn_agent.localizer.fit_kernel import kernel_of
    from freesn_agent.localizer.response_model import unfold_table

    rng = np.random.default_rng(5)
    v = random_unit(rng, 300)
    v[:4] = [(0.0, 0.0, 1.0), (0.0, 0.0, -1.0), (1.0, -1e-12, 0.0), (0.6, -1e-9, -0.8)]
    unfolded = shipped.with_values(unfold_table(shipped.stored_values(), shipped.dphi) * 1.1)
    for m in (shipped, unfolded):
        kern = kernel_of(m)
        assert kern is kernel_of(m)  # built once per model
        gaps = rng.uniform(0.0, m.gap_max, 3)
        x, y, z = (np.tile(v[:, c], (3, 1)) for c in range(3))  # (3 arrays, 300 points)
        want = np.stack([m.lookup(v, np.full(len(v), g)) for g in gaps])  # (3, 300, 3)
        got = np.moveaxis(kern.field(x, y, z, gaps), 0, -1)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.abs(want).max())
        G = kern.field_jacobian(x, y, z, gaps, 1e-3)  # (3, 5, 3, 300)
        np.testing.assert_allclose(np.moveaxis(G[:, 4], 0, -1), want, rtol=0, atol=1e-15)
        _, _, bg = m.lookup_grad(np.tile(v, (3, 1)), np.repeat(gaps, len(v)))
        np.testing.assert_allclose(
            np.moveaxis(G[:, 3], 0, -1).reshape(-1, 3), 1e-3 * bg, rtol=0, atol=1e-15
        )
        start_gaps = (0.0, 0.001, 0.0025)
        it, ft = kern.theta(v[:, 2])
        heads = np.array([0.0, 2.0])[:, None]  # the same sensors seen from two headings
        c, s = np.cos(heads), np.sin(heads)
        sf = kern.start_field(
            it, ft, c * v[:, 0] + s * v[:, 1], s * v[:, 0] - c * v[:, 1], start_gaps
        )
        for h in range(2):
            vh = np.stack(
                [c[h] * v[:, 0] + s[h] * v[:, 1], s[h] * v[:, 0] - c[h] * v[:, 1], v[:, 2]], 1
            )
            for k, g in enumerate(start_gaps):
                ref = m.lookup(vh, np.full(len(v), g))
                # the start grid's table is rounded to float32 once, as the lookup's own table
                np.testing.assert_allclose(sf[h, :, k], ref, rtol=1e-6, atol=1e-12)
