"""The build backend that cuts two release distributions from this tree
(build_backend/freesn_build.py): which packages and requirements each gets, the generated
``pyproject.toml``, the staged copy.  Fast: nothing is built here (tests/test_deploy_wheel.py
builds and installs the wheels)."""

from __future__ import annotations

import copy
import importlib.util
import sys
import tomllib
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
TREE: dict[str, Any] = tomllib.loads((ROOT / "pyproject.toml").read_text())
VERSION = TREE["project"]["version"]


def _backend() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "freesn_build", ROOT / "build_backend" / "freesn_build.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("freesn_build", mod)
    spec.loader.exec_module(mod)
    return mod


fb = _backend()


def test_build_system_names_the_backend() -> None:
    bs = TREE["build-system"]
    assert bs["build-backend"] == "freesn_build" and bs["backend-path"] == ["build_backend"]


def test_module_distribution_holds_the_lower_layers_and_forwards_the_simulator() -> None:
    p = fb.release_project(TREE, "freesn")
    proj = p["project"]
    assert proj["name"] == "freesn" and proj["version"] == VERSION
    include = p["tool"]["setuptools"]["packages"]["find"]["include"]
    assert include == [
        "protocol", "protocol.*", "freesn_agent", "freesn_agent.*",
        "freesn_coordinator", "freesn_coordinator.*",
    ]  # fmt: skip
    assert proj["dependencies"] == TREE["project"]["dependencies"]
    extras = proj["optional-dependencies"]
    for own in ("hw", "coordinator", "viz"):
        assert extras[own] == TREE["project"]["optional-dependencies"][own]
    assert extras["sim"] == [f"freesn-sim=={VERSION}"]
    assert extras["train"] == [f"freesn-sim[train]=={VERSION}"]
    assert "dev" not in extras and "bench" not in extras  # tools for the tree, not the wheel
    assert proj["scripts"] == {"freesn": "freesn_agent.cli:main"}
    # package data as the tree declares it: the model, the sensor table, behaviours
    assert "*.onnx" in p["tool"]["setuptools"]["package-data"]["*"]
    assert p["build-system"]["build-backend"] == "setuptools.build_meta"


def test_workstation_distribution_depends_on_this_freesn() -> None:
    proj = fb.release_project(TREE, "freesn-sim")["project"]
    deps = proj["dependencies"]
    assert deps[0] == f"freesn[coordinator]=={VERSION}"
    assert {d.split(">")[0] for d in deps[1:]} == {"magpylib", "tqdm"}
    assert proj["optional-dependencies"]["train"][0] == "torch==2.13.0"
    assert proj["optional-dependencies"]["viz"] == [f"freesn[viz]=={VERSION}"]
    assert "scripts" not in proj  # `freesn` comes from the module distribution


def test_every_package_and_extra_goes_into_a_distribution() -> None:
    bad = copy.deepcopy(TREE)
    bad["tool"]["freesn-build"]["freesn-sim"]["packages"] = ["freesn_sim"]  # lab left out
    with pytest.raises(ValueError, match="are not the tree's"):
        fb.release_project(bad, "freesn")
    bad = copy.deepcopy(TREE)
    bad["tool"]["freesn-build"]["freesn-sim"]["packages"].append("protocol")
    with pytest.raises(ValueError, match="'protocol' is in both 'freesn' and 'freesn-sim'"):
        fb.release_project(bad, "freesn-sim")
    bad = copy.deepcopy(TREE)
    bad["project"]["optional-dependencies"]["mqtt"] = ["paho-mqtt>=2.0"]  # nobody ships it
    with pytest.raises(ValueError, match=r"extras \['mqtt'\] are in no release distribution"):
        fb.release_project(bad, "freesn")
    with pytest.raises(ValueError, match="unknown distribution 'freesn-lab'"):
        fb.release_project(TREE, "freesn-lab")


def test_sibling_requirements_are_pinned() -> None:
    sib = {"freesn", "freesn-sim"}
    assert fb._pin("freesn[coordinator]", sib, "1.2") == "freesn[coordinator]==1.2"
    assert fb._pin("Freesn_Sim[train]", sib, "1.2") == "Freesn_Sim[train]==1.2"
    assert fb._pin("freesn; os_name == 'posix'", sib, "1.2") == "freesn==1.2 ; os_name == 'posix'"
    assert fb._pin("numpy>=1.26", sib, "1.2") == "numpy>=1.26"
    with pytest.raises(ValueError, match="no specifier"):
        fb._pin("freesn>=0.1", sib, "1.2")


@pytest.mark.parametrize("name", ["freesn", "freesn-sim"])
def test_generated_pyproject_reads_back(name: str) -> None:
    p = fb.release_project(TREE, name)
    assert tomllib.loads(fb.dumps_toml(p)) == p


def test_stage_copies_only_the_distribution(tmp_path: Path) -> None:
    root = tmp_path / "tree"  # a small tree with the real pyproject and two packages' files
    root.mkdir()
    (root / "pyproject.toml").write_text((ROOT / "pyproject.toml").read_text())
    (root / "README.md").write_text("readme\n")
    for top in ("protocol", "freesn_agent", "freesn_coordinator", "freesn_sim", "freesn_lab"):
        (root / top / "__pycache__").mkdir(parents=True)
        (root / top / "__init__.py").write_text("")
        (root / top / "__pycache__" / "x.pyc").write_bytes(b"\0")
    dest = fb.stage(tmp_path / "stage", "freesn", root=root)
    got = sorted(str(p.relative_to(dest)) for p in dest.rglob("*"))
    assert got == [
        "README.md", "freesn_agent", "freesn_agent/__init__.py", "freesn_coordinator",
        "freesn_coordinator/__init__.py", "protocol", "protocol/__init__.py", "pyproject.toml",
    ]  # fmt: skip
    staged = tomllib.loads((dest / "pyproject.toml").read_text())
    assert staged == fb.release_project(TREE, "freesn")
