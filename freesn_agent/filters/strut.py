"""Strut orientation filter (paper Sec. IV-B-2, Eq. 8–15, Appendix A, Fig. 8).

Estimates ``q_h_s`` — the strut frame S relative to the horizontal frame H of its *reference node* —
in the Madgwick framework (Eq. 8): integrate the fused relative angular velocity ``S ω̄_S`` and step
down the normalised gradient of ``½‖f‖²`` (Eq. 9), where ``f`` stacks

* ``f_g`` (Eq. 10/27): the vertical expressed in S against the normalised accelerometer, and
* ``f_z`` (Eq. 11/28): S's z axis expressed in H against the magnetic measurement ``z_meas_h``,

with the simplified Jacobians of Eq. 29/30 and the gradient of Eq. 12.

Angular velocity (Eq. 13–15): wheel odometry gives ``S_N ω^odom`` (Eq. 13, by the connected side);
the gyros give ``S_N ω^gyro = ω_S^gyro − R_s_n ω_N^gyro``; gyrodometry (Eq. 14) keeps the odometry
unless it disagrees with the gyros by ``Ω_th`` or more (slip) and is applied to the vertical
component only (Eq. 15): ``H ω̄ = (R_h_s ω_S^gyro)∘[1,1,0] + (R_h_s ω^go)∘[0,0,1]``.

Reference node (Sec. IV-B-2): the node on the only attached connector, or the *lower* connector's
node when both are attached (:func:`select_reference`).

Rates: the localisation runs slower than the IMU.  Each localisation sample's gradient step is
weighted by the time since the previous one (so the correction rate stays β); between samples the
filter integrates only.  (Correcting with gravity alone on the samples in between would let
Madgwick's fixed-size normalised steps on ``f_g`` outweigh ``f_z`` by the rate ratio.)

Two corrections (``correction``):

* ``Correction.PAPER`` — the paper's Eq. 12: one normalised gradient step on ``f_g`` and ``f_z``
  together, so the localisation error pulls the tilt as well as the heading;
* ``Correction.HEADING`` (default) — the accelerometer owns the tilt (Eq. 27/29 alone, every IMU
  step, rate β) and the localisation vector corrects only what gravity cannot: the rotation about
  H's vertical (the yaw component of Eq. 28's gradient, as VQF treats its magnetometer).  The
  step is ``Δψ = k_ψ·t_c·h_e·h_m·δ`` (δ the azimuth difference of the estimated and measured strut
  axes projected on the horizontal plane, ``h_e``, ``h_m`` their horizontal norms, ``t_c`` the
  time weight below): the gradient of ``½‖f_z‖²`` along the yaw for small δ, so it fades as the
  axis nears vertical, where the azimuth carries no information.

Near-vertical strut axis: when ``z_meas_h`` is within ``vertical_threshold`` of ±vertical, ``f_z``
and ``f_g`` constrain the same direction and the yaw is unobservable — the filter degrades to a
6-axis (gyro + gravity) filter, as the paper warns; the estimate reports ``Status.DEGRADED_6AXIS``.

Hot path in scalar floats (no numpy) so it runs ≥ 20k updates/s on one core and on 32-bit ARM.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from ..ids import Side
from ..quat import rotate3
from ..spec import SPEC, ModuleSpec
from .common import Status, VecLike, unit_quat
from .node import ACCEL_RANGE, GYRO_RANGE

Quat = tuple[float, float, float, float]
Vec3 = tuple[float, float, float]


class Correction(enum.Enum):
    """How the localisation vector corrects the strut filter (module docstring)."""

    #: Eq. 12: ``f_g`` and ``f_z`` stacked in one normalised gradient step (the paper)
    PAPER = "paper"
    #: tilt from gravity (Eq. 27/29) only, the localisation vector (Eq. 28) corrects the heading
    HEADING = "heading"


class OmegaSource(enum.IntEnum):
    """Which relative angular velocity gyrodometry (Eq. 14) used for the vertical component."""

    ODOMETRY = 0
    GYRO = 1


@dataclass(frozen=True, slots=True)
class StrutEstimate:
    """One strut-filter output.

    ``q_h_s``: ``[w,x,y,z]`` S → H of the reference node; ``status``; ``reference``: the side whose
    node is the reference; ``omega_source``: the gyrodometry choice; ``omega_go_s``: ``S_N ω^go``
    (rad/s, strut frame, Eq. 14), the relative angular velocity the yaw filter needs (Eq. 17);
    ``z_used``: whether a magnetic measurement corrected this update.
    """

    q_h_s: Quat
    status: Status
    reference: Side
    omega_source: OmegaSource
    omega_go_s: Vec3
    z_used: bool

    @property
    def z_est_h(self) -> Vec3:
        """``H ẑ_S``: the estimated strut z axis in H (third column of ``R_h_s``)."""
        w, x, y, z = self.q_h_s
        return 2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)

    @property
    def degraded(self) -> bool:
        """True when the strut axis was near vertical (6-axis only, yaw unobservable)."""
        return self.status is Status.DEGRADED_6AXIS


def select_reference(lower_attached: bool, upper_attached: bool) -> Side | None:
    """Reference node side (Sec. IV-B-2): the lower connector's node when both are attached."""
    if lower_attached:
        return Side.LOWER
    if upper_attached:
        return Side.UPPER
    return None


def z_meas_h(p_n: VecLike, side: Side, q_h_n: VecLike) -> Vec3:
    """``H z̄_S`` from a localisation result (Sec. IV-A): ``N z̄_S = ±p_n`` rotated by ``q_h_n``.

    ``p_n`` (3,) unit vector to the array centre in the node frame; ``side``: the array's connector
    (+p_n for the lower array, −p_n for the upper); ``q_h_n`` the node filter's estimate.
    """
    sg = side.z_sign
    vx, vy, vz = sg * float(p_n[0]), sg * float(p_n[1]), sg * float(p_n[2])
    return rotate3(q_h_n, (vx, vy, vz))


def initial_orientation(accel_s: VecLike, z_h: VecLike | None) -> Quat:
    """``q_h_s`` from one accelerometer sample (S) and a measured strut axis in H (TRIAD).

    Gravity is the primary vector; the strut axis fixes the yaw unless it is (near) vertical or
    absent, in which case the yaw is zero (shortest-arc tilt).
    """
    import numpy as np

    from .. import quat

    up_s = np.asarray(accel_s, dtype=float)
    up_s = up_s / np.linalg.norm(up_s)
    q_tilt = quat.from_two_vectors(up_s, [0.0, 0.0, 1.0])  # S → tilt frame with z up
    if z_h is not None:
        zh = np.asarray(z_h, dtype=float)
        zt = quat.rotate(q_tilt, [0.0, 0.0, 1.0])  # S's z in the tilted frame
        a = math.atan2(zt[1], zt[0])
        b = math.atan2(zh[1], zh[0])
        if math.hypot(zh[0], zh[1]) > 1e-3 and math.hypot(zt[0], zt[1]) > 1e-3:
            q_tilt = quat.mul(quat.yaw_quat(b - a), q_tilt)
    w, x, y, z = (float(c) for c in q_tilt)
    return w, x, y, z


class StrutFilter:
    """Strut orientation filter of Sec. IV-B-2 (one per strut, referenced to one node).

    Parameters
    ----------
    gain:
        β of Eq. 8 (rad/s).  The default 0.005 is the best of 0.005/0.01/0.02 on the simulated
        helix (``freesn eval filters``); a larger β follows the magnetic measurement faster and
        its noise more.
    omega_th:
        Ω_th of Eq. 14 (rad/s): odometry is trusted while it agrees with the gyros this well.
        0.02 sits just above the odometry's count quantisation at 100 Hz (8344 counts/rev).
    vertical_threshold:
        Angle (rad) from ±vertical under which ``z_meas_h`` is declared uninformative for yaw
        (``Status.DEGRADED_6AXIS``).
    q0:
        Initial ``q_h_s``; ``None`` initialises from the first valid sample that carries a
        magnetic measurement (:func:`initial_orientation`).
    spec:
        Module geometry for the odometry (Eq. 7/13).
    max_dt, gyro_range, accel_range, wheel_range:
        Plausibility limits (s, rad/s, m/s², rad/s); violating samples are rejected.
    z_timeout:
        Seconds without a magnetic measurement after which the filter corrects with gravity
        alone every step (``Status.DEGRADED_6AXIS``).
    max_correction_dt:
        Cap (s) on the time weight a single localisation sample's correction carries.
    correction:
        :class:`Correction` (or its value): ``"heading"`` (default) or the paper's ``"paper"``.
    heading_gain:
        ``k_ψ`` (1/s) of the heading correction (``Correction.HEADING`` only): the heading follows
        the localisation with time constant ≈ 1/(k_ψ·h²) (h: the horizontal norm of the strut
        axis).
    odometry_memory:
        > 0 estimates the odometry parameters online (:attr:`odometry_scale`, forgetting time in
        s): the forward and steering rows of Eq. 7 are fitted to the gyro relative rate on the
        steps gyrodometry trusts the odometry; 0 (default) keeps the nominal Eq. 7.
    """

    __slots__ = (
        "_a2",
        "_cv",
        "_g2",
        "_heading",
        "_hw",
        "_kf",
        "_ks",
        "_odo",
        "_since",
        "_vertical",
        "_w2",
        "gain",
        "heading_gain",
        "max_correction_dt",
        "max_dt",
        "odometry_memory",
        "omega_th",
        "q",
        "reference",
        "vertical_threshold",
        "z_timeout",
    )

    def __init__(
        self,
        gain: float = 0.005,
        omega_th: float = 0.02,
        vertical_threshold: float = math.radians(10.0),
        q0: VecLike | None = None,
        spec: ModuleSpec = SPEC,
        max_dt: float = 0.5,
        gyro_range: float = GYRO_RANGE,
        accel_range: float = ACCEL_RANGE,
        wheel_range: float = 100.0,
        z_timeout: float = 0.5,
        max_correction_dt: float = 0.2,
        odometry_memory: float = 0.0,
        correction: Correction | str = Correction.HEADING,
        heading_gain: float = 0.5,
    ) -> None:
        if not gain >= 0.0:
            raise ValueError("gain must be >= 0")
        if not odometry_memory >= 0.0:
            raise ValueError("odometry_memory must be >= 0")
        if not omega_th > 0.0:
            raise ValueError("omega_th must be > 0")
        if not heading_gain >= 0.0:
            raise ValueError("heading_gain must be >= 0")
        self.gain = float(gain)
        self.heading_gain = float(heading_gain)
        self._heading = Correction(correction) is Correction.HEADING
        self.omega_th = float(omega_th)
        self.vertical_threshold = float(vertical_threshold)
        self._cv = math.cos(self.vertical_threshold)
        self.max_dt = float(max_dt)
        self._g2 = float(gyro_range) ** 2
        self._a2 = float(accel_range) ** 2
        self._w2 = float(wheel_range) ** 2
        r_w, l_w, r_n = spec.wheel_radius, spec.wheel_interval, spec.node_radius
        self._kf = r_w / math.sqrt(4.0 * r_n * r_n - l_w * l_w)  # Eq. 7, forward row
        self._ks = r_w / l_w  # Eq. 7, steering row
        self.z_timeout = float(z_timeout)
        self.max_correction_dt = float(max_correction_dt)
        self.odometry_memory = float(odometry_memory)
        # Σ of², Σ of·ω_y, Σ os², Σ os·ω_z of the odometry-parameter fit (forgetting)
        self._odo = [0.0, 0.0, 0.0, 0.0]
        self._since = 0.0
        self._hw = 0.0  # heading information accumulated since the last (re-)initialisation
        self._vertical = False
        self.reference: Side | None = None
        self.q: Quat | None = None
        if q0 is not None:
            self.reset(q0)

    @property
    def correction(self) -> Correction:
        """The correction in use (:class:`Correction`)."""
        return Correction.HEADING if self._heading else Correction.PAPER

    def reset(self, q0: VecLike | None = None, reference: Side | None = None) -> None:
        """Set (or with ``None`` forget) the orientation ``q_h_s`` and the reference side."""
        self.reference = reference
        if q0 is None:
            self.q = None
            return
        self.q = unit_quat(q0)
        self._hw = math.inf  # a given orientation counts as settled (no running-mean start)

    def update(
        self,
        gyro_s: VecLike,
        accel_s: VecLike,
        wheels: VecLike,
        q_h_n: VecLike,
        gyro_n: VecLike,
        z_h: VecLike | None,
        dt: float,
        side: Side = Side.LOWER,
    ) -> StrutEstimate:
        """One update.

        Parameters
        ----------
        gyro_s, accel_s:
            Strut IMU sample (3,) in S: rad/s and specific force (any unit, normalised here).
        wheels:
            ``(ω_l, ω_r)`` (rad/s) of the vehicle on the reference ``side`` (from its encoders).
        q_h_n, gyro_n:
            The reference node's filter estimate ``q_h_n`` (4,) and its gyro sample (3,) rad/s in N.
        z_h:
            ``z_meas_h`` (3,) unit strut axis in H from magnetic localisation (:func:`z_meas_h`),
            or ``None`` when no new localisation arrived this step (gravity-only correction).
        dt:
            Time step (s).
        side:
            Which connector touches the reference node (:func:`select_reference`).  A change of
            reference re-initialises the filter (the H frame is another node's).
        """
        gx, gy, gz = (float(c) for c in gyro_s)
        ax, ay, az = (float(c) for c in accel_s)
        wl, wr = float(wheels[0]), float(wheels[1])
        nw, nx, ny, nz = (float(c) for c in q_h_n)
        hx, hy, hz = (float(c) for c in gyro_n)
        dt = float(dt)
        s = gx + gy + gz + ax + ay + az + wl + wr + nw + nx + ny + nz + hx + hy + hz + dt
        ref = self.reference if self.reference is not None else side
        if (
            s - s != 0.0
            or not 0.0 < dt <= self.max_dt
            or gx * gx + gy * gy + gz * gz > self._g2
            or hx * hx + hy * hy + hz * hz > self._g2
            or wl * wl + wr * wr > self._w2
            or not 0.0 < ax * ax + ay * ay + az * az <= self._a2
            or abs(nw * nw + nx * nx + ny * ny + nz * nz - 1.0) > 1e-3
        ):
            return self._estimate(Status.REJECTED, ref, OmegaSource.GYRO, (0.0, 0.0, 0.0), False)
        z_bad = False
        if z_h is not None:
            zx, zy, zz = (float(c) for c in z_h)
            zs = zx + zy + zz
            if zs - zs != 0.0 or abs(zx * zx + zy * zy + zz * zz - 1.0) > 0.1:
                # a bad magnetic sample loses only the f_z correction: the gyro / odometry
                # integral and the gravity step still run (Status.GYRO_ONLY)
                z_h, z_bad = None, True
        if self.reference is not None and side is not self.reference:
            # the H frame belongs to another node now: start over from the measurements
            self.q = None
        self.reference = side
        q = self.q
        if q is None:
            if z_h is None:
                # the yaw needs the strut axis: wait for the first localisation
                return self._estimate(
                    Status.UNINITIALISED, side, OmegaSource.GYRO, (0.0, 0.0, 0.0), False
                )
            self.q = initial_orientation((ax, ay, az), (zx, zy, zz))
            self._hw = 0.0
            return self._estimate(
                Status.UNINITIALISED, side, OmegaSource.GYRO, (0.0, 0.0, 0.0), z_h is not None
            )
        w, x, y, z = q

        # --- Eq. 13: wheel odometry, S_N ω^odom in S (lower: [0, f, s]; upper: [0, −f, −s]) ---
        of = self._kf * (wl + wr)
        osr = self._ks * (wr - wl)
        if side is Side.UPPER:
            of, osr = -of, -osr
        # --- Eq. 14: gyro relative rate S_N ω^gyro = ω_S − R_s_h R_h_n ω_N ---
        vx, vy, vz = rotate3((nw, nx, ny, nz), (hx, hy, hz))  # node rate in H
        vx, vy, vz = rotate3((w, -x, -y, -z), (vx, vy, vz))  # ... in S
        rx, ry, rz = gx - vx, gy - vy, gz - vz
        if self.odometry_memory > 0.0:
            # odometry parameters (ref. [57]): scale the forward and steering rows of Eq. 7 by
            # the least-squares ratio of the gyro rate to the odometry over slip-free steps
            cf, cs = self.odometry_scale
            of, osr = cf * of, cs * osr
        ex, ey, ez = 0.0 - rx, of - ry, osr - rz
        if ex * ex + ey * ey + ez * ez < self.omega_th * self.omega_th:
            ox, oy, oz, src = 0.0, of, osr, OmegaSource.ODOMETRY
            if self.odometry_memory > 0.0:
                self._fit_odometry(of / cf, osr / cs, ry, rz, dt)
        else:
            ox, oy, oz, src = rx, ry, rz, OmegaSource.GYRO
        # --- Eq. 15 on the vertical only: ω̄_S = ω_S^gyro + (u·(ω^go − ω_S^gyro)) u, u = up in S ---
        ux = 2.0 * (x * z - w * y)
        uy = 2.0 * (y * z + w * x)
        uz = 1.0 - 2.0 * (x * x + y * y)
        k = ux * (ox - gx) + uy * (oy - gy) + uz * (oz - gz)
        bx, by, bz = gx + k * ux, gy + k * uy, gz + k * uz
        # --- Eq. 8: q̇ = ½ q ⊗ [0, ω̄] − β ∇f/‖∇f‖ ---
        dw = 0.5 * (-x * bx - y * by - z * bz)
        dx = 0.5 * (w * bx + y * bz - z * by)
        dy = 0.5 * (w * by - x * bz + z * bx)
        dz = 0.5 * (w * bz + x * by - y * bx)
        # correction weight: the localisation runs slower than the IMU, so the gradient step of a
        # localisation sample carries the time since the previous one (the correction rate stays
        # β); between samples the filter only integrates.  Without localisation for longer than
        # ``z_timeout`` it corrects with gravity alone every step (6-axis).
        status = Status.OK
        if z_h is not None:
            tc = min(self._since + dt, self.max_correction_dt)
            self._since = 0.0
        else:
            self._since += dt
            tc = dt if self._since > self.z_timeout else 0.0
            if self._since > self.z_timeout:
                status = Status.DEGRADED_6AXIS
        # HEADING: gravity corrects the tilt every IMU step; PAPER: Eq. 12 on localisation samples
        tg = dt if self._heading else tc
        n = 1.0 / math.sqrt(ax * ax + ay * ay + az * az)
        # Eq. 27 (f_g) and Eq. 29ᵀ f_g; (ux, uy, uz) is the predicted vertical in S
        f0, f1, f2 = ux - ax * n, uy - ay * n, uz - az * n
        g0 = -2.0 * y * f0 + 2.0 * x * f1
        g1 = 2.0 * z * f0 + 2.0 * w * f1 - 4.0 * x * f2
        g2 = -2.0 * w * f0 + 2.0 * z * f1 - 4.0 * y * f2
        g3 = 2.0 * x * f0 + 2.0 * y * f1
        if z_h is not None:
            zn = 1.0 / math.sqrt(zx * zx + zy * zy + zz * zz)
            zx, zy, zz = zx * zn, zy * zn, zz * zn
            self._vertical = abs(zz) > self._cv
            if not self._heading:
                # Eq. 28 (f_z) and Eq. 30ᵀ f_z, added as in Eq. 12
                f0 = 2.0 * (x * z + w * y) - zx
                f1 = 2.0 * (y * z - w * x) - zy
                f2 = uz - zz
                g0 += 2.0 * y * f0 - 2.0 * x * f1
                g1 += 2.0 * z * f0 - 2.0 * w * f1 - 4.0 * x * f2
                g2 += 2.0 * w * f0 + 2.0 * z * f1 - 4.0 * y * f2
                g3 += 2.0 * x * f0 + 2.0 * y * f1
        if self._vertical:
            # the last strut axis measured was near vertical: no yaw information until the next
            status = Status.DEGRADED_6AXIS
        gn = g0 * g0 + g1 * g1 + g2 * g2 + g3 * g3
        w += dw * dt
        x += dx * dt
        y += dy * dt
        z += dz * dt
        if gn > 0.0 and tg > 0.0:
            b = self.gain * tg / math.sqrt(gn)
            w -= b * g0
            x -= b * g1
            y -= b * g2
            z -= b * g3
        n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
        w, x, y, z = w * n, x * n, y * n, z * n
        if self._heading and z_h is not None and not self._vertical:
            w, x, y, z = self._heading_step(w, x, y, z, zx, zy, tc)
        self.q = (w, x, y, z)
        if z_bad:
            status = Status.GYRO_ONLY
        return StrutEstimate(self.q, status, side, src, (ox, oy, oz), z_h is not None)

    def _heading_step(
        self, w: float, x: float, y: float, z: float, mx: float, my: float, tc: float
    ) -> Quat:
        """Rotate ``q_h_s`` about H's vertical towards the measured strut axis's azimuth.

        ``(mx, my)``: the horizontal part of ``z_meas_h``; ``tc`` (s) the time weight.  The
        estimated axis ``H ẑ_S`` is the third column of ``R_h_s`` (as in Eq. 28); the step is
        ``Δψ = k_ψ·t_c·h_e·h_m·δ`` — for small δ the yaw component of ``−∇½‖f_z‖²`` — applied as
        ``q ← [cos Δψ/2, 0, 0, sin Δψ/2] ⊗ q``, which leaves the vertical in S (the tilt) as is.
        """
        ex = 2.0 * (x * z + w * y)
        ey = 2.0 * (y * z - w * x)
        cr = ex * my - ey * mx  # h_e·h_m·sin δ
        dp = ex * mx + ey * my  # h_e·h_m·cos δ
        h2 = cr * cr + dp * dp
        if not h2 > 0.0:
            return w, x, y, z
        # information weight h_e·h_m·t_c; a running mean until 1/k_ψ of it was seen (so the first
        # heading is the average of the first measurements, not the first one), then k_ψ
        wt = math.sqrt(h2) * tc
        self._hw += wt
        k = wt / min(self._hw, 1.0 / self.heading_gain) if self.heading_gain > 0.0 else 0.0
        a = min(k, 1.0) * math.atan2(cr, dp)
        c, s = math.cos(0.5 * a), math.sin(0.5 * a)
        return c * w - s * z, c * x - s * y, c * y + s * x, c * z + s * w

    @property
    def odometry_scale(self) -> tuple[float, float]:
        """Estimated true/nominal scale of Eq. 7's forward and steering rows (1 without data;
        clamped to [0.8, 1.25])."""
        a = self._odo
        cf = a[1] / a[0] if a[0] > 1e-4 else 1.0
        cs = a[3] / a[2] if a[2] > 1e-4 else 1.0
        return min(max(cf, 0.8), 1.25), min(max(cs, 0.8), 1.25)

    def _fit_odometry(self, of: float, osr: float, ry: float, rz: float, dt: float) -> None:
        """Recursive least squares with forgetting (memory ``odometry_memory`` s) of
        ``ω_y ≈ c_f·of`` and ``ω_z ≈ c_s·os`` (rad/s, strut frame)."""
        lam = math.exp(-dt / self.odometry_memory)
        a = self._odo
        a[0] = lam * a[0] + of * of * dt
        a[1] = lam * a[1] + of * ry * dt
        a[2] = lam * a[2] + osr * osr * dt
        a[3] = lam * a[3] + osr * rz * dt

    def _estimate(
        self, status: Status, ref: Side, src: OmegaSource, omega: Vec3, z_used: bool
    ) -> StrutEstimate:
        q = self.q if self.q is not None else (1.0, 0.0, 0.0, 0.0)
        if self.q is None and status is not Status.REJECTED:
            status = Status.UNINITIALISED
        return StrutEstimate(q, status, ref, src, omega, z_used)
