"""``[transport]`` in agent and coordinator configs and ``--transport`` / ``--router``
(freesn_agent.transport_config): checked by the one schema checker, one ConfigError naming the
file (or the options) and the key; the coordinator and an agent started over Zenoh from their
configs talk to each other on 127.0.0.1 (skipped without eclipse-zenoh)."""

from __future__ import annotations

import argparse
import asyncio
import socket
from pathlib import Path
from typing import Any

import pytest

from freesn_agent.cli import main
from freesn_agent.config import parse_agent_config
from freesn_agent.errors import ConfigError
from freesn_agent.transport_config import (
    TransportConfig,
    add_transport_arguments,
    parse_transport,
    with_arguments,
)
from freesn_coordinator.cli import load as load_coordinator
from protocol.signing import generate_key_file
from protocol.transport import UdpTransport
from protocol.transport_zenoh import available as zenoh_available

needs_zenoh = pytest.mark.skipif(
    not zenoh_available(), reason="eclipse-zenoh is not installed (pip install 'freesn[zenoh]')"
)


def test_default_is_udp() -> None:
    t = parse_transport({}, "a.toml")
    assert t == TransportConfig() and t.kind == "udp" and t.describe() == "udp"
    assert isinstance(t.build(), UdpTransport)


def test_zenoh_router_and_peer_tables() -> None:
    t = parse_transport({"transport": {"kind": "zenoh", "router": "tcp/10.0.0.2:7447"}}, "a")
    assert (t.kind, t.mode, t.router, t.prefix) == (
        "zenoh",
        "client",
        "tcp/10.0.0.2:7447",
        "freesn",
    )
    assert t.describe() == "zenoh (router tcp/10.0.0.2:7447, prefix freesn)"
    p = parse_transport(
        {
            "transport": {
                "kind": "zenoh",
                "mode": "peer",
                "listen": ["tcp/127.0.0.1:7448"],
                "connect": ["tcp/127.0.0.1:7447"],
                "prefix": "swarm-b",
            }
        },
        "a",
    )
    assert p.mode == "peer" and p.listen == ("tcp/127.0.0.1:7448",) and p.prefix == "swarm-b"


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"kind": "carrier-pigeon"}, "a.toml: transport.kind: must be one of 'udp', 'zenoh'"),
        (
            {"kind": "zenoh", "rooter": "tcp/h:1"},
            "transport.rooter: unknown key (did you mean router",
        ),
        (
            {"router": "tcp/h:7447"},
            'transport.router: a Zenoh option: set transport.kind = "zenoh"',
        ),
        (
            {"kind": "zenoh", "router": "h:7447"},
            "transport.router: 'h:7447' is not a Zenoh locator",
        ),
        ({"kind": "zenoh", "connect": "tcp/h:1"}, "transport.connect: must be a list of locators"),
        ({"kind": "zenoh", "connect": ["tcp/h:1", 3]}, "transport.connect[1]: must be a string"),
        ({"kind": "zenoh", "mode": "router"}, "transport.mode: must be 'peer' or 'client'"),
        ({"kind": "zenoh", "mode": "client"}, "transport.router: client mode needs a router"),
        (
            {"kind": "zenoh", "router": "tcp/h:1", "mode": "peer"},
            "transport.mode: a router is reached in client mode",
        ),
        ({"kind": "zenoh", "prefix": "a/**"}, "transport.prefix: 'a/**': a plain key expression"),
        ({"kind": "zenoh", "scouting": "yes"}, "transport.scouting: must be true or false"),
    ],
)
def test_bad_tables_are_one_error_naming_the_key(table: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError) as e:
        parse_transport({"transport": table}, "a.toml")
    assert message in str(e.value) and str(e.value).startswith("a.toml: ")


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_transport_arguments(p)
    return p.parse_args(list(argv))


def test_options_override_the_file() -> None:
    base = parse_transport({}, "c.toml")
    assert with_arguments(base, _args()) is base
    z = with_arguments(base, _args("--router", "tcp/192.168.4.1:7447"))
    assert (z.kind, z.mode, z.router) == ("zenoh", "client", "tcp/192.168.4.1:7447")
    peer = parse_transport({"transport": {"kind": "zenoh", "listen": ["tcp/0.0.0.0:7447"]}}, "c")
    assert with_arguments(peer, _args("--transport", "udp")).kind == "udp"
    assert with_arguments(base, _args("--transport", "zenoh")).mode == "peer"
    with pytest.raises(ConfigError, match="--router: a Zenoh router needs --transport zenoh"):
        with_arguments(base, _args("--transport", "udp", "--router", "tcp/h:1"))
    with pytest.raises(ConfigError, match=r"c\.toml with --transport/--router: transport\.router"):
        with_arguments(base, _args("--router", "h:1"))


def test_agent_and_coordinator_configs_take_the_table(tmp_path: Path) -> None:
    doc = {
        "agent": {"kind": "strut", "id": 5, "coordinator": "127.0.0.1:7600"},
        "imu": {"backend": "serial"},
        "wheels": {"backend": "serial"},
        "lifter": {"backend": "serial"},
        "transport": {"kind": "zenoh", "router": "tcp/127.0.0.1:7447"},
    }
    cfg = parse_agent_config(doc, "strut-5.toml")
    assert cfg.transport.kind == "zenoh" and cfg.transport.router == "tcp/127.0.0.1:7447"
    doc["transport"] = {"kind": "zenoh", "router": 7447}
    with pytest.raises(ConfigError, match=r"strut-5\.toml: transport\.router: must be a string"):
        parse_agent_config(doc, "strut-5.toml")
    f = tmp_path / "coordinator.toml"
    f.write_text(
        '[coordinator]\nkey_file = "k"\n[transport]\nkind = "zenoh"\nlisten = ["tcp/127.0.0.1:1"]\n'
    )
    c = load_coordinator(str(f))
    assert c["transport"].kind == "zenoh" and c["transport"].listen == ("tcp/127.0.0.1:1",)
    f.write_text('[coordinator]\nkey_file = "k"\n[transprt]\nkind = "zenoh"\n')
    with pytest.raises(ConfigError, match="transprt: unknown key \\(did you mean transport"):
        load_coordinator(str(f))


def _coordinator_files(tmp_path: Path, transport: str) -> Path:
    generate_key_file(tmp_path / "swarm.key")
    cfg = tmp_path / "coordinator.toml"
    cfg.write_text(
        f'[coordinator]\nkey_file = "{tmp_path / "swarm.key"}"\n'
        f'epoch_file = "{tmp_path / "c.epoch"}"\n{transport}'
    )
    return cfg


def test_coordinator_check_reports_the_transport(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = _coordinator_files(tmp_path, "")
    assert main(["coordinator", "--config", str(cfg), "--check"]) == 0
    assert "transport udp" in capsys.readouterr().out
    argv = ["coordinator", "--config", str(cfg), "--check", "--router", "tcp/127.0.0.1:7447"]
    if zenoh_available():
        assert main(argv) == 0
        assert (
            "transport zenoh (router tcp/127.0.0.1:7447, prefix freesn)" in capsys.readouterr().out
        )
    else:
        assert main(argv) == 2
        assert "pip install 'freesn[zenoh]'" in capsys.readouterr().err
    assert main([*argv[:-1], "tcp:127.0.0.1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "transport.router: 'tcp:127.0.0.1' is not a Zenoh locator" in err[0]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@pytest.mark.slow
@needs_zenoh
def test_coordinator_and_agents_from_their_configs_over_zenoh() -> None:
    """The coordinator's transport from a ``[transport]`` table (a Zenoh peer listening on a
    free port), synthetic agents from another one connecting to it: the modules register,
    their connectors enter 𝔾 and the coordinator's heartbeats reach them -- no UDP between
    them (their configured addresses are not used)."""
    from freesn_coordinator.core import CoordinatorCore
    from freesn_coordinator.daemon import CoordinatorService
    from freesn_lab.loadgen import LoadConfig, LoadGenerator, run_load
    from protocol.examples import TEST_KEY

    port, prefix = _free_port(), f"freesn-cfg-{_free_port()}"
    coord_t = parse_transport(
        {"transport": {"kind": "zenoh", "listen": [f"tcp/127.0.0.1:{port}"], "prefix": prefix}},
        "coordinator.toml",
    )
    agent_t = parse_transport(
        {"transport": {"kind": "zenoh", "connect": [f"tcp/127.0.0.1:{port}"], "prefix": prefix}},
        "agent.toml",
    )

    async def go() -> tuple[int, int, int, dict[str, Any]]:
        core = CoordinatorCore()
        svc = CoordinatorService(
            TEST_KEY, 7, ("127.0.0.1", 0), core=core, peer_table=False, transport=coord_t.build()
        )
        await svc.start()
        loop = asyncio.get_running_loop()
        # an address nobody listens on: over Zenoh a module is reached by its id
        gen = LoadGenerator(
            LoadConfig(modules=12, seed=2), TEST_KEY, ("192.0.2.1", 9), now=loop.time()
        )
        stats = await run_load(gen, 4.0, transport=agent_t.build())
        n = len(gen.agents)
        out = len(core.registry.alive()), n, len(core.edges), stats
        await svc.close()
        return out

    alive, n, edges, stats = asyncio.run(go())
    assert alive == n
    assert edges >= 2 * 5  # the connectors known from the reports (12 modules: >= 5 struts)
    assert stats["received"] > 0  # the coordinator's heartbeats / answers came back


@needs_zenoh
def test_an_unreachable_router_is_one_error_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = _coordinator_files(tmp_path, "")
    router = f"tcp/127.0.0.1:{_free_port()}"  # nothing listens there
    assert main(["coordinator", "--config", str(cfg), "--router", router]) == 2
    err = [x for x in capsys.readouterr().err.splitlines() if x.startswith("freesn: error:")]
    assert len(err) == 1  # (the start-up INFO line before it is the log)
    assert f"{cfg}: transport: cannot open the Zenoh session (client mode, {router})" in err[0]
