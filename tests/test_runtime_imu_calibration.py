"""The agent applies ``freesn calibrate imu``'s file: found at the default place or named by
``agent.imu_calibration``, subtracted on every IMU sample of a strut and a node, and a calibrated
strut's filter lets gravity own the tilt (``Correction.HEADING``)."""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import pytest

from freesn_agent.calibrate_imu import G0, ImuCalibration, imu_calibration_path
from freesn_agent.config import load_agent_config
from freesn_agent.errors import ConfigError
from freesn_agent.filters.covariance import RAW_ACCEL_TILT
from freesn_agent.filters.strut import Correction
from freesn_agent.hal import HalContext
from freesn_agent.ids import Side
from freesn_agent.runtime import AgentRuntime
from freesn_agent.strut import StrutCore
from freesn_sim.sensors import Mpu6050Model
from freesn_sim.swarm.chips import factory_imu_calibration, six_position_calibration
from protocol.signing import SwarmKey

KEY = SwarmKey(hashlib.sha256(b"t").digest(), 1)


class _StrutPort:
    """A still strut's simulated hardware: the simulator's MPU6050 model (biased), level."""

    def __init__(self, imu: Mpu6050Model) -> None:
        self.model = imu
        self.omega = np.zeros(3)
        self.f = np.array([0.0, 0.0, G0])

    def imu(self) -> tuple[np.ndarray, np.ndarray]:
        g, a = self.model.read(self.omega, self.f, 0.01)
        return a, g

    def encoders(self) -> np.ndarray:
        return np.zeros((2, 2))

    def set_wheels(self, side: Side, left: float, right: float) -> None:
        pass

    def set_magnet_target(self, side: Side, height: float) -> None:
        pass

    def magnet_height(self, side: Side) -> float:
        return 0.0006


def _config(tmp_path: Path, extra: str = "") -> Path:
    p = tmp_path / "strut-3.toml"
    p.write_text(
        f'[agent]\nkind = "strut"\nid = 3\ncoordinator = "127.0.0.1:7600"\n{extra}\n'
        '[imu]\nbackend = "sim"\n[wheels]\nbackend = "sim"\n[lifter]\nbackend = "sim"\n'
    )
    return p


def test_strut_agent_applies_its_calibration_file(tmp_path: Path) -> None:
    imu = Mpu6050Model(np.random.default_rng(5))
    assert float(np.max(np.abs(imu.accel_bias))) > 5e-3 * G0  # a bias worth removing
    cfg = load_agent_config(_config(tmp_path))
    path, explicit = imu_calibration_path(cfg)
    assert path == tmp_path / "strut-3.imucal.json" and not explicit
    port = _StrutPort(imu)
    # without a file: raw samples, the paper's correction, the raw tilt in the covariance
    rt = AgentRuntime(cfg, KEY, 1, hal_ctx=HalContext(3, "strut", sim=port))
    assert rt.imu_calibration is None
    assert isinstance(rt.core, StrutCore)
    assert rt.core.filter.correction is Correction.PAPER
    assert rt.core.accel_tilt == RAW_ACCEL_TILT
    six_position_calibration(imu).save(path)
    rt = AgentRuntime(cfg, KEY, 1, hal_ctx=HalContext(3, "strut", sim=port))
    assert isinstance(rt.imu_calibration, ImuCalibration) and isinstance(rt.core, StrutCore)
    assert rt.core.filter.correction is Correction.HEADING
    assert math.atan(0.001) < rt.core.accel_tilt < math.atan(0.005)
    errs = []
    for k in range(50):
        rt._strut_sense_loop(0.01 * k)
        assert rt.core.accel is not None
        errs.append(rt.core.accel - [0.0, 0.0, G0])
    # the biased part reads level within the noise once corrected: |mean error| < 1 mg
    assert float(np.max(np.abs(np.mean(errs, axis=0)))) < 1e-3 * G0
    raw = np.mean([port.imu()[0] for _ in range(50)], axis=0) - [0.0, 0.0, G0]
    assert float(np.max(np.abs(raw))) > 5e-3 * G0


def test_explicit_file_must_exist_and_parse(tmp_path: Path) -> None:
    cfg = load_agent_config(_config(tmp_path, 'imu_calibration = "cal/imu.json"'))
    path, explicit = imu_calibration_path(cfg)
    assert explicit and path == tmp_path / "cal" / "imu.json"
    port = _StrutPort(Mpu6050Model(np.random.default_rng(1)))
    with pytest.raises(ConfigError, match="freesn calibrate imu"):
        AgentRuntime(cfg, KEY, 1, hal_ctx=HalContext(3, "strut", sim=port))
    path.parent.mkdir()
    path.write_text("{}", encoding="utf-8")
    with pytest.raises(ConfigError, match="not an IMU calibration file"):
        AgentRuntime(cfg, KEY, 1, hal_ctx=HalContext(3, "strut", sim=port))
    # the state directory wins over the config's directory when there is an epoch file
    cfg = load_agent_config(_config(tmp_path, f'epoch_file = "{tmp_path}/state/strut-3.epoch"'))
    assert imu_calibration_path(cfg) == (tmp_path / "state" / "strut-3.imucal.json", False)


def test_config_built_in_code_has_no_default_file(tmp_path: Path) -> None:
    """The simulated swarm's configs have no source file: no file is picked up from the cwd."""
    from dataclasses import replace

    cfg = load_agent_config(_config(tmp_path))
    swarm = replace(cfg, source="swarm strut:3")
    assert imu_calibration_path(swarm) == (None, False)


def test_factory_calibration_of_a_swarm_chip_removes_its_bias() -> None:
    """``freesn swarm --calibrate-imu``: the twin has the chip's biases, the fit removes them."""
    from freesn_sim.swarm.chips import StrutChips

    chip = StrutChips(7, 3)
    cal = factory_imu_calibration(7, "strut", 3)
    assert cal.module == "strut:3"
    bias = chip.model.accel_bias.copy()
    assert float(np.max(np.abs(bias))) > 5e-3 * G0
    assert float(np.max(np.abs(np.array(cal.accel_bias) - bias))) < 0.5e-3 * G0
    assert float(np.max(np.abs(np.array(cal.gyro_bias) - chip.model.gyro_bias))) < math.radians(
        0.01
    )
