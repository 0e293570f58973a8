"""``freesn calibrate node --shell KAPPA_SET --config FILE``: the node's shell response, from
frames with connectors attached (:mod:`freesn_agent.localizer.shell_cal`).

Run it after the zero-field calibration (``freesn calibrate node``, no connector), with one or
more struts attached anywhere on the node — standing still or driving, poses unknown — and the
agent stopped (the bus is the agent's).  It reads ``--frames`` frames (default 64) at ``--hz``,
subtracts the node's offsets (``node-<id>.magcal.json``; masked sensors stay masked), finds the
arrays with the shipped network, chooses the shell scale that fits all frames best
(:func:`~freesn_agent.localizer.shell_cal.choose`, ≈ 2–4 s of one core for 64 frames) and writes
``node-<id>.response.npz`` next to the offsets file (or ``--out``).  With ``[localizer] refine``
the agent then refines on that table and corrects every strut table with it.  ``KAPPA_SET``:
``python -m freesn_lab.localizer.selfcal kappa-set --out FILE``.  Re-run when the offsets are
re-run for the shell's sake (after a strong pull or a temperature change of more than ≈ 10 °C).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ConfigError


def calibrate_shell(
    cfg: Any,
    kappa_set: str | Path,
    frames: int = 64,
    hz: float = 20.0,
    out: str | Path | None = None,
    hal_ctx: Any = None,
    sleep: Callable[[float], None] = time.sleep,
) -> tuple[Any, Path]:
    """Record frames, choose the node's shell scale and write the node response file.

    Returns ``(choice, path)`` (:class:`~freesn_agent.localizer.shell_cal.KappaChoice`)."""
    from .calibrate_cli import check_recording, record_frames
    from .localizer.model import Localizer
    from .localizer.options import calibration_path, load_calibration, localizer_options
    from .localizer.shell_cal import KappaSet, NodeResponse, choose

    check_recording(cfg, frames, hz, 4, "a shell")
    kset = KappaSet.load(kappa_set)
    opts = localizer_options(cfg)
    magcal = load_calibration(cfg, opts)
    if out is not None:
        path = Path(out)
    else:
        cal_path = calibration_path(cfg, opts)[0]
        if cal_path is None:
            raise ConfigError(f"{cfg.source}: no place for the node response file: give --out")
        path = NodeResponse.path_for(cal_path)
    r, _ = record_frames(cfg, frames, hz, hal_ctx, sleep)
    if magcal is not None:
        r = magcal.apply(r)
    dead = ~np.isfinite(r).all(axis=2)
    loc = Localizer.load(cfg.localizer_model or None, threshold=cfg.localizer_threshold)
    t0 = time.process_time()
    starts = [loc.locate(r[i], dead[i]).p_n for i in range(len(r))]
    choice = choose(kset, r, ~dead, starts, module=f"node:{cfg.module_id}")
    cpu = time.process_time() - t0
    path.parent.mkdir(parents=True, exist_ok=True)
    choice.model.save(path)
    print(
        json.dumps(
            {
                "module": f"node:{cfg.module_id}",
                "file": str(path),
                "frames": len(r),
                "frames_with_arrays": choice.frames,
                "offsets_applied": magcal is not None,
                "scale": round(choice.scale, 4),
                "candidates": dict(
                    zip(
                        [f"{s:g}" for s in kset.scales],
                        [round(float(c), 1) for c in choice.costs],
                        strict=True,
                    )
                ),
                "cpu_s": round(cpu, 2),
            },
            indent=2,
        )
    )
    return choice, path
