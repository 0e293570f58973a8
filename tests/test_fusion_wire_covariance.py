"""The strut estimates' covariances over the wire: ``StrutReport.q_h_s_cov`` / ``yaw_var``
(protocol 1.1 fields), filled by the strut agent, read by the coordinator into
``ModuleEstimates`` and used by the weighted Eq. 20 — end to end on loopback in the fake swarm."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

from freesn_agent.filters.covariance import (
    RAW_ACCEL_TILT,
    attitude_covariance,
    strut_accuracy,
    yaw_variance,
)
from freesn_agent.filters.strut import Correction
from freesn_coordinator.fusion import reported_covariance
from protocol import messages as pm
from protocol.codec import decode_payload, encode_payload
from protocol.errors import InvalidField

Q = (1.0, 0.0, 0.0, 0.0)
BASE = (5, pm.ModuleId.node(1), Q, 0, (0.0, 0.0), -3.1, (pm.ModuleId.node(1), None), (0.0,) * 4)


def test_report_without_covariances_keeps_its_1_0_bytes() -> None:
    old = pm.StrutReport(*BASE)
    new = pm.StrutReport(*BASE, q_h_s_cov=(0.0,) * 6, yaw_var=None)
    assert encode_payload(old) == encode_payload(new)
    got = decode_payload(pm.StrutReport.TYPE, encode_payload(old))
    assert isinstance(got, pm.StrutReport)
    assert got.q_h_s_cov == (0.0,) * 6 and got.yaw_var is None


def test_covariances_round_trip_and_are_checked() -> None:
    cov = (1e-4, 1e-6, 0.0, 2e-4, -1e-6, 3e-3)
    m = pm.StrutReport(*BASE, q_h_s_cov=cov, yaw_var=4e-4)
    b = encode_payload(m)
    assert len(b) > len(encode_payload(pm.StrutReport(*BASE)))
    got = decode_payload(pm.StrutReport.TYPE, b)
    assert isinstance(got, pm.StrutReport)
    assert np.allclose(got.q_h_s_cov, cov, rtol=1e-6) and got.yaw_var == pytest.approx(4e-4)
    # a yaw variance alone (covariance at its default) is sent too, the covariance as zeros
    only = decode_payload(
        pm.StrutReport.TYPE, encode_payload(dataclasses.replace(m, q_h_s_cov=(0.0,) * 6))
    )
    assert isinstance(only, pm.StrutReport) and only.yaw_var == pytest.approx(4e-4)
    for bad in ({"yaw_var": -1.0}, {"yaw_var": math.nan}, {"q_h_s_cov": (0.0,) * 5},
                {"q_h_s_cov": (11.0,) + (0.0,) * 5}):  # fmt: skip
        with pytest.raises(InvalidField):
            pm.StrutReport(*BASE, **bad)


def test_receiver_rebuilds_or_refuses_the_covariance() -> None:
    assert reported_covariance((0.0,) * 6) is None  # not given
    assert reported_covariance((1.0, 2.0, 0.0, 1.0, 0.0, 1.0)) is None  # eigenvalue −1
    m = reported_covariance((1e-4, 1e-5, 0.0, 2e-4, 0.0, 3e-3))
    assert m is not None and m.shape == (3, 3) and m[1, 0] == 1e-5 and m[2, 2] == 3e-3


def test_accuracy_model_follows_the_geometry() -> None:
    """Heading variance grows as 1/‖proj‖² towards vertical; tilt is the accelerometer's."""
    tilt = math.atan(0.002)
    flat = attitude_covariance((1.0, 0.0, 0.0), tilt)
    steep = attitude_covariance((0.5, 0.0, math.sqrt(0.75)), tilt)
    assert flat[0][0] == flat[1][1] == pytest.approx(tilt**2)
    assert steep[2][2] == pytest.approx(4.0 * (math.radians(0.5) ** 2 + 0.75 * tilt**2) / 1.0)
    assert attitude_covariance((0.0, 0.0, 1.0), tilt)[2][2] == pytest.approx(math.pi**2)
    assert yaw_variance(1e-5, (1.0, 0.0, 0.0)) == pytest.approx(1e-5 + 2 * math.radians(0.5) ** 2)
    cov, yv = strut_accuracy(Q, tilt, None)
    assert yv is None and len(cov) == 6 and cov[0] == pytest.approx(tilt**2)
    # the paper's correction shares the tilt with the localisation: less than gravity's alone
    paper, yv = strut_accuracy((0.9, 0.3, 0.2, 0.0), RAW_ACCEL_TILT, 1e-5, Correction.PAPER)
    assert paper[0] < RAW_ACCEL_TILT**2 and yv is not None and yv > 1e-5


@pytest.mark.slow
def test_covariances_travel_from_the_struts_to_the_fusion_on_loopback() -> None:
    """fig9 swarm (real agents and coordinator, signed UDP on 127.0.0.1, TruthLocalizer): every
    attached strut's report carries its covariance, every two-ended one its ψ variance; the
    coordinator's ModuleEstimates holds them and the weighted Eq. 20 runs on them."""
    from freesn_coordinator.optimise import optimise
    from freesn_sim.swarm import Swarm, SwarmOptions, run_on_loop
    from freesn_sim.swarm.metrics import pose_errors
    from tests.helpers import TruthLocalizer

    async def main() -> dict[str, Any]:
        sw = Swarm(SwarmOptions(scenario="fig9", seed=0), localizer_factory=TruthLocalizer)
        await sw.setup()
        try:
            assert await sw.wait_for(sw.done, 40.0) is not None
            core = sw.coordinator.core
            await sw.wait_for(lambda: core.fusion_runs > 5, 10.0)
            est = core.estimates()
            topo = core.topology
            weighted = optimise(topo, est).estimate
            plain = optimise(topo, dataclasses.replace(est, q_h_s_cov={}, yaw_var={})).estimate
            return {
                "struts": sorted(topo.struts()),
                "reports": {s: core.struts[s].report for s in topo.struts()},
                "cov": dict(est.q_h_s_cov),
                "yaw_var": dict(est.yaw_var),
                "yaw": dict(est.yaw_diff),
                "err_weighted": pose_errors(sw.world, weighted),
                "err_plain": pose_errors(sw.world, plain),
            }
        finally:
            await sw.teardown()

    r = run_on_loop(main())
    assert r["struts"] and set(r["cov"]) == set(r["struts"])
    assert set(r["yaw_var"]) == set(r["yaw"]) and r["yaw_var"]
    for s, rep in r["reports"].items():
        assert any(rep.q_h_s_cov), s
        c = np.asarray(r["cov"][s])
        assert np.all(np.linalg.eigvalsh(c) > 0.0)
    for v in r["yaw_var"].values():
        assert 0.0 < v <= math.pi**2
    (pw, aw, nw), (pp, ap, npl) = r["err_weighted"], r["err_plain"]
    print("weighted", pw, aw, "plain", pp, ap)
    assert nw == npl > 0 and pw is not None and pp is not None
    assert pw < 10.0 and aw < 3.0  # mm, deg: a working fusion
