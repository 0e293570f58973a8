"""Hinge turn (freesn_agent/control/hinge.py): align x_V normal to the hinge, then constant Eq. 26
wheel speeds turn the strut rigidly about the hinge (checked by integrating Eq. 7 / Eq. 13)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from freesn_agent import quat
from freesn_agent.control.arc import vehicle_axes
from freesn_agent.control.hinge import HingePhase, HingeTurn, WheelBurst, hinge_errors
from freesn_agent.control.kinematics import odometry_omega
from freesn_agent.ids import Side

DT = 0.005


def _run(
    q: np.ndarray, side: Side, axis: np.ndarray, target: np.ndarray, other: bool
) -> tuple[HingeTurn, np.ndarray, float]:
    """Integrate the strut's rotation w.r.t. the node (Eq. 13 body rates of the driving side;
    an attached other side must steer the same spin, checked) until the turn ends; returns the
    final q and the largest change of angle(z_V, axis) during TURN bursts (rad)."""
    turn = HingeTurn(side, axis, target, other_attached=other)
    active: dict[Side, tuple[WheelBurst, float]] = {}
    cone0 = None
    worst = 0.0
    t = 0.0
    while not turn.done and t < 200.0:
        for b in turn.poll(t, q):
            active[b.side] = (b, t + b.duration)
        rates = {s: odometry_omega(b.left, b.right, s) for s, (b, end) in active.items() if t < end}
        if side in rates:
            w = np.asarray(rates[side])
            if side.other in rates:  # the far vehicle makes the same strut spin
                assert np.allclose(rates[side.other], w, atol=1e-12)
            q = quat.normalize(quat.mul(q, quat.from_rotvec(w * DT)))
        z = np.asarray(vehicle_axes(q, side)[2])
        if turn.phase is HingePhase.TURN and side in rates:
            cone = math.acos(float(np.clip(z @ axis, -1, 1)))
            cone0 = cone if cone0 is None else cone0
            worst = max(worst, abs(cone - cone0))
        else:
            cone0 = None
        t += DT
    return turn, q, worst


@pytest.mark.parametrize("side", [Side.LOWER, Side.UPPER])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_hinge_turn_reaches_the_target_on_the_cone_about_the_hinge(side: Side, seed: int) -> None:
    rng = np.random.default_rng(seed)
    q = quat.random(1, rng)[0]
    z = np.asarray(vehicle_axes(q, side)[2])
    # a hinge at 60° from the strut (an equilateral face) and a target 100° further round it
    perp = np.cross(z, rng.normal(size=3))
    perp /= np.linalg.norm(perp)
    axis = math.cos(math.radians(60)) * z + math.sin(math.radians(60)) * perp
    target = quat.rotate(quat.from_axis_angle(axis, math.radians(100.0)), z)
    turn, q1, worst = _run(q, side, axis, target, other=seed % 2 == 0)
    assert turn.phase is HingePhase.DONE, turn.failure
    z1 = np.asarray(vehicle_axes(q1, side)[2])
    assert math.degrees(math.acos(min(1.0, float(z1 @ target)))) < 0.6
    # the turn is about the hinge: z_V stays on its cone (to within the 1° heading tolerance)
    assert worst < math.radians(0.25)
    _, _, body = hinge_errors(q1, side, axis, target)
    assert abs(body[0]) < math.sin(math.radians(1.0))  # x_V normal to the hinge
    assert turn.rounds <= 3


def test_hinge_turn_fails_after_max_rounds_when_nothing_moves() -> None:
    q = np.array([1.0, 0.0, 0.0, 0.0])
    axis = np.array([math.sin(1.0), 0.0, math.cos(1.0)])
    target = quat.rotate(quat.from_axis_angle(axis, 1.0), [0.0, 0.0, 1.0])
    turn = HingeTurn(Side.LOWER, axis, target)
    t = 0.0
    while not turn.done:
        turn.poll(t, q)  # the strut never moves (stalled)
        t += 0.5
    assert turn.phase is HingePhase.FAILED
    assert "short after 8 bursts" in turn.failure
