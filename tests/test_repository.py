"""The repository holds only what it should: no tracked file outside assets/ over 5 MB, no wheel or archive
of a dependency (downloads and build outputs are never committed)."""
from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: The largest tracked file outside assets/ (the sample levels), in bytes.
LIMIT = 5 << 20


def _tracked() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return [REPO / p for p in out.decode().split("\0") if p]


def test_no_tracked_file_outside_assets_is_over_5_mb():
    big = [(str(p.relative_to(REPO)), p.stat().st_size) for p in _tracked()
           if p.is_file() and p.relative_to(REPO).parts[0] != "assets" and p.stat().st_size > LIMIT]
    assert not big, big


def test_no_package_archive_is_tracked():
    archives = [str(p.relative_to(REPO)) for p in _tracked() if p.name.endswith((".whl", ".tar.gz", ".tgz", ".egg"))]
    assert not archives, archives


def test_ci_runs_the_readmes_test_command():
    readme = (REPO / "README.md").read_text()
    command = next(line.strip() for line in readme.splitlines() if "python -m pytest" in line)
    assert command.startswith("pip install -c constraints.txt ")
    assert command in (REPO / ".ci" / "run").read_text()


def _name(requirement: str) -> str:
    return requirement.split("[")[0].split(">")[0].split("=")[0].split("<")[0].strip().lower().replace("_", "-")


def test_constraints_pin_every_declared_dependency():
    """Every distribution pyproject.toml names (the bench extra aside) has an exact pin in constraints.txt."""
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    declared = list(project["dependencies"]) + [r for extra, reqs in project["optional-dependencies"].items()
                                                if extra != "bench" for r in reqs]
    names = {_name(r) for r in declared} - {project["name"]}
    pins = {_name(line): line for line in (REPO / "constraints.txt").read_text().splitlines()
            if line and not line.startswith("#")}
    assert names <= set(pins), sorted(names - set(pins))
    assert all("==" in pins[n] for n in names)
