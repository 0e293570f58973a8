"""Fig. 18 rolling through the REAL swarm on the physics world: every node runs the shipped
localizer, tracker and filters, every strut its filters and controllers, the coordinator
identifies the tetrahedron from scratch, an operator starts the behaviour with a signed Behave,
and the runner drives it from the modules' own estimates (hinge gangs on the reported
``q_h_s``; occluded tracks held by the nodes' trackers).  The IMUs are calibrated before the run
(``calibrate_imu``: ``freesn calibrate imu`` on a twin of each chip), so the struts' filters let
gravity own the tilt and the localisation the heading; with raw accelerometers (the paper's
Eq. 12 correction) the apex strut's estimate stays far off and step 5 times out.

What runs: the first five steps of roll 1 of the shipped file (open the rear strut from the
apex, lean it back, lower the front arm in three ganged hinge steps until the apex lands), as a
behaviour of its own: ≈ 88 s simulated, ≈ 48 s CPU.  A whole roll is eleven steps, ≈ 175 s
simulated, and the four rolls run from the command line (``freesn swarm --world physics
--scenario fig18 --behaviour rolling --calibrate-imu --json``): seed 0, 2026-12-15, all 44
steps done, the eight changes identified within 0.1 s, 0 wrong / 0 phantom / 0 missing, centre
of mass 0.347 m forward (√3·a = 0.341 m), violation ≤ 0.021 mm — 624 s simulated in 338 s CPU
(0.049 CPU-s per module per simulated second), past the 300 s a test may take.  Where that CPU
goes: ``python -m bench physics`` (``fig18_swarm``; the magnetometer simulation is ≈ 30 % of it).
The hinge tasks carry ``tip_max_deg``: the nodes the hinge struts sit on must not tilt while the
front comes down (checked here from the truth too).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from freesn_agent.control.hinge import node_up
from freesn_coordinator.library import parse_behaviour
from freesn_sim.swarm import Swarm, SwarmOptions, run_on_loop

pytestmark = pytest.mark.slow

NAME = "rolling-lower"
HINGE_NODES = (2, 3)  # b and c: the hinge of roll 1
STEPS = 5  # open, lean back, three hinge waypoints: the apex lands


class _LowerSwarm(Swarm):
    """The swarm with the first ``STEPS`` steps of the shipped rolling behaviour in its library."""

    async def start_coordinator(self) -> None:
        import tomllib

        from freesn_lab import rolling

        await super().start_coordinator()
        self.up0 = {n: node_up(self.world.q_w_n(n)) for n in HINGE_NODES}
        doc = tomllib.loads(rolling.behaviour_toml(rolls=1))
        doc["behaviour"]["name"] = NAME
        tasks, syncs = [], 0
        for t in doc["task"]:
            tasks.append(t)
            syncs += t["kind"] == "sync"
            if syncs == STEPS:
                break
        doc["task"] = tasks
        b = parse_behaviour(doc, f"{NAME}.toml")
        runner = self.coordinator.core.behave
        runner.library[b.name] = b
        runner._matches = None  # the match cache is per topology version


def _run(seed: int) -> tuple[dict[str, Any], dict[int, float]]:
    """The run's JSON and the hinge nodes' tilt at the end against the start (deg, truth)."""
    pytest.importorskip("mujoco")
    opts = SwarmOptions(
        scenario="fig18", seed=seed, world="physics", behaviour=NAME, calibrate_imu=True
    )
    sw = _LowerSwarm(opts)
    res = run_on_loop(sw.run())
    tilt = {}
    for n, up0 in sw.up0.items():
        c = float(np.clip(np.dot(up0, node_up(sw.world.q_w_n(n))), -1.0, 1.0))
        tilt[n] = math.degrees(math.acos(c))
    return res, tilt


def test_fig18_lowers_the_front_arm_through_the_swarm() -> None:
    res, tilt = _run(0)
    b = res["behaviour"]
    assert b["phase"] == "DONE", b["detail"]
    assert len(b["steps"]) == STEPS
    # identified against the truth at the end, nothing believed that is not there
    assert res["identified"] and res["wrong_ids"] == [] and res["phantom"] == []
    # the one change: strut 4 lets go of the apex (node 4) when asked, identified at once; no
    # connector let go unasked, no track lost while the apex node turned and landed
    kinds = [(c["kind"], c["strut"], c["side"], c["node"]) for c in b["changes"]]
    assert kinds == [("detach", 4, "upper", 4)], kinds
    assert b["changes"][0]["identified_after_s"] is not None
    assert b["changes"][0]["identified_after_s"] < 2.0
    # the apex came down in front of the hinge: the centre of mass moved forward, not sideways
    dx, dy, dz = b["com_travel_m"]
    assert 0.02 < dx < 0.08 and abs(dy) < 0.01 and dz < -0.02, b["com_travel_m"]
    # fused poses while it moved, against the figure at the start (identified, still)
    pd = b["poses_during"]
    assert pd["samples"] >= 60
    assert pd["position_median_mm"] < 3.0 * pd["start_position_rms_mm"] + 1.0, pd
    assert pd["position_max_mm"] < 20.0, pd
    assert res["world"]["max_violation_m"] < 0.5e-3
    # the hinge nodes held still under the turning front (their tip limit is 10 deg)
    assert all(t < 3.0 for t in tilt.values()), tilt
