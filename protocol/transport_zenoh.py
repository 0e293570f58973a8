"""Eclipse Zenoh transport: the signed datagrams as Zenoh payloads (SPEC.md section 1.1).

Optional (``pip install freesn[zenoh]``, i.e. ``eclipse-zenoh>=1.0``).  Nothing of the protocol
changes: every payload is one whole signed datagram (header, msgpack, HMAC tag), verified by the
receiving link exactly as over UDP; Zenoh only carries it.

Addressing is by module id, from the datagram's own header: a datagram for module ``dst`` is
put on the key expression ``{prefix}/{dst:04x}`` (the packed id, SPEC.md section 3), and every
endpoint subscribes to its own module's key.  A received datagram's address is
``("zenoh", src)`` with ``src`` the packed sender id from its header -- unauthenticated like a
UDP source address, and like one used by the link only after the tag verified.  So the
addresses an agent or the coordinator keeps (its configured coordinator address, the peer table)
are not used for routing: any value works, and a module reachable through the Zenoh network is
reached wherever it is.

Sessions: one Zenoh session per :class:`ZenohTransport` object, opened by the first endpoint and
closed with the last (every agent of a process may share one).  ``mode="peer"`` with
``listen``/``connect`` locators (e.g. ``tcp/127.0.0.1:7447``) works without a router (peers
reach the peers they connect to, and those that gossip tells them about); ``mode="client"``
with ``connect=["tcp/router-host:7447"]`` goes through a Zenoh router (``zenohd``), the setup
for a swarm over several networks or a coordinator elsewhere.  Multicast scouting is off
unless ``scouting=True``.

Zenoh delivers samples on its own threads; they are handed to the event loop in batches
(one ``call_soon_threadsafe`` per burst).  Puts use Zenoh's ``CongestionControl.DROP``: a
datagram that cannot be queued is dropped, as a full UDP socket buffer would (the link
tolerates loss).  Datagrams put before the peers' subscriptions reached each other are lost,
again like UDP to a port nobody listens on yet.
"""

from __future__ import annotations

import asyncio
import collections
import errno
import json
import socket
import threading
from collections.abc import Sequence
from typing import Any

from .ids import ModuleId
from .linkstate import Addr
from .transport import DatagramTransport

zenoh: Any
try:  # optional extra
    import zenoh
except ImportError:  # pragma: no cover - exercised where the package is missing
    zenoh = None

__all__ = ["ZenohTransport", "available", "key_for", "loopback_transports"]

#: offsets of the packed source / destination ids in a datagram header (protocol.codec.HEADER)
_SRC, _DST = slice(6, 8), slice(8, 10)


def available() -> bool:
    """Whether ``eclipse-zenoh`` is installed."""
    return zenoh is not None


def key_for(prefix: str, packed: int) -> str:
    """The key expression of the module with packed id ``packed``."""
    return f"{prefix}/{packed:04x}"


class ZenohTransport:
    """Opens endpoints on one shared Zenoh session (see the module docstring).

    ``prefix``: the swarm's key space (distinct swarms on one Zenoh network use distinct
    prefixes); ``mode``: ``"peer"`` or ``"client"``; ``connect`` / ``listen``: Zenoh locators;
    ``router``: shorthand for ``mode="client", connect=[router]``."""

    name = "zenoh"
    by_id = True

    def __init__(
        self,
        prefix: str = "freesn",
        *,
        mode: str = "peer",
        connect: Sequence[str] = (),
        listen: Sequence[str] = (),
        router: str | None = None,
        scouting: bool = False,
    ) -> None:
        if zenoh is None:
            raise ImportError(
                "the zenoh transport needs the eclipse-zenoh package: pip install 'freesn[zenoh]'"
            )
        if router is not None:
            mode, connect = "client", [router, *connect]
        if mode not in ("peer", "client"):
            raise ValueError(f"zenoh mode {mode!r}: expected 'peer' or 'client'")
        if not prefix or any(c in prefix for c in "*$#?"):
            raise ValueError(f"zenoh prefix {prefix!r}: a plain key expression is needed")
        self.prefix = prefix.rstrip("/")
        self.mode = mode
        self.connect = list(connect)
        self.listen = list(listen)
        self.scouting = scouting
        self._session: Any = None
        self._users = 0
        self._lock = threading.Lock()

    def config(self) -> Any:
        """The :class:`zenoh.Config` of the session."""
        c = zenoh.Config()
        c.insert_json5("mode", json.dumps(self.mode))
        c.insert_json5("scouting/multicast/enabled", json.dumps(self.scouting))
        c.insert_json5("connect/endpoints", json.dumps(self.connect))
        if self.mode == "peer":
            c.insert_json5("listen/endpoints", json.dumps(self.listen))
        return c

    def _acquire(self) -> Any:
        """The shared session (opened by the first user); ``ConnectionError`` naming the
        locators when Zenoh cannot open it (a router that does not answer, say)."""
        with self._lock:
            if self._session is None:
                try:
                    self._session = zenoh.open(self.config())
                except Exception as exc:  # zenoh.ZError
                    where = ", ".join(self.connect or self.listen) or "no locators"
                    text = str(exc).split("  at ")[0].rstrip(". ")
                    raise ConnectionError(
                        errno.ECONNREFUSED,
                        f"cannot open the Zenoh session ({self.mode} mode, {where}): {text}",
                    ) from None
            self._users += 1
            return self._session

    def _release(self) -> None:
        with self._lock:
            self._users -= 1
            if self._users == 0 and self._session is not None:
                s, self._session = self._session, None
                s.close()

    async def open(
        self, protocol: asyncio.DatagramProtocol, local_addr: Addr, me: ModuleId
    ) -> DatagramTransport:
        """Subscribe to ``me``'s key; ``local_addr`` is not used (addressing is by id)."""
        loop = asyncio.get_running_loop()
        session = await loop.run_in_executor(None, self._acquire)
        tr = _ZenohDatagramTransport(self, session, protocol, loop, me)
        protocol.connection_made(tr)  # type: ignore[arg-type]
        return tr


class _ZenohDatagramTransport:
    """One endpoint's side: a subscriber on its own key, puts on the receivers' keys."""

    def __init__(
        self,
        owner: ZenohTransport,
        session: Any,
        protocol: asyncio.DatagramProtocol,
        loop: asyncio.AbstractEventLoop,
        me: ModuleId,
    ) -> None:
        self.owner = owner
        self.session = session
        self.protocol = protocol
        self.loop = loop
        self.me = me
        self.key = key_for(owner.prefix, me.packed)
        self._closing = False
        self._inbox: collections.deque[bytes] = collections.deque()
        self._scheduled = False
        self._drop = zenoh.CongestionControl.DROP
        self._subscriber = session.declare_subscriber(self.key, self._on_sample)

    # ------------------------------------------------------------ receive (Zenoh threads)
    def _on_sample(self, sample: Any) -> None:
        self._inbox.append(sample.payload.to_bytes())
        if not self._scheduled:
            self._scheduled = True
            try:
                self.loop.call_soon_threadsafe(self._drain)
            except RuntimeError:  # the loop is closed: nobody to deliver to
                self._scheduled = False

    def _drain(self) -> None:
        self._scheduled = False
        inbox, proto = self._inbox, self.protocol
        while inbox and not self._closing:
            data = inbox.popleft()
            src = int.from_bytes(data[_SRC], "big") if len(data) >= 10 else -1
            proto.datagram_received(data, ("zenoh", src))

    # ------------------------------------------------------------ DatagramTransport
    def sendto(self, data: bytes, addr: Addr | None = None) -> None:
        if self._closing:
            return
        if len(data) < 10:
            self.protocol.error_received(ValueError("datagram shorter than a header"))
            return
        dst = int.from_bytes(data[_DST], "big")
        try:
            self.session.put(
                key_for(self.owner.prefix, dst), bytes(data), congestion_control=self._drop
            )
        except Exception as exc:  # zenoh.ZError: session closed, ...
            self.protocol.error_received(exc if isinstance(exc, OSError) else OSError(str(exc)))

    def is_closing(self) -> bool:
        return self._closing

    def close(self) -> None:
        if self._closing:
            return
        self._closing = True
        try:
            self._subscriber.undeclare()
        finally:
            self.owner._release()
            self.loop.call_soon(self.protocol.connection_lost, None)

    def get_extra_info(self, name: str, default: Any = None) -> Any:
        if name == "sockname":
            return ("zenoh", self.me.packed)
        if name == "key_expr":
            return self.key
        return default


def _free_port(host: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port: int = s.getsockname()[1]
        return port


def loopback_transports(n: int, prefix: str, host: str = "127.0.0.1") -> list[ZenohTransport]:
    """``n`` peer-mode transports on ``host`` with no router (tests, one machine): each listens
    on a free TCP port, every one after the first connects to the first (gossip introduces the
    others), multicast scouting off -- so nothing outside the process reaches them."""
    ports = [_free_port(host) for _ in range(n)]
    first = f"tcp/{host}:{ports[0]}"
    return [
        ZenohTransport(
            prefix,
            mode="peer",
            listen=[f"tcp/{host}:{p}"],
            connect=[] if k == 0 else [first],
        )
        for k, p in enumerate(ports)
    ]
