"""Magnetic field of connector magnet arrays at a node's 42 sensors.

* Free space: the field of each cylinder magnet from magpylib's analytical solution
  (``magpylib.func.cylinder_field``, magpylib ≥ 6), superposed over magnets and arrays.
* Shell: :class:`freesn_sim.shell.ShellModel` (linear transmission + saturation), applied to the
  sum of all sources, so several arrays interact through the shell's saturation.
* Earth: a uniform field given in the world frame, rotated into the node frame by the node's
  world rotation ``R_w_n`` and passed through the same shell model.

This is the reference (≈ 0.35 s CPU per node frame with one array, 1.2 s with five).  For fields
at every step — moving connectors, swarms, evaluations — :class:`freesn_sim.posefield.
PoseFieldModel` serves the same model from per-connector tables (PHYSICS.md gives its error).

Geometry of one array (PHYSICS.md, "Magnet array"): the array is flat, in the tangent plane of the
node at ``p_n``; its frame is the connector's vehicle frame V (:func:`freesn_agent.frames.
vehicle_matrix`: z = outward normal p_n, x forward at the heading).  Cylinders have their axes
along z; ``rows`` along V's y, ``cols`` along V's x at ``pitch`` spacing, centred on the array
centre.  The array centre lies on p_n at radius ``r_n + gap + H/2`` with the *gap* between the
magnets' faces and the shell ``gap = max(0, magnet_height + height_offset)``: at negative magnet
heights the magnets touch the shell and the strut is pushed out instead (Sec. II-B,
``ModuleSpec.strut_reach_at``), so the field no longer changes.  Polarity: the middle columns are
polarised towards the node (−z_V, their north poles face the shell), the outer columns away from it
(+z_V); |polarisation| = remanence (Table I, 1.47 T) × the strut's per-magnet scale.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import magpylib
import numpy as np
from numpy.typing import ArrayLike, NDArray

from freesn_agent.frames import vehicle_matrix
from freesn_agent.grid import grid
from freesn_agent.ids import Side
from freesn_agent.quat import from_rotvec, to_matrix
from freesn_agent.spec import SPEC, ModuleSpec

from .shell import ShellModel
from .variation import StrutVariation

F64 = NDArray[np.float64]

#: Earth's field in the world frame (T): x east, y north, z up.  IGRF-13 at Shenzhen
#: (22.6° N, 114.0° E, where the paper's lab is), 2020: horizontal 37.6 µT towards north
#: (declination −3° ignored), vertical 25.6 µT downwards; |B| = 45.5 µT.
EARTH_FIELD_W = np.array([0.0, 37.6e-6, -25.6e-6])

#: +1: the middle columns' north poles face the node (polarisation −z_V); −1 the reverse.
MIDDLE_TOWARDS_NODE = 1.0

#: Computation frame of the shell model in the node frame: a fixed generic rotation so that no
#: sensor site lies on its polar axis (the spherical-harmonic evaluation is singular there).
R_N_C = to_matrix(from_rotvec(np.array([0.31, -0.23, 0.17])))


def magnet_layout(spec: ModuleSpec = SPEC) -> tuple[F64, F64]:
    """Magnet centres ``(n, 3)`` in the array frame (V, origin at the array centre) and the sign
    ``(n,)`` of each magnet's polarisation along z_V (middle columns ``−MIDDLE_TOWARDS_NODE``).

    Index ``row * cols + col``; rows along y, cols along x.
    """
    m = spec.magnet
    ys = (np.arange(m.rows) - 0.5 * (m.rows - 1)) * m.pitch
    xs = (np.arange(m.cols) - 0.5 * (m.cols - 1)) * m.pitch
    centres = np.array([[x, y, 0.0] for y in ys for x in xs])
    lo, hi = m.cols // 4, m.cols - m.cols // 4  # middle half of the columns
    middle = np.array([lo <= c < hi for _ in range(m.rows) for c in range(m.cols)])
    sign = np.where(middle, -MIDDLE_TOWARDS_NODE, MIDDLE_TOWARDS_NODE)
    return centres, sign


@dataclass(frozen=True)
class ArrayPose:
    """One connector's magnet array on a node.

    ``p_n (3,)`` unit vector (node frame) towards the array centre (N_i p̂_j); ``heading`` (rad) of
    the connector's vehicle (:func:`freesn_agent.frames.vehicle_matrix`); ``magnet_height`` (m),
    Table I range [−15 mm, 10 mm], 0 = magnets touching the shell; ``variation`` the strut's
    manufacturing variation and ``side`` which of its two connectors this is.
    """

    p_n: F64
    heading: float
    magnet_height: float
    variation: StrutVariation = field(default_factory=StrutVariation.nominal)
    side: Side = Side.LOWER

    def gap(self) -> float:
        """Distance (m) from the magnets' faces (nominal) to the shell's outer surface."""
        return max(0.0, self.magnet_height + self.variation.side(self.side)[2])

    def R_n_v(self) -> F64:
        """Rotation ``(3, 3)`` array/vehicle frame → node frame."""
        p = np.asarray(self.p_n, dtype=np.float64)
        p = p / np.linalg.norm(p)
        out: F64 = vehicle_matrix(p, np.asarray(self.heading, dtype=np.float64))
        return out


def array_sources(pose: ArrayPose, spec: ModuleSpec = SPEC) -> tuple[F64, F64, F64]:
    """``(R_n_v (3, 3), centres_v (n, 3) m, pol_z (n,) T)`` of one array.

    ``centres_v`` are the magnet centres in the array frame *with origin at the node centre*
    (so z is the radius of the array plane); ``pol_z`` the polarisation along z_V.
    """
    layout, sign = magnet_layout(spec)
    scale, offset, _ = pose.variation.side(pose.side)
    centre_r = spec.node_radius + pose.gap() + 0.5 * spec.magnet.height
    centres = layout + offset + np.array([0.0, 0.0, centre_r])
    pol = sign * spec.magnet.remanence * scale
    return pose.R_n_v(), centres, pol


def free_field(arrays: Sequence[ArrayPose], points_n: ArrayLike, spec: ModuleSpec = SPEC) -> F64:
    """Free-space field ``(n, 3)`` (T, node frame) of ``arrays`` at ``points_n (n, 3)`` (m).

    Each array is evaluated in its own frame (cylinder axes along z, so magpylib needs no
    rotation) and rotated back into the node frame.
    """
    pts = np.asarray(points_n, dtype=np.float64).reshape(-1, 3)
    out = np.zeros_like(pts)
    dims = np.array([spec.magnet.diameter, spec.magnet.height])
    for pose in arrays:
        R, centres, pol = array_sources(pose, spec)
        pv = pts @ R  # node -> array frame
        k = len(centres)
        obs = np.repeat(pv, k, axis=0)
        pos = np.tile(centres, (len(pv), 1))
        pz = np.tile(pol, len(pv))
        pols = np.zeros((len(obs), 3))
        pols[:, 2] = pz
        b = magpylib.func.cylinder_field(  # type: ignore[no-untyped-call]
            "B", obs, np.broadcast_to(dims, (len(obs), 2)), pols, pos, squeeze=False
        )
        out += b.reshape(len(pv), k, 3).sum(axis=1) @ R.T
    return out


def resolve_shell(shell: bool | ShellModel, spec: ModuleSpec = SPEC) -> ShellModel | None:
    """The shell model a ``shell`` argument asks for: ``True`` the default model, ``False`` none
    (free space), or the given :class:`ShellModel`."""
    if shell is True:
        return ShellModel(spec=spec)
    if shell is False:
        return None
    return shell


def sensor_points(spec: ModuleSpec = SPEC) -> F64:
    """Sensor positions ``(42, 3)`` (m, node frame): the grid sites at the sensor radius."""
    out: F64 = grid().sites * spec.sensor_radius
    return out


class NodeFieldModel:
    """Field at one node's sensors from the arrays on it, the shell and the earth's field.

    ``shell``: ``True`` (default :class:`ShellModel`), ``False`` (free space) or a
    :class:`ShellModel`.  ``earth_field_w (3,)`` T in the world frame (default
    :data:`EARTH_FIELD_W`, 45.5 µT).
    """

    def __init__(
        self,
        spec: ModuleSpec = SPEC,
        shell: bool | ShellModel = True,
        earth_field_w: ArrayLike = EARTH_FIELD_W,
    ) -> None:
        self.spec = spec
        self.shell = resolve_shell(shell, spec)
        self.earth_field_w = np.asarray(earth_field_w, dtype=np.float64).reshape(3)
        self._sensors = sensor_points(spec)

    def earth_field_n(self, R_w_n: F64 | None) -> F64:
        """Earth's field ``(3,)`` in the node frame (``R_w_n`` None: node frame = world)."""
        if R_w_n is None:
            return self.earth_field_w.copy()
        out: F64 = np.asarray(R_w_n, dtype=np.float64).T @ self.earth_field_w
        return out

    def field_at(
        self, arrays: Sequence[ArrayPose], points_n: ArrayLike, R_w_n: F64 | None = None
    ) -> F64:
        """Field ``(n, 3)`` (T, node frame) at ``points_n (n, 3)`` (m), inside the shell
        (r < a) when the shell is on; incl. the earth's field."""
        pts = np.asarray(points_n, dtype=np.float64).reshape(-1, 3)
        be = self.earth_field_n(R_w_n)
        if self.shell is None:
            return free_field(arrays, pts, self.spec) + be

        def source(p: F64) -> F64:
            return free_field(arrays, p, self.spec) + be

        return self.shell.interior_field(source, pts, R_N_C)

    def field_at_sensors(self, arrays: Sequence[ArrayPose], R_w_n: F64 | None = None) -> F64:
        """Field ``(42, 3)`` (T, NODE frame) at the sensors, incl. the earth's field."""
        return self.field_at(arrays, self._sensors, R_w_n)
