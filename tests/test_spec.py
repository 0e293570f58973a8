"""Module specification (Table I)."""

from __future__ import annotations

import dataclasses

import pytest

from freesn_agent.spec import SPEC, ModuleSpec


def test_table1_values() -> None:
    assert SPEC.node_radius == 0.060 and SPEC.shell_thickness == 0.0008
    assert SPEC.sensor_radius == pytest.approx(0.053)
    assert SPEC.magnet.count == 8 and SPEC.magnet.remanence == 1.47
    assert (SPEC.magnet_height_min, SPEC.magnet_height_max) == (-0.015, 0.010)
    assert SPEC.strut_reach == pytest.approx(0.0985)
    assert SPEC.strut_reach_at(-0.005) == pytest.approx(0.1035)
    assert SPEC.strut_reach_at(0.005) == pytest.approx(0.0985)


def test_frozen_and_validated() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        SPEC.node_radius = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="wheel_interval"):
        ModuleSpec(wheel_interval=0.2)
