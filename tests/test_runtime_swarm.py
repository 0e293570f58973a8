"""Runtime behaviour in the fake swarm (real agents, coordinator, signed UDP on 127.0.0.1, the
simulated world), on the virtual-time loop.

These tests are about the runtime — liveness, restarts, recovery, HAL errors — not about the
magnetic localizer, so the nodes use a stand-in localizer that returns the world's true connector
directions (``TruthLocalizer``, test-only).  The magnetic identification itself (bit frames in the
simulated shell field, decoded from the sensor models) is the product code.  The integration test
with the shipped ONNX localizer is ``tests/test_swarm_fig9.py``.
"""

from __future__ import annotations

from typing import Any

import pytest

from freesn_agent.ids import Side
from freesn_sim.swarm import NodePort, StrutPort, Swarm, SwarmOptions, run_on_loop
from protocol import messages as pm
from tests.helpers import TruthLocalizer

pytestmark = pytest.mark.slow  # fake swarms on loopback: integration runs


def _swarm(**kw: Any) -> Swarm:
    return Swarm(SwarmOptions(scenario="fig9", **kw), localizer_factory=TruthLocalizer)


def _struts_know(sw: Swarm) -> bool:
    """Every edge of the coordinator's 𝔾 is also held by its strut's agent."""
    edges = sw.coordinator.core.edges
    return all(
        sw.agents[pm.ModuleId.strut(sid)].core.sides[side].node == pm.ModuleId.node(e.node)
        for (sid, side), e in edges.items()
    )


def test_kill_restart_agent_and_coordinator_with_hal_errors() -> None:
    async def main() -> dict[str, Any]:
        sw = _swarm(loss=0.1, seed=1, hal_fail_rate=0.02)  # seed 1: field tables shared
        await sw.setup()
        out: dict[str, Any] = {}
        # each agent's devices were handed the hardware of its own module, nothing else
        out["hal"] = [(m, k, d.port) for m, a in sw.agents.items() for k, d in a.devices.items()]
        try:
            out["t_id"] = await sw.wait_for(sw.done, 40.0)
            core = sw.coordinator.core
            out["broadcasts"] = core.identifier.broadcasts
            # every agent counted HAL errors in its health and kept running
            out["hal_errors"] = {str(m): a.core.health.errors for m, a in sw.agents.items()}
            await sw.wait_for(lambda: core.fusion_runs > 2, 5.0)

            # kill node 3: noticed within 3 s, its connectors leave the topology
            n3 = pm.ModuleId.node(3)
            await sw.stop_agent(n3)
            out["t_dead"] = await sw.wait_for(lambda: not core.registry.is_alive(n3), 5.0)
            out["edges_without_3"] = {k: e.node for k, e in core.edges.items()}
            # restart it (new boot epoch, fresh state): re-integrated
            await sw.start_agent("node", 3)
            out["t_back"] = await sw.wait_for(sw.done, 30.0)
            # the struts learn their attachments from AttachSide (acked, retried); a coordinator
            # that dies with one still on its way leaves a claim it cannot verify, which is held
            # and then re-identified (a broadcast): restart it once every strut knows
            out["t_settled"] = await sw.wait_for(lambda: _struts_know(sw), 5.0)

            # restart the coordinator on the same address: recovery from reports, no broadcast
            await sw.stop_coordinator()
            await sw.wait_for(lambda: False, 1.0)
            await sw.start_coordinator()
            core2 = sw.coordinator.core
            out["t_recover"] = await sw.wait_for(sw.done, 10.0)
            out["broadcasts_after_restart"] = core2.identifier.broadcasts
            out["sources"] = {e.source for e in core2.edges.values()}
            out["stats"] = sw.datagram_counts()
        finally:
            await sw.teardown()
        return out

    r = run_on_loop(main())
    assert len(r["hal"]) == 4 * 2 + 7 * 3
    for m, k, hw in r["hal"]:
        assert hw.module_id == m.num, (m, k, hw)
        assert isinstance(hw, NodePort if m.kind is pm.ModuleKind.NODE else StrutPort), (m, k)
    assert r["t_id"] is not None and r["t_id"] < 30.0
    assert r["broadcasts"] > 0
    assert all(v > 0 for v in r["hal_errors"].values()), r["hal_errors"]
    assert r["t_dead"] is not None and r["t_dead"] <= 3.0
    assert all(n != 3 for n in r["edges_without_3"].values())
    assert (2, Side.LOWER) not in r["edges_without_3"]  # strut 2's lower side was on node 3
    assert r["t_back"] is not None and r["t_back"] < 25.0
    assert r["t_settled"] is not None
    assert r["t_recover"] is not None and r["t_recover"] <= 5.0
    assert r["broadcasts_after_restart"] == 0
    assert r["sources"] == {pm.EdgeSource.RECOVERED}
    assert r["stats"]["dropped"].get("injected_loss", 0) > 0
