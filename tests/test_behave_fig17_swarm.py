"""Fig. 17 self-reconfiguration through the REAL swarm on the physics world (Sec. VII-A): every
node runs the shipped localizer, tracker and filters, every strut its filters and controllers;
the coordinator identifies the start configuration from scratch, an operator starts the shipped
``reconfigure`` behaviour with a signed Behave, and the runner drives all twelve steps from the
modules' own estimates — two connections (strut 2 onto node 3, strut 4 onto node 4), one
disconnection (the mast, strut 7, off node 4), node 1 stood up over 2-3-4, then the
three-legged vehicle rolls 0.3 m forward on its feet.  The IMUs are calibrated before the run
(``calibrate_imu``), as for fig18 (with raw accelerometers ``freesn swarm`` completes it too).

The whole behaviour runs: ≈ 150 s simulated, ≈ 80 s CPU (80 s wall on a quiet 2-core machine,
up to 200 s at load 6).
"""

from __future__ import annotations

import asyncio
import math
from typing import Any

import numpy as np
import pytest

from freesn_sim.swarm import Swarm, SwarmOptions, run_on_loop

pytestmark = pytest.mark.slow

VEHICLE_STRUTS = (1, 2, 3, 4, 5, 6)  # everything but the mast (strut 7), which is let go
DRIVE_STEP = 10  # the nine foot vehicles roll the feet (0-based step index)


class _Fig17Swarm(Swarm):
    """The swarm, sampling the three-legged vehicle's centre of mass (m, W; Table I masses)
    every 0.25 s of simulated time as ``(t since start, [x, y, z])``."""

    samples: list[tuple[float, list[float]]]

    async def setup(self) -> None:
        await super().setup()
        self.samples = []
        self._sampler = asyncio.get_running_loop().create_task(self._sample())

    def vehicle_com(self) -> list[float]:
        w, spec = self.world, self.world.spec
        p = [spec.node_mass * w.node_position(n) for n in w.node_ids]
        p += [spec.strut_mass * w.strut_position(s) for s in VEHICLE_STRUTS]
        total = spec.node_mass * len(w.node_ids) + spec.strut_mass * len(VEHICLE_STRUTS)
        return [float(x) for x in np.sum(p, axis=0) / total]

    async def _sample(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            self.samples.append((loop.time() - self.t_start, self.vehicle_com()))
            await asyncio.sleep(0.25)

    async def teardown(self) -> None:
        self._sampler.cancel()
        await super().teardown()


def _com_at(samples: list[tuple[float, list[float]]], t: float) -> np.ndarray:
    """The last sample at or before ``t`` (s since start)."""
    before = [c for ts, c in samples if ts <= t + 1e-9]
    return np.asarray(before[-1] if before else samples[0][1])


def _run(seed: int) -> tuple[dict[str, Any], _Fig17Swarm]:
    pytest.importorskip("mujoco")
    opts = SwarmOptions(
        scenario="fig17", seed=seed, world="physics", behaviour="reconfigure", calibrate_imu=True
    )
    sw = _Fig17Swarm(opts)
    return run_on_loop(sw.run()), sw


def test_fig17_reconfigures_and_drives_through_the_swarm() -> None:
    from freesn_lab import reconfiguring
    from freesn_lab.rolling import EDGE

    res, sw = _run(0)
    b = res["behaviour"]
    assert b["phase"] == "DONE", b["detail"]
    assert len(b["steps"]) == 12 and all(s["duration_s"] is not None for s in b["steps"])
    # the three-legged vehicle, in the world and as identified, nothing believed not there
    assert sorted(sw.world.edges()) == reconfiguring.expected_edges_final()
    assert res["identified"] and res["wrong_ids"] == [] and res["phantom"] == []
    # exactly the three changes asked for (no connector let go unasked), each identified at once
    kinds = [(c["kind"], c["strut"], c["side"], c["node"]) for c in b["changes"]]
    assert kinds == [("attach", 2, "upper", 3), ("attach", 4, "upper", 4),
                     ("detach", 7, "lower", 4)], kinds  # fmt: skip
    for c in b["changes"]:
        assert c["identified_after_s"] is not None and c["identified_after_s"] < 2.0, c
    # stood up: node 1 over the centroid of 2-3-4 at the tetrahedron's height (±5 mm)
    nodes = {n: sw.world.node_position(n) for n in sw.world.node_ids}
    base = np.mean([nodes[n] for n in (2, 3, 4)], axis=0)
    assert np.linalg.norm(nodes[1][:2] - base[:2]) < 0.005
    assert nodes[1][2] - base[2] == pytest.approx(EDGE * math.sqrt(2.0 / 3.0), abs=0.005)
    # drove: the vehicle's centre of mass >= 0.2 m along +x over the drive (0.3 m asked),
    # straight, on the table
    t_drive = b["steps"][DRIVE_STEP]["start_s"]
    travel = _com_at(sw.samples, 1e9) - _com_at(sw.samples, t_drive)
    assert travel[0] >= 0.2 and travel[0] == pytest.approx(reconfiguring.DRIVE_M, abs=0.03)
    assert abs(travel[1]) < 0.01 and abs(travel[2]) < 0.003, travel
    assert res["world"]["max_violation_m"] < 0.5e-3
