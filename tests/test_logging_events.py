"""Operator log lines of the services (issue 15 item 1): one line per event, never per cycle.

A node agent on a machine without I2C says so once per device, with the path and the fix, and
says when the device answers again; a missing hardware extra names the extra; the ``sim``
backend outside ``freesn swarm`` is one line and exit 2; the coordinator daemon forwards its
core's events (identification results, peers up/down) and fusion failures; a loop that dies and
a stalled watchdog are logged when they happen.
"""

from __future__ import annotations

import asyncio
import json
import logging
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from freesn_agent.config import load_agent_config
from freesn_agent.device_log import DeviceWatch, RateLimited
from freesn_agent.hal import HalError
from freesn_agent.runtime import AgentRuntime
from freesn_coordinator.daemon import CoordinatorService
from protocol.examples import TEST_KEY

EXAMPLES = Path(__file__).resolve().parents[1] / "deploy" / "examples"


class _Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)

    def lines(self, level: int = logging.DEBUG) -> list[str]:
        return [r.getMessage() for r in self.records if r.levelno >= level]


@pytest.fixture
def logged() -> Iterator[_Lines]:
    h = _Lines()
    root = logging.getLogger("freesn")
    old = root.level
    root.addHandler(h)
    root.setLevel(logging.DEBUG)
    try:
        yield h
    finally:
        root.removeHandler(h)
        root.setLevel(old)


def test_device_watch_logs_once_then_recovery(logged: _Lines) -> None:
    log = logging.getLogger("freesn.agent")
    w = DeviceWatch("imu", {"backend": "smbus2", "bus": 7}, log, "node:3")
    for k in range(50):
        w.failed(0.01 * k, HalError("cannot open /dev/i2c-7: No such file or directory"))
    w.ok(1.0)
    w.ok(1.01)
    w.failed(2.0, HalError("NACK"))
    lines = logged.lines()
    assert len(lines) == 3
    assert lines[0].startswith("node:3: imu (smbus2 on /dev/i2c-7) failing: cannot open")
    assert "group i2c" in lines[0] and "retrying" in lines[0]
    assert lines[1] == "node:3: imu (smbus2 on /dev/i2c-7) recovered after 50 errors in 1.0 s"
    assert "failing: NACK" in lines[2]


def test_rate_limited_counts_between_lines(logged: _Lines) -> None:
    r = RateLimited(logging.getLogger("freesn.agent"), every_s=10.0)
    logged_at = [t for t in np.arange(0.0, 25.0, 0.5) if r.hit(float(t), "overrun %s", "imu")]
    assert logged_at == [0.0, 10.0, 20.0]
    lines = logged.lines()
    assert lines[0] == "overrun imu (1 times since the last report, 1 in all)"
    assert lines[1] == "overrun imu (20 times since the last report, 21 in all)"


def _node_config(tmp_path: Path) -> Any:
    text = (EXAMPLES / "node-1.toml").read_text()
    text = text.replace("/var/lib/freesn/node-1.epoch", str(tmp_path / "node-1.epoch"))
    p = tmp_path / "node-1.toml"
    p.write_text(text)
    return load_agent_config(p)


def test_node_without_i2c_says_so_once_per_device(tmp_path: Path, logged: _Lines) -> None:
    if any(Path("/dev").glob("i2c-*")):
        pytest.skip("this machine has I2C buses")
    cfg = _node_config(tmp_path)
    rt = AgentRuntime(cfg, TEST_KEY, 1)
    for k in range(20):  # 20 cycles of each loop: every read fails
        rt._node_mag_loop(0.05 * k)
        rt._node_imu_loop(0.05 * k)
    warn = logged.lines(logging.WARNING)
    assert len(warn) == 2, warn
    mag = next(w for w in warn if "magnetometer" in w)
    imu = next(w for w in warn if " imu " in w)
    assert "node:1: magnetometer (smbus2 on /dev/i2c-1, /dev/i2c-2, /dev/i2c-3) failing" in mag
    assert "/dev/i2c-1" in mag and "enable the I2C bus" in mag
    assert "node:1: imu (smbus2 on /dev/i2c-1) failing" in imu
    assert rt.core.health.errors == 40  # every failure still counted in the health
    assert rt.watch["magnetometer"].errors == 20


def test_missing_hw_extra_names_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import importlib.util

    from freesn_agent.errors import ConfigError

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda n, *a: None if n == "smbus2" else real(n, *a)
    )
    cfg = _node_config(tmp_path)
    with pytest.raises(ConfigError) as ei:
        AgentRuntime(cfg, TEST_KEY, 1)
    msg = str(ei.value)
    assert "'smbus2' needs the package 'smbus2'" in msg and "pip install 'freesn[hw]'" in msg
    assert "\n" not in msg


def test_sim_backend_outside_swarm_is_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from freesn_agent.cli import main
    from protocol.signing import generate_key_file

    generate_key_file(tmp_path / "k.key")
    text = (EXAMPLES / "node-1.toml").read_text()
    text = text.replace('"credential:swarm.key"', json.dumps(str(tmp_path / "k.key")))
    text = text.replace("/var/lib/freesn/node-1.epoch", str(tmp_path / "n.epoch"))
    text = text.replace('backend = "smbus2"', 'backend = "sim"')
    (tmp_path / "n.toml").write_text(text)
    assert main(["agent", "--config", str(tmp_path / "n.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert 'magnetometer.backend: "sim" runs only inside `freesn swarm`' in err[0]
    assert not (tmp_path / "n.epoch").exists()  # refused before anything was allocated


def test_coordinator_forwards_core_events_and_fusion_failures(logged: _Lines) -> None:
    svc = CoordinatorService(TEST_KEY, 1, ("127.0.0.1", 0), peer_table=False)
    core = svc.core
    core._log(1.0, "node:1 up")
    core._log(2.5, "strut 5 LOWER -> node 1 track 0 (MAGNETIC)")
    assert svc.forward_events() == 2
    assert svc.forward_events() == 0  # nothing new: nothing logged twice
    for k in range(250):  # more than the core keeps (200): only the kept ones can be logged
        core._log(3.0 + k, f"event {k}")
    assert svc.forward_events() == 200
    core.fusion_errors, core.last_fusion_error = 1, "strut 5: no report"
    svc._log_fusion()
    core.fusion_errors = 5  # the same failure again: no new line
    svc._log_fusion()
    core.fusion_runs = 1
    svc._log_fusion()
    lines = logged.lines()
    assert lines[:2] == [
        "node:1 up (t=1.00 s)",
        "strut 5 LOWER -> node 1 track 0 (MAGNETIC) (t=2.50 s)",
    ]
    assert lines[2] == "event 50 (t=53.00 s)" and lines[201] == "event 249 (t=252.00 s)"
    assert lines[202:] == [
        "fusion failed (1 failures in all): strut 5: no report",
        "fusion recovered (1 runs, 5 failures in all)",
    ]


def test_dead_loop_and_start_are_logged(logged: _Lines) -> None:
    from freesn_agent.service import ServiceShell
    from protocol import messages as pm

    def boom(now: float) -> None:
        raise RuntimeError("device thread gone")

    async def main() -> None:
        svc = ServiceShell("svc", pm.ModuleId.node(1), TEST_KEY, 1, ("127.0.0.1", 0))
        svc.every("mag", 50.0, boom)
        await svc.start()
        await asyncio.sleep(0.05)
        with pytest.raises(RuntimeError, match="device thread gone"):
            await svc.close()

    asyncio.run(main())
    lines = logged.lines()
    assert lines[0].startswith("svc listening on 127.0.0.1:") and "mag 50 Hz" in lines[0]
    assert lines[1].startswith("svc: loop mag ended: RuntimeError: device thread gone")
    assert "systemd restarts" in lines[1]


def test_dataset_reports_progress_of_tables_and_frames(
    logged: _Lines, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``freesn sim dataset``'s job reports its response tables and frames (a line each step
    here: ``every_s`` 0, as a long job gets one every 10 s)."""
    from freesn_lab.localizer import dataset as ds
    from freesn_sim.progress import Progress
    from freesn_sim.response import TableGrid

    class Every(Progress):
        def __init__(self, total: int | None, desc: str, **kw: Any) -> None:
            super().__init__(total, desc, every_s=0.0, tty=False, **kw)

    monkeypatch.setenv("FREESN_PROGRESS", "1")
    monkeypatch.setattr(ds, "Progress", Every)
    grid = TableGrid(
        dtheta_fine=1.0, dtheta_coarse=4.0, dphi=3.0, gap_segments=((0.004, 0.001), (0.011, 0.0035))
    )
    ds.generate(20, strut_ids=[0, 1], seed=3, shell=False, tgrid=grid, chunk=8)
    lines = [r.getMessage() for r in logged.records if r.name == "freesn.progress"]
    tables = [ln for ln in lines if ln.startswith("dataset: response tables:")]
    frames = [ln for ln in lines if ln.startswith("dataset: frames:")]
    # two struts, both sides each: four tables, a line per table and one at the end
    assert [ln.split(": ")[2].split()[0] for ln in tables] == ["1/4", "2/4", "3/4", "4/4", "4/4"]
    assert [ln.split(": ")[2].split()[0] for ln in frames] == ["8/20", "16/20", "20/20", "20/20"]


def test_train_without_torch_names_the_extra(tmp_path: Path) -> None:
    import os
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['torch'] = None\n"
        "from freesn_agent.cli import main\n"
        "sys.exit(main(['train', 'localizer', '--samples', '10']))\n"
    )
    env = {**os.environ, "FREESN_PROGRESS": "0"}
    p = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60
    )
    assert p.returncode == 2
    assert p.stderr.strip() == "freesn: error: train: it needs 'torch': pip install 'freesn[train]'"


def test_agent_says_once_that_no_coordinator_answers(tmp_path: Path, logged: _Lines) -> None:
    """A strut agent whose coordinator is silent logs it once (not every tick), with the
    address; its UART is absent here, which is one warning per device direction."""
    text = (EXAMPLES / "strut-5.toml").read_text()
    text = text.replace("/var/lib/freesn/strut-5.epoch", str(tmp_path / "s.epoch"))
    text = text.replace('"0.0.0.0:7705"', '"127.0.0.1:0"')
    text = text.replace('"192.168.4.1:7600"', '"127.0.0.1:9"')  # nothing listens there
    text = text.replace('"/dev/ttyS1"', json.dumps(str(tmp_path / "no-tty")))
    (tmp_path / "s.toml").write_text(text)
    cfg = load_agent_config(tmp_path / "s.toml")

    async def main() -> None:
        rt = AgentRuntime(cfg, TEST_KEY, 1)
        await rt.start()
        await asyncio.sleep(2.2)  # > the 1.5 s peer timeout, ~40 ticks
        await rt.close()

    asyncio.run(main())
    silent = [
        ln for ln in logged.lines(logging.WARNING) if "no datagram from the coordinator" in ln
    ]
    assert len(silent) == 1, silent  # once, not at every tick after the timeout
    assert re.fullmatch(
        r"strut:5: no datagram from the coordinator at 127\.0\.0\.1:9 for 1\.[5-9] s: is it "
        r"running, at this address, with the same swarm key\?",
        silent[0],
    ), silent[0]
    failing = [ln for ln in logged.lines(logging.WARNING) if " failing: " in ln]
    assert sorted(ln.split(" (")[0] for ln in failing) == [
        "strut:5: imu",
        "strut:5: lifter",
        "strut:5: wheels.encoders",
        "strut:5: wheels.motors",
    ]
