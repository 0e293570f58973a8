"""Coordinator at scale: 1,000 synthetic signed modules over real UDP on 127.0.0.1.

The real :class:`~freesn_coordinator.daemon.CoordinatorService` runs in this process (one BLAS
thread); the load generator (:mod:`freesn_lab.loadgen`: a rigid truss of stacked tetrahedra,
every module its own signed link, reports at the agents' rates, 5 % of the struts with one
connector left to identification) runs in ``FREESN_BENCH_LOADGEN_PROCS`` (default 2) other
processes.  After a warm-up (Hellos, first fusion, identification) the coordinator is measured
over ``FREESN_BENCH_DURATION`` s (default 20):

* ``datagrams_in_per_module_s`` / ``datagrams_out_per_module_s``: the coordinator link's
  received / sent counters per module per second; ``static_need_per_module_s`` is what a
  configuration that changes nothing needs: each node's NodeReport at 20 Hz, each strut's
  StrutReport at 20 Hz, one heartbeat each way every 0.5 s (so 22 in, 2 out);
* ``fusion_runs_per_s`` against ``fusion_rate_configured`` (1 / ``fusion_interval``), and the
  time of one fusion tick in the loop (``fusion_tick_ms``: Alg. 1 + Eq. 20, as run), plus Alg. 1
  (``fuse_ms``) and Eq. 20 (``optimise_ms``) timed apart afterwards on the coordinator's own
  topology and estimates (CPU time, best of 3);
* ``status_latency_ms``: a ``freesn status`` query (signed StatusQuery from a CLIENT id, all
  snapshot chunks collected, :func:`freesn_coordinator.status_cli.query`) every 2 s, from a
  process of its own (``--status-probe``: a client in the coordinator's event loop would take
  the coordinator's CPU and, on a failure, block it);
* ``cpu_s_per_module_s``: the coordinator process's CPU time per module per second;
  ``cpu_share`` = CPU s per wall s (1.0 = one core); ``loadgen_cpu_share`` likewise for the
  load generator processes together;
* overload (the coordinator degrading instead of cascading, ``freesn_coordinator/daemon.py``):
  ``receive_lag_s`` (how far behind its socket the coordinator was at its ticks: median, max),
  ``shed_per_module_s`` (superseded reports read and skipped), ``kernel_drops_per_module_s``
  (datagrams the kernel dropped at the coordinator's full socket, ``/proc/net/udp``),
  ``ticks_skipped`` and ``module_deaths`` (a cascade shows as deaths);
* ``topology_correct``: connectors whose node in the coordinator's 𝔾 equals the truth.

``sansio`` rows run the same load against the coordinator's link and core in simulated time
(:func:`freesn_lab.loadgen.simulate`, ``FREESN_BENCH_SIM_S`` simulated seconds, default 10): the
coordinator's CPU per simulated second and per received datagram, whatever else the shared
machine runs (the ``udp`` rows depend on the CPU share this process gets: ``load_average``,
the 1-min load before and after each row).

Sizes: ``FREESN_BENCH_MODULES`` (default ``300,1000``; comma-separated).  Targets (issue 16):
the fusion rate kept, status answered, datagrams per module ≤ the static need.
"""

from __future__ import annotations

import asyncio
import cProfile
import io
import json
import os
import pstats
import sys
import time
from typing import Any

WARMUP_S = 6.0
_HERE = os.path.abspath(__file__)


async def _one(modules: int, duration: float, procs: int, profile: bool) -> dict[str, Any]:
    from freesn_agent.ids import Side
    from freesn_coordinator.core import CoordinatorCore
    from freesn_coordinator.daemon import CoordinatorService
    from freesn_lab.loadgen import LoadConfig, LoadTruth
    from protocol.examples import TEST_KEY
    from protocol.transport import UdpTransport

    load0 = os.getloadavg()[0]
    # the truth first: built in the coordinator's process it would stall its loop for seconds
    # on a loaded machine while the load generators already run
    truth = LoadTruth(LoadConfig(modules=modules))
    core = CoordinatorCore()
    svc = CoordinatorService(TEST_KEY, 7, ("127.0.0.1", 0), core=core, peer_table=False)
    ticks: list[float] = []
    lags: list[float] = []
    inner, inner_tick = core.fuse, core.tick

    def timed_fuse(now: float) -> None:
        c0 = time.process_time()
        inner(now)
        ticks.append(time.process_time() - c0)

    def tick(now: float, *, lag: float = 0.0) -> None:
        lags.append(lag)
        inner_tick(now, lag=lag)

    core.fuse = timed_fuse  # type: ignore[method-assign]
    core.tick = tick  # type: ignore[method-assign]
    await svc.start()
    assert svc.endpoint is not None
    host, port = svc.endpoint.local_addr[:2]
    total = WARMUP_S + duration + 4.0  # the window, and the probe's start and last query
    children = [
        await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "freesn_lab.loadgen",
            "--modules",
            str(modules),
            "--coordinator",
            f"{host}:{port}",
            "--duration",
            str(total),
            "--shard",
            f"{k}/{procs}",
            stdout=asyncio.subprocess.PIPE,
        )
        for k in range(procs)
    ]
    await asyncio.sleep(WARMUP_S)
    probe = await asyncio.create_subprocess_exec(
        sys.executable,
        _HERE,
        "--status-probe",
        f"{host}:{port}",
        str(duration),
        stdout=asyncio.subprocess.PIPE,
    )
    link = svc.endpoint.link
    tr = svc.transport
    udp = tr.opened if isinstance(tr, UdpTransport) else None
    shed0 = 0 if udp is None else udp.shed_dropped
    k0 = _kernel_drops(port)
    r0, s0, f0, n0, l0 = (
        link.stats.received,
        link.stats.sent,
        core.fusion_runs,
        len(ticks),
        len(lags),
    )
    c0, t0 = time.process_time(), time.perf_counter()
    prof = cProfile.Profile() if profile else None
    if prof is not None:
        prof.enable()
    await asyncio.sleep(duration)
    if prof is not None:
        prof.disable()
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    r1, s1, f1 = link.stats.received, link.stats.sent, core.fusion_runs
    k1 = _kernel_drops(port)
    shed1 = 0 if udp is None else udp.shed_dropped
    in_loop, lag_loop = ticks[n0:], sorted(lags[l0:])
    # the state at the end of the measured window, while the load generators still run
    topo = truth.topology
    correct = sum(
        core.topology.has_strut(s) and core.topology.attachment(s, side) == topo.attachment(s, side)
        for s in topo.struts()
        for side in Side
    )
    deaths = sum(e.deaths for e in core.registry.modules.values())
    pending = len(core.identifier.pending)
    offline = _offline(core)
    drops = dict(link.stats.dropped)
    out, _ = await probe.communicate()  # its last query ends within its own 2 s wait
    status = json.loads(out.decode() or "{}")
    latencies = status.get("latencies_s", [])
    gen_stats = []
    for ch in children:
        gout, _ = await ch.communicate()
        gen_stats.append(json.loads(gout.decode() or "{}"))
    await svc.close()
    n_mod = len(truth.modules())
    n_nodes, n_struts = len(topo.nodes()), len(topo.struts())
    need_in = (n_nodes * 20.0 + n_struts * 20.0 + n_mod * 2.0) / n_mod
    gen_cpu = sum(float(g.get("cpu_s") or 0.0) for g in gen_stats)
    gen_sent = sum(int(g.get("sent") or 0) for g in gen_stats)
    row: dict[str, Any] = {
        "modules": n_mod,
        "nodes": n_nodes,
        "struts": n_struts,
        "loadgen_processes": procs,
        "measured_s": round(wall, 2),
        "datagrams_in_per_module_s": round((r1 - r0) / n_mod / wall, 2),
        "datagrams_out_per_module_s": round((s1 - s0) / n_mod / wall, 2),
        "static_need_per_module_s": {"in": round(need_in, 2), "out": 2.0},
        "loadgen_sent_per_module_s": round(gen_sent / n_mod / total, 2),
        "shed_per_module_s": round((shed1 - shed0) / n_mod / wall, 2),
        "kernel_drops_per_module_s": (
            None if k0 is None or k1 is None else round((k1 - k0) / n_mod / wall, 2)
        ),
        "receive_lag_s": (
            {
                "median": round(lag_loop[len(lag_loop) // 2], 3),
                "max": round(lag_loop[-1], 3),
            }
            if lag_loop
            else None
        ),
        "backlog_peak": None if udp is None else udp.backlog_peak,
        "ticks_skipped": svc.ticks_skipped,
        "fusion_rate_configured": round(1.0 / core.fusion_interval, 3),
        "fusion_runs_per_s": round((f1 - f0) / wall, 3),
        "fusion_tick_ms": _stats_ms(in_loop),
        **offline,
        "status_latency_ms": _stats_ms(latencies),
        "status_failures": status.get("failures"),
        "cpu_s_per_module_s": round(cpu / n_mod / wall, 6),
        "cpu_share": round(cpu / wall, 3),
        "loadgen_cpu_share": round(gen_cpu / total, 3),
        "topology_correct": f"{correct}/{2 * n_struts}",
        "identification_pending": pending,
        "fusion_errors": core.fusion_errors,
        "last_fusion_error": core.last_fusion_error,
        "module_deaths": deaths,
        "coordinator_drops": {k: v for k, v in drops.items() if v},
        "load_average": [round(load0, 2), round(os.getloadavg()[0], 2)],
        "loadgen": [
            {k: g.get(k) for k in ("modules", "sent", "received", "late_s", "cpu_s", "wrong")}
            for g in gen_stats
        ],
    }
    if prof is not None:
        buf = io.StringIO()
        pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(25)
        row["profile"] = buf.getvalue()
    return row


def _kernel_drops(port: int) -> int | None:
    """Datagrams the kernel dropped at the IPv4 UDP socket bound to ``port`` (the ``drops``
    column of ``/proc/net/udp``; ``None`` where there is no such file)."""
    try:
        with open("/proc/net/udp") as f:
            rows = f.read().splitlines()[1:]
    except OSError:
        return None
    for r in rows:
        cols = r.split()
        if len(cols) > 12 and int(cols[1].rsplit(":", 1)[1], 16) == port:
            return int(cols[12])
    return None


async def _status_probe(addr: tuple[str, int], duration: float) -> dict[str, Any]:
    """A ``freesn status`` query every 2 s for ``duration`` s: latencies (s) and failures."""
    from freesn_coordinator.status_cli import query
    from protocol.examples import TEST_KEY

    latencies: list[float] = []
    failures = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < duration:
        q0 = time.perf_counter()
        try:
            await query(addr, TEST_KEY, wait_s=2.0)
            latencies.append(time.perf_counter() - q0)
        except Exception:
            failures += 1
        await asyncio.sleep(max(0.0, 2.0 - (time.perf_counter() - q0)))
    return {"latencies_s": latencies, "failures": failures}


def _stats_ms(xs: list[float]) -> dict[str, float] | None:
    if not xs:
        return None
    s = sorted(xs)
    return {
        "n": len(s),
        "median": round(1e3 * s[len(s) // 2], 2),
        "max": round(1e3 * s[-1], 2),
    }


def _offline(core: Any) -> dict[str, Any]:
    """Alg. 1 and Eq. 20 timed apart on the coordinator's final topology and estimates."""
    from freesn_coordinator.fusion import FusionError, fuse
    from freesn_coordinator.optimise import optimise

    est = core.estimates()
    best_f = best_o = float("inf")
    try:
        for _ in range(3):
            c0 = time.process_time()
            fuse(core.topology, est)
            c1 = time.process_time()
            optimise(core.topology, est)
            c2 = time.process_time()
            best_f, best_o = min(best_f, c1 - c0), min(best_o, c2 - c1)
    except FusionError as exc:
        return {"fuse_ms": None, "optimise_ms": None, "offline_error": str(exc)}
    return {"fuse_ms": round(1e3 * best_f, 2), "optimise_ms": round(1e3 * best_o, 2)}


def _sansio(modules: int, duration: float) -> dict[str, Any]:
    """The coordinator's link and core in simulated time (:func:`freesn_lab.loadgen.simulate`):
    its CPU per simulated second, independent of what else runs on the machine."""
    from freesn_coordinator.core import CoordinatorCore
    from freesn_lab.loadgen import LoadConfig, LoadGenerator, simulate
    from protocol.examples import TEST_KEY

    gen = LoadGenerator(LoadConfig(modules=modules), TEST_KEY, ("coordinator", 0))
    core = CoordinatorCore()
    r = simulate(gen, core, duration)
    n = len(gen.agents)
    st = r.link.stats
    return {
        "modules": n,
        "simulated_s": round(r.simulated_s, 2),
        "coordinator_cpu_s_per_s": round(r.coordinator_cpu_s / r.simulated_s, 3),
        "cpu_s_per_module_s": round(r.coordinator_cpu_s / r.simulated_s / n, 6),
        "us_per_datagram_in": round(1e6 * r.coordinator_cpu_s / max(st.received, 1), 1),
        "datagrams_in_per_module_s": round(st.received / n / r.simulated_s, 2),
        "datagrams_out_per_module_s": round(st.sent / n / r.simulated_s, 2),
        "fusion_runs_per_s": round(core.fusion_runs / r.simulated_s, 3),
        "fusion_errors": core.fusion_errors,
        "edges": f"{len(core.edges)}/{2 * len(gen.truth.topology.struts())}",
    }


def run() -> dict[str, Any]:
    sizes = [int(s) for s in os.environ.get("FREESN_BENCH_MODULES", "300,1000").split(",")]
    duration = float(os.environ.get("FREESN_BENCH_DURATION", "20"))
    sim_s = float(os.environ.get("FREESN_BENCH_SIM_S", "10"))
    procs = int(os.environ.get("FREESN_BENCH_LOADGEN_PROCS", "2"))
    profile = os.environ.get("FREESN_BENCH_PROFILE", "") == "1"
    load0 = os.getloadavg()[0]
    sansio = [_sansio(n, sim_s) for n in sizes] if sim_s > 0 else []  # 0: UDP rows only
    udp = [asyncio.run(_one(n, duration, procs, profile)) for n in sizes]
    return {
        "sansio": sansio,
        "udp": udp,
        # the reference machine is shared: what else ran (1-min load average, 2 cores)
        "load_average": [round(load0, 2), round(os.getloadavg()[0], 2)],
    }


if __name__ == "__main__":
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    if len(sys.argv) == 4 and sys.argv[1] == "--status-probe":
        h, p = sys.argv[2].rsplit(":", 1)
        print(json.dumps(asyncio.run(_status_probe((h, int(p)), float(sys.argv[3])))))
    else:
        print(json.dumps(run(), indent=2))
