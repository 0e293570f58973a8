"""Field kinds that hold several values: a fixed pair, a list of integers, one nested record, a
list of records (the scalar kinds and the :class:`~protocol.fields.Field` protocol they follow
are in :mod:`protocol.fields`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Unpack

from .errors import InvalidField
from .fields import Common, Field, UInt
from .validators import check_items, check_seq, check_uint, where

__all__ = ["Nested", "Pair", "Records", "UInts"]


class Pair(Field):
    """A fixed tuple of ``len(labels)`` values of kind ``elem`` (e.g. ``(lower, upper)``)."""

    __slots__ = ("elem", "labels")

    def __init__(
        self,
        elem: Field,
        labels: tuple[str, ...],
        **kw: Unpack[Common],
    ) -> None:
        super().__init__(**kw)
        self.elem, self.labels = elem, labels

    def bind(self, name: str) -> None:
        self.name = name
        self.elem.bind(name)

    def check(self, owner: object, v: Any) -> tuple[Any, ...]:
        if type(v) is tuple and len(v) == len(self.labels):  # decoded arrays: no ABC check
            check = self.elem.check
            return tuple([check(owner, x) for x in v])
        if isinstance(v, str | bytes) or not isinstance(v, Sequence) or len(v) != len(self.labels):
            raise InvalidField(f"{where(owner, self.name)}: expected ({', '.join(self.labels)})")
        return tuple(self.elem.check(owner, x) for x in v)

    def fast(self, v: str, p: str) -> str | None:
        parts = [f"type({v}) is tuple", f"len({v}) == {len(self.labels)}"]
        for i in range(len(self.labels)):
            c = self.elem.fast(f"{v}[{i}]", f"{p}e")
            if c is None:
                return None
            parts.append(f"({c})")
        return " and ".join(parts)

    def bindings(self, p: str) -> dict[str, Any]:
        return {f"{p}k": self.check, **self.elem.bindings(f"{p}e")}

    def wire(self, v: str) -> str | None:
        items = [self.elem.wire(f"{v}[{i}]") for i in range(len(self.labels))]
        if all(x is None for x in items):
            return None
        return "[" + ", ".join(x or f"{v}[{i}]" for i, x in enumerate(items)) + "]"

    def spec_type(self) -> str:
        return "[" + ", ".join([self.elem.spec_type()] * len(self.labels)) + "]"


class UInts(Field):
    """A list of at most ``maxlen`` unsigned ``bits``-bit integers (a tuple in Python), each at
    most ``at_most`` if given."""

    __slots__ = ("at_most", "bits", "maxlen")

    def __init__(
        self, bits: int, maxlen: int, *, at_most: int | None = None, **kw: Unpack[Common]
    ) -> None:
        super().__init__(**kw)
        self.bits, self.maxlen, self.at_most = bits, maxlen, at_most

    def check(self, owner: object, v: Any) -> tuple[int, ...]:
        if v == () and type(v) is tuple:  # the usual value of a list that was added (1.1)
            return v
        t = check_seq(owner, self.name, v)
        if len(t) > self.maxlen:
            raise InvalidField(f"{where(owner, self.name)}: more than {self.maxlen} elements")
        out = tuple(check_uint(owner, self.name, x, self.bits) for x in t)
        if self.at_most is not None and any(x > self.at_most for x in out):
            raise InvalidField(f"{where(owner, self.name)}: elements at most {self.at_most}")
        return out

    def spec_type(self) -> str:
        elem = UInt(self.bits, at_most=self.at_most).spec_type()
        return f"array ≤ {self.maxlen} of {elem}"


class Nested(Field):
    """One nested record (a :class:`~protocol.schema.Record` class), an array on the wire."""

    __slots__ = ("cls",)

    def __init__(self, cls: Any, **kw: Unpack[Common]) -> None:
        super().__init__(**kw)
        self.cls = cls

    def check(self, owner: object, v: Any) -> Any:
        if type(v) is self.cls:
            return v
        if type(v) is not tuple and type(v) is not list:
            raise InvalidField(f"{where(owner, self.name)}: expected {self.cls.__name__}")
        return self.cls.from_wire(v)

    def fast(self, v: str, p: str) -> str:
        return f"type({v}) is {p}R"

    def bindings(self, p: str) -> dict[str, Any]:
        return {f"{p}k": self.check, f"{p}R": self.cls}

    def wire(self, v: str) -> str | None:
        return None if self.cls.WIRE_IS_SELF else f"{v}.to_wire()"

    def spec_type(self) -> str:
        return str(self.cls.__name__)


class Records(Field):
    """A list of at most ``maxlen`` records of class ``cls`` (a tuple in Python).  Elements may
    be given as records or as their wire arrays (tuples/lists)."""

    __slots__ = ("cls", "maxlen", "n")

    def __init__(self, cls: Any, maxlen: int, **kw: Unpack[Common]) -> None:
        super().__init__(**kw)
        self.cls, self.maxlen = cls, maxlen
        self.n = len(cls.WIRE_FIELDS)

    def check(self, owner: object, v: Any) -> tuple[Any, ...]:
        if type(v) is tuple and len(v) <= self.maxlen:
            rcls = self.cls
            for x in v:
                if type(x) is not rcls:
                    break
            else:
                return v
            n = self.n
            out = []
            try:
                for x in v:
                    if type(x) is rcls:
                        out.append(x)
                    elif type(x) is tuple and len(x) == n:  # decoded: exactly the v1 fields
                        out.append(rcls(*x))
                    else:
                        break
                else:
                    return tuple(out)
            except InvalidField:
                raise
            except (TypeError, ValueError, OverflowError) as exc:  # as from_wire would
                raise InvalidField(f"{rcls.__name__}: {exc}") from None
        return check_items(owner, self.name, v, self.cls, self.maxlen)

    def emit(self, v: str, p: str, owner: str) -> list[str]:
        # the decoded case inline (a tuple of exactly-sized tuples, or of records): one loop, no
        # call; anything else through ``check``
        call = f"{v} = {p}k({owner}, {v})"
        return [
            f"if type({v}) is tuple and len({v}) <= {self.maxlen}:",
            "    _l = []",
            f"    for _x in {v}:",
            f"        if type(_x) is tuple and len(_x) == {self.n}:",
            f"            _l.append({p}R(*_x))",
            f"        elif type(_x) is {p}R:",
            "            _l.append(_x)",
            "        else:",
            f"            {call}",
            "            break",
            "    else:",
            f"        {v} = tuple(_l)",
            "else:",
            f"    {call}",
        ]

    def bindings(self, p: str) -> dict[str, Any]:
        return {f"{p}k": self.check, f"{p}R": self.cls}

    def wire(self, v: str) -> str | None:
        return None if self.cls.WIRE_IS_SELF else f"[r.to_wire() for r in {v}]"

    def spec_type(self) -> str:
        return f"array ≤ {self.maxlen} of {self.cls.__name__}"
