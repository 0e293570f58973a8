"""A module's health as its agent reports it in every heartbeat (protocol ``Health``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from protocol import messages as pm


@dataclass
class ModuleHealth:
    """Error counters and recent fault details of one agent (node or strut)."""

    errors: int = 0
    faults: int = 0  # pm.Fault bits seen since the last heartbeat
    details: list[str] = field(default_factory=list)

    def fault(self, bit: pm.Fault, detail: str) -> None:
        """Record one error: its fault bit, the count, and the last five details."""
        self.faults |= int(bit)
        self.errors += 1
        self.details = [*self.details[-4:], detail[:90]]

    def heartbeat(self, uptime_s: float, loop_hz: float) -> pm.Heartbeat:
        """The heartbeat for this period (DEGRADED if any fault since the last one); clears the
        period's fault bits."""
        hb = pm.Heartbeat(
            max(0.0, uptime_s),
            pm.Health(
                pm.HealthStatus.DEGRADED if self.faults else pm.HealthStatus.OK,
                self.faults,
                loop_hz,
                None,
                min(self.errors, 2**32 - 1),
                "; ".join(self.details)[-96:],
            ),
        )
        self.faults = 0
        return hb
