"""The coordinator degrades instead of cascading (issue 16): its event loop is held for 2.5 s
(a process starved of CPU) while ~100 signed synthetic modules in another process keep sending
over real UDP on 127.0.0.1.  Liveness is judged on the arrivals read, so no module is timed
out, no connector is detached, and the topology stays the truth; the superseded reports that
piled up are shed."""

from __future__ import annotations

import asyncio
import json
import sys
import time
from typing import Any

import pytest

from freesn_agent.ids import Side
from freesn_coordinator.core import CoordinatorCore
from freesn_coordinator.daemon import CoordinatorService
from freesn_lab.loadgen import LoadConfig, LoadTruth
from protocol.examples import TEST_KEY
from protocol.transport import UdpTransport

MODULES = 100
STALL_S = 2.5


async def _stalled_run(batch: int = 16) -> dict[str, Any]:
    """``batch``: datagrams handed on per turn of the loop (small: ticks come between many
    batches while the backlog is read, as at 1,000 modules with the default 128)."""
    core = CoordinatorCore()
    svc = CoordinatorService(
        TEST_KEY,
        7,
        ("127.0.0.1", 0),
        core=core,
        peer_table=False,
        transport=UdpTransport(shed=True, batch=batch),
    )
    await svc.start()
    assert svc.endpoint is not None and isinstance(svc.transport, UdpTransport)
    host, port = svc.endpoint.local_addr[:2]
    gen = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "freesn_lab.loadgen",
        "--modules",
        str(MODULES),
        "--coordinator",
        f"{host}:{port}",
        "--duration",
        "16",
        "--unidentified",
        "0",
        stdout=asyncio.subprocess.PIPE,
    )
    truth = LoadTruth(LoadConfig(modules=MODULES, unidentified=0.0))
    n = len(truth.modules())
    for _ in range(200):  # bounded: every module heard and every connector known, <= 10 s
        if len(core.registry.alive()) == n and len(core.edges) == 2 * len(truth.topology.struts()):
            break
        await asyncio.sleep(0.05)
    before = (len(core.registry.alive()), len(core.edges), core.fusion_runs)
    time.sleep(STALL_S)  # noqa: ASYNC251 - the loop held on purpose: a starved process
    # the backlog read, ticks between its batches; a socket that overflowed during the stall
    # keeps the stall in the lag for 3 s more (UdpTransport.loss_hold_s), then it is caught up
    await asyncio.sleep(4.0)
    udp = svc.transport.opened
    assert udp is not None
    topo = truth.topology
    out = {
        "n": n,
        "before": before,
        "alive": len(core.registry.alive()),
        "deaths": sum(e.deaths for e in core.registry.modules.values()),
        "down_events": [t for _, t in core.events if " down " in t or " left " in t],
        "correct": sum(
            core.topology.has_strut(s)
            and core.topology.attachment(s, side) == topo.attachment(s, side)
            for s in topo.struts()
            for side in Side
        ),
        "connectors": 2 * len(topo.struts()),
        "max_lag": svc.max_receive_lag,
        "lag_now": svc.receive_lag,
        "shed": udp.shed_dropped,
        "fusion_runs": core.fusion_runs - before[2],
        "peers_down": svc.endpoint.link.stats.peers_down,
    }
    gen.kill()
    await gen.wait()
    await svc.close()
    return out


@pytest.mark.slow
def test_a_stalled_coordinator_times_nobody_out() -> None:
    r = asyncio.run(_stalled_run())
    assert r["before"][0] == r["n"], json.dumps(r)  # the warm-up completed
    assert r["max_lag"] >= 0.8 * STALL_S  # the stall was seen at the socket
    assert r["deaths"] == 0 and r["peers_down"] == 0 and r["down_events"] == []
    assert r["alive"] == r["n"] and r["correct"] == r["connectors"]
    assert r["shed"] > 0  # the piled-up reports were not all handled
    assert r["lag_now"] < 1.0  # caught up again within the 4 s after the stall
    assert r["fusion_runs"] >= 2
