"""Strut module logic (sans-IO): IMU, encoders and node reports in; lifter/wheel commands and
protocol messages out.

* identification (Sec. III-C, Fig. 6): an :class:`protocol.messages.IdentifyRequest` carries the
  estimated strut axis ``z_est_h`` for the LOWER side (``-z_est_h`` for the UPPER side).  The
  strut compares the *tilt* of its own z axis — the only part it can observe alone, from its
  accelerometer — with the broadcast for every side allowed and not yet attached, and on a match
  sends its bit frame on that side (:class:`~freesn_agent.identify.BitEncoder` → lifter height
  schedule) and tells the coordinator (``BitStreamStart``).  ``BitStreamStop`` / ``AttachSide``
  end it.
* strut orientation filter (Sec. IV-B2, Eq. 8-15) referenced to the lower attached node, fed with
  that node's ``q_h_n``, gyro and ``p_n`` from its ``NodeReport``; the yaw-difference filter
  (Sec. IV-B3, Eq. 16-19) when both sides are attached.
* commands: ``MagnetHeight``, ``WheelDrive``, ``AttachSide``, ``StopAll`` (acked by the caller).
* attachments: a side is attached when the coordinator says so (``AttachSide``) or a node reports
  it, and only while its magnets can hold (the lifter, modelled at Table I's rated speed, below
  ``spec.magnet_release_height``).  The strut drops a stale attachment by itself — its lifter
  retracted past the holding limit, or no report from that node for ``stale_after`` s — so a side
  that was pulled off or lifted answers identification requests again (:attr:`StrutCore.released`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from protocol import messages as pm

from .control.arc import ArcController
from .filters.bias import RestGyroBias
from .filters.covariance import RAW_ACCEL_TILT, Sym6
from .filters.strut import Correction, StrutFilter
from .filters.strut_pair import YAW_MEASUREMENT_NOISE, SideInput, StrutFilters
from .filters.yaw import YawFilter
from .frames import tangent_basis
from .health import CONTROL, ModuleHealth, may_control
from .identify import DEFAULT_FORMAT, BitEncoder, BitFrameFormat
from .ids import Side
from .spec import SPEC, ModuleSpec

F64 = NDArray[np.float64]
Out = tuple[pm.ModuleId, pm.Message]


@dataclass
class SideState:
    node: pm.ModuleId | None = None
    track_id: int | None = None
    encoder: BitEncoder | None = None
    request_id: int = 0
    height_cmd: float = 0.0
    wheel_cmd: tuple[float, float] = (0.0, 0.0)
    wheel_until: float = -math.inf
    # VehicleTarget (shortest-arc controller, Eq. 21-26): target z_V and optional heading axis
    target: tuple[float, float, float] | None = None
    target_heading: tuple[float, float, float] | None = None
    # latest report of the node this side sits on: (t, q_h_n, omega_n, p_n)
    node_q: tuple[float, float, float, float] | None = None
    node_w: tuple[float, float, float] = (0.0, 0.0, 0.0)
    p_n: tuple[float, float, float] | None = None
    p_t: float = -math.inf
    #: the other arrays located in the same report (node frame): the localisation's error model
    others: tuple[tuple[float, float, float], ...] = ()
    seen_t: float = -math.inf  # last report listing this side's track (occluded or not)
    #: the lifter's height (m), modelled from the commands at the rated speed (Table I)
    height_est: float = 0.0
    #: nodes whose tracks this side's current bit frame answers
    asked_by: set[pm.ModuleId] = field(default_factory=set)
    #: commands to list in StrutReport.done once carried out (0: none)
    target_cmd: int = 0
    height_cmd_id: int = 0


@dataclass
class StrutHealth(ModuleHealth):
    """The strut agent's health (no extra fields yet)."""


def _tilt_fits(tilt: float, z_est_z: float, side: Side, tolerance: float) -> bool:
    """Fig. 6's test on the observable part: the strut's tilt ``tilt`` (rad) against the track's
    ``z_est_h`` z component seen from ``side`` (lower: z_S = z_est_h, upper: z_S = −z_est_h)."""
    want = math.acos(max(-1.0, min(1.0, z_est_z * side.z_sign)))
    return abs(tilt - want) <= tolerance


class StrutCore:
    def __init__(
        self,
        strut_id: int,
        fmt: BitFrameFormat = DEFAULT_FORMAT,
        spec: ModuleSpec = SPEC,
        heartbeat_interval: float = 0.5,
        report_interval: float = 0.05,
        rest_height: float = 0.0,
        repeats: int = 3,
        coordinator: pm.ModuleId | None = None,
        stale_after: float = 3.0,
        accel_tilt: float | None = None,
    ) -> None:
        """``accel_tilt`` (rad): the tilt error of calibrated accelerometers (``freesn calibrate
        imu``; the runtime applies the file), or None for a raw MPU6050."""
        self.strut_id = strut_id
        self.me = pm.ModuleId.strut(strut_id)
        self.coordinator = coordinator or pm.ModuleId.coordinator()
        self.fmt = fmt
        self.spec = spec
        self.heartbeat_interval = heartbeat_interval
        self.report_interval = report_interval
        self.sides = {s: SideState(height_cmd=rest_height, height_est=rest_height) for s in Side}
        #: an attached side with no report from its node for this long (s) is dropped
        self.stale_after = stale_after
        #: attachments dropped by the strut itself: (time, side, node, why)
        self.released: list[tuple[float, Side, pm.ModuleId, str]] = []
        self._last_lift: float | None = None
        self.rest_height = rest_height
        # frames per answer (a later broadcast starts a new one): the node accepts two matching
        # repetitions, so three let a decoder that starts within the first still decode
        self.repeats = repeats
        # raw accelerometers: the paper's correction (Eq. 12) — with a raw MPU6050 (±50-80 mg)
        # on a strut that stands still, letting the localisation pull the tilt beats gravity
        # alone; calibrated ones own the tilt and the localisation corrects only the heading
        # (freesn_lab/filters/FILTERS.md, "Which correction")
        self.accel_tilt = RAW_ACCEL_TILT if accel_tilt is None else float(accel_tilt)
        correction = Correction.PAPER if accel_tilt is None else Correction.HEADING
        # Sec. IV-B2/3: the orientation and yaw-difference filters (sans-IO, also replayed offline)
        self.filters = StrutFilters(
            spec=spec, correction=correction, yaw_measurement_noise=YAW_MEASUREMENT_NOISE
        )
        self.gyro_bias = RestGyroBias()  # estimated whenever the strut is at rest
        self.arc = ArcController(spec=spec)
        self.targets_reached = 0
        self.done: list[tuple[float, int]] = []  # (t, command_id) carried out: StrutReport.done
        self.health = StrutHealth()
        self.accel: F64 | None = None
        self.gyro: F64 = np.zeros(3)
        self.wheel_rate: F64 = np.zeros((2, 2))
        self._enc_prev: tuple[float, F64] | None = None
        self._last_imu: float | None = None
        self._imu_n = 0  # IMU samples since _rate_t: the filter rate in the heartbeat
        self._rate_t = 0.0
        self.filter_hz = 0.0
        self._last_hb = -math.inf
        self._last_rep = -math.inf
        self._t0 = 0.0
        self.q_h_s: tuple[float, float, float, float] | None = None
        self.outbox: list[Out] = []
        self.answered: list[tuple[float, int, Side]] = []  # (t, request_id, side)

    # ------------------------------------------------------------------ sensors
    def start(self, now: float) -> None:
        self._t0 = self._rate_t = now
        caps = pm.Capability.ENCODER | pm.Capability.LIFTER | pm.Capability.VEHICLE
        self.outbox.append(
            (
                self.coordinator,
                pm.Hello("freesn-strut/0.1", self.heartbeat_interval, int(caps), reply=True),
            )
        )

    def on_error(self, bit: pm.Fault, exc: Exception) -> None:
        self.health.fault(bit, f"{bit.name}: {exc}")

    def on_encoders(self, now: float, angles: F64) -> None:
        """Cumulative wheel angles (2, 2) rad → wheel rates (rad/s) for odometry (Eq. 7)."""
        if self._enc_prev is not None and now > self._enc_prev[0]:
            self.wheel_rate = (angles - self._enc_prev[1]) / (now - self._enc_prev[0])
        self._enc_prev = (now, angles.copy())

    def on_imu(self, now: float, accel: F64, gyro: F64) -> None:
        """Strut filter step (Eq. 8) against the reference node (lower side if attached), with
        the gyro bias estimated at rest (:class:`~freesn_agent.filters.bias.RestGyroBias`)."""
        dt = 0.01 if self._last_imu is None else now - self._last_imu
        self._last_imu = now
        self._imu_n += 1
        still = float(np.abs(self.wheel_rate).max()) < 1e-3 and not any(
            now < st.wheel_until or st.target is not None for st in self.sides.values()
        )
        if dt > 0.0:
            gyro = gyro - np.asarray(self.gyro_bias.update(dt, gyro, accel, still))
        self.accel, self.gyro = accel, gyro
        if dt <= 0.0:
            return
        est = self.filters.update(gyro, accel, self.wheel_rate, self.side_inputs(now), dt)
        if est is not None:
            self.q_h_s = est.q_h_s

    @property
    def filter(self) -> StrutFilter:
        """The strut orientation filter (Sec. IV-B2)."""
        return self.filters.filter

    @property
    def yaw(self) -> YawFilter:
        """The yaw-difference filter (Sec. IV-B3)."""
        return self.filters.yaw

    @property
    def yaw_diff(self) -> float | None:
        """ψ (rad) while both sides are attached and it was estimated, else None."""
        return self.filters.yaw_diff

    @property
    def yaw_var(self) -> float | None:
        """The yaw filter's P (rad²) with :attr:`yaw_diff`."""
        return self.filters.yaw_var

    def side_inputs(self, now: float) -> dict[Side, SideInput | None]:
        """What each attached side's node last reported (:class:`SideInput`), None if detached."""
        out: dict[Side, SideInput | None] = {}
        for side, st in self.sides.items():
            if st.node is None:
                out[side] = None
                continue
            out[side] = SideInput(
                st.node.num, st.node_q, st.node_w, st.p_n, now - st.p_t, st.others
            )
        return out

    def reference_side(self) -> Side | None:
        if self.sides[Side.LOWER].node is not None:
            return Side.LOWER
        if self.sides[Side.UPPER].node is not None:
            return Side.UPPER
        return None

    def can_hold(self, side: Side) -> bool:
        """Whether ``side``'s magnets are low enough to hold on a node (Sec. II-A)."""
        return self.sides[side].height_est < self.spec.magnet_release_height

    def can_capture(self, side: Side) -> bool:
        """Whether ``side``'s magnets are low enough to be pulled onto a node."""
        return self.sides[side].height_est <= self.spec.magnet_capture_height + 1e-9

    def _release(self, now: float, side: Side, why: str) -> None:
        """Forget ``side``'s attachment (its node, track, the node's last report); the strut
        filter restarts if it was referenced there, the yaw filter in any case."""
        st = self.sides[side]
        if st.node is None:
            return
        self.released.append((now, side, st.node, why))
        del self.released[:-50]
        was_ref = self.reference_side() is side
        st.node, st.track_id = None, None
        st.node_q, st.p_n, st.p_t = None, None, -math.inf
        st.target = None
        if was_ref:
            self.filters.reset()
            self.q_h_s = None
        self.filters.reset_yaw()

    def _check_attachments(self, now: float) -> None:
        """Drop attachments the strut's own evidence contradicts (see the module docstring)."""
        for side, st in self.sides.items():
            if st.node is None:
                continue
            if not self.can_hold(side):
                self._release(now, side, f"magnets retracted to {st.height_est * 1e3:.1f} mm")
            elif now - max(st.p_t, st.seen_t) > self.stale_after:
                self._release(now, side, f"no report from {st.node} for {self.stale_after:g} s")

    # ------------------------------------------------------------------ identification
    def tilt(self) -> float | None:
        """Angle (rad) between the strut z axis and the vertical, from the accelerometer."""
        if self.accel is None:
            return None
        n = float(np.linalg.norm(self.accel))
        if n < 1.0:
            return None
        return math.acos(max(-1.0, min(1.0, float(self.accel[2]) / n)))

    def fits(self, req: pm.IdentifyRequest, side: Side) -> bool:
        """Does ``side``'s connector fit the broadcast (Fig. 6)?  Lower: z_S = z_est_h; upper:
        z_S = -z_est_h (Sec. IV-A); only the tilt is observable here.  A side whose magnets are
        lifted beyond capture is on no node, so it fits no track."""
        if not self.can_capture(side):
            return False
        t = self.tilt()
        return t is not None and _tilt_fits(t, req.z_est_h[2], side, req.tolerance_rad)

    def _on_identify_request(self, now: float, msg: pm.IdentifyRequest) -> None:
        """Answer every track of ``msg`` (the head and, aggregated (protocol 1.1), each of
        ``more``, in that order) on each side that :meth:`fits` it: what handling
        ``msg.split()`` one by one does, with the tilt and the sides' state taken once per
        datagram (neither changes while it is handled; at fig9 × 10 a strut is sent ~130
        tracks a round)."""
        if msg.candidates and self.strut_id not in msg.candidates:
            return
        sides = [
            s
            for s in Side
            if msg.sides & (1 << int(s))
            and self.sides[s].node is None  # not already identified on a node
            and self.can_capture(s)
        ]
        t = self.tilt() if sides else None
        if t is None:
            return
        tol = msg.tolerance_rad
        tracks = [(msg.request_id, msg.node, msg.z_est_h)]
        tracks += [(i.request_id, i.node, i.z_est_h) for i in msg.more]
        for request_id, node, z_est_h in tracks:
            for side in sides:  # as fits()
                if _tilt_fits(t, z_est_h[2], side, tol):
                    self._start_encoding(now, side, request_id, node)

    def _start_encoding(
        self, now: float, side: Side, request_id: int, node: pm.ModuleId | None = None
    ) -> None:
        st = self.sides[side]
        if node is not None:
            st.asked_by.add(node)
        if st.encoder is None:
            st.encoder = BitEncoder(
                self.strut_id, side, self.fmt, rest_height=st.height_cmd, repeats=self.repeats
            )
            st.encoder.start(now)
        st.request_id = request_id
        self.answered.append((now, request_id, side))
        bits = st.encoder.bits
        value = 0
        for b in bits:
            value = (value << 1) | b
        self.outbox.append(
            (
                self.coordinator,
                pm.BitStreamStart(
                    request_id, side, self.fmt.bit_rate, len(bits), value, self.repeats, 0.0
                ),
            )
        )

    def _stop_encoding(self, side: Side) -> None:
        self.sides[side].encoder = None
        self.sides[side].asked_by.clear()

    def on_message(self, now: float, src: pm.ModuleId, msg: pm.Message) -> pm.CommandAck | None:
        """Handle a message; for commands returns the ack to send back.  Commands and
        identification requests are obeyed only from the coordinator or a client (SPEC §7)."""
        if isinstance(msg, CONTROL) and not may_control(src, self.coordinator):
            return self.health.refuse(src, msg)
        if isinstance(msg, pm.IdentifyRequest):
            self._on_identify_request(now, msg)
            return None
        if isinstance(msg, pm.BitStreamStop):
            for side in Side if msg.side is None else (msg.side,):
                st = self.sides[side]
                if msg.request_id == 0 or msg.request_id == st.request_id:
                    self._stop_encoding(side)
            return None
        if isinstance(msg, pm.NodeReport):
            for t in msg.tracks:
                if t.strut_id == self.strut_id and t.side is not None:
                    st = self.sides[t.side]
                    if st.node is None:
                        # the node decoded this side's frame: believed only from a node whose
                        # track this side is answering, with its magnets down (else a garbage
                        # frame naming this strut would attach it; the coordinator decides)
                        if st.encoder is None or src not in st.asked_by:
                            continue
                        if not self.can_capture(t.side):
                            continue  # lifted off: the node still sees the magnets
                        st.node, st.track_id = src, t.track_id
                        self._stop_encoding(t.side)
                    elif st.node != src:
                        continue  # a stale track of a node this side left
                    st.node_q, st.node_w = msg.q_h_n, msg.omega_n
                    st.seen_t = now
                    if t.score > 0.0:  # score 0: occluded, no position of its own (node.py)
                        st.p_n, st.p_t = t.p_n, now
                        st.others = tuple(
                            o.p_n for o in msg.tracks if o.track_id != t.track_id and o.score > 0
                        )
            return None
        if isinstance(msg, pm.AttachSide):
            st = self.sides[msg.side]
            if msg.node is None:
                self._release(now, msg.side, "the coordinator says detached")
                return pm.CommandAck(msg.command_id or 1)
            if not self.can_hold(msg.side):
                return pm.CommandAck(
                    msg.command_id or 1, pm.AckStatus.REJECTED, "magnets retracted: not attached"
                )
            if st.node != msg.node:
                # a new node on this side: the filters restart what it invalidates
                # (StrutFilters.update: the orientation if it is the reference side, ψ always)
                st.node_q, st.p_n, st.p_t = None, None, now  # the stale timer starts now
            st.node, st.track_id = msg.node, msg.track_id
            self._stop_encoding(msg.side)
            return pm.CommandAck(msg.command_id or 1)
        if isinstance(msg, pm.MagnetHeight):
            if not self.spec.magnet_height_min <= msg.height_m <= self.spec.magnet_height_max:
                return pm.CommandAck(msg.command_id or 1, pm.AckStatus.REJECTED, "out of range")
            self.sides[msg.side].height_cmd = msg.height_m
            self._stop_encoding(msg.side)  # an operator's height wins over a bit frame
            self.sides[msg.side].height_cmd_id = msg.command_id
            return pm.CommandAck(msg.command_id or 1)
        if isinstance(msg, pm.VehicleTarget):
            ref = self.reference_side()
            if ref is None or msg.side is not ref:
                return pm.CommandAck(
                    msg.command_id or 1, pm.AckStatus.REJECTED, "side is not on the reference node"
                )
            if msg.frame is not pm.TargetFrame.H:
                return pm.CommandAck(msg.command_id or 1, pm.AckStatus.UNSUPPORTED, "frame N")
            st = self.sides[msg.side]
            st.target, st.target_cmd = msg.target, msg.command_id
            st.target_heading = None
            if msg.heading is not None:
                e1, e2 = tangent_basis(np.asarray(msg.target, dtype=np.float64))
                hv = math.cos(msg.heading) * e1 + math.sin(msg.heading) * e2
                st.target_heading = (float(hv[0]), float(hv[1]), float(hv[2]))
            self.arc.reset()
            st.wheel_until = -math.inf
            return pm.CommandAck(msg.command_id or 1)
        if isinstance(msg, pm.WheelDrive):
            st = self.sides[msg.side]
            st.wheel_cmd = (msg.left_rad_s, msg.right_rad_s)
            st.wheel_until = now + msg.duration_s
            return pm.CommandAck(msg.command_id or 1)
        if isinstance(msg, pm.StopAll):
            for st in self.sides.values():
                st.encoder = None
                st.wheel_until = -math.inf
                st.target = None
            return pm.CommandAck(msg.command_id or 1)
        if isinstance(msg, pm.Hello) and msg.reply:  # SPEC §5: asked to answer (not to ask back)
            caps = pm.Capability.ENCODER | pm.Capability.LIFTER | pm.Capability.VEHICLE
            self.outbox.append(
                (src, pm.Hello("freesn-strut/0.1", self.heartbeat_interval, int(caps), False))
            )
            return None
        if isinstance(msg, pm.Command):
            return pm.CommandAck(msg.command_id or 1, pm.AckStatus.UNSUPPORTED)
        return None

    # ------------------------------------------------------------------ actuators / reports
    def lifter_targets(self, now: float) -> dict[Side, float]:
        """Magnet height target (m) per side: the bit schedule while encoding, else the command."""
        out = {}
        dt = 0.0 if self._last_lift is None else max(0.0, now - self._last_lift)
        self._last_lift = now
        step = self.spec.lifter_speed * dt
        for side, st in self.sides.items():
            if st.encoder is not None and not st.encoder.active:
                st.encoder = None  # the requested repetitions were sent
            out[side] = st.encoder.target_height(now) if st.encoder else st.height_cmd
            # the lifter's own model: towards the target at the rated speed (Table I)
            st.height_est += min(max(out[side] - st.height_est, -step), step)
            if st.height_cmd_id and abs(st.height_est - st.height_cmd) < 1e-7:
                self.done.append((now, st.height_cmd_id))  # MagnetHeight carried out
                st.height_cmd_id = 0
        self._check_attachments(now)
        return out

    def wheel_targets(self, now: float) -> dict[Side, tuple[float, float]]:
        """Wheel speed targets (rad/s) per side: a running ``WheelDrive``, else the shortest-arc
        controller (Sec. V-A) towards a ``VehicleTarget`` on the reference side, else 0.  The
        speed loop (C's wheel PID) runs where the motors are: on the ESP32 / in the world."""
        out: dict[Side, tuple[float, float]] = {}
        for s, st in self.sides.items():
            if now < st.wheel_until:
                out[s] = st.wheel_cmd
            elif st.target is not None and self.q_h_s is not None and s is self.reference_side():
                cmd = self.arc.command(self.q_h_s, st.target, s, st.target_heading)
                out[s] = (cmd.wheel_left, cmd.wheel_right)
                if cmd.done:
                    st.target = None
                    self.targets_reached += 1
                    self.done.append((now, st.target_cmd))
            else:
                out[s] = (0.0, 0.0)
        return out

    def tick(self, now: float) -> None:
        self._check_attachments(now)
        if now - self._last_rep >= self.report_interval:
            self._last_rep = now
            self.done = [d for d in self.done if now - d[0] <= 5.0]
            flags = 0
            if self.sides[Side.LOWER].node is not None:
                flags |= pm.StrutFlags.LOWER_ATTACHED
            if self.sides[Side.UPPER].node is not None:
                flags |= pm.StrutFlags.UPPER_ATTACHED
            if any(st.encoder for st in self.sides.values()):
                flags |= pm.StrutFlags.ENCODING
            ref = self.reference_side()
            q = self.q_h_s or (1.0, 0.0, 0.0, 0.0)
            ws = self.wheel_rate.reshape(-1)
            # the estimates' accuracy (StrutReport 1.1; all zero = not given)
            cov: Sym6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
            yaw_var: float | None = None
            if self.q_h_s is not None and ref is not None:
                cov, yaw_var = self.filters.accuracy(q, self.accel_tilt, self.side_inputs(now))
            self.outbox.append(
                (
                    self.coordinator,
                    pm.StrutReport(
                        stamp_ns=int(now * 1e9),
                        ref_node=None if ref is None else self.sides[ref].node,
                        q_h_s=q,
                        flags=int(flags),
                        magnet_height=(
                            self.sides[Side.LOWER].height_est,
                            self.sides[Side.UPPER].height_est,
                        ),
                        yaw_diff=self.yaw_diff,
                        attached=(self.sides[Side.LOWER].node, self.sides[Side.UPPER].node),
                        wheel_speed=(float(ws[0]), float(ws[1]), float(ws[2]), float(ws[3])),
                        done=tuple(c for _, c in self.done[-8:]),
                        q_h_s_cov=cov,
                        yaw_var=yaw_var,
                    ),
                )
            )
        if now - self._last_hb >= self.heartbeat_interval:
            self._last_hb = now
            if now - self._rate_t >= 1.0:
                self.filter_hz = self._imu_n / (now - self._rate_t)
                self._imu_n, self._rate_t = 0, now
            hb = self.health.heartbeat(now - self._t0, self.filter_hz)
            self.outbox.append((self.coordinator, hb))

    def drain(self) -> list[Out]:
        out, self.outbox = self.outbox, []
        return out
