"""The real ``freesn coordinator`` process under a stand-in service manager: READY=1 once bound,
WATCHDOG=1 while running, ``freesn status`` over the signed protocol, STOPPING=1 and exit 0 on
SIGTERM.  Also the agent's config errors name the field."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from freesn_agent.config import parse_agent_config
from freesn_agent.errors import ConfigError
from protocol.signing import generate_key_file

FREESN = [sys.executable, "-m", "freesn_agent.cli"]


def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return int(port)


@pytest.mark.slow
def test_coordinator_process_notify_status_sigterm(tmp_path: Path) -> None:
    key = tmp_path / "swarm.key"
    generate_key_file(key)
    port = _free_port()
    cfg = tmp_path / "coordinator.toml"
    cfg.write_text(
        f'[coordinator]\nlisten = "127.0.0.1:{port}"\nkey_file = "{key}"\n'
        f'epoch_file = "{tmp_path / "coord.epoch"}"\n'
    )
    sock_path = str(tmp_path / "notify")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(sock_path)
    srv.settimeout(0.2)
    got: list[bytes] = []
    done = threading.Event()

    def reader() -> None:  # a service manager reads its notify socket all the time
        while not done.is_set():
            with contextlib.suppress(TimeoutError):
                got.append(srv.recv(4096))

    th = threading.Thread(target=reader, daemon=True)
    th.start()

    def wait_msg(pred: Any, within: float = 10.0) -> bytes:
        t_end = time.monotonic() + within
        while time.monotonic() < t_end:
            for m in list(got):
                if pred(m):
                    return m
            time.sleep(0.02)
        raise AssertionError(f"no matching notification in {got[-5:]}")

    env = dict(os.environ, NOTIFY_SOCKET=sock_path, WATCHDOG_USEC="400000")
    p = subprocess.Popen(
        [*FREESN, "coordinator", "--config", str(cfg)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        ready = wait_msg(lambda m: m.startswith(b"READY=1"))
        assert f"127.0.0.1', {port}".encode() in ready
        assert got[0] == ready  # nothing before READY
        wait_msg(lambda m: m == b"WATCHDOG=1")
        st = subprocess.run(
            [*FREESN, "status", "--coordinator", f"127.0.0.1:{port}", "--key", str(key), "--json"],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert st.returncode == 0, st.stderr
        assert '"modules": []' in st.stdout and '"edges": []' in st.stdout
        # a wrong key: the coordinator drops the query, status reports no answer (exit 2)
        bad = tmp_path / "other.key"
        generate_key_file(bad)
        st2 = subprocess.run(
            [
                *FREESN,
                "status",
                "--coordinator",
                f"127.0.0.1:{port}",
                "--key",
                str(bad),
                "--timeout",
                "1",
            ],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert st2.returncode == 2 and "wrong key?" in st2.stderr  # not "no answer"
        p.send_signal(signal.SIGTERM)
        rc = p.wait(timeout=10)
        assert rc == 0, p.stderr.read() if p.stderr else ""
        wait_msg(lambda m: m == b"STOPPING=1", 2.0)
    finally:
        done.set()
        th.join()
        if p.poll() is None:
            p.kill()
            p.wait()
        srv.close()


def test_agent_config_errors_name_the_field() -> None:
    base = {
        "agent": {"kind": "node", "id": 1, "coordinator": "127.0.0.1:7600"},
        "magnetometer": {"backend": "sim"},
        "imu": {"backend": "sim"},
    }
    assert parse_agent_config(base).me.num == 1
    cases = [
        ({"agent": {**base["agent"], "kind": "robot"}}, "agent.kind"),
        ({"agent": {**base["agent"], "id": -1}}, "agent.id"),
        ({"agent": {**base["agent"], "coordinator": "nowhere"}}, "agent.coordinator"),
        ({"rates": {"localizer_hz": 0}}, "rates.localizer_hz"),
        ({"identify": {"bit_rate": 50.0}}, "identify"),
        ({"imu": {}}, "imu.backend"),
    ]
    for patch, field in cases:
        with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
            parse_agent_config({**base, **patch})
    strut = {
        "agent": {"kind": "strut", "id": 300, "coordinator": "127.0.0.1:7600"},
        "imu": {"backend": "sim"},
        "wheels": {"backend": "sim"},
        "lifter": {"backend": "sim"},
    }
    with pytest.raises(ConfigError, match=r"identify\.id_bits"):
        parse_agent_config(strut)


def test_cli_agent_check_and_missing_file(tmp_path: Path) -> None:
    root = Path(__file__).resolve().parents[1]
    # the shipped example reads its key from systemd's credentials and keeps its epoch in
    # /var/lib/freesn: point both at this test's directory
    key = tmp_path / "swarm.key"
    generate_key_file(key)
    text = (root / "deploy/examples/node-1.toml").read_text()
    text = re.sub(r"(?m)^key_file = .*$", f'key_file = "{key}"', text)
    text = re.sub(r"(?m)^epoch_file = .*$", f'epoch_file = "{tmp_path / "n.epoch"}"', text)
    (tmp_path / "node-1.toml").write_text(text)
    ok = subprocess.run(
        [*FREESN, "agent", "--config", str(tmp_path / "node-1.toml"), "--check"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert ok.returncode == 0 and "node 1" in ok.stdout
    bad = subprocess.run(
        [*FREESN, "agent", "--config", str(tmp_path / "nope.toml")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "cannot read" in bad.stderr


@pytest.mark.slow
def test_agent_process_survives_missing_hardware(tmp_path: Path) -> None:
    """A strut agent whose ESP32 port does not exist keeps running: READY, heartbeats with the
    bus errors in its health (seen by the coordinator via ``freesn status``), clean SIGTERM."""
    key = tmp_path / "swarm.key"
    generate_key_file(key)
    cport, aport = _free_port(), _free_port()
    (tmp_path / "c.toml").write_text(
        f'[coordinator]\nlisten = "127.0.0.1:{cport}"\nkey_file = "{key}"\n'
    )
    (tmp_path / "s.toml").write_text(
        f'[agent]\nkind = "strut"\nid = 5\nlisten = "127.0.0.1:{aport}"\n'
        f'coordinator = "127.0.0.1:{cport}"\nkey_file = "{key}"\n'
        f'epoch_file = "{tmp_path / "s.epoch"}"\n'
        '[imu]\nbackend = "serial"\nport = "/dev/freesn-no-such-tty"\n'
        '[wheels]\nbackend = "serial"\nport = "/dev/freesn-no-such-tty"\n'
        '[lifter]\nbackend = "serial"\nport = "/dev/freesn-no-such-tty"\n'
    )
    sock_path = str(tmp_path / "notify")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(sock_path)
    srv.settimeout(15.0)
    coord = subprocess.Popen(
        [*FREESN, "coordinator", "--config", str(tmp_path / "c.toml")],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    agent = subprocess.Popen(
        [*FREESN, "agent", "--config", str(tmp_path / "s.toml")],
        env=dict(os.environ, NOTIFY_SOCKET=sock_path),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        assert srv.recv(4096).startswith(b"READY=1")
        st: dict[str, Any] = {}
        t_end = time.monotonic() + 20
        while time.monotonic() < t_end:
            r = subprocess.run(
                [
                    *FREESN,
                    "status",
                    "--coordinator",
                    f"127.0.0.1:{cport}",
                    "--key",
                    str(key),
                    "--json",
                ],
                capture_output=True,
                text=True,
                timeout=30,
            )
            if r.returncode == 0:
                import json

                st = json.loads(r.stdout)
                mods = {m["module"]: m for m in st["modules"]}
                if "strut:5" in mods and mods["strut:5"]["faults"]:
                    break
            time.sleep(0.5)
        mods = {m["module"]: m for m in st["modules"]}
        assert mods["strut:5"]["alive"] and mods["strut:5"]["status"] == "DEGRADED"
        assert agent.poll() is None  # still running
        agent.send_signal(signal.SIGTERM)
        assert agent.wait(timeout=10) == 0
        assert srv.recv(4096) == b"STOPPING=1"
    finally:
        for p in (agent, coord):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        srv.close()
