"""Field tables: the true magnetic field at each node's 42 sensors, for any connector pose.

The field comes from the pose field model (:class:`freesn_sim.posefield.PoseFieldModel`, PHYSICS.md
"Field model for moving connectors"): each strut connector's response is tabulated once with the
full shell model for its array at the pole and served at any pose by rotation — position on the
node, heading, magnet height over the whole lifter range — plus the first-order interaction of
the arrays through the shell's saturation (they are ≥ 55° apart, Sec. III-B of Tu & Lam,
"Configuration Identification for a Freeform Modular Self-reconfigurable Robot – FreeSN").  A
connector that drives, turns or lifts needs no rebuild; :meth:`FieldTables.prepare` builds or
loads every connector's tables before the swarm starts.  Tables are cached on disk
(``cache_dir``, else ``FREESN_SIM_CACHE``), keyed by everything that fixes them
(:func:`freesn_sim.response.connector_key`).

Static fast path: a node's field is memoised on the world state the model's inputs are built
from (the node's world rotation and, per attached connector, strut, side, magnet height and
R_N_V: :meth:`FieldTables._state_key`, read without building the array poses), so a node whose
connectors did not move since the last read costs a comparison instead of an evaluation
(measured in ``bench/bench_field.py``) and returns the same values.  A node whose connectors kept
their poses while only magnets moved (the identification swing) reuses its array poses with the
new heights instead of rebuilding them from the world, and the model's gap-node caches
(:class:`freesn_sim.posefield.GapNodeCache`) reduce its evaluation to the gap sums
(``bench/bench_swarm_scale.py`` measures both).
"""

from __future__ import annotations

import dataclasses
import struct
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent.ids import Side
from freesn_agent.spec import SPEC, ModuleSpec

F64 = NDArray[np.float64]


class FieldTables:
    """Every node's sensor field in ``world`` (the world's arrays, :meth:`World.arrays`).

    ``l_max``: order of the shell model the connector tables are built with (96: ≈ 4 s CPU per
    connector; 160 is :class:`freesn_sim.field.NodeFieldModel`'s default); ``cache_dir``: the
    tables' disk cache (default ``FREESN_SIM_CACHE``); ``mgrid``: the tables' grid (default
    :class:`freesn_sim.response.MotionGrid`); ``memo``: the static fast path.
    """

    def __init__(
        self,
        world: Any,
        spec: ModuleSpec = SPEC,
        l_max: int = 96,
        cache_dir: str | Path | None = None,
        mgrid: Any = None,
        memo: bool = True,
    ) -> None:
        from ..posefield import PoseFieldModel
        from ..shell import ShellModel, ShellParams

        self.world = world
        self.spec = spec
        self.l_max = l_max
        self.model = PoseFieldModel(
            spec, shell=ShellModel(ShellParams(l_max=l_max), spec), mgrid=mgrid, cache_dir=cache_dir
        )
        self.memo = memo
        self.evaluations = 0  # model evaluations (memo misses)
        self.seconds = 0.0  # wall time spent building or loading connector tables, s
        self._memo: dict[int, tuple[bytes, F64]] = {}
        #: per node: the world's truth token when its memo entry was last known current
        self._memo_token: dict[int, Any] = {}
        self.token_hits = 0  # memo hits decided by the truth token alone
        #: per node: (pose part of its state key, its array poses) of the last evaluation
        self._poses: dict[int, tuple[bytes, list[Any]]] = {}

    def _variation(self, strut_id: int) -> Any:
        from ..variation import StrutVariation

        v = self.world.variation(strut_id)
        return StrutVariation.nominal(self.spec) if v is None else v

    def prepare(self) -> None:
        """Build (or load) the tables of every connector of every strut in the world now."""
        t0 = time.perf_counter()
        self.model.prepare(
            (self._variation(s), side) for s in self.world.strut_ids for side in Side
        )
        self.seconds += time.perf_counter() - t0

    def _state_key(self, node: int) -> bytes:
        """The world state the node's field depends on, read straight from the world: its
        rotation and, per attached connector, the strut and side, magnet height and R_N_V
        (p_n and heading; a strut's variation never changes) — what :meth:`World.arrays`
        builds the array poses from, at a fraction of its cost."""
        pose, heights = self._pose_key(node)
        return pose + struct.pack(f"<{len(heights)}d", *heights)

    def _pose_key(self, node: int) -> tuple[bytes, list[float]]:
        """(the state key without the magnet heights, the heights in :meth:`World.arrays`
        order)."""
        w = self.world
        parts = [np.ascontiguousarray(w.r_w_n(node), dtype=np.float64).tobytes()]
        heights = []
        for sid, side in w.connectors_on(node):
            parts.append(struct.pack("<2i", sid, int(side)))
            heights.append(float(w.magnet_height(sid, side)))
            # R_N_V: p_n is its z column, the heading a function of its x and z columns
            parts.append(np.ascontiguousarray(w.r_n_v(sid, side), dtype=np.float64).tobytes())
        return b"".join(parts), heights

    def _arrays(self, node: int, pose: bytes, heights: list[float]) -> list[Any]:
        """``World.arrays(node)``; when its connectors kept their poses (``pose``, from
        :meth:`_pose_key`) since the last call and only magnet heights changed, the last poses
        with the new ``heights`` (the same values)."""
        prev = self._poses.get(node)
        if prev is not None and prev[0] == pose:
            return [
                dataclasses.replace(a, magnet_height=h)
                for a, h in zip(prev[1], heights, strict=True)
            ]
        arrays = self.world.arrays(node)
        self._poses[node] = (pose, arrays)
        return list(arrays)

    def _token(self, node: int) -> Any:
        """The world's truth token for ``node`` (``World.truth_token``), None without one."""
        fn = getattr(self.world, "truth_token", None)
        return None if fn is None else fn(node)

    def _memo_hit(self, node: int) -> tuple[bytes, F64 | None, bytes, list[float]]:
        """(key, memoised field or None, pose key, heights: :meth:`_pose_key`) for ``node``.

        When the world's truth token is the one the node's memo entry was last checked at,
        nothing the key is built from changed: the entry is returned without building the key
        (``b""``, the memoised field, ``b""``, ``[]``)."""
        hit = self._memo.get(node) if self.memo else None
        tok = self._token(node) if self.memo else None
        if hit is not None and tok is not None and self._memo_token.get(node) == tok:
            self.token_hits += 1
            return b"", hit[1].copy(), b"", []
        pose, heights = self._pose_key(node)
        if not self.memo:
            return b"", None, pose, heights
        key = pose + struct.pack(f"<{len(heights)}d", *heights)
        if hit is not None and hit[0] == key:
            self._memo_token[node] = tok
            return key, hit[1].copy(), pose, heights
        return key, None, pose, heights

    def _store(self, node: int, key: bytes, b: F64) -> None:
        """Memoise node ``node``'s field ``b`` under ``key`` and the world's token now."""
        if self.memo:
            self._memo[node] = (key, b.copy())
            self._memo_token[node] = self._token(node)

    def field_n(self, node: int) -> F64:
        """True field (42, 3) T at node ``node``'s sensors, node frame."""
        w = self.world
        key, got, pose, heights = self._memo_hit(node)
        if got is not None:
            return got
        arrays = self._arrays(node, pose, heights)
        R = w.r_w_n(node)
        n0 = self.model.n_connectors
        t0 = time.perf_counter()
        b = self.model.field_at_sensors(arrays, R)
        if self.model.n_connectors != n0:  # a connector's tables were built or loaded
            self.seconds += time.perf_counter() - t0
        self.evaluations += 1
        self._store(node, key, b)
        return b

    def field_many(self, nodes: list[int]) -> dict[int, F64]:
        """True field (42, 3) T at the sensors of each of ``nodes`` (node frames): the memo's
        values where a node's inputs did not change, one vectorised evaluation of the rest
        (the same numbers as :meth:`field_n` node by node, measured identical; about 40 % of
        its cost per node in batches of 40)."""
        w = self.world
        out: dict[int, F64] = {}
        miss: list[tuple[int, Any, F64, bytes]] = []
        for n in nodes:
            key, got, pose, heights = self._memo_hit(n)
            if got is not None:
                out[n] = got
            else:
                miss.append((n, self._arrays(n, pose, heights), w.r_w_n(n), key))
        if not miss:
            return out
        n0 = self.model.n_connectors
        t0 = time.perf_counter()
        b = self.model.field_at_sensors_many([m[1] for m in miss], [m[2] for m in miss])
        if self.model.n_connectors != n0:
            self.seconds += time.perf_counter() - t0
        self.evaluations += len(miss)
        for i, (n, _arrays, _R, key) in enumerate(miss):
            out[n] = b[i].copy()
            self._store(n, key, b[i])
        return out

    def field_all(self) -> dict[int, F64]:
        """True field (42, 3) T at every node's sensors (one vectorised evaluation)."""
        w = self.world
        nodes = list(w.node_ids)
        out = self.model.field_at_sensors_many(
            [w.arrays(n) for n in nodes], [w.r_w_n(n) for n in nodes]
        )
        self.evaluations += len(nodes)
        return {n: out[i] for i, n in enumerate(nodes)}
