"""sd_notify against real AF_UNIX datagram sockets (path and abstract namespace)."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

from freesn_agent.sdnotify import Notifier


def _listen(addr: str | bytes) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(addr)
    s.settimeout(2.0)
    return s


def test_path_socket(tmp_path: Path) -> None:
    path = str(tmp_path / "notify")
    srv = _listen(path)
    n = Notifier(address=path, watchdog_usec=3_000_000)
    assert n.watchdog_interval == 1.5
    assert n.ready("bound 127.0.0.1:7000")
    assert srv.recv(4096) == b"READY=1\nSTATUS=bound 127.0.0.1:7000"
    assert n.watchdog()
    assert srv.recv(4096) == b"WATCHDOG=1"
    assert n.stopping()
    assert srv.recv(4096) == b"STOPPING=1"
    assert n.sent == 3 and n.errors == 0
    n.close()
    srv.close()


def test_abstract_socket() -> None:
    name = f"freesn-test-{os.getpid()}"
    srv = _listen(b"\0" + name.encode())
    n = Notifier(address="@" + name)
    assert n.ready()
    assert srv.recv(4096) == b"READY=1"
    n.close()
    srv.close()


def test_env_and_missing_socket(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    n = Notifier()
    assert not n.enabled and not n.ready() and n.watchdog_interval is None
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "absent"))
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    n = Notifier()
    assert n.watchdog_interval == 1.0
    assert not n.ready()  # nobody listening: counted, not raised
    assert n.errors == 1
    monkeypatch.setenv("WATCHDOG_PID", "1")  # watchdog meant for another process
    assert Notifier().watchdog_interval is None


def test_full_queue_never_blocks(tmp_path: Path) -> None:
    path = str(tmp_path / "notify")
    srv = _listen(path)
    n = Notifier(address=path)
    for _ in range(200):  # nobody reads: the datagram queue fills up
        n.watchdog()
    assert n.errors > 0 and n.sent + n.errors == 200
    n.close()
    srv.close()
