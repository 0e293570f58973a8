"""The fake swarm over the Eclipse Zenoh transport (SPEC.md section 1.1), in real time on
loopback: the coordinator on one Zenoh peer, every agent on another (TCP between them), the
signed datagrams as Zenoh payloads.  The configuration is identified exactly as over UDP, and
``freesn status`` reaches the coordinator through its Zenoh peer in client mode
(``--router``), the set-up of a coordinator elsewhere.  Skipped without ``eclipse-zenoh``.

The nodes use the test stand-in localizer (``TruthLocalizer``): this is about the carrier, and
in real time the shipped network's CPU on a loaded machine would only add lateness."""

from __future__ import annotations

import argparse
from typing import Any

import pytest

from freesn_agent.errors import ConfigError
from freesn_coordinator.status_cli import client_transport, query
from freesn_sim.swarm import Swarm, SwarmOptions, run_on_loop
from protocol.transport_zenoh import available as zenoh_available
from tests.helpers import TruthLocalizer

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not zenoh_available(), reason="eclipse-zenoh is not installed"),
]


def test_fig9_identified_over_zenoh_and_status_through_its_peer() -> None:
    async def main() -> dict[str, Any]:
        opts = SwarmOptions(scenario="fig9", realtime=True, transport="zenoh", seed=0)
        sw = Swarm(opts, localizer_factory=TruthLocalizer)
        await sw.setup()
        out: dict[str, Any] = {}
        try:
            out["t_id"] = await sw.wait_for(sw.done, 45.0)
            out["local"] = sw.coordinator.endpoint.local_addr
            out["agent_local"] = next(iter(sw.agents.values())).endpoint.local_addr
            router = sw.zenoh[0].listen[0] if sw.zenoh else ""
            tr = client_transport(argparse.Namespace(transport=None, router=router))
            out["status"] = await query(("127.0.0.1", 7600), sw.key, 5.0, transport=tr)
            out["received"] = sw.coordinator.endpoint.link.stats.received
            out["free"] = sum(v is None for v in sw.truth().values())
        finally:
            await sw.teardown()
        return out

    r = run_on_loop(main(), realtime=True)
    assert r["t_id"] is not None and r["t_id"] < 40.0
    assert r["local"][0] == "zenoh" and r["agent_local"][0] == "zenoh"  # no UDP socket
    st = r["status"]
    assert len(st["modules"]) == 11 and all(m["alive"] for m in st["modules"])
    assert len(st["edges"]) == 7
    free = sum((e["lower"] is None) + (e["upper"] is None) for e in st["edges"])
    assert free == r["free"] == 1  # fig9's arm strut has one free end
    assert r["received"] > 500


def test_zenoh_needs_realtime_and_a_router_for_clients() -> None:
    with pytest.raises(ValueError, match="needs --realtime"):
        Swarm(SwarmOptions(scenario="fig9", transport="zenoh"), localizer_factory=TruthLocalizer)
    with pytest.raises(ConfigError, match="--router"):
        client_transport(argparse.Namespace(transport="zenoh", router=None))
    assert client_transport(argparse.Namespace(transport=None, router=None)) is None
