"""``freesn status`` (issue 15 item 2): names instead of hex, per-module rates, errors and drops
by reason, tables; three distinct failures (no answer / not authentic / partial); ``--watch``
bounded by ``--count``; ``--json``; and ``freesn swarm --realtime`` printing a command that works.

Real coordinators on 127.0.0.1 (the protocol's own endpoint), real UDP, bounded waits.
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from freesn_agent.ids import Side
from freesn_coordinator.core import CoordinatorCore, EdgeInfo, StrutView
from freesn_coordinator.daemon import CoordinatorService
from freesn_coordinator.registry import ModuleEntry
from freesn_coordinator.status_cli import StatusError, fault_names, query, render
from protocol import messages as pm
from protocol.examples import TEST_KEY
from protocol.signing import SwarmKey, load_key
from protocol.status import SnapshotLimits, SnapshotServer

pytestmark = pytest.mark.timeout(60)


def test_fault_names() -> None:
    assert fault_names(0) == []
    assert fault_names(0x80) == ["LOOP_OVERRUN"]
    assert fault_names(0x203) == ["SENSOR", "BUS", "NO_COORDINATOR"]
    assert fault_names(1 << 20) == ["bit20"]


def _populate(core: CoordinatorCore, n_extra: int = 0) -> None:
    r = core.registry
    r.modules[pm.ModuleId.node(1)] = ModuleEntry(
        pm.ModuleId.node(1),
        0.0,
        1e9,
        status=pm.HealthStatus.DEGRADED,
        faults=int(pm.Fault.LOOP_OVERRUN | pm.Fault.BUS),
        errors=12,
        detail="magnetometer: cannot open /dev/i2c-1",
        drops=(0, 0, 0, 0, 0, 0, 3, 0, 2),
        loop_hz=19.5,
        epoch=7,
    )
    r.modules[pm.ModuleId.strut(5)] = ModuleEntry(pm.ModuleId.strut(5), 0.0, 1e9, epoch=9)
    for k in range(n_extra):  # enough modules for several snapshot chunks
        m = pm.ModuleId.node(100 + k)
        r.modules[m] = ModuleEntry(m, 0.0, 1e9, epoch=k, detail="x" * 90)
    core.topology.connect(5, Side.LOWER, 1)
    core.struts[5] = StrutView()
    core.edges[(5, Side.LOWER)] = EdgeInfo(1, 0, pm.EdgeSource.DECODED, 0.0)


async def _serve_and_query(
    key: Any, core: CoordinatorCore | None = None, wait_s: float = 2.0, port: int | None = None
) -> dict[str, Any]:
    svc = CoordinatorService(TEST_KEY, 11, ("127.0.0.1", 0), core=core, peer_table=False)
    await svc.start()
    try:
        assert svc.endpoint is not None
        addr = svc.endpoint.local_addr[:2]
        return await query((addr[0], port or addr[1]), key, wait_s, client=3)
    finally:
        await svc.close()


def test_status_answer_has_names_rates_errors_and_drops_by_reason() -> None:
    core = CoordinatorCore()
    _populate(core)
    st = asyncio.run(_serve_and_query(TEST_KEY, core))
    n1 = next(m for m in st["modules"] if m["module"] == "node:1")
    assert n1["status"] == "DEGRADED" and n1["faults"] == ["BUS", "LOOP_OVERRUN"]
    assert n1["loop_hz"] == pytest.approx(19.5, abs=0.05)
    assert n1["errors"] == 12 and n1["last_error"] == "magnetometer: cannot open /dev/i2c-1"
    assert n1["link_drops"] == 5 and n1["link_drops_by_reason"] == {"bad_tag": 3, "replay": 2}
    assert st["edges"] == [{"strut": 5, "lower": "node:1", "upper": None, "source": "DECODED"}]
    text = render(st, "127.0.0.1:1")
    lines = text.splitlines()
    assert lines[0] == "coordinator 127.0.0.1:1: 2/2 modules alive"
    row = next(ln for ln in lines if ln.strip().startswith("node:1"))
    for cell in ("DEGRADED", "19.5", "12", "BUS,LOOP_OVERRUN", "bad_tag=3,replay=2", "/dev/i2c-1"):
        assert cell in row
    assert "0x" not in text  # no hex anywhere
    assert any(ln.split() == ["5", "node:1", "free", "DECODED"] for ln in lines)


def test_three_distinct_failures() -> None:
    wrong = SwarmKey(bytes([0xA5] * 32), 1)
    with pytest.raises(StatusError) as e1:
        asyncio.run(_serve_and_query(wrong, wait_s=1.0))
    assert e1.value.kind == "not_authentic" and "wrong key?" in str(e1.value)
    assert f"fingerprint {wrong.fingerprint()}" in str(e1.value)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]

    async def nobody() -> dict[str, Any]:
        return await query(("127.0.0.1", port), TEST_KEY, 0.8, client=4)

    with pytest.raises(StatusError) as e2:
        asyncio.run(nobody())
    assert e2.value.kind == "no_answer" and "nothing listens there" in str(e2.value)
    # the coordinator answers the first chunk, then its rate limit stops it: partial
    limits = SnapshotLimits(client_burst=1, client_rate=1e-6)
    core = CoordinatorCore(status=SnapshotServer(limits))
    _populate(core, n_extra=120)
    with pytest.raises(StatusError) as e3:
        asyncio.run(_serve_and_query(TEST_KEY, core, wait_s=1.0))
    assert e3.value.kind == "partial" and "partial answer: 1 of " in str(e3.value)
    assert len({str(e1.value), str(e2.value), str(e3.value)}) == 3


def test_watch_count_and_json_through_the_cli(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from freesn_agent.cli import main

    keyf = tmp_path / "k.key"
    keyf.write_text(f"{TEST_KEY.secret.hex()} {TEST_KEY.key_id}\n")
    keyf.chmod(0o600)

    async def serve(argv: list[str]) -> int:
        core = CoordinatorCore()
        _populate(core)
        svc = CoordinatorService(TEST_KEY, 11, ("127.0.0.1", 0), core=core, peer_table=False)
        await svc.start()
        assert svc.endpoint is not None
        port = svc.endpoint.local_addr[1]
        try:  # the CLI runs its own event loop: in a thread, while this loop serves
            return await asyncio.to_thread(
                main, ["status", "--coordinator", f"127.0.0.1:{port}", "--key", str(keyf), *argv]
            )
        finally:
            await svc.close()

    t0 = time.monotonic()
    assert asyncio.run(serve(["--watch", "--count", "3", "--interval", "0.2", "--json"])) == 0
    views = [json.loads(ln) for ln in capsys.readouterr().out.splitlines()]
    assert len(views) == 3 and time.monotonic() - t0 >= 0.4
    assert all(v["modules"][0]["faults"] == ["BUS", "LOOP_OVERRUN"] for v in views)
    assert asyncio.run(serve([])) == 0
    out = capsys.readouterr().out
    assert "BUS,LOOP_OVERRUN" in out and "topology (1 struts" in out


@pytest.mark.slow
def test_swarm_realtime_prints_a_status_command_that_works(tmp_path: Path) -> None:
    keyf = tmp_path / "status.key"
    env = {**os.environ, "FREESN_PROGRESS": "0", "OPENBLAS_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "freesn_agent.cli", "swarm", "--realtime", "--duration", "40"]
    proc = subprocess.Popen(
        [*cmd, "--full", "--status-key", str(keyf)],
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
        env=env,
        cwd=Path(__file__).resolve().parents[1],
    )
    try:
        assert proc.stderr is not None
        line = ""
        deadline = time.monotonic() + 45
        while time.monotonic() < deadline:
            line = proc.stderr.readline()
            if "freesn status" in line or not line:
                break
        assert "while it runs: freesn status --coordinator 127.0.0.1:" in line, line
        # keep reading its log: a full pipe would block the swarm
        threading.Thread(target=proc.stderr.read, daemon=True).start()
        assert stat.S_IMODE(keyf.stat().st_mode) == 0o600
        argv = line.split("while it runs: freesn ")[1].split()
        host, port = argv[argv.index("--coordinator") + 1].split(":")
        key = load_key(argv[argv.index("--key") + 1])
        st: dict[str, Any] = {}
        for _ in range(30):  # until every module of fig9 has been heard
            st = asyncio.run(query((host, int(port)), key, 2.0))
            if len(st["modules"]) >= 11 and all(m["alive"] for m in st["modules"]):
                break
            time.sleep(0.5)
        kinds = {m["module"].split(":")[0] for m in st["modules"]}
        assert kinds == {"node", "strut"} and all(m["alive"] for m in st["modules"])
    finally:
        proc.terminate()
        proc.wait(timeout=20)
