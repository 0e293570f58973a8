"""``freesn coordinator --config FILE``: run the coordinator daemon (systemd ``Type=notify``).

Config (TOML)::

    [coordinator]
    listen = "192.168.1.10:7600"  # the swarm interface (default 127.0.0.1:7600)
    key_file = "credential:swarm.key"     # systemd LoadCredential=, or a path (freesn keygen)
    epoch_file = "/var/lib/freesn/coordinator.epoch"
    heartbeat_timeout_s = 1.5     # a module silent this long is down
    fusion_interval_s = 0.5       # Alg. 1 / Eq. 20 period while the structure stands still
    moving_fusion_interval_s = 0.05  # ... while it moves (a behaviour, wheels turning)
    broadcast_interval_s = 1.0    # identification broadcast repeat (Fig. 6)
    tolerance_deg = 12.0          # tilt tolerance a strut uses to answer a broadcast

    [transport]                   # optional: "udp" (default) or "zenoh" (SPEC.md 1.1;
    kind = "udp"                  # freesn_agent.transport_config; --transport, --router)
"""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
from typing import Any

from freesn_agent.errors import ConfigError

from .tool_args import add_tool_arguments


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="coordinator TOML file")
    p.add_argument(
        "--check", action="store_true", help="check the config, the key and the state directory"
    )
    add_tool_arguments(
        p, "record every authentic datagram, tick and estimate (MCAP; replay: freesn replay)"
    )
    from freesn_agent.transport_config import add_transport_arguments

    add_transport_arguments(p)


#: the [coordinator] table's keys with their defaults (None: required)
DEFAULTS: dict[str, Any] = {
    "listen": "127.0.0.1:7600",  # loopback unless the config names the swarm interface
    "key_file": None,
    "epoch_file": None,
    "heartbeat_timeout_s": 1.5,
    "fusion_interval_s": 0.5,
    "moving_fusion_interval_s": 0.05,
    "broadcast_interval_s": 1.0,
    "tolerance_deg": 12.0,
}


def load(path: str) -> dict[str, Any]:
    """Read and check a coordinator config; ``ConfigError`` names the file and the key."""
    from freesn_agent.config import parse_addr
    from freesn_agent.schema import Checker, read_toml
    from freesn_agent.transport_config import parse_transport

    v = Checker(str(path))
    doc = v.table(read_toml(path), "", {"coordinator", "transport"}, {"coordinator"})
    t = v.sub(doc, "coordinator", allowed=DEFAULTS, required={"key_file"})
    out: dict[str, Any] = {
        "listen": parse_addr(t.get("listen", DEFAULTS["listen"]), f"{path}: coordinator.listen"),
        "key_file": v.string(t["key_file"], "coordinator.key_file"),
        "epoch_file": v.optional_string(t.get("epoch_file"), "coordinator.epoch_file"),
        "transport": parse_transport(doc, str(path)),
    }
    for k in (
        "heartbeat_timeout_s",
        "fusion_interval_s",
        "moving_fusion_interval_s",
        "broadcast_interval_s",
        "tolerance_deg",
    ):
        out[k] = v.number(t.get(k, DEFAULTS[k]), f"coordinator.{k}", 0.0, open_lo=True)
    if out["moving_fusion_interval_s"] > out["fusion_interval_s"]:
        raise ConfigError(
            f"{path}: coordinator.moving_fusion_interval_s ({out['moving_fusion_interval_s']} s) "
            f"is longer than fusion_interval_s ({out['fusion_interval_s']} s): a moving structure "
            "is fused at least as often as a standing one"
        )
    return out


def check(path: str, c: dict[str, Any]) -> int:
    """``--check`` (the unit's ``ExecStartPre=``): the key loadable and the epoch directory
    writable, as the service user; one line per problem saying what to do, exit 2 if any."""
    from freesn_agent.keygen_cli import epoch_problems, load_swarm_key

    problems: list[str] = []
    key = None
    try:
        key = load_swarm_key(c["key_file"], f"{path}: coordinator.key_file")
    except ConfigError as exc:
        problems.append(str(exc))
    problems += epoch_problems(c["epoch_file"], f"{path}: coordinator.epoch_file")
    try:  # [transport] / --transport: the carrier's package installed (opens nothing)
        c["transport"].build()
    except ConfigError as exc:
        problems.append(str(exc))
    for line in problems:
        print(f"freesn: error: {line}", file=sys.stderr)
    if problems or key is None:
        return 2
    print(
        f"{path}: ok (listen {c['listen']}, transport {c['transport'].describe()}, "
        f"key {key.fingerprint()})"
    )
    return 0


def run(args: argparse.Namespace) -> int:
    from freesn_agent.keygen_cli import load_swarm_key
    from freesn_agent.transport_config import with_arguments
    from protocol.signing import EpochStore, wall_clock_epoch

    c = load(args.config)
    c["transport"] = with_arguments(c["transport"], args)
    if args.check:
        return check(args.config, c)
    from .core import CoordinatorCore
    from .daemon import CoordinatorService
    from .identification import Identifier

    key = load_swarm_key(c["key_file"], f"{args.config}: coordinator.key_file")
    epoch = EpochStore(c["epoch_file"]).next_epoch() if c["epoch_file"] else wall_clock_epoch()
    core = CoordinatorCore(
        heartbeat_timeout=c["heartbeat_timeout_s"],
        fusion_interval=c["fusion_interval_s"],
        moving_fusion_interval=c["moving_fusion_interval_s"],
        identifier=Identifier(
            broadcast_interval=c["broadcast_interval_s"],
            tolerance_rad=math.radians(c["tolerance_deg"]),
        ),
    )

    import logging

    logging.getLogger("freesn.coordinator").info(
        "coordinator from %s: listen %s, transport %s, key %s, epoch %d (%s)%s%s",
        args.config,
        ":".join(map(str, c["listen"])),
        c["transport"].describe(),
        key.fingerprint(),
        epoch,
        c["epoch_file"] or "wall clock",
        f", viz ws://{args.viz_host}:{args.viz}" if args.viz is not None else "",
        f", recording {args.record}" if args.record else "",
    )

    tr = c["transport"]  # UDP: the daemon's own (it sheds superseded reports when behind)

    async def main() -> None:
        svc = CoordinatorService(
            key, epoch, c["listen"], core=core, transport=None if tr.kind == "udp" else tr.build()
        )
        from .viz import start_tools  # --viz / --record (the 'viz' extra, imported if asked)

        meta = {"source": "freesn coordinator", "config": str(args.config)}
        tools = start_tools(
            svc, viz_port=args.viz, viz_host=args.viz_host, record=args.record, meta=meta
        )
        try:
            await svc.start()
            svc.install_signal_handlers()
            await svc.wait()
        finally:
            await tools.close()

    try:
        asyncio.run(main())
    except OSError as exc:
        where = "transport" if tr.kind != "udp" else f"coordinator.listen {c['listen']}"
        raise ConfigError(f"{args.config}: {where}: {exc.strerror}") from None
    return 0
