"""The behaviour messages (Fig. 11, library execution): the operator's :class:`Behave` command
and the :class:`BehaviourState` records of a state snapshot.  Declared like every message
(:mod:`protocol.schema`) and re-exported by :mod:`protocol.messages`, which registers them.
"""

from __future__ import annotations

from typing import ClassVar

from .enums import BehaveAction, BehaviourPhase
from .ids import NUM_MAX
from .schema import Command, Record, enum_of, f32, message, record, text, u16, u32, u64, uints
from .validators import MAX_LIST

__all__ = ["Behave", "BehaviourState"]

_COMMAND_ID = "unique per sender and epoch, increasing; 0 = let the link assign one"


@message
class Behave(Command):
    """client -> coordinator: start a library behaviour on the live topology (Fig. 11), or stop
    the running one.  Acked OK once started / stopped, REJECTED with the reason otherwise."""

    TYPE: ClassVar[int] = 0x36
    command_id: int = u32(doc=_COMMAND_ID)
    action: BehaveAction = enum_of(BehaveAction)
    name: str = text(32, default="", doc="the behaviour (START); ignored by STOP")
    mapping: int = u16(
        default=0, doc="which of its mappings onto the topology (the order of the status list)"
    )


@record
class BehaviourState(Record):
    """A library behaviour in a state snapshot: one that matches the live topology (``phase``
    MATCHES, its first mapping), or the running / last run one (the mapping it runs on)."""

    name: str = text(32)
    phase: BehaviourPhase = enum_of(BehaviourPhase)
    step: int = u16(doc="the running / failed / last step (0-based)")
    steps: int = u16(doc="steps of the behaviour (tasks between sync barriers)")
    elapsed_s: float = f32(0.0, unit="s", doc="since the start; 0 for MATCHES")
    mappings: int = u16(default=1, doc="mappings onto the topology (MATCHES)")
    nodes: tuple[int, ...] = uints(
        12, MAX_LIST, at_most=NUM_MAX, default=(), doc="node id of each behaviour node, file order"
    )
    struts: tuple[int, ...] = uints(
        12, MAX_LIST, at_most=NUM_MAX, default=(), doc="strut id of each strut, file order"
    )
    flipped: int = u64(default=0, doc="bit k set: strut k is mounted the other way round")
    detail: str = text(96, default="", doc="progress, or which step failed and why")
