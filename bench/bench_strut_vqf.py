"""Strut filter against ``vqf`` on the same data: the harder filter evaluation's helix.

Runs the single-strut helix of ``freesn eval filters`` (case ``hard``: tilting, turning, swaying
node; wheel-radius/interval errors and slip; six-position-calibrated accelerometers with 2 mg
drift) for ``SECONDS`` simulated seconds, once per strut-filter correction (``paper``: Eq. 12;
``heading``: gravity owns the tilt, the localisation corrects the heading), for each localisation
source (``truth+noise``; ``localizer``: the node path with the shipped model, when it exists).
Each run records the strut filter's own inputs and feeds the same samples to ``vqf.VQF``:

* 6D (gyro + accelerometer; rest detection and bias estimation on): no heading, so only the
  *inclination* (angle between estimated and true vertical in S) compares;
* 9D with a pseudo-magnetometer: at each localisation sample the TRIAD of gravity and
  ``z_meas_h`` (:func:`freesn_agent.filters.strut.initial_orientation`, gravity primary) gives
  ``R_s_h``, and ``R_s_h e_y`` is fed as the magnetometer (horizontal along H's y, which VQF's
  ENU frame takes as north, so its earth frame is H); the gyro is the rate relative to H,
  ``ω_S − R_s_h ω_H`` (H turns with the vertical part of the node's rate; gravity stays fixed
  in H, as VQF assumes of its earth frame).  Then the geodesic error compares too.

Never asserted; prints one JSON object.
"""

from __future__ import annotations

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


def _stats(e: Any) -> dict[str, float]:
    return {"rms_deg": float(np.sqrt(np.mean(e * e))), "max_deg": float(np.max(e))}


def _vqf_runs(data: list[Any], dt: float, loc_every: int) -> tuple[Any, Any, float]:
    """``(quat6D, quat9D)`` (n, 4) of vqf on the recorded samples and its updates/s."""
    from vqf import VQF

    from freesn_agent import quat
    from freesn_agent.filters.strut import initial_orientation

    gyr = np.ascontiguousarray([d[0] for d in data], dtype=float)
    acc = np.ascontiguousarray([d[1] for d in data], dtype=float)
    t1 = time.process_time()
    q6 = np.asarray(VQF(dt).updateBatch(gyr, acc)["quat6D"], dtype=float)
    rate = len(gyr) / max(time.process_time() - t1, 1e-9)
    v = VQF(dt, dt, dt * loc_every)
    q9 = np.zeros((len(data), 4))
    for k, d in enumerate(data):
        v.updateGyr(np.ascontiguousarray(d[5], dtype=float))
        v.updateAcc(np.ascontiguousarray(d[1], dtype=float))
        if d[4] is not None:
            q_tri = initial_orientation(d[1], d[4])  # TRIAD: R_h_s from gravity + z_meas_h
            mag = quat.rotate(quat.conj(np.asarray(q_tri)), [0.0, 1.0, 0.0])
            v.updateMag(np.ascontiguousarray(mag, dtype=float))
        q9[k] = v.getQuat9D()
    return q6, q9, rate


def _one(source: str, correction: str) -> dict[str, Any]:
    from freesn_agent import quat
    from freesn_lab.filters.evaluate import (
        HARD,
        LoopConfig,
        _measurement_source,
        _scenario,
        run_world,
    )

    rng = np.random.default_rng(0)
    cfg = LoopConfig(correction=correction)
    sc, world = _scenario("single-strut", 0)
    m = sc.motions[0]
    make, _ = _measurement_source(rng, source)
    rec: dict[int, list[Any]] = {}
    t0 = time.process_time()
    run_world(
        world, m.node, [m.strut], {m.strut: m.waypoints}, {m.strut: m.dwell_s},
        make(), rng, cfg, max_time_s=SECONDS, case=HARD, record=rec,
    )  # fmt: skip
    sim_cpu = time.process_time() - t0
    data = rec[m.strut]
    ours = np.array([d[2] for d in data], dtype=float)
    truth = np.array([d[3] for d in data], dtype=float)
    q6, q9, rate = _vqf_runs(data, cfg.dt, cfg.loc_every)
    skip = int(cfg.settle_s / cfg.dt) + 1
    up_true = _up_s(truth[skip:])

    def geo(q: Any) -> Any:
        return np.degrees(
            [float(quat.geodesic_angle(a, b)) for a, b in zip(q[skip:], truth[skip:], strict=True)]
        )

    return {
        "samples": len(up_true),
        "inclination_ours": _stats(_ang(_up_s(ours[skip:]), up_true)),
        "inclination_vqf_6d": _stats(_ang(_up_s(q6[skip:]), up_true)),
        "inclination_vqf_9d_triad": _stats(_ang(_up_s(q9[skip:]), up_true)),
        "geodesic_ours": _stats(geo(ours)),
        "geodesic_vqf_9d_triad": _stats(geo(q9)),
        "vqf_6d_updates_per_s": rate,
        "loop_cpu_s": sim_cpu,
    }


def run() -> dict[str, Any]:
    from freesn_agent.localizer.model import default_model_path

    sources = ["truth+noise"] + (["localizer"] if default_model_path().is_file() else [])
    out: dict[str, Any] = {
        "simulated_s": SECONDS,
        "note": "same samples for ours and vqf in each run; vqf 9D's magnetometer is the TRIAD "
        "of gravity and z_meas_h (R_s_h e_y), its gyro the rate relative to H",
    }
    for src in sources:
        out[src] = {c: _one(src, c) for c in ("heading", "paper")}
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))
