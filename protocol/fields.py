"""Field kinds: one small declarative object per wire type.

A message or record declares each of its fields once, in payload order, as
``name: PythonType = u32(..., doc=..., unit=...)`` (see :mod:`protocol.messages`); the declaration
functions of :mod:`protocol.schema` (``u32``, ``f32``, ``quat``, ``records``, ...) build the kinds
defined here.  The kind knows everything the rest is derived from:

* ``check(owner, value)``: validate and normalise a Python value (the general, slow path),
  raising :class:`~protocol.errors.InvalidField` that names ``Owner.field``;
* ``fast(var, prefix)`` / ``emit(...)``: Python source of the inline test that a value is already
  canonical (the case for a decoded payload and for well-typed local code), compiled into each
  class's constructor by :mod:`protocol.schema`, so the hot path has no per-field dispatch;
* ``wire(var)``: source of the expression turning the stored value into its wire value (``None``:
  the value itself travels, e.g. an ``IntEnum`` packs as its integer);
* ``spec_type()`` / ``spec_meaning()``: the type and meaning columns of the SPEC.md tables.

The general checks (:mod:`protocol.validators`) return their argument itself when it is already
canonical, so decoded values are stored as they come.  Sequences given as lists or numpy arrays
are stored as tuples of Python floats/ints.  All floats travel as float32 (``codec`` packs with
``use_single_float=True``).
"""

from __future__ import annotations

import enum
import math
from typing import Any, TypedDict, Unpack

from .errors import InvalidField
from .ids import ALL, ModuleId, ModuleKind
from .validators import (
    MISSING,
    U8,
    U16,
    U32,
    U64,
    UNIT_NN_HI,
    UNIT_NN_LO,
    check_bool,
    check_enum,
    check_float,
    check_floats,
    check_module_id,
    check_opt_uint,
    check_str,
    check_uint,
    check_unit,
    where,
)

__all__ = [
    "F32",
    "Bool",
    "Common",
    "Enum",
    "Field",
    "Floats",
    "Id",
    "OptUInt",
    "Str",
    "UInt",
    "Unit",
]

# --------------------------------------------------------------------------- SPEC text helpers


def _num(x: float) -> str:
    """A limit as the SPEC writes it: ``3600``, ``0.001``, ``1e6``, ``π``."""
    if abs(x) == math.pi:
        return "π" if x > 0 else "-π"
    short = f"{x:.4g}"
    mant, _, exp = (short if float(short) == x else repr(x)).partition("e")
    return f"{mant}e{int(exp)}" if exp else mant


def _width(bits: int) -> int:
    """The msgpack unsigned type named in the SPEC for a ``bits``-bit value."""
    return next(w for w in (U8, U16, U32, U64) if bits <= w)


def _values(cls: type[enum.Enum]) -> str:
    return ", ".join(f"{m.value} {m.name}" for m in cls)


# --------------------------------------------------------------------------- field kinds


class Common(TypedDict, total=False):
    """What every field declaration may give: a default, its meaning and its unit (SPEC.md);
    ``added``: the field was appended in protocol revision 1.1 (it has a default, may be absent
    on the wire, and encoders omit it while it and every later field hold their defaults)."""

    default: Any
    doc: str
    unit: str
    added: bool


class Field:
    """A declared field: its name (set by the class decorator), default, doc and unit."""

    __slots__ = ("added", "default", "doc", "name", "unit")

    def __init__(self, **kw: Unpack[Common]) -> None:
        self.name = ""
        self.default = kw.get("default", MISSING)
        self.doc = kw.get("doc", "")
        self.unit = kw.get("unit", "")
        self.added = kw.get("added", False)

    def bind(self, name: str) -> None:
        self.name = name

    def check(self, owner: object, v: Any) -> Any:
        """Validate and normalise ``v`` for ``owner`` (an instance or class); the general path."""
        raise NotImplementedError

    def fast(self, v: str, p: str) -> str | None:
        """Source of an expression true iff the value in variable ``v`` is canonical and valid
        (stored as-is); ``None``: always run :meth:`check`.  ``p`` prefixes :meth:`bindings`."""
        return None

    def emit(self, v: str, p: str, owner: str) -> list[str]:
        """Source lines leaving the normalised value of variable ``v`` in ``v``."""
        cond = self.fast(v, p)
        call = f"{v} = {p}k({owner}, {v})"
        return [call] if cond is None else [f"if not ({cond}):", f"    {call}"]

    def bindings(self, p: str) -> dict[str, Any]:
        """Names the generated code uses (all prefixed with ``p``)."""
        return {f"{p}k": self.check}

    def wire(self, v: str) -> str | None:
        """Source of the wire value of the stored value ``v``; ``None``: ``v`` itself."""
        return None

    def spec_type(self) -> str:
        raise NotImplementedError

    def spec_values(self) -> str:
        """Enum values / flag bits, appended to the meaning."""
        return ""

    def spec_meaning(self) -> str:
        extra = self.spec_values()
        text = f"{self.doc}; {extra}" if self.doc and extra else self.doc or extra
        return f"*(1.1, may be absent)* {text}" if self.added else text

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name or '?'}: {self.spec_type()}>"


class UInt(Field):
    """Unsigned integer of ``bits`` bits, at least ``lo`` (and at most ``at_most``)."""

    __slots__ = ("at_most", "bits", "flags", "hi", "lo")

    def __init__(
        self,
        bits: int,
        *,
        lo: int = 0,
        at_most: int | None = None,
        flags: type[enum.IntFlag] | None = None,
        **kw: Unpack[Common],
    ) -> None:
        super().__init__(**kw)
        self.bits, self.lo, self.at_most, self.flags = bits, lo, at_most, flags
        full = (1 << bits) - 1
        self.hi = full if at_most is None else min(full, at_most)

    def check(self, owner: object, v: Any) -> int:
        r = check_uint(owner, self.name, v, self.bits, self.lo)
        if self.at_most is not None and r > self.at_most:
            raise InvalidField(f"{where(owner, self.name)}: at most {self.at_most}")
        return r

    def fast(self, v: str, p: str) -> str:
        return f"type({v}) is int and {self.lo} <= {v} <= {self.hi}"

    def spec_type(self) -> str:
        w = _width(self.bits)
        if self.hi < (1 << w) - 1:
            return f"u{w} {self.lo}..{self.hi}"
        return f"u{w} ≥ {self.lo}" if self.lo else f"u{w}"

    def spec_values(self) -> str:
        if self.flags is None:
            return ""
        return "bits: " + ", ".join(f"{m.value.bit_length() - 1} {m.name}" for m in self.flags)


class OptUInt(Field):
    """Unsigned integer ``0..hi`` or ``None``."""

    __slots__ = ("hi",)

    def __init__(self, hi: int, **kw: Unpack[Common]) -> None:
        super().__init__(**kw)
        self.hi = hi

    def check(self, owner: object, v: Any) -> int | None:
        return check_opt_uint(owner, self.name, v, self.hi)

    def fast(self, v: str, p: str) -> str:
        return f"{v} is None or (type({v}) is int and 0 <= {v} <= {self.hi})"

    def spec_type(self) -> str:
        w = _width(self.hi.bit_length())
        return f"u{w}? ≤ {self.hi}" if self.hi < (1 << w) - 1 else f"u{w}?"


class F32(Field):
    """A float (float32 on the wire) in ``[lo, hi]``; ``optional``: or ``None``.  NaN is
    refused; a bound rounded to float32 on the way is still in range."""

    __slots__ = ("hi", "lo", "optional")

    def __init__(
        self,
        lo: float = -math.inf,
        hi: float = math.inf,
        *,
        optional: bool = False,
        **kw: Unpack[Common],
    ) -> None:
        super().__init__(**kw)
        self.lo, self.hi, self.optional = float(lo), float(hi), optional

    def check(self, owner: object, v: Any) -> float | None:
        if v is None and self.optional:
            return None
        return check_float(owner, self.name, v, self.lo, self.hi)

    def fast(self, v: str, p: str) -> str:
        lo, hi = self.lo, self.hi
        if math.isfinite(lo) and math.isfinite(hi):
            c = f"{lo!r} <= {v} <= {hi!r}"
        elif math.isfinite(lo):
            c = f"{lo!r} <= {v}"
        elif math.isfinite(hi):
            c = f"{v} <= {hi!r}"
        else:
            c = f"{v} == {v}"
        c = f"type({v}) is float and {c}"
        return f"{v} is None or ({c})" if self.optional else c

    def spec_type(self) -> str:
        t = "f32?" if self.optional else "f32"
        lo, hi = self.lo, self.hi
        if math.isfinite(lo) and math.isfinite(hi):
            return f"{t} [{_num(lo)}, {_num(hi)}]"
        if math.isfinite(lo):
            return f"{t} ≥ {_num(lo)}"
        return f"{t} ≤ {_num(hi)}" if math.isfinite(hi) else t


class Floats(Field):
    """``n`` floats, each with ``|x| <= lim`` (a tuple in Python, an array on the wire)."""

    __slots__ = ("lim", "n")

    def __init__(self, n: int, *, lim: float = 1e30, **kw: Unpack[Common]) -> None:
        super().__init__(**kw)
        self.n, self.lim = n, float(lim)

    def check(self, owner: object, v: Any) -> tuple[float, ...]:
        return check_floats(owner, self.name, v, self.n, self.lim)

    def fast(self, v: str, p: str) -> str | None:
        if self.n > 4:
            return None
        parts = [f"type({v}) is tuple", f"len({v}) == {self.n}"]
        for i in range(self.n):
            parts += [f"type({v}[{i}]) is float", f"{-self.lim!r} <= {v}[{i}] <= {self.lim!r}"]
        return " and ".join(parts)

    def emit(self, v: str, p: str, owner: str) -> list[str]:
        if self.n > 4:
            return super().emit(v, p, owner)
        els = [f"_e{i}" for i in range(self.n)]  # unpacked once, as in Unit.emit
        lim = self.lim
        tests = " and ".join(f"type({e}) is float and {-lim!r} <= {e} <= {lim!r}" for e in els)
        call = f"{v} = {p}k({owner}, {v})"
        return [
            f"if type({v}) is tuple and len({v}) == {self.n}:",
            f"    {', '.join(els)}{',' if self.n == 1 else ''} = {v}",
            f"    if not ({tests}):",
            f"        {call}",
            "else:",
            f"    {call}",
        ]

    def spec_type(self) -> str:
        t = "vec3" if self.n == 3 else f"{self.n} × f32"
        return f"{t} (|x| ≤ {_num(self.lim)})" if self.lim < 1e30 else t


class Unit(Field):
    """A unit vector (``n`` = 3) or quaternion ``[w, x, y, z]`` (``n`` = 4): ``n`` floats whose
    norm is within ``1 ± UNIT_NORM_TOL`` (tested on the squared norm against the squared
    bounds ``UNIT_NN_LO`` / ``UNIT_NN_HI``)."""

    __slots__ = ("n",)

    def __init__(self, n: int, **kw: Unpack[Common]) -> None:
        super().__init__(**kw)
        self.n = n

    def check(self, owner: object, v: Any) -> tuple[float, ...]:
        return check_unit(owner, self.name, v, self.n)

    def fast(self, v: str, p: str) -> str:
        n = range(self.n)
        parts = [f"type({v}) is tuple", f"len({v}) == {self.n}"]
        parts += [f"type({v}[{i}]) is float" for i in n]
        norm = " + ".join(f"{v}[{i}] * {v}[{i}]" for i in n)
        parts.append(f"{UNIT_NN_LO!r} <= {norm} <= {UNIT_NN_HI!r}")
        return " and ".join(parts)

    def emit(self, v: str, p: str, owner: str) -> list[str]:
        # as ``fast`` but unpacking once (measured ~15% cheaper than indexing)
        els = [f"_e{i}" for i in range(self.n)]
        types = " and ".join(f"type({e}) is float" for e in els)
        norm = " + ".join(f"{e} * {e}" for e in els)
        call = f"{v} = {p}k({owner}, {v})"
        return [
            f"if type({v}) is tuple and len({v}) == {self.n}:",
            f"    {', '.join(els)} = {v}",
            f"    if not ({types} and {UNIT_NN_LO!r} <= {norm} <= {UNIT_NN_HI!r}):",
            f"        {call}",
            "else:",
            f"    {call}",
        ]

    def spec_type(self) -> str:
        return {3: "unit3", 4: "quat"}.get(self.n, f"unit{self.n}")


class Str(Field):
    """A UTF-8 string of at most ``maxlen`` bytes."""

    __slots__ = ("maxlen",)

    def __init__(self, maxlen: int, **kw: Unpack[Common]) -> None:
        super().__init__(**kw)
        self.maxlen = maxlen

    def check(self, owner: object, v: Any) -> str:
        return check_str(owner, self.name, v, self.maxlen)

    def fast(self, v: str, p: str) -> str:
        return f"type({v}) is str and len({v}) <= {self.maxlen // 4}"

    def spec_type(self) -> str:
        return f"str≤{self.maxlen}"


class Bool(Field):
    """A msgpack boolean (never 0/1)."""

    __slots__ = ()

    def check(self, owner: object, v: Any) -> bool:
        return check_bool(owner, self.name, v)

    def fast(self, v: str, p: str) -> str:
        return f"type({v}) is bool"

    def spec_type(self) -> str:
        return "bool"


class Enum(Field):
    """An ``IntEnum`` member, its integer on the wire; ``optional``: or ``None``.  ``alias`` is the
    SPEC's name for the type (``side``), else ``u8`` (or ``bits`` wide) and the values listed."""

    __slots__ = ("alias", "bits", "cls", "map", "optional")

    def __init__(
        self,
        cls: type[enum.IntEnum],
        *,
        optional: bool = False,
        bits: int | None = None,
        alias: str | None = None,
        **kw: Unpack[Common],
    ) -> None:
        super().__init__(**kw)
        self.cls, self.optional, self.alias = cls, optional, alias
        self.map: dict[int, enum.IntEnum] = {int(m): m for m in cls}
        self.bits = bits if bits is not None else max(self.map).bit_length()

    def check(self, owner: object, v: Any) -> enum.IntEnum | None:
        if v is None and self.optional:
            return None
        return check_enum(owner, self.name, self.cls, v)

    def emit(self, v: str, p: str, owner: str) -> list[str]:
        guard = f"type({v}) is not {p}E"
        if self.optional:
            guard = f"{v} is not None and {guard}"
        return [
            f"if {guard}:",
            f"    _t = {p}m.get({v}) if type({v}) is int else None",
            f"    {v} = {p}k({owner}, {v}) if _t is None else _t",
        ]

    def bindings(self, p: str) -> dict[str, Any]:
        return {f"{p}k": self.check, f"{p}E": self.cls, f"{p}m": self.map}

    def spec_type(self) -> str:
        t = self.alias or f"u{_width(self.bits)}"
        return f"{t}?" if self.optional else t

    def spec_values(self) -> str:
        return "" if self.alias else _values(self.cls)


class Id(Field):
    """A :class:`~protocol.ids.ModuleId`, packed u16 on the wire; ``optional``: or ``None``.

    Never a broadcast id (``num`` 4095: destinations only, SPEC.md section 3); ``kinds`` (if
    given) are the module kinds the field may name, e.g. only nodes for a strut's reference node.
    """

    __slots__ = ("_valid", "kinds", "optional")

    def __init__(
        self,
        *,
        optional: bool = False,
        kinds: tuple[ModuleKind, ...] | None = None,
        **kw: Unpack[Common],
    ) -> None:
        super().__init__(**kw)
        self.optional = optional
        self.kinds = kinds
        #: packed u16 -> its ModuleId, for the packed values this field accepted (at most 2^16;
        #: a decoded id costs one dict lookup instead of the checks below)
        self._valid: dict[int, ModuleId] = {}

    def check(self, owner: object, v: Any) -> ModuleId | None:
        if type(v) is int:
            hit = self._valid.get(v)
            if hit is not None:
                return hit
        if v is None and self.optional:
            return None
        m = check_module_id(owner, self.name, v)
        if m.num == ALL:
            raise InvalidField(f"{where(owner, self.name)}: {m} is a broadcast id")
        if self.kinds is not None and m.kind not in self.kinds:
            raise InvalidField(f"{where(owner, self.name)}: {m} is not a {self._kind_text()} id")
        if type(v) is int:
            self._valid[v] = m
        return m

    def _kind_text(self) -> str:
        return "/".join(k.name.lower() for k in self.kinds or ())

    def fast(self, v: str, p: str) -> str:
        c = f"type({v}) is {p}M and {v}.num != {ALL}"
        if self.kinds is not None:
            c += f" and {v}.kind is {p}K0" if len(self.kinds) == 1 else f" and {v}.kind in {p}Ks"
        return f"{v} is None or ({c})" if self.optional else c

    def bindings(self, p: str) -> dict[str, Any]:
        b: dict[str, Any] = {f"{p}k": self.check, f"{p}M": ModuleId}
        if self.kinds is not None:
            b[f"{p}K0"] = self.kinds[0]
            b[f"{p}Ks"] = frozenset(self.kinds)
        return b

    def wire(self, v: str) -> str:
        return f"None if {v} is None else {v}.packed" if self.optional else f"{v}.packed"

    def spec_type(self) -> str:
        t = "id" if self.kinds is None else f"{self._kind_text()} id"
        return f"{t}?" if self.optional else t
