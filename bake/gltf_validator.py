"""Run the Khronos glTF-Validator (npm `gltf-validator`, through Node.js) on a file we wrote."""
from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

from .files import BakeError

SCRIPT = Path(__file__).with_name("gltf_validator.mjs")


def validate(path: Path) -> dict:
    """The validator's JSON report for `path` (issues.numErrors, issues.messages[], each with a severity:
    0 error, 1 warning, 2 info, 3 hint). Raises BakeError when Node.js or the package is missing."""
    node = shutil.which("node")
    if node is None:
        raise BakeError("glTF validation needs Node.js ('node' not on PATH)")
    proc = subprocess.run([node, str(SCRIPT), str(path)], capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        raise BakeError(f"{path.name}: glTF-Validator failed to run ({last}); run 'npm ci' in the repository")
    return json.loads(proc.stdout)
