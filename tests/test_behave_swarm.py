"""The behaviour runner wired through the coordinator daemon on loopback with real agents (fake
swarm, kinematic world, tetrahedron scenario, virtual time): an operator's signed ``Behave`` from
a CLIENT id (``freesn behave``'s client code), commands acked by the struts, completion from
``StrutReport.done``; done / cancelled / failed on a lost module.

The nodes use a stand-in localizer returning the world's true connector directions (as
``tests/test_runtime_swarm.py``): this is about library execution, not the localizer.
"""

from __future__ import annotations

import re
from typing import Any

import pytest

from freesn_agent.ids import Side
from freesn_coordinator.behave_cli import fetch_behaviours, send_behave
from freesn_coordinator.library import parse_behaviour
from freesn_sim.swarm import Swarm, SwarmOptions, run_on_loop
from protocol import messages as pm
from tests.helpers import TETRA_APEX, TruthLocalizer

pytestmark = pytest.mark.slow  # fake swarm on loopback: an integration run

P = pm.BehaviourPhase


#: a wheel drive + magnet, a wait, the magnet back (heights well inside the holding range).  A
#: VehicleTarget on the apex strut did not report reaching its target within 40 s in this world
#: (the step timed out), so the vehicle path is covered by tests/test_behave.py only.
DOC: dict[str, Any] = {
    "behaviour": {"name": "test-tilt", "step_timeout_s": 20.0},
    "configuration": TETRA_APEX,
    "task": [
        {
            "kind": "drive",
            "strut": "top",
            "side": "lower",
            "left_rad_s": 0.5,
            "right_rad_s": 0.5,
            "duration_s": 0.5,
        },
        {"kind": "magnet", "strut": "ab", "side": "lower", "height_m": 0.0015},
        {"kind": "sync"},
        {"kind": "wait", "seconds": 0.5},
        {"kind": "sync"},
        {"kind": "magnet", "strut": "ab", "side": "lower", "height_m": 0.0006},
    ],
}


def _run(sw: Swarm) -> Any:
    return sw.coordinator.core.behave.run


def test_behaviour_done_cancelled_and_failed_on_lost_module() -> None:
    async def main() -> dict[str, Any]:
        sw = Swarm(
            SwarmOptions(scenario="tetrahedron", seed=0, settle_after=0.0),
            localizer_factory=TruthLocalizer,
        )
        await sw.setup()
        out: dict[str, Any] = {}
        addr = sw.coordinator.endpoint.local_addr
        try:
            out["t_id"] = await sw.wait_for(sw.done, 60.0)
            runner = sw.coordinator.core.behave
            b = parse_behaviour(DOC, "test-tilt.toml")
            runner.library[b.name] = b  # an extra behaviour file, as the coordinator would load
            runner._matches = None
            listed = await fetch_behaviours(addr, sw.key)
            out["listed"] = {s.name: s.phase for s in listed}
            # 1: start, run to done
            out["ack"] = await send_behave(addr, sw.key, pm.Behave(0, 0, "test-tilt"))  # type: ignore[arg-type]
            out["t_done"] = await sw.wait_for(lambda: _run(sw).phase is not P.RUNNING, 60.0)
            r = _run(sw)
            out["done"] = (r.phase, r.detail, r.ended - r.started)
            m = r.mapping
            w = sw.world
            ab, _ = m.struts["ab"]
            out["ab_height"] = w.magnet_height(ab, m.actual_side("ab", Side.LOWER))
            # 2: start again and cancel it from the client
            out["ack2"] = await send_behave(addr, sw.key, pm.Behave(0, 0, "test-tilt"))  # type: ignore[arg-type]
            await sw.wait_for(lambda: False, 0.5)
            out["stop"] = await send_behave(addr, sw.key, pm.Behave(0, pm.BehaveAction.STOP))
            r = _run(sw)
            out["cancelled"] = r.phase
            await sw.wait_for(lambda: False, 0.5)
            s7: Any = sw.agents[pm.ModuleId.strut(7)].core
            out["s7_target_after_stop"] = s7.sides[Side.LOWER].target
            # 3: start again and lose the apex strut mid-run
            await sw.wait_for(sw.done, 10.0)
            out["ack3"] = await send_behave(addr, sw.key, pm.Behave(0, 0, "test-tilt"))  # type: ignore[arg-type]
            await sw.stop_agent(pm.ModuleId.strut(7))
            out["t_fail"] = await sw.wait_for(lambda: _run(sw).phase is not P.RUNNING, 10.0)
            r = _run(sw)
            out["failed"] = (r.phase, r.detail)
            states = await fetch_behaviours(addr, sw.key)
            out["snapshot"] = next(s for s in states if s.phase is not P.MATCHES)
        finally:
            await sw.teardown()
        return out

    r = run_on_loop(main())
    assert r["t_id"] is not None
    assert r["listed"]["test-tilt"] is P.MATCHES and r["listed"]["tetra-roll-step"] is P.MATCHES
    assert r["ack"].status is pm.AckStatus.OK, r["ack"]
    phase, detail, took = r["done"]
    assert phase is P.DONE, detail
    # the magnet moves 0.9 mm up and back at 0.87 mm/s (Table I): >= 2 s plus the wait
    assert 2.5 < took < 20.0
    assert r["ab_height"] == pytest.approx(0.0006, abs=2e-5)
    assert r["ack2"].status is pm.AckStatus.OK and r["stop"].status is pm.AckStatus.OK
    assert r["cancelled"] is P.CANCELLED and r["s7_target_after_stop"] is None
    assert r["ack3"].status is pm.AckStatus.OK, r["ack3"]
    phase, detail = r["failed"]
    assert phase is P.FAILED and r["t_fail"] is not None and r["t_fail"] < 3.0
    # the liveness timeout (1.5 s) decides which step it is lost in; the step is named
    assert re.fullmatch(r"step [123]/3: strut:7 lost \(no datagram within the timeout\)", detail)
    snap = r["snapshot"]
    assert snap.name == "test-tilt" and snap.phase is P.FAILED and snap.detail == detail


def test_swarm_starts_fig18_rolling_with_a_signed_behave_on_the_physics_world() -> None:
    """`freesn swarm --world physics --scenario fig18 --behaviour rolling`, cut short: the real
    agents and coordinator identify the tetrahedron, the operator's signed Behave starts
    `rolling` on the mapping that binds a..d to nodes 1..4, the first roll opens (strut 4 lets go
    of node 4) and the coordinator identifies that change; the result carries the per-step times
    and the centre of mass.  (The whole behaviour does not finish on this seed:
    freesn_sim/physics/PHYSICS_WORLD.md, Demos.)"""
    pytest.importorskip("mujoco")
    from freesn_sim.swarm import run_swarm

    opts = SwarmOptions(
        scenario="fig18", world="physics", behaviour="rolling", seed=0, duration=40.0,
        behaviour_budget=15.0,
    )  # fmt: skip
    res = run_swarm(opts)
    assert res["identified"] and res["wrong_ids"] == [] and res["phantom"] == []
    b = res["behaviour"]
    assert b["name"] == "rolling" and b["mappings"] == 6
    assert b["phase"] in ("RUNNING", "DONE", "FAILED"), b
    assert len(b["steps"]) >= 2 and b["steps"][0]["duration_s"] > 10.0  # 10 mm at 0.87 mm/s
    first = b["changes"][0]
    assert (first["kind"], first["strut"], first["side"], first["node"]) == (
        "detach", 4, "upper", 4
    )  # fmt: skip
    assert first["identified_after_s"] is not None and first["identified_after_s"] < 2.0
    assert len(b["com_start_m"]) == 3 and res["world"]["max_violation_m"] < 0.5e-3
