"""``freesn eval localizer|filters|fusion --plot DIR`` (issue 15 item 5): the figures are
written, are real images (not blank), and the numbers they carry (title and PNG text chunk) are
the JSON numbers of the same run; where the figure plots the samples a JSON statistic is made
of, the statistic recomputed from the plotted samples equals the JSON's.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from freesn_lab.plots import read_numbers


def _is_picture(path: Path) -> None:
    from PIL import Image

    assert path.stat().st_size > 20_000
    with Image.open(path) as im:
        assert im.format == "PNG" and im.size[0] >= 600 and im.size[1] >= 400
        grey = np.asarray(im.convert("L"), dtype=float)
    assert grey.std() > 5.0  # lines, text and markers, not a blank canvas
    assert (grey < 100).mean() > 0.005


def test_fusion_plot_through_the_cli_has_the_runs_numbers(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from freesn_agent.cli import main

    argv = ["eval", "fusion", "--source", "truth+noise", "--max-time", "4", "--json"]
    assert main([*argv, "--plot", str(tmp_path / "figs")]) == 0
    res = json.loads(capsys.readouterr().out)
    png = tmp_path / "figs" / "fig16.png"
    _is_picture(png)
    nums = read_numbers(png)
    for row in ("left_path", "right_path", "optimised"):
        assert nums[row] == {k: res[row][k] for k in ("position_rms_mm", "orientation_rms_deg")}
    assert nums["samples"] == res["samples"] == 40
    assert nums["estimates_source"] == "truth+noise"


def test_fusion_traces_are_the_scored_samples() -> None:
    from freesn_agent import quat
    from freesn_lab.fusion.evaluate import EvalConfig, evaluate

    tr: dict[str, Any] = {}
    res = evaluate(EvalConfig(max_time_s=3.0), source="truth+noise", traces=tr)
    p_true, q_true = tr["truth"]
    assert len(tr["t"]) == len(p_true) == res["samples"] == 30
    for row in ("left_path", "right_path", "optimised"):  # the RMS of the plotted poses
        p = tr[row][0]
        rms_mm = 1e3 * math.sqrt(float(np.mean(np.sum((p - p_true) ** 2, axis=1))))
        assert round(rms_mm, 3) == res[row]["position_rms_mm"]
        ang = [quat.geodesic_angle(a, b) for a, b in zip(tr[row][1], q_true, strict=True)]
        rms_deg = math.degrees(math.sqrt(float(np.mean(np.square(ang)))))
        assert round(rms_deg, 3) == res[row]["orientation_rms_deg"]


@pytest.mark.slow  # 3-4 s alone, 10+ s on a loaded machine
def test_filters_plots_carry_table_ii_iii_numbers(tmp_path: Path) -> None:
    from freesn_lab.filters.evaluate import deg_stats, evaluate
    from freesn_lab.plots.filters import FilterFigures, variation_deg

    figs = FilterFigures(str(tmp_path))
    res = evaluate(0, max_time_s=6.0, source="truth+noise", cases=("paper",), observe=figs)
    paths = figs.write(res)
    assert [p.name for p in paths] == ["fig14_paper.png", "fig15_paper.png"]
    for p in paths:
        _is_picture(p)
    single = res["cases"]["paper"]["single_strut"]
    n14 = read_numbers(paths[0])
    assert n14["z_meas_central_deg"] == single["z_meas_central_deg"]["rms"]
    assert n14["geodesic_deg"] == single["geodesic_deg"]["rms"]
    assert n14["euler_alpha_deg"] == single["euler_alpha_deg"]["rms"]
    five = res["cases"]["paper"]["five_struts"]
    n15 = read_numbers(paths[1])
    (still,) = five["still_struts"]
    assert n15["still"] == [{"strut": still["strut"], **still["measurement_variation_deg"]}]
    # the plotted variation samples are the JSON's: same statistics from them
    v = variation_deg(figs.traces[("paper", "five")].struts[still["strut"]])
    again = deg_stats(np.radians(v))
    assert again["rms"] == pytest.approx(still["measurement_variation_deg"]["rms"], abs=1e-9)
    assert again["mean"] == pytest.approx(still["measurement_variation_deg"]["mean"], abs=1e-9)
    assert len(v) > 50
    assert n15["moving"] == {
        str(p["strut"]): p["z_meas_central_deg"]["rms"] for p in five["per_strut"]
    }


@pytest.mark.slow
def test_localizer_fig13_numbers_and_samples(tmp_path: Path) -> None:
    from freesn_lab.localizer.evaluate import evaluate, figure_numbers, plot_cases

    tr: dict[str, Any] = {}
    res = evaluate(None, 20, 0, 0, (1,), 0, traces=tr)
    paths = plot_cases(res, tr, str(tmp_path))
    assert [p.name for p in paths] == ["fig13_1-array.png", "fig13_1-array_1-3-dead-sensors.png"]
    for p, row in zip(paths, res["cases"], strict=True):
        _is_picture(p)
        nums = read_numbers(p)
        assert nums == figure_numbers(row)
        assert nums["rms_deg"] == row["network"]["rms_deg"]
        e = tr[row["case"]]["err_deg"]  # the plotted errors make the JSON's RMS
        assert round(float(np.sqrt(np.mean(e**2))), 4) == row["network"]["rms_deg"]
        assert tr[row["case"]]["p_true"].shape == (len(e), 3)
