"""The ``freesn`` command: one table of subcommands, each imported only when it runs.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and
``run(args) -> int``.  :data:`COMMANDS` names those modules with a one-line help, so
``freesn --help`` prints the table without importing any of them (no numpy, scipy, onnxruntime or
torch): only the subcommand on the command line is imported, to build its own parser and run.  A
subcommand whose package is not installed (the simulator and the lab are extras; a module's
install has neither) is left out of the table.

The entry point lives in the agent package because every install has it; it names modules of the
packages above by string and imports them lazily, so the layering (docs/ARCHITECTURE.md) holds.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import sys
from argparse import SUPPRESS
from collections.abc import Sequence
from typing import NamedTuple, NoReturn


class Command(NamedTuple):
    module: str
    help: str


#: ``freesn NAME``: the subcommand table (module, one-line help)
COMMANDS: dict[str, Command] = {
    "describe": Command(
        "freesn_agent.describe", "print the sensor grid and module specification (Table I)"
    ),
    "agent": Command(
        "freesn_agent.agent_cli",
        "run a node or strut agent (HAL loops, estimators, signed UDP link)",
    ),
    "coordinator": Command(
        "freesn_coordinator.cli",
        "run the coordinator: registry, identification, topology, fusion, status",
    ),
    "calibrate": Command("freesn_agent.calibrate_cli", "record a node's magnetometer offsets"),
    "keygen": Command("freesn_agent.keygen_cli", "write a new swarm key file (mode 0600)"),
    "status": Command(
        "freesn_coordinator.status_cli", "print the coordinator's modules, topology and poses"
    ),
    "behave": Command("freesn_coordinator.behave_cli", "start, stop or list library behaviours"),
    "replay": Command("freesn_coordinator.replay_cli", "re-run the coordinator from a recording"),
    "swarm": Command(
        "freesn_sim.swarm_cli",
        "run a simulated swarm: one real agent per module, the coordinator identifies everything",
    ),
    "sim": Command(
        "freesn_lab.sim_cli", "simulator tools: localizer datasets, what the sensors see"
    ),
    "train": Command(
        "freesn_lab.localizer.train_cli",
        "train the magnetic localizer (GCN, Sec. III-B) and export it as ONNX",
    ),
}

#: ``freesn eval TARGET``: the paper's evaluations, re-run in simulation
EVAL_TARGETS: dict[str, Command] = {
    "localizer": Command(
        "freesn_lab.localizer.evaluate",
        "localizer accuracy on unseen struts: network, refined hybrid, table-LM, oracle, CRLB",
    ),
    "filters": Command(
        "freesn_lab.filters.evaluate",
        "Table II/III: strut orientation filter accuracy on the single-strut helix and five struts",
    ),
    "fusion": Command(
        "freesn_lab.fusion.evaluate",
        "Table IV: node relative pose error on the triangle (Fig. 16): left/right path, Eq. 20",
    ),
}


#: optional third-party packages -> the extra that installs them (for the "not installed" error)
EXTRAS: dict[str, str] = {
    "magpylib": "sim",
    "tqdm": "sim",
    "torch": "train",
    "onnx": "train",
    "onnxscript": "train",
    "mujoco": "physics",
    "matplotlib": "plot",
    "foxglove": "viz",
    "mcap": "viz",
    "websockets": "viz",
    "smbus2": "hw",
    "serial": "hw",
    "networkx": "coordinator",
    "gtsam": "bench",
}


class MissingExtra(Exception):
    """A subcommand needs an optional package that is not installed."""


def _missing_extra(exc: ModuleNotFoundError, what: str) -> MissingExtra:
    top = (exc.name or "").split(".")[0]
    extra = EXTRAS.get(top)
    if extra is None:
        hint = f"the package {top!r} is not installed"
    else:
        hint = f"it needs {top!r}: pip install 'freesn[{extra}]'"
    return MissingExtra(f"{what}: {hint}")


class _Parser(argparse.ArgumentParser):
    """ArgumentParser whose errors are one line on stderr and exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def _installed(modname: str) -> bool:
    """Whether ``modname``'s top-level package is installed (imports nothing of it)."""
    return importlib.util.find_spec(modname.split(".")[0]) is not None


def version() -> str:
    """The installed distribution's version (the source tree's when run from a checkout)."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("freesn")
    except PackageNotFoundError:  # pragma: no cover - a plain checkout on sys.path
        return "0+unknown"


def _add_table(
    sub: argparse._SubParsersAction[_Parser], table: dict[str, Command], chosen: str | None
) -> None:
    """One subparser per installed entry; only ``chosen``'s module is imported, for its options."""
    for name, cmd in table.items():
        if not _installed(cmd.module):
            continue
        p = sub.add_parser(name, help=cmd.help, description=cmd.help, parents=[_log_options()])
        if name == chosen:
            try:
                mod = importlib.import_module(cmd.module)
            except ModuleNotFoundError as exc:
                raise _missing_extra(exc, f"freesn {name}") from None
            mod.add_arguments(p)
            p.set_defaults(_run=mod.run)


def _log_options(top: bool = False) -> _Parser:
    """``--log-level`` / ``--log-format``, accepted before or after the subcommand."""
    from .logs import FORMATS, LEVELS

    p = _Parser(add_help=False)
    g = p.add_argument_group("logging")
    dflt: dict[str, object] = (
        {"level": "info", "fmt": "auto"} if top else {"level": SUPPRESS, "fmt": SUPPRESS}
    )
    g.add_argument(
        "--log-level", dest="log_level", choices=LEVELS, default=dflt["level"],
        help="least severe level logged (default info)",
    )  # fmt: skip
    g.add_argument(
        "--log-format", dest="log_format", choices=FORMATS, default=dflt["fmt"],
        help="auto (journal under systemd, else text), text, journal or json",
    )  # fmt: skip
    return p


def _first_word(argv: Sequence[str], skip: int = 0) -> str | None:
    """The ``skip``-th word of ``argv`` that is neither an option nor a top-level option's value."""
    words: list[str] = []
    it = iter(argv)
    for a in it:
        if a in ("--log-level", "--log-format"):
            next(it, None)  # its value
        elif not a.startswith("-"):
            words.append(a)
    return words[skip] if len(words) > skip else None


def build_parser(argv: Sequence[str] = ()) -> _Parser:
    """The parser for ``argv``: every subcommand listed, only the one named in ``argv`` loaded."""
    parser = _Parser(
        prog="freesn",
        description="FreeSN runtime: agents, coordinator, simulator.",
        parents=[_log_options(top=True)],
    )
    parser.add_argument("--version", action="version", version=f"freesn {version()}")
    sub = parser.add_subparsers(title="subcommands", metavar="COMMAND", parser_class=_Parser)
    chosen = _first_word(argv)
    _add_table(sub, COMMANDS, chosen)
    if any(_installed(c.module) for c in EVAL_TARGETS.values()):
        ev = sub.add_parser(
            "eval", help="re-run the paper's evaluations (Tables II-IV) in simulation"
        )
        evsub = ev.add_subparsers(title="targets", metavar="TARGET", parser_class=_Parser)
        _add_table(evsub, EVAL_TARGETS, _first_word(argv, 1) if chosen == "eval" else None)
        ev.set_defaults(_run=lambda _a: _usage(ev))
    return parser


def _usage(p: argparse.ArgumentParser) -> int:
    p.print_help(sys.stderr)
    return 2


#: environment variables that size the BLAS / OpenMP thread pools of numpy, scipy and onnxruntime
THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def pin_threads() -> None:
    """One BLAS/OpenMP thread per process unless the user set a count (``FREESN_THREADS`` or the
    libraries' own variables).  Called before numpy is imported: a 99-module world steps in
    15–20 ms with one OpenBLAS thread and 160–400 ms with two on a 2-core machine (the small
    closure solves pay the pool's synchronisation), so no run may depend on the default."""
    n = os.environ.get("FREESN_THREADS", "1")
    for var in THREAD_VARS:
        os.environ.setdefault(var, n)


def main(argv: Sequence[str] | None = None) -> int:
    pin_threads()
    from .errors import ConfigError

    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        parser = build_parser(argv)
    except MissingExtra as exc:
        print(f"freesn: error: {exc}", file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    from .logs import configure

    configure(args.log_level, args.log_format)
    run = getattr(args, "_run", None)
    if run is None:
        return _usage(parser)
    try:
        return int(run(args) or 0)
    except ConfigError as exc:
        print(f"freesn: error: {exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:  # a subcommand's lazy import of an optional extra
        top = (exc.name or "").split(".")[0]
        if top not in EXTRAS:
            raise
        print(
            f"freesn: error: {_missing_extra(exc, ' '.join(argv[:1]) or 'freesn')}", file=sys.stderr
        )
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `freesn ... | head`: the reader left; not an error of ours
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
