"""Per-module cost of the simulated swarm's world process, cut by cut (issue 16).

``freesn swarm --workers N`` keeps the world, its field model and the coordinator in one process
(:mod:`freesn_sim.swarm.workers`) and the agents in N others.  At fig9 × 10 (110 modules: 40
nodes, 70 struts) the world process alone needed ≈ 1.3 cores; this benchmark measures its parts
in process CPU time (the machine is shared), each with the path it replaced in the same run:

* ``world_step``: one step of the ten copies (50 Hz) at rest — the rolling-rate solve is skipped
  when no wheel is commanded (its answer is exactly zero) — against ``solve_rates`` forced through
  its full path (a 1e-12 rad/s command, the same matrices) and a step with every vehicle rolling;
* ``field_swing``: the 40 nodes' fields while every connected magnet swings (identification,
  Sec. III-C: the poses stay, the gaps change), with the array poses reused and the gap-node
  caches (:class:`freesn_sim.posefield.GapNodeCache`) against both off; ``field_rolling``: the
  same while every lower vehicle drives (no reuse possible: a cost floor, not a gain);
* ``snapshot``: serving both workers their truth, one batched world read per layout against
  module-by-module reads;
* ``world_server``: :meth:`~freesn_sim.swarm.worldserver.WorldServer.step` as the parent runs
  it (world, due fields on the 20 Hz read schedule, snapshots) at rest and with magnets
  swinging, with the world's at-rest step and the truth tokens on and off;
* ``mpu6050``: one chip read with its normals drawn 64 reads at a time against one draw per read;
* ``world_process_cores``: the sum at the swarm's rates (world and snapshots at 50 Hz, every
  node's field at 20 Hz) while identifying and at rest — the world's share of the cores, without
  the coordinator (the agents run elsewhere);
* ``node_frames``: the agents' side — a node's magnetometer frame path
  (``NodeCore.on_magnetometers``: localizer, tracker, decoders, report) replayed from a recorded
  fig9 run (every node's frames and the identification requests it received, in order, through a
  fresh :class:`~freesn_agent.node.NodeCore` per node), CPU µs per frame, split into the
  localizer (features + network + NMS), the tracker and the rest; every replay must decode the
  same tracks as the recorded run (``decoded_as_recorded``).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

COPIES = int(os.environ.get("FREESN_BENCH_SCALE_COPIES", "10"))
WORLD_DT = 0.02
READ_HZ = 20.0


def _cpu(fn: Callable[[], Any], n: int) -> float:
    """Mean process CPU seconds of ``fn()`` over ``n`` calls."""
    t0 = time.process_time()
    for _ in range(n):
        fn()
    return (time.process_time() - t0) / n


def _world() -> Any:
    from freesn_agent.ids import Side
    from freesn_sim.swarm.copies import build_copies_world, scenario_copies

    w: Any = build_copies_world(scenario_copies("fig9", COPIES), COPIES, 0)
    for s in w.strut_ids:
        for side in Side:
            if w.connection(s, side) is not None:
                w.set_magnet_height(s, side, 0.6e-3)
    for _ in range(100):
        w.step(WORLD_DT)
    return w


def _connected(w: Any) -> list[tuple[int, Any]]:
    from freesn_agent.ids import Side

    return [(s, d) for s in w.strut_ids for d in Side if w.connection(s, d) is not None]


def world_step(w: Any, n: int = 200) -> dict[str, Any]:
    import numpy as np

    from freesn_agent.ids import Side
    from freesn_sim.world import closure

    static = _cpu(lambda: w.step(WORLD_DT), n)
    one = w.worlds[0]
    st = one._state
    t = one._topology()
    lengths, cmd = st.reaches(t.att), st.wheel_cmds(t.att)
    args = (t, st.r, lengths)
    fast = _cpu(lambda: closure.solve_rates(*args, cmd, one._w_slip, one.spec), n)
    tiny = np.full_like(cmd, 1e-12)
    full = _cpu(lambda: closure.solve_rates(*args, tiny, one._w_slip, one.spec), n)
    for s in w.strut_ids:
        if w.connection(s, Side.LOWER) is not None:
            w.set_wheel_speeds(s, Side.LOWER, 0.05, 0.04)
    rolling = _cpu(lambda: w.step(WORLD_DT), n // 4)
    for s in w.strut_ids:
        w.set_wheel_speeds(s, Side.LOWER, 0.0, 0.0)
    return {
        "copies": COPIES,
        "static_step_ms": round(static * 1e3, 3),
        "rolling_step_ms": round(rolling * 1e3, 3),
        "solve_rates_static_ms_per_copy": round(fast * 1e3, 4),
        "solve_rates_full_path_ms_per_copy": round(full * 1e3, 4),
        "static_step_before_ms_est": round((static + COPIES * (full - fast)) * 1e3, 3),
    }


def _fields(w: Any, fast: bool) -> Any:
    from freesn_sim.swarm.fields import FieldTables
    from freesn_sim.swarm.launcher import default_cache_dir

    ft = FieldTables(w, cache_dir=default_cache_dir())
    ft.prepare()
    ft.model.gap_cache = fast
    return ft


def field_cost(w: Any, rolling: bool, n: int = 12) -> dict[str, Any]:
    """CPU ms per node of a batched evaluation of all nodes, swinging or rolling: the old path
    (array poses rebuilt, no gap-node caches) and the new one on the same world states."""
    import numpy as np

    from freesn_agent.ids import Side

    nodes = list(w.node_ids)
    conn = _connected(w)
    old, new = _fields(w, False), _fields(w, True)
    cpu = {"before": 0.0, "after": 0.0}
    worst = 0.0
    for k in range(n + 1):
        for s, side in conn:
            if rolling:
                if side is Side.LOWER:
                    w.set_wheel_speeds(s, side, 0.05, 0.04)
            else:
                w.set_magnet_height(s, side, 0.6e-3 + 0.35e-3 * ((k + s) % 2))
        for _ in range(3):
            w.step(WORLD_DT)
        old._poses.clear()  # the old path: array poses rebuilt from the world
        t0 = time.process_time()
        a = old.field_many(nodes)
        t1 = time.process_time()
        b = new.field_many(nodes)
        t2 = time.process_time()
        if k:  # the first round warms both up
            cpu["before"] += t1 - t0
            cpu["after"] += t2 - t1
        worst = max(worst, max(float(np.abs(a[i] - b[i]).max()) for i in nodes))
    for s in w.strut_ids:
        w.set_wheel_speeds(s, Side.LOWER, 0.0, 0.0)
    out: dict[str, Any] = {"nodes": len(nodes)}
    for key, c in cpu.items():
        out[f"{key}_ms_per_node"] = round(c / n / len(nodes) * 1e3, 4)
    out["max_abs_difference_T"] = worst
    out["speedup"] = round(out["before_ms_per_node"] / out["after_ms_per_node"], 2)
    return out


def snapshot_cost(w: Any, n: int = 300) -> dict[str, Any]:
    from freesn_sim.swarm.workers import assign
    from freesn_sim.swarm.worldserver import WorldServer

    lays = assign(list(w.node_ids), list(w.strut_ids), 2)
    srv = WorldServer(w, None, lays, WORLD_DT, 1.0 / READ_HZ)
    srv.batched = False
    before = _cpu(srv.snapshots, n)
    old = [b.copy() for b in srv.snapshots()]
    srv.batched = True
    after = _cpu(srv.snapshots, n)
    same = all((a == b).all() for a, b in zip(old, srv.snapshots(), strict=True))
    return {
        "layouts": len(lays),
        "before_ms": round(before * 1e3, 4),
        "after_ms": round(after * 1e3, 4),
        "identical": bool(same),
    }


def _serve(w: Any, srv: Any, steps: int, swing: float, seed: int = 0) -> float:
    """CPU s per step of :meth:`WorldServer.step` (world, due fields, snapshots) with every node
    reading at 20 Hz (phases spread) and, every 0.5 s (a bit), each connected magnet given a
    new bit with probability ``swing`` (0: the world at rest)."""
    import numpy as np

    from freesn_sim.swarm.worldserver import OP_MAG_READ, OP_MAGNET

    rng = np.random.default_rng(seed)
    conn, nodes = _connected(w), list(w.node_ids)
    period = 1.0 / READ_HZ
    cpu = 0.0
    for k in range(steps):
        now = k * WORLD_DT
        rows: list[list[float]] = []
        if k % 25 == 0:
            for s, side in conn:
                if rng.random() < swing:
                    h = 0.6e-3 + 0.35e-3 * float(rng.integers(2))
                    rows.append([OP_MAGNET, s, int(side), h, 0.0])
        for i, n in enumerate(nodes):
            ph = (i * 0.0123) % period
            t_read = np.floor((now - ph) / period) * period + ph
            if t_read > now - WORLD_DT:
                rows.append([OP_MAG_READ, n, 0.0, float(t_read), 0.0])
        t0 = time.process_time()
        if rows:
            srv.apply(np.asarray(rows, dtype=np.float64).reshape(-1))
        for snap in srv.step(now):
            snap.tobytes()
        cpu += time.process_time() - t0
    return cpu / steps


def world_server_cost(steps: int = 600) -> dict[str, Any]:
    """The parent's world share per step at 110 modules (:meth:`WorldServer.step` with the read
    schedule of 40 nodes at 20 Hz), at rest and with magnets swinging, with the at-rest step
    and the truth tokens (world step, copies' reads, field memo) against both off."""
    from freesn_sim.swarm.workers import assign
    from freesn_sim.swarm.worldserver import WorldServer

    out: dict[str, Any] = {}
    for fast in (False, True):
        for swing in (0.0, 0.3, 1.0):
            w = _world()
            if not fast:
                for one in w.worlds:
                    one._at_rest = lambda t: False  # the full step always
                    one.truth_token = None  # no token: the copies' reads and the memo check
            srv = WorldServer(w, _fields(w, True), assign(list(w.node_ids), list(w.strut_ids), 2),
                              WORLD_DT, 1.0 / READ_HZ)  # fmt: skip
            _serve(w, srv, 50, swing)  # warm-up: tables, caches
            ms = _serve(w, srv, steps, swing) * 1e3
            key = f"{'on' if fast else 'off'}_swing{swing:g}_ms_per_step"
            out[key] = round(ms, 3)
            out[key.replace("ms_per_step", "cpu_s_per_sim_s")] = round(ms / 1e3 / WORLD_DT, 3)
    out["note"] = (
        "swing p: each connected magnet gets a new bit every 0.5 s with probability p (0: at "
        "rest, every node's field a memo hit); CPU per simulated second = ms per step / 20 ms"
    )
    return out


def mpu_cost(n: int = 20000) -> dict[str, Any]:
    import numpy as np

    from freesn_sim.sensors import Mpu6050Model

    om, sf = np.array([0.01, -0.02, 0.3]), np.array([0.1, 0.2, 9.81])
    out: dict[str, Any] = {}
    for block in (1, 64):
        m = Mpu6050Model(np.random.default_rng(3), block=block)
        out[f"block{block}_us"] = round(_cpu(lambda: m.read(om, sf, 0.01), n) * 1e6, 3)  # noqa: B023
    return out


Decoded = dict[int, list[tuple[int, int, str]]]  # node -> [(track, strut, side)]


@dataclass
class NodeLog:
    """What the nodes of a swarm run were given and what they decoded: per node, in order,
    ``(now, "frame", readings (42, 3))`` and ``(now, "message", (src, msg))`` (the
    identification requests and track assignments it obeyed); the swarm's bit-frame format."""

    inputs: dict[int, list[tuple[float, str, Any]]]
    fmt: Any
    decoded: Decoded


def record_node_frames(duration: float = 30.0) -> NodeLog:
    """Record every node's inputs in a fig9 swarm run (one copy, seed 0)."""
    import numpy as np

    from freesn_agent.node import NodeCore
    from freesn_sim.swarm import SwarmOptions, run_swarm
    from protocol import messages as pm

    inputs: dict[int, list[tuple[float, str, Any]]] = {}
    cores: dict[int, NodeCore] = {}
    on_mag, on_msg = NodeCore.on_magnetometers, NodeCore.on_message

    def mag(self: NodeCore, now: float, b_m: Any) -> None:
        cores[self.node_id] = self
        inputs.setdefault(self.node_id, []).append((now, "frame", np.array(b_m, dtype=float)))
        on_mag(self, now, b_m)

    def msg(self: NodeCore, now: float, src: Any, m: Any) -> Any:
        if isinstance(m, pm.IdentifyRequest | pm.AssignTrack):
            inputs.setdefault(self.node_id, []).append((now, "message", (src, m)))
        return on_msg(self, now, src, m)

    NodeCore.on_magnetometers, NodeCore.on_message = mag, msg  # type: ignore[method-assign,assignment]
    try:
        run_swarm(SwarmOptions(scenario="fig9", duration=duration, stop_when_done=False, seed=0))
    finally:
        NodeCore.on_magnetometers, NodeCore.on_message = on_mag, on_msg  # type: ignore[method-assign]
    decoded = {n: [(t, s, d.name) for _t, t, s, d in c.decoded] for n, c in cores.items()}
    return NodeLog(inputs, next(iter(cores.values())).fmt, decoded)


class _Timed:
    """Forwards to ``inner``; :meth:`call` runs ``inner.<name>`` and adds its CPU time."""

    def __init__(self, inner: Any, acc: list[float], name: str) -> None:
        self._inner, self._acc, self._name = inner, acc, name

    def __getattr__(self, k: str) -> Any:
        return getattr(self._inner, k)

    def call(self, *a: Any) -> Any:
        t0 = time.process_time()
        try:
            return getattr(self._inner, self._name)(*a)
        finally:
            self._acc[0] += time.process_time() - t0


def replay_node_frames(log: NodeLog, localizer: Any, tracker: Any = None) -> dict[str, Any]:
    """Replay a :class:`NodeLog` through fresh node cores; CPU µs per frame, total and the
    localizer's and tracker's shares (each timed inside the frame), and what was decoded.
    ``tracker``: a factory for the cores' trackers (default: the node's own)."""
    from freesn_agent.node import NodeCore

    t_loc, t_trk = [0.0], [0.0]
    frames, total = 0, 0.0
    decoded: Decoded = {}
    for node, items in sorted(log.inputs.items()):
        loc = _Timed(localizer, t_loc, "locate")
        loc.locate = loc.call  # type: ignore[attr-defined]
        core = NodeCore(node, loc, log.fmt, decode_unknown=False)
        trk = _Timed(core.tracker if tracker is None else tracker(), t_trk, "update")
        trk.update = trk.call  # type: ignore[attr-defined]
        core.tracker = trk  # type: ignore[assignment]
        core.start(items[0][0])
        for now, kind, data in items:
            if kind == "message":
                core.on_message(now, *data)
                continue
            t0 = time.process_time()
            core.on_magnetometers(now, data)
            total += time.process_time() - t0
            frames += 1
            core.drain()
        decoded[node] = [(t, s, side.name) for _t, t, s, side in core.decoded]
    us = 1e6 / max(frames, 1)
    return {
        "frames": frames,
        "us_per_frame": round(total * us, 1),
        "localizer_us": round(t_loc[0] * us, 1),
        "tracker_us": round(t_trk[0] * us, 1),
        "rest_us": round((total - t_loc[0] - t_trk[0]) * us, 1),
        "decoded": decoded,
    }


def node_frames() -> dict[str, Any]:
    from freesn_agent.localizer.model import Localizer

    log = record_node_frames(float(os.environ.get("FREESN_BENCH_NODE_FRAMES_S", "30")))
    loc = Localizer.load(threads=1)
    replay_node_frames(log, loc)  # warm-up
    runs = [replay_node_frames(log, loc) for _ in range(3)]
    best = min(runs, key=lambda r: r["us_per_frame"])
    return {
        **{k: v for k, v in best.items() if k != "decoded"},
        "decoded_tracks": sum(len(v) for v in best["decoded"].values()),
        "decoded_as_recorded": all(r["decoded"] == log.decoded for r in runs),
        "note": "best of 3 replays, process CPU time; the localizer is the shipped model "
        f"({loc.backend}, no refinement, as in freesn swarm)",
    }


def run() -> dict[str, Any]:
    if os.environ.get("FREESN_BENCH_SCALE_ONLY") == "node_frames":
        return {"node_frames": node_frames(), "load_average_1min": round(os.getloadavg()[0], 2)}
    if os.environ.get("FREESN_BENCH_SCALE_ONLY") == "world_server":
        return {
            "world_server": world_server_cost(),
            "load_average_1min": round(os.getloadavg()[0], 2),
        }
    w = _world()
    ws = world_step(w)
    swing = field_cost(w, rolling=False)
    roll = field_cost(w, rolling=True)
    snap = snapshot_cost(w)
    nodes = swing["nodes"]

    def cores(step_ms: float, field_ms: float, snap_ms: float) -> float:
        per_s = (step_ms + snap_ms) / WORLD_DT + field_ms * nodes * READ_HZ
        return round(float(per_s) / 1e3, 3)

    return {
        "world_step": ws,
        "field_swing": swing,
        "field_rolling": roll,
        "snapshot": snap,
        "world_server": world_server_cost(),
        "mpu6050": mpu_cost(),
        "node_frames": node_frames(),
        "world_process_cores": {
            "identifying_before": cores(
                ws["static_step_before_ms_est"], swing["before_ms_per_node"], snap["before_ms"]
            ),
            "identifying_after": cores(
                ws["static_step_ms"], swing["after_ms_per_node"], snap["after_ms"]
            ),
            "at_rest_before": cores(ws["static_step_before_ms_est"], 0.0, snap["before_ms"]),
            "at_rest_after": cores(ws["static_step_ms"], 0.0, snap["after_ms"]),
            "note": "CPU-s per simulated second of the world's share (no coordinator); at rest "
            "every node's field is a memo hit",
        },
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
