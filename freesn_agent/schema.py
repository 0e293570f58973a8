"""One checker for every TOML file a user writes: agent and coordinator configs, scenarios,
behaviour files.

Every problem is one :class:`~freesn_agent.errors.ConfigError` whose message starts with the file
and the key path (``node-1.toml: rates.localiser_hz: unknown key (did you mean localizer_hz?)``):

* :func:`read_toml` — a file that cannot be read, is not UTF-8, or is not TOML;
* :class:`Checker` — unknown keys (with the nearest valid key suggested), missing keys, wrong
  types and out-of-range values, each naming the key path.
"""

from __future__ import annotations

import difflib
import math
import tomllib
from collections.abc import Iterable
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .errors import ConfigError
from .ids import Side

if TYPE_CHECKING:  # numpy is imported where a vector is read, so `--help` stays light
    import numpy as np
    from numpy.typing import NDArray

    F64 = NDArray[np.float64]

#: tolerance on |v| = 1 for unit vectors given in a file
UNIT_TOL = 1e-3


def parse_toml_text(text: str, src: str) -> dict[str, Any]:
    """Parse TOML ``text``; bad TOML is a ``ConfigError`` naming ``src`` and the position."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{src}: not valid TOML: {exc}") from None


def read_toml(path: str | Path | Traversable, src: str | None = None) -> dict[str, Any]:
    """Read and parse a TOML file (``src`` names it in errors; default: the path).  ``path`` may
    be a package resource (:func:`importlib.resources.files`).

    A missing or unreadable file, a file that is not UTF-8 text and bad TOML are each one
    ``ConfigError`` naming the file.
    """
    p = Path(path) if isinstance(path, str) else path
    name = str(p) if src is None else src
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{name}: cannot read: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{name}: not UTF-8 text (byte {exc.start}: {raw[exc.start : exc.start + 1]!r}); "
            "TOML files must be UTF-8"
        ) from None
    return parse_toml_text(text, name)


def suggestion(key: str, allowed: Iterable[str]) -> str:
    """``" (did you mean X?)"`` for the valid key nearest to ``key``, else the valid keys."""
    allowed = sorted(allowed)
    near = difflib.get_close_matches(key, allowed, n=1, cutoff=0.6)
    if near:
        return f" (did you mean {near[0]}?)"
    return f" (allowed: {', '.join(allowed)})" if allowed else " (no keys allowed here)"


def join(path: str, key: str | int) -> str:
    """Key path ``path.key`` (``path[i]`` for an index; ``key`` alone at the top)."""
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


class Checker:
    """Field-path-aware checks of a parsed TOML document from ``src``.

    Each method takes the value and its key path, returns the value normalised (floats as
    ``float``, vectors as arrays) and raises ``ConfigError(f"{src}: {path}: …")`` otherwise.
    """

    def __init__(self, src: str) -> None:
        self.src = src

    def err(self, path: str, msg: str) -> ConfigError:
        return ConfigError(f"{self.src}: {path}: {msg}" if path else f"{self.src}: {msg}")

    def table(
        self,
        tab: Any,
        path: str,
        allowed: Iterable[str] | None = None,
        required: Iterable[str] = (),
    ) -> dict[str, Any]:
        """``tab`` must be a table with keys from ``allowed`` (``None``: any) and ``required``."""
        if not isinstance(tab, dict):
            raise self.err(path, f"must be a table, got {type(tab).__name__}")
        if allowed is not None:
            allowed = set(allowed) | set(required)
            for k in tab:
                if k not in allowed:
                    raise self.err(join(path, k), "unknown key" + suggestion(k, allowed))
        for k in sorted(required):
            if k not in tab:
                raise self.err(join(path, k), "missing")
        return tab

    def sub(self, doc: dict[str, Any], key: str, path: str = "", **kw: Any) -> dict[str, Any]:
        """The sub-table ``doc[key]`` (empty when absent), checked as :meth:`table`."""
        return self.table(doc.get(key, {}), join(path, key), **kw)

    def tables(self, doc: dict[str, Any], key: str, path: str = "") -> list[dict[str, Any]]:
        """An array of tables ``[[key]]`` (empty when absent)."""
        v = doc.get(key, [])
        where = join(path, key)
        if not isinstance(v, list) or not all(isinstance(t, dict) for t in v):
            raise self.err(where, f"must be an array of tables ([[{key}]])")
        return v

    def number(
        self,
        v: Any,
        path: str,
        lo: float = -math.inf,
        hi: float = math.inf,
        *,
        open_lo: bool = False,
    ) -> float:
        """A finite number in ``[lo, hi]`` (``(lo, hi]`` with ``open_lo``)."""
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.err(path, f"must be a finite number, got {v!r}")
        x = float(v)
        if (x <= lo if open_lo else x < lo) or x > hi:
            left = "(" if open_lo else "["
            raise self.err(path, f"{x:g} is out of range {left}{lo:g}, {hi:g}]")
        return x

    def integer(self, v: Any, path: str, lo: int | None = 0, hi: int | None = None) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(path, f"must be an integer, got {v!r}")
        if lo is not None and v < lo:
            raise self.err(path, f"must be ≥ {lo}, got {v}")
        if hi is not None and v > hi:
            raise self.err(path, f"must be ≤ {hi}, got {v}")
        return int(v)

    def boolean(self, v: Any, path: str) -> bool:
        if not isinstance(v, bool):
            raise self.err(path, f"must be true or false, got {v!r}")
        return v

    def string(self, v: Any, path: str, choices: Iterable[str] | None = None) -> str:
        if not isinstance(v, str):
            raise self.err(path, f"must be a string, got {v!r}")
        if choices is not None and v not in (c := tuple(choices)):
            raise self.err(path, f"must be one of {', '.join(map(repr, c))}, got {v!r}")
        return v

    def optional_string(self, v: Any, path: str) -> str | None:
        return None if v is None else self.string(v, path)

    def vector(self, v: Any, path: str, n: int = 3) -> F64:
        import numpy as np

        if not isinstance(v, list) or len(v) != n:
            raise self.err(path, f"must be a list of {n} numbers, got {v!r}")
        return np.array([self.number(x, join(path, i)) for i, x in enumerate(v)])

    def unit(self, v: Any, path: str) -> F64:
        """A 3-vector on the unit sphere (within :data:`UNIT_TOL`), returned normalised."""
        import numpy as np

        u = self.vector(v, path)
        n = float(np.linalg.norm(u))
        if abs(n - 1.0) > UNIT_TOL:
            raise self.err(path, f"not on the unit sphere (|{path.split('.')[-1]}| = {n:.6g})")
        out: F64 = u / n
        return out

    def side(self, v: Any, path: str) -> Side:
        if v not in ("lower", "upper"):
            raise self.err(path, f"must be 'lower' or 'upper', got {v!r}")
        return Side.LOWER if v == "lower" else Side.UPPER
