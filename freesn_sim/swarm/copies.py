"""Disjoint copies of a scenario, for scaling runs: the scenario and the world they run in.

:func:`scenario_copies` lays ``copies`` copies of a shipped scenario side by side;
:class:`MultiWorld` steps one :class:`~freesn_sim.world.World` per copy behind the subset of the
World API the swarm uses.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

#: module ids of copy ``c`` are offset by ``ID_STRIDE * c``
ID_STRIDE = 10


class MultiWorld:
    """Several independent :class:`~freesn_sim.world.World` instances (disjoint groups that never
    touch) behind the subset of the World API the swarm uses, dispatched by module id.  The
    world's closure solver is global (its cost grows steeply with the module count: 0.8 ms per
    step for 11 modules, 240 ms for 99 here), so disjoint copies are stepped separately."""

    _BY_NODE = (
        "arrays",
        "connectors_on",
        "node_position",
        "omega_n",
        "q_w_h",
        "q_w_n",
        "r_w_n",
        "specific_force_n",
    )
    _BY_STRUT = (
        "connection",
        "magnet_height",
        "omega_s",
        "q_w_s",
        "set_magnet_height",
        "set_wheel_speeds",
        "specific_force_s",
        "strut_position",
        "wheel_angles",
        "p_n",
        "heading",
        "variation",
        "r_n_v",
    )

    def __init__(self, worlds: list[Any]) -> None:
        self.worlds = worlds
        self._node = {n: w for w in worlds for n in w.node_ids}
        self._strut = {s: w for w in worlds for s in w.strut_ids}
        #: per (kind, ids): the copies' shares, ``(world, positions in ids, their ids)``
        self._plans: dict[tuple[str, tuple[int, ...]], list[tuple[Any, Any, list[int]]]] = {}
        #: per (kind, ids, copy): (truth token, the copy's values) of the last batched read
        self._reads: dict[tuple[str, tuple[int, ...], int], tuple[Any, tuple[Any, Any]]] = {}
        for name in self._BY_NODE:
            setattr(self, name, self._dispatch(self._node, name))
        for name in self._BY_STRUT:
            setattr(self, name, self._dispatch(self._strut, name))

    @staticmethod
    def _dispatch(table: dict[int, Any], name: str) -> Callable[..., Any]:
        def call(ident: int, *a: Any, **kw: Any) -> Any:
            return getattr(table[ident], name)(ident, *a, **kw)

        return call

    @property
    def node_ids(self) -> list[int]:
        return sorted(self._node)

    @property
    def strut_ids(self) -> list[int]:
        return sorted(self._strut)

    @property
    def time(self) -> float:
        return float(self.worlds[0].time)

    def step(self, dt: float) -> None:
        for w in self.worlds:
            w.step(dt)

    def truth_token(self, module_id: int) -> Any:
        """The token of the copy holding module ``module_id`` (a node or a strut id:
        :meth:`freesn_sim.world.World.truth_token`), or None for a world without tokens (the
        physics world)."""
        w = self._node.get(module_id) or self._strut[module_id]
        tok = getattr(w, "truth_token", None)
        return None if tok is None else tok(module_id)

    def _plan(self, kind: str, ids: tuple[int, ...]) -> list[tuple[Any, Any, list[int]]]:
        """``(world, positions in ids (array), ids there)`` for each copy holding some of
        ``ids`` (cached per ``(kind, ids)``)."""
        plan = self._plans.get((kind, ids))
        if plan is None:
            table = self._node if kind == "node" else self._strut
            by: dict[int, tuple[Any, list[int]]] = {}
            for k, i in enumerate(ids):
                w = table[i]
                by.setdefault(id(w), (w, []))[1].append(k)
            plan = [(w, np.array(pos), [ids[k] for k in pos]) for w, pos in by.values()]
            self._plans[(kind, ids)] = plan
        return plan

    def _read(self, kind: str, ids: list[int], read: Callable[[Any, list[int]], Any]) -> Any:
        """``read(world, its ids)`` of every copy holding some of ``ids``, reusing a copy's last
        values while its truth token (:meth:`truth_token`) is unchanged (a copy at rest):
        ``[(positions, values)]``."""
        key = tuple(ids)
        out = []
        for c, (w, pos, sub) in enumerate(self._plan(kind, key)):
            tok_fn = getattr(w, "truth_token", None)
            tok = None if tok_fn is None else tok_fn()
            last = self._reads.get((kind, key, c))
            if tok is not None and last is not None and last[0] == tok:
                vals = last[1]
            else:
                vals = read(w, sub)
                if tok is not None:
                    self._reads[(kind, key, c)] = (tok, vals)
            out.append((pos, vals))
        return out

    def body_truth(self, kind: str, ids: list[int]) -> tuple[Any, Any]:
        """:meth:`freesn_sim.world.WorldView.body_truth` over the copies (same order)."""
        om, sf = np.zeros((len(ids), 3)), np.zeros((len(ids), 3))
        for pos, (o, f) in self._read(kind, ids, lambda w, sub: w.body_truth(kind, sub)):
            om[pos], sf[pos] = o, f
        return om, sf

    def strut_truth(self, ids: list[int]) -> tuple[Any, Any]:
        """:meth:`freesn_sim.world.WorldView.strut_truth` over the copies (same order)."""
        ang, h = np.zeros((len(ids), 2, 2)), np.zeros((len(ids), 2))
        for pos, (a, hh) in self._read("strut+", ids, lambda w, sub: w.strut_truth(sub)):
            ang[pos], h[pos] = a, hh
        return ang, h


def scenario_copies(name: str, copies: int, spacing: float = 0.6) -> Any:
    """``copies`` disjoint copies of a shipped scenario side by side (x += ``spacing`` m each):
    node and strut ids offset by 10 per copy (strut ids stay < 256 for the magnetic frame up to
    25 copies).  For scaling benchmarks."""
    import tomllib

    from ..scenario import _shipped, parse_scenario

    doc = tomllib.loads(_shipped()[name].read_text(encoding="utf-8"))
    out: dict[str, Any] = {
        k: v for k, v in doc.items() if k not in ("nodes", "struts", "connections")
    }
    out["name"] = f"{name}x{copies}"
    out["nodes"], out["struts"], out["connections"] = [], [], []
    for c in range(copies):
        off = ID_STRIDE * c
        for n in doc.get("nodes", []):
            m = dict(n, id=n["id"] + off)
            if "position" in m:
                m["position"] = [m["position"][0] + spacing * c, *m["position"][1:]]
            out["nodes"].append(m)
        for st in doc.get("struts", []):
            m = dict(st, id=st["id"] + off)
            if "position" in m:
                m["position"] = [m["position"][0] + spacing * c, *m["position"][1:]]
            out["struts"].append(m)
        for cn in doc.get("connections", []):
            out["connections"].append(dict(cn, strut=cn["strut"] + off, node=cn["node"] + off))
    return parse_scenario(out, f"{name}x{copies}")


def copy_scenario(full: Any, copy: int) -> Any:
    """Copy ``copy`` of a :func:`scenario_copies` scenario, alone (ids offset by 10·copy)."""
    lo, hi = ID_STRIDE * copy, ID_STRIDE * copy + ID_STRIDE
    return dataclasses.replace(
        full,
        nodes=tuple(n for n in full.nodes if lo <= n.id < hi),
        struts=tuple(s for s in full.struts if lo <= s.id < hi),
        connections=tuple(c for c in full.connections if lo <= c.strut < hi),
    )


def build_copies_world(full: Any, copies: int, seed: int) -> MultiWorld:
    """One World per copy of ``full`` (same variation draws as one big world), as one."""
    return MultiWorld([copy_scenario(full, c).build_world(seed=seed) for c in range(copies)])
