"""The coordinator's runner fails a hinge step at once when a hinge node tips (``tip_max_deg``,
freesn_agent/control/hinge.py ``HingeGang.watch``): the node the vehicle sits on should not move,
so its tilt — from the node's own attitude estimate, ``NodeReport.q_h_n`` — turning past the
limit means its side of the hinge is turning instead of the strut's far side (Fig. 18's roll-2
failure: the front turned back over the hinge and the structure flipped).  The runner stops the
struts (StopAll) and names the task and the node, mid-burst."""

from __future__ import annotations

import math

from freesn_agent import quat
from freesn_agent.ids import Side
from protocol import messages as pm
from tests.test_behave import HINGE_DOC, Fake, P


def _node_report(f: Fake, now: float, node: int, tilt_deg: float) -> None:
    w, x, y, z = (float(c) for c in quat.from_axis_angle([1.0, 0.0, 0.0], math.radians(tilt_deg)))
    rep = pm.NodeReport(0, (w, x, y, z), (0.0, 0.0, 0.0), 0, ())
    f.r.on_node_report(now, node, rep)


def _strut_report(f: Fake, now: float) -> None:
    on = (pm.ModuleId.node(1), pm.ModuleId.node(2))
    q = quat.from_axis_angle([0.0, 1.0, 0.0], math.radians(30.0))
    rep = pm.StrutReport(0, on[0], tuple(q), 3, (0.0, 0.0), 0.0, on, (0.0,) * 4, ())
    f.r.on_strut_report(now, 1, rep)


def _runner(tip_max_deg: float | None) -> Fake:
    task = {**HINGE_DOC["task"][0], "axis": [1.0, 0.0, 0.0], "target": [0.0, 0.0, 1.0]}
    if tip_max_deg is not None:
        task["tip_max_deg"] = tip_max_deg
    f = Fake({**HINGE_DOC, "task": [task]})
    _strut_report(f, 0.0)
    assert f.behave(0.0, "test-hinge").status is pm.AckStatus.OK
    return f


def test_a_tipping_hinge_node_fails_the_step_mid_burst() -> None:
    f = _runner(10.0)
    assert f.r.run is not None
    t = 0.0
    for tilt in (0.0, 2.0, 6.0, 9.5):  # the node wobbles within its limit: the turn goes on
        _node_report(f, t, 2, tilt)
        _strut_report(f, t)
        f.tick(t)
        f.ack_all(t, f.cmds())
        assert f.r.run.phase is P.RUNNING, f.r.run.detail
        t += 0.05
    _node_report(f, t, 2, 12.0)  # node 2 (b, under the upper vehicle) tipped 12° from level
    f.tick(t)
    assert f.r.run.phase is P.FAILED
    assert "hinge node tipped 12.0 > 10 deg" in f.r.run.detail, f.r.run.detail
    assert f.r.run.detail.endswith("(node 2)"), f.r.run.detail
    stops = [d for d, m in f.cmds() if isinstance(m, pm.StopAll)]
    assert pm.ModuleId.strut(1) in stops


def test_without_tip_max_the_node_is_not_watched() -> None:
    f = _runner(None)
    assert f.r.run is not None
    _node_report(f, 0.0, 2, 0.0)
    f.tick(0.0)
    _node_report(f, 0.05, 2, 40.0)
    f.tick(0.05)
    assert f.r.run.phase is P.RUNNING
    assert any(isinstance(m, pm.WheelDrive) and m.side is Side.UPPER for _d, m in f.cmds())
