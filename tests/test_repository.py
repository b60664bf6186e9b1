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
