"""The behaviour runner (Sec. V-B, Fig. 11), sans-IO with a fake clock: matching and refusals,
commands with ids, acks and idempotent retries, completion from StrutReport.done, topology waits,
done / failed / cancelled, the snapshot records and their formatting."""

from __future__ import annotations

import itertools
import math
from typing import Any

import pytest

from freesn_agent.ids import Side
from freesn_coordinator.behave import BehaviourRunner, behaviour_rows, format_behaviours
from freesn_coordinator.core import CoordinatorCore
from freesn_coordinator.library import load_library, parse_behaviour
from freesn_coordinator.topology import Topology
from protocol import messages as pm
from protocol.codec import snapshot_chunks
from protocol.status import SnapshotCollector
from tests.helpers import TETRA_APEX

L, U = Side.LOWER, Side.UPPER
CLIENT = pm.ModuleId.client(7)
P = pm.BehaviourPhase

# the tetrahedron scenario (freesn_sim/scenarios/tetrahedron.toml): base 1->2->3->1, up to apex 4
TETRA = {1: (1, 2), 2: (2, 3), 3: (3, 1), 4: (1, 4), 5: (2, 4), 6: (3, 4)}


def tetra(apex_strut: bool = True) -> Topology:
    t = Topology()
    for s, (lo, up) in TETRA.items():
        t.connect(s, L, lo)
        t.connect(s, U, up)
    if apex_strut:
        t.connect(7, L, 4)
    return t


#: a test behaviour on the same configuration: vehicle + magnet, a wait, a drive, a detach
TEST_DOC: dict[str, Any] = {
    "behaviour": {"name": "test-steps", "step_timeout_s": 30.0},
    "configuration": TETRA_APEX,
    "task": [
        {"kind": "vehicle", "strut": "top", "side": "lower", "target": [0.3, 0.0, 0.954]},
        {"kind": "magnet", "strut": "bc", "side": "upper", "height_m": 0.002},
        {"kind": "sync"},
        {"kind": "wait", "seconds": 1.0},
        {
            "kind": "drive",
            "strut": "top",
            "side": "lower",
            "left_rad_s": 1.0,
            "right_rad_s": -1.0,
            "duration_s": 0.5,
        },
        {"kind": "sync"},
        {"kind": "disconnect", "strut": "top", "side": "lower"},
        {"kind": "sync"},
        {"kind": "connect", "strut": "top", "side": "lower", "node": "apex"},
    ],
}


class Fake:
    """Runner + alive set + topology; ``cmds()`` drains the commands sent."""

    def __init__(self, doc: dict[str, Any] = TEST_DOC) -> None:
        ids = itertools.count(100)
        self.b = parse_behaviour(doc, "test.toml")
        shipped = [b for b in load_library() if b.name in ("fig9-wave", "tetra-roll-step")]
        self.r = BehaviourRunner([self.b, *shipped], lambda: next(ids))
        self.t = tetra()
        self.down: set[pm.ModuleId] = set()

    def alive(self, m: pm.ModuleId) -> bool:
        return m not in self.down

    def behave(self, now: float, name: str = "test-steps", **kw: Any) -> pm.CommandAck:
        msg = pm.Behave(1, pm.BehaveAction.START, name, **kw)
        return self.r.on_behave(now, CLIENT, msg, self.t, self.alive)

    def tick(self, now: float) -> None:
        self.r.tick(now, self.t, self.alive)

    def cmds(self) -> list[tuple[pm.ModuleId, pm.Message]]:
        return self.r.drain()

    def ack_all(self, now: float, out: list[tuple[pm.ModuleId, pm.Message]]) -> None:
        for dst, m in out:
            assert isinstance(m, pm.Command)
            self.r.on_ack(now, dst, m.command_id, pm.CommandAck(m.command_id))

    def report_done(self, now: float, strut: int, ids: tuple[int, ...]) -> None:
        rep = pm.StrutReport(0, None, (1.0, 0.0, 0.0, 0.0), 0, (0.0, 0.0), None, (None, None),
                             (0.0,) * 4, ids)  # fmt: skip
        self.r.on_strut_report(now, strut, rep)

    def state(self, now: float) -> pm.BehaviourState:
        return self.r.states(now, self.t)[0]


def test_matching_lists_behaviours_with_mappings() -> None:
    f = Fake()
    names = [b.name for b, _ in f.r.matching(f.t)]
    assert names == ["fig9-wave", "test-steps", "tetra-roll-step"]
    _, maps = next(x for x in f.r.matching(f.t) if x[0].name == "test-steps")
    # the apex is the node with the free strut; the base triangle maps in 3 rotations x 2
    # reflections, strut directions recorded per strut
    assert len(maps) == 6 and all(m.nodes["apex"] == 4 for m in maps)
    assert all(m.struts["top"] == (7, False) for m in maps)
    recs = f.r.states(0.0, f.t)
    assert [r.phase for r in recs] == [P.MATCHES] * 3
    st = next(r for r in recs if r.name == "test-steps")
    assert st.mappings == 6 and st.steps == 4 and st.nodes[3] == 4 and st.struts[6] == 7
    # a flipped strut is marked by its bit: strut "ca" runs c->a; mapped onto the scenario the
    # base edges of the first mapping keep or reverse their direction
    m = maps[0]
    want = sum(1 << k for k, s in enumerate(f.b.struts) if m.struts[s.name][1])
    assert st.flipped == want


def test_refusals_name_the_reason() -> None:
    f = Fake()
    ack = f.r.on_behave(0.0, pm.ModuleId.node(1), pm.Behave(1, 0, "test-steps"), f.t, f.alive)  # type: ignore[arg-type]
    assert ack.status is pm.AckStatus.REJECTED and "CLIENT" in ack.detail
    ack = f.behave(0.0, "no-such")
    assert ack.status is pm.AckStatus.REJECTED and "no behaviour 'no-such'" in ack.detail
    f.t = tetra(apex_strut=False)
    ack = f.behave(0.0)
    assert ack.status is pm.AckStatus.REJECTED
    assert (
        ack.detail
        == "does not match: needs 4 nodes, 7 struts, 1 free; has 4 nodes, 6 struts, 0 free"
    )
    f.t = tetra()
    f.down = {pm.ModuleId.strut(7)}
    ack = f.behave(0.0)
    assert ack.status is pm.AckStatus.REJECTED and "strut:7" in ack.detail
    f.down = set()
    assert f.behave(0.0, mapping=6).status is pm.AckStatus.REJECTED
    assert f.behave(0.0).status is pm.AckStatus.OK
    ack = f.behave(0.1, "fig9-wave")
    assert ack.status is pm.AckStatus.REJECTED and "test-steps is running" in ack.detail


def test_runs_to_done_with_completion_reports() -> None:
    f = Fake()
    assert f.behave(0.0).detail == "started test-steps (mapping 1 of 6)"
    out = f.cmds()
    kinds = sorted((type(m).__name__, d.num) for d, m in out)
    m = f.r.run.mapping  # type: ignore[union-attr]
    bc = m.struts["bc"][0]
    assert kinds == sorted([("VehicleTarget", 7), ("MagnetHeight", bc)])
    vt = next(msg for _, msg in out if isinstance(msg, pm.VehicleTarget))
    mh = next(msg for _, msg in out if isinstance(msg, pm.MagnetHeight))
    n = math.hypot(0.3, 0.954)  # the file's target, normalised when loaded
    assert vt.side is L and vt.target == pytest.approx((0.3 / n, 0.0, 0.954 / n), abs=1e-12)
    assert mh.side is m.actual_side("bc", U) and mh.height_m == pytest.approx(0.002)
    assert vt.command_id != mh.command_id
    f.ack_all(0.1, out)
    f.tick(0.2)
    assert f.state(0.2).step == 0 and "waiting for tasks [0, 1]" in f.state(0.2).detail
    f.report_done(1.0, 7, (vt.command_id,))
    f.report_done(1.0, bc, (999,))  # another command's completion: ignored
    f.tick(1.0)
    assert f.state(1.0).step == 0 and "[1]" in f.state(1.0).detail
    f.report_done(2.0, bc, (mh.command_id,))
    f.tick(2.0)  # step 2 starts: a wait and a wheel drive, done by the clock
    out = f.cmds()
    assert [type(msg).__name__ for _, msg in out] == ["WheelDrive"]
    assert f.state(2.0).step == 1
    f.tick(2.9)
    assert f.state(2.9).step == 1
    f.tick(3.05)  # the wait (1 s) is over: the disconnect step waits for the topology
    assert f.state(3.05).step == 2
    f.t.disconnect(7, L)
    f.tick(3.5)
    assert f.state(3.5).step == 3  # now waiting for the connect (re-identification)
    f.tick(4.0)
    assert f.state(4.0).phase is P.RUNNING
    f.t.connect(7, L, 4)
    f.tick(4.5)
    st = f.state(5.0)
    assert st.phase is P.DONE and st.elapsed_s == pytest.approx(4.5)
    assert f.cmds() == []  # no StopAll after a clean end


def test_lost_ack_is_retried_with_the_same_id() -> None:
    f = Fake()
    f.behave(0.0)
    out = f.cmds()
    dst, cmd = out[0]
    assert isinstance(cmd, pm.Command)
    f.r.on_ack(9.6, dst, cmd.command_id, None)  # the link gave up after its 12 tries
    f.tick(9.65)
    again = f.cmds()
    assert again == [(dst, cmd)]  # the very same command, same id: executed once
    f.r.on_ack(9.8, dst, cmd.command_id, pm.CommandAck(cmd.command_id))
    f.tick(9.85)
    assert f.cmds() == []


def test_refused_command_fails_and_stops_the_struts() -> None:
    f = Fake()
    f.behave(0.0)
    out = f.cmds()
    dst, vt = next((d, m) for d, m in out if isinstance(m, pm.VehicleTarget))
    refused = pm.CommandAck(
        vt.command_id, pm.AckStatus.REJECTED, "side is not on the reference node"
    )
    f.r.on_ack(0.1, dst, vt.command_id, refused)
    st = f.state(0.2)
    assert st.phase is P.FAILED
    assert st.detail == (
        "step 1/4: strut:7 refused VehicleTarget (REJECTED: side is not on the reference node)"
    )
    stops = f.cmds()
    assert sorted(d.num for d, m in stops if isinstance(m, pm.StopAll)) == list(range(1, 8))


def test_lost_module_fails_cleanly() -> None:
    f = Fake()
    f.behave(0.0)
    f.ack_all(0.1, f.cmds())
    f.down = {pm.ModuleId.strut(5)}
    f.tick(2.0)
    st = f.state(2.0)
    assert st.phase is P.FAILED and st.step == 0
    assert st.detail == "step 1/4: strut:5 lost (no datagram within the timeout)"
    stops = f.cmds()
    assert sorted(d.num for d, m in stops if isinstance(m, pm.StopAll)) == [1, 2, 3, 4, 6, 7]
    f.tick(3.0)
    assert f.state(3.0).phase is P.FAILED and f.cmds() == []


def test_step_timeout_fails() -> None:
    f = Fake()
    f.behave(0.0)
    f.ack_all(0.1, f.cmds())
    f.tick(29.0)
    assert f.state(29.0).phase is P.RUNNING
    f.tick(30.5)
    st = f.state(30.5)
    assert st.phase is P.FAILED
    assert st.detail == "step 1/4: timed out after 30 s waiting for tasks [0, 1]"


def test_stop_cancels() -> None:
    f = Fake()
    stop = pm.Behave(2, pm.BehaveAction.STOP)
    ack = f.r.on_behave(0.0, CLIENT, stop, f.t, f.alive)
    assert ack.status is pm.AckStatus.REJECTED and ack.detail == "nothing is running"
    f.behave(0.0)
    f.cmds()
    ack = f.r.on_behave(1.0, CLIENT, stop, f.t, f.alive)
    assert ack.status is pm.AckStatus.OK and ack.detail == "cancelled test-steps"
    assert len([m for _, m in f.cmds() if isinstance(m, pm.StopAll)]) == 7
    st = f.state(2.0)
    assert st.phase is P.CANCELLED and st.elapsed_s == pytest.approx(1.0)
    # a late completion changes nothing; a new start is possible
    f.report_done(2.0, 7, (100,))
    f.tick(2.1)
    assert f.state(2.1).phase is P.CANCELLED
    assert f.behave(3.0).status is pm.AckStatus.OK


def test_core_wiring_and_snapshot_round_trip() -> None:
    core = CoordinatorCore(optimise=False)
    for n in (1, 2, 3, 4):
        core.on_message(0.0, pm.ModuleId.node(n), pm.Hello("n", 0.5))
    for s in range(1, 8):
        core.on_message(0.0, pm.ModuleId.strut(s), pm.Hello("s", 0.5))
    for s, (lo, up) in TETRA.items():
        core.topology.connect(s, L, lo)
        core.topology.connect(s, U, up)
    core.topology.connect(7, L, 4)
    ack = core.on_message(0.1, CLIENT, pm.Behave(5, pm.BehaveAction.START, "fig9-wave"))
    assert ack is not None and ack.status is pm.AckStatus.OK, ack
    sent = [(d, m) for d, m in core.drain() if isinstance(m, pm.VehicleTarget)]
    assert [d.num for d, _ in sent] == [7]
    # an ack through the core, then the strut's completion report
    cid = sent[0][1].command_id
    core.on_command_result(0.2, pm.ModuleId.strut(7), cid, pm.CommandAck(cid))
    rep = pm.StrutReport(1, pm.ModuleId.node(4), (1.0, 0.0, 0.0, 0.0), 0, (0.0, 0.0), None,
                         (pm.ModuleId.node(4), None), (0.0,) * 4, (cid,))  # fmt: skip
    core.on_message(0.3, pm.ModuleId.strut(7), rep)
    core.tick(0.35)
    assert core.behave.run is not None and core.behave.run.sequencer.step == 1
    c = core.snapshot_content(0.4)
    chunks = snapshot_chunks(query_id=1, snapshot_id=1, stamp_ns=0, root=None,
                             modules=c.modules, edges=c.edges, behaviours=c.behaviours)  # fmt: skip
    col = SnapshotCollector()
    col.query()
    for ch in chunks:
        col.add(ch)
    got = col.merged().behaviours
    assert (got[0].name, got[0].phase) == ("fig9-wave", P.RUNNING)
    matches = {b.name for b in got[1:] if b.phase is P.MATCHES}
    assert {"fig9-wave", "tetra-roll-step"} <= matches and len(got) == 1 + len(matches)
    assert got[0].step == 1 and got[0].elapsed_s == pytest.approx(0.3, abs=1e-6)
    lib = {b.name: b for b in load_library()}
    rows = behaviour_rows(got, lib)
    assert rows[0]["nodes"]["b"] == 4 and rows[0]["struts"]["arm"] == [7, False]
    text = "\n".join(format_behaviours(rows))
    assert "fig9-wave            RUNNING   step 2/4 after 0.3 s" in text
    assert "arm=strut:7" in text and "b=node:4" in text
    assert format_behaviours([]) == ["behaviours: none matches the topology"]
    # a lost module through the core's registry (heartbeat timeout 1.5 s)
    for t in (1.0, 1.5):
        for n in (1, 2, 3, 4):
            core.on_message(t, pm.ModuleId.node(n), pm.Heartbeat(t, pm.Health()))
        for s in range(1, 7):
            core.on_message(t, pm.ModuleId.strut(s), pm.Heartbeat(t, pm.Health()))
    core.tick(2.0)
    run = core.behave.run
    assert run.phase is P.FAILED and "strut:7 lost" in run.detail
    stops = [d.num for d, m in core.drain() if isinstance(m, pm.StopAll)]
    assert stops == [1, 2, 3, 4, 5, 6]


HINGE_DOC: dict[str, Any] = {
    **TEST_DOC,
    "behaviour": {"name": "test-hinge", "step_timeout_s": 60.0},
    "task": [
        # strut ab's upper vehicle (on b, not its reference node a) turns it 100° about a hinge
        # at 60° from it: set below from the strut's start orientation
        {"kind": "hinge", "strut": "ab", "side": "upper", "target": [0, 0, 1], "axis": [1, 0, 0]},
    ],
}


def test_hinge_task_runs_as_wheel_bursts_on_the_reported_orientation() -> None:
    """The runner turns a hinge task into WheelDrive bursts from the strut's reports (here the
    upper side, so through the reported yaw difference), and it is done when the reported
    orientation is on target; integrating the bursts (Eq. 13) is the fake strut."""
    import numpy as np

    from freesn_agent import quat
    from freesn_agent.control.arc import vehicle_axes
    from freesn_agent.control.kinematics import odometry_omega

    rng = np.random.default_rng(3)
    q_b = quat.random(1, rng)[0]  # strut S in b's H frame
    z = np.asarray(vehicle_axes(q_b, U)[2])
    perp = np.cross(z, [0.3, -0.5, 0.8])
    perp /= np.linalg.norm(perp)
    axis = 0.5 * z + math.sqrt(0.75) * perp
    target = quat.rotate(quat.from_axis_angle(axis, math.radians(100.0)), z)
    doc = {**HINGE_DOC, "task": [{**HINGE_DOC["task"][0], "axis": list(axis),
                                  "target": list(target)}]}  # fmt: skip
    f = Fake(doc)
    psi = 0.7  # yaw of b's H frame in a's

    def report(now: float) -> None:
        q_a = quat.mul(quat.yaw_quat(psi), q_b)
        on = (pm.ModuleId.node(1), pm.ModuleId.node(2))
        rep = pm.StrutReport(0, on[0], tuple(q_a), 3, (0.0, 0.0), psi, on, (0.0,) * 4, ())
        f.r.on_strut_report(now, 1, rep)

    report(0.0)
    assert f.behave(0.0, "test-hinge").status is pm.AckStatus.OK
    bursts: dict[Side, tuple[pm.WheelDrive, float]] = {}
    sent = 0
    t, dt = 0.0, 0.01
    while f.r.run is not None and f.r.run.phase is P.RUNNING and t < 60.0:
        out = f.cmds()
        f.ack_all(t, out)
        for dst, m in out:
            assert dst == pm.ModuleId.strut(1) and isinstance(m, pm.WheelDrive)
            bursts[m.side] = (m, t + m.duration_s)
            sent += 1
        b = bursts.get(U)
        if b is not None and t < b[1]:
            w = np.asarray(odometry_omega(b[0].left_rad_s, b[0].right_rad_s, U))
            q_b = quat.normalize(quat.mul(q_b, quat.from_rotvec(w * dt)))
        t += dt
        report(t)
        f.tick(t)
    assert f.r.run is not None
    assert f.r.run.phase is P.DONE, f.r.run.detail
    z1 = np.asarray(vehicle_axes(q_b, U)[2])
    assert math.degrees(math.acos(min(1.0, float(z1 @ target)))) < 0.6
    assert 2 <= sent <= 6  # an alignment (both sides) and the turn, maybe one correction
    assert 15.0 < t < 30.0  # 100° at 5.7°/s plus the alignment and settling
    assert len(f.r.run.step_times) == 1 and f.r.run.step_times[0][1] is not None
