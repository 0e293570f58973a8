"""Load generator: synthetic, signed FreeSN agents driving a real coordinator over UDP.

Every synthetic module speaks the wire protocol alone (:mod:`protocol`: one
:class:`~protocol.link.Link` per module, so every datagram is signed with its own counter and
epoch, and every command is verified and acked); nothing of the simulator runs.  The
configuration is a known truss on the ground: a triangular lattice of ``rows × cols`` nodes
(:func:`triangle_lattice`; spacing two strut reaches, every node on at most six struts; with two
rows a chain of triangles), ``E = 3rc − 2r − 2c + 1`` struts and ``E − N + 1`` independent cycles,
so the coordinator's Alg. 1 fusion and Eq. 20 optimisation have cycles to close.

What each module sends, at the agents' own rates (``freesn_agent/node.py``, ``strut.py``,
``runtime.py``):

* a node: ``Hello(reply=True)`` on start, a ``NodeReport`` at ``localizer_hz`` (20 Hz: the node
  reports after every localizer frame) with one track per connector on it -- ``p_n`` the unit
  vector to the array centre in N (Sec. III-B), identity as after identification
  (``IdSource.DECODED``), and a ``Heartbeat`` every ``heartbeat_s`` (0.5 s);
* a strut: ``Hello(reply=True)``, a ``StrutReport`` at ``report_hz`` (20 Hz: ``q_h_s`` in the
  H frame of its reference node, Sec. IV-B2; ψ (Sec. IV-B3) when both sides are known; the
  attachments it was told by ``AttachSide``) and a ``Heartbeat`` every ``heartbeat_s``.

The node-to-strut copies of a ``NodeReport`` (for gyrodometry, Eq. 13) never reach the
coordinator and are not generated.

A fraction ``unidentified`` of the struts have one connector not yet identified, which connects
``connect_after_s`` after the start (a restarted coordinator first recovers the identified truss
from the reports; then new connections join): its node reports that track without identity and
the strut does not know the side's node, so the coordinator runs identification (Fig. 6): the
pose search on the fused group (``AssignTrack`` to the node, ``AttachSide`` to the strut, both
acked and obeyed), else ``IdentifyRequest`` rounds.  A strut answers a request for a side it
does not know whose tilt fits (the test of ``StrutCore.fits``) with ``BitStreamStart``; the
magnetic channel is emulated at the node: a node that is sent a request covering one of its
open tracks, when the strut really on that connector fits it, reports the identity as
``DECODED`` one frame (``frame_bits / bit_rate_hz`` s) later -- what its bit decoder would do.
The emulation needs only the truth, so the modules may be split over processes (``shard``).

Sends are batched: modules are spread over ``slots`` phases of the report period, and every
``period / slots`` s the due reports of one phase go out back to back through one UDP socket per
process (the coordinator sees every module of a process at that socket's address; each is
still its own peer, keyed by module id).

::

    gen = LoadGenerator(LoadConfig(modules=60), TEST_KEY, coordinator=("127.0.0.1", 7600))
    stats = await run_load(gen, duration_s=5.0)

CLI: ``python -m freesn_lab.loadgen --modules 1000 --coordinator 127.0.0.1:7600 --duration 30``
(a key file with ``--key``; ``--shard K/N`` for one of N processes).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent import quat
from freesn_agent.ids import Side
from freesn_agent.spec import SPEC
from freesn_coordinator.topology import Topology
from protocol import messages as pm
from protocol.link import Addr, Link, PeerUp, Received
from protocol.signing import KeyRing, SwarmKey
from protocol.transport import DatagramTransport, Transport, UdpTransport

from .fusion.synthetic import (
    NoiseModel,
    TrussTruth,
    exact_estimates,
    noisy_estimates,
    truth_from_positions,
)

F64 = NDArray[np.float64]
Datagram = tuple[bytes, Addr]

__all__ = [
    "LoadConfig",
    "LoadGenerator",
    "LoadTruth",
    "SimRun",
    "SyntheticNode",
    "SyntheticStrut",
    "lattice_shape",
    "main",
    "run_load",
    "simulate",
    "triangle_lattice",
]


def lattice_shape(modules: int) -> tuple[int, int]:
    """``(rows, cols)`` of the triangular lattice whose module count ``4rc − 2r − 2c + 1`` (nodes
    plus struts) is closest to ``modules``: about 2.5 columns per row, at least two rows."""
    rows = max(2, round(math.sqrt(modules / 10.0)))
    cols = max(2, round((modules + 2 * rows - 1) / (4 * rows - 2)))
    return rows, cols


def triangle_lattice(
    rows: int, cols: int, rng: np.random.Generator, first_node: int = 1, first_strut: int = 1
) -> TrussTruth:
    """Nodes on a triangular grid in the ground plane (row ``i`` shifted by half a spacing when
    odd), spacing ``2·SPEC.strut_reach``; a strut along every grid edge (right, up, up-diagonal),
    its lower side random; orientations from :func:`truth_from_positions`."""
    length = 2.0 * SPEC.strut_reach
    h = length * math.sqrt(3.0) / 2.0

    def nid(i: int, j: int) -> int:
        return first_node + i * cols + j

    pos = {
        nid(i, j): np.array([length * (j + 0.5 * (i % 2)), h * i, 0.0])
        for i in range(rows)
        for j in range(cols)
    }
    edges: list[tuple[int, int]] = []
    for i in range(rows):
        for j in range(cols):
            if j + 1 < cols:
                edges.append((nid(i, j), nid(i, j + 1)))
            if i + 1 < rows:
                edges.append((nid(i, j), nid(i + 1, j)))
                k = j + 1 if i % 2 else j - 1  # the other upper neighbour
                if 0 <= k < cols:
                    edges.append((nid(i, j), nid(i + 1, k)))
    topo = Topology()
    for s, (u, v) in enumerate(edges):
        if rng.random() < 0.5:
            u, v = v, u
        topo.connect(first_strut + s, Side.LOWER, u)
        topo.connect(first_strut + s, Side.UPPER, v)
    return truth_from_positions(topo, pos, rng)


@dataclass(frozen=True)
class LoadConfig:
    """What to generate.  Rates default to the agents' (``freesn_agent.config``)."""

    modules: int = 1000
    seed: int = 0
    #: fraction of struts with one connector not yet identified
    unidentified: float = 0.05
    #: those connectors connect this long after the start (s): a restarted coordinator first
    #: recovers the identified truss from the reports, then new connections join it
    connect_after_s: float = 1.0
    localizer_hz: float = 20.0  # node report rate
    report_hz: float = 20.0  # strut report rate
    heartbeat_s: float = 0.5
    #: estimate noise (paper Table II model, :class:`NoiseModel`); ``None``: exact estimates
    noise: NoiseModel | None = None
    #: phases of the report period over which modules are spread (sends batched per phase)
    slots: int = 10
    #: ``(k, n)``: this process runs the modules whose index ``i`` has ``i % n == k``
    shard: tuple[int, int] = (0, 1)
    #: node ids start here, strut ids start here
    first_node: int = 1
    first_strut: int = 1
    epoch: int = 1


@dataclass
class TrackTruth:
    """A connector as its node sees it: track ``track_id`` at ``p_n`` (unit, N), on ``side`` of
    ``strut_id`` (the truth); ``claim``: the identity the node reports (``None``: unknown)."""

    track_id: int
    p_n: tuple[float, float, float]
    strut_id: int
    side: Side
    claim: tuple[int, Side] | None
    source: pm.IdSource = pm.IdSource.DECODED
    #: emulated decoder: the identity arrives at this time (``None``: not decoding)
    decode_at: float | None = None


class LoadTruth:
    """The configuration every process of a run builds from the same seed: the truss, the module
    estimates its agents report, the tracks of each node and the connectors left unidentified."""

    def __init__(self, cfg: LoadConfig) -> None:
        rng = np.random.default_rng(cfg.seed)
        rows, cols = lattice_shape(cfg.modules)
        self.truss: TrussTruth = triangle_lattice(
            rows, cols, rng, first_node=cfg.first_node, first_strut=cfg.first_strut
        )
        topo = self.truss.topology
        est = exact_estimates(self.truss)
        if cfg.noise is not None:
            est = noisy_estimates(est, rng, cfg.noise)
        self.q_h_n: dict[int, tuple[float, float, float, float]] = {
            k: _t4(q) for k, q in est.q_h_n.items()
        }
        self.yaw_diff = dict(est.yaw_diff)
        # q_h_s in the H frame of either side's node: H_up = yaw(-ψ) H_lo (Sec. IV-B3)
        self.q_h_s: dict[tuple[int, Side], tuple[float, float, float, float]] = {}
        for sid, (ref, q) in est.q_h_s.items():
            assert ref == topo.attachment(sid, Side.LOWER)
            self.q_h_s[(sid, Side.LOWER)] = _t4(q)
            self.q_h_s[(sid, Side.UPPER)] = _t4(
                quat.mul(quat.yaw_quat(-self.yaw_diff[sid]), np.asarray(q))
            )
        #: strut tilt (rad, angle of z_S from the vertical), what its accelerometer gives
        self.tilt = {
            sid: math.acos(max(-1.0, min(1.0, float(quat.rotate(q, [0.0, 0.0, 1.0])[2]))))
            for sid, q in self.truss.strut_orientation.items()
        }
        struts = topo.struts()
        k = round(cfg.unidentified * len(struts))
        chosen: list[int] = rng.choice(len(struts), size=k, replace=False).tolist() if k else []
        self.unknown: set[tuple[int, Side]] = {
            (struts[int(i)], Side(int(rng.integers(2)))) for i in chosen
        }
        self.tracks: dict[int, list[TrackTruth]] = {nid: [] for nid in topo.nodes()}
        for sid in struts:
            z_w = quat.rotate(self.truss.strut_orientation[sid], [0.0, 0.0, 1.0])
            for side in Side:
                nid = topo.attachment(sid, side)
                assert nid is not None
                # p = z_S for the lower array, -z_S for the upper (Sec. IV-A), in N
                p = quat.rotate(quat.conj(self.truss.node_orientation[nid]), side.z_sign * z_w)
                tl = self.tracks[nid]
                tl.append(
                    TrackTruth(
                        len(tl) + 1,
                        _t3(p),
                        sid,
                        side,
                        None if (sid, side) in self.unknown else (sid, side),
                    )
                )

    @property
    def topology(self) -> Topology:
        return self.truss.topology

    def modules(self) -> list[pm.ModuleId]:
        """Every module of the configuration: nodes then struts, by id."""
        topo = self.topology
        return [pm.ModuleId.node(n) for n in topo.nodes()] + [
            pm.ModuleId.strut(s) for s in topo.struts()
        ]

    def fits(self, sid: int, side: Side, z_est_h: Sequence[float], tol: float) -> bool:
        """Does ``side`` of strut ``sid`` fit a request's axis (``StrutCore.fits``: the tilt)?"""
        want = math.acos(max(-1.0, min(1.0, z_est_h[2] * side.z_sign)))
        return abs(self.tilt[sid] - want) <= tol


def _t3(v: Any) -> tuple[float, float, float]:
    return float(v[0]), float(v[1]), float(v[2])


def _t4(q: Any) -> tuple[float, float, float, float]:
    return float(q[0]), float(q[1]), float(q[2]), float(q[3])


# --------------------------------------------------------------------------- synthetic agents


@dataclass
class _Counters:
    """What the synthetic agents saw of the coordinator's decisions (truth-checked)."""

    assigned: int = 0
    cleared: int = 0
    attached: int = 0
    wrong: int = 0
    decoded: int = 0
    requests: int = 0
    bit_streams: int = 0
    received: dict[str, int] = field(default_factory=dict)


class SyntheticNode:
    """A node that reports its tracks at ``localizer_hz`` (sans-IO: :meth:`report`,
    :meth:`on_message` take ``now``; replies are queued in :attr:`outbox`)."""

    kind = pm.ModuleKind.NODE

    def __init__(self, num: int, truth: LoadTruth, counters: _Counters) -> None:
        self.num = num
        self.truth = truth
        self.counters = counters
        self.tracks = truth.tracks[num]
        self.q_h_n = truth.q_h_n[num]
        self.outbox: list[tuple[pm.ModuleId, pm.Message]] = []
        self._wire: tuple[pm.Track, ...] | None = None
        #: when the not-yet-identified connectors connect (the generator sets it at start)
        self.connect_at = 0.0
        self._connected = False

    def _track_records(self, now: float) -> tuple[pm.Track, ...]:
        if not self._connected and now >= self.connect_at:
            self._connected, self._wire = True, None
        for t in self.tracks:
            if t.decode_at is not None and now >= t.decode_at:
                t.decode_at = None
                if t.claim is None:  # the frame of the strut really there
                    t.claim, t.source = (t.strut_id, t.side), pm.IdSource.DECODED
                    self.counters.decoded += 1
                    self._wire = None
        if self._wire is None:
            self._wire = tuple(
                pm.Track(
                    t.track_id,
                    t.p_n,
                    1.0,
                    None if t.claim is None else t.claim[0],
                    None if t.claim is None else t.claim[1],
                    pm.IdSource.NONE if t.claim is None else t.source,
                    t.decode_at is not None,
                )
                for t in self.tracks
                if self._connected or (t.strut_id, t.side) not in self.truth.unknown
            )
        return self._wire

    def report(self, now: float) -> pm.NodeReport:
        return pm.NodeReport(
            stamp_ns=int(now * 1e9),
            q_h_n=self.q_h_n,
            omega_n=(0.0, 0.0, 0.0),
            sensor_ok=(1 << 42) - 1,
            tracks=self._track_records(now),
        )

    def on_message(self, now: float, src: pm.ModuleId, msg: pm.Message) -> pm.CommandAck | None:
        if isinstance(msg, pm.AssignTrack):
            t = next((t for t in self.tracks if t.track_id == msg.track_id), None)
            if t is None:
                return pm.CommandAck(msg.command_id, pm.AckStatus.REJECTED, "no such track")
            self._wire = None
            if msg.strut_id is None or msg.side is None:  # cleared: identify it again
                self.counters.cleared += 1
                t.claim, t.source, t.decode_at = None, pm.IdSource.NONE, None
                return pm.CommandAck(msg.command_id)
            self.counters.assigned += 1
            if msg.strut_id != t.strut_id or msg.side != t.side:
                self.counters.wrong += 1  # obeyed, as a node would: the coordinator decides
            t.claim, t.source, t.decode_at = (msg.strut_id, msg.side), pm.IdSource.ASSIGNED, None
            return pm.CommandAck(msg.command_id)
        if isinstance(msg, pm.IdentifyRequest):
            self.counters.requests += 1
            for part in msg.split():
                if part.node != pm.ModuleId.node(self.num):
                    continue
                t = next((t for t in self.tracks if t.track_id == part.track_id), None)
                if t is None or t.claim is not None or t.decode_at is not None:
                    continue
                # the strut on this connector encodes iff it fits (emulated magnetic channel)
                if self.truth.fits(t.strut_id, t.side, part.z_est_h, part.tolerance_rad):
                    bits = part.frame_bits or 15
                    t.decode_at = now + bits / part.bit_rate_hz
                    self._wire = None
            return None
        if isinstance(msg, pm.Hello) and msg.reply:
            self.outbox.append((src, self._hello(False)))
            return None
        if isinstance(msg, pm.Command):
            return pm.CommandAck(msg.command_id, pm.AckStatus.UNSUPPORTED)
        return None

    def _hello(self, reply: bool) -> pm.Hello:
        caps = pm.Capability.LOCALIZER | pm.Capability.DECODER
        return pm.Hello("freesn-loadgen-node/0.1", 0.5, int(caps), reply=reply)


_LOWER_ATTACHED = int(pm.StrutFlags.LOWER_ATTACHED)
_UPPER_ATTACHED = int(pm.StrutFlags.UPPER_ATTACHED)
_ENCODING = int(pm.StrutFlags.ENCODING)


class SyntheticStrut:
    """A strut that reports its orientation and attachments at ``report_hz``."""

    kind = pm.ModuleKind.STRUT

    def __init__(self, num: int, truth: LoadTruth, counters: _Counters) -> None:
        self.num = num
        self.truth = truth
        self.counters = counters
        topo = truth.topology
        self.true_node = {s: topo.attachment(num, s) for s in Side}
        self.node: dict[Side, pm.ModuleId | None] = {
            s: None if (num, s) in truth.unknown else pm.ModuleId.node(int(n))  # type: ignore[arg-type]
            for s, n in self.true_node.items()
        }
        self.encoding: dict[Side, int] = {}
        self.outbox: list[tuple[pm.ModuleId, pm.Message]] = []

    def _hello(self, reply: bool) -> pm.Hello:
        caps = pm.Capability.ENCODER | pm.Capability.LIFTER | pm.Capability.VEHICLE
        return pm.Hello("freesn-loadgen-strut/0.1", 0.5, int(caps), reply=reply)

    def report(self, now: float) -> pm.StrutReport:
        lo, up = self.node[Side.LOWER], self.node[Side.UPPER]
        ref = Side.LOWER if lo is not None else Side.UPPER if up is not None else None
        flags = 0
        if lo is not None:
            flags |= _LOWER_ATTACHED
        if up is not None:
            flags |= _UPPER_ATTACHED
        if self.encoding:
            flags |= _ENCODING
        q = (1.0, 0.0, 0.0, 0.0) if ref is None else self.truth.q_h_s[(self.num, ref)]
        both = lo is not None and up is not None
        return pm.StrutReport(
            stamp_ns=int(now * 1e9),
            ref_node=None if ref is None else self.node[ref],
            q_h_s=q,
            flags=flags,
            magnet_height=(0.0, 0.0),
            yaw_diff=self.truth.yaw_diff[self.num] if both else None,
            attached=(lo, up),
            wheel_speed=(0.0, 0.0, 0.0, 0.0),
        )

    def on_message(self, now: float, src: pm.ModuleId, msg: pm.Message) -> pm.CommandAck | None:
        if isinstance(msg, pm.AttachSide):
            self.counters.attached += 1
            true = self.true_node[msg.side]
            if msg.node is not None and msg.node != pm.ModuleId.node(int(true or 0)):
                self.counters.wrong += 1
            self.node[msg.side] = msg.node
            self.encoding.pop(msg.side, None)
            return pm.CommandAck(msg.command_id)
        if isinstance(msg, pm.IdentifyRequest):
            self.counters.requests += 1
            for part in msg.split():
                if part.candidates and self.num not in part.candidates:
                    continue
                for side in Side:
                    if not part.sides & (1 << int(side)) or self.node[side] is not None:
                        continue
                    # as StrutCore: one BitStreamStart per fitting request (one frame encodes,
                    # the last request answered is the one a stop names)
                    if self.truth.fits(self.num, side, part.z_est_h, part.tolerance_rad):
                        self.encoding[side] = part.request_id
                        self.counters.bit_streams += 1
                        n_bits = part.frame_bits or 15
                        self.outbox.append(
                            (
                                pm.ModuleId.coordinator(),
                                pm.BitStreamStart(
                                    part.request_id, side, part.bit_rate_hz, n_bits, 0, 1, 0.0
                                ),
                            )
                        )
            return None
        if isinstance(msg, pm.BitStreamStop):
            for side in Side if msg.side is None else (msg.side,):
                if msg.request_id in (0, self.encoding.get(side)):
                    self.encoding.pop(side, None)
            return None
        if isinstance(msg, pm.Hello) and msg.reply:
            self.outbox.append((src, self._hello(False)))
            return None
        if isinstance(msg, pm.Command):
            return pm.CommandAck(msg.command_id, pm.AckStatus.UNSUPPORTED)
        return None


Agent = SyntheticNode | SyntheticStrut


# --------------------------------------------------------------------------- the generator


class LoadGenerator:
    """The synthetic modules of one process and their links (sans-IO: :meth:`step` returns the
    datagrams due at ``now``, :meth:`receive` takes one datagram)."""

    def __init__(
        self,
        cfg: LoadConfig,
        key: SwarmKey | KeyRing,
        coordinator: Addr,
        truth: LoadTruth | None = None,
        now: float = 0.0,
    ) -> None:
        self.cfg = cfg
        self.key = key
        self.truth = truth or LoadTruth(cfg)
        self.coordinator = coordinator
        self.coord_id = pm.ModuleId.coordinator()
        self.counters = _Counters()
        k, n = cfg.shard
        if not 0 <= k < n:
            raise ValueError(f"shard {k}/{n}: need 0 <= k < n")
        mine = [m for i, m in enumerate(self.truth.modules()) if i % n == k]
        self.links: dict[int, Link] = {}  # packed id -> link
        self.agents: dict[int, Agent] = {}
        for m in mine:
            self.links[m.packed] = Link(m, key, cfg.epoch, now=now)
            a: Agent = (
                SyntheticNode(m.num, self.truth, self.counters)
                if m.kind is pm.ModuleKind.NODE
                else SyntheticStrut(m.num, self.truth, self.counters)
            )
            self.agents[m.packed] = a
        order = list(self.agents)
        self._phase = {p: i % cfg.slots for i, p in enumerate(order)}
        self._by_slot: list[list[int]] = [[] for _ in range(cfg.slots)]
        for p, s in self._phase.items():
            self._by_slot[s].append(p)
        self.t0 = now
        self._step = 0
        self._started = False
        self._out: list[Datagram] = []
        self.sent = 0
        self.received = 0
        self.unknown_dst = 0

    @property
    def step_s(self) -> float:
        """The time between two batches (s): the report period over ``slots``."""
        return 1.0 / max(self.cfg.localizer_hz, self.cfg.report_hz) / self.cfg.slots

    @property
    def next_due(self) -> float:
        """When the next batch is due (same clock as ``now``)."""
        return self.t0 + self._step * self.step_s

    def _send(self, now: float, packed: int, msg: pm.Message) -> None:
        link = self.links[packed]
        link.send(msg, self.coordinator, self.coord_id)
        self._out += link.datagrams_to_send(now)

    def start(self, now: float) -> list[Datagram]:
        """Every module's ``Hello(reply=True)``."""
        self.t0 = now
        self._started = True
        for p, a in self.agents.items():
            if isinstance(a, SyntheticNode):
                a.connect_at = now + self.cfg.connect_after_s
            self._send(now, p, a._hello(True))
        return self.flush()

    def step(self, now: float) -> list[Datagram]:
        """Reports (and heartbeats) of every phase due by ``now``; call every :attr:`step_s`."""
        if not self._started:
            self.start(now)
        dt = self.step_s
        slots = self.cfg.slots
        hb_every = max(1, round(self.cfg.heartbeat_s / (dt * slots)))
        while self.t0 + self._step * dt <= now:
            k = self._step
            self._step += 1
            slot, period = k % slots, k // slots
            beat = period % hb_every == 0
            for p in self._by_slot[slot]:
                a = self.agents[p]
                self._send(now, p, a.report(now))
                if beat:
                    link = self.links[p]
                    hb = pm.Heartbeat(now - self.t0, pm.Health(pm.HealthStatus.OK), link.drops())
                    self._send(now, p, hb)
        return self.flush()

    def receive(self, data: bytes, addr: Addr, now: float) -> None:
        """One datagram from the coordinator, to the module its header names."""
        self.received += 1
        dst = int.from_bytes(data[8:10], "big") if len(data) >= 10 else -1
        link = self.links.get(dst)
        if link is None:
            self.unknown_dst += 1
            return
        agent = self.agents[dst]
        for ev in link.receive_datagram(data, addr, now):
            if not isinstance(ev, Received):
                continue
            name = type(ev.message).__name__
            self.counters.received[name] = self.counters.received.get(name, 0) + 1
            ack = agent.on_message(now, ev.src, ev.message)
            if ack is not None and isinstance(ev.message, pm.Command):
                link.ack(ev, ack.status, ack.detail)
            for dst_id, msg in agent.outbox:
                link.send(msg, self.coordinator if dst_id == self.coord_id else ev.addr, dst_id)
            agent.outbox.clear()
            self._out += link.datagrams_to_send(now)

    def flush(self) -> list[Datagram]:
        out, self._out = self._out, []
        self.sent += len(out)
        return out

    def stats(self) -> dict[str, Any]:
        c = self.counters
        return {
            "modules": len(self.agents),
            "sent": self.sent,
            "received": self.received,
            "unknown_dst": self.unknown_dst,
            "dropped": sum(link.stats.dropped_total for link in self.links.values()),
            "assigned": c.assigned,
            "cleared": c.cleared,
            "attached": c.attached,
            "wrong": c.wrong,
            "decoded": c.decoded,
            "requests": c.requests,
            "bit_streams": c.bit_streams,
            "messages_received": dict(sorted(c.received.items())),
        }


# --------------------------------------------------------------------------- asyncio driver


class _Proto(asyncio.DatagramProtocol):
    def __init__(self, gen: LoadGenerator, clock: Any) -> None:
        self.gen = gen
        self.clock = clock
        self.transport: DatagramTransport | None = None

    def connection_made(self, transport: Any) -> None:
        if self.transport is None:  # the first of several (one per module): send through it
            self.transport = transport

    def datagram_received(self, data: bytes, addr: Addr) -> None:
        self.gen.receive(data, addr, self.clock())
        out = self.gen.flush()
        tr = self.transport
        if tr is not None:
            for d, a in out:
                tr.sendto(d, a)


async def run_load(
    gen: LoadGenerator,
    duration_s: float,
    *,
    bind: Addr = ("127.0.0.1", 0),
    stop: asyncio.Event | None = None,
    transport: Transport | None = None,
) -> dict[str, Any]:
    """Drive ``gen`` for ``duration_s`` s (or until ``stop``) on one UDP socket (default), or on
    ``transport`` (one endpoint per module if it routes by module id, e.g. Zenoh); its stats
    plus ``late_s`` (the worst lag of a batch behind its schedule) and the process CPU time."""
    loop = asyncio.get_running_loop()
    proto = _Proto(gen, loop.time)
    # batched reads and a large receive buffer (protocol.transport.UdpTransport): the
    # coordinator's heartbeats to every module of this process arrive on this one socket
    via = transport or UdpTransport()
    ids = [pm.ModuleId.from_packed(p) for p in gen.agents] if via.by_id else [None]
    extra = [await via.open(proto, bind, m or pm.ModuleId.client(0)) for m in ids]
    tr = extra[0]
    proto.transport = tr
    cpu0, t0 = time.process_time(), loop.time()
    late = 0.0
    try:
        for d, a in gen.start(t0):
            tr.sendto(d, a)
        while loop.time() - t0 < duration_s and not (stop is not None and stop.is_set()):
            due = gen.next_due
            now = loop.time()
            late = max(late, now - due)
            for d, a in gen.step(now):
                tr.sendto(d, a)
            await asyncio.sleep(max(0.0, gen.next_due - loop.time()))
    finally:
        for t in extra:
            t.close()
    out = gen.stats()
    out["duration_s"] = loop.time() - t0
    out["late_s"] = round(late, 4)
    out["cpu_s"] = round(time.process_time() - cpu0, 3)
    return out


@dataclass
class SimRun:
    """What :func:`simulate` measured: the coordinator's link (``stats``: what crossed it) and
    the process CPU time (s) spent on the coordinator's side (its link and core, not ``gen``)."""

    link: Link
    coordinator_cpu_s: float
    simulated_s: float


def simulate(gen: LoadGenerator, core: Any, duration_s: float, tick_hz: float = 20.0) -> SimRun:
    """Run ``gen`` against a coordinator core in simulated time, no sockets (deterministic; for
    tests and profiles): the coordinator's own :class:`~protocol.link.Link` verifies every
    datagram, :class:`~freesn_coordinator.core.CoordinatorCore` ``core`` handles it and ticks at
    ``tick_hz``, the link's heartbeats and the core's messages go back to ``gen`` (a broadcast
    as one copy per alive peer of that kind, as the daemon does).  The coordinator's CPU time
    is the cost per simulated second that a daemon would add its socket and asyncio work to."""
    me, here = core.me, ("coordinator", 0)
    link = Link(me, gen.key, 7, now=gen.t0)
    kinds = (pm.ModuleKind.NODE, pm.ModuleKind.STRUT)
    there = gen.coordinator
    t, dt, k = gen.t0, gen.step_s, 0
    next_tick = t
    inbox = gen.start(t)
    cpu = 0.0
    while t < gen.t0 + duration_s:
        inbox += gen.step(t)
        c0 = time.process_time()
        for data, _ in inbox:
            for ev in link.receive_datagram(data, there, t):
                if isinstance(ev, Received):
                    ack = core.on_message(t, ev.src, ev.message, ev.epoch)
                    if ack is not None and isinstance(ev.message, pm.Command):
                        link.ack(ev, ack.status, ack.detail)
                elif isinstance(ev, PeerUp) and ev.peer.kind in kinds:
                    link.add_heartbeat(ev.peer)
        inbox = []
        if t >= next_tick:
            core.tick(t)
            next_tick += 1.0 / tick_hz
        due = link.next_timer()
        if due is not None and due <= t:
            link.handle_timer(t)
        for dst, msg in core.drain():
            for p in link.peers() if dst.is_broadcast else ():
                if p.alive and p.module.accepts(dst):
                    link.send(msg, here, p.module)
            if not dst.is_broadcast:
                link.send(msg, here, dst)
        back = link.datagrams_to_send(t)
        cpu += time.process_time() - c0
        for data, _ in back:
            gen.receive(data, here, t)
        inbox = gen.flush()
        k += 1
        t = gen.t0 + k * dt
    return SimRun(link, cpu, t - gen.t0)


def _addr(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return host or "127.0.0.1", int(port)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m freesn_lab.loadgen``: run one process of synthetic modules; prints its stats
    as JSON."""
    p = argparse.ArgumentParser(prog="freesn-loadgen", description=__doc__.split("\n")[0])
    p.add_argument("--modules", type=int, default=1000)
    p.add_argument("--coordinator", type=_addr, default=("127.0.0.1", 7600))
    p.add_argument("--duration", type=float, default=30.0, help="s")
    p.add_argument("--key", default=None, help="swarm key file (default: the test key)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--unidentified", type=float, default=0.05)
    p.add_argument("--shard", default="0/1", help="K/N: this process runs every N-th module")
    p.add_argument("--epoch", type=int, default=1)
    p.add_argument("--noise", action="store_true", help="paper Table II estimate noise")
    a = p.parse_args(argv)
    if a.key is None:
        from protocol.examples import TEST_KEY

        key: Any = TEST_KEY
    else:
        from protocol.signing import load_key

        key = load_key(a.key)
    k, _, n = a.shard.partition("/")
    cfg = LoadConfig(
        modules=a.modules,
        seed=a.seed,
        unidentified=a.unidentified,
        shard=(int(k), int(n or 1)),
        epoch=a.epoch,
        noise=NoiseModel() if a.noise else None,
    )

    async def go() -> dict[str, Any]:
        gen = LoadGenerator(cfg, key, a.coordinator, now=asyncio.get_running_loop().time())
        return await run_load(gen, a.duration)

    print(json.dumps(asyncio.run(go())))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
