"""OUT/report.html as artists open it: the flags and what this run baked at the top, views of the level, the
3D view (`viewer`, files in OUT/report/), the tables, each lightmap page with its charts, and per stage the
error against rays and seconds (`pictures`). One file plus what it links in OUT; no server."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .. import report as report_mod
from ..files import BakeError, atomic_write
from ..preview import composite
from . import pictures as pictures_mod, viewer


def _fields(out: Path) -> list[dict]:
    """Per field instance: its object-space box and row-major object -> world transform (16 numbers)."""
    _, splats, _ = composite.level_scene(out)
    return [{"name": s.field.name, "lo": np.asarray(s.field.lo, float).tolist(),
             "hi": np.asarray(s.field.hi, float).tolist(), "transform": np.asarray(s.transform, float).ravel().tolist()}
            for s in splats]


def write(out: Path, bounds: dict[str, float] | None = None, views: int = 3, seed: int = 0,
          extra: list[tuple[str, bytes]] = (), three: Path | None = None,
          lead: list[tuple[str, bytes]] | None = None) -> dict:
    """Rewrite OUT/report.html from OUT/report.json with pictures and the 3D view. bounds: max_error per
    stage (plots, colours); extra: more pictures (the previewer's field slices); lead: the views to show
    (default: `views` seeded ones, `pictures.level_views`). Returns what it did: seconds, how many views and how they
    were made, the page's and OUT/report's bytes, and why the 3D view is missing (`viewer_missing`) when three.js
    could not be found or installed."""
    start = time.perf_counter()
    out = Path(out)
    rep = json.loads((out / "report.json").read_text())
    lead, method = (lead, "given") if lead is not None else pictures_mod.level_views(out, views, seed)
    pics = pictures_mod.page_pictures(out) + pictures_mod.stage_plots(rep, bounds) + list(extra) \
        + report_mod.study_pictures(out)
    done = {"views": method, "view_count": len(lead)}
    try:
        done["assets_bytes"] = viewer.write(out, rep, _fields(out), max((bounds or {}).values(), default=0.08), three)
        block = viewer.BLOCK + viewer.LOADER
    except BakeError as e:
        done["viewer_missing"] = str(e)
        block = f"<p>3D view left out: {e}</p>"
    page = report_mod.html_bytes(rep, pics, lead, block).encode()
    atomic_write(out / "report.html", page)
    done.update({"page_bytes": len(page), "seconds": time.perf_counter() - start})
    return done
