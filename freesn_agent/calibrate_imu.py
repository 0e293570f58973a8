"""``freesn calibrate imu --config FILE``: gyro bias at rest and the six-position accelerometer.

The strut filter's roll about the strut axis comes from gravity alone (Eq. 10/27), so an
accelerometer bias ``b`` tilts it by ≈ ``b / (g sin θ)`` at a polar angle θ of the strut axis
(0.17° per mg at θ = 20°): the MPU6050's ±50–80 mg zero-g tolerance must be calibrated out.

* **Gyro bias at rest** (:func:`gyro_bias_at_rest`): the mean gyro reading of a still module;
  refused when the readings spread more than a still MEMS gyro does (the module moved).
* **Six-position accelerometer** (:func:`six_position`): the module rests with each of its axes
  up and down in turn (a rough placement is enough: the fit needs no known orientation).  Each
  pose's mean specific force ``a_k`` must have the norm ``g`` after the correction
  ``â = (a − b) / s`` (bias ``b`` m/s², per-axis scale ``s``), a least-squares fit of the six
  unknowns by Gauss–Newton over the pose means (an axis-aligned ellipsoid fit).

The file (JSON: ``gyro_bias``, ``accel_bias``, ``accel_scale``, residuals) is what the agent's
IMU path subtracts; :class:`ImuCalibration` applies it.  It goes to ``--out``, else
``agent.imu_calibration``, else ``<kind>-<id>.imucal.json`` in the state directory (that of
``agent.epoch_file``) or next to the config, where the agent looks for it at start
(:func:`load_imu_calibration`).  Re-run it after a crash or a strong shock (the MPU6050's zero-g
offset shifts with board stress) and when the module's working temperature changes by more than
about 20 K (zero-g drift ±0.35–1.5 mg/K on the datasheet).  The CLI reads the IMU through the
configured HAL backend and asks the operator to turn the module between poses (``--yes`` skips
the prompts: the ``sim`` backend, scripts).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import ConfigError

F64 = NDArray[np.float64]
G0 = 9.80665  # m/s²
#: a still MPU6050 gyro scatters ≈ 0.03 °/s per sample (0.005 °/s/√Hz, 44 Hz); 10× that = moved
GYRO_STILL_STD = math.radians(0.3)
#: tilt error (rad) of a calibrated MPU6050 between calibrations: ≈ 2 mg of zero-g drift (the
#: datasheet's ±0.35-1.5 mg/K over a few K of working-temperature change)
CALIBRATED_TILT_FLOOR = math.atan(0.002)
#: the pose order of the command: the first, at rest on its base, also gives the gyro bias
POSES = ("+z up", "-z up", "+x up", "-x up", "+y up", "-y up")


@dataclass(frozen=True)
class ImuCalibration:
    """Gyro bias (rad/s), accelerometer bias (m/s²) and scale (1), all in the body frame."""

    gyro_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    accel_residual: float = math.nan  # m/s², RMS of |â_k| − g over the poses
    gyro_std: float = math.nan  # rad/s, per-sample spread during the still period
    module: str = ""

    def gyro(self, g: ArrayLike) -> F64:
        """Corrected gyro ``(..., 3)`` rad/s."""
        out: F64 = np.asarray(g, dtype=float) - np.asarray(self.gyro_bias)
        return out

    def accel(self, a: ArrayLike) -> F64:
        """Corrected specific force ``(..., 3)`` m/s²: ``(a − b) / s``."""
        out: F64 = (np.asarray(a, dtype=float) - np.asarray(self.accel_bias)) / np.asarray(
            self.accel_scale
        )
        return out

    def tilt(self) -> float:
        """Tilt error (rad) left by this calibration: its fit residual over g, at least
        :data:`CALIBRATED_TILT_FLOOR` (thermal drift between calibrations)."""
        r = self.accel_residual if math.isfinite(self.accel_residual) else 0.0
        return max(math.atan(r / G0), CALIBRATED_TILT_FLOOR)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(asdict(self), indent=2) + "\n", encoding="utf-8")

    @classmethod
    def load(cls, path: str | Path) -> ImuCalibration:
        try:
            doc = json.loads(Path(path).read_text(encoding="utf-8"))
            return cls(
                gyro_bias=tuple(float(x) for x in doc["gyro_bias"]),  # type: ignore[arg-type]
                accel_bias=tuple(float(x) for x in doc["accel_bias"]),  # type: ignore[arg-type]
                accel_scale=tuple(float(x) for x in doc["accel_scale"]),  # type: ignore[arg-type]
                accel_residual=float(doc.get("accel_residual", math.nan)),
                gyro_std=float(doc.get("gyro_std", math.nan)),
                module=str(doc.get("module", "")),
            )
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ConfigError(f"{path}: not an IMU calibration file: {exc}") from None


def imu_calibration_path(cfg: Any) -> tuple[Path | None, bool]:
    """``(path, explicit)`` of module ``cfg``'s IMU calibration file: ``agent.imu_calibration``
    (relative to the config file), else ``<kind>-<id>.imucal.json`` in the state directory (that
    of ``agent.epoch_file``) or next to the config, as for the node's ``magcal`` file; path None
    for a config built in code (the simulated swarm: no source file) with no state directory."""
    src = Path(str(getattr(cfg, "source", "<config>")))
    where = src.parent if src.is_file() else None
    explicit = getattr(cfg, "imu_calibration", None)
    if explicit:
        p = Path(explicit).expanduser()
        return (p if p.is_absolute() or where is None else where / p), True
    name = f"{cfg.kind}-{cfg.module_id}.imucal.json"
    if getattr(cfg, "epoch_file", None):
        return Path(cfg.epoch_file).expanduser().parent / name, False
    return (where / name if where is not None else None), False


def load_imu_calibration(cfg: Any) -> ImuCalibration | None:
    """The module's :class:`ImuCalibration`, or None when it has none (an explicitly configured
    file that is missing is a ``ConfigError``)."""
    path, explicit = imu_calibration_path(cfg)
    if path is None or not path.is_file():
        if explicit:
            raise ConfigError(
                f"{cfg.source}: agent.imu_calibration: {path} not found "
                "(record one: freesn calibrate imu --config FILE)"
            )
        return None
    return ImuCalibration.load(path)


def gyro_bias_at_rest(gyro: ArrayLike, max_std: float = GYRO_STILL_STD) -> tuple[F64, float]:
    """Mean ``(3,)`` rad/s of still gyro samples ``(n, 3)`` and their per-sample spread (rad/s).

    ``ConfigError`` when fewer than 10 samples or the spread exceeds ``max_std`` (it moved).
    """
    g = np.asarray(gyro, dtype=float).reshape(-1, 3)
    if len(g) < 10 or not np.all(np.isfinite(g)):
        raise ConfigError("gyro bias: need at least 10 finite still samples")
    std = float(np.sqrt(np.mean(np.var(g, axis=0))))
    if std > max_std:
        raise ConfigError(
            f"gyro bias: the module moved (spread {math.degrees(std):.3f} °/s per sample, "
            f"a still gyro stays under {math.degrees(max_std):.3f})"
        )
    out: F64 = g.mean(axis=0)
    return out, std


def six_position(
    pose_means: ArrayLike, g: float = G0, iterations: int = 20
) -> tuple[F64, F64, float]:
    """Accelerometer ``(bias (3,) m/s², scale (3,), residual m/s²)`` from the mean specific force
    of ≥ 6 still poses ``(k, 3)`` (m/s²), each body axis pointing up once and down once.

    Gauss–Newton on ``r_k = ‖(a_k − b) / s‖ − g``; started from ``b = (max + min)/2``,
    ``s = (max − min)/(2g)`` per axis (exact for axis-aligned poses).  ``ConfigError`` when an
    axis never pointed near up and down (the fit would be unconstrained).
    """
    a = np.asarray(pose_means, dtype=float).reshape(-1, 3)
    if len(a) < 6 or not np.all(np.isfinite(a)):
        raise ConfigError("six-position: need at least 6 finite pose means")
    hi, lo = a.max(axis=0), a.min(axis=0)
    if np.any(hi < 0.5 * g) or np.any(lo > -0.5 * g):
        raise ConfigError("six-position: every axis must point up once and down once")
    b = 0.5 * (hi + lo)
    s = 0.5 * (hi - lo) / g
    for _ in range(iterations):
        u = (a - b) / s  # (k, 3)
        n = np.linalg.norm(u, axis=1)
        r = n - g
        du = u / n[:, None]  # ∂‖u‖/∂u
        jb = -du / s  # ∂r/∂b
        js = -du * u / s  # ∂r/∂s
        j = np.hstack([jb, js])
        step, *_ = np.linalg.lstsq(j, -r, rcond=None)
        b = b + step[:3]
        s = s + step[3:]
        if float(np.max(np.abs(step))) < 1e-12:
            break
    u = (a - b) / s
    res = float(np.sqrt(np.mean((np.linalg.norm(u, axis=1) - g) ** 2)))
    return b, s, res


def calibrate(
    still_gyro: ArrayLike, poses: Sequence[ArrayLike], module: str = ""
) -> ImuCalibration:
    """Both steps on recorded samples: still gyro ``(n, 3)`` rad/s and per pose ``(n_k, 3)``
    accelerometer samples (m/s²)."""
    gb, gstd = gyro_bias_at_rest(still_gyro)
    means = np.array([np.asarray(p, dtype=float).reshape(-1, 3).mean(axis=0) for p in poses])
    b, s, res = six_position(means)
    return ImuCalibration(
        gyro_bias=(float(gb[0]), float(gb[1]), float(gb[2])),
        accel_bias=(float(b[0]), float(b[1]), float(b[2])),
        accel_scale=(float(s[0]), float(s[1]), float(s[2])),
        accel_residual=res,
        gyro_std=gstd,
        module=module,
    )


# ---------------------------------------------------------------- the command
def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``freesn calibrate imu`` (the target itself is parsed by calibrate_cli)."""
    p.add_argument("--samples", type=int, default=200, help="IMU samples per pose (default 200)")
    p.add_argument("--imu-hz", type=float, default=100.0, help="IMU read rate (default 100 Hz)")
    p.add_argument("--yes", action="store_true", help="imu: do not wait for Enter between poses")


def _read(dev: Any, n: int, hz: float, sleep: Callable[[float], None]) -> tuple[F64, F64]:
    acc, gyr = [], []
    for i in range(n):
        if i:
            sleep(1.0 / hz)
        s = dev.read()
        acc.append(np.asarray(s.accel, dtype=float))
        gyr.append(np.asarray(s.gyro, dtype=float))
    return np.array(acc), np.array(gyr)


def calibrate_imu(
    cfg: Any,
    samples: int = 200,
    hz: float = 100.0,
    out: str | Path | None = None,
    hal_ctx: Any = None,
    prompt: Callable[[str], None] | None = None,
    sleep: Callable[[float], None] = time.sleep,
) -> tuple[ImuCalibration, Path]:
    """Record and store the IMU calibration of module ``cfg`` (:class:`~.config.AgentConfig`).

    The first pose (``+z up``, the module at rest) also gives the gyro bias.  ``prompt`` is
    called with each pose's instruction before it is recorded (``None``: no prompts).
    """
    from .hal import HalContext, HalError, open_device

    if samples < 10:
        raise ConfigError(f"--samples must be >= 10, got {samples}")
    if not 0.0 < hz <= 1000.0:
        raise ConfigError(f"--imu-hz must lie in (0, 1000], got {hz}")
    path = Path(out) if out is not None else imu_calibration_path(cfg)[0]
    if path is None:
        raise ConfigError(f"{cfg.source}: no place for the calibration file: give --out")
    ctx = hal_ctx or HalContext(cfg.module_id, cfg.kind)
    where = f"{cfg.source}: imu"
    try:
        dev = open_device("imu", cfg.devices["imu"], ctx, where)
    except (HalError, KeyError) as exc:
        raise ConfigError(f"{where}: cannot open: {exc}") from None
    poses: list[F64] = []
    still: F64 | None = None
    try:
        for name in POSES:
            if prompt is not None:
                prompt(f"place the module {name} and keep it still")
            try:
                a, g = _read(dev, samples, hz, sleep)
            except (HalError, OSError) as exc:
                raise ConfigError(f"{where}: read failed: {exc}") from None
            poses.append(a)
            if still is None:
                still = g
    finally:
        dev.close()
    assert still is not None
    cal = calibrate(still, poses, module=f"{cfg.kind}:{cfg.module_id}")
    cal.save(path)
    return cal, path


def run(args: argparse.Namespace) -> int:
    from .config import load_agent_config

    cfg = load_agent_config(args.config)

    def ask(msg: str) -> None:
        print(f"freesn calibrate imu: {msg}, then press Enter", file=sys.stderr)
        sys.stdin.readline()

    cal, path = calibrate_imu(
        cfg, args.samples, args.imu_hz, args.out, prompt=None if args.yes else ask
    )
    summary = {
        "module": cal.module,
        "file": str(path),
        "gyro_bias_deg_s": [round(math.degrees(x), 4) for x in cal.gyro_bias],
        "accel_bias_mg": [round(x / G0 * 1e3, 3) for x in cal.accel_bias],
        "accel_scale": [round(x, 5) for x in cal.accel_scale],
        "accel_residual_mg": round(cal.accel_residual / G0 * 1e3, 3),
    }
    print(json.dumps(summary, indent=2, ensure_ascii=False))
    return 0
