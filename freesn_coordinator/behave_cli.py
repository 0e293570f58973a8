"""``freesn behave``: start, stop or list library behaviours on a running coordinator (Fig. 11).

``freesn behave NAME [--mapping K]`` sends a signed ``Behave`` START from a CLIENT id (fresh
random number and epoch per run, as ``freesn status``) and prints the coordinator's ack: OK
``started NAME`` or REJECTED with the reason (exit status 1).  ``--stop`` cancels the running
behaviour.  ``--list`` prints the ``behaviours`` of a status snapshot: the running / last one with
its step and outcome, and every behaviour matching the topology with its mapping.  ``--wait``
(with NAME) then polls the snapshot until the behaviour is no longer RUNNING and exits 0 only if
it ended DONE.  The command is delivered by the link (retransmitted until acked, SPEC.md
section 5); same ``--coordinator`` / ``--key`` / ``--bind`` options as ``freesn status``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
from typing import Any

from freesn_agent.errors import ConfigError

from .status_cli import add_client_arguments, client_transport, collect_snapshot, open_client


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_client_arguments(p)
    p.add_argument("--json", action="store_true")
    p.add_argument("name", nargs="?", help="the behaviour to start")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--stop", action="store_true", help="cancel the running behaviour")
    g.add_argument("--list", action="store_true", help="behaviours matching the topology, state")
    p.add_argument("--mapping", type=int, default=1, help="which mapping (1 = the first)")
    p.add_argument("--wait", action="store_true", help="with NAME: wait until it ends")


def _where(addr: tuple[str, int], transport: Any) -> str:
    return (
        "through the Zenoh router"
        if transport is not None
        else f"--coordinator {addr[0]}:{addr[1]}"
    )


async def _session(
    addr: tuple[str, int], key: Any, bind: tuple[str, int] | None, transport: Any = None
) -> tuple[Any, Any, Any]:
    from protocol import messages as pm

    ep = await open_client(addr, key, bind, transport)
    return ep, asyncio.get_running_loop(), pm.ModuleId.coordinator()


async def send_behave(
    addr: tuple[str, int],
    key: Any,
    msg: Any,
    wait_s: float = 3.0,
    bind: Any = None,
    transport: Any = None,
) -> Any:
    """Send one ``Behave`` and return the coordinator's :class:`CommandAck`."""
    from protocol.link import CommandAcked, CommandFailed

    ep, loop, coord = await _session(addr, key, bind, transport)
    try:
        ep.send(msg, addr, coord)
        deadline = loop.time() + wait_s
        while loop.time() < deadline:
            try:
                ev = await asyncio.wait_for(ep.recv(), max(0.01, deadline - loop.time()))
            except TimeoutError:
                break
            if isinstance(ev, CommandAcked):
                return ev.ack
            if isinstance(ev, CommandFailed):
                break
    finally:
        ep.close()
        await ep.wait_closed()
    raise ConfigError(f"{_where(addr, transport)}: no ack in {wait_s} s")


async def fetch_behaviours(
    addr: tuple[str, int], key: Any, wait_s: float = 3.0, bind: Any = None, transport: Any = None
) -> list[Any]:
    """The ``BehaviourState`` records of one status snapshot."""
    ep, _loop, _coord = await _session(addr, key, bind, transport)
    try:
        col = await collect_snapshot(ep, addr, wait_s)
    finally:
        ep.close()
        await ep.wait_closed()
    if not col.done:
        raise ConfigError(f"{_where(addr, transport)}: no complete answer in {wait_s} s")
    return list(col.merged().behaviours)


def _rows(states: list[Any]) -> list[dict[str, Any]]:
    from .behave import behaviour_rows
    from .library import load_library

    errors: list[str] = []
    return behaviour_rows(states, {b.name: b for b in load_library(errors=errors)})


def run(args: argparse.Namespace) -> int:
    from freesn_agent.config import parse_addr
    from protocol import messages as pm
    from protocol.signing import load_key

    from .behave import format_behaviours

    addr = parse_addr(args.coordinator, "--coordinator")
    key = load_key(args.key)
    bind = parse_addr(args.bind, "--bind") if args.bind else None
    tr = client_transport(args)
    if args.list:
        rows = _rows(asyncio.run(fetch_behaviours(addr, key, args.timeout, bind, tr)))
        print(json.dumps(rows, indent=2) if args.json else "\n".join(format_behaviours(rows)))
        return 0
    if args.stop:
        msg = pm.Behave(0, pm.BehaveAction.STOP)
    elif args.name:
        if args.mapping < 1:
            raise ConfigError(f"--mapping {args.mapping}: the first mapping is 1")
        msg = pm.Behave(0, pm.BehaveAction.START, args.name, args.mapping - 1)
    else:
        raise ConfigError("freesn behave: give NAME, --stop or --list")
    ack = asyncio.run(send_behave(addr, key, msg, args.timeout, bind, tr))
    ok = ack.status is pm.AckStatus.OK
    if args.json and not args.wait:
        print(json.dumps({"status": ack.status.name, "detail": ack.detail}))
    elif not args.json:
        print(f"{ack.status.name}: {ack.detail}")
    if not ok or not args.wait or args.stop:
        return 0 if ok else 1
    return asyncio.run(_wait(addr, key, args.name, args.timeout, bind, args.json, tr))


async def _wait(
    addr: Any, key: Any, name: str, answer_s: float, bind: Any, as_json: bool, transport: Any = None
) -> int:
    from .behave import format_behaviours

    while True:
        states = await fetch_behaviours(addr, key, answer_s, bind, transport)
        run = next((s for s in states if s.name == name and s.phase.name != "MATCHES"), None)
        if run is not None and run.phase.name != "RUNNING":
            rows = _rows([run])
            print(json.dumps(rows[0]) if as_json else "\n".join(format_behaviours(rows)))
            return 0 if run.phase.name == "DONE" else 1
        await asyncio.sleep(0.5)
