"""What carries the signed datagrams of an :class:`~protocol.aio.Endpoint` (SPEC.md 1.1).

The link (:mod:`protocol.link`) produces and consumes whole datagrams ``(bytes, addr)`` and
treats an address as an opaque hashable value; the endpoint hands them to a *datagram
transport*.  A :class:`Transport` opens one for an endpoint:

* :class:`UdpTransport` (the default): one UDP socket bound at ``local_addr``, addresses are
  ``(host, port)``; the socket's receive buffer is raised to ``rcvbuf`` bytes (a coordinator
  receiving 20 k datagrams/s from 1,000 modules must ride out a fusion tick of tens of ms without
  the kernel dropping: the Linux default of 208 KiB holds ~270 datagrams).  It measures how far
  its receiver is behind the socket (:meth:`UdpTransport.receive_lag`) and, with ``shed=True``,
  queues what it reads in a :class:`protocol.backlog.Backlog` that sheds superseded reports
  while the receiver is behind (see the class);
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
import fcntl
import socket
import struct
import time
from typing import Any, Protocol, runtime_checkable

from .backlog import Backlog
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

Datagram = tuple[bytes, Addr]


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
    the socket is writable.  Raises ``OSError`` if ``local_addr`` cannot be bound.

    **Behind its socket.**  :meth:`receive_lag` says how far the receiver is behind: ``now``
    minus the time up to which every arrival has been handed to it (or superseded, below).
    The socket's part of that clock is the kernel arrival stamp of the newest datagram read
    while datagrams were left in the socket (``SIOCGSTAMP``, one ``ioctl`` per read; where that
    is not available, the time the socket was last found empty), or the time of the last read
    or check that found the socket empty.  While the kernel drops datagrams at the full socket
    (``SO_MEMINFO``; counted in ``kernel_drops``) the clock does not advance: silence proves
    nothing about a module whose datagrams may have been among those lost; once a read loses
    nothing, the episode's length stays in the lag for ``loss_hold_s`` s (every live module
    speaks again meanwhile).  A receiver judges
    liveness on that clock (``now - lag``), so a module whose datagrams wait unread or were lost
    at its own full socket is not timed out; a module that really went silent is declared dead
    once the receiver has caught up.

    With ``shed`` (the coordinator's daemon), a readiness event reads the socket empty (up to
    ``shed_batch`` datagrams: reading is cheap, handling is not, so a burst is not dropped at
    random by the kernel), or, while datagrams are already waiting, up to four batches (so
    reading never takes the CPU that handling needs).  What a read finds when caught up (the
    socket emptied, at most ``batch`` datagrams, nothing waiting) is handed on at once, as
    without ``shed``; anything more goes into a :class:`~protocol.backlog.Backlog`, which
    keeps every command, ack, Hello and query but only the newest report and heartbeat of each
    module; it is handed on ``batch`` datagrams per turn of the event loop, so timers (the
    coordinator's tick: fusion, identification) run between batches however far behind the
    receiver is.  Counted: ``shed_dropped``, ``backlog_peak``."""

    name = "udp"
    by_id = False

    def __init__(
        self,
        rcvbuf: int | None = DEFAULT_RCVBUF,
        batch: int = 256,
        max_queued: int = 4096,
        *,
        shed: bool = False,
        shed_batch: int = 4096,
        loss_hold_s: float = 3.0,
    ) -> None:
        if batch < 1 or max_queued < 1 or shed_batch < batch:
            raise ValueError("UdpTransport: batch and max_queued must be >= 1, shed_batch >= batch")
        self.rcvbuf = rcvbuf
        self.batch = batch
        self.max_queued = max_queued
        self.shed = shed
        self.shed_batch = shed_batch
        self.loss_hold_s = loss_hold_s
        #: the socket side opened last (what :meth:`receive_lag` and :meth:`counters` read)
        self.opened: _UdpDatagramTransport | None = None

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
        tr = _UdpDatagramTransport(
            sock, protocol, loop, self.batch, self.max_queued, self.shed, self.shed_batch
        )
        tr.loss_hold_s = self.loss_hold_s
        self.opened = tr
        protocol.connection_made(tr)  # type: ignore[arg-type]
        loop.add_reader(sock.fileno(), tr._on_readable)
        return tr

    def receive_lag(self, now: float) -> float:
        """How far (s, >= 0) the reader of the socket opened last is behind it at ``now`` (the
        loop's clock): 0 when caught up or not open (see the class)."""
        return 0.0 if self.opened is None else self.opened.receive_lag(now)


#: the largest datagram read (anything over MAX_DATAGRAM is refused by the link as oversized)
_RECV_SIZE = 4096
#: ioctl: the kernel arrival time of the last datagram read (struct timeval, CLOCK_REALTIME)
_SIOCGSTAMP = 0x8906
_TIMEVAL = struct.Struct("@qq")


class _UdpDatagramTransport:
    """The socket side of :class:`UdpTransport` (the calls of the module docstring)."""

    def __init__(
        self,
        sock: socket.socket,
        protocol: asyncio.DatagramProtocol,
        loop: asyncio.AbstractEventLoop,
        batch: int,
        max_queued: int,
        shed: bool = False,
        shed_batch: int = 4096,
    ) -> None:
        self.sock = sock
        self.protocol = protocol
        self.loop = loop
        self.batch = batch
        self.max_queued = max_queued
        self.shed = shed
        self.shed_batch = shed_batch
        self._closing = False
        self._queue: collections.deque[tuple[bytes, Addr | None]] = collections.deque()
        self._extra = {"socket": sock, "sockname": sock.getsockname()}
        #: datagrams dropped because the send queue was full
        self.send_dropped = 0
        #: reads that ended with the socket still holding datagrams
        self.backlogged_reads = 0
        #: the socket clock (loop time up to which every arrival has been read) and whether the
        #: last read left datagrams in the socket
        self._clock = loop.time()
        self._behind = False
        self._stamps = _enable_stamps(sock)
        #: datagrams the kernel dropped at this socket (full buffer) since it was opened
        #: (``None`` where ``SO_MEMINFO`` is not available)
        self.kernel_drops: int | None = None
        self._drops0 = _kernel_drops(sock)
        #: after an episode of losses: its length is held as a lag for this long (s), until
        #: every live module has spoken again since
        self.loss_hold_s = 3.0
        self._lossy_from: float | None = None  # the clock when losses began
        self._hold: tuple[float, float] = (0.0, -1.0)  # (lag, until)
        self.backlog: Backlog | None = Backlog() if shed else None
        self.backlog_peak = 0
        self._delivering = False

    @property
    def shed_dropped(self) -> int:
        """Datagrams read and never handed on (superseded, or over the backlog's bound)."""
        b = self.backlog
        return 0 if b is None else b.shed + b.dropped

    def _on_readable(self) -> None:
        recv = self.sock.recvfrom
        got: list[Datagram] = []
        empty = False
        b = self.backlog
        # behind (datagrams already waiting): read at most four batches per batch handed on,
        # so reading never takes the CPU that handling needs (the kernel drops the excess,
        # at random); caught up: read everything, to ride out a burst
        limit = self.batch if b is None else (4 * self.batch if b else self.shed_batch)
        lo = self._clock
        while len(got) < limit:
            if self._closing:
                return
            try:
                got.append(recv(_RECV_SIZE))
            except (BlockingIOError, InterruptedError):
                empty = True
                break
            except OSError as exc:  # e.g. an ICMP error reported on the socket
                self.protocol.error_received(exc)
                break
        now = self.loop.time()
        # datagrams lost at a full socket since the last look: silence proves nothing past
        # the clock as it stands, so it does not advance until a read loses nothing
        lost = self._lost(now)
        if empty or not got:
            self._behind = False
            if not lost:
                self._clock = now
        else:
            self.backlogged_reads += 1
            self._behind = True
            stamp = _arrival(self.sock, now) if self._stamps else None
            if stamp is not None and not lost:
                self._clock = max(self._clock, stamp)
        if b is None or (empty and not b and len(got) <= self.batch):
            # caught up (the socket read empty, nothing waiting): hand on at once, shed nothing
            handle = self.protocol.datagram_received
            for data, addr in got:
                if self._closing:
                    return
                handle(data, addr)
            return
        b.add(got, lo)
        self.backlog_peak = max(self.backlog_peak, len(b))
        if not self._delivering:
            self._delivering = True
            self.loop.call_soon(self._deliver)

    def _deliver(self) -> None:
        """Hand on one batch of the backlog; again at the next turn of the loop while any is
        left (timers and other callbacks run in between)."""
        b = self.backlog
        if b is None or self._closing:
            self._delivering = False
            return
        handle = self.protocol.datagram_received
        for data, addr in b.take(self.batch):
            if self._closing:
                break
            handle(data, addr)
        if len(b) and not self._closing:
            self.loop.call_soon(self._deliver)
        else:
            self._delivering = False

    def _lost(self, now: float) -> bool:
        """Whether the kernel dropped datagrams at this socket since the last call.  The first
        call without losses after an episode of them holds the episode's length as a lag for
        :attr:`loss_hold_s` s: a module whose datagrams were lost is judged as if that time had
        not passed, until it has had time to speak again."""
        if self._drops0 is None:
            return False
        d = _kernel_drops(self.sock)
        if d is None:
            return False
        before = self.kernel_drops or 0
        self.kernel_drops = d - self._drops0
        if self.kernel_drops > before:
            if self._lossy_from is None:
                self._lossy_from = self._clock
            return True
        if self._lossy_from is not None:
            self._hold = (max(0.0, now - self._lossy_from), now + self.loss_hold_s)
            self._lossy_from = None
        return False

    def receive_lag(self, now: float) -> float:
        if not self._behind and not self._closing:
            # caught up at the last read: still empty now?  (one non-blocking peek)
            try:
                self.sock.recv(1, socket.MSG_PEEK)
            except (BlockingIOError, InterruptedError):
                if not self._lost(now):
                    self._clock = now
            except OSError:
                pass
        clock = self._clock
        waiting = None if self.backlog is None else self.backlog.clock
        if waiting is not None:
            clock = min(clock, waiting)
        held, until = self._hold
        return max(0.0, now - clock, held if now < until else 0.0)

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


def _enable_stamps(sock: socket.socket) -> bool:
    """Turn on the kernel's receive time stamps (the first ``SIOCGSTAMP`` does, answering
    ``ENOENT`` as nothing was read yet); False where the ioctl does not exist."""
    try:
        fcntl.ioctl(sock.fileno(), _SIOCGSTAMP, bytes(_TIMEVAL.size))
    except OSError as exc:
        return exc.errno == 2  # ENOENT: enabled, nothing read yet
    return True


#: getsockopt(SOL_SOCKET, SO_MEMINFO) (Linux): nine u32, the last SK_MEMINFO_DROPS
_SO_MEMINFO = getattr(socket, "SO_MEMINFO", 55)
_MEMINFO = struct.Struct("9I")


def _kernel_drops(sock: socket.socket) -> int | None:
    """The kernel's count of datagrams dropped at ``sock`` (``None`` where not available)."""
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, _SO_MEMINFO, _MEMINFO.size)
    except OSError:
        return None
    if len(raw) < _MEMINFO.size:
        return None
    return int(_MEMINFO.unpack_from(raw)[8])


def _arrival(sock: socket.socket, now: float) -> float | None:
    """The kernel arrival time of the last datagram read, on the loop's clock (``now`` is that
    clock's reading; the wall-clock stamp is shifted by the wall-minus-monotonic offset)."""
    try:
        sec, usec = _TIMEVAL.unpack(fcntl.ioctl(sock.fileno(), _SIOCGSTAMP, bytes(_TIMEVAL.size)))
    except OSError:
        return None
    return float(min(now, sec + 1e-6 * usec - (time.time() - now)))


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
