"""A strut drops an attachment its own evidence contradicts (issue 12, detach end to end): magnets
retracted past the holding limit, no report from the node; a lifted side answers no
identification request and refuses an AttachSide; an operator's MagnetHeight wins over a bit
frame."""

from __future__ import annotations

import math

import numpy as np

from freesn_agent.ids import Side
from freesn_agent.spec import SPEC
from freesn_agent.strut import StrutCore
from protocol import messages as pm

G = 9.80665
COORD = pm.ModuleId.coordinator()
NODE = pm.ModuleId.node(1)


def _attached(t: float = 0.0) -> StrutCore:
    c = StrutCore(5, rest_height=0.0006)
    c.on_imu(t, np.array([0.0, 0.0, G]), np.zeros(3))
    ack = c.on_message(t, COORD, pm.AttachSide(3, Side.LOWER, NODE, 4, True))
    assert ack is not None and ack.status is pm.AckStatus.OK
    return c


def _node_report(t: float, side: Side = Side.LOWER) -> pm.NodeReport:
    tr = pm.Track(4, (0.0, 0.0, 1.0), 0.9, 5, side, pm.IdSource.ASSIGNED, False)
    return pm.NodeReport(int(t * 1e9), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0, (tr,))


def _run(c: StrutCore, t0: float, t1: float, reports: bool, dt: float = 0.05) -> float:
    t = t0
    while t < t1:
        if reports:
            c.on_message(t, NODE, _node_report(t))
        c.lifter_targets(t)
        c.tick(t)
        t += dt
    return t


def test_retracting_the_magnets_releases_the_side_at_the_holding_limit() -> None:
    c = _attached()
    _run(c, 0.0, 1.0, reports=True)
    assert c.sides[Side.LOWER].node == NODE
    ack = c.on_message(1.0, COORD, pm.MagnetHeight(9, Side.LOWER, 0.009))
    assert ack is not None and ack.status is pm.AckStatus.OK
    # 0.6 mm -> 8 mm at 0.87 mm/s: 8.5 s; the node keeps reporting the (lifted) magnets
    t = _run(c, 1.0, 9.0, reports=True)
    assert c.sides[Side.LOWER].node == NODE
    _run(c, t, 10.5, reports=True)
    st = c.sides[Side.LOWER]
    assert st.node is None and st.height_est >= SPEC.magnet_release_height
    assert c.released and "retracted" in c.released[-1][3]
    # the node's reports do not re-attach a lifted side, and neither does the coordinator
    c.on_message(10.6, NODE, _node_report(10.6))
    assert st.node is None
    ack = c.on_message(10.7, COORD, pm.AttachSide(11, Side.LOWER, NODE, 4, True))
    assert ack is not None and ack.status is pm.AckStatus.REJECTED
    rep = [m for _, m in c.drain() if isinstance(m, pm.StrutReport)][-1]
    assert rep.attached == (None, None) and rep.magnet_height[0] >= SPEC.magnet_release_height
    # a lifted side fits no identification request (its tilt fits: the strut stands upright;
    # test_magnet_command_stops_a_bit_frame_on_that_side answers the same request)
    req = pm.IdentifyRequest(1, NODE, 4, (0.0, 0.0, 1.0), math.radians(10.0), 3)
    c.on_message(10.8, COORD, req)
    assert c.sides[Side.LOWER].encoder is None


def test_no_report_from_the_node_releases_the_side() -> None:
    c = _attached()
    t = _run(c, 0.0, 2.0, reports=True)
    assert c.sides[Side.LOWER].node == NODE
    _run(c, t, t + c.stale_after - 0.2, reports=False)
    assert c.sides[Side.LOWER].node == NODE
    _run(c, t + c.stale_after - 0.2, t + c.stale_after + 0.3, reports=False)
    assert c.sides[Side.LOWER].node is None and "no report" in c.released[-1][3]
    assert c.reference_side() is None and c.q_h_s is None


def test_coordinator_detach_and_reattach() -> None:
    c = _attached()
    _run(c, 0.0, 1.0, reports=True)
    c.on_message(1.0, COORD, pm.AttachSide(5, Side.LOWER, None, None, False))
    assert c.sides[Side.LOWER].node is None
    # a node's report naming the side does not attach it by itself (a garbage frame could) ...
    c.on_message(1.1, NODE, _node_report(1.1))
    assert c.sides[Side.LOWER].node is None
    # ... unless the side is sending its frame in answer to that node's request
    other = pm.ModuleId.node(2)
    c.on_message(1.2, COORD, pm.IdentifyRequest(1, other, 4, (0.0, 0.0, 1.0), 0.2, 3))
    assert c.sides[Side.LOWER].encoder is not None
    c.on_message(1.3, NODE, _node_report(1.3))
    assert c.sides[Side.LOWER].node is None  # node 1 did not ask
    c.on_message(1.4, other, _node_report(1.4))
    assert c.sides[Side.LOWER].node == other and c.sides[Side.LOWER].encoder is None


def test_magnet_command_stops_a_bit_frame_on_that_side() -> None:
    c = StrutCore(5, rest_height=0.0006)
    c.on_imu(0.0, np.array([0.0, 0.0, G]), np.zeros(3))
    req = pm.IdentifyRequest(1, NODE, 4, (0.0, 0.0, 1.0), math.radians(10.0), 3)
    c.on_message(0.0, COORD, req)
    assert c.sides[Side.LOWER].encoder is not None
    c.on_message(0.5, COORD, pm.MagnetHeight(2, Side.LOWER, 0.009))
    assert c.sides[Side.LOWER].encoder is None
    assert c.lifter_targets(0.6)[Side.LOWER] == 0.009
