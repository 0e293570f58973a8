"""The world's state: arrays and records of nodes, struts and connectors, and nothing else.

:class:`WorldState` is what a :class:`~freesn_sim.world.World` mutates and a
:class:`~freesn_sim.world.WorldView` reads: one row per module (node or strut, in the order they
were added) in the ``(m, 3, 3)`` orientation array ``r`` and the ``(m, 3)`` position array ``p``,
plus one :class:`Connector` record per strut side.  It has no physics; the maths over these
arrays is :mod:`freesn_sim.world.closure`.  Units are SI (m, s, rad) throughout.

Also here: the frame constants (:data:`GRAVITY`, :data:`Q_S_VU`, :data:`D_UPPER`), the module
kinds (:data:`NODE`, :data:`STRUT`) and the records a world hands out (:class:`VehicleSlip`,
:class:`StepReport`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent import quat
from freesn_agent.ids import Side
from freesn_agent.spec import ModuleSpec

if TYPE_CHECKING:
    from .closure import Topology

F64 = NDArray[np.float64]

GRAVITY: F64 = np.array([0.0, 0.0, -9.81])
"""Gravitational acceleration ``g`` in W (m/s²)."""

#: ``q_S_Vu``: the upper vehicle frame V^u in S (rotation π about x: y and z flipped, Sec. IV-A)
Q_S_VU: F64 = np.array([0.0, 1.0, 0.0, 0.0])
#: ``R_S_Vu = diag(1, −1, −1)``, the matrix of :data:`Q_S_VU` (its own inverse)
D_UPPER: F64 = np.diag([1.0, -1.0, -1.0])

NODE = "node"
STRUT = "strut"


@dataclass(frozen=True)
class VehicleSlip:
    """Ground-truth slip of one vehicle, accumulated since the world was built.

    ``wheel``: ``(2,)`` rad, left/right wheel angle turned minus the angle the vehicle actually
    rolled (Eq. 26 of its true relative motion) — what separates odometry from truth.
    ``lateral``: m, sideways distance the wheel contacts were dragged (rotation about V's x axis
    times ``r_n``).
    """

    wheel: F64
    lateral: float


@dataclass(frozen=True)
class StepReport:
    """What one :meth:`World.step <freesn_sim.world.World.step>` did."""

    time: float  # s, world time after the step
    closure_residual: float  # m, max over attachments of |p_S − p_N − σ l z_S|
    slip_speed_rms: float  # m/s, RMS contact slip speed over attached vehicles' wheels
    events: tuple[str, ...]  # "attach 3 upper 2", "detach 3 upper 2"
    stalled: tuple[tuple[int, Side], ...]  # lifters the closure could not follow this step


@dataclass
class Connector:
    """One strut side: where it is attached, its lifter and its vehicle's wheels."""

    node: int | None  # node id, or None: free (the paper's virtual node, Sec. IV-C)
    height: float  # m, magnet height
    height_cmd: float  # m
    wheel_cmd: F64 = field(default_factory=lambda: np.zeros(2))  # rad/s, clipped
    wheel_angle: F64 = field(default_factory=lambda: np.zeros(2))  # rad, true motor angle
    wheel_slip: F64 = field(default_factory=lambda: np.zeros(2))  # rad, cumulative
    lateral_slip: float = 0.0  # m, cumulative


class TruthToken:
    """What a world's truth was read at: equal tokens (``==``) mean that nothing a sensor reads
    changed in between (same :attr:`WorldState.version` and the same ``r`` / ``p`` arrays,
    which the world replaces rather than writes).  Holds the arrays, so an old token never
    matches a new array at a recycled address."""

    __slots__ = ("p", "r", "version")

    def __init__(self, st: WorldState) -> None:
        self.version, self.r, self.p = st.version, st.r, st.p

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, TruthToken)
            and self.version == other.version
            and self.r is other.r
            and self.p is other.p
        )

    __hash__ = None  # type: ignore[assignment]


Attachment = tuple[int, Side, int]
"""``(strut_id, side, node_id)`` of one attached connector."""


class WorldState:
    """Every number of a world (see the module docstring); attributes are public to the world
    package's modules, not to its users.

    Arrays (``m`` modules): ``r`` ``(m, 3, 3)`` ``R_W_module``; ``p`` ``(m, 3)`` m; ``fixed``,
    ``placed`` ``(m,)`` bool; ``v`` ``(m, 3)`` m/s mean velocity and ``acc`` ``(m, 3)`` m/s²
    acceleration over the last step; ``omega_b`` ``(m, 3)`` rad/s body-frame angular velocity over
    the last step.  Records: ``kind``/``ident`` per row, ``node_row``/``strut_row`` id → row,
    ``conn`` ``(strut_id, side)`` → :class:`Connector`, ``psi_h`` node id → H-frame yaw (rad),
    ``variation`` strut id → manufacturing variation.  Caches (``None`` = stale): ``q_cache``, the
    quaternions of ``r``; ``topo``, the attachment :class:`~freesn_sim.world.closure.Topology`.
    """

    def __init__(
        self,
        spec: ModuleSpec,
        *,
        attach_distance: float,
        attach_height: float,
        detach_height: float,
        closure_tol: float,
    ) -> None:
        self.spec = spec
        self.attach_distance = attach_distance  # m
        self.attach_height = attach_height  # m
        self.detach_height = detach_height  # m
        self.closure_tol = closure_tol  # m
        self.time = 0.0  # s
        self.residual = 0.0  # m, closure residual after the last step / settle
        self.n_steps = 0  # steps taken with at least one attachment
        #: bumped by every change of what a sensor reads (poses, rates, heights, wheel angles,
        #: connections): :class:`TruthToken`
        self.version = 0
        self.kind: list[str] = []
        self.ident: list[int] = []
        self.node_row: dict[int, int] = {}
        self.strut_row: dict[int, int] = {}
        self.r: F64 = np.zeros((0, 3, 3))
        self.q_cache: F64 | None = None
        self.p: F64 = np.zeros((0, 3))
        self.fixed: NDArray[np.bool_] = np.zeros(0, dtype=bool)
        self.placed: NDArray[np.bool_] = np.zeros(0, dtype=bool)
        self.v: F64 = np.zeros((0, 3))
        self.acc: F64 = np.zeros((0, 3))
        self.omega_b: F64 = np.zeros((0, 3))
        self.psi_h: dict[int, float] = {}
        self.conn: dict[tuple[int, Side], Connector] = {}
        self.variation: dict[int, Any] = {}
        self.topo: Topology | None = None

    def add_row(self, kind: str, ident: int, q: F64, p: F64, fixed: bool, placed: bool) -> int:
        """Append module ``(kind, ident)`` with orientation ``q`` ``(4,)`` (normalised here) and
        position ``p`` ``(3,)`` m, at rest; returns its row."""
        row = len(self.kind)
        self.kind.append(kind)
        self.ident.append(ident)
        self.r = np.concatenate([self.r, quat.to_matrix(quat.normalize(q))[None]])
        self.q_cache = None
        self.p = np.vstack([self.p, p[None]])
        self.fixed = np.append(self.fixed, fixed)
        self.placed = np.append(self.placed, placed)
        self.v = np.vstack([self.v, np.zeros((1, 3))])
        self.acc = np.vstack([self.acc, np.zeros((1, 3))])
        self.omega_b = np.vstack([self.omega_b, np.zeros((1, 3))])
        self.topo = None
        self.version += 1
        return row

    def row_n(self, node_id: int) -> int:
        """Row of node ``node_id``; ``ValueError`` if there is none."""
        try:
            return self.node_row[node_id]
        except KeyError:
            raise ValueError(f"unknown node id {node_id}") from None

    def row_s(self, strut_id: int) -> int:
        """Row of strut ``strut_id``; ``ValueError`` if there is none."""
        try:
            return self.strut_row[strut_id]
        except KeyError:
            raise ValueError(f"unknown strut id {strut_id}") from None

    def row(self, kind: str, ident: int) -> int:
        """Row of module ``(kind, ident)``: a node for ``kind == NODE``, else a strut."""
        return self.row_n(ident) if kind == NODE else self.row_s(ident)

    def connector(self, strut_id: int, side: Side) -> Connector:
        """The :class:`Connector` record ``(strut_id, side)``; ``ValueError`` for an unknown
        strut."""
        self.row_s(strut_id)
        return self.conn[(strut_id, Side(side))]

    def quats(self) -> F64:
        """``(m, 4)`` quaternions of ``r`` (``w ≥ 0``), cached until ``q_cache`` is cleared."""
        if self.q_cache is None:
            self.q_cache = quat.from_matrix(self.r) if len(self.r) else np.zeros((0, 4))
        return self.q_cache

    def attachments(self) -> list[Attachment]:
        """Sorted ``(strut_id, side, node_id)`` of every attached connector."""
        return sorted(
            (sid, side, c.node) for (sid, side), c in self.conn.items() if c.node is not None
        )

    def reaches(self, att: list[Attachment]) -> F64:
        """``(len(att),)`` m: ``l = spec.strut_reach_at(h)`` of each attachment's magnet height
        (``strut_reach + max(0, −h)``, for all of them in one expression)."""
        h = np.array([self.conn[(s, sd)].height for s, sd, _ in att], dtype=np.float64)
        out: F64 = self.spec.strut_reach + np.maximum(0.0, -h)
        return out

    def wheel_cmds(self, att: list[Attachment]) -> F64:
        """``(len(att), 2)`` rad/s: each attachment's commanded (clipped) wheel speeds."""
        return np.array([self.conn[(s, sd)].wheel_cmd for s, sd, _ in att])
