"""Dataset generation: format, determinism, geometry of draws, table vs direct model, CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from freesn_agent.cli import main
from freesn_agent.errors import ConfigError
from freesn_agent.grid import grid
from freesn_agent.ids import Side
from freesn_lab.localizer.datafile import LocalizerData, labels_from_p_n, load, save, validate
from freesn_lab.localizer.dataset import generate
from freesn_lab.sim_cli import parse_ids
from freesn_sim.field import ArrayPose, NodeFieldModel
from freesn_sim.response import (
    ResponseTable,
    TableGrid,
    attached_height_range,
    response_table,
)
from freesn_sim.shell import ShellModel, ShellParams
from freesn_sim.variation import StrutVariation
from tests.helpers import FAST_TABLE_GRID

# small, fast tables for tests (the default grid is checked against the direct model in bench)
SHELL = ShellModel(ShellParams(l_max=64))
FAST = FAST_TABLE_GRID


pytestmark = pytest.mark.usefixtures("no_disk_cache")


@pytest.fixture(scope="module")
def multi() -> LocalizerData:
    return generate(300, n_arrays=(1, 3), strut_ids=[0, 1, 2], seed=4, shell=SHELL, tgrid=FAST)


@pytest.mark.slow
def test_generate_format_and_labels(multi: LocalizerData) -> None:
    d = multi
    validate(d)
    assert d.readings.shape == (300, 42, 3) and d.readings.dtype == np.float32
    assert d.max_arrays == 3 and set(np.unique(d.n_arrays)) == {1, 2, 3}
    tri, sac = labels_from_p_n(d.p_n)
    assert np.array_equal(tri, d.triangle)
    assert np.allclose(sac[np.isfinite(sac)], d.sac[np.isfinite(d.sac)])
    lo, hi = attached_height_range()
    slots = np.arange(3)[None, :] < d.n_arrays[:, None]
    assert d.magnet_height is not None and d.strut_id is not None and d.heading is not None
    assert np.all((d.magnet_height[slots] >= lo) & (d.magnet_height[slots] <= hi))
    assert np.all(d.strut_id[~slots] == -1) and set(np.unique(d.strut_id[slots])) == {0, 1, 2}
    assert np.all(np.isnan(d.p_n[~slots]))
    # distinct struts within a sample, arrays ≥ 55° apart
    for i in np.flatnonzero(d.n_arrays > 1):
        n = d.n_arrays[i]
        assert len(set(d.strut_id[i, :n])) == n
        c = d.p_n[i, :n] @ d.p_n[i, :n].T
        off = c[~np.eye(n, dtype=bool)]
        assert np.all(off <= math.cos(math.radians(55.0)) + 1e-12)
    # the strongest reading sits near an array; readings are finite and in range
    assert np.isfinite(d.readings).all()
    assert np.nanmax(np.abs(d.readings)) <= 0.0500001


def test_same_seed_same_bytes(tmp_path: Path) -> None:
    kw = {
        "n_arrays": (1, 2),
        "strut_ids": [0],
        "seed": 11,
        "shell": SHELL,
        "tgrid": FAST,
        "dead_sensors": 2,
    }
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    save(a, generate(120, **kw))  # type: ignore[arg-type]
    save(b, generate(120, **kw))  # type: ignore[arg-type]
    assert a.read_bytes() == b.read_bytes()
    c = tmp_path / "c.npz"
    kw["seed"] = 12
    save(c, generate(120, **kw))  # type: ignore[arg-type]
    assert a.read_bytes() != c.read_bytes()
    d = load(a)
    assert d.meta["seed"] == 11 and len(d) == 120


@pytest.mark.slow
def test_disk_cache_gives_identical_data(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    kw = {"strut_ids": [1], "seed": 2, "shell": SHELL, "tgrid": FAST}
    ref = generate(50, **kw)  # type: ignore[arg-type]
    monkeypatch.setenv("FREESN_SIM_CACHE", str(tmp_path))
    from freesn_sim import response as ds

    ds._MEM_CACHE.clear()
    first = generate(50, **kw)  # type: ignore[arg-type]  # builds and writes the table
    assert list(tmp_path.glob("table-*.npy"))
    ds._MEM_CACHE.clear()
    second = generate(50, **kw)  # type: ignore[arg-type]  # reads it back
    assert np.array_equal(ref.readings, first.readings)
    assert np.array_equal(ref.readings, second.readings)


@pytest.mark.slow
def test_dead_and_stuck_sensors_in_dataset() -> None:
    d = generate(
        80, strut_ids=[0], seed=1, shell=SHELL, tgrid=FAST, dead_sensors=3, stuck_sensors=1
    )
    assert d.dead is not None
    assert np.all(d.dead.sum(axis=1) == 3)
    assert np.array_equal(np.isnan(d.readings).all(axis=2), d.dead)


@pytest.mark.slow
def test_table_matches_direct_model() -> None:
    var = StrutVariation.draw(2, 0)
    # the default angular grid and gap steps, gaps 0-2 mm only
    tg = TableGrid(gap_segments=((0.0005, 0.000125),))
    shell = ShellModel()  # default l_max: the two computation frames agree only when converged
    table = ResponseTable.build(var, Side.UPPER, shell, tgrid=tg)
    model = NodeFieldModel(shell=shell, earth_field_w=(0.0, 0.0, 0.0))
    rng = np.random.default_rng(8)
    sites = grid().sites
    worst = 0.0
    for _ in range(4):
        p = rng.standard_normal(3)
        p /= np.linalg.norm(p)
        pose = ArrayPose(
            p, float(rng.uniform(-3, 3)), float(rng.uniform(-0.003, 0.0)), var, Side.UPPER
        )
        direct = model.field_at_sensors([pose])
        R = pose.R_n_v()
        tab = table.lookup(sites @ R, np.full(42, pose.gap())) @ R.T
        worst = max(worst, float(np.max(np.abs(tab - direct)) / np.max(np.abs(direct))))
    # the shell model's own discretisation error at contact differs between the two computation
    # frames (≈ 0.1-0.2 % at l_max 160, shell.py docstring) plus the table's interpolation
    assert worst < 5e-3


@pytest.mark.slow
def test_free_space_dataset_matches_sum_of_arrays() -> None:
    """With the shell off and ideal sensors the table path is the magpylib field."""
    from freesn_sim.sensors import SensorParams

    ideal = SensorParams(
        mlx_noise_xy=0,
        mlx_noise_z=0,
        mlx_offset=0,
        mlx_gain_sigma=0,
        mlx_misalign=0,
        mlx_full_scale=10.0,
    )
    d = generate(
        6,
        n_arrays=2,
        strut_ids=[0, 1],
        seed=3,
        shell=False,
        tgrid=TableGrid(gap_segments=((0.006, 0.001),)),
        sensor_params=ideal,
        res=3,
        earth_field_w=(0, 0, 0),
        height_range=(0.004, 0.005),
    )
    model = NodeFieldModel(shell=False, earth_field_w=(0.0, 0.0, 0.0))
    from freesn_agent.frames import frames

    assert d.strut_id is not None and d.heading is not None and d.magnet_height is not None
    # the side of each array is not stored; the field of a side-swapped strut differs, so
    # accept the side that matches
    for i in range(len(d)):
        best = np.inf
        for sides in ((0, 0), (0, 1), (1, 0), (1, 1)):
            poses = [
                ArrayPose(
                    d.p_n[i, a],
                    float(d.heading[i, a]),
                    float(d.magnet_height[i, a]),
                    StrutVariation.draw(int(d.strut_id[i, a]), 0),
                    Side(sides[a]),
                )
                for a in range(2)
            ]
            b = frames().node_to_sensor(model.field_at_sensors(poses))
            best = min(best, float(np.max(np.abs(b - d.readings[i]))))
        assert best < 2e-3 * np.max(np.abs(d.readings[i])) + 2e-5


def test_bad_arguments_raise_config_error() -> None:
    with pytest.raises(ConfigError, match="n_arrays"):
        generate(10, n_arrays=13, shell=SHELL, tgrid=FAST)
    with pytest.raises(ConfigError, match="height_range"):
        generate(10, height_range=(-0.02, 0.0), shell=SHELL, tgrid=FAST)
    with pytest.raises(ConfigError, match="struts"):
        parse_ids("3-1")
    assert parse_ids("0-2,7, 9") == [0, 1, 2, 7, 9]


def test_response_table_cache_in_memory() -> None:
    var = StrutVariation.draw(0, 0)
    t1 = response_table(var, Side.LOWER, SHELL, tgrid=FAST)
    t2 = response_table(var, Side.LOWER, SHELL, tgrid=FAST)
    assert t1 is t2


@pytest.mark.slow
def test_cli_dataset_and_describe(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "d.npz"
    rc = main(
        [
            "sim",
            "dataset",
            "--arrays",
            "1-2",
            "--samples",
            "40",
            "--struts",
            "0",
            "--seed",
            "3",
            "--out",
            str(out),
            "--coarse",
            "--l-max",
            "48",
        ]
    )
    assert rc == 0 and out.exists()
    d = load(out)
    assert len(d) == 40 and d.max_arrays == 2
    assert (
        main(
            ["sim", "dataset", "--samples", "5", "--struts", "x", "--out", str(tmp_path / "e.npz")]
        )
        == 2
    )
    assert main(["sim"]) == 2  # no action: usage
    capsys.readouterr()
    assert main(["sim", "describe", "--json", "--l-max", "64"]) == 0
    s = json.loads(capsys.readouterr().out)
    over = s["placements"]["over_sensor_0"]
    assert over["free_mT"]["nearest"] > 100.0  # free space: far above the 50 mT range
    assert over["shell_mT"]["nearest"] < s["mlx90393"]["range_mT"][0]
    assert over["shell_mT"]["next"] < over["shell_mT"]["nearest"]
