"""Connection topology 𝔾 of a FreeSN swarm (paper Sec. IV-C, Fig. 9b).

𝔾 is a :class:`networkx.MultiDiGraph` whose vertices are node modules and whose edges are struts:

* an edge runs from the node on the strut's ``Side.LOWER`` connector to the node on its
  ``Side.UPPER`` connector, i.e. along the strut z axis (Sec. IV-A); its key is the ``strut_id``;
* a connector touching no node ends in a *virtual node* :class:`VirtualNode` ``(strut_id)`` (the
  paper gives it the strut's id, Fig. 9b).  A ``VirtualNode`` never equals an integer
  node id, so node ids and strut ids may overlap;
* parallel struts between the same two nodes are separate edges (different keys);
* a strut enters 𝔾 with its first connection and leaves it when its last side disconnects, so every
  edge has at least one real node; a node module stays in 𝔾 (possibly alone) until
  :meth:`Topology.remove_node`.

Interconnected groups are the weakly connected components; each has its own root (by default the
node with most struts, ties broken by the smaller id).  Events that cannot happen physically raise
:class:`TopologyError`.  Sans-IO: events in, graph out; :attr:`Topology.version` increases with
every change so that callers can cache what they derive from it.
"""

from __future__ import annotations

import numbers
from collections.abc import Hashable, Iterable
from dataclasses import dataclass

import networkx as nx

from freesn_agent.ids import Side

__all__ = ["NodeKey", "Topology", "TopologyError", "VirtualNode", "is_virtual"]


class TopologyError(ValueError):
    """A connect/disconnect event that is physically impossible or refers to unknown modules."""


@dataclass(frozen=True, order=True)
class VirtualNode:
    """The free end of strut ``strut_id`` (paper Fig. 9b: "the virtual node ID is the strut ID")."""

    strut_id: int

    def __repr__(self) -> str:
        return f"VirtualNode({self.strut_id})"


#: a vertex of 𝔾: a real ``node_id`` (int) or a :class:`VirtualNode`
NodeKey = Hashable


def is_virtual(key: NodeKey) -> bool:
    """True for a :class:`VirtualNode` vertex."""
    return isinstance(key, VirtualNode)


class Topology:
    """Incrementally maintained topology graph 𝔾 (paper Sec. IV-C).

    ``graph`` is the :class:`networkx.MultiDiGraph` (treat it as read-only); vertex attribute
    ``virtual`` (bool), edge key and attribute ``strut_id``.
    """

    def __init__(self) -> None:
        self.graph: nx.MultiDiGraph = nx.MultiDiGraph()
        self._side: dict[tuple[int, Side], int] = {}  # (strut_id, side) -> node_id
        self.version = 0
        # sorted node / strut ids at ``version`` (the coordinator asks per report)
        self._nodes: tuple[int, tuple[int, ...]] = (-1, ())
        self._struts: tuple[int, tuple[int, ...]] = (-1, ())

    # ----------------------------------------------------------------- events
    def add_node(self, node_id: int) -> None:
        """Make node module ``node_id`` known (a one-module group until struts connect)."""
        node_id = self._check_node_id(node_id)
        if node_id not in self.graph:
            self.graph.add_node(node_id, virtual=False)
            self.version += 1

    def remove_node(self, node_id: int) -> None:
        """Forget node ``node_id``; every strut side attached to it is disconnected first."""
        if node_id not in self.graph or is_virtual(node_id):
            raise TopologyError(f"remove_node: unknown node_id {node_id!r}")
        for (sid, side), nid in list(self._side.items()):
            if nid == node_id:
                self.disconnect(sid, side)
        self.graph.remove_node(node_id)
        self.version += 1

    def connect(self, strut_id: int, side: Side, node_id: int) -> None:
        """Strut ``strut_id``'s connector ``side`` attaches to node ``node_id``.

        Repeating an event already in effect is a no-op.  Raises :class:`TopologyError` when that
        side is already attached to another node, or the other side is attached to the same node
        (a strut cannot span one node).
        """
        side = Side(side)
        node_id = self._check_node_id(node_id)
        strut_id = self._check_strut_id(strut_id)
        cur = self._side.get((strut_id, side))
        if cur == node_id:
            return
        if cur is not None:
            raise TopologyError(
                f"connect: strut {strut_id} {side.name} side is already attached to node {cur}; "
                f"disconnect it before attaching it to node {node_id}"
            )
        other = self._side.get((strut_id, side.other))
        if other == node_id:
            raise TopologyError(
                f"connect: strut {strut_id} {side.other.name} side is already on node {node_id}; "
                "a strut cannot connect to the same node twice"
            )
        self.add_node(node_id)
        self._remove_edge(strut_id)
        self._side[(strut_id, side)] = node_id
        self._add_edge(strut_id)
        self.version += 1

    def disconnect(self, strut_id: int, side: Side) -> None:
        """Strut ``strut_id``'s connector ``side`` detaches.  Raises when it is not attached."""
        side = Side(side)
        if (strut_id, side) not in self._side:
            raise TopologyError(f"disconnect: strut {strut_id} {side.name} side is not attached")
        self._remove_edge(strut_id)
        del self._side[(strut_id, side)]
        if (strut_id, side.other) in self._side:
            self._add_edge(strut_id)
        self.version += 1

    # ---------------------------------------------------------------- queries
    def attachment(self, strut_id: int, side: Side) -> int | None:
        """``node_id`` on that connector, or None when it is free."""
        return self._side.get((strut_id, side if type(side) is Side else Side(side)))

    def endpoint(self, strut_id: int, side: Side) -> NodeKey:
        """Vertex of 𝔾 at that connector: the node id, or ``VirtualNode(strut_id)`` when free."""
        self._check_in_graph(strut_id)
        nid = self._side.get((strut_id, Side(side)))
        return VirtualNode(strut_id) if nid is None else nid

    def endpoints(self, strut_id: int) -> tuple[NodeKey, NodeKey]:
        """``(lower, upper)`` vertices of strut ``strut_id`` (edge tail, edge head)."""
        return self.endpoint(strut_id, Side.LOWER), self.endpoint(strut_id, Side.UPPER)

    def reference_node(self, strut_id: int) -> int:
        """The strut filter's reference node (Sec. IV-B-2): the lower side's node if attached,
        else the upper side's."""
        self._check_in_graph(strut_id)
        lo = self._side.get((strut_id, Side.LOWER))
        if lo is not None:
            return lo
        return self._side[(strut_id, Side.UPPER)]

    def has_strut(self, strut_id: int) -> bool:
        return (strut_id, Side.LOWER) in self._side or (strut_id, Side.UPPER) in self._side

    def has_node(self, node_id: NodeKey) -> bool:
        """Whether node module ``node_id`` is in 𝔾 (O(1); ``node_id in nodes()`` is O(N))."""
        return not is_virtual(node_id) and node_id in self.graph

    def struts(self) -> list[int]:
        """Strut ids in 𝔾, sorted (computed once per :attr:`version`)."""
        if self._struts[0] != self.version:
            self._struts = (self.version, tuple(sorted({sid for sid, _ in self._side})))
        return list(self._struts[1])

    def nodes(self) -> list[int]:
        """Real node ids in 𝔾, sorted (computed once per :attr:`version`)."""
        if self._nodes[0] != self.version:
            real = sorted(k for k in self.graph.nodes if not is_virtual(k))
            self._nodes = (self.version, tuple(real))
        return list(self._nodes[1])

    def without(self, struts: Iterable[int]) -> Topology:
        """A copy of 𝔾 without the struts ``struts`` (every node kept); the copy's
        :attr:`version` starts at 0."""
        t = Topology()
        t.graph = self.graph.copy()
        t._side = dict(self._side)
        for sid in set(struts):
            if t.has_strut(sid):
                t._remove_edge(sid)
                t._side.pop((sid, Side.LOWER), None)
                t._side.pop((sid, Side.UPPER), None)
        return t

    def strut_count(self, node_id: int) -> int:
        """Number of strut connectors attached to node ``node_id`` (parallel struts count)."""
        if node_id not in self.graph:
            raise TopologyError(f"unknown node_id {node_id!r}")
        return int(self.graph.degree(node_id))

    def groups(self) -> list[set[NodeKey]]:
        """Interconnected groups (weakly connected components, virtual nodes included), ordered by
        their smallest real node id."""
        comps = [set(c) for c in nx.weakly_connected_components(self.graph)]
        return sorted(comps, key=lambda c: min(k for k in c if not is_virtual(k)))

    def default_root(self, group: Iterable[NodeKey]) -> int:
        """The group's default root: the real node with most struts, ties by smallest id."""
        real = [int(k) for k in group if not is_virtual(k)]  # type: ignore[call-overload]
        if not real:
            raise TopologyError("a group without a node module has no root")
        best: int = min(real, key=lambda k: (-int(self.graph.degree(k)), k))
        return best

    # -------------------------------------------------------------- internals
    def _add_edge(self, strut_id: int) -> None:
        lo, up = self.endpoints(strut_id)
        for k in (lo, up):
            if is_virtual(k):
                self.graph.add_node(k, virtual=True)
        self.graph.add_edge(lo, up, key=strut_id, strut_id=strut_id)

    def _remove_edge(self, strut_id: int) -> None:
        if not self.has_strut(strut_id):
            return
        lo, up = self.endpoints(strut_id)
        self.graph.remove_edge(lo, up, key=strut_id)
        for k in (lo, up):
            if is_virtual(k):
                self.graph.remove_node(k)

    def _check_in_graph(self, strut_id: int) -> None:
        if not self.has_strut(strut_id):
            raise TopologyError(f"unknown strut_id {strut_id!r} (no side attached)")

    @staticmethod
    def _check_node_id(node_id: object) -> int:
        return _as_id(node_id, "node_id")

    @staticmethod
    def _check_strut_id(strut_id: object) -> int:
        return _as_id(strut_id, "strut_id")


def _as_id(value: object, name: str) -> int:
    """``int(value)`` for an integer id (numpy integers included); TopologyError otherwise."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TopologyError(f"{name} must be an integer, got {value!r}")
    return int(value)
