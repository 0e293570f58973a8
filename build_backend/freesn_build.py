"""PEP 517 build backend: two release distributions from this one tree, everything for a developer.

The tree holds five packages (docs/ARCHITECTURE.md, layers
``protocol <- freesn_agent <- freesn_coordinator <- freesn_sim <- freesn_lab``).  What a module
runs is the lower three; the simulator and the lab run on workstations.  One setuptools wheel
cannot drop packages by extra, so this backend — a thin layer over ``setuptools.build_meta``
named in ``pyproject.toml`` (``backend-path``) — builds:

* ``build_wheel`` / ``build_sdist`` (``pip wheel .``, ``python -m build``): a **release
  distribution**, described in ``[tool.freesn-build.<name>]``: by default ``freesn`` (protocol,
  freesn_agent, freesn_coordinator and their data: what ``pip install freesn[hw]`` puts on a
  module and ``freesn[coordinator]`` on the laptop); with ``--config-settings dist=freesn-sim``
  the workstation distribution ``freesn-sim`` (freesn_sim, freesn_lab), which depends on
  ``freesn[coordinator]`` of the same version.  Extras of one that the other serves are
  forwarded (``freesn[sim]`` -> ``freesn-sim``), pinned to this version;
* ``build_editable`` (``pip install -e '.[sim,...]'``, ``make test``): the tree's
  ``pyproject.toml`` as written — all five packages and every extra — handed to setuptools
  unchanged.

A release build stages a copy of its packages with a generated, plain-setuptools
``pyproject.toml`` in a temporary directory and lets setuptools build there, so the tree is not
written to and the sdist rebuilds the same wheel without this backend.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import tempfile
import tomllib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from setuptools import build_meta as _setuptools

ROOT = Path(__file__).resolve().parents[1]
#: the config setting that picks the release distribution (``--config-settings dist=NAME``)
SETTING = "dist"
DEFAULT_DIST = "freesn"
#: files beside the packages that every distribution carries (when present)
SHARED_FILES = ("README.md", "LICENSE", "LICENSE.txt")

ConfigSettings = Mapping[str, Any] | None


# --------------------------------------------------------------------------- the generated project
def _canon(name: str) -> str:
    """PEP 503 normalised distribution name."""
    return re.sub(r"[-_.]+", "-", name).lower()


def _pin(req: str, siblings: set[str], version: str) -> str:
    """``req`` with ``==version`` added when it names a sibling distribution of this tree."""
    m = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)\s*(\[[^\]]*\])?\s*(.*)$", req)
    if m is None or _canon(m[1]) not in siblings:
        return req
    if m[3] and not m[3].startswith(";"):
        raise ValueError(f"{req!r}: a sibling distribution takes this tree's version, no specifier")
    return f"{m[1]}{m[2] or ''}=={version}{' ' + m[3] if m[3] else ''}"


def release_project(tree: Mapping[str, Any], name: str) -> dict[str, Any]:
    """The ``pyproject.toml`` (as a dict) of release distribution ``name``, from the tree's.

    ``tree`` is the parsed ``pyproject.toml``; ``[tool.freesn-build.<name>]`` gives
    ``packages`` (top-level package names), ``extras`` (the tree's extras it carries as they
    are), ``forward`` (extra -> requirement on a sibling), optionally ``description``,
    ``dependencies-from-extra`` (its base dependencies are that extra of the tree, instead of the
    tree's ``dependencies``) and ``scripts`` (whether it carries ``[project.scripts]``).
    """
    specs = _specs(tree)
    if name not in specs:
        raise ValueError(f"unknown distribution {name!r}: choose one of {sorted(specs)}")
    _check_partition(tree, specs)
    spec = specs[name]
    proj = tree["project"]
    version = proj["version"]
    siblings = {_canon(n) for n in specs}
    extras_in = proj.get("optional-dependencies", {})

    def pinned(reqs: list[str]) -> list[str]:
        return [_pin(r, siblings, version) for r in reqs]

    base = spec.get("dependencies-from-extra")
    project: dict[str, Any] = {
        k: v
        for k, v in proj.items()
        if k not in {"name", "description", "dependencies", "optional-dependencies", "scripts"}
    }
    project["name"] = name
    project["description"] = spec.get("description", proj.get("description", ""))
    project["dependencies"] = pinned(extras_in[base] if base else proj.get("dependencies", []))
    optional = {e: pinned(extras_in[e]) for e in spec.get("extras", [])}
    optional |= {e: pinned([req]) for e, req in spec.get("forward", {}).items()}
    project["optional-dependencies"] = optional
    if spec.get("scripts", False) and "scripts" in proj:
        project["scripts"] = proj["scripts"]
    packages = list(spec["packages"])
    return {
        "build-system": {"requires": ["setuptools>=77"], "build-backend": "setuptools.build_meta"},
        "project": project,
        "tool": {
            "setuptools": {
                "packages": {"find": {"include": [p for t in packages for p in (t, f"{t}.*")]}},
                "package-data": tree["tool"]["setuptools"].get("package-data", {}),
            }
        },
    }


def _specs(tree: Mapping[str, Any]) -> dict[str, Any]:
    """The release distributions: the sub-tables of ``[tool.freesn-build]``."""
    table = tree["tool"]["freesn-build"]
    return {k: v for k, v in table.items() if isinstance(v, Mapping)}


def _check_partition(tree: Mapping[str, Any], specs: Mapping[str, Any]) -> None:
    """Every package of the tree goes into exactly one release distribution, and every extra of
    the tree is carried or forwarded by one (or is listed in ``tree-only-extras``)."""
    include = tree["tool"]["setuptools"]["packages"]["find"]["include"]
    tree_tops = {p.rstrip("*").rstrip(".") for p in include}
    seen: dict[str, str] = {}
    for dist, spec in specs.items():
        for p in spec["packages"]:
            if p in seen:
                raise ValueError(f"package {p!r} is in both {seen[p]!r} and {dist!r}")
            seen[p] = dist
    if set(seen) != tree_tops:
        raise ValueError(
            f"[tool.freesn-build] packages {sorted(seen)} are not the tree's {sorted(tree_tops)}"
        )
    served = set(tree["tool"]["freesn-build"].get("tree-only-extras", []))
    for spec in specs.values():
        served |= set(spec.get("extras", [])) | set(spec.get("forward", {}))
        served |= {spec.get("dependencies-from-extra")} - {None}
    lost = set(tree["project"].get("optional-dependencies", {})) - served
    if lost:
        raise ValueError(
            f"extras {sorted(lost)} are in no release distribution: add them to [tool.freesn-build]"
        )


# --------------------------------------------------------------------------- a tiny TOML writer
def _key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} {v!r} as TOML")


def dumps_toml(doc: Mapping[str, Any], prefix: str = "") -> str:
    """TOML for nested tables of strings, booleans and lists of them (what a pyproject holds)."""
    lines = [f"{_key(k)} = {_value(v)}" for k, v in doc.items() if not isinstance(v, Mapping)]
    out = ([f"[{prefix}]"] if prefix and lines else []) + lines
    text = "\n".join(out) + ("\n\n" if out else "")
    for k, v in doc.items():
        if isinstance(v, Mapping):
            text += dumps_toml(v, f"{prefix}.{_key(k)}" if prefix else _key(k))
    return text


# --------------------------------------------------------------------------- staging
def _dist_name(config_settings: ConfigSettings) -> str:
    return str((config_settings or {}).get(SETTING, DEFAULT_DIST))


def _forwarded(config_settings: ConfigSettings) -> dict[str, Any] | None:
    """The settings for setuptools: ours removed."""
    rest = {k: v for k, v in (config_settings or {}).items() if k != SETTING}
    return rest or None


def stage(dest: Path, name: str, root: Path = ROOT) -> Path:
    """Write release distribution ``name``'s project into ``dest`` (its packages copied, its
    generated ``pyproject.toml``); returns ``dest``."""
    tree = tomllib.loads((root / "pyproject.toml").read_text(encoding="utf-8"))
    project = release_project(tree, name)
    dest.mkdir(parents=True, exist_ok=True)
    header = (
        f"# Generated by build_backend/freesn_build.py from the tree's pyproject.toml:\n"
        f"# the release distribution {name!r}.\n\n"
    )
    (dest / "pyproject.toml").write_text(header + dumps_toml(project), encoding="utf-8")
    for f in SHARED_FILES:
        if (root / f).is_file():
            shutil.copy(root / f, dest / f)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for top in _specs(tree)[name]["packages"]:
        shutil.copytree(root / top, dest / top, ignore=ignore)
    return dest


@contextlib.contextmanager
def _in_stage(config_settings: ConfigSettings) -> Iterator[None]:
    old = Path.cwd()
    with tempfile.TemporaryDirectory(prefix="freesn-build-") as d:
        staged = stage(Path(d) / "project", _dist_name(config_settings))
        os.chdir(staged)
        try:
            yield
        finally:
            os.chdir(old)


# --------------------------------------------------------------------------- PEP 517 hooks
def get_requires_for_build_wheel(config_settings: ConfigSettings = None) -> list[str]:
    with _in_stage(config_settings):
        return list(_setuptools.get_requires_for_build_wheel(_forwarded(config_settings)))


def get_requires_for_build_sdist(config_settings: ConfigSettings = None) -> list[str]:
    with _in_stage(config_settings):
        return list(_setuptools.get_requires_for_build_sdist(_forwarded(config_settings)))


def prepare_metadata_for_build_wheel(
    metadata_directory: str, config_settings: ConfigSettings = None
) -> str:
    with _in_stage(config_settings):
        return str(
            _setuptools.prepare_metadata_for_build_wheel(
                os.path.abspath(metadata_directory), _forwarded(config_settings)
            )
        )


def build_wheel(
    wheel_directory: str,
    config_settings: ConfigSettings = None,
    metadata_directory: str | None = None,
) -> str:
    wheel_directory = os.path.abspath(wheel_directory)
    with _in_stage(config_settings):
        return str(_setuptools.build_wheel(wheel_directory, _forwarded(config_settings)))


def build_sdist(sdist_directory: str, config_settings: ConfigSettings = None) -> str:
    sdist_directory = os.path.abspath(sdist_directory)
    with _in_stage(config_settings):
        return str(_setuptools.build_sdist(sdist_directory, _forwarded(config_settings)))


# the developer's editable install: the tree as it is, every package and extra
get_requires_for_build_editable = _setuptools.get_requires_for_build_editable
prepare_metadata_for_build_editable = _setuptools.prepare_metadata_for_build_editable
build_editable = _setuptools.build_editable
