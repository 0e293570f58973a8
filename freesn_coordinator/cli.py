"""``freesn coordinator --config FILE``: run the coordinator daemon (systemd ``Type=notify``).

Config (TOML)::

    [coordinator]
    listen = "0.0.0.0:7600"
    key_file = "/etc/freesn/swarm.key"
    epoch_file = "/var/lib/freesn/coordinator.epoch"
    heartbeat_timeout_s = 1.5     # a module silent this long is down
    fusion_interval_s = 0.5       # Alg. 1 / Eq. 20 rate
    broadcast_interval_s = 1.0    # identification broadcast repeat (Fig. 6)
    tolerance_deg = 12.0          # tilt tolerance a strut uses to answer a broadcast
"""

from __future__ import annotations

import argparse
import asyncio
import math
import signal
from pathlib import Path
from typing import Any

from freesn_agent.errors import ConfigError

HELP = "run the coordinator: registry, identification, topology, fusion, status"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="coordinator TOML file")
    p.add_argument("--check", action="store_true", help="validate the config and exit")


def _num(t: dict[str, Any], k: str, d: float, src: str) -> float:
    v = t.get(k, d)
    if isinstance(v, bool) or not isinstance(v, int | float) or not v > 0:
        raise ConfigError(f"{src}: coordinator.{k}: a positive number is required, got {v!r}")
    return float(v)


def load(path: str) -> dict[str, Any]:
    from freesn_agent.config import parse_addr, read_toml

    p = Path(path)
    doc = read_toml(p)
    t = doc.get("coordinator")
    if not isinstance(t, dict):
        raise ConfigError(f"{p}: [coordinator]: table required")
    out = {
        "listen": parse_addr(t.get("listen", "0.0.0.0:7600"), f"{p}: coordinator.listen"),
        "key_file": t.get("key_file"),
        "epoch_file": t.get("epoch_file"),
        "heartbeat_timeout_s": _num(t, "heartbeat_timeout_s", 1.5, str(p)),
        "fusion_interval_s": _num(t, "fusion_interval_s", 0.5, str(p)),
        "broadcast_interval_s": _num(t, "broadcast_interval_s", 1.0, str(p)),
        "tolerance_deg": _num(t, "tolerance_deg", 12.0, str(p)),
    }
    if not isinstance(out["key_file"], str):
        raise ConfigError(f"{p}: coordinator.key_file: a path is required")
    return out


def run(args: argparse.Namespace) -> int:
    from protocol.signing import EpochStore, load_key, wall_clock_epoch

    from .daemon import CoordinatorCore, CoordinatorService
    from .identification import Identifier

    c = load(args.config)
    if args.check:
        print(f"{args.config}: ok (listen {c['listen']})")
        return 0
    key = load_key(c["key_file"])
    epoch = EpochStore(c["epoch_file"]).next_epoch() if c["epoch_file"] else wall_clock_epoch()
    core = CoordinatorCore(
        heartbeat_timeout=c["heartbeat_timeout_s"],
        fusion_interval=c["fusion_interval_s"],
        identifier=Identifier(
            broadcast_interval=c["broadcast_interval_s"],
            tolerance_rad=math.radians(c["tolerance_deg"]),
        ),
    )

    async def main() -> None:
        svc = CoordinatorService(key, epoch, c["listen"], core=core)
        await svc.start()
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for s in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(s, stop.set)
        await stop.wait()
        await svc.close()

    try:
        asyncio.run(main())
    except OSError as exc:
        raise ConfigError(
            f"{args.config}: coordinator.listen {c['listen']}: {exc.strerror}"
        ) from None
    return 0
