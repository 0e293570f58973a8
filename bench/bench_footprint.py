"""Footprint on a module (issue 18): resident memory of a node agent and a strut agent, start-up
to READY, and the installed size of ``freesn[hw]``.  Targets: node ≤ 150 MB, strut ≤ 100 MB
(an H3 board has 512 MB–1 GB), READY ≤ 5 s on this machine.

* ``sim``: one agent (the code ``freesn agent`` runs) against the ``sim`` backend of a world of
  the ``single-strut`` scenario, in a child process, for ``RUN_S`` s; the world shares the
  process, so the report gives the RSS before the agent was built (world only), the RSS while it
  runs, the peak (VmHWM) and the difference;
* ``standalone``: ``freesn agent --config FILE`` as the unit starts it (module backends), from
  the module's install (the ``freesn`` wheel in a fresh venv, below), under a
  ``$NOTIFY_SOCKET`` of our own: seconds from spawn to ``READY=1``, and its RSS ``RUN_S`` s
  later.  The node reads a simulated ESP32 stream on a pty (its ``serial`` backend: frames of
  what the simulated node's sensors read, so it localizes); the strut's UART is absent;
* installed size: the module's wheel (``freesn``: protocol, freesn_agent, freesn_coordinator; no
  simulator or lab file) built from this tree installed (``pip --no-deps``) into a fresh venv
  plus the files of its dependency closure for the ``hw`` extra, as pip would lay them out here
  (x86_64 wheels; other platforms' wheels differ in size); and the same for armv7l's package set
  (the closure with ``platform_machine == "armv7l"``: no onnxruntime), where the node agent runs
  its localizer on the numpy backend and is measured again (x86_64 code, armv7l's packages).

The helpers :func:`build_wheel`, :func:`closure`, :func:`fresh_venv` and :func:`add_wheels` are
shared with ``tests/test_deploy_wheel.py``.
"""

from __future__ import annotations

import asyncio
import contextlib
import email.message
import email.parser
import importlib.metadata as md
import json
import os
import re
import socket
import subprocess
import sys
import sysconfig
import tempfile
import time
import zipfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RUN_S = 4.0


# --------------------------------------------------------------------------- wheel and venv
def build_wheel(work: Path, dist: str = "freesn") -> Path:
    """Build release distribution ``dist`` (``freesn``: the module/coordinator one, or
    ``freesn-sim``) from this tree with its own build backend (build_backend/freesn_build.py,
    which stages a copy: the tree stays untouched); nothing is downloaded."""
    out = work / "dist"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
         "-q", "-w", str(out), "--config-settings", f"dist={dist}", str(ROOT)],
        check=True, capture_output=True,
    )  # fmt: skip
    (wheel,) = out.glob(f"{_canon(dist).replace('-', '_')}-*.whl")
    return wheel


def _canon(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def wheel_metadata(wheel: Path) -> email.message.Message:
    """The METADATA of a built wheel."""
    with zipfile.ZipFile(wheel) as z:
        name = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
        return email.parser.Parser().parsestr(z.read(name).decode())


def _requires(
    reqs: list[str], extras: set[str], machine: str | None = None
) -> list[tuple[str, set[str]]]:
    """The requirements of ``reqs`` that apply with ``extras``, on this machine or, with
    ``machine``, as if ``platform_machine`` were that (``"armv7l"``: no onnxruntime)."""
    from packaging.requirements import Requirement

    env = {} if machine is None else {"platform_machine": machine}
    out = []
    for r in reqs:
        req = Requirement(r)
        if req.marker is None or any(
            req.marker.evaluate({**env, "extra": e}) for e in extras | {""}
        ):
            out.append((req.name, set(req.extras)))
    return out


def closure(
    wheels: list[Path], extras: set[str], machine: str | None = None
) -> list[md.Distribution]:
    """The installed distributions that ``wheels[0]`` with ``extras`` needs (on ``machine``,
    see :func:`_requires`), the wheels' own metadata standing for the distributions they hold
    (``freesn-sim`` needs ``freesn``)."""
    metas = {_canon(m["Name"]): m for m in map(wheel_metadata, wheels)}
    todo = [(_canon(wheel_metadata(wheels[0])["Name"]), set(extras))]
    seen: dict[str, md.Distribution] = {}
    done: set[tuple[str, frozenset[str]]] = set()
    while todo:
        name, ex = todo.pop()
        norm = _canon(name)
        if (norm, frozenset(ex)) in done:
            continue
        done.add((norm, frozenset(ex)))
        if norm in metas:
            todo += _requires(metas[norm].get_all("Requires-Dist") or [], ex, machine)
            continue
        dist = md.distribution(name)
        seen[norm] = dist
        todo += _requires(dist.requires or [], ex, machine)
    return sorted(seen.values(), key=lambda d: d.metadata["Name"].lower())


def _dist_bytes(dist: md.Distribution) -> int:
    total = 0
    for f in dist.files or ():
        p = Path(str(dist.locate_file(f)))
        if p.is_file():
            total += p.stat().st_size
    return total


def fresh_venv(
    work: Path, wheel: Path, extras: set[str], machine: str | None = None
) -> tuple[Path, dict[str, Any]]:
    """A new venv with the wheel pip-installed (``--no-deps``, no index) and exactly the
    dependency closure of ``freesn[extras]`` visible (on ``machine``: ``"armv7l"`` leaves
    onnxruntime out as pip would there), linked from this environment (so nothing is
    downloaded).  Returns its ``bin`` directory and the installed sizes (MB)."""
    tag = "" if machine is None else f"-{machine}"
    venv = work / f"venv{tag}"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    sizes = add_wheels(venv / "bin", [wheel], extras, work / f"deps{tag}", machine)
    freesn_bytes = _tree_bytes(_purelib(venv / "bin"))
    info = {
        "freesn_mb": round(freesn_bytes / 1e6, 1),
        "dependencies_mb": sizes,
        "total_mb": round(freesn_bytes / 1e6 + sum(sizes.values()), 1),
    }
    return venv / "bin", info


def _purelib(bin_dir: Path) -> Path:
    code = "import sysconfig; print(sysconfig.get_path('purelib'))"
    res = subprocess.run([str(bin_dir / "python"), "-c", code], check=True, capture_output=True)
    return Path(res.stdout.decode().strip())


def add_wheels(
    bin_dir: Path, wheels: list[Path], extras: set[str], deps_dir: Path, machine: str | None = None
) -> dict[str, float]:
    """Install ``wheels[0]`` (``--no-deps``, no index) into the venv of ``bin_dir`` and make the
    dependency closure of ``wheels[0]`` with ``extras`` visible there: each distribution's
    top-level files linked into ``deps_dir`` (one ``.pth``), the project's other wheels in
    ``wheels[1:]`` counted as installed.  Returns the closure's sizes (MB) by distribution."""
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(bin_dir / "python"), "install", "--no-deps",
         "--no-index", "-q", str(wheels[0])],
        check=True, capture_output=True,
    )  # fmt: skip
    deps_dir.mkdir(exist_ok=True)
    sizes: dict[str, float] = {}
    for dist in closure(wheels, extras, machine):
        tops = {Path(str(f)).parts[0] for f in dist.files or () if not str(f).startswith("..")}
        for top in tops:
            src = Path(str(dist.locate_file(top)))
            if src.exists() and not (deps_dir / top).exists():
                (deps_dir / top).symlink_to(src)
        sizes[dist.metadata["Name"]] = round(_dist_bytes(dist) / 1e6, 1)
    (_purelib(bin_dir) / "_freesn_deps.pth").write_text(f"{deps_dir}\n")
    return sizes


def _tree_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file() and not p.is_symlink())


# --------------------------------------------------------------------------- memory
def _rss_mb(pid: int | str = "self") -> tuple[float, float]:
    """(VmRSS, VmHWM) of a process in MB (Linux /proc)."""
    fields = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        k, _, v = line.partition(":")
        fields[k] = v
    return int(fields["VmRSS"].split()[0]) / 1024, int(fields["VmHWM"].split()[0]) / 1024


def _child_sim(kind: str) -> dict[str, Any]:
    """In the child: world + port, then one agent of ``kind`` against the sim backend."""
    from freesn_sim.swarm.launcher import Swarm, SwarmOptions

    sw = Swarm(SwarmOptions(scenario="single-strut", seed=0), localizer_factory=lambda s, n: None)
    sw.port.prepare()
    mid = sw.world.node_ids[0] if kind == "node" else sw.world.strut_ids[0]
    sw.coordinator_addr = ("127.0.0.1", 9)  # discard: nobody answers, the agent runs all the same
    before = _rss_mb()[0]

    async def run() -> dict[str, Any]:
        t0 = time.perf_counter()
        rt = await sw.start_agent(kind, mid)  # the node builds its localizer itself
        started = time.perf_counter() - t0
        samples = []
        loop = asyncio.get_running_loop()
        end = loop.time() + RUN_S
        while loop.time() < end:
            sw.world.step(0.02)
            await asyncio.sleep(0.02)
            samples.append(_rss_mb()[0])
        await rt.close()
        return {"start_s": round(started, 3), "samples": samples}

    r = asyncio.run(run())
    _, hwm = _rss_mb()
    return {
        "rss_world_only_mb": round(before, 1),
        "rss_running_mb": round(max(r["samples"]), 1),
        "rss_peak_mb": round(hwm, 1),
        "agent_increment_mb": round(max(r["samples"]) - before, 1),
        "agent_start_s": r["start_s"],
    }


class _Esp32Feeder:
    """The node ESP32's stream on a pty (``esp32_node`` frames at 50 / 200 Hz) carrying what the
    simulated node of the ``single-strut`` world reads, so the standalone node localizes."""

    def __init__(self) -> None:
        import threading

        import numpy as np

        from freesn_agent.hal import esp32_frames as ef
        from freesn_agent.hal.i2c import G0, SENSITIVITY_UT
        from freesn_sim.swarm.launcher import Swarm, SwarmOptions

        sw = Swarm(SwarmOptions(scenario="single-strut"), localizer_factory=lambda s, n: None)
        sw.port.prepare()
        nid = sw.world.node_ids[0]
        b = sw.port.node_magnetometers(nid)  # (42, 3) T, gain 0 / res 1 as the example config
        xy, z = SENSITIVITY_UT[0]
        raw = np.clip(np.round(b / (np.array([xy, xy, z]) * 2e-6)), -32768, 32767)
        self.mag_raw = raw.astype("<i2").tobytes()
        acc, gyro = sw.port.node_imu(nid)[0], sw.port.node_imu(nid)[1]
        regs = [*(acc / (G0 / 8192.0)), 0.0, *(np.rad2deg(gyro) * 65.5)]  # ±4 g, ±500 °/s
        self.imu_raw = np.round(regs).astype(">i2").tobytes()
        self.ef = ef
        self.master, self.slave = os.openpty()
        os.set_blocking(self.master, False)
        self.port = os.ttyname(self.slave)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        ef = self.ef
        seq = {"mag": 0, "imu": 0}
        t0 = time.monotonic()
        due = {"mag": t0, "imu": t0}
        while not self.stop.is_set():
            now = time.monotonic()
            out = b""
            while now >= due["mag"]:
                out += ef.encode_frame(
                    ef.MAG, seq=seq["mag"] & 0xFFFF, t_us=0, settings=0x08, flags=0,
                    bad=bytes(6), raw=self.mag_raw,
                )  # fmt: skip
                seq["mag"] += 1
                due["mag"] += 1 / 50
            while now >= due["imu"]:
                out += ef.encode_frame(
                    ef.IMU, seq=seq["imu"] & 0xFFFF, t_us=0, settings=0x35, flags=0,
                    raw=self.imu_raw,
                )  # fmt: skip
                seq["imu"] += 1
                due["imu"] += 1 / 200
            with contextlib.suppress(OSError):
                os.read(self.master, 4096)  # the host's CONFIG: not needed here
            with contextlib.suppress(OSError):
                if out:
                    os.write(self.master, out)
            time.sleep(0.002)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        os.close(self.master)
        os.close(self.slave)


def _standalone(kind: str, work: Path, bin_dir: Path, tag: str = "") -> dict[str, Any]:
    """``bin_dir/freesn agent --config`` (the module's install) in a child with our own
    NOTIFY_SOCKET: READY time and RSS; a node gets a simulated ESP32 stream on a pty
    (:class:`_Esp32Feeder`), a strut no device.  The agent's log lines of level warning and
    above are returned too (the module's backends say there what they lack)."""
    from protocol.signing import generate_key_file

    key = work / "swarm.key"
    if not key.exists():
        generate_key_file(key)
    example = "node-1-esp32.toml" if kind == "node" else "strut-5.toml"
    text = (ROOT / "deploy" / "examples" / example).read_text()
    text = text.replace('"credential:swarm.key"', json.dumps(str(key)))
    text = text.replace("/var/lib/freesn/", f"{work}/")
    feeder = _Esp32Feeder() if kind == "node" else None
    tty = feeder.port if feeder is not None else str(work / "no-such-tty")
    text = text.replace('"/dev/ttyS1"', json.dumps(tty))
    text = re.sub(r'listen = "0.0.0.0:\d+"', 'listen = "127.0.0.1:0"', text)
    text = text.replace('coordinator = "192.168.4.1:7600"', 'coordinator = "127.0.0.1:9"')
    cfg = work / f"{kind}{tag}.toml"
    cfg.write_text(text)
    sock_path = work / f"notify-{kind}{tag}.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(sock_path))
    sock.settimeout(30)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
    env |= {"NOTIFY_SOCKET": str(sock_path), "OPENBLAS_NUM_THREADS": "1"}
    log = work / f"{kind}{tag}.log"
    t0 = time.perf_counter()
    with log.open("wb") as err:
        proc = subprocess.Popen(
            [str(bin_dir / "freesn"), "--log-format", "text", "agent", "--config", str(cfg)],
            cwd=work, env=env, stdout=subprocess.DEVNULL, stderr=err,
        )  # fmt: skip
    ready = None
    try:
        while ready is None:
            msg = sock.recv(4096).decode()
            if "READY=1" in msg.split("\n"):
                ready = time.perf_counter() - t0
        time.sleep(RUN_S)
        rss, hwm = _rss_mb(proc.pid)
    finally:
        proc.terminate()
        proc.wait(10)
        sock.close()
        if feeder is not None:
            feeder.close()
    return {
        "ready_s": round(ready, 3),
        "rss_mb": round(rss, 1),
        "rss_peak_mb": round(hwm, 1),
        "devices": "simulated ESP32 stream on a pty" if feeder is not None else "absent",
        "log_warnings": _warnings(log.read_text(errors="replace")),
    }


def _backend_of(bin_dir: Path) -> str:
    """The localizer backend ``"auto"`` resolves to in the install of ``bin_dir``."""
    code = "from freesn_agent.localizer import model; print(model.resolve_backend('auto'))"
    res = subprocess.run([str(bin_dir / "python"), "-c", code], check=True, capture_output=True)
    return res.stdout.decode().strip()


def _warnings(text: str, keep: int = 5) -> dict[str, Any]:
    """How many log lines are warnings or worse, and the first ``keep`` distinct ones."""
    bad = [ln for ln in text.splitlines() if re.search(r"\b(WARNING|ERROR|CRITICAL)\b", ln)]
    return {"count": len(bad), "first": list(dict.fromkeys(bad))[:keep]}


def run() -> dict[str, Any]:
    out: dict[str, Any] = {}
    for kind in ("node", "strut"):
        res = subprocess.run(
            [sys.executable, "-m", "bench.bench_footprint", "--child-sim", kind],
            cwd=ROOT, capture_output=True, text=True, check=True,
            env={**os.environ, "OPENBLAS_NUM_THREADS": "1"},
        )  # fmt: skip
        out[f"{kind}_sim"] = json.loads(res.stdout.strip().splitlines()[-1])
    with tempfile.TemporaryDirectory() as d:
        work = Path(d)
        t0 = time.perf_counter()
        wheel = build_wheel(work / "w")
        bin_dir, size = fresh_venv(work / "w", wheel, {"hw"})
        out["install_hw"] = {**size, "wheel_kb": round(wheel.stat().st_size / 1e3),
                             "build_install_s": round(time.perf_counter() - t0, 1)}  # fmt: skip
        for kind in ("node", "strut"):
            out[f"{kind}_standalone"] = _standalone(kind, work, bin_dir)
        # armv7l's package set (no onnxruntime wheel there): the node on the numpy backend
        arm_bin, arm_size = fresh_venv(work / "w", wheel, {"hw"}, machine="armv7l")
        out["install_hw_armv7l_set"] = arm_size
        out["node_standalone_numpy_backend"] = {
            **_standalone("node", work, arm_bin, "-armv7l"),
            "backend": _backend_of(arm_bin),
        }
    out["targets"] = {
        "node_rss_mb<=150": out["node_standalone"]["rss_mb"] <= 150,
        "strut_rss_mb<=100": out["strut_standalone"]["rss_mb"] <= 100,
        "ready_s<=5": max(
            out[k]["ready_s"]
            for k in ("node_standalone", "strut_standalone", "node_standalone_numpy_backend")
        )
        <= 5,
        "node_numpy_rss_mb<=150": out["node_standalone_numpy_backend"]["rss_mb"] <= 150,
    }
    out["platform"] = sysconfig.get_platform()
    return out


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--child-sim":
        print(json.dumps(_child_sim(sys.argv[2])))
    else:
        print(json.dumps(run(), indent=2))
