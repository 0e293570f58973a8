"""Record every strut filter's inputs next to the truth during a fake-swarm run (issue 13).

The strut agents of :class:`freesn_sim.swarm.launcher.Swarm` run in this process; this tool
wraps each strut core's ``on_imu`` (the real filters still run, unchanged) and after every IMU
sample stores what the filters saw and produced, and the world's truth at that instant:

* inputs: ``t`` (s), ``accel`` (3,) m/s², ``gyro`` (3,) rad/s (the bias-corrected rate the filter
  used), ``wheels`` (2, 2) rad/s, per side ``node`` id (−1 detached), ``node_q`` (4,) the node's
  ``q_h_n``, ``node_w`` (3,) its gyro, ``p_n`` (3,) and ``p_age`` (s since that localisation);
* outputs: ``q_h_s`` (4,), ``yaw_diff`` (rad), ``yaw_var`` (rad², the yaw filter's P);
* truth: ``q_w_s`` (4,), per side ``q_w_h`` (4,) and ``q_w_n`` (4,) of the node it touches.

Saved as one ``.npz`` (arrays named ``s{id}_{field}``) plus the run's JSON results, so the filters
can be replayed offline (:mod:`freesn_lab.filters.strut_replay`) in seconds instead of a
five-minute physics run::

    python -m freesn_lab.filters.strut_log --seed 2 --out /tmp/fig18_s2.npz
"""

from __future__ import annotations

import argparse
import json
import math
from collections import defaultdict
from typing import Any

import numpy as np

from freesn_agent.ids import Side
from freesn_agent.strut import StrutCore
from freesn_sim.swarm import SwarmOptions
from freesn_sim.swarm.clock import run_on_loop
from freesn_sim.swarm.launcher import Swarm

NAN3 = (math.nan, math.nan, math.nan)
NAN4 = (math.nan, math.nan, math.nan, math.nan)


class LoggingSwarm(Swarm):
    """A :class:`Swarm` whose strut cores log their filter inputs and the truth per IMU sample."""

    def __init__(self, opts: SwarmOptions) -> None:
        super().__init__(opts)
        self.log: dict[int, dict[str, list[Any]]] = defaultdict(lambda: defaultdict(list))

    async def start_agent(self, kind: str, mid: int) -> Any:
        rt = await super().start_agent(kind, mid)
        if isinstance(rt.core, StrutCore):
            self._wrap(mid, rt.core)
        return rt

    def _wrap(self, sid: int, core: StrutCore) -> None:
        inner = core.on_imu
        rec = self.log[sid]
        w = self.world

        def on_imu(now: float, accel: Any, gyro: Any) -> None:
            inner(now, accel, gyro)
            rec["t"].append(now)
            rec["accel"].append(tuple(float(c) for c in accel))
            rec["gyro"].append(tuple(float(c) for c in core.gyro))
            rec["wheels"].append(core.wheel_rate.reshape(-1).tolist())
            rec["q_h_s"].append(core.q_h_s or NAN4)
            rec["yaw_diff"].append(math.nan if core.yaw_diff is None else core.yaw_diff)
            rec["yaw_var"].append(math.nan if core.yaw_var is None else core.yaw_var)
            rec["ref"].append(-1 if (r := core.reference_side()) is None else int(r))
            rec["q_w_s"].append(tuple(float(c) for c in w.q_w_s(sid)))
            for side in Side:
                st = core.sides[side]
                k = side.name.lower()
                rec[f"{k}_node"].append(-1 if st.node is None else int(st.node.num))
                rec[f"{k}_node_q"].append(st.node_q or NAN4)
                rec[f"{k}_node_w"].append(st.node_w)
                rec[f"{k}_p_n"].append(st.p_n or NAN3)
                rec[f"{k}_p_age"].append(now - st.p_t)
                n = w.connection(sid, side)
                rec[f"{k}_true_node"].append(-1 if n is None else int(n))
                qh = w.q_w_h(n) if n is not None else NAN4
                qn = w.q_w_n(n) if n is not None else NAN4
                rec[f"{k}_q_w_h"].append(tuple(float(c) for c in qh))
                rec[f"{k}_q_w_n"].append(tuple(float(c) for c in qn))

        core.on_imu = on_imu  # type: ignore[method-assign]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="fig18")
    ap.add_argument("--behaviour", default="rolling")
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--out", required=True, help="the .npz to write (results next to it, .json)")
    ap.add_argument("--raw-imu", action="store_true", help="do not calibrate the IMUs")
    a = ap.parse_args(argv)
    opts = SwarmOptions(
        scenario=a.scenario,
        seed=a.seed,
        world="physics",
        behaviour=a.behaviour,
        calibrate_imu=not a.raw_imu,
    )
    sw = LoggingSwarm(opts)
    res = run_on_loop(sw.run(), False)
    arrays = {
        f"s{sid}_{k}": np.asarray(v, dtype=np.float64)
        for sid, rec in sw.log.items()
        for k, v in rec.items()
    }
    np.savez_compressed(a.out, **arrays)  # type: ignore[arg-type]
    from freesn_sim.swarm import dumps

    with open(a.out.removesuffix(".npz") + ".json", "w", encoding="utf-8") as f:
        f.write(dumps(res))
    print(
        json.dumps(
            {"out": a.out, "struts": sorted(sw.log), "samples": len(sw.log[min(sw.log)]["t"])}
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
