"""Run the Khronos glTF-Validator (npm `gltf-validator`, through Node.js) on files we wrote, wherever this
package is installed: the validator is found by `find` (an explicit folder, $BAKE_GLTF_VALIDATOR, the
source checkout's node_modules, the user cache) or installed into the user cache by npm on first use."""
from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

from .. import npm
from ..files import BakeError

SCRIPT = Path(__file__).with_name("gltf_validator.mjs")
#: The npm package and the version this tool is tested with (package.json pins the same).
PACKAGE, VERSION = "gltf-validator", "2.0.0-dev.3.10"
#: Environment variable naming the validator's package folder (or a folder with node_modules/gltf-validator).
ENV = "BAKE_GLTF_VALIDATOR"


def _node() -> str:
    node = shutil.which("node")
    if node is None:
        raise BakeError("glTF validation needs Node.js ('node' not on PATH): install Node.js 18 or later "
                        f"(it runs the Khronos validator, npm package {PACKAGE})")
    return node


def find(given: Path | None = None, install: bool = True) -> Path:
    """The validator's package folder: `given` (--validator), else $BAKE_GLTF_VALIDATOR, else the source
    checkout's node_modules (`npm ci`), else the user cache's (<cache>/conviction-bake/node), installed
    there with npm when missing and `install` (`bake.npm.find`)."""
    return npm.find(PACKAGE, VERSION, ENV, "the Khronos glTF-Validator", "--validator DIR", given, install)


def validate_many(paths: list[Path], validator: Path | None = None) -> list[dict]:
    """The validator's JSON report for each of `paths`, in one Node.js process (issues.numErrors,
    issues.messages[], each with a severity: 0 error, 1 warning, 2 info, 3 hint). `validator`: its package
    folder (default: `find`). Raises BakeError when Node.js or the package is missing."""
    if not paths:
        return []
    package = find(validator)
    try:
        proc = subprocess.run([_node(), str(SCRIPT), str(package), *map(str, paths)], capture_output=True, text=True,
                              timeout=300 + 10 * len(paths))
    except subprocess.TimeoutExpired:
        raise BakeError(f"{Path(paths[0]).name}: glTF-Validator did not finish in {300 + 10 * len(paths)} s") from None
    lines = proc.stdout.splitlines()
    if proc.returncode != 0 or len(lines) != len(paths):
        last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        raise BakeError(f"{Path(paths[0]).name}: glTF-Validator failed to run ({last}; validator at {package})")
    return [json.loads(line) for line in lines]


def validate(path: Path, validator: Path | None = None) -> dict:
    """The validator's JSON report for one file (`validate_many`)."""
    return validate_many([path], validator)[0]
