"""The ``[transport]`` table of an agent's or the coordinator's config, and ``--transport``.

What carries the signed datagrams (SPEC.md section 1.1): UDP (the default) or Eclipse Zenoh
(``pip install 'freesn[zenoh]'``).  Every module of one swarm and its coordinator use the same
carrier.  ::

    [transport]
    kind = "zenoh"                    # "udp" (default) | "zenoh"
    router = "tcp/192.168.1.10:7447"  # zenoh: through this Zenoh router (client mode)
    # or peer to peer, no router:
    # mode = "peer"
    # listen = ["tcp/192.168.1.21:7447"]
    # connect = ["tcp/192.168.1.10:7447"]
    prefix = "freesn"                 # zenoh: the swarm's key space
    scouting = false                  # zenoh: multicast scouting

With ``kind = "zenoh"`` the ``listen``/``coordinator`` addresses of the config are not used for
routing (a module is reached by its id); they stay in the file for a switch back to UDP.
Command-line options override the file (``--transport udp|zenoh``, ``--router LOCATOR``; a
router implies ``zenoh``), checked by the same rules; every error is one
:class:`~protocol.errors.ConfigError` naming the file (or the option) and the key.
"""

from __future__ import annotations

import argparse
import re
from dataclasses import dataclass, field
from typing import Any

from protocol.transport import Transport, UdpTransport

from .errors import ConfigError
from .schema import Checker

#: the keys of ``[transport]``; every one but ``kind`` is a Zenoh option
TRANSPORT_KEYS = {"kind", "router", "mode", "connect", "listen", "prefix", "scouting"}
KINDS = ("udp", "zenoh")
#: a Zenoh locator: ``<protocol>/<host>:<port>`` (tcp/host:7447, udp/..., tls/..., quic/...,
#: ws/...; an IPv6 host in brackets) or ``unixsock-stream/<path>``
_LOCATOR = re.compile(r"^((tcp|udp|tls|quic|ws)/\S+:\d{1,5}|unixsock-stream/\S+)$")


@dataclass(frozen=True)
class TransportConfig:
    """A checked ``[transport]`` table (defaults: UDP)."""

    kind: str = "udp"
    router: str | None = None
    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    prefix: str = "freesn"
    scouting: bool = False
    source: str = field(default="<config>", compare=False)

    def build(self, **udp_options: Any) -> Transport:
        """The :class:`~protocol.transport.Transport` to open (``udp_options`` go to
        :class:`~protocol.transport.UdpTransport`).  ``ConfigError`` naming the extra when
        ``kind = "zenoh"`` and eclipse-zenoh is not installed."""
        if self.kind == "udp":
            return UdpTransport(**udp_options)
        try:
            from protocol.transport_zenoh import ZenohTransport

            return ZenohTransport(
                self.prefix,
                mode=self.mode,
                connect=self.connect,
                listen=self.listen,
                router=self.router,
                scouting=self.scouting,
            )
        except ImportError:
            raise ConfigError(
                f'{self.source}: transport.kind: "zenoh" needs the eclipse-zenoh package: '
                "pip install 'freesn[zenoh]'"
            ) from None

    def describe(self) -> str:
        """One line for the start-up log."""
        if self.kind == "udp":
            return "udp"
        via = f"router {self.router}" if self.router else f"{self.mode} mode"
        return f"zenoh ({via}, prefix {self.prefix})"


def parse_transport(doc: dict[str, Any], src: str) -> TransportConfig:
    """Check the ``[transport]`` table of a parsed config document (absent: UDP)."""
    v = Checker(src)
    t = v.sub(doc, "transport", allowed=TRANSPORT_KEYS)
    kind = v.string(t.get("kind", "udp"), "transport.kind", choices=KINDS)
    zenoh_keys = sorted(set(t) - {"kind"})
    if kind == "udp" and zenoh_keys:
        raise v.err(
            f"transport.{zenoh_keys[0]}",
            'a Zenoh option: set transport.kind = "zenoh" (or remove it for UDP)',
        )
    router = v.optional_string(t.get("router"), "transport.router")
    if router is not None:
        _locator(v, router, "transport.router")
    mode = v.string(t.get("mode", "client" if router else "peer"), "transport.mode")
    if mode not in ("peer", "client"):
        raise v.err("transport.mode", f"must be 'peer' or 'client', got {mode!r}")
    if router is not None and mode != "client":
        raise v.err("transport.mode", "a router is reached in client mode: remove mode")
    connect = _locators(v, t.get("connect", []), "transport.connect")
    listen = _locators(v, t.get("listen", []), "transport.listen")
    if mode == "client" and listen:
        raise v.err("transport.listen", "only a peer listens: remove it, or use mode = 'peer'")
    if mode == "client" and not (router or connect):
        raise v.err("transport.router", 'client mode needs a router ("tcp/host:7447")')
    prefix = v.string(t.get("prefix", "freesn"), "transport.prefix")
    if not prefix or any(c in prefix for c in "*$#? "):
        raise v.err("transport.prefix", f"{prefix!r}: a plain key expression is needed")
    scouting = v.boolean(t.get("scouting", False), "transport.scouting")
    return TransportConfig(kind, router, mode, connect, listen, prefix, scouting, src)


def _locator(v: Checker, s: str, path: str) -> str:
    if not _LOCATOR.match(s):
        raise v.err(path, f'{s!r} is not a Zenoh locator like "tcp/192.168.1.10:7447"')
    return s


def _locators(v: Checker, x: Any, path: str) -> tuple[str, ...]:
    if not isinstance(x, list):
        raise v.err(path, f"must be a list of locators, got {x!r}")
    return tuple(_locator(v, v.string(s, f"{path}[{i}]"), f"{path}[{i}]") for i, s in enumerate(x))


def add_transport_arguments(p: argparse.ArgumentParser) -> None:
    """``--transport`` and ``--router`` (they override the config's ``[transport]``)."""
    g = p.add_argument_group("transport (overrides the config's [transport])")
    g.add_argument("--transport", choices=KINDS, help="carrier of the datagrams (SPEC 1.1)")
    g.add_argument(
        "--router",
        metavar="LOCATOR",
        help='Zenoh router, e.g. "tcp/192.168.1.10:7447" (implies --transport zenoh)',
    )


def with_arguments(base: TransportConfig, args: argparse.Namespace) -> TransportConfig:
    """``base`` (the config's ``[transport]``) with ``--transport`` / ``--router`` applied and
    checked again (``ConfigError`` naming the options)."""
    kind, router = getattr(args, "transport", None), getattr(args, "router", None)
    if kind is None and router is None:
        return base
    if router is not None and kind == "udp":
        raise ConfigError("--router: a Zenoh router needs --transport zenoh")
    if kind == "udp":
        return TransportConfig(source=base.source)
    t: dict[str, Any] = {"kind": "zenoh", "prefix": base.prefix, "scouting": base.scouting}
    if router is not None:
        t["router"] = router
        t["connect"] = list(base.connect)
    elif base.kind == "zenoh":
        t.update(mode=base.mode, connect=list(base.connect), listen=list(base.listen))
        if base.router is not None:
            t["router"] = base.router
    return parse_transport({"transport": t}, f"{base.source} with --transport/--router")
