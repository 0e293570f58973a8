"""A strut's share of one identification round at fig9 × 10 (issue 16): CPU ms per strut.

Every second while tracks are open the coordinator sends each strut with a side not yet
identified the whole round: ~130 open tracks in 4 aggregated ``IdentifyRequest`` datagrams
(1 + 32 tracks each, protocol 1.1).  A worker holding 35 struts handles them in one burst, and a
burst longer than the snapshot pipe's backlog (4 world steps, 80 ms) makes the world skip that
worker's snapshots.  Measured on 4 seeded datagrams (random track axes; the strut's own tilt
fits about one track in ten):

* ``decode_ms``: the 4 payloads decoded (:func:`protocol.codec.decode_payload`);
* ``handle_ms``: :meth:`freesn_agent.strut.StrutCore.on_message` on them (every track checked
  against both sides, answers queued);
* ``one_by_one_ms``: the same answers the way the strut made them before — the request split
  (:meth:`protocol.messages.IdentifyRequest.split`) and each part checked with
  :meth:`~freesn_agent.strut.StrutCore.fits` (the tilt recomputed per part and side);
* ``same_answers``: both give the same (request id, side) answers in the same order.
"""

from __future__ import annotations

import math
import os
import time
from typing import Any

ROUNDS = int(os.environ.get("FREESN_BENCH_STRUT_ROUNDS", "300"))
STRUTS_PER_WORKER = 35


def _round(seed: int = 0) -> list[bytes]:
    import numpy as np

    from protocol import messages as pm
    from protocol.codec import encode_payload

    rng = np.random.default_rng(seed)

    def unit() -> tuple[float, float, float]:
        v = rng.normal(size=3)
        v /= np.linalg.norm(v)
        return (float(v[0]), float(v[1]), float(v[2]))

    out = []
    for c in range(4):
        more = tuple(
            pm.IdentifyItem(100 * c + k, pm.ModuleId.node(1 + k % 40), k, unit())
            for k in range(1, 1 + pm.MAX_MORE)
        )
        req = pm.IdentifyRequest(
            100 * c, pm.ModuleId.node(1), 0, unit(), math.radians(12.0), 3, (), 2.0, 0, more
        )
        out.append(encode_payload(req))
    return out


def _strut() -> Any:
    import numpy as np

    from freesn_agent.frames import vehicle_matrix
    from freesn_agent.strut import StrutCore

    z = np.array([0.3, 0.1, 0.9])
    c = StrutCore(5)
    r_w_s = vehicle_matrix(z / np.linalg.norm(z), np.array(0.4))
    c.on_imu(0.0, r_w_s.T @ np.array([0.0, 0.0, 9.80665]), np.zeros(3))
    return c


def _one_by_one(c: Any, msgs: list[Any]) -> None:
    from freesn_agent.ids import Side

    for msg in msgs:
        for part in msg.split():
            for side in Side:
                allowed = part.sides & (1 << int(side)) and c.sides[side].node is None
                if allowed and c.fits(part, side):
                    c._start_encoding(1.0, side, part.request_id, part.node)


def run() -> dict[str, Any]:
    from protocol import messages as pm
    from protocol.codec import decode_payload

    data = _round()
    coord = pm.ModuleId.coordinator()
    dec = new = old = 0.0
    same = True
    for _ in range(ROUNDS):
        a, b = _strut(), _strut()
        t0 = time.process_time()
        msgs = [decode_payload(pm.IdentifyRequest.TYPE, d) for d in data]
        t1 = time.process_time()
        for m in msgs:
            a.on_message(1.0, coord, m)
        t2 = time.process_time()
        _one_by_one(b, msgs)
        t3 = time.process_time()
        dec, new, old = dec + t1 - t0, new + t2 - t1, old + t3 - t2
        same = same and [x[1:] for x in a.answered] == [x[1:] for x in b.answered]
    ms = 1e3 / ROUNDS
    return {
        "tracks": len(data) * (1 + pm.MAX_MORE),
        "answers": len(a.answered),
        "decode_ms": round(dec * ms, 4),
        "handle_ms": round(new * ms, 4),
        "one_by_one_ms": round(old * ms, 4),
        "same_answers": same,
        "worker_burst_ms": round((dec + new) * ms * STRUTS_PER_WORKER, 2),
        "worker_burst_one_by_one_ms": round((dec + old) * ms * STRUTS_PER_WORKER, 2),
        "note": f"per strut per round; burst = {STRUTS_PER_WORKER} struts of one worker "
        "(decode + handle; the datagrams' receive and verify not included); process CPU",
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
