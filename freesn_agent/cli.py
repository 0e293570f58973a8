"""The ``freesn`` command: one CLI, subcommands contributed by the packages.

Each subcommand lives in its own module exposing ``HELP: str``, ``add_arguments(parser)`` and
``run(args) -> int``.  The tables below name those modules; a module that is not installed (an
optional part, or one not written yet) is simply not offered, so ``freesn --help`` lists exactly the
subcommands that exist.  Modules are imported only when their subcommand is listed or run, so
``freesn --help`` stays fast and torch is never imported unless ``train`` runs.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from collections.abc import Sequence
from types import ModuleType
from typing import NoReturn

from .errors import ConfigError

#: top-level subcommands: name -> module
COMMANDS: dict[str, str] = {
    "describe": "freesn_agent.describe",
    "sim": "freesn_sim.cli",
    "train": "freesn_agent.localizer.train_cli",
    "agent": "freesn_agent.agent_cli",
    "coordinator": "freesn_coordinator.cli",
    "status": "freesn_coordinator.status_cli",
    "swarm": "freesn_sim.swarm_cli",
}

#: ``freesn eval <target>``: target -> module
EVAL_TARGETS: dict[str, str] = {
    "localizer": "freesn_agent.localizer.evaluate",
    "filters": "freesn_agent.filters.evaluate",
    "fusion": "freesn_coordinator.evaluate",
}


class _Parser(argparse.ArgumentParser):
    """ArgumentParser whose errors are one line on stderr and exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def _available(modname: str) -> ModuleType | None:
    try:
        if importlib.util.find_spec(modname) is None:
            return None
    except ModuleNotFoundError:
        return None
    return importlib.import_module(modname)


def _add(sub: argparse._SubParsersAction[_Parser], name: str, mod: ModuleType) -> None:
    p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
    mod.add_arguments(p)
    p.set_defaults(_run=mod.run)


def build_parser() -> _Parser:
    parser = _Parser(prog="freesn", description="FreeSN runtime: agents, coordinator, simulator.")
    sub = parser.add_subparsers(title="subcommands", metavar="COMMAND", parser_class=_Parser)
    for name, modname in COMMANDS.items():
        mod = _available(modname)
        if mod is not None:
            _add(sub, name, mod)
    targets = {n: m for n, m in ((n, _available(m)) for n, m in EVAL_TARGETS.items()) if m}
    if targets:
        ev = sub.add_parser(
            "eval", help="re-run the paper's evaluations (Tables II-IV) in simulation"
        )
        evsub = ev.add_subparsers(title="targets", metavar="TARGET", parser_class=_Parser)
        for name, mod in targets.items():
            _add(evsub, name, mod)
        ev.set_defaults(_run=lambda _a: _usage(ev))
    return parser


def _usage(p: argparse.ArgumentParser) -> int:
    p.print_help(sys.stderr)
    return 2


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    run = getattr(args, "_run", None)
    if run is None:
        return _usage(parser)
    try:
        return int(run(args) or 0)
    except ConfigError as exc:
        print(f"freesn: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
