"""``freesn calibrate node|imu --config FILE``: a node's zero-field magnetometer offsets, or a
module's IMU calibration (``imu``: gyro bias at rest and the six-position accelerometer,
:mod:`freesn_agent.calibrate_imu`).

``node`` (``--shell KAPPA_SET``: the shell's response instead, with connectors attached —
:mod:`freesn_agent.calibrate_shell`):

Detach every connector (no strut magnet near the node), keep the node still, then run this on the
node with its agent config (the agent itself stopped: the bus is the agent's).  It reads
``--frames`` frames (default 64) at ``--hz`` (default 20) through the configured magnetometer
backend, averages each sensor (:func:`freesn_agent.localizer.calibration.estimate`), checks the
magnitudes and writes the offsets file the agent subtracts on every frame
(:mod:`freesn_agent.localizer.calibration` documents the format, the thresholds and when to
re-run).  The file goes to ``--out``, else ``[localizer] calibration``, else
``node-<id>.magcal.json`` in the state directory (that of ``agent.epoch_file``) or next to the
config.  Exit status 2 (nothing written) when a sensor's offset is implausible (> 5 mT: nearly
always a connector left on the node) unless ``--force``; the flagged sensors are then masked.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ConfigError


def add_arguments(p: argparse.ArgumentParser) -> None:
    from .calibrate_imu import add_arguments as add_imu_arguments

    p.add_argument(
        "target",
        choices=["node", "imu"],
        help="node: magnetometer offsets; imu: gyro bias + six-position accelerometer",
    )
    p.add_argument("--config", required=True, help="the module's agent TOML file")
    p.add_argument("--frames", type=int, default=64, help="zero frames to average (default 64)")
    p.add_argument("--hz", type=float, default=20.0, help="read rate (default 20 Hz)")
    p.add_argument(
        "--out",
        default=None,
        help="output file (node: [localizer] calibration, else node-<id>.magcal.json; imu: "
        "agent.imu_calibration, else <kind>-<id>.imucal.json; both in the directory of "
        "agent.epoch_file, else next to the config)",
    )
    p.add_argument(
        "--force", action="store_true", help="write even when a sensor's offset is implausible"
    )
    p.add_argument(
        "--shell",
        metavar="KAPPA_SET",
        default=None,
        help="node: instead of the offsets, self-calibrate the shell's response from frames "
        "with connectors attached (freesn_agent.calibrate_shell); KAPPA_SET from python -m "
        "freesn_lab.localizer.selfcal kappa-set",
    )
    add_imu_arguments(p)


def check_recording(cfg: Any, frames: int, hz: float, min_frames: int, what: str) -> None:
    """The checks before :func:`record_frames` on a node: ``ConfigError`` if ``cfg`` is not a
    node's (``what`` it has to calibrate, for the message), ``frames < min_frames`` or ``hz``
    outside (0, 1000]."""
    if cfg.kind != "node":
        raise ConfigError(f"{cfg.source}: agent.kind: only a node has {what} to calibrate")
    if frames < min_frames:
        raise ConfigError(f"--frames must be >= {min_frames}, got {frames}")
    if not 0.0 < hz <= 1000.0:
        raise ConfigError(f"--hz must lie in (0, 1000], got {hz}")


def record_frames(
    cfg: Any,
    frames: int,
    hz: float,
    hal_ctx: Any = None,
    sleep: Callable[[float], None] = time.sleep,
) -> tuple[np.ndarray, int]:
    """``frames`` magnetometer frames of node ``cfg`` read at ``hz`` through its HAL device,
    ``(frames, 42, 3)`` T (NaN rows: sensors that failed), and the number of failed reads; at
    most 10 failed reads per frame before one ``ConfigError`` naming the device (for
    ``calibrate node`` and ``--shell``)."""
    from .hal import HalContext, HalError, open_device

    ctx = hal_ctx or HalContext(cfg.module_id, cfg.kind)
    where = f"{cfg.source}: magnetometer"
    try:
        dev = open_device("magnetometer", cfg.devices["magnetometer"], ctx, where)
    except HalError as exc:
        raise ConfigError(f"{where}: cannot open: {exc}") from None
    rec: list[np.ndarray] = []
    failed = 0
    try:
        for i in range(11 * frames):  # bounded: at most 10 failed reads per frame
            if len(rec) == frames:
                break
            if i:
                sleep(1.0 / hz)
            try:
                rec.append(np.asarray(dev.read(), dtype=np.float64))
            except (HalError, OSError):
                failed += 1
    finally:
        dev.close()
    if len(rec) < frames:
        raise ConfigError(f"{where}: only {len(rec)} of {frames} frames read ({failed} failed)")
    return np.stack(rec), failed


def calibrate_node(
    cfg: Any,
    frames: int = 64,
    hz: float = 20.0,
    out: str | Path | None = None,
    force: bool = False,
    hal_ctx: Any = None,
    sleep: Callable[[float], None] = time.sleep,
) -> tuple[Any, Path, bool]:
    """Record and store the offsets of node ``cfg`` (:class:`~.config.AgentConfig`).

    ``hal_ctx`` (a :class:`~.hal.HalContext`) hands the ``sim`` backend its simulated hardware.
    Returns ``(calibration, path, written)``; ``written`` is False when the check failed and
    ``force`` was not given.
    """
    from .localizer.calibration import OFFSET_MAX, estimate
    from .localizer.options import calibration_path, localizer_options

    check_recording(cfg, frames, hz, 2, "magnetometers")
    opts = localizer_options(cfg)
    path = Path(out) if out is not None else calibration_path(cfg, opts)[0]
    if path is None:
        raise ConfigError(f"{cfg.source}: no place for the offsets file: give --out")
    rec, failed = record_frames(cfg, frames, hz, hal_ctx, sleep)
    cal = estimate(rec, module=f"node:{cfg.module_id}")
    implausible = [m for m, why in cal.flagged.items() if why.startswith("implausible")]
    written = force or not implausible
    if written:
        cal.save(path)
    mag = np.linalg.norm(cal.offset, axis=1)
    summary = {
        "module": cal.module,
        "file": str(path),
        "written": written,
        "frames": cal.frames,
        "failed_reads": failed,
        "offset_median_uT": round(float(np.median(mag)) * 1e6, 2),
        "offset_max_uT": round(float(mag.max()) * 1e6, 2),
        "flagged": {str(k): v for k, v in cal.flagged.items()},
        "warnings": {str(k): v for k, v in cal.warnings.items()},
    }
    print(json.dumps(summary, indent=2, ensure_ascii=False))
    if not written:
        print(
            f"freesn calibrate: {len(implausible)} sensor(s) read more than "
            f"{OFFSET_MAX * 1e3:g} mT with no connector: is a connector or magnet still on the "
            "node? nothing written (--force writes and masks them)",
            file=sys.stderr,
        )
    return cal, path, written


def run(args: argparse.Namespace) -> int:
    from .config import load_agent_config

    if getattr(args, "target", "node") == "imu":
        from .calibrate_imu import run as run_imu

        return run_imu(args)
    cfg = load_agent_config(args.config)
    if getattr(args, "shell", None):
        from .calibrate_shell import calibrate_shell

        calibrate_shell(cfg, args.shell, args.frames, args.hz, args.out)
        return 0
    _, _, written = calibrate_node(cfg, args.frames, args.hz, args.out, args.force)
    return 0 if written else 2
