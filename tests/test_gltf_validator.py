"""The package installed as a user installs it (not editable, into a fresh virtual environment outside the
repository): the Khronos validator is found or installed (`bake.formats.gltf_validator.find`) for `bake
validate` on a baked folder, and what needs the source tree says so in one line."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from bake.formats.gltf_validator import PACKAGE
from test_validate import bake_objects

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """A virtual environment (seeing this interpreter's packages for the dependencies) with the package
    installed from the source tree, not editable: its `bake` runs from the environment's site-packages.
    This interpreter's site folders reach it through a .pth file, not --system-site-packages: inside a venv
    that flag gives the base interpreter's packages, which lack the project's dependencies."""
    venv = tmp_path_factory.mktemp("venv")
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    inner = subprocess.run([str(venv / "bin" / "python"), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                           capture_output=True, text=True, check=True).stdout.strip()
    # Appended after the venv's own folder, so the installed `bake` wins over an editable one here.
    outer = {sysconfig.get_path("purelib"), sysconfig.get_path("platlib")}
    Path(inner, "outer_site.pth").write_text("".join(f"{p}\n" for p in sorted(outer)))
    # From a copy of what a source distribution holds: setuptools builds in the source folder (build/).
    source = tmp_path_factory.mktemp("source")
    shutil.copytree(REPO / "bake", source / "bake", ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, source / name)
    subprocess.run([str(venv / "bin" / "pip"), "install", "-q", "--no-deps", str(source)], check=True,
                   cwd=venv)
    where = subprocess.run([str(venv / "bin" / "python"), "-c", "import bake; print(bake.__file__)"], cwd=venv,
                           capture_output=True, text=True, check=True).stdout
    assert Path(where.strip()).is_relative_to(venv)
    return venv


def _validate(venv: Path, out: Path, path: str, *extra: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PATH": path, "XDG_CACHE_HOME": str(venv / "cache")}
    env.pop("BAKE_GLTF_VALIDATOR", None)
    return subprocess.run([str(venv / "bin" / "bake"), "validate", str(out), "--cameras", "4", *extra],
                          cwd=venv, env=env, capture_output=True, text=True, timeout=600)


def test_validate_finds_or_installs_the_validator_outside_the_repository(installed, tmp_path):
    """Without Node.js: exit 2 and one line saying what to install. Given --validator (the checkout's
    package folder): clean. Neither given nor installed: npm installs it into the user cache on first use
    (from npm's own cache when `npm ci` fetched it), and the folder validates clean."""
    _, out = bake_objects(tmp_path)
    no_node = _validate(installed, out, f"{installed / 'bin'}:/nonexistent")
    assert no_node.returncode == 2, no_node.stdout + no_node.stderr
    assert no_node.stderr.count("\n") == 1 and no_node.stderr.startswith("error: ") and "Node.js" in no_node.stderr
    path = f"{installed / 'bin'}:{os.environ['PATH']}"
    given = _validate(installed, out, path, "--validator", str(REPO / "node_modules" / PACKAGE))
    assert given.returncode == 0, given.stdout + given.stderr
    assert not (installed / "cache").exists()
    first_use = _validate(installed, out, path)
    assert first_use.returncode == 0, first_use.stdout + first_use.stderr
    assert (installed / "cache" / "conviction-bake" / "node" / "node_modules" / PACKAGE / "package.json").is_file()
    wrong = _validate(installed, out, path, "--validator", str(tmp_path))
    assert wrong.returncode == 2 and wrong.stderr.count("\n") == 1 and "no gltf-validator package" in wrong.stderr


def test_study_of_the_market_outside_the_source_tree_says_what_it_needs(installed):
    res = subprocess.run([str(installed / "bin" / "bake"), "study", "--scene", "market"], cwd=installed,
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 2 and res.stderr.count("\n") == 1, res.stdout + res.stderr
    assert "assets/market/market.glb" in res.stderr and "give its path as LEVEL" in res.stderr
