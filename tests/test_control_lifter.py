"""Lifter controller: limit-switch homing and magnet-height targets."""

from __future__ import annotations

import pytest

from freesn_agent.control import LifterController, LifterState
from freesn_agent.errors import ConfigError
from freesn_agent.spec import SPEC


class _Lifter:
    """Simulated lead-screw lifter: rated speed × duty, switch closed at the top stop."""

    def __init__(self, h: float, offset: float = 0.0) -> None:
        self.h = h
        self.offset = offset  # rated-speed error (the controller dead-reckons with the spec)

    def step(self, duty: float, dt: float) -> None:
        v = duty * SPEC.lifter_speed * (1.0 + self.offset)
        self.h = min(max(self.h + v * dt, SPEC.magnet_height_min), SPEC.magnet_height_max)

    @property
    def switch(self) -> bool:
        return self.h >= SPEC.magnet_height_max - 1e-9


def _run(ctrl: LifterController, lift: _Lifter, t: float, dt: float = 0.02) -> None:
    for _ in range(round(t / dt)):
        c = ctrl.update(dt, lift.switch)
        lift.step(c.duty, dt)


def test_homing_then_target() -> None:
    lift = _Lifter(-0.012)
    ctrl = LifterController()
    assert ctrl.update(0.02, lift.switch).state is LifterState.UNHOMED
    ctrl.home()
    ctrl.set_target(-0.005)
    _run(ctrl, lift, 60.0)
    assert ctrl.state is LifterState.HOLDING
    assert lift.h == pytest.approx(-0.005, abs=2e-4)
    assert ctrl.height == pytest.approx(-0.005, abs=1.1e-4)
    ctrl.set_target(0.008)
    _run(ctrl, lift, 30.0)
    assert lift.h == pytest.approx(0.008, abs=2e-4)


def test_homing_timeout_is_a_fault() -> None:
    ctrl = LifterController(homing_timeout=5.0)
    ctrl.home()
    for _ in range(300):  # the switch never closes (broken wire)
        c = ctrl.update(0.02, False)
    assert c.state is LifterState.FAULT and c.duty == 0.0


def test_target_outside_range_names_the_field() -> None:
    ctrl = LifterController()
    with pytest.raises(ConfigError, match="magnet height"):
        ctrl.set_target(0.02)


def test_switch_rezeroes_dead_reckoning_drift() -> None:
    lift = _Lifter(0.0, offset=0.05)  # the real lifter is 5 % faster than the spec
    ctrl = LifterController()
    ctrl.home()
    ctrl.set_target(SPEC.magnet_height_max)
    _run(ctrl, lift, 20.0)
    assert ctrl.height == pytest.approx(SPEC.magnet_height_max)
    assert ctrl.update(0.02, lift.switch).duty == 0.0
