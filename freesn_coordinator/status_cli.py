"""``freesn status``: ask a coordinator for its state over the protocol and print it.

Sends a signed ``StatusQuery`` from a CLIENT id (a fresh random number and a fresh epoch per run)
and collects one snapshot's ``StateSnapshot`` chunks with
:class:`protocol.status.SnapshotCollector`: the first answer is chunk 0 (it carries the
snapshot id the coordinator issued to this client), then the client asks for the missing chunks,
at most 64 per query, the coordinator answering 16 at a time; chunks of another snapshot id are
never mixed in.  Then it prints the modules as a table (state, health status and fault names,
main-loop rate, errors, link drops by reason, last error text), the topology as a table (strut,
lower node, upper node, how it was identified), the library behaviours that match it (or the one
running), the poses and the coordinator's own link drops.  ``--json`` prints the same as one
object; ``--watch`` re-asks every ``--interval`` s and redraws the terminal (``--count`` bounds
the number of views, for scripts and tests).

Three failures, each one line and exit status 2, so an operator knows what to fix:

* **no answer** — nothing listens there (ICMP port unreachable: coordinator not running, wrong
  address or port), or, off loopback, silence (firewall, or a wrong key: a coordinator drops a
  query signed with another key without answering, so the two cannot be told apart remotely);
* **not authentic** — datagrams came back but failed verification (``bad_tag`` /
  ``unknown_key``), or a process listens on a loopback address (no ICMP error) but answered none
  of the queries: the key file is not the swarm's key (the coordinator logs its key fingerprint
  at start; ``freesn keygen`` prints it too);
* **partial** — some chunks of the snapshot came, not all (lossy link, or rate-limited: raise
  ``--timeout``).

Bind address: by default the local address that routes to the coordinator (the loopback address
for a loopback coordinator), never the wildcard: nothing but the coordinator's answers is
expected, so nothing else should reach the socket (``--bind`` overrides).
"""

from __future__ import annotations

import argparse
import asyncio
import ipaddress
import json
import secrets
import socket
from typing import Any

from freesn_agent.errors import ConfigError


def add_client_arguments(p: argparse.ArgumentParser) -> None:
    """The options of a client that talks to the coordinator (``freesn status``, ``behave``):
    where, the key, the timeout, the bind address and the carrier (``--transport`` /
    ``--router``, SPEC.md section 1.1: over Zenoh the coordinator is reached by its module id
    through the router, and ``--coordinator`` / ``--bind`` are not used)."""
    from freesn_agent.transport_config import add_transport_arguments

    p.add_argument("--coordinator", default="127.0.0.1:7600", help="host:port")
    p.add_argument("--key", required=True, help="swarm key file")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for an answer")
    p.add_argument(
        "--bind",
        default=None,
        help="local address to bind (default: the one that routes to the coordinator)",
    )
    add_transport_arguments(p)


def client_transport(args: argparse.Namespace) -> Any:
    """The transport ``--transport`` / ``--router`` ask for (None: UDP); ``ConfigError`` for a
    Zenoh peer with nothing to connect to, or a missing ``eclipse-zenoh``."""
    from freesn_agent.transport_config import TransportConfig, with_arguments

    tc = with_arguments(TransportConfig(source="--transport"), args)
    if tc.kind == "udp":
        return None
    if tc.router is None:
        raise ConfigError('--transport zenoh: give the Zenoh router, --router "tcp/HOST:7447"')
    return tc.build()


async def open_client(
    addr: tuple[str, int],
    key: Any,
    bind: tuple[str, int] | None = None,
    transport: Any = None,
    client: int | None = None,
) -> Any:
    """A signed CLIENT endpoint (id ``client``, default a fresh random one; a fresh epoch) for
    talking to the coordinator at ``addr``: bound at ``bind`` (default :func:`default_bind`)
    over UDP, or on ``transport``."""
    from protocol import messages as pm
    from protocol.aio import open_endpoint
    from protocol.link import Link
    from protocol.signing import wall_clock_epoch

    me = pm.ModuleId.client(client if client is not None else secrets.randbelow(pm.NUM_MAX + 1))
    loop = asyncio.get_running_loop()
    link = Link(me, key, wall_clock_epoch(), now=loop.time())
    local = ("127.0.0.1", 0) if transport is not None else bind or default_bind(addr)
    return await open_endpoint(link, local, clock=loop.time, transport=transport)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_client_arguments(p)
    p.add_argument("--json", action="store_true", help="print one JSON object per view")
    p.add_argument("--watch", action="store_true", help="refresh the view every --interval seconds")
    p.add_argument("--interval", type=float, default=1.0, help="--watch period, s (default 1)")
    p.add_argument(
        "--count", type=int, default=0, help="--watch: stop after this many views (0: never)"
    )


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def _listening(addr: tuple[str, int], bind: tuple[str, int], wait_s: float = 0.3) -> bool:
    """Whether anything listens on UDP ``addr``: a *connected* socket sends one empty datagram
    (a receiver counts it as truncated and drops it) and sees the ICMP port-unreachable answer
    as ``ConnectionRefusedError`` (an unconnected socket, like the endpoint's, never does).
    True also when the network gives no verdict (off loopback a firewall may eat both)."""
    try:
        info = socket.getaddrinfo(addr[0], addr[1], type=socket.SOCK_DGRAM)
        family, _, _, _, sockaddr = info[0]
        with socket.socket(family, socket.SOCK_DGRAM) as s:
            s.bind((bind[0], 0))
            s.connect(sockaddr)
            s.settimeout(wait_s)
            s.send(b"")
            s.recv(1)
    except ConnectionRefusedError:
        return False
    except OSError:
        return True
    return True


def default_bind(addr: tuple[str, int]) -> tuple[str, int]:
    """The local ``(address, 0)`` to bind for talking to ``addr``: its own loopback address if
    it is a loopback address, else the address of the interface the route to it leaves by (a
    connected UDP socket's name; nothing is sent)."""
    host, port = addr
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        ip = None
    if ip is not None and ip.is_loopback:
        return (str(ip), 0)
    try:
        info = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
        family, _, _, _, sockaddr = info[0]
        with socket.socket(family, socket.SOCK_DGRAM) as s:
            s.connect(sockaddr)
            local = s.getsockname()[0]
    except OSError as exc:
        raise ConfigError(f"--coordinator {host}:{port}: no route ({exc})") from None
    return (str(local), 0)


class StatusError(ConfigError):
    """``freesn status`` got no usable answer; ``kind`` is ``no_answer``, ``not_authentic`` or
    ``partial`` (the message says which and what to do)."""

    def __init__(self, kind: str, text: str) -> None:
        super().__init__(text)
        self.kind = kind


#: the drop reasons that mean "signed with another key" (protocol.errors.DROP_REASONS names)
KEY_REASONS = ("bad_tag", "unknown_key")


def fault_names(faults: int) -> list[str]:
    """The names of the set bits of ``faults`` (``protocol.enums.Fault``), in bit order; an
    unknown bit as ``bit<k>``."""
    from protocol.enums import Fault

    out = [f.name or "" for f in Fault if faults & int(f)]
    known = sum(int(f) for f in Fault)
    out += [f"bit{k}" for k in range(32) if faults & ~known & (1 << k)]
    return out


def _drops(counts: Any) -> dict[str, int]:
    from protocol.errors import DROP_REASONS

    return {k: int(v) for k, v in zip(DROP_REASONS, counts, strict=False) if v}


async def collect_snapshot(ep: Any, addr: tuple[str, int], wait_s: float) -> Any:
    """Ask the coordinator at ``addr`` for one status snapshot over endpoint ``ep`` (a CLIENT's)
    and collect its chunks for at most ``wait_s`` s, asking again for what is missing; returns
    the :class:`protocol.status.SnapshotCollector` (``done`` if complete)."""
    from protocol import messages as pm
    from protocol.link import Received
    from protocol.status import SnapshotCollector

    loop = asyncio.get_running_loop()
    col = SnapshotCollector()
    coord = pm.ModuleId.coordinator()
    ep.send(col.query(), addr, coord)
    deadline = loop.time() + wait_s
    while loop.time() < deadline and not col.done:
        try:
            ev = await asyncio.wait_for(ep.recv(), 0.25)
        except TimeoutError:
            ep.send(col.query(), addr, coord)  # lost chunks or rate limited: ask again
            continue
        if isinstance(ev, Received) and isinstance(ev.message, pm.StateSnapshot):
            col.add(ev.message)
            if not col.done and not col.awaiting:
                ep.send(col.query(), addr, coord)
    return col


async def query(
    addr: tuple[str, int],
    key: Any,
    wait_s: float = 3.0,
    client: int | None = None,
    bind: tuple[str, int] | None = None,
    transport: Any = None,
) -> dict[str, Any]:
    """One status snapshot as a dict: ``modules``, ``edges``, ``behaviours``, ``poses``,
    ``root``, ``coordinator_link_drops``.  :class:`StatusError` if no complete authentic
    answer came within ``wait_s`` seconds.  ``transport``: see :func:`open_client`."""
    from protocol.errors import DROP_REASONS

    ep = await open_client(addr, key, bind, transport, client)
    try:
        col = await collect_snapshot(ep, addr, wait_s)
        drops = dict(zip(DROP_REASONS, ep.link.drops(), strict=False))
    finally:
        ep.close()
        await ep.wait_closed()
    where = (
        "through the Zenoh router"
        if transport is not None
        else f"--coordinator {addr[0]}:{addr[1]}"
    )
    if not col.done:
        if col.chunks:
            raise StatusError(
                "partial",
                f"{where}: partial answer: {len(col.chunks)} of {col.count} chunks in {wait_s} s "
                "(a lossy link or the coordinator's rate limit: retry, or raise --timeout)",
            )
        bad = sum(drops.get(r, 0) for r in KEY_REASONS)
        fp = getattr(key, "fingerprint", lambda: "?")()
        if bad:
            raise StatusError(
                "not_authentic",
                f"{where}: {bad} answers not authentic ({', '.join(KEY_REASONS)}): wrong key? "
                f"--key has fingerprint {fp}; the coordinator logs its own at start",
            )
        if transport is not None:  # no ICMP to tell silence apart: what to check
            raise StatusError(
                "no_answer",
                f"{where}: no answer in {wait_s} s: is the coordinator connected to this "
                f"router, with the same transport.prefix, and is --key (fingerprint {fp}) the "
                "swarm's key?",
            )
        if not col.chunks and not bad and not _listening(addr, bind or default_bind(addr)):
            raise StatusError(
                "no_answer",
                f"{where}: no answer: nothing listens there (port unreachable): is the "
                "coordinator running, and is the address right? (freesn swarm --realtime prints "
                "its status command)",
            )
        if _is_loopback(addr[0]):  # ICMP is reliable on loopback: a process got our queries
            raise StatusError(
                "not_authentic",
                f"{where}: a process listens there but accepted none of {col.query_id} queries "
                f"in {wait_s} s: wrong key? (a coordinator drops queries signed with another "
                f"key; --key has fingerprint {fp}, the coordinator logs its own at start)",
            )
        raise StatusError(
            "no_answer",
            f"{where}: no answer in {wait_s} s: is the coordinator running at this address, "
            f"not firewalled, and is --key (fingerprint {fp}) the swarm's key?",
        )
    snap = col.merged()
    return {
        "root": None if snap.root is None else str(snap.root),
        "modules": [
            {
                "module": str(m.module),
                "alive": m.alive,
                "age_s": round(m.age_s, 2),
                "status": m.status.name,
                "faults": fault_names(m.faults),
                "loop_hz": round(m.loop_hz, 1),
                "errors": m.errors,
                "last_error": m.detail,
                "link_drops": m.drops,
                "link_drops_by_reason": _drops(m.drops_by_reason),
                "epoch": m.epoch,
            }
            for m in snap.modules
        ],
        "edges": [
            {
                "strut": e.strut_id,
                "lower": None if e.lower is None else str(e.lower),
                "upper": None if e.upper is None else str(e.upper),
                "source": e.source.name,
            }
            for e in snap.edges
        ],
        "behaviours": [
            {
                "name": b.name,
                "phase": b.phase.name,
                "step": b.step,
                "steps": b.steps,
                "elapsed_s": round(b.elapsed_s, 2),
                "mappings": b.mappings,
                "detail": b.detail,
            }
            for b in getattr(snap, "behaviours", ())
        ],
        "poses": [
            {
                "module": str(p.module),
                "position_m": [round(x, 4) for x in p.position],
                "q": [round(x, 4) for x in p.q],
            }
            for p in snap.poses
        ],
        "coordinator_link_drops": _drops(snap.drops),
        "chunks": len(col.chunks),
        "queries": col.query_id,
    }


def _table(head: list[str], rows: list[list[str]]) -> list[str]:
    w = [max(len(h), *(len(r[k]) for r in rows)) if rows else len(h) for k, h in enumerate(head)]
    fmt = "  ".join(f"{{:{n}s}}" for n in w)
    return [("  " + fmt.format(*head)).rstrip()] + [("  " + fmt.format(*r)).rstrip() for r in rows]


def render(st: dict[str, Any], where: str = "") -> str:
    """The text view of a :func:`query` result."""
    out: list[str] = []
    mods = st["modules"]
    alive = sum(m["alive"] for m in mods)
    out.append(f"coordinator {where}: {alive}/{len(mods)} modules alive".replace("  ", " "))
    rows = [
        [
            m["module"],
            "up" if m["alive"] else "DOWN",
            m["status"],
            f"{m['age_s']:.1f}",
            f"{m['loop_hz']:.1f}" if m["loop_hz"] else "-",
            str(m["errors"]),
            ",".join(m["faults"]) or "-",
            ",".join(f"{k}={v}" for k, v in m["link_drops_by_reason"].items())
            or (str(m["link_drops"]) if m["link_drops"] else "-"),
            m["last_error"] or "-",
        ]
        for m in mods
    ]
    out += _table(
        ["module", "link", "health", "age s", "loop Hz", "errors", "faults", "drops", "last error"],
        rows,
    )
    out.append(f"topology ({len(st['edges'])} struts; lower -> upper):")
    out += _table(
        ["strut", "lower", "upper", "identified by"],
        [
            [str(e["strut"]), e["lower"] or "free", e["upper"] or "free", e["source"]]
            for e in st["edges"]
        ],
    )
    if st["behaviours"]:
        out.append("behaviours:")
        out += _table(
            ["name", "phase", "step", "elapsed s", "detail"],
            [
                [
                    b["name"],
                    b["phase"],
                    f"{b['step']}/{b['steps']}",
                    f"{b['elapsed_s']:.1f}",
                    b["detail"]
                    or (f"{b['mappings']} mappings" if b["phase"] == "MATCHES" else "-"),
                ]
                for b in st["behaviours"]
            ],
        )
    else:
        out.append("behaviours: none matches the topology")
    out.append(f"poses in H of root {st['root']} (m):")
    out += _table(
        ["module", "x", "y", "z", "q (w, x, y, z)"],
        [[p["module"], *(f"{v:+.4f}" for v in p["position_m"]), str(p["q"])] for p in st["poses"]],
    )
    drops = st["coordinator_link_drops"]
    txt = ", ".join(f"{k}={v}" for k, v in drops.items())
    out.append(f"coordinator link drops: {txt or 'none'}")
    return "\n".join(out)


#: ANSI: cursor home, clear the screen (--watch on a terminal)
CLEAR = "\x1b[H\x1b[2J"


def run(args: argparse.Namespace) -> int:
    import sys
    import time

    from freesn_agent.config import parse_addr
    from protocol.signing import load_key

    addr = parse_addr(args.coordinator, "--coordinator")
    key = load_key(args.key)
    bind = parse_addr(args.bind, "--bind") if args.bind else None
    transport = client_transport(args)
    if args.watch and not args.interval > 0:
        raise ConfigError(f"--interval: must be > 0, got {args.interval}")
    where = f"via {args.router}" if transport is not None else f"{addr[0]}:{addr[1]}"
    views = 0
    ok = True
    tty = sys.stdout.isatty()
    while True:
        t0 = time.monotonic()
        try:
            st = asyncio.run(query(addr, key, args.timeout, bind=bind, transport=transport))
            text = json.dumps(st, indent=None if args.watch else 2) if args.json else None
        except StatusError as exc:
            if not args.watch:
                raise
            st, text = None, f"freesn status: {exc}"
        ok = st is not None
        if text is None:
            text = render(st or {}, where)
        if args.watch and tty and not args.json:
            text = CLEAR + time.strftime("%H:%M:%S ") + text
        print(text, flush=True)
        views += 1
        if not args.watch or (args.count and views >= args.count):
            return 0 if ok else 2
        time.sleep(max(0.0, args.interval - (time.monotonic() - t0)))
