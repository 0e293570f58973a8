"""Strut filter against ``vqf`` on the same data: the harder filter evaluation's helix.

Runs the single-strut helix of ``freesn eval filters`` (case ``hard``: tilting, turning, swaying
node; wheel-radius/interval errors and slip; six-position-calibrated accelerometers with 2 mg
drift; localisation ``truth+noise`` here so the bench needs no model) for ``SECONDS`` simulated
seconds, records the strut filter's own inputs (bias-corrected gyro, calibrated accelerometer)
and feeds the same samples to ``vqf.VQF`` 6D (its rest detection and gyro-bias estimation on).
VQF has no heading reference (no magnetometer in the strut frame), so the comparable quantity is
the *inclination*: the angle between the estimated and the true vertical in S.  Reported for
both, plus our full geodesic error (which vqf cannot give).  Never asserted.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

SECONDS = 150.0


def _up_s(q: Any) -> Any:
    """Vertical in the body frame for ``q`` (n, 4) [w, x, y, z] body → H/earth."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([2 * (x * z - w * y), 2 * (w * x + y * z), 1 - 2 * (x * x + y * y)], axis=1)


def _ang(a: Any, b: Any) -> Any:
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1.0, 1.0)))


def run() -> dict[str, Any]:
    from vqf import VQF

    from freesn_agent import quat
    from freesn_lab.filters.evaluate import HARD, LoopConfig, _scenario, run_world
    from freesn_lab.filters.measure import truth_noise_measure

    rng = np.random.default_rng(0)
    cfg = LoopConfig()
    sc, world = _scenario("single-strut", 0)
    m = sc.motions[0]
    rec: dict[int, list[Any]] = {}
    t0 = time.process_time()
    run_world(
        world, m.node, [m.strut], {m.strut: m.waypoints}, {m.strut: m.dwell_s},
        truth_noise_measure(rng), rng, cfg, max_time_s=SECONDS, case=HARD, record=rec,
    )  # fmt: skip
    sim_cpu = time.process_time() - t0
    data = rec[m.strut]
    gyr = np.array([d[0] for d in data], dtype=float)
    acc = np.array([d[1] for d in data], dtype=float)
    ours = np.array([d[2] for d in data], dtype=float)
    truth = np.array([d[3] for d in data], dtype=float)
    v = VQF(cfg.dt)
    t1 = time.process_time()
    out = v.updateBatch(np.ascontiguousarray(gyr), np.ascontiguousarray(acc))
    vqf_cpu = time.process_time() - t1
    q_vqf = np.asarray(out["quat6D"], dtype=float)
    skip = int(cfg.settle_s / cfg.dt) + 1
    up_true = _up_s(truth[skip:])
    e_ours = _ang(_up_s(ours[skip:]), up_true)
    e_vqf = _ang(_up_s(q_vqf[skip:]), up_true)
    geo = np.degrees(
        [float(quat.geodesic_angle(a, b)) for a, b in zip(ours[skip:], truth[skip:], strict=True)]
    )

    def stats(e: Any) -> dict[str, float]:
        return {"rms_deg": float(np.sqrt(np.mean(e * e))), "max_deg": float(np.max(e))}

    return {
        "simulated_s": SECONDS,
        "samples": len(e_ours),
        "inclination_ours": stats(e_ours),
        "inclination_vqf_6d": stats(e_vqf),
        "geodesic_ours": stats(geo),
        "vqf_updates_per_s": len(gyr) / max(vqf_cpu, 1e-9),
        "loop_cpu_s": sim_cpu,
        "note": "same samples for both; vqf 6D has no heading, so only inclination compares",
        "inclination_ours_rms_over_vqf": float(
            math.sqrt(np.mean(e_ours**2)) / math.sqrt(np.mean(e_vqf**2))
        ),
    }


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))
