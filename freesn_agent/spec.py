"""FreeSN module specification (paper Table I and Sec. II-C), SI units.

One frozen dataclass, :data:`SPEC`, is the single source of the mechanical numbers; code takes a
``ModuleSpec`` argument defaulting to it, so a lab with different hardware passes its own.
Every value says where it comes from.  Values the paper does not give are marked *assumed* with the
reasoning, so that they can be replaced by measured ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass(frozen=True)
class MagnetArraySpec:
    """The connector's permanent-magnet array (paper Sec. II-C, Table I).

    Cylinders with axes along the strut z axis (normal to the node surface), laid out in a
    ``rows × cols`` grid in the connector plane; the middle columns are polarised opposite to the
    outer ones ("the middle four and the outer four of opposite polarity").
    """

    count: int = 8  # Table I "Magnet number"
    diameter: float = 0.010  # m, Table I "Magnet size D: 10 mm"
    height: float = 0.010  # m, Table I "Magnet size H: 10 mm"
    remanence: float = 1.47  # T, Table I "Magnet remanence 1.47 T (N52)"
    rows: int = 2  # assumed 2×4 layout (docs/ARCHITECTURE.md), rows along strut y
    cols: int = 4  # columns along strut x; the middle two columns are the "middle four"
    pitch: float = 0.010  # m, assumed: cylinders touching (centre pitch = diameter)

    def __post_init__(self) -> None:
        if self.rows * self.cols != self.count:
            raise ValueError(
                f"magnet array: rows×cols = {self.rows * self.cols} != count {self.count}"
            )


@dataclass(frozen=True)
class ModuleSpec:
    """Mechanical and electrical specification of node and strut modules (Table I)."""

    # --- node module ---
    node_radius: float = 0.060  # m, r_n: Table I "External diameter 120 mm"
    shell_thickness: float = 0.0008  # m, Table I "Spherical shell thickness 0.8 mm"
    sensor_depth: float = 0.007  # m, Table I "Magnetic sensor and node surface distance 7 mm"
    node_mass: float = 0.310  # kg, Table I "Module weight 310 g" (node)
    n_sensors: int = 42  # Sec. III-A: icosahedron vertices + edge midpoints

    # --- strut module ---
    strut_mass: float = 0.430  # kg, Table I "Module weight 430 g" (strut)
    strut_height: float = 0.077  # m, Table I "Module height 77 mm": connector face to face
    wheel_radius: float = 0.010  # m, r_w: Table I "Polyurethane wheel diameter 20 mm"
    # l_w is not in Table I. Assumed 40 mm: two N20 gear motors side by side with 20 mm wheels
    # straddle the 2×4 magnet array (20 mm wide), Fig. 1b proportions. Must be < 2·r_n (Eq. 7).
    wheel_interval: float = 0.040  # m, l_w (assumed, see above)
    caster_diameter: float = 0.008  # m, Table I "Caster ball diameter 8 mm"
    magnet: MagnetArraySpec = field(default_factory=MagnetArraySpec)
    magnet_height_min: float = -0.015  # m, Table I "Magnet height range [-15 mm, 10 mm]"
    magnet_height_max: float = 0.010  # m, Table I
    # Table I "Driver motor rated speed (No load) 20 RPM (12 V)" -> rad/s at the wheel
    wheel_speed_max: float = 20.0 * 2.0 * math.pi / 60.0
    lifter_speed: float = 0.00087  # m/s, Table I "Lifting mechanism rated speed 0.87 mm/s"
    # Sec. III-C: the magnetic bit rate "approximately 2 bits/s" at 12.6 V
    bit_rate: float = 2.0  # bit/s
    # Sec. III-B: the minimum central angle between two connectors (< 60°; NMS uses 55°)
    min_connector_angle: float = math.radians(55.0)
    # Holding limits of the magnetic connector (not in Table I; Sec. II-A: a connector lets go
    # when its magnets are "retracted until the attraction is small enough").  Assumed: an
    # attached connector lets go at 8 mm, a free one is pulled in from 5 mm (the simulated world's
    # detach/attach heights, freesn_sim/KINEMATICS.md); a strut uses them to know, from its own
    # lifter, that a side it retracted is no longer attached (issue 12, detach end to end).
    magnet_release_height: float = 0.008  # m
    magnet_capture_height: float = 0.005  # m

    def __post_init__(self) -> None:
        if not 0.0 < self.wheel_interval < 2.0 * self.node_radius:
            raise ValueError("wheel_interval must lie in (0, 2·node_radius) for Eq. 7")
        if self.magnet_height_min >= self.magnet_height_max:
            raise ValueError("magnet_height_min must be below magnet_height_max")
        if not (
            self.magnet_height_min
            < self.magnet_capture_height
            < self.magnet_release_height
            <= self.magnet_height_max
        ):
            raise ValueError("need magnet_height_min < capture < release ≤ magnet_height_max")

    @property
    def strut_reach(self) -> float:
        """l_S (m): node centre to strut centre at magnet height 0 (Alg. 1).

        The strut is radial to the node (Sec. IV-A), its centre half a module height above the
        node surface: ``r_n + H/2`` = 98.5 mm for Table I.  Magnet heights below zero lengthen
        the strut (Sec. II-A); see :meth:`strut_reach_at`.
        """
        return self.node_radius + 0.5 * self.strut_height

    def strut_reach_at(self, magnet_height: float) -> float:
        """l_S (m) when the attached connector's magnet height is ``magnet_height`` (m).

        Above zero the wheels carry the strut and l_S is constant; below zero the protruding
        magnets lift the wheels off the shell and the strut moves out by ``-magnet_height``.
        """
        return self.strut_reach + max(0.0, -magnet_height)

    @property
    def sensor_radius(self) -> float:
        """Distance (m) from the node centre to the sensor sites: r_n − 7 mm = 53 mm."""
        return self.node_radius - self.sensor_depth

    @property
    def shell_inner_radius(self) -> float:
        """Inner radius a (m) of the steel shell: r_n − t."""
        return self.node_radius - self.shell_thickness

    def summary(self) -> dict[str, float | int]:
        """Flat dict of the specification for printing (SI units)."""
        return {
            "node_radius_m": self.node_radius,
            "shell_thickness_m": self.shell_thickness,
            "sensor_depth_m": self.sensor_depth,
            "sensor_radius_m": self.sensor_radius,
            "n_sensors": self.n_sensors,
            "magnet_count": self.magnet.count,
            "magnet_diameter_m": self.magnet.diameter,
            "magnet_height_m": self.magnet.height,
            "magnet_remanence_T": self.magnet.remanence,
            "wheel_radius_m": self.wheel_radius,
            "wheel_interval_m": self.wheel_interval,
            "strut_reach_m": self.strut_reach,
            "magnet_height_min_m": self.magnet_height_min,
            "magnet_height_max_m": self.magnet_height_max,
            "wheel_speed_max_rad_s": self.wheel_speed_max,
            "lifter_speed_m_s": self.lifter_speed,
            "bit_rate_bit_s": self.bit_rate,
        }


SPEC = ModuleSpec()
