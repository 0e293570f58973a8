"""The agent's ``[localizer]`` options beyond ``model``/``threshold``, and what they load.

    [localizer]
    model = ""              # "" = the shipped models/localizer.onnx
    threshold = 0.9
    backend = "auto"        # "auto" | "onnxruntime" | "numpy" (numpy: no onnxruntime needed)
    refine = false          # physics refinement after the network (.refine), the residual
                            # search for missed arrays (.residual) and per-strut tables
    response = ""           # response model for `refine` ("" = the shipped models/response.npz)
    pair_refit = true       # without `refine`: refit arrays closer than 65° to another (.pairs)
    calibration = ""        # magnetometer offsets file ("" = node-<id>.magcal.json, see below)

The keys are in :data:`freesn_agent.config.LOCALIZER_KEYS` (the TOML checker refuses others);
their values are checked here, when the agent starts (:func:`localizer_options`), with the same
:class:`~freesn_agent.schema.Checker` messages (file, key path).  Relative ``response`` and
``calibration`` paths are relative to the config file (``model`` keeps its meaning: as given).

With ``refine``, an identified strut's array is refined with that strut's calibrated table when
the state directory holds one (``<state dir>/struts/strut-<id>-<lower|upper>.npz``,
:mod:`.strut_tables`; :func:`strut_tables_dir`), with the nominal ``response`` otherwise.

``pair_refit`` (:mod:`.pairs`, issue 13): without ``refine``, a frame with two arrays closer than
65° gets a joint physics fit on ``response``, and those arrays take the fit where it holds — the
network's error along the line between two close arrays; with warm starts ≈1 ms of CPU per
such frame here, network included (≈0.25 ms without).
A localizer handed to the agent (the simulated swarm's shared model) gets it too
(:func:`with_pairs`).

``calibration`` (:mod:`.calibration`, written by ``freesn calibrate node``): the default file is
``node-<id>.magcal.json`` in the agent's state directory — the directory of ``agent.epoch_file``
— or, without an epoch file, next to the config.  A missing default file means "not calibrated"
(the agent runs on raw readings); a missing file named explicitly is an error.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from ..schema import Checker, read_toml
from .model import BACKENDS

#: the shipped response model of the refinement stage (package data, next to the localizer model)
DEFAULT_RESPONSE = Path(__file__).resolve().parents[1] / "models" / "response.npz"


@dataclass(frozen=True)
class LocalizerOptions:
    backend: str = "auto"
    refine: bool = False
    response: str = ""
    calibration: str = ""
    config_dir: Path | None = None
    pair_refit: bool = True


def parse_options(table: dict[str, Any], src: str, config_dir: Path | None) -> LocalizerOptions:
    """Check the ``[localizer]`` table's extra keys (module docstring)."""
    v = Checker(src)
    return LocalizerOptions(
        backend=v.string(table.get("backend", "auto"), "localizer.backend", choices=BACKENDS),
        refine=v.boolean(table.get("refine", False), "localizer.refine"),
        response=v.string(table.get("response", ""), "localizer.response"),
        calibration=v.string(table.get("calibration", ""), "localizer.calibration"),
        config_dir=config_dir,
        pair_refit=v.boolean(table.get("pair_refit", True), "localizer.pair_refit"),
    )


def localizer_options(cfg: Any) -> LocalizerOptions:
    """Options of an :class:`~freesn_agent.config.AgentConfig`: read from its source file (the
    config parser keeps only ``model`` and ``threshold``); defaults when the config was built in
    code (the simulated swarm)."""
    src = Path(str(cfg.source))
    if not src.is_file():
        return LocalizerOptions()
    doc = read_toml(src)
    table = doc.get("localizer", {})
    if not isinstance(table, dict):
        raise ConfigError(f"{src}: localizer: must be a table")
    return parse_options(table, str(src), src.parent)


def _resolve(p: str, base: Path | None) -> Path:
    path = Path(p).expanduser()
    return path if path.is_absolute() or base is None else base / path


def calibration_path(cfg: Any, opts: LocalizerOptions) -> tuple[Path | None, bool]:
    """``(path, explicit)`` of the node's calibration file (module docstring); path None when
    there is nowhere to look (a config built in code without a state directory)."""
    if opts.calibration:
        return _resolve(opts.calibration, opts.config_dir), True
    name = f"{cfg.kind}-{cfg.module_id}.magcal.json"
    if cfg.epoch_file:
        return Path(cfg.epoch_file).expanduser().parent / name, False
    if opts.config_dir is not None:
        return opts.config_dir / name, False
    return None, False


def strut_tables_dir(cfg: Any, opts: LocalizerOptions) -> Path | None:
    """Where the per-strut tables are (module docstring): ``struts/`` in the state directory (the
    directory of ``agent.epoch_file``), or next to the config without one; None for a config
    built in code without either."""
    epoch_file = getattr(cfg, "epoch_file", None)
    if epoch_file:
        return Path(epoch_file).expanduser().parent / "struts"
    if opts.config_dir is not None:
        return opts.config_dir / "struts"
    return None


def load_calibration(cfg: Any, opts: LocalizerOptions) -> Any:
    """The node's :class:`~.calibration.MagCalibration`, or None if not calibrated."""
    from .calibration import MagCalibration

    path, explicit = calibration_path(cfg, opts)
    if path is None or not path.is_file():
        if explicit:
            raise ConfigError(
                f"{cfg.source}: localizer.calibration: {path} not found "
                "(record one: freesn calibrate node --config FILE)"
            )
        return None
    return MagCalibration.load(path)


def with_pairs(localizer: Any, opts: LocalizerOptions) -> Any:
    """``localizer`` with the close-pair refit of ``pair_refit`` (:mod:`.pairs`): a copy sharing
    its engine when it is a :class:`~.model.Localizer` without refiner or pair stage (the one
    given is not changed: the simulated swarm shares one between nodes), else as it is."""
    from .model import Localizer
    from .pairs import PairRefit

    if not opts.pair_refit or not isinstance(localizer, Localizer):
        return localizer
    if localizer.refiner is not None or localizer.pairs is not None:
        return localizer
    resp = _resolve(opts.response, opts.config_dir) if opts.response else None
    # warm starts (as refine's): the copy belongs to one node's frame stream
    return replace(localizer, pairs=PairRefit(response=resp, warm_deg=3.0))


def load_localizer(cfg: Any, opts: LocalizerOptions) -> Any:
    """The node's :class:`~.model.Localizer` (``model``, ``threshold``, ``backend``, ``refine``,
    ``pair_refit``)."""
    from .model import Localizer

    refiner = search = tables = None
    if opts.refine:
        from .refine import Refiner, RefineSettings
        from .residual import ResidualSearch
        from .response_model import ResponseModel
        from .shell_cal import load_node_response
        from .strut_tables import StrutTables

        resp = _resolve(opts.response, opts.config_dir) if opts.response else DEFAULT_RESPONSE
        model = ResponseModel.load(resp)
        settings = RefineSettings.from_meta(model.meta)
        # a self-calibrated shell (.shell_cal, node-<id>.response.npz): its table and correction
        node = load_node_response(cfg, opts, model)
        if node is not None:
            model = node.model
        # the file's settings (chosen by the lab), warm starts on: one frame stream per agent
        refiner = Refiner(model, replace(settings, warm_deg=3.0))
        search = ResidualSearch(refiner)
        tables = StrutTables(
            strut_tables_dir(cfg, opts), correction=None if node is None else node.correction
        )
    loc = Localizer.load(
        cfg.localizer_model or None,
        threshold=cfg.localizer_threshold,
        backend=opts.backend,
        refiner=refiner,
        search=search,
        strut_tables=tables,
    )
    return with_pairs(loc, opts)
