"""Module registry with liveness: a module is alive while authentic datagrams keep arriving.

Every accepted datagram refreshes its sender; a module silent for ``timeout`` s (default 1.5 s =
three 0.5 s heartbeats, the liveness of SPEC.md section 5 and ``LinkConfig.peer_timeout_s``) is
declared dead by :meth:`Registry.expire`, which returns the modules that just died so the daemon
can update the topology (a killed agent is noticed within ``timeout`` + one tick).  A module
that speaks again is alive again (re-integrated).  Its heartbeats' health and link drops are
kept for ``freesn status``.

Silence is judged on the clock of the arrivals read, not on the wall: while the coordinator is
itself behind its socket by ``lag`` s (datagrams waiting unread, measured by the transport:
:meth:`protocol.transport.UdpTransport.receive_lag`), :meth:`Registry.expire` compares against
``now - lag``, so a module whose datagrams wait unread is not declared dead, and an overloaded
coordinator does not start detaching and re-identifying a swarm that is fine (the cascade of
issue 16).  A module that really went silent is still noticed: ``timeout`` after its last
datagram, on that clock.  With ``lag`` 0 (the default, and every sans-IO test) the rule is the
plain timeout.
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol import messages as pm


@dataclass
class ModuleEntry:
    module: pm.ModuleId
    first_seen: float
    last_seen: float
    alive: bool = True
    epoch: int = 0
    status: pm.HealthStatus = pm.HealthStatus.STARTING
    faults: int = 0
    errors: int = 0
    deaths: int = 0
    detail: str = ""
    #: its link drops by reason, from its last heartbeat
    drops: tuple[int, ...] = ()
    loop_hz: float = 0.0


#: the liveness timeout of SPEC.md section 5 (three 0.5 s heartbeat periods)
LIVENESS_S = 1.5


class Registry:
    def __init__(self, timeout: float = LIVENESS_S) -> None:
        if not timeout > 0:
            raise ValueError("timeout must be > 0")
        self.timeout = timeout
        self.modules: dict[pm.ModuleId, ModuleEntry] = {}

    def seen(self, now: float, module: pm.ModuleId, epoch: int = 0) -> bool:
        """Refresh ``module``; True when it is new or comes back from the dead."""
        e = self.modules.get(module)
        if e is None:
            self.modules[module] = ModuleEntry(module, now, now, epoch=epoch)
            return True
        e.last_seen = now
        if e.alive and (not epoch or epoch == e.epoch):
            return False  # the common case: alive, same epoch
        back = not e.alive or (epoch and e.epoch and epoch != e.epoch)
        e.epoch = epoch or e.epoch
        e.alive = True
        return bool(back)

    def health(self, module: pm.ModuleId, h: pm.Health, drops: tuple[int, ...] = ()) -> None:
        e = self.modules.get(module)
        if e is not None:
            e.status, e.faults, e.errors, e.detail = h.status, h.faults, h.errors, h.detail
            e.loop_hz = h.loop_hz
            e.drops = drops

    def expire(self, now: float, lag: float = 0.0) -> list[pm.ModuleId]:
        """Declare dead (and return) the alive modules silent for more than :attr:`timeout` s
        at ``now - lag`` (``lag``: how far the caller is behind its socket, s; see above)."""
        at = now - max(0.0, lag)
        dead = []
        for e in self.modules.values():
            if e.alive and at - e.last_seen > self.timeout:
                e.alive = False
                e.deaths += 1
                dead.append(e.module)
        return dead

    def alive(self, kind: pm.ModuleKind | None = None) -> list[pm.ModuleId]:
        return sorted(
            m for m, e in self.modules.items() if e.alive and (kind is None or m.kind == kind)
        )

    def is_alive(self, module: pm.ModuleId) -> bool:
        e = self.modules.get(module)
        return e is not None and e.alive

    def states(self, now: float) -> list[pm.ModuleState]:
        return [
            pm.ModuleState(
                e.module,
                e.alive,
                max(0.0, now - e.last_seen),
                e.status,
                e.faults,
                e.epoch,
                min(sum(e.drops), 0xFFFF_FFFF),
                e.loop_hz,
                e.errors,
                e.detail,
                tuple(min(d, 0xFFFF_FFFF) for d in e.drops),
            )
            for e in sorted(self.modules.values(), key=lambda e: e.module)
        ]
