"""Node module logic (sans-IO): magnetometers and IMU in, protocol messages out.

Pipeline (paper Fig. 6 and Sec. IV-B1):

* magnetometer frame (42, 3) T → :class:`~freesn_agent.localizer.model.Localizer` (GCN, ≥ 20 Hz)
  → :class:`~freesn_agent.localizer.tracker.Tracker` → one
  :class:`~freesn_agent.identify.BitDecoder` per unidentified track, fed with the field
  magnitude of the sensor nearest to the tracked array (Sec. III-C);
* IMU sample → :class:`~freesn_agent.filters.node.NodeFilter` (≥ 100 Hz) → ``q_h_n``;
* every localizer frame a :class:`protocol.messages.NodeReport` goes to the coordinator and to
  every strut identified on this node (the strut filter needs ``q_h_n``, the node gyro and
  ``p_n``, Eq. 8-15); a Heartbeat every ``heartbeat_interval`` s.

Decoders run on every track without an identity, so struts answering an identification broadcast
on different nodes are decoded in parallel; an ``IdentifyRequest`` for a track (re)starts its
decoder; ``AssignTrack`` (the coordinator's pose search, Fig. 6 first branch) sets an identity
without decoding.  Identities are kept per track and reported, which lets a restarted coordinator
recover the topology from reports alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from protocol import messages as pm

from .filters.bias import RestGyroBias
from .filters.node import NodeFilter, tilt_quat
from .grid import grid, site_bits
from .health import CONTROL, ModuleHealth, may_control
from .identify import (
    DEFAULT_FORMAT,
    BitDecoder,
    BitFrameFormat,
    DecodedFrame,
    FieldHistory,
    choose_sensor,
    source_sensor,
)
from .ids import Side
from .localizer.tracker import Tracker

F64 = NDArray[np.float64]
Out = tuple[pm.ModuleId, pm.Message]


def _norm(v: F64) -> float:
    """Euclidean norm of a vector ``(3,)``: what ``np.linalg.norm`` computes for it
    (``sqrt(v·v)``, the same bits), without its ~3 µs of dispatch (four calls per track and
    frame)."""
    return math.sqrt(float(v.dot(v)))


@dataclass
class TrackState:
    track_id: int
    p_n: F64
    score: float
    strut_id: int | None = None
    side: Side | None = None
    source: pm.IdSource = pm.IdSource.NONE
    decoder: BitDecoder | None = None
    sensor: int = -1
    challenger: tuple[int, float] | None = None  # (sensor, since): a nearer sensor, in dwell


@dataclass
class NodeHealth(ModuleHealth):
    bad_sensors: int = 0
    localizer_hz: float = 0.0
    filter_hz: float = 0.0


class NodeCore:
    """One node's logic.  ``localizer`` is anything with ``locate(readings, dead_mask)`` returning
    :class:`~freesn_agent.localizer.postprocess.Detections` (the shipped ONNX Localizer)."""

    def __init__(
        self,
        node_id: int,
        localizer: Any,
        fmt: BitFrameFormat = DEFAULT_FORMAT,
        heartbeat_interval: float = 0.5,
        coordinator: pm.ModuleId | None = None,
        decode_unknown: bool = True,
    ) -> None:
        self.me = pm.ModuleId.node(node_id)
        self.node_id = node_id
        self.coordinator = coordinator or pm.ModuleId.coordinator()
        self.localizer = localizer
        # tolerate short localizer dropouts; keep an array hidden next to another (closer than
        # the localizer separates, 55° in Sec. III-B; trusses keep 60°) as occluded, identity kept
        self.tracker = Tracker(vanish_after_s=1.0, occlusion_angle=math.radians(56.0))
        self.filter = NodeFilter()
        self.gyro_bias = RestGyroBias()  # estimated whenever the node is at rest
        self.fmt = fmt
        self.decode_unknown = decode_unknown
        self.heartbeat_interval = heartbeat_interval
        self.tracks: dict[int, TrackState] = {}
        self.sensor_ok = (1 << 42) - 1  # bit m: magnetometer m answered in the last frame
        self._recent: list[tuple[float, TrackState]] = []  # vanished tracks, for re-linking
        self.relink_s = 5.0
        self.relink_angle = math.radians(10.0)
        self.relinked = 0
        self.health = NodeHealth()
        self.sites = grid().sites
        self.q_h_n: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
        self.omega_n: F64 = np.zeros(3)
        self._last_imu: float | None = None
        self._last_hb = -math.inf
        self._t0: float | None = None
        self._loc_n = 0
        self._imu_n = 0
        self._rate_t = 0.0
        self.outbox: list[Out] = []
        self.decoded: list[tuple[float, int, int, Side]] = []  # (t, track, strut, side)
        # |B| of all 42 sensors over the last two frame periods (decoder sensor switches and the
        # cross-talk check, Sec. III-C); frames refused because another array sent them
        self.field_history = FieldHistory((fmt.span_bits + 6) * fmt.bit_period)
        self.own_angle = math.radians(35.0)
        self.crosstalk_refused = 0

    # ------------------------------------------------------------------ inputs
    def start(self, now: float) -> None:
        self._t0 = now
        self._rate_t = now
        caps = pm.Capability.LOCALIZER | pm.Capability.DECODER
        self.outbox.append(
            (
                self.coordinator,
                pm.Hello("freesn-node/0.1", self.heartbeat_interval, int(caps), reply=True),
            )
        )

    def on_imu(self, now: float, accel: F64, gyro: F64) -> None:
        """Node filter step (Sec. IV-B1): Madgwick IMU with the vertical rate zeroed."""
        if self.filter.q is None:
            self.filter.reset(tilt_quat(float(accel[0]), float(accel[1]), float(accel[2])))
        dt = 0.01 if self._last_imu is None else now - self._last_imu
        self._last_imu = now
        if dt <= 0.0:
            return
        gyro = gyro - np.asarray(self.gyro_bias.update(dt, gyro, accel))
        est = self.filter.update(gyro.tolist(), accel.tolist(), dt)
        self.q_h_n = est.q_h_n
        self.omega_n = gyro
        self._imu_n += 1

    def on_imu_error(self, exc: Exception) -> None:
        self.health.fault(pm.Fault.IMU, f"imu: {exc}")

    def on_magnetometer_error(self, exc: Exception) -> None:
        self.health.fault(pm.Fault.BUS, f"magnetometer: {exc}")

    def on_magnetometers(self, now: float, b_m: F64) -> None:
        """One 42-sensor frame (T, sensor frames; NaN rows = failed sensors)."""
        dead = np.asarray(~np.isfinite(b_m).all(axis=1), dtype=bool)
        self.health.bad_sensors = int(dead.sum())
        self.sensor_ok = site_bits(~dead)
        if dead.any():
            self.health.faults |= int(pm.Fault.SENSOR)
        readings = np.where(dead[:, None], 0.0, b_m)
        try:
            det = self.localizer.locate(readings, dead)
        except Exception as exc:  # the model must never take the agent down
            self.health.fault(pm.Fault.LOCALIZER, f"localizer: {exc}")
            return
        self._loc_n += 1
        # no frame rotation for the tracker: a vehicle that does not drive holds its connector
        # on the node's surface, so arrays move in N only by their own drive, also when the
        # node turns with its struts (a tip, a raise)
        events = self.tracker.update(now, det)
        for ev in events:
            if ev.kind == "vanish":
                gone = self.tracks.pop(ev.track_id, None)
                if gone is not None:
                    self._recent.append((now, gone))
            elif ev.kind == "appear":
                self.tracks[ev.track_id] = self._reappear(now, ev.track_id, ev.p_n, ev.score)
        live = {t.track_id: t for t in self.tracker.tracks}
        mags = np.sqrt(np.add.reduce(readings * readings, axis=1))  # |B| (42,), as linalg.norm
        self.field_history.push(now, mags, ~dead)
        for tid, ts in list(self.tracks.items()):
            tr = live.get(tid)
            if tr is None:
                continue
            # an occluded track is reported with score 0: identity kept, no position of its own
            ts.p_n, ts.score = tr.p_n, 0.0 if tr.occluded else tr.score
            if tr.occluded:
                continue
            if ts.decoder is None and ts.strut_id is None and self.decode_unknown:
                ts.decoder = BitDecoder(self.fmt)
            if ts.decoder is not None:
                self._feed(now, ts, mags)
        identify = getattr(self.localizer, "identify", None)  # per-strut refinement tables
        if identify is not None:
            identify([(t.p_n, t.strut_id, t.side) for t in self.tracks.values()])
        self._report(now)

    def _reappear(self, now: float, track_id: int, p_n: F64, score: float) -> TrackState:
        """A new track where one vanished less than ``relink_s`` ago (a localizer dropout longer
        than the tracker's patience) inherits its identity and its running decoder."""
        self._recent = [(t, ts) for t, ts in self._recent if now - t <= self.relink_s]
        best, best_ang = None, self.relink_angle
        for k, (_t, old) in enumerate(self._recent):
            ang = math.acos(max(-1.0, min(1.0, float(old.p_n @ p_n))))
            if ang < best_ang:
                best, best_ang = k, ang
        ts = TrackState(track_id, p_n, score)
        if best is not None:
            old = self._recent.pop(best)[1]
            ts.strut_id, ts.side, ts.source = old.strut_id, old.side, old.source
            ts.decoder, ts.sensor = old.decoder, old.sensor
            self.relinked += 1
        return ts

    def _feed(self, now: float, ts: TrackState, mags: F64) -> None:
        """The track's sensor, its |B| into the track's decoder (Sec. III-C).

        The sensor is the live one nearest to the tracked array, kept through near-ties
        (:func:`~freesn_agent.identify.choose_sensor`: a rival must be nearer by a margin for a
        dwell time), so a track between two sensors does not flip.  A switch — and any gap in the
        decoder's samples (a new decoder, a re-linked track) — re-feeds the decoder's window from
        the new sensor's recorded history (:meth:`~freesn_agent.identify.BitDecoder.rebase`): the
        levels are re-referenced exactly and no evidence is lost."""
        dec = ts.decoder
        assert dec is not None
        hist = self.field_history
        p = ts.p_n / (_norm(ts.p_n) or 1.0)
        k, ts.challenger = choose_sensor(now, self.sites @ p, hist.ok, ts.sensor, ts.challenger)
        prev = hist.previous_time()
        behind = dec.last_time is None or (prev is not None and dec.last_time < prev)
        if k != ts.sensor or behind:
            ts.sensor = k
            t, v = hist.series(k, since=now - hist.span_s)
            got = dec.rebase(t, v)
        else:
            got = dec.feed(now, float(mags[k]))
        if got is None or not self._from_this_array(ts, got):
            return
        ts.strut_id, ts.side, ts.source = got.strut_id, got.side, pm.IdSource.DECODED
        ts.decoder = None
        self.decoded.append((now, ts.track_id, got.strut_id, got.side))

    def _from_this_array(self, ts: TrackState, got: DecodedFrame) -> bool:
        """Cross-talk check: the sensor that saw the frame strongest (among those the frame
        explains) must be within ``own_angle`` of this track and nearer to it than to any other
        track, and no other track may hold the same decoded identity; else the frame came from
        a neighbouring array (whose own track decodes it) and is refused."""
        t, m = self.field_history.matrix(since=got.span_start)
        src, _beta = source_sensor(got, t, m)
        ok = src >= 0
        if ok:
            site = self.sites[src]

            def angle(o: TrackState) -> float:
                c = float(site @ o.p_n) / (_norm(o.p_n) or 1.0)
                return math.acos(max(-1.0, min(1.0, c)))

            mine = angle(ts)
            ok = mine <= self.own_angle and all(
                angle(o) > mine for o in self.tracks.values() if o is not ts
            )
        ok = ok and not any(
            o is not ts
            and o.source is pm.IdSource.DECODED
            and (o.strut_id, o.side) == (got.strut_id, got.side)
            for o in self.tracks.values()
        )
        if not ok:
            self.crosstalk_refused += 1
        return ok

    def on_message(self, now: float, src: pm.ModuleId, msg: pm.Message) -> pm.CommandAck | None:
        """Handle a message; for commands returns the ack to send back.  Commands and
        identification requests are obeyed only from the coordinator or a client (SPEC §7)."""
        if isinstance(msg, CONTROL) and not may_control(src, self.coordinator):
            return self.health.refuse(src, msg)
        if isinstance(msg, pm.IdentifyRequest):
            if msg.more:  # aggregated (protocol 1.1): this node's tracks, one by one
                for part in msg.split():
                    self.on_message(now, src, part)
                return None
            if msg.node != self.me:
                return None
            ts = self.tracks.get(msg.track_id)
            if ts is not None and ts.source is not pm.IdSource.DECODED and ts.decoder is None:
                ts.decoder = BitDecoder(self.fmt)
                ts.sensor = -1
            return None
        if isinstance(msg, pm.AssignTrack):
            ts = self.tracks.get(msg.track_id)
            if ts is None:
                return pm.CommandAck(msg.command_id or 1, pm.AckStatus.REJECTED, "no such track")
            if msg.strut_id is None:
                ts.strut_id, ts.side, ts.source = None, None, pm.IdSource.NONE
            elif ts.source is not pm.IdSource.DECODED or ts.strut_id != msg.strut_id:
                ts.strut_id, ts.side, ts.source = msg.strut_id, msg.side, pm.IdSource.ASSIGNED
                ts.decoder = None
            return pm.CommandAck(msg.command_id or 1)
        if isinstance(msg, pm.Hello) and msg.reply:  # SPEC §5: asked to answer (not to ask back)
            self.outbox.append(
                (
                    src,
                    pm.Hello(
                        "freesn-node/0.1",
                        self.heartbeat_interval,
                        int(pm.Capability.LOCALIZER | pm.Capability.DECODER),
                        reply=False,
                    ),
                )
            )
            return None
        if isinstance(msg, pm.Command):
            return pm.CommandAck(msg.command_id or 1, pm.AckStatus.UNSUPPORTED)
        return None

    # ------------------------------------------------------------------ outputs
    def report(self, now: float) -> pm.NodeReport:
        tracks = []
        for ts in sorted(self.tracks.values(), key=lambda t: -t.score)[: pm.MAX_TRACKS]:
            p = ts.p_n / _norm(ts.p_n)
            tracks.append(
                pm.Track(
                    ts.track_id,
                    (float(p[0]), float(p[1]), float(p[2])),
                    float(min(max(ts.score, 0.0), 1.0)),
                    ts.strut_id,
                    ts.side,
                    ts.source,
                    ts.decoder is not None,
                )
            )
        return pm.NodeReport(
            stamp_ns=int(now * 1e9),
            q_h_n=self.q_h_n,
            omega_n=(float(self.omega_n[0]), float(self.omega_n[1]), float(self.omega_n[2])),
            sensor_ok=self.sensor_ok,
            tracks=tuple(tracks),
        )

    def _report(self, now: float) -> None:
        rep = self.report(now)
        self.outbox.append((self.coordinator, rep))
        for sid in {t.strut_id for t in rep.tracks if t.strut_id is not None}:
            self.outbox.append((pm.ModuleId.strut(sid), rep))

    def tick(self, now: float) -> None:
        """Periodic duties (heartbeat, rates); call at ≥ 10 Hz."""
        if now - self._last_hb >= self.heartbeat_interval:
            self._last_hb = now
            dt = max(now - self._rate_t, 1e-9)
            if dt >= 1.0:
                self.health.localizer_hz = self._loc_n / dt
                self.health.filter_hz = self._imu_n / dt
                self._loc_n = self._imu_n = 0
                self._rate_t = now
            uptime = now - (self._t0 if self._t0 is not None else now)
            hb = self.health.heartbeat(uptime, self.health.localizer_hz)
            self.outbox.append((self.coordinator, hb))

    def drain(self) -> list[Out]:
        out, self.outbox = self.outbox, []
        return out
