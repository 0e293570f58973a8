"""The two release distributions built from this tree (build_backend/freesn_build.py).

The module's wheel ``freesn`` (protocol, freesn_agent, freesn_coordinator and their data) is
built, pip-installed (``--no-deps``) into a fresh venv that sees exactly the dependency closure
of ``freesn[hw]`` (nothing downloaded), and holds no file of the simulator or the lab; then
``freesn --help`` (no simulator subcommands), ``freesn describe``, ``freesn keygen``,
``freesn agent --check`` on the example configs and one localizer frame — all from the
installed files, with the simulator's and the lab's code and dependencies absent and never
imported.  The workstation's wheel ``freesn-sim`` (freesn_sim, freesn_lab) is then added to the
same venv with its own closure and brings the simulator's subcommands.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import time
import zipfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from bench.bench_footprint import add_wheels, build_wheel, fresh_venv, wheel_metadata

EXAMPLES = Path(__file__).resolve().parents[1] / "deploy" / "examples"

LOCATE = """
import json, sys
import numpy as np
from freesn_agent.localizer.model import Localizer, default_model_path
loc = Localizer.load()
det = loc.locate(np.load(sys.argv[1]))
heavy = sorted({m.split(".")[0] for m in sys.modules} & {
    "freesn_sim", "freesn_lab", "torch", "magpylib", "onnx", "networkx", "matplotlib"})
print(json.dumps({"model": str(default_model_path()), "p_n": det.p_n.tolist(), "heavy": heavy,
                  "backend": loc.backend}))
"""


#: subcommands of the simulator and the lab (freesn_agent/cli.py lists them only when installed)
SIM_COMMANDS = {"swarm", "sim", "train", "eval"}


def _subcommands(help_text: str) -> set[str]:
    """The subcommand names ``freesn --help`` lists (its ``subcommands:`` section)."""
    section = help_text.partition("\nsubcommands:\n")[2]
    assert section, help_text
    return set(re.findall(r"^    ([a-z]+)\b", section, flags=re.M))


SIM_IMPORT = """
import json
import freesn_lab.localizer.dataset, freesn_sim.swarm.launcher
print(json.dumps([freesn_sim.swarm.launcher.__file__, freesn_lab.localizer.dataset.__file__]))
"""


def _python(
    bin_dir: Path, code: str, cwd: Path, env: dict[str, str]
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(bin_dir / "python"), "-c", code], cwd=cwd, env=env, capture_output=True, text=True,
        timeout=60,
    )  # fmt: skip


def _locate(bin_dir: Path, frame: Path, truth: np.ndarray, cwd: Path, env: dict[str, str]) -> str:
    """One frame through the installed localizer (``Localizer.load()``, backend ``"auto"``):
    the installed model, no simulator or heavy library imported, within 3° of the magnet's
    true direction.  Returns the backend that ran it."""
    r = subprocess.run(
        [str(bin_dir / "python"), "-c", LOCATE, str(frame)], cwd=cwd, env=env,
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["model"].startswith(str(bin_dir.parent))
    assert out["heavy"] == []
    p = np.asarray(out["p_n"])
    assert p.shape == (1, 3)
    assert np.degrees(np.arccos(np.clip(p[0] @ truth, -1.0, 1.0))) < 3.0
    return str(out["backend"])


def _frame(tmp: Path) -> tuple[Path, np.ndarray]:
    from freesn_lab.localizer.dataset import generate

    d = generate(1, strut_ids=(60,), seed=7)  # one array on a simulated node, unseen strut
    path = tmp / "frame.npy"
    np.save(path, d.readings[0])
    return path, d.p_n[0, 0]


@pytest.mark.slow
def test_wheel_in_a_fresh_venv_runs_a_module(tmp_path: Path) -> None:
    t0 = time.perf_counter()
    with ThreadPoolExecutor(1) as pool:  # simulate the frame while pip works
        frame = pool.submit(_frame, tmp_path)
        wheel = build_wheel(tmp_path / "w")
        sim_wheel = build_wheel(tmp_path / "w", "freesn-sim")
        bin_dir, size = fresh_venv(tmp_path / "w", wheel, {"hw"})
        frame_path, truth = frame.result()
    names = zipfile.ZipFile(wheel).namelist()
    # the module's wheel: the three lower layers, their data, and nothing else
    tops = {n.split("/")[0] for n in names}
    assert tops == {"protocol", "freesn_agent", "freesn_coordinator", "freesn-0.1.0.dist-info"}
    meta = wheel_metadata(wheel)
    reqs = meta.get_all("Requires-Dist") or []
    assert 'freesn-sim==0.1.0; extra == "sim"' in reqs  # `freesn[sim]` is the other wheel
    assert not [r for r in reqs if r.split(";")[0].strip().startswith(("magpylib", "torch"))]
    for need in (
        "freesn_agent/models/localizer.onnx",
        "freesn_agent/models/localizer.json",
        "freesn_agent/data/sensor_install.csv",
        "freesn_agent/hal/esp32_node.py",
        "freesn_coordinator/behaviours/fig9-wave.toml",
    ):
        assert need in names, need
    assert not [
        n for n in names if n.split("/")[0] in {"tests", "bench", "deploy", "docs", "models"}
    ]

    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
    env.pop("CREDENTIALS_DIRECTORY", None)

    def freesn(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [str(bin_dir / "freesn"), *args], cwd=tmp_path, env=env, capture_output=True,
            text=True, timeout=60,
        )  # fmt: skip

    r = freesn("describe")
    assert r.returncode == 0 and "42 sensor sites, 80 triangles" in r.stdout, r.stderr
    listed = _subcommands(freesn("--help").stdout)
    assert {"describe", "agent", "coordinator", "keygen", "status", "calibrate"} <= listed
    assert not listed & SIM_COMMANDS, listed
    r = freesn("swarm")
    assert r.returncode == 2 and "invalid choice: 'swarm'" in r.stderr
    r = freesn("keygen", str(tmp_path / "swarm.key"))
    assert r.returncode == 0 and "mode 0600" in r.stdout
    # the example as shipped: the credential and /var/lib/freesn exist only under systemd
    r = freesn("agent", "--config", str(EXAMPLES / "node-1-esp32.toml"), "--check")
    assert r.returncode == 2 and "CREDENTIALS_DIRECTORY is not set" in r.stderr
    # the examples with this machine's paths: everything start needs is there
    (tmp_path / "state").mkdir()
    for name in ("node-1-esp32.toml", "node-1.toml", "strut-5.toml"):
        text = (EXAMPLES / name).read_text()
        text = text.replace('"credential:swarm.key"', json.dumps(str(tmp_path / "swarm.key")))
        text = text.replace("/var/lib/freesn/", f"{tmp_path}/state/")
        (tmp_path / name).write_text(text)
        r = freesn("agent", "--config", str(tmp_path / name), "--check")
        assert r.returncode == 0 and ": ok (" in r.stdout, r.stderr
        assert all(ln.startswith("freesn: warning: ") for ln in r.stderr.splitlines())
    # one localizer frame with the installed model
    assert _locate(bin_dir, frame_path, truth, tmp_path, env) == "onnxruntime"
    # armv7l's package set (no onnxruntime wheel there, so the wheel's marker leaves it out):
    # the same wheel runs the node's check and the frame on the numpy backend
    arm_bin, arm_size = fresh_venv(tmp_path / "w", wheel, {"hw"}, machine="armv7l")
    assert "onnxruntime" not in arm_size["dependencies_mb"]
    r = subprocess.run(
        [str(arm_bin / "freesn"), "agent", "--config", str(tmp_path / "node-1-esp32.toml"),
         "--check"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 0 and ": ok (" in r.stdout, r.stderr
    assert _locate(arm_bin, frame_path, truth, tmp_path, env) == "numpy"
    # the coordinator's graph library is its own extra, not on a module
    r = subprocess.run(
        [str(bin_dir / "python"), "-c", "import freesn_coordinator.topology"], cwd=tmp_path,
        env=env, capture_output=True, text=True,
    )  # fmt: skip
    assert r.returncode != 0 and "networkx" in r.stderr
    for pkg in ("freesn_sim", "freesn_lab"):  # not in the install, not in the tree either
        r = _python(bin_dir, f"import {pkg}", tmp_path, env)
        assert r.returncode != 0 and f"No module named '{pkg}'" in r.stderr
    # the workstation's wheel on top: only the upper layers, pinned to this freesn, and the
    # simulator's subcommands appear in the same `freesn`
    sim_names = zipfile.ZipFile(sim_wheel).namelist()
    assert {n.split("/")[0] for n in sim_names} == {
        "freesn_sim", "freesn_lab", "freesn_sim-0.1.0.dist-info"
    }  # fmt: skip
    sim_reqs = wheel_metadata(sim_wheel).get_all("Requires-Dist") or []
    assert "freesn[coordinator]==0.1.0" in sim_reqs
    sim_deps = add_wheels(bin_dir, [sim_wheel, wheel], set(), tmp_path / "w" / "deps")
    assert {"magpylib", "tqdm", "networkx"} <= {k.lower() for k in sim_deps}
    assert "torch" not in {k.lower() for k in sim_deps}
    listed = _subcommands(freesn("--help").stdout)
    assert listed >= SIM_COMMANDS, listed
    r = _python(bin_dir, SIM_IMPORT, tmp_path, env)
    assert r.returncode == 0, r.stderr
    assert all(f.startswith(str(tmp_path / "w" / "venv")) for f in json.loads(r.stdout))
    elapsed = time.perf_counter() - t0
    kb = wheel.stat().st_size / 1e3
    sim_kb = sim_wheel.stat().st_size / 1e3
    print(f"\nfreesn[hw] installed: {size}; wheels freesn {kb:.0f} kB, freesn-sim {sim_kb:.0f} kB;")
    print(f"freesn-sim closure (MB): {sim_deps}; {elapsed:.1f} s")
    assert size["total_mb"] < 400  # wall time is bounded by pytest-timeout, not asserted
