"""The world port across a process boundary: the world serves each worker its modules' truth.

With ``freesn swarm --workers N`` the agents run in worker processes and the world in the parent
(:mod:`.workers`).  Once per world step (``world_dt``, 20 ms) the :class:`WorldServer` sends each
worker one *snapshot*: a flat float64 vector holding, for that worker's modules only, the
physical truth their chips read (:mod:`.chips` runs the sensor models next to the agents):

=========  ==========================================================================
header     world time (s), step number
per node   true field at its 42 sensors (42, 3) T node frame; ω (3,) rad/s and
           specific force (3,) m/s², node body frame
per strut  ω (3,) rad/s, specific force (3,) m/s² (strut body); wheel angles (2, 2) rad
           ``[side, (left, right)]``; magnet heights (2,) m ``[side]``
=========  ==========================================================================

The worker sends back float64 rows ``[op, module, side, a, b]``: wheel speeds (rad/s), magnet
height targets (m), and "node n read its magnetometers at t" notices.  The field is the costly
part of the world (≈1.1 ms per node in a batch of 40 when connectors move, 2.9 ms alone; ≈0.3 ms
while only magnets move — the identification swing — through the model's gap-node caches,
``bench/bench_swarm_scale.py``): a node's field is evaluated
only at the last step before its next read (the notices tell when: last read + read period),
only if its connectors moved (the memo of :class:`~.fields.FieldTables`), and all due nodes in one
vectorised call — so the agent reads the state of the latest step, as in the single-process
swarm, with one evaluation per read at most.

Why a per-step push over a pipe rather than a request per read: the agents read 20–100 times a
second each (≈ 21k reads/s for 110 modules); a round trip per read would block the agent's event
loop and cost two context switches each, where one snapshot per worker per step costs ≈ 50
messages/s per worker (``bench/bench_swarm.py`` measures the pack/send/receive cost).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent.ids import Side

F64 = NDArray[np.float64]

#: snapshot widths (float64 values)
HEADER = 2
NODE_WIDTH = 42 * 3 + 3 + 3
STRUT_WIDTH = 3 + 3 + 4 + 2

#: command opcodes (worker -> world), rows ``[op, module, side, a, b]``
OP_WHEELS = 0.0  # strut, side, left rad/s, right rad/s
OP_MAGNET = 1.0  # strut, side, height target m
OP_MAG_READ = 2.0  # node, -, monotonic time s of the read
ROW = 5


class PortLayout:
    """Where each of one worker's modules sits in its snapshot vector."""

    def __init__(self, node_ids: Sequence[int], strut_ids: Sequence[int]) -> None:
        self.node_ids = [int(n) for n in node_ids]
        self.strut_ids = [int(s) for s in strut_ids]
        self.node_at = {n: HEADER + i * NODE_WIDTH for i, n in enumerate(self.node_ids)}
        s0 = HEADER + len(self.node_ids) * NODE_WIDTH
        self.strut_at = {s: s0 + i * STRUT_WIDTH for i, s in enumerate(self.strut_ids)}
        self.size = s0 + len(self.strut_ids) * STRUT_WIDTH

    def __getstate__(self) -> dict[str, Any]:
        return {"node_ids": self.node_ids, "strut_ids": self.strut_ids}

    def __setstate__(self, d: dict[str, Any]) -> None:
        self.__init__(d["node_ids"], d["strut_ids"])  # type: ignore[misc]


class WorldServer:
    """Steps ``world`` and serves snapshots for ``layouts`` (one per worker); sans-IO: the
    caller moves the bytes and supplies ``now`` (monotonic s, the clock the workers stamp their
    reads with).  ``fields``: the world's :class:`~.fields.FieldTables`; ``read_period``: the
    nodes' magnetometer period (s); ``every_step``: evaluate every node's field at every step
    instead (the read schedule off, for comparison)."""

    def __init__(
        self,
        world: Any,
        fields: Any,
        layouts: Sequence[PortLayout],
        dt: float,
        read_period: float,
        every_step: bool = False,
    ) -> None:
        self.world = world
        self.fields = fields
        self.layouts = list(layouts)
        self.dt = float(dt)
        self.read_period = float(read_period)
        #: evaluate every node's field at every step (no read schedule; for comparison)
        self.every_step = every_step
        self.steps = 0
        self.field_evaluations = 0  # node fields served fresh (memo hits included)
        self._field: dict[int, F64] = {}
        self._computed_at: dict[int, float] = {}
        self._last_read: dict[int, float] = {}
        self._bufs = [np.zeros(lay.size) for lay in self.layouts]
        #: read the world in one batch per layout (False: module by module, for comparison)
        self.batched = True
        # per layout: snapshot indices (nodes (k, 6): ω, specific force; struts (k, 12))
        self._index = [
            (
                np.array([[o + 126 + j for j in range(6)] for o in lay.node_at.values()], int),
                np.array([[o + j for j in range(STRUT_WIDTH)] for o in lay.strut_at.values()], int),
            )
            for lay in self.layouts
        ]

    # ------------------------------------------------------------------ commands
    def apply(self, rows: F64) -> None:
        """Apply command rows ``(k, 5)`` from a worker (unknown opcodes are ignored)."""
        w = self.world
        for op, mid, side, a, b in np.asarray(rows, dtype=np.float64).reshape(-1, ROW).tolist():
            if op == OP_WHEELS:
                w.set_wheel_speeds(int(mid), Side(int(side)), a, b)
            elif op == OP_MAGNET:
                w.set_magnet_height(int(mid), Side(int(side)), a)
            elif op == OP_MAG_READ:
                self._last_read[int(mid)] = max(a, self._last_read.get(int(mid), a))

    # ------------------------------------------------------------------ fields
    def due_nodes(self, now: float) -> list[int]:
        """Nodes whose next magnetometer read comes before the next step and whose field was
        not evaluated since their last read (never evaluated: due)."""
        nxt = now + self.dt
        if self.every_step:
            return [n for lay in self.layouts for n in lay.node_ids]
        out = []
        for lay in self.layouts:
            for n in lay.node_ids:
                last = self._last_read.get(n)
                done = self._computed_at.get(n)
                if done is None:
                    out.append(n)  # never evaluated
                    continue
                if last is not None and done <= last and nxt >= last + self.read_period:
                    out.append(n)
        return out

    def refresh_fields(self, now: float) -> int:
        """Evaluate the due nodes' fields (one vectorised call); returns how many."""
        due = self.due_nodes(now)
        if due:
            self._field.update(self.fields.field_many(due))
            for n in due:
                self._computed_at[n] = now
            self.field_evaluations += len(due)
        return len(due)

    # ------------------------------------------------------------------ step
    def step(self, now: float) -> list[F64]:
        """Advance the world by ``dt``, refresh the due fields and return one snapshot per
        layout (the buffers are reused: send them before the next call)."""
        self.world.step(self.dt)
        self.steps += 1
        self.refresh_fields(now)
        return self.snapshots()

    def snapshots(self) -> list[F64]:
        """The current truth for every layout (no stepping): one batched read of the world per
        layout where it offers one (:meth:`freesn_sim.world.WorldView.body_truth` /
        ``strut_truth``; the same values), module by module otherwise (the physics world)."""
        if self.batched and hasattr(self.world, "body_truth"):
            return self._snapshots_batched()
        w = self.world
        t = float(w.time)
        for lay, buf in zip(self.layouts, self._bufs, strict=True):
            buf[0], buf[1] = t, float(self.steps)
            for n, o in lay.node_at.items():
                f = self._field.get(n)
                if f is not None:
                    buf[o : o + 126] = f.reshape(-1)
                buf[o + 126 : o + 129] = w.omega_n(n)
                buf[o + 129 : o + 132] = w.specific_force_n(n)
            for s, o in lay.strut_at.items():
                buf[o : o + 3] = w.omega_s(s)
                buf[o + 3 : o + 6] = w.specific_force_s(s)
                buf[o + 6 : o + 8] = w.wheel_angles(s, Side(0))
                buf[o + 8 : o + 10] = w.wheel_angles(s, Side(1))
                buf[o + 10] = w.magnet_height(s, Side(0))
                buf[o + 11] = w.magnet_height(s, Side(1))
        return self._bufs

    def _snapshots_batched(self) -> list[F64]:
        w = self.world
        t = float(w.time)
        for lay, buf, (ni, si) in zip(self.layouts, self._bufs, self._index, strict=True):
            buf[0], buf[1] = t, float(self.steps)
            for n, o in lay.node_at.items():
                f = self._field.get(n)
                if f is not None:
                    buf[o : o + 126] = f.reshape(-1)
            if lay.node_ids:
                om, sf = w.body_truth("node", lay.node_ids)
                buf[ni] = np.concatenate([om, sf], axis=1)
            if lay.strut_ids:
                om, sf = w.body_truth("strut", lay.strut_ids)
                ang, h = w.strut_truth(lay.strut_ids)
                n = len(lay.strut_ids)
                buf[si] = np.concatenate([om, sf, ang.reshape(n, 4), h], axis=1)
        return self._bufs
