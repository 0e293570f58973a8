"""Arrays near the separation limit (issue 13): the node agent's close-pair refit
(``freesn_agent.localizer.pairs``) against the network alone, on planted close pairs built by the
lab's reproduction (``freesn_lab.localizer.pull``), and its ``[localizer] pair_refit`` option."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from freesn_agent.config import parse_agent_config
from freesn_agent.errors import ConfigError
from freesn_agent.localizer.model import Localizer
from freesn_agent.localizer.options import (
    LocalizerOptions,
    load_localizer,
    parse_options,
    with_pairs,
)
from freesn_agent.localizer.pairs import PairRefit, close_members
from freesn_lab.localizer.pull import (
    REST_HEIGHTS,
    frames,
    located_stage,
    measured_table,
    network_stage,
    split_errors,
    summarise,
)


@pytest.fixture(scope="module")
def network() -> Localizer:
    return Localizer.load(threads=1)


@pytest.fixture(scope="module")
def agent(network: Localizer) -> Localizer:
    """The localizer as the node agent runs it with default options (the swarm's shared
    network handed to the agent: :func:`with_pairs`)."""
    out: Localizer = with_pairs(network, LocalizerOptions())
    return out


def test_planted_close_pair_error_along_the_pair_removed(
    network: Localizer, agent: Localizer
) -> None:
    """Two arrays 55–57° apart (evaluation struts, calibrated nodes, random headings and gaps):
    the network's error towards the other array has RMS ≈0.8–0.9°; the agent's path brings it
    to ≈0.3° with no mean pull, and the error across the pair with it."""
    d = frames((55.0, 57.0), 2, 60, 4100, False, "dataset")
    net = summarise(split_errors(network_stage(network, d), d))
    fix = summarise(split_errors(located_stage(agent, d), d))
    assert fix["missed"] == net["missed"] <= 1 and fix["false_pos"] == 0  # nothing lost
    assert net["rms_towards_deg"] > 0.6  # the old behaviour
    assert fix["rms_towards_deg"] < 0.45
    assert abs(fix["bias_towards_deg"]) < 0.15
    assert fix["rms_across_deg"] < net["rms_across_deg"]
    assert fix["rms_deg"] < 0.6 * net["rms_deg"]


def test_three_close_arrays(network: Localizer, agent: Localizer) -> None:
    """Three arrays, each 56–60° from the first (a tetrahedron's node holds three at 60°),
    magnets resting on the shell as the swarm's connectors do (0–0.6 mm)."""
    d = frames((56.0, 60.0), 3, 30, 4200, False, "dataset", REST_HEIGHTS)
    net = summarise(split_errors(network_stage(network, d), d))
    fix = summarise(split_errors(located_stage(agent, d), d))
    assert fix["missed"] == 0 and fix["false_pos"] == 0
    assert fix["rms_deg"] < 0.45 and net["rms_deg"] > 0.8
    assert abs(fix["bias_towards_deg"]) < 0.15


def test_far_arrays_keep_the_network_answer(network: Localizer, agent: Localizer) -> None:
    """Beyond 65° (and for one array) the agent's answer is the network's, bit for bit."""
    d = frames((68.0, 75.0), 2, 20, 4300, False, "dataset")
    r = d.readings.astype(np.float64)
    assert d.dead is not None
    for i in range(len(d)):
        a, b = network.locate(r[i], d.dead[i]), agent.locate(r[i], d.dead[i])
        if close_members(a.p_n).any():  # an estimate pair measured under 65°: refitted
            continue
        assert np.array_equal(a.p_n, b.p_n)
    one = frames((60.0, 61.0), 1, 5, 4301, False, "dataset")
    for i in range(len(one)):
        x = one.readings[i].astype(np.float64)
        assert np.array_equal(network.locate(x).p_n, agent.locate(x).p_n)


def test_close_members() -> None:
    def unit(deg: float) -> list[float]:
        return [math.sin(math.radians(deg)), 0.0, math.cos(math.radians(deg))]

    p = np.array([unit(0.0), unit(60.0), unit(140.0)])
    assert close_members(p).tolist() == [True, True, False]
    assert close_members(p, 55.0).tolist() == [False, False, False]
    assert close_members(p[:1]).tolist() == [False]
    with pytest.raises(ValueError, match="pair_deg"):
        PairRefit(pair_deg=0.0)


def test_binning_by_measured_separation_shows_a_pull_the_network_does_not_have(
    network: Localizer,
) -> None:
    """The strut log binned the error by the *measured* separation; at a true 60° that binning
    selects frames whose errors point at each other: 'towards' > 0 below 60°, < 0 above, with
    no mean over all frames."""
    t = measured_table(network, 150, field="dataset", height_range=None)
    assert abs(t["all"]["bias_towards_deg"]) < 0.15
    assert t["58-59"]["bias_towards_deg"] > 0.3
    assert t["61-62"]["bias_towards_deg"] < -0.3


def test_pair_refit_option(tmp_path: Path, network: Localizer) -> None:
    class Cfg:
        localizer_model = ""
        localizer_threshold = 0.9

    on = load_localizer(Cfg(), parse_options({}, "n.toml", tmp_path))
    assert on.refiner is None and isinstance(on.pairs, PairRefit) and on.pairs.warm_deg > 0
    off = parse_options({"pair_refit": False}, "n.toml", tmp_path)
    assert load_localizer(Cfg(), off).pairs is None
    assert with_pairs(network, off) is network
    # the shared localizer handed to an agent is not changed; the agent's copy shares its engine
    mine = with_pairs(network, LocalizerOptions())
    assert network.pairs is None and mine.engine is network.engine
    assert with_pairs(mine, LocalizerOptions()) is mine
    # with refine = true the refiner fits every array: no pair stage
    refining = load_localizer(Cfg(), parse_options({"refine": True}, "n.toml", tmp_path))
    assert refining.pairs is None
    with pytest.raises(ConfigError, match=r"localizer\.pair_refit"):
        parse_options({"pair_refit": "yes"}, "n.toml", tmp_path)
    agent = {"kind": "node", "id": 3, "coordinator": "127.0.0.1:9000"}
    devices = {"magnetometer": {"backend": "sim"}, "imu": {"backend": "sim"}}
    doc = {"agent": agent, "localizer": {"pair_refit": False}, **devices}
    parse_agent_config(doc, "n.toml")  # a known key of [localizer]
    with pytest.raises(ConfigError, match="pair_refits"):
        parse_agent_config({**doc, "localizer": {"pair_refits": False}}, "n.toml")
