"""Every assumed number of the physics world, with its source: wheel motors, magnet holding,
friction, integration.

Section, table and figure numbers refer to Tu & Lam, "Configuration Identification for a Freeform
Modular Self-reconfigurable Robot – FreeSN".  Values the paper gives come from
:data:`freesn_agent.spec.SPEC` (Table I); everything here is either a datasheet figure (named) or
*assumed* (with the reasoning), so that measured values can replace it.  ``PHYSICS_WORLD.md``
discusses each one.  SI units throughout (N, m, s, rad, kg).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from freesn_agent.spec import SPEC, ModuleSpec

KGF_CM = 9.80665e-2  # N·m per kgf·cm


@dataclass(frozen=True)
class MotorParams:
    """One N20-class wheel gear motor (two per vehicle), as seen at the wheel.

    * ``no_load_speed``: Table I "Driver motor rated speed (No load) 20 RPM (12 V)"; the
      command is clipped there (as in the kinematic world).
    * ``gear_ratio``: ≈ 1000:1 — the ratio that brings a 12 V N20-size motor to Table I's 20 RPM
      (the Pololu Micro Metal Gearmotor line, the same 10×12 mm gearbox, lists 986.41:1 at 13 RPM
      for its 6 V low-power motor and 75.81:1 at 450 RPM for its 12 V HPCB motor, ≈ 34 RPM at
      1000:1).  Informational: the model works at the wheel.
    * ``stall_torque``: 5.5 kgf·cm (0.54 N·m) — Pololu "Micro Metal Gearmotors" datasheet
      (rev. 4.1, 2019), 1000:1 low-power row, stall torque extrapolated at nominal voltage.
      Informational: it exceeds what the gearbox survives (next item).
    * ``torque_limit``: 2.5 kgf·cm (0.245 N·m) — the same datasheet's recommended upper limit for
      instantaneous torque on its 380:1 and 1000:1 gearboxes; the motor driver is taken to limit
      the current there, so this is the most a wheel pushes before it **stalls**.  Cross-check: a
      typical N20 at 6 V, 1:100, stalls at ≈ 0.2–0.3 kgf·cm at ≈ 300 RPM; ten times the ratio
      gives ≈ 2–3 kgf·cm at ≈ 30 RPM.
    * ``stiffness`` / ``damping``: the speed loop as a spring–damper towards the integrated
      command, at the wheel (*assumed*, numerical): 1 N·m/rad (a 0.25 rad wind-up at the torque
      limit; ≈ 0.64 mm sag of a horizontal strut's centre under its own weight) and
      0.0015 N·m·s/rad (≈ 0.25 of critical on a node–strut pair).  A 1000:1 train is not
      back-drivable (cogging × ratio), so an idle wheel holds its angle: no creep.  The DC motor's
      own back-EMF slope (``stall_torque / no_load_speed`` = 0.26 N·m·s/rad) and the rotors'
      reflected inertia are left out: on the 0.7 g·m² spin of a node they would need a far
      shorter step (the damping is integrated explicitly, see ``ContactParams``), and the speed
      loop hides the droop below the torque limit anyway.
    """

    no_load_speed: float = SPEC.wheel_speed_max  # rad/s at the wheel
    gear_ratio: float = 1000.0
    stall_torque: float = 5.5 * KGF_CM  # N·m at the wheel (extrapolated)
    torque_limit: float = 2.5 * KGF_CM  # N·m at the wheel
    stiffness: float = 1.0  # N·m/rad at the wheel
    damping: float = 0.0015  # N·m·s/rad at the wheel


@dataclass(frozen=True)
class MagnetParams:
    """Magnet attraction of a connector to a node and the friction it buys.

    * ``holding_force``: 140 N at contact — paper Fig. 2a (the simulated attraction of the
      8 × N52 D10×H10 array to the 0.8 mm steel shell).  Basis check: one N52 D10×H10 cylinder pulls
      ≈ 40 N off thick steel (vendor pull-force tables), eight ≈ 320 N; a 0.8 mm sheet saturates
      (``freesn_sim/PHYSICS.md``) and carries well under half of that flux.
    * ``decay_length``: 3.5 mm (*assumed*): the attraction falls as ``exp(−h/λ)`` with the magnet
      height ``h > 0`` (the gap grows with it), so that at the kinematic world's ``detach_height``
      (8 mm) it is ≈ 10 % (14 N, "small enough", Sec. II-A) and at ``attach_height`` (5 mm)
      ≈ 24 % (34 N, still ≈ 8× the strut's weight: it pulls a connector in).
    * ``supports``: 4 (*assumed*): the normal force (attraction plus any compression of the joint)
      is shared evenly by the two wheels and the two caster balls (Table I, 8 mm).
    * ``mu_wheel``: 0.5 (*assumed*): dry polyurethane on steel, commonly quoted 0.4–0.6.
    * ``mu_magnet``: 0.3 (*assumed*): the nickel-plated magnet faces on steel, when the magnets
      protrude (``h < 0``) and lift the wheels off the shell (Sec. II-A).
    """

    holding_force: float = 140.0  # N at h <= 0
    decay_length: float = 0.0035  # m
    supports: int = 4
    mu_wheel: float = 0.5
    mu_magnet: float = 0.3

    def force(self, height: float) -> float:
        """Attraction (N) at magnet height ``height`` (m): ``F0`` at or below 0, then
        ``F0·exp(−h/λ)``."""
        return self.holding_force * math.exp(-max(0.0, height) / self.decay_length)


@dataclass(frozen=True)
class ContactParams:
    """Ground, bodies and constraint softness.

    * ``mu_ground``: 0.4 (*assumed*): a steel sphere or the strut housing on a table (steel on
      wood / laminate, 0.2–0.6).
    * ``steel_density``: 7850 kg/m³ (low-carbon steel, handbook value): the node's mass is split
      into its 0.8 mm shell (Table I; 0.280 kg) and the electronics inside (the rest of Table I's
      310 g, taken as a uniform ball of the sensor radius).
    * ``strut_width``: 50 mm (*assumed*): the strut housing's square cross-section (Table I gives
      only its 77 mm height; the 40 mm wheel interval plus the wheels).  A box of Table I's 430 g.
    * ``timestep``: 2 ms MuJoCo step (semi-implicit Euler) at most, shorter on a crowded node
      (:func:`freesn_sim.physics.drive.stable_timestep`: half the stability bounds of the drives'
      springs and explicit dampers adding up on the light node spin — 1.66 ms for four
      connectors).  MuJoCo's implicit integrators were tried and rejected: their implicit
      actuator damping is not seen by the constraint solver, and a connector's joint then opened
      0.56 mm under a heavy arm, against 0.014 mm with Euler;
      ``constraint_timeconst``: 4 ms (twice the step, MuJoCo's stability floor) for the connector
      joints, the holds and the ground contacts, with impedance ``solimp`` (0.99, 0.999, 1 mm):
      hard constraints, so that a connector's joint stays well inside 0.5 mm under load.
    """

    mu_ground: float = 0.4
    steel_density: float = 7850.0  # kg/m³
    strut_width: float = 0.050  # m
    timestep: float = 0.002  # s
    constraint_timeconst: float = 0.004  # s
    solimp: tuple[float, float, float] = (0.99, 0.999, 0.001)


@dataclass(frozen=True)
class PhysicsParams:
    """All parameters of a :class:`~freesn_sim.physics.world.PhysicsWorld`.

    ``lateral_stiffness`` (N·m/rad) / ``lateral_damping`` (N·m·s/rad): the wheels' sideways grip
    about the vehicle's x axis, a spring–damper up to the friction limit (*assumed*, numerical as
    the motor's: 50 N·m/rad — 0.04 rad of give at the 2 N·m limit —, 0.08 N·m·s/rad).
    ``capture_speed`` (m/s): how fast the magnets pull a captured connector's joint onto the node
    centre (*assumed* 10 mm/s: the 8 mm capture distance of the kinematic world closes in 0.8 s).
    ``lifter_stall_violation`` (m): a lifter lengthening an attached strut stalls when its joint
    is strained beyond this (the structure cannot follow: the lifter's force limit is not
    modelled, Table I gives only its speed).
    ``ground_tolerance`` (m): a scenario node marked ``fixed`` whose centre is within this of
    ``r_n`` above the table rests on it, held by friction only; any other fixed module is welded
    to the world (a stand or the counterweight base of Sec. VII).
    """

    motor: MotorParams = field(default_factory=MotorParams)
    magnet: MagnetParams = field(default_factory=MagnetParams)
    contact: ContactParams = field(default_factory=ContactParams)
    lateral_stiffness: float = 50.0
    lateral_damping: float = 0.08
    capture_speed: float = 0.010
    lifter_stall_violation: float = 0.0002
    ground_tolerance: float = 0.001
    gravity: bool = True


DEFAULT_PARAMS = PhysicsParams()


def node_inertia(spec: ModuleSpec = SPEC, contact: ContactParams | None = None) -> float:
    """Principal moment of inertia (kg·m²) of a node about its centre: the steel shell
    (``2/5 m (b⁵ − a⁵)/(b³ − a³)``) plus the remaining mass as a uniform ball of the sensor
    radius.  ≈ 7.1e-4 kg·m² for Table I."""
    c = contact or ContactParams()
    b, a = spec.node_radius, spec.shell_inner_radius
    shell = c.steel_density * 4.0 / 3.0 * math.pi * (b**3 - a**3)
    shell = min(shell, spec.node_mass)
    rest = spec.node_mass - shell
    i_shell = 0.4 * shell * (b**5 - a**5) / (b**3 - a**3)
    return i_shell + 0.4 * rest * spec.sensor_radius**2


def strut_inertia(
    spec: ModuleSpec = SPEC, contact: ContactParams | None = None
) -> tuple[float, ...]:
    """``(Ixx, Iyy, Izz)`` kg·m² of a strut: a uniform box of Table I's mass and height and the
    assumed square width."""
    c = contact or ContactParams()
    m, w, h = spec.strut_mass, c.strut_width, spec.strut_height
    side = m / 12.0 * (w * w + h * h)
    return (side, side, m / 12.0 * 2.0 * w * w)
