"""Seeded network fault injection under a datagram transport: drop, duplicate, reorder, delay.

:class:`FaultModel` is the sans-IO part: for each datagram it decides, from its own seeded
``random.Random``, the delays (seconds) after which copies are delivered -- ``[]`` drops it, two
entries duplicate it, an extra hold-back of ``reorder_delay_s`` lets later datagrams overtake it.
:class:`FaultyTransport` wraps an asyncio datagram transport and applies a model to every
``sendto`` with ``loop.call_later``.  Used by the tests and by ``freesn swarm --loss P``
(:meth:`FaultConfig.from_loss`).
"""

from __future__ import annotations

import asyncio
import math
import random
from dataclasses import dataclass
from typing import Any

Addr = tuple[Any, ...]


@dataclass(frozen=True, slots=True)
class FaultConfig:
    """Per-datagram fault probabilities and delays (s); all independent, drawn in this order:
    drop, then duplicate, then for each copy reorder and delay."""

    drop: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    delay_s: float = 0.0  # fixed latency added to every copy
    jitter_s: float = 0.0  # plus uniform [0, jitter_s)
    reorder_delay_s: float = 0.03  # extra hold-back of a reordered copy
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("drop", "duplicate", "reorder"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and 0.0 <= v <= 1.0):
                raise ValueError(f"FaultConfig.{name} must be a probability in [0, 1], got {v!r}")
        for name in ("delay_s", "jitter_s", "reorder_delay_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"FaultConfig.{name} must be >= 0 s, got {v!r}")

    @classmethod
    def from_loss(cls, loss: float, seed: int = 0) -> FaultConfig:
        """The ``--loss P`` profile: drop P, duplicate P/2, reorder P/2 (held 30 ms), 1 ms
        latency with 2 ms jitter."""
        return cls(
            drop=loss,
            duplicate=loss / 2,
            reorder=loss / 2,
            delay_s=0.001,
            jitter_s=0.002,
            seed=seed,
        )

    @property
    def active(self) -> bool:
        return any((self.drop, self.duplicate, self.reorder, self.delay_s, self.jitter_s))


@dataclass
class FaultStats:
    seen: int = 0
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0
    delivered: int = 0  # copies handed on

    def as_dict(self) -> dict[str, int]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


class FaultModel:
    """Seeded decisions for a stream of datagrams (reproducible for a given seed and order)."""

    def __init__(self, config: FaultConfig) -> None:
        self.config = config
        self.stats = FaultStats()
        self._rng = random.Random(config.seed)

    def plan(self) -> list[float]:
        """Delivery delays (s) for the copies of the next datagram; ``[]`` = dropped."""
        c, r, st = self.config, self._rng, self.stats
        st.seen += 1
        if c.drop and r.random() < c.drop:
            st.dropped += 1
            return []
        copies = 1
        if c.duplicate and r.random() < c.duplicate:
            copies = 2
            st.duplicated += 1
        out = []
        for _ in range(copies):
            d = c.delay_s + (r.random() * c.jitter_s if c.jitter_s else 0.0)
            if c.reorder and r.random() < c.reorder:
                d += c.reorder_delay_s
                st.reordered += 1
            out.append(d)
        st.delivered += copies
        return out


class FaultyTransport:
    """An ``asyncio.DatagramTransport`` look-alike that passes ``sendto`` through a
    :class:`FaultModel`.  Delayed copies still pending when the transport closes are discarded."""

    def __init__(
        self, inner: asyncio.DatagramTransport, model: FaultModel, loop: asyncio.AbstractEventLoop
    ) -> None:
        self.inner = inner
        self.model = model
        self._loop = loop
        self._handles: dict[int, asyncio.TimerHandle] = {}
        self._next = 0

    def sendto(self, data: bytes, addr: Addr | None = None) -> None:
        for d in self.model.plan():
            if d <= 0.0:
                self._send_now(data, addr)
            else:
                self._next += 1
                self._handles[self._next] = self._loop.call_later(
                    d, self._fire, self._next, data, addr
                )

    def _fire(self, key: int, data: bytes, addr: Addr | None) -> None:
        self._handles.pop(key, None)
        self._send_now(data, addr)

    def _send_now(self, data: bytes, addr: Addr | None) -> None:
        if not self.inner.is_closing():
            self.inner.sendto(data, addr)

    def is_closing(self) -> bool:
        return self.inner.is_closing()

    def close(self) -> None:
        for h in self._handles.values():
            h.cancel()
        self._handles.clear()
        self.inner.close()

    def abort(self) -> None:
        self.close()

    def get_extra_info(self, name: str, default: Any = None) -> Any:
        return self.inner.get_extra_info(name, default)
