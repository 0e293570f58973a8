"""What carries the signed datagrams of an :class:`~protocol.aio.Endpoint` (SPEC.md 1.1).

The link (:mod:`protocol.link`) produces and consumes whole datagrams ``(bytes, addr)`` and
treats an address as an opaque hashable value; the endpoint hands them to a *datagram
transport*.  A :class:`Transport` opens one for an endpoint:

* :class:`UdpTransport` (the default): one UDP socket bound at ``local_addr``, addresses are
  ``(host, port)``; the socket's receive buffer is raised to ``rcvbuf`` bytes (a coordinator
  receiving 20 k datagrams/s from 1,000 modules must ride out a fusion tick of tens of ms without
  the kernel dropping: the Linux default of 208 KiB holds ~270 datagrams);
* :class:`protocol.transport_zenoh.ZenohTransport` (optional, ``pip install freesn[zenoh]``):
  the same datagrams as Eclipse Zenoh payloads, one key expression per module id, through a
  Zenoh router or peer to peer -- for a swarm spread over several networks.

The contract is asyncio's: :meth:`Transport.open` calls ``protocol.connection_made(tr)`` with a
:class:`DatagramTransport` (``sendto``, ``close``, ``is_closing``, ``get_extra_info``) and then
``datagram_received(data, addr)`` for every datagram, ``error_received(exc)`` for transport
errors and ``connection_lost(None)`` after ``close``, all in the event loop's thread.

:func:`transport_from_name` maps a config value (``"udp"`` or ``"zenoh"``) to a transport.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import socket
from typing import Any, Protocol, runtime_checkable

from .ids import ModuleId
from .linkstate import Addr

__all__ = [
    "DEFAULT_RCVBUF",
    "DatagramTransport",
    "Transport",
    "UdpTransport",
    "transport_from_name",
]

#: receive buffer asked for a UDP endpoint (bytes; Linux caps it at ``net.core.rmem_max`` and
#: doubles it for bookkeeping): 2 MiB ≈ 2,700 datagrams of a few hundred bytes
DEFAULT_RCVBUF = 2 << 20


@runtime_checkable
class DatagramTransport(Protocol):
    """What an endpoint writes to (a subset of :class:`asyncio.DatagramTransport`)."""

    def sendto(self, data: bytes, addr: Addr | None = None) -> None: ...

    def close(self) -> None: ...

    def is_closing(self) -> bool: ...

    def get_extra_info(self, name: str, default: Any = None) -> Any: ...


class Transport(Protocol):
    """Opens the datagram transport of one endpoint (see the module docstring)."""

    #: ``"udp"``, ``"zenoh"``: what ``transport =`` in a config names
    name: str
    #: datagrams reach an endpoint by the module id in their header (one endpoint per module
    #: id), not by an address (one endpoint may stand for many modules)
    by_id: bool

    async def open(
        self, protocol: asyncio.DatagramProtocol, local_addr: Addr, me: ModuleId
    ) -> DatagramTransport:
        """Open a transport for module ``me`` at ``local_addr`` delivering to ``protocol``."""
        ...


class UdpTransport:
    """UDP/IP: one non-blocking socket bound at ``local_addr`` (``(host, 0)``: any free port).

    Unlike asyncio's own datagram transport (one ``recvfrom`` per event-loop iteration), every
    readiness event drains up to ``batch`` datagrams, so the per-datagram cost is one
    ``recvfrom`` and the handler, not a turn of the loop; a coordinator takes a 20 k/s stream
    at a fraction of the CPU.  ``sendto`` sends at once; a datagram the kernel cannot take now
    (``EAGAIN``) waits in a bounded queue (``max_queued``; beyond it dropped and counted) until
    the socket is writable.  Raises ``OSError`` if ``local_addr`` cannot be bound."""

    name = "udp"
    by_id = False

    def __init__(
        self, rcvbuf: int | None = DEFAULT_RCVBUF, batch: int = 256, max_queued: int = 4096
    ) -> None:
        if batch < 1 or max_queued < 1:
            raise ValueError("UdpTransport: batch and max_queued must be >= 1")
        self.rcvbuf = rcvbuf
        self.batch = batch
        self.max_queued = max_queued

    async def open(
        self, protocol: asyncio.DatagramProtocol, local_addr: Addr, me: ModuleId
    ) -> DatagramTransport:
        loop = asyncio.get_running_loop()
        infos = await loop.getaddrinfo(
            local_addr[0], local_addr[1], type=socket.SOCK_DGRAM, proto=socket.IPPROTO_UDP
        )
        if not infos:
            raise OSError(f"cannot resolve {local_addr!r}")
        family, kind, proto, _, addr = infos[0]
        sock = socket.socket(family, kind, proto)
        try:
            sock.setblocking(False)
            if self.rcvbuf:
                # best effort: the kernel silently caps it at net.core.rmem_max
                with contextlib.suppress(OSError):
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.rcvbuf)
            sock.bind(addr)
        except BaseException:
            sock.close()
            raise
        tr = _UdpDatagramTransport(sock, protocol, loop, self.batch, self.max_queued)
        protocol.connection_made(tr)  # type: ignore[arg-type]
        loop.add_reader(sock.fileno(), tr._on_readable)
        return tr


#: the largest datagram read (anything over MAX_DATAGRAM is refused by the link as oversized)
_RECV_SIZE = 4096


class _UdpDatagramTransport:
    """The socket side of :class:`UdpTransport` (the calls of the module docstring)."""

    def __init__(
        self,
        sock: socket.socket,
        protocol: asyncio.DatagramProtocol,
        loop: asyncio.AbstractEventLoop,
        batch: int,
        max_queued: int,
    ) -> None:
        self.sock = sock
        self.protocol = protocol
        self.loop = loop
        self.batch = batch
        self.max_queued = max_queued
        self._closing = False
        self._queue: collections.deque[tuple[bytes, Addr | None]] = collections.deque()
        self._extra = {"socket": sock, "sockname": sock.getsockname()}
        #: datagrams dropped because the send queue was full
        self.send_dropped = 0

    def _on_readable(self) -> None:
        recv, handle = self.sock.recvfrom, self.protocol.datagram_received
        for _ in range(self.batch):
            if self._closing:
                return
            try:
                data, addr = recv(_RECV_SIZE)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # e.g. an ICMP error reported on the socket
                self.protocol.error_received(exc)
                return
            handle(data, addr)

    def sendto(self, data: bytes, addr: Addr | None = None) -> None:
        if self._closing:
            return
        if self._queue:  # keep the order behind what is waiting
            self._enqueue(data, addr)
            return
        try:
            self.sock.sendto(data, addr)  # type: ignore[arg-type]
        except (BlockingIOError, InterruptedError):
            self._enqueue(data, addr)
            self.loop.add_writer(self.sock.fileno(), self._on_writable)
        except OSError as exc:  # EHOSTUNREACH, ENETUNREACH, ... reported synchronously
            self.protocol.error_received(exc)

    def _enqueue(self, data: bytes, addr: Addr | None) -> None:
        if len(self._queue) >= self.max_queued:
            self.send_dropped += 1
            return
        self._queue.append((data, addr))

    def _on_writable(self) -> None:
        q = self._queue
        while q:
            data, addr = q[0]
            try:
                self.sock.sendto(data, addr)  # type: ignore[arg-type]
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self.protocol.error_received(exc)
            q.popleft()
        self.loop.remove_writer(self.sock.fileno())

    def is_closing(self) -> bool:
        return self._closing

    def close(self) -> None:
        if self._closing:
            return
        self._closing = True
        fd = self.sock.fileno()
        self.loop.remove_reader(fd)
        self.loop.remove_writer(fd)
        self._queue.clear()
        self.sock.close()
        self.loop.call_soon(self.protocol.connection_lost, None)

    def get_extra_info(self, name: str, default: Any = None) -> Any:
        return self._extra.get(name, default)


def transport_from_name(name: str, **options: Any) -> Transport:
    """The transport a config names: ``"udp"`` (options: ``rcvbuf``) or ``"zenoh"`` (options of
    :class:`~protocol.transport_zenoh.ZenohTransport`; ``ImportError`` naming the extra when the
    package is missing).  ``ValueError`` for any other name."""
    if name == "udp":
        return UdpTransport(**options)
    if name == "zenoh":
        from .transport_zenoh import ZenohTransport

        return ZenohTransport(**options)
    raise ValueError(f"transport {name!r}: expected 'udp' or 'zenoh'")
