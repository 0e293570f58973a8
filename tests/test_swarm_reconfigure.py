"""Configurations in motion on the fake swarm (issue 12): real agents and coordinator on loopback,
the scenario's motions played through the agents' commands and the world.

* ``reconfigure``: a strut lets go (its lifter), drives round a node, connects to another node; a
  second strut is pulled off by hand and put back.  Every change is followed: identified within
  10 s, 0 wrong, 0 phantom, fused poses back within twice their static error within 5 s.
* a connector driven along a 90° arc while tracked keeps its identity (no re-identification).
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from freesn_sim.swarm import SwarmOptions
from freesn_sim.swarm.clock import run_on_loop
from freesn_sim.swarm.launcher import Swarm

pytestmark = pytest.mark.slow


def test_reconfigure_is_followed_change_by_change() -> None:
    sw = Swarm(SwarmOptions(scenario="reconfigure", seed=0, loss=0.2))
    res = run_on_loop(sw.run(), False)
    assert res["identified"] and res["wrong_ids"] == [] and res["phantom"] == []
    kinds = [(c["kind"], c["strut"], c["side"], c["node"]) for c in res["changes"]]
    assert kinds == [
        ("detach", 3, "lower", 3),
        ("attach", 3, "lower", 4),
        ("detach", 2, "lower", 2),
        ("detach", 2, "upper", 3),
        ("attach", 2, "lower", 2),
        ("attach", 2, "upper", 3),
    ]
    for c in res["changes"]:
        assert c["identified_after_s"] is not None and c["identified_after_s"] <= 10.0, c
        assert c["poses_recovered_after_s"] is not None, c
        assert c["poses_recovered_after_s"] - c["identified_after_s"] <= 5.0, c
    assert [m["refused"] for m in res["motions"]] == [[]] * 5
    assert [m["commands"] for m in res["motions"]] == [1, 1, 1, 0, 0]
    assert res["refused_ids"] == 0 and res["fusion_errors"] == 0
    # the fused poses at the end: within twice the static figure
    assert res["position_rms_mm"] <= 2.0 * res["static_position_rms_mm"]


ARC = """
name = "arc"
description = "one strut on a fixed node drives its connector 90 degrees round the node"

[[nodes]]
id = 1
position = [0.0, 0.0, 0.25]
fixed = true

[[struts]]
id = 1

[[connections]]
strut = 1
side = "lower"
node = 1
polar_deg = 60.0
azimuth_deg = 0.0

[[motions]]
strut = 1
side = "lower"
dwell_s = 3.0
waypoints = [{waypoints}]
"""


def test_a_connector_driven_along_a_90_degree_arc_keeps_its_identity(tmp_path: Path) -> None:
    pts = []
    for k in range(1, 10):  # 10° steps at polar 60°: azimuth 10° ... 90°
        az = math.radians(10.0 * k)
        s = math.sin(math.radians(60.0))
        pts.append(f"[{s * math.cos(az):.9f}, {s * math.sin(az):.9f}, 0.5]")
    path = tmp_path / "arc.toml"
    path.write_text(ARC.format(waypoints=", ".join(pts)))
    sw = Swarm(SwarmOptions(scenario=str(path), seed=0))
    res = run_on_loop(sw.run(), False)
    assert res["identified"] and res["changes"] == [] and res["phantom"] == []
    from freesn_agent.ids import Side

    p = sw.world.p_n(1, Side.LOWER)
    assert math.degrees(math.atan2(p[1], p[0])) == pytest.approx(90.0, abs=3.0)
    core = sw.coordinator.core
    # one identification, never left, never refused: the track kept its identity
    assert list(core.identified_at) == [(1, Side.LOWER)]
    assert not any("left" in text for _, text in core.events), core.events
    assert not core.refused and core.identifier.rounds <= 30
