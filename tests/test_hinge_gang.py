"""Hinge gang (freesn_agent/control/hinge.py HingeGang): two struts that carry one body about one
hinge (Fig. 18: s5 on b and s6 on c carry d about b–c) turn together on the mean of their
estimates; run one by one on their own biased estimates, the first done holds the body and the
other stalls.  The fake structure integrates each strut's Eq. 13 body rates, and the body turns
only while every strut that holds it drives the turn (else the still wheels hold it)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from freesn_agent import quat
from freesn_agent.control.arc import vehicle_axes
from freesn_agent.control.hinge import HingeGang, HingePhase, HingeTurn, WheelBurst, node_up
from freesn_agent.control.kinematics import odometry_omega
from freesn_agent.ids import Side

DT = 0.005
U = np.array([0.0, 1.0, 0.0])  # the hinge line (H frames of b and c: same direction here)


def _strut(z: np.ndarray, heading_err_deg: float) -> np.ndarray:
    """``q_h_s`` of a LOWER vehicle along ``z`` with ``x_V`` off the hinge normal by the angle."""
    x = np.cross(z, U)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    q = quat.from_matrix(np.column_stack([x, y, z]))
    return quat.mul(q, quat.from_axis_angle([0.0, 0.0, 1.0], math.radians(heading_err_deg)))


def _run(
    biases_deg: tuple[float, float], ganged: bool, turn_deg: float = 40.0
) -> tuple[str, float, int]:
    """Two struts, one body; estimates biased about the hinge.  Returns the outcome, the true
    body turn still missing at the end (deg) and the bursts sent."""
    z0 = [np.array([0.5, 0.5, math.sqrt(0.5)]), np.array([0.5, -0.5, math.sqrt(0.5)])]
    z0 = [z / np.linalg.norm(z) for z in z0]
    qs = [_strut(z0[0], 3.0), _strut(z0[1], -2.0)]
    targets = [quat.rotate(quat.from_axis_angle(U, math.radians(turn_deg)), z) for z in z0]
    bias = [quat.from_axis_angle(U, math.radians(b)) for b in biases_deg]
    turns = [HingeTurn(Side.LOWER, U, t, other_attached=True) for t in targets]
    gang = HingeGang(turns, [4, 4]) if ganged else None
    active: list[dict[str, tuple[WheelBurst, float]]] = [{}, {}]
    body = 0.0  # true turn of the body (rad)
    sent = 0
    t = 0.0
    while t < 200.0:
        est = [quat.mul(b, q) for b, q in zip(bias, qs, strict=True)]
        if gang is not None:
            if gang.done:
                break
            new = [(k, b) for k, b in gang.poll(t, est)]
        else:
            if all(x.done for x in turns):
                break
            new = [(k, b) for k in range(2) for b in turns[k].poll(t, est[k])]
        for k, b in new:
            sent += 1
            kind = "align" if turns[k].phase is HingePhase.ALIGN else "turn"
            active[k][b.side.name + kind] = (b, t + b.duration)
        on = [{n: b for n, (b, end) in a.items() if t < end} for a in active]
        turning = [any(n.endswith("turn") for n in o) for o in on]
        for k in range(2):
            lower = [b for n, b in on[k].items() if n.startswith("LOWER")]
            if not lower:
                continue
            if lower[0] in [b for n, b in on[k].items() if n.endswith("turn")] and not all(turning):
                continue  # the other strut's still wheels hold the body: stall
            w = np.asarray(odometry_omega(lower[0].left, lower[0].right, Side.LOWER))
            qs[k] = quat.normalize(quat.mul(qs[k], quat.from_rotvec(w * DT)))
        t += DT
    z = np.asarray(vehicle_axes(qs[0], Side.LOWER)[2])
    body = math.degrees(math.acos(float(np.clip(z @ targets[0], -1.0, 1.0))))
    phase = (
        gang.phase
        if gang is not None
        else next((x.phase for x in turns if x.phase is HingePhase.FAILED), HingePhase.DONE)
    )
    return phase.value, body, sent


def test_ganged_hinges_turn_the_body_on_the_mean_estimate() -> None:
    for biases in [(1.5, -1.5), (2.0, 0.5), (-2.5, 1.0)]:
        phase, missing, sent = _run(biases, ganged=True)
        assert phase == "done", biases
        # the body ends where the mean estimate says (its bias), within the 0.5° tolerance
        assert missing < abs(sum(biases) / 2) + 0.6, (biases, missing)
        assert sent <= 10  # alignments (each strut, both vehicles) and one or two turns


def test_one_by_one_the_struts_fight_over_the_body() -> None:
    phase, missing, _sent = _run((1.5, -1.5), ganged=False)
    assert phase == "failed"
    assert missing > 0.6


def test_gang_validates_its_members() -> None:
    t = HingeTurn(Side.LOWER, U, [0.0, 0.0, 1.0])
    try:
        HingeGang([t], [1, 2])
    except ValueError as exc:
        assert "one body key per turn" in str(exc)
    else:
        raise AssertionError("a body list of the wrong length was accepted")


def _tipping_gang(tip_deg: float | None) -> tuple[HingeGang, list[np.ndarray]]:
    z0 = [np.array([0.5, 0.5, math.sqrt(0.5)]), np.array([0.5, -0.5, math.sqrt(0.5)])]
    tip = None if tip_deg is None else math.radians(tip_deg)
    turns = [
        HingeTurn(Side.LOWER, U, quat.rotate(quat.from_axis_angle(U, 0.7), z), tip_max=tip)
        for z in z0
    ]
    return HingeGang(turns, [4, 4]), [_strut(z, 0.0) for z in z0]


def test_gang_fails_at_once_when_a_hinge_node_tips() -> None:
    # Fig. 18's roll-2 failure: the rear should rise, the front (with the hinge nodes) turned
    # back instead.  The nodes' attitudes (q_w_n, yaw included) tilt about the hinge line.
    gang, qs = _tipping_gang(10.0)
    yaw = quat.from_axis_angle([0.0, 0.0, 1.0], 0.8)  # a yaw of the node is no tip
    level = [quat.from_axis_angle([0.0, 0.0, 1.0], 0.3), yaw]
    assert gang.poll(0.0, qs, level)  # the first look: bursts start, attitudes recorded
    assert not gang.watch([quat.mul(yaw, level[0]), level[1]])
    assert not gang.watch([quat.mul(quat.from_axis_angle(U, math.radians(9.0)), level[0]), None])
    assert not gang.failure
    tipped = quat.mul(quat.from_axis_angle(U, math.radians(11.0)), level[0])
    assert gang.watch([tipped, level[1]])  # mid-burst: failed now, not at the next look
    assert gang.phase is HingePhase.FAILED and gang.done
    assert gang.turns[0].failure.startswith("hinge node tipped 11.0 > 10 deg")
    assert gang.turns[0].tilt == pytest.approx(math.radians(11.0), abs=1e-9)
    assert gang.poll(100.0, qs, [tipped, level[1]]) == []


def test_gang_without_tip_limit_ignores_the_nodes() -> None:
    gang, qs = _tipping_gang(None)
    level = [quat.from_axis_angle([0.0, 0.0, 1.0], 0.0)] * 2
    gang.poll(0.0, qs, level)
    flipped = quat.from_axis_angle(U, math.radians(150.0))
    assert not gang.watch([flipped, flipped])
    assert gang.phase is not HingePhase.FAILED


def test_node_up_is_the_gravity_direction_in_the_node_frame() -> None:
    rng = np.random.default_rng(3)
    for q in quat.random(20, rng):
        up = np.array(node_up(q))
        assert np.allclose(quat.rotate(q, up), [0.0, 0.0, 1.0], atol=1e-12)
