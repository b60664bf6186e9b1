"""The report's 3D view: three.js (npm `three`, found by `bake.npm.find`) and our viewer (viewer.mjs), shipped
into OUT/report/ as classic scripts, so the page works offline and from a file URL (a browser loads no ES
module and fetches nothing from a file URL; a classic script it does load):
- three.js: window.__BAKE_MODULES, the module sources as strings, their imports rewritten to '@bake:NAME';
  the page turns each into a blob URL in dependency order and imports the viewer from it;
- data.js: window.__BAKE, level.glb and occluders.glb in base64, the field boxes, a row per object (the
  stage that baked its AO, its held-out RMS) and max_error, for colouring by stage or by error.
"""
from __future__ import annotations

import base64
import json
import re
from pathlib import Path

from .. import npm
from ..files import atomic_write

#: The npm package and the version the viewer is tested with (package.json pins the same).
PACKAGE, VERSION = "three", "0.187.0"
#: Environment variable naming three's package folder (or a folder with node_modules/three).
ENV = "BAKE_THREE"
FOLDER = "report"
VIEWER = Path(__file__).with_name("viewer.mjs")
#: Module name -> (path in the package, its import specifiers -> module names), in dependency order.
MODULES = {
    "three.core": ("build/three.core.js", {}),
    "three": ("build/three.module.js", {"./three.core.js": "three.core"}),
    "BufferGeometryUtils": ("examples/jsm/utils/BufferGeometryUtils.js", {"three": "three"}),
    "SkeletonUtils": ("examples/jsm/utils/SkeletonUtils.js", {"three": "three"}),
    "GLTFLoader": ("examples/jsm/loaders/GLTFLoader.js",
                   {"three": "three", "../utils/BufferGeometryUtils.js": "BufferGeometryUtils",
                    "../utils/SkeletonUtils.js": "SkeletonUtils"}),
    "OrbitControls": ("examples/jsm/controls/OrbitControls.js", {"three": "three"}),
    "viewer": (None, {"three": "three", "three/addons/loaders/GLTFLoader.js": "GLTFLoader",
                      "three/addons/controls/OrbitControls.js": "OrbitControls"}),
}
_FROM = re.compile(r"""(\bfrom\s*)(['"])([^'"]+)\2""")

#: The page's loader: blob URLs for the modules in order, then the viewer.
LOADER = """<script>
(async () => {
  const src = window.__BAKE_MODULES, urls = {};
  for (const name of Object.keys(src)) {
    const text = src[name].replace(/'@bake:([\\w.]+)'/g, (m, n) => JSON.stringify(urls[n]));
    urls[name] = URL.createObjectURL(new Blob([text], { type: 'text/javascript' }));
  }
  await import(urls.viewer);
})().catch((e) => { console.error(e); document.getElementById('view3d-status').textContent = 'error: ' + e; });
</script>"""

#: The page's 3D view: the canvas goes first in #view3d, the controls and the picked row after it.
BLOCK = """<h2>3D view</h2>
<div id="view3d" style="display:flex;gap:1em;align-items:flex-start">
<div><div>
<button id="view3d-ao">AO on / off</button> <button id="view3d-stage">colour by stage</button>
<button id="view3d-error">colour by error</button> <button id="view3d-occluders">occluders</button>
<button id="view3d-fields">field boxes</button> <button id="view3d-fly">fly: off</button>
</div><div id="view3d-status">loading</div></div>
<pre id="view3d-info" style="max-height:24em;overflow:auto;font-size:11px">click an object to see its row</pre>
</div>
<script src="report/three.js"></script><script src="report/data.js"></script>"""


def module_sources(three: Path) -> dict[str, str]:
    """Each module's source with its imports rewritten to '@bake:NAME' (module name -> text, in order)."""
    out = {}
    for name, (rel, imports) in MODULES.items():
        text = (VIEWER if rel is None else three / rel).read_text(encoding="utf-8")

        def swap(m: re.Match) -> str:
            target = imports.get(m.group(3))
            return f"{m.group(1)}'@bake:{target}'" if target else m.group(0)

        out[name] = _FROM.sub(swap, text)
    return out


def _rows(report: dict) -> dict[str, dict]:
    """Per object name: the stage whose AO it shows (lightmaps over vertex AO over character AO) and that
    row's held-out RMS."""
    rows: dict[str, dict] = {}
    for stage in ("character_ao", "vertex_ao", "lightmap_ao"):  # later wins
        st = report["stages"].get(stage, {})
        for row in st.get("objects", []) if st.get("status") == "ran" else []:
            for name in row.get("instances", [row["name"]]):
                rows[name] = {"stage": stage, "rms": row.get("representation", {}).get("rms"),
                              "row": row["name"], "seconds": row.get("seconds"), "rays": row.get("rays")}
    return rows


def write(out: Path, report: dict, fields: list[dict], max_error: float = 0.08, three: Path | None = None) -> int:
    """OUT/report/three.js and data.js (module docstring); their bytes. fields: per field instance its
    object-space box (lo, hi) and row-major world transform (16 numbers). BakeError when three is missing."""
    three = npm.find(PACKAGE, VERSION, ENV, "three.js (the report's 3D view)", "$BAKE_THREE", three)
    out = Path(out)
    occ = out / "occluders" / "occluders.glb"
    data = {"level": base64.b64encode((out / "level.glb").read_bytes()).decode(),
            "occluders": base64.b64encode(occ.read_bytes()).decode() if occ.is_file() else None,
            "fields": fields, "rows": _rows(report), "max_error": max_error}
    files = {"three.js": "window.__BAKE_MODULES = " + json.dumps(module_sources(three)) + ";\n",
             "data.js": "window.__BAKE = " + json.dumps(data) + ";\n"}
    for name, text in files.items():
        atomic_write(out / FOLDER / name, text.encode())
    return sum(len(t) for t in files.values())
