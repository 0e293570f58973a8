"""systemd ``sd_notify`` without libsystemd (the protocol of sd_notify(3), as in systemd's own
dependency-free example): one AF_UNIX datagram per state change to ``$NOTIFY_SOCKET``; a leading
``@`` names a Linux abstract socket.  ``READY=1`` once the service's socket is bound,
``WATCHDOG=1`` every half ``$WATCHDOG_USEC`` while the loops are alive, ``STOPPING=1`` on the way
out.  Without ``$NOTIFY_SOCKET`` (not started by systemd) every call is a cheap no-op.
"""

from __future__ import annotations

import os
import socket


class Notifier:
    """Sends notifications to the service manager; never raises on a send error (counted)."""

    def __init__(self, address: str | None = None, watchdog_usec: int | None = None) -> None:
        env = os.environ
        self.address = address if address is not None else env.get("NOTIFY_SOCKET") or None
        if watchdog_usec is None:
            w = env.get("WATCHDOG_USEC")
            pid = env.get("WATCHDOG_PID")
            ok_pid = pid is None or pid == str(os.getpid())
            watchdog_usec = int(w) if w and w.isdigit() and ok_pid else 0
        self.watchdog_usec = watchdog_usec
        self.errors = 0
        self.sent = 0
        self._sock: socket.socket | None = None

    @property
    def enabled(self) -> bool:
        return self.address is not None

    @property
    def watchdog_interval(self) -> float | None:
        """Seconds between ``WATCHDOG=1`` pings (half of ``WATCHDOG_USEC``), or ``None``."""
        return self.watchdog_usec / 2e6 if self.watchdog_usec > 0 else None

    def _target(self) -> str | bytes:
        assert self.address is not None
        if self.address.startswith("@"):
            return b"\0" + self.address[1:].encode()
        return self.address

    def notify(self, state: str) -> bool:
        """Send ``state`` (e.g. ``"READY=1\\nSTATUS=bound"``); True if it was sent."""
        if self.address is None:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                # never block the event loop: a manager that does not read (queue full) costs a
                # counted error, not a stalled agent
                self._sock.setblocking(False)
            self._sock.sendto(state.encode(), self._target())
        except OSError:
            self.errors += 1
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
