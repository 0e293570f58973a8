"""The filters one strut runs per IMU sample, sans-IO: the strut orientation filter (Sec. IV-B-2,
Eq. 8–15) referenced to its reference node and the yaw-difference filter (Sec. IV-B-3,
Eq. 16–19) between its two nodes.

:class:`StrutFilters` takes the strut's own IMU and encoder samples and, per side, what the last
report of the node under that connector said (:class:`SideInput`), and keeps the bookkeeping the
two filters need: which side is the reference (:func:`~.strut.select_reference`), which
localisations are fresh enough, restarts when a side's node changes.  The strut agent
(:class:`freesn_agent.strut.StrutCore`) and the offline replay of logged runs
(``freesn_lab.filters.strut_replay``) call the same object.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from numpy.typing import NDArray

from ..ids import Side
from ..quat import rotate3
from ..spec import SPEC, ModuleSpec
from .common import Status, VecLike
from .covariance import ContactError, Sym6, contact_error, strut_accuracy
from .strut import Correction, StrutEstimate, StrutFilter, z_meas_h
from .yaw import YawFilter, yaw_rate_input

Quat = tuple[float, float, float, float]
Vec3 = tuple[float, float, float]

#: ψ measurement noise (rad², Eq. 16's v_t at ‖proj‖ = 1) the strut runs with.  Its white part
#: is small: consecutive Eq. 18 measurements on the fig18 physics run differ by 0.01–0.07° ·
#: 1/‖proj‖ (1σ); the localizer's error is mostly systematic and is added to the reported
#: variance instead (:func:`~.covariance.yaw_variance`).  0.5° keeps a margin for real sensors.
YAW_MEASUREMENT_NOISE = math.radians(0.5) ** 2


@dataclass(frozen=True, slots=True)
class SideInput:
    """What the strut knows about the node under one attached connector.

    ``node``: the node's number; ``q_h_n`` (4,) and ``omega_n`` (3,) rad/s: its filter estimate
    and gyro from its last report (``q_h_n`` None before the first); ``p_n`` (3,): the unit
    vector to this connector's array in the node frame from the last report that located it
    (None if none did); ``p_age`` (s): how long ago that report arrived; ``others`` (k, 3): the
    other arrays the same report located (unit, node frame), for the localisation's error model
    (:func:`~.covariance.contact_error`).
    """

    node: int
    q_h_n: Quat | None
    omega_n: Vec3
    p_n: Vec3 | None = None
    p_age: float = math.inf
    others: tuple[Vec3, ...] = ()


class StrutFilters:
    """Strut orientation filter + yaw-difference filter of one strut (module docstring).

    ``fresh`` (s): a localisation older than this is not used; ``spec``, ``correction``: passed
    to :class:`~.strut.StrutFilter`; ``yaw_measurement_noise``: the
    :class:`~.yaw.YawFilter`'s (rad², None: its default).
    """

    def __init__(
        self,
        spec: ModuleSpec = SPEC,
        correction: Correction | str = Correction.HEADING,
        fresh: float = 0.2,
        yaw_measurement_noise: float | None = None,
    ) -> None:
        self.spec = spec
        self.correction = Correction(correction)
        self.fresh = float(fresh)
        self.filter = StrutFilter(spec=spec, correction=self.correction)
        self._yaw_kw = (
            {} if yaw_measurement_noise is None else {"measurement_noise": yaw_measurement_noise}
        )
        self.yaw = YawFilter(**self._yaw_kw)
        self.yaw_diff: float | None = None
        self.yaw_var: float | None = None  # the yaw filter's P with yaw_diff
        self._nodes: dict[Side, int | None] = {Side.LOWER: None, Side.UPPER: None}
        self._ages = (math.inf, math.inf)  # the localisations' ages at the last step
        self._new_lo = self._new_up = False  # newly located since the last ψ correction

    def reset(self) -> None:
        """Forget both filters' states (the reference node changed or left)."""
        self.filter.reset(None)
        self.reset_yaw()

    def reset_yaw(self) -> None:
        """Forget ψ (either node changed)."""
        self.yaw = YawFilter(**self._yaw_kw)
        self.yaw_diff = self.yaw_var = None
        self._ages = (math.inf, math.inf)
        self._new_lo = self._new_up = False

    def yaw_variance(self) -> float | None:
        """The yaw filter's P (rad²) when ψ is estimated, else None."""
        return self.yaw_var if self.yaw_diff is not None else None

    def _track_nodes(self, sides: Mapping[Side, SideInput | None]) -> None:
        """Restart what a change of node invalidates: ψ on either side, the orientation on the
        reference side."""
        ref_before = Side.LOWER if self._nodes[Side.LOWER] is not None else Side.UPPER
        for s in Side:
            inp = sides.get(s)
            n = None if inp is None else inp.node
            if n != self._nodes[s]:
                if s is ref_before:
                    self.filter.reset(None)
                self.reset_yaw()
                self._nodes[s] = n

    def update(
        self,
        gyro_s: VecLike,
        accel_s: VecLike,
        wheels: Sequence[Sequence[float]] | NDArray[Any],
        sides: Mapping[Side, SideInput | None],
        dt: float,
    ) -> StrutEstimate | None:
        """One IMU sample: ``gyro_s`` (3,) rad/s and ``accel_s`` (3,) m/s² in S (bias-corrected),
        ``wheels`` (2, 2) rad/s wheel rates by side (index ``int(side)``), ``sides`` what each
        attached side's node reported (absent / None: detached), ``dt`` (s).  Returns the strut
        filter's estimate, or None when no side is attached or the reference node has not
        reported yet."""
        self._track_nodes(sides)
        lo, up = sides.get(Side.LOWER), sides.get(Side.UPPER)
        ref = Side.LOWER if lo is not None else Side.UPPER if up is not None else None
        if ref is None or dt <= 0.0:
            return None
        st = sides[ref]
        assert st is not None
        if st.q_h_n is None:
            return None
        z_h = None
        if st.p_n is not None and st.p_age < self.fresh:
            z_h = z_meas_h(st.p_n, ref, st.q_h_n)
        wl, wr = (float(c) for c in wheels[int(ref)])
        est = self.filter.update(gyro_s, accel_s, (wl, wr), st.q_h_n, st.omega_n, z_h, dt, side=ref)
        if ref is Side.LOWER and up is not None and up.q_h_n is not None and lo and lo.p_n:
            assert lo.q_h_n is not None
            if up.p_n is not None:
                self._yaw_step(est, lo, up, gyro_s, dt)
        return est

    def _yaw_step(
        self, est: StrutEstimate, lo: SideInput, up: SideInput, gyro_s: VecLike, dt: float
    ) -> None:
        """Sec. IV-B3, Eq. 16-19: ψ, the yaw of H_upper-node in H_lower-node."""
        assert lo.q_h_n is not None and up.q_h_n is not None and lo.p_n and up.p_n
        # a localisation corrects ψ once, when it arrives: the Kalman filter takes its
        # measurements as independent, so re-using one until the next would shrink P by the
        # IMU / report rate ratio (5 at 100 / 20 Hz) without any new information
        # (both arrays newly located since the last correction: each measurement pair is new)
        self._new_lo |= lo.p_age < self._ages[0]
        self._new_up |= up.p_age < self._ages[1]
        self._ages = (lo.p_age, up.p_age)
        fresh = self._new_lo and self._new_up and max(lo.p_age, up.p_age) < self.fresh
        if fresh:
            self._new_lo = self._new_up = False
        zf = z_meas_h(lo.p_n, Side.LOWER, lo.q_h_n) if fresh else None
        zc = z_meas_h(up.p_n, Side.UPPER, up.q_h_n) if fresh else None
        # Eq. 17: the strut's rate relative to the upper node (gyros: S ω − R_s_h R_h_nc ω_Nc).
        # Only its vertical component enters u, and the vertical is the same in both nodes' H
        # frames, so R_s_h of the lower node's H (q_h_s) stands in for the upper's
        gx, gy, gz = (float(c) for c in gyro_s)
        w, x, y, z = est.q_h_s
        vx, vy, vz = rotate3(up.q_h_n, up.omega_n)  # upper node's rate in its H
        vx, vy, vz = rotate3((w, -x, -y, -z), (vx, vy, vz))  # ... in S (up to a yaw)
        u = yaw_rate_input(est.q_h_s, est.omega_go_s, (gx - vx, gy - vy, gz - vz))
        ye = self.yaw.update(u, dt, zf, zc)
        if ye.status is not Status.UNINITIALISED and math.isfinite(ye.yaw_diff):
            self.yaw_diff, self.yaw_var = ye.yaw_diff, ye.variance

    def accuracy(
        self,
        q_h_s: Quat,
        accel_tilt: float,
        sides: Mapping[Side, SideInput | None],
    ) -> tuple[Sym6, float | None]:
        """``(q_h_s_cov, yaw_var)`` for a ``StrutReport`` (:func:`~.covariance.strut_accuracy`)
        with each located array's :class:`~.covariance.ContactError` from the other arrays its
        node reported."""
        ce: dict[Side, tuple[ContactError, Vec3]] = {}
        for s in Side:
            inp = sides.get(s)
            if inp is None or inp.p_n is None or inp.q_h_n is None:
                continue
            ce[s] = (
                contact_error(inp.p_n, inp.others, inp.q_h_n),
                z_meas_h(inp.p_n, s, inp.q_h_n),
            )
        ref = Side.LOWER if sides.get(Side.LOWER) is not None else Side.UPPER
        yv = self.yaw_variance()
        pair = tuple(ce.values()) if yv is not None and len(ce) == 2 else ()
        ref_ce = ce[ref][0] if ref in ce else None
        return strut_accuracy(
            q_h_s, accel_tilt, yv, self.correction, contact=ref_ce, yaw_contacts=pair
        )
