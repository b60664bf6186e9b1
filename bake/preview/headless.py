"""`bake preview OUT --headless`: frames of a baked level rendered off screen: the AO composite per camera
(PNG screenshots) and the GPU HZB's culling of every object's bounds by the baked occluders, checked
against the frame's own id buffer (false culls) and `bake.hzb` on the same depth (mismatches), with GPU
times per pass. Cameras: given (eye, target) pairs or seeded eye-height views (`bake.views.cameras`)."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .. import gltf, hzb, images, tasks, views
from ..files import BakeError, atomic_write, canonical_json
from . import composite, culling, gl


def cameras(objects: list, count: int, seed: int, given: list[tuple[np.ndarray, np.ndarray]]) -> list[np.ndarray]:
    """View matrices: `look_at` of each given (eye, target), else `count` seeded eye-height views."""
    if given:
        return [hzb.look_at(e, t) for e, t in given]
    verts = np.concatenate([o.vertices for o in objects])
    return views.cameras(tasks.occluder_scene(objects), verts.min(axis=0), verts.max(axis=0), count, seed)


def _occluders(out: Path):
    """The baked occluder mesh (vertices, faces) and its conservative tolerance, or None."""
    meta_path = out / "occluders" / "occluders.json"
    if not meta_path.is_file():
        return None
    meta = json.loads(meta_path.read_text())
    if not meta["chunks"]:
        return None
    doc = gltf.read(out / "occluders" / "occluders.glb")
    prim = doc.json["meshes"][0]["primitives"][0]
    return (gltf.accessor(doc, prim["attributes"]["POSITION"]).astype(np.float64),
            gltf.accessor(doc, prim["indices"]).astype(np.int64).reshape(-1, 3), float(meta["conservative_tolerance"]))


def run(out: Path, size: tuple[int, int] = (640, 360), count: int = 4, seed: int = 0,
        given: list[tuple[np.ndarray, np.ndarray]] = (), screenshots: Path | None = None,
        scale: int = 2, device: int | None = None) -> dict:
    """Render the frames (module docstring); writes `screenshots/view_<k>.png` (the composite AO, 16-bit
    gray) when given. Returns the statistics (per view and totals)."""
    out = Path(out)
    if not (out / "level.glb").is_file():
        raise BakeError(f"{out}: no level.glb (not a baked directory)")
    w, h = size
    if w < 1 or h < 1:
        raise BakeError(f"preview: size must be at least 1x1, got {w}x{h}")
    parts, splats, pages = composite.level_scene(out)
    objects = [p.obj for p in parts]
    if not objects:
        raise BakeError(f"{out}: level.glb has no meshes to preview")
    ctx = gl.context(device)
    try:
        comp = composite.Compositor(ctx, w, h, scale)
        comp.load(parts, splats, pages)
        occ = _occluders(out)
        proj = hzb.perspective(views.FOV, w / h, views.NEAR)
        bounds = np.stack([[o.vertices.min(axis=0), o.vertices.max(axis=0)] for o in objects])
        cull = culling.Culler(ctx, w, h) if occ else None
        occ_mesh = culling.Mesh(ctx, occ[0], occ[1]) if occ else None
        rows = []
        for k, view in enumerate(cameras(objects, count, seed, list(given))):
            start = time.perf_counter()
            frame = comp.render(view, proj)
            row = {"view": k, "composite_ms": (time.perf_counter() - start) * 1e3,
                   "covered": float((frame["id"] > 0).mean()), "mean_ao": float(frame["ao"][frame["id"] > 0].mean())
                   if (frame["id"] > 0).any() else 1.0}
            if cull is not None:
                cull.depth(occ_mesh, view, proj)
                cull.pyramid()
                visible = cull.test(view, proj, bounds, views.NEAR, margin=occ[2])
                seen = np.zeros(len(objects), bool)
                ids = np.unique(frame["id"])
                seen[ids[ids > 0].astype(np.int64) - 1] = True
                reference = hzb.test_aabbs(hzb.build_pyramid(cull.read_depth()), view, proj, bounds, views.NEAR,
                                           margin=occ[2])
                t = cull.timings
                row.update({"culled": int((~visible).sum()), "hidden": int((~seen).sum()),
                            "false_culls": int((seen & ~visible).sum()), "mismatches": int((reference != visible).sum()),
                            "gpu_ms": {"depth": t.depth, "pyramid": t.pyramid, "tests": t.tests}})
            if screenshots is not None:
                atomic_write(Path(screenshots) / f"view_{k}.png", images.png16_bytes(frame["ao"]))
            rows.append(row)
        totals = {"views": len(rows), "objects": len(objects), "fields": len(splats), "renderer": gl.renderer(ctx),
                  "size": [w, h], "scale": scale}
        if cull is not None:
            culled, hidden = sum(r["culled"] for r in rows), sum(r["hidden"] for r in rows)
            totals.update({"false_culls": sum(r["false_culls"] for r in rows),
                           "mismatches": sum(r["mismatches"] for r in rows),
                           "cull_rate": culled / hidden if hidden else 0.0})
        return {"totals": totals, "views": rows}
    finally:
        ctx.release()  # with every object made in it


def write_stats(path: Path, stats: dict) -> None:
    atomic_write(Path(path), canonical_json(stats))
