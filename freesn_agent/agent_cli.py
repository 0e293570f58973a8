"""``freesn agent --config FILE``: run one module's agent (systemd ``Type=notify`` service).

``--check`` (the units' ``ExecStartPre=``) checks everything start needs, as the service user and
inside the unit's sandbox: the config; the swarm key loadable (:mod:`.keygen_cli`: a path under
``protocol.signing.load_key``'s mode/owner rules, or ``credential:NAME``); the epoch file's
directory writable; each device present and openable — a missing device is a warning (the agent
starts and retries it every cycle), a device it may not open is a problem; and the runtime built
as start builds it (HAL backends, on a node the localizer model loaded and checked).  One line
per finding, saying what to do; exit status 2 if any is a problem.  I2C buses are opened and
closed; UARTs are only checked for access, because opening one toggles DTR/RTS, which resets an
ESP32 dev board wired for auto-reset.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
from typing import Any

from .device_log import device_paths
from .errors import ConfigError

SIM_ONLY = (
    '{src}: {kind}.backend: "sim" runs only inside `freesn swarm` (it needs the simulated '
    'world); on a module use "smbus2" or "serial"'
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="agent TOML file (see deploy/examples)")
    p.add_argument(
        "--check", action="store_true", help="check everything start needs (key, state, devices)"
    )
    from .transport_config import add_transport_arguments

    add_transport_arguments(p)


def device_findings(src: str, kind: str, dcfg: dict[str, Any]) -> tuple[list[str], list[str]]:
    """(problems, warnings) for one device table of an agent config."""
    from .keygen_cli import user_name

    problems: list[str] = []
    warnings: list[str] = []
    if dcfg.get("backend") == "sim":
        problems.append(SIM_ONLY.format(src=src, kind=kind))
    for path in dict.fromkeys(device_paths(kind, dcfg)):
        what = f"{src}: {kind}: {path}"
        if not os.path.exists(path):
            warnings.append(
                f"{what} is not present; the agent starts and retries it every cycle: enable the "
                "bus or UART and check the wiring (deploy/README.md, Buses)"
            )
            continue
        group = "i2c" if path.startswith("/dev/i2c-") else "dialout"
        hint = (
            f"{user_name()} needs group {group} (sysusers.d/freesn.conf, udev rule "
            "99-freesn.rules) and the unit a DeviceAllow= for it"
        )
        if group == "i2c":
            try:
                os.close(os.open(path, os.O_RDWR | os.O_CLOEXEC))
            except OSError as exc:
                problems.append(f"{what}: cannot open ({exc.strerror}): {hint}")
        elif not os.access(path, os.R_OK | os.W_OK):
            problems.append(f"{what}: no read/write access: {hint}")
    return problems, warnings


def check(args: argparse.Namespace, cfg: Any) -> int:
    """``--check``: one line per problem or warning; 0 if there is no problem, else 2."""
    from protocol.signing import SwarmKey

    from .keygen_cli import epoch_problems, load_swarm_key

    src = args.config
    problems: list[str] = []
    warnings: list[str] = []
    key = None
    if cfg.key_file is None:
        problems.append(
            f'{src}: agent.key_file: required to sign datagrams: "credential:swarm.key" under '
            "systemd (LoadCredential=), or a key file's path (freesn keygen)"
        )
    else:
        try:
            key = load_swarm_key(cfg.key_file, f"{src}: agent.key_file")
        except ConfigError as exc:
            problems.append(str(exc))
    problems += epoch_problems(cfg.epoch_file, f"{src}: agent.epoch_file")
    for kind, dcfg in cfg.devices.items():
        p, w = device_findings(src, kind, dcfg)
        problems += p
        warnings += w
    if not any(d.get("backend") == "sim" for d in cfg.devices.values()):
        from .runtime import AgentRuntime

        try:  # as start builds it; binds nothing, opens no device (backends open lazily)
            rt = AgentRuntime(cfg, key or SwarmKey(bytes(32)), 0)
            rt.on_closed()
        except ConfigError as exc:
            problems.append(str(exc))
        except (OSError, ImportError, ValueError) as exc:
            problems.append(f"{src}: {type(exc).__name__}: {exc}")
    for line in problems:
        print(f"freesn: error: {line}", file=sys.stderr)
    for line in warnings:
        print(f"freesn: warning: {line}", file=sys.stderr)
    if problems:
        return 2
    fp = f", key {key.fingerprint()}" if key is not None else ""
    print(f"{src}: ok ({cfg.kind} {cfg.module_id}, listen {cfg.listen}{fp})")
    return 0


def run(args: argparse.Namespace) -> int:
    from .config import load_agent_config

    cfg = load_agent_config(args.config)
    from dataclasses import replace

    from .transport_config import with_arguments

    cfg = replace(cfg, transport=with_arguments(cfg.transport, args))
    if args.check:
        return check(args, cfg)
    if cfg.key_file is None:
        raise ConfigError(f"{args.config}: agent.key_file: required to sign datagrams")
    for kind, dcfg in cfg.devices.items():
        if dcfg.get("backend") == "sim":
            raise ConfigError(SIM_ONLY.format(src=args.config, kind=kind))
    from protocol.signing import EpochStore, wall_clock_epoch

    from .keygen_cli import load_swarm_key
    from .runtime import AgentRuntime

    key = load_swarm_key(cfg.key_file, f"{args.config}: agent.key_file")
    epoch = EpochStore(cfg.epoch_file).next_epoch() if cfg.epoch_file else wall_clock_epoch()

    import logging

    devs = ", ".join(
        f"{k} {v.get('backend')}"
        + (f" {','.join(device_paths(k, v))}" if device_paths(k, v) else "")
        for k, v in cfg.devices.items()
    )
    logging.getLogger("freesn.agent").info(
        "agent %s from %s: listen %s, coordinator %s, transport %s, key %s, epoch %d; devices: %s",
        cfg.me,
        args.config,
        ":".join(map(str, cfg.listen)),
        ":".join(map(str, cfg.coordinator)),
        cfg.transport.describe(),
        key.fingerprint(),
        epoch,
        devs or "none",
    )

    async def main() -> None:
        rt = AgentRuntime(cfg, key, epoch)
        await rt.start()
        rt.install_signal_handlers()
        await rt.wait()

    try:
        asyncio.run(main())
    except OSError as exc:
        from .hal import HalError

        # a device (HalError, or an OSError naming a file), not the socket: say so, with the
        # device's own message (a HalError has no strerror: it printed "None" here)
        if isinstance(exc, HalError) or exc.filename is not None or exc.strerror is None:
            raise ConfigError(f"{args.config}: cannot start: {exc}") from None
        where = "transport" if cfg.transport.kind != "udp" else f"agent.listen {cfg.listen}"
        raise ConfigError(f"{args.config}: {where}: {exc.strerror}") from None
    return 0
