"""The swarm's operator: a signed CLIENT endpoint that sends commands to the agents, as a person
at a laptop would (``VehicleTarget``, ``MagnetHeight``, ... — the motions of a scenario that are
commands, :mod:`freesn_sim.swarm.motions`).

Commands are reliable on the link (:class:`protocol.link.Link` re-sends each one with the same
``command_id`` until its ``CommandAck`` arrives); :meth:`Operator.command` returns the command id
and :attr:`Operator.acks` collects the outcome per id.  With ``--loss`` the operator's datagrams
go through the same fault injector as everybody else's.
"""

from __future__ import annotations

import asyncio
import contextlib
from dataclasses import dataclass, replace
from typing import Any

from protocol import messages as pm
from protocol.aio import Endpoint, open_endpoint
from protocol.faults import FaultConfig
from protocol.link import CommandAcked, CommandFailed, Link
from protocol.signing import SwarmKey, wall_clock_epoch


@dataclass(frozen=True)
class Outcome:
    """What became of one command: ``status`` (an AckStatus name, or ``"FAILED"``: no ack after
    the link's retries), the ack's ``detail``, tries and round-trip time (s)."""

    status: str
    detail: str
    tries: int
    rtt_s: float


class Operator:
    """A CLIENT module (``pm.ModuleId.client(num)``) on 127.0.0.1 that commands the agents.

    ``address_of(module)`` gives a module's UDP address (the swarm's address book)."""

    def __init__(
        self,
        key: SwarmKey,
        address_of: Any,
        num: int = 7,
        faults: FaultConfig | None = None,
        transport: Any = None,
    ) -> None:
        self.me = pm.ModuleId.client(num)
        self.key = key
        self.address_of = address_of
        self.faults = faults
        self.transport = transport  # None: UDP (protocol.transport); or a Zenoh transport
        self.endpoint: Endpoint | None = None
        self.acks: dict[int, Outcome] = {}
        self.sent: list[tuple[float, pm.ModuleId, pm.Message]] = []
        self._next = 1
        self._task: asyncio.Task[None] | None = None

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        link = Link(self.me, self.key, wall_clock_epoch(), now=loop.time())
        self.endpoint = await open_endpoint(
            link,
            ("127.0.0.1", 0),
            clock=loop.time,
            faults=self.faults,
            name=str(self.me),
            transport=self.transport,
        )
        self._task = asyncio.create_task(self._pump())

    async def _pump(self) -> None:
        assert self.endpoint is not None
        while True:
            ev = await self.endpoint.recv()
            if isinstance(ev, CommandAcked):
                self.acks[ev.command.command_id] = Outcome(
                    ev.ack.status.name, ev.ack.detail, ev.tries, ev.rtt_s
                )
            elif isinstance(ev, CommandFailed):
                self.acks[ev.command.command_id] = Outcome("FAILED", "no ack", ev.tries, 0.0)

    def command(self, now: float, dst: pm.ModuleId, msg: pm.Command) -> int:
        """Send ``msg`` (its ``command_id`` replaced by a fresh one) to ``dst``; returns the id."""
        assert self.endpoint is not None, "start() first"
        cid = self._next
        self._next += 1
        msg = replace(msg, command_id=cid)
        self.endpoint.send(msg, self.address_of(dst), dst)
        self.sent.append((now, dst, msg))
        return cid

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        if self.endpoint is not None:
            self.endpoint.close()
            await self.endpoint.wait_closed()
