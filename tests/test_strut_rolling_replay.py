"""The offline replay of logged strut inputs (freesn_lab.filters.strut_replay) on a synthetic log
whose truth is known: a horizontal strut between a tilted lower node and a yawed upper node."""

from __future__ import annotations

import math

import numpy as np

from freesn_agent import quat
from freesn_agent.ids import Side
from freesn_lab.filters.strut_replay import replay

G = 9.80665


def _log(n: int = 400, psi: float = 0.5, tilt: float = math.radians(5.0)) -> dict[str, np.ndarray]:
    t = 0.01 * np.arange(n)
    q_w_s = quat.from_axis_angle([0.0, 1.0, 0.0], math.pi / 2)  # strut axis along W's x
    z_w = quat.rotate(q_w_s, [0.0, 0.0, 1.0])
    accel = G * quat.rotate(quat.conj(q_w_s), [0.0, 0.0, 1.0])
    q_lo = quat.from_axis_angle([1.0, 0.0, 0.0], tilt)  # tilted, H = W (yaw 0)
    q_up = quat.yaw_quat(psi)  # level, yawed: its H is yaw(ψ), q_h_n = identity
    nodes = {
        Side.LOWER: (1, q_lo, q_lo, quat.rotate(quat.conj(q_lo), z_w)),
        Side.UPPER: (2, q_up, np.array([1.0, 0, 0, 0]), -quat.rotate(quat.conj(q_up), z_w)),
    }
    log: dict[str, np.ndarray] = {
        "s1_t": t,
        "s1_accel": np.tile(accel, (n, 1)),
        "s1_gyro": np.zeros((n, 3)),
        "s1_wheels": np.zeros((n, 4)),
        "s1_q_w_s": np.tile(q_w_s, (n, 1)),
        "s1_yaw_diff": np.full(n, np.nan),
    }
    for side, (num, q_w_n, q_h_n, p_n) in nodes.items():
        k = f"s1_{side.name.lower()}"
        log[f"{k}_node"] = np.full(n, float(num))
        log[f"{k}_node_q"] = np.tile(q_h_n, (n, 1))
        log[f"{k}_node_w"] = np.zeros((n, 3))
        log[f"{k}_p_n"] = np.tile(p_n, (n, 1))
        log[f"{k}_p_age"] = (t % 0.05) + 0.002  # a report every 0.05 s
        log[f"{k}_q_w_n"] = np.tile(q_w_n, (n, 1))
    return log


def test_replay_of_a_consistent_log_has_no_error() -> None:
    r = replay(_log(), 1, accel_tilt=math.radians(0.1))
    w = r.window(1.0, 4.0)
    assert w["axis_rms_deg"] is not None and w["axis_rms_deg"] < 0.01
    assert w["psi_rms_deg"] is not None and w["psi_rms_deg"] < 0.01
    # the reported σψ: the yaw filter's P plus both contacts' systematic 0.5° per axis
    assert 0.7 < w["psi_sigma_deg"] < 1.2


def test_replay_sees_a_biased_localisation() -> None:
    log = _log()
    # the lower node's array pulled 2° about the node's z: the axis and ψ follow it
    q = quat.from_axis_angle([0.0, 0.0, 1.0], math.radians(2.0))
    log["s1_lower_p_n"] = quat.rotate(q, log["s1_lower_p_n"][0])[None, :].repeat(400, 0)
    w = replay(log, 1, accel_tilt=math.radians(0.1)).window(3.0, 4.0)
    assert 1.5 < w["axis_rms_deg"] < 2.1
    assert 1.5 < w["psi_rms_deg"] < 2.1
