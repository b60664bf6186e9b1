"""npm packages this tool runs or ships (the Khronos glTF-Validator, three.js for the web report), found
wherever the tool is installed: an explicit folder, an environment variable, the source checkout's
node_modules (`npm ci`), the user cache (<cache>/conviction-bake/node), where npm installs the pinned
version on first use."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

from .files import BakeError, memo_path


def _package(folder: Path, name: str) -> Path | None:
    """`folder` itself when it is package `name`, or its node_modules/<name>; None if neither."""
    for candidate in (folder, folder / "node_modules" / name):
        try:
            if json.loads((candidate / "package.json").read_text()).get("name") == name:
                return candidate
        except (OSError, ValueError):
            continue
    return None


def find(name: str, version: str, env: str, what: str, option: str, given: Path | None = None,
         install: bool = True) -> Path:
    """Package `name`'s folder: `given` (the CLI's `option`), else $`env`, else the source checkout's
    node_modules, else the user cache's, installed there with npm at `version` when missing and `install`.
    One-line BakeError naming `what` and how to get it otherwise."""
    if given is not None or os.environ.get(env):
        folder = Path(given if given is not None else os.environ[env])
        found = _package(folder, name)
        if found is None:
            raise BakeError(f"{folder}: no {name} package there (a folder holding its package.json, or "
                            f"node_modules/{name})")
        return found
    cache = memo_path("node")
    for folder in [Path(__file__).resolve().parents[1]] + ([cache] if cache else []):
        found = _package(folder, name)
        if found is not None:
            return found
    npm = shutil.which("npm")
    how = f"run 'npm install --prefix {cache or 'DIR'} {name}@{version}' (Node.js and npm needed), or give {option}"
    if not install or cache is None or npm is None:
        raise BakeError(f"{what} is not installed: {how}")
    cache.mkdir(parents=True, exist_ok=True)
    # --prefer-offline: npm's own cache serves it when an earlier install fetched it (no network then).
    try:
        proc = subprocess.run([npm, "install", "--prefix", str(cache), "--no-save", "--no-audit", "--no-fund",
                               "--prefer-offline", f"{name}@{version}"], capture_output=True, text=True, timeout=600)
    except subprocess.TimeoutExpired:
        raise BakeError(f"installing {what} into {cache} with npm took over 10 minutes; {how}") from None
    found = _package(cache, name)
    if proc.returncode != 0 or found is None:
        last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        raise BakeError(f"installing {what} into {cache} with npm failed ({last}); {how}")
    return found
