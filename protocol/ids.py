"""Identifiers on the wire: module ids (SPEC.md section 3) and a strut's connector side.

Defined here, at the bottom of the protocol, so the wire format depends on nothing else in the
runtime; ``freesn_agent.ids`` re-exports :class:`Side` for the agents, the coordinator and the
simulator.  ``node_id`` / ``strut_id`` in the names table of docs/ARCHITECTURE.md are the ``num``
of a NODE / STRUT :class:`ModuleId`.
"""

from __future__ import annotations

import enum
import functools
from dataclasses import dataclass, field

from .errors import InvalidField

__all__ = ["ALL", "NUM_MAX", "ModuleId", "ModuleKind", "Side"]


class Side(enum.IntEnum):
    """A strut's connector: ``LOWER`` (vehicle V^n, parallel to S_j) or ``UPPER`` (V^u, y and z
    flipped).  The strut z axis points from the lower connector's node towards the upper's."""

    LOWER = 0
    UPPER = 1

    @property
    def other(self) -> Side:
        return Side.UPPER if self is Side.LOWER else Side.LOWER

    @property
    def z_sign(self) -> float:
        """``N z_S = z_sign · N p`` for the array on this side (Sec. IV-A): +1 lower, −1 upper."""
        return 1.0 if self is Side.LOWER else -1.0


class ModuleKind(enum.IntEnum):
    """What a module is: the high 4 bits of a packed module id."""

    NODE = 0
    STRUT = 1
    COORDINATOR = 2
    CLIENT = 3  # a status client such as ``freesn status``
    ANY = 15  # only in destinations, with ``num == ALL``: every module


#: largest module number; ``ALL`` addresses every module of a kind (destinations only)
NUM_MAX = 0xFFE
ALL = 0xFFF
_KINDS = {int(k): k for k in ModuleKind}


@dataclass(frozen=True, slots=True, order=True)
class ModuleId:
    """A module identifier: ``kind`` and a small number ``num`` (0..4094, or ``ALL`` = 4095 for
    a destination meaning every module of that kind).  On the wire: ``kind << 12 | num`` (u16).
    """

    kind: ModuleKind
    num: int
    #: ``kind << 12 | num``, the u16 on the wire (computed once)
    packed: int = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        kind = _KINDS.get(self.kind) if type(self.kind) is not ModuleKind else self.kind
        if kind is None:
            raise InvalidField(f"ModuleId.kind: {self.kind!r} is not a ModuleKind")
        object.__setattr__(self, "kind", kind)
        if type(self.num) is not int or not 0 <= self.num <= ALL:
            raise InvalidField(f"ModuleId.num: {self.num!r} not an int in 0..{ALL}")
        if kind is ModuleKind.ANY and self.num != ALL:
            raise InvalidField("ModuleId: kind ANY is only valid with num == ALL")
        object.__setattr__(self, "packed", (int(kind) << 12) | self.num)

    @staticmethod
    @functools.lru_cache(maxsize=8192)
    def from_packed(value: int) -> ModuleId:
        """Decode a packed u16 id; raises :class:`InvalidField`."""
        if type(value) is not int or not 0 <= value <= 0xFFFF:
            raise InvalidField(f"module id {value!r} is not a u16")
        kind = _KINDS.get(value >> 12)
        if kind is None:
            raise InvalidField(f"module id {value:#06x}: unknown kind {value >> 12}")
        return ModuleId(kind, value & 0xFFF)

    @property
    def is_broadcast(self) -> bool:
        return self.num == ALL

    def accepts(self, dst: ModuleId) -> bool:
        """Whether a datagram addressed to ``dst`` is for this module: ``dst`` is this module,
        every module of this kind, or every module."""
        return dst == self or (dst.num == ALL and dst.kind in (self.kind, ModuleKind.ANY))

    @classmethod
    def node(cls, num: int) -> ModuleId:
        return _made(ModuleKind.NODE, num) if cls is ModuleId else cls(ModuleKind.NODE, num)

    @classmethod
    def strut(cls, num: int) -> ModuleId:
        return _made(ModuleKind.STRUT, num) if cls is ModuleId else cls(ModuleKind.STRUT, num)

    @classmethod
    def coordinator(cls, num: int = 0) -> ModuleId:
        return cls(ModuleKind.COORDINATOR, num)

    @classmethod
    def client(cls, num: int) -> ModuleId:
        return cls(ModuleKind.CLIENT, num)

    @classmethod
    def broadcast(cls, kind: ModuleKind = ModuleKind.ANY) -> ModuleId:
        """Destination for every module of ``kind`` (default: every module)."""
        return cls(kind, ALL)

    def __str__(self) -> str:
        return f"{self.kind.name.lower()}:{'all' if self.num == ALL else self.num}"


@functools.lru_cache(maxsize=16384, typed=True)
def _made(kind: ModuleKind, num: int) -> ModuleId:
    """``ModuleId(kind, num)``, made once (ids are immutable; the coordinator names node and strut
    ids per report).  ``typed``: ``True`` or ``1.0`` never stand for the integer 1."""
    return ModuleId(kind, num)
