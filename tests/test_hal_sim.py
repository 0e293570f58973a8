"""The ``sim`` backend: injected bus errors and dead sensors, and the node core's handling of
them (counted in health, NaN rows masked, never raised)."""

from __future__ import annotations

import numpy as np
import pytest

from freesn_agent.hal import HalContext, HalError, open_device
from freesn_agent.ids import Side
from freesn_agent.localizer.postprocess import Detections
from freesn_agent.node import NodeCore
from protocol import messages as pm


class Port:
    def __init__(self) -> None:
        self.h = {(5, Side.LOWER): 0.0}

    def node_magnetometers(self, node_id: int) -> np.ndarray:
        return np.full((42, 3), 1e-3)

    def node_imu(self, node_id: int) -> tuple[np.ndarray, np.ndarray]:
        return np.array([0.0, 0.0, 9.81]), np.zeros(3)

    def strut_imu(self, strut_id: int) -> tuple[np.ndarray, np.ndarray]:
        return np.array([0.0, 0.0, 9.81]), np.zeros(3)

    def strut_encoders(self, strut_id: int) -> np.ndarray:
        return np.zeros((2, 2))

    def strut_set_wheels(self, strut_id: int, side: Side, left: float, right: float) -> None:
        pass

    def strut_set_magnet_target(self, strut_id: int, side: Side, height: float) -> None:
        self.h[(strut_id, side)] = height

    def strut_magnet_height(self, strut_id: int, side: Side) -> float:
        return self.h[(strut_id, side)]


class NoArrays:
    def locate(self, readings: np.ndarray, dead: np.ndarray) -> Detections:
        assert np.isfinite(readings).all()  # NaN rows were masked before the model
        return Detections(np.zeros((0, 3)), np.zeros(0), np.zeros(0, dtype=np.int64))


def test_sim_faults_are_counted_not_raised() -> None:
    ctx = HalContext(1, "node", sim=Port())
    mag = open_device(
        "magnetometer", {"backend": "sim", "fail_rate": 0.3, "bad_sensor_rate": 0.1, "seed": 4}, ctx
    )
    core = NodeCore(1, NoArrays())
    fails = 0
    for k in range(200):
        try:
            b = mag.read()
        except HalError as exc:
            fails += 1
            core.on_magnetometer_error(exc)
            continue
        core.on_magnetometers(k * 0.05, b)
        assert bin(core.sensor_ok).count("1") == 42 - mag.bad_sensors
    assert 40 < fails < 80  # ≈ 30 %
    assert core.health.errors == fails
    core.tick(10.0)
    hb = [m for _, m in core.drain() if isinstance(m, pm.Heartbeat)][-1]
    assert hb.health.status is pm.HealthStatus.DEGRADED and hb.health.errors == fails
    assert hb.health.faults & pm.Fault.BUS and hb.health.faults & pm.Fault.SENSOR


def test_sim_lifter_clamps_to_table_i_range() -> None:
    port = Port()
    lifter = open_device("lifter", {"backend": "sim"}, HalContext(5, "strut", sim=port))
    lifter.set_target(Side.LOWER, 0.5)
    assert lifter.read_height(Side.LOWER) == pytest.approx(0.010)
    assert lifter.limits(Side.LOWER) == (False, True)
