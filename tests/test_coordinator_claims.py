"""Which identities the coordinator believes (issue 12: identification that never gives a wrong
id; detach and re-attach end to end).  Sans-IO: :class:`CoordinatorCore` fed with hand-made
reports, its outbox read back."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from freesn_agent.ids import Side
from freesn_agent.spec import SPEC
from freesn_coordinator.core import CoordinatorCore
from protocol import messages as pm

NODE1, NODE2 = pm.ModuleId.node(1), pm.ModuleId.node(2)
P_UP = (0.0, 0.0, 1.0)


def track(
    tid: int,
    strut: int | None = None,
    side: Side | None = None,
    source: pm.IdSource = pm.IdSource.NONE,
    p_n: tuple[float, float, float] = P_UP,
) -> pm.Track:
    return pm.Track(tid, p_n, 0.9, strut, side, source, strut is None)


def node_report(t: float, *tracks: pm.Track) -> pm.NodeReport:
    return pm.NodeReport(int(t * 1e9), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0, tuple(tracks))


def strut_report(
    t: float,
    attached: tuple[pm.ModuleId | None, pm.ModuleId | None] = (None, None),
    heights: tuple[float, float] = (0.0006, 0.0006),
) -> pm.StrutReport:
    ref = attached[0] or attached[1]
    return pm.StrutReport(
        stamp_ns=int(t * 1e9),
        ref_node=ref,
        q_h_s=(1.0, 0.0, 0.0, 0.0),
        flags=0,
        magnet_height=heights,
        yaw_diff=None,
        attached=attached,
        wheel_speed=(0.0, 0.0, 0.0, 0.0),
    )


def hello(core: CoordinatorCore, t: float, *mods: pm.ModuleId) -> None:
    for m in mods:
        core.on_message(t, m, pm.Hello("test", 0.5, 0, False))


def sent(core: CoordinatorCore, kind: type) -> list[tuple[pm.ModuleId, pm.Message]]:
    return [(d, m) for d, m in core.drain() if isinstance(m, kind)]


def run(core: CoordinatorCore, t0: float, t1: float, feed: object, dt: float = 0.1) -> float:
    """Call ``feed(t)`` and ``core.tick(t)`` every ``dt`` s from ``t0`` to ``t1``."""
    t = t0
    while t < t1:
        feed(t)  # type: ignore[operator]
        core.tick(t)
        t += dt
    return t


def test_phantom_strut_from_a_garbage_frame_is_refused_and_cleared() -> None:
    core = CoordinatorCore(optimise=False)
    hello(core, 0.0, NODE1)
    ghost = track(7, 128, Side.LOWER, pm.IdSource.DECODED)

    def feed(t: float) -> None:
        hello(core, t, NODE1)
        core.on_message(t, NODE1, node_report(t, ghost))

    hold = 3 * core.claim_hold_s  # an unregistered strut: registration may lag
    run(core, 0.0, hold - 0.5, feed)
    assert (128, Side.LOWER) not in core.edges and not core.topology.struts()
    assert not core.refused  # still held
    core.drain()
    run(core, hold - 0.5, hold + 1.0, feed)
    assert (128, Side.LOWER) not in core.edges
    assert [(r[1], r[2], r[3], r[5]) for r in core.refused] == [(1, 7, 128, "strut not registered")]
    clears = [m for d, m in sent(core, pm.AssignTrack) if d == NODE1 and m.strut_id is None]
    assert clears and clears[0].track_id == 7


def test_decoded_id_is_accepted_only_when_the_strut_answered_a_request_for_that_node() -> None:
    core = CoordinatorCore(optimise=False)
    s5 = pm.ModuleId.strut(5)
    hello(core, 0.0, NODE1, NODE2, s5)
    # node 1 has an unidentified track: the coordinator opens a request and sends a round
    core.on_message(0.1, NODE1, node_report(0.1, track(3)))
    core.tick(0.2)
    reqs = [m for d, m in sent(core, pm.IdentifyRequest) if d == s5]
    assert reqs and reqs[0].node == NODE1
    # node 2 claims a decoded strut 5 that was never asked about node 2: held, then refused
    claim2 = track(4, 5, Side.UPPER, pm.IdSource.DECODED)

    def feed2(t: float) -> None:
        hello(core, t, NODE1, NODE2, s5)
        core.on_message(t, NODE2, node_report(t, claim2))

    run(core, 0.3, 11.0, feed2)
    assert (5, Side.UPPER) not in core.edges
    assert core.refused and core.refused[-1][1:5] == (2, 4, 5, Side.UPPER)
    # strut 5 answers node 1's request on its lower side; node 1 decodes it: accepted
    core.on_message(11.0, s5, pm.BitStreamStart(reqs[0].request_id, Side.LOWER, 2.0, 19, 0, 3, 0))
    core.on_message(11.1, NODE1, node_report(11.1, track(3, 5, Side.LOWER, pm.IdSource.DECODED)))
    e = core.edges[(5, Side.LOWER)]
    assert (e.node, e.track_id, e.source) == (1, 3, pm.EdgeSource.DECODED)
    attach = [m for d, m in sent(core, pm.AttachSide) if d == s5]
    assert attach and attach[-1].node == NODE1 and attach[-1].side is Side.LOWER


def _connected(core: CoordinatorCore) -> tuple[pm.ModuleId, pm.Track]:
    """Strut 5's lower side identified on node 1 by the pose search's AssignTrack path."""
    s5 = pm.ModuleId.strut(5)
    hello(core, 0.0, NODE1, s5)
    tr = track(3, 5, Side.LOWER, pm.IdSource.ASSIGNED)
    core._connect(0.0, 5, Side.LOWER, 1, 3, pm.EdgeSource.SEARCH)
    core.drain()
    return s5, tr


def test_a_vanished_track_frees_the_connector_and_tells_the_strut() -> None:
    core = CoordinatorCore(optimise=False)
    s5, tr = _connected(core)
    core.on_message(0.1, NODE1, node_report(0.1, tr))
    core.on_message(0.2, NODE1, node_report(0.2))  # the track vanished
    core.tick(1.0)
    assert (5, Side.LOWER) in core.edges  # within the grace time
    hello(core, 2.5, NODE1, s5)
    core.tick(2.5)
    assert (5, Side.LOWER) not in core.edges
    out = core.drain()
    detach = [m for d, m in out if d == s5 and isinstance(m, pm.AttachSide)]
    assert detach and detach[0].node is None and detach[0].side is Side.LOWER
    # the strut did not hear it (lost datagram): its report still claims node 1 -> told again
    # (after the first 5 s, when a claiming strut could be one recovering a restart)
    core.on_message(6.0, s5, strut_report(6.0, (NODE1, None)))
    again = [m for d, m in sent(core, pm.AttachSide) if d == s5]
    assert again and again[0].node is None


def test_lifted_magnets_end_the_edge_and_clear_the_nodes_identity() -> None:
    core = CoordinatorCore(optimise=False)
    s5, tr = _connected(core)
    core.on_message(0.1, NODE1, node_report(0.1, tr))
    core.on_message(0.2, s5, strut_report(0.2, (NODE1, None)))
    assert (5, Side.LOWER) in core.edges
    lifted = (SPEC.magnet_release_height + 1e-4, 0.0006)
    core.on_message(0.3, s5, strut_report(0.3, (None, None), lifted))
    assert (5, Side.LOWER) not in core.edges
    clears = [m for d, m in sent(core, pm.AssignTrack) if d == NODE1]
    assert clears and clears[0].track_id == 3 and clears[0].strut_id is None
    # the node has not processed the clear yet and still reports the identity: not re-added
    core.on_message(0.4, NODE1, node_report(0.4, tr))
    assert (5, Side.LOWER) not in core.edges


def test_a_dead_struts_edges_leave_and_come_back_only_with_it() -> None:
    core = CoordinatorCore(optimise=False, heartbeat_timeout=1.5)
    s5, tr = _connected(core)

    def node_only(t: float) -> None:
        hello(core, t, NODE1)
        core.on_message(t, NODE1, node_report(t, tr))

    run(core, 0.1, 3.0, node_only)
    assert not core.registry.is_alive(s5)
    assert (5, Side.LOWER) not in core.edges  # the node still reports the identity
    run(core, 3.0, 20.0, node_only)
    assert (5, Side.LOWER) not in core.edges and not core.refused  # held while dead

    def both(t: float) -> None:
        node_only(t)
        core.on_message(t, s5, strut_report(t))

    run(core, 20.0, 20.5, both)
    e = core.edges[(5, Side.LOWER)]
    assert (e.node, e.source) == (1, pm.EdgeSource.RECOVERED)


def test_one_bad_edge_does_not_freeze_the_estimate() -> None:
    """Two separate struts on two nodes; strut 6 reports no reference node (its estimate is
    missing): strut 5's group still fuses, strut 6 is left out and reported."""
    core = CoordinatorCore(optimise=False)
    s5, s6 = pm.ModuleId.strut(5), pm.ModuleId.strut(6)
    hello(core, 0.0, NODE1, NODE2, s5, s6)
    core._connect(0.0, 5, Side.LOWER, 1, 3, pm.EdgeSource.SEARCH)
    core._connect(0.0, 6, Side.LOWER, 2, 4, pm.EdgeSource.SEARCH)
    core.on_message(0.1, NODE1, node_report(0.1, track(3, 5, Side.LOWER, pm.IdSource.ASSIGNED)))
    p6 = (0.0, math.sin(0.5), math.cos(0.5))
    core.on_message(0.1, NODE2, node_report(0.1, track(4, 6, Side.LOWER, pm.IdSource.ASSIGNED, p6)))
    core.on_message(0.1, s5, strut_report(0.1, (NODE1, None)))
    bad = strut_report(0.1, (NODE2, None))
    core.on_message(0.1, s6, dataclasses.replace(bad, ref_node=None))
    core.fuse(0.2)
    assert core.estimate is not None and 5 in core.estimate.strut_position
    assert 6 not in core.estimate.strut_position
    assert "strut 6" in core.unfit[6] and not core.fusion_errors
    # strut 6's estimate arrives: it is fused again
    core.on_message(0.3, s6, strut_report(0.3, (NODE2, None)))
    core.fuse(0.4)
    assert 6 in core.estimate.strut_position and not core.unfit
    assert np.all(np.isfinite(core.estimate.strut_position[6]))


def test_the_pose_search_offers_no_connector_whose_magnets_are_up() -> None:
    """A strut's free side with its magnets retracted is not a free end for Fig. 6's pose
    search (it would be attached to the node it is being lifted off, then dropped again)."""
    from freesn_coordinator.fusion import ConfigurationEstimate

    core = CoordinatorCore(optimise=False)
    s5, _ = _connected(core)  # strut 5 LOWER on node 1; its UPPER side free
    z = np.zeros(3)
    core.estimate = ConfigurationEstimate(
        roots=(1,),
        node_root={1: 1},
        strut_root={5: 1},
        node_position={1: z},
        node_orientation={1: np.array([1.0, 0.0, 0.0, 0.0])},
        node_yaw={1: 0.0},
        strut_position={5: np.array([0.0, 0.0, 0.1])},
        strut_orientation={5: np.array([1.0, 0.0, 0.0, 0.0])},
        free_end_position={5: np.array([0.0, 0.0, 0.2])},
    )
    down = (0.0006, SPEC.magnet_capture_height - 1e-4)
    core.on_message(0.2, s5, strut_report(0.2, (NODE1, None), down))
    assert list(core._free_ends(1)) == [5]
    assert core._free_ends(1)[5][0] is Side.UPPER
    up = (0.0006, SPEC.magnet_capture_height + 1e-4)
    core.on_message(0.3, s5, strut_report(0.3, (NODE1, None), up))
    assert core._free_ends(1) == {}
