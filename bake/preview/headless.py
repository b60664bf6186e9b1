"""`bake preview OUT --headless`: frames of a baked level rendered off screen: the AO composite per camera
(PNG screenshots) and the GPU HZB's culling of every object's bounds by the baked occluders, checked
against the frame's own id buffer (false culls) and `bake.visibility.hzb` on the same depth (mismatches), with GPU
times per pass; with a directional light, the shadow casters culled (`bake.visibility.shadows`: the light side
once per light in numpy, each frame's shaft test on the GPU against the camera's pyramid, checked against the
numpy test on the same depth). Cameras: given (eye, target) pairs or seeded eye-height views
(`bake.visibility.views.cameras`)."""
from __future__ import annotations

import hashlib
import time
from pathlib import Path

import numpy as np

from ..raytrace import rays
from ..scene import vertex_normals
from ..visibility import hzb, shadows, views
from ..formats import images
from .. import tasks, validate
from ..files import BakeError, atomic_write, canonical_json
from . import composite
from ..gpu import gl
from ..visibility import culling


def cameras(objects: list, count: int, seed: int, given: list[tuple[np.ndarray, np.ndarray]]) -> list[np.ndarray]:
    """View matrices: `look_at` of each given (eye, target), else `count` seeded eye-height views."""
    if given:
        return [hzb.look_at(e, t) for e, t in given]
    verts = np.concatenate([o.vertices for o in objects])
    return views.cameras(tasks.occluder_scene(objects), verts.min(axis=0), verts.max(axis=0), count, seed)


class Previewer:
    """A baked directory on the GPU: the compositor and the culler for one frame size, reloadable."""

    def __init__(self, out: Path, size: tuple[int, int] = (640, 360), scale: int = 2, device: int | None = None,
                 ctx=None, light: np.ndarray | None = None):
        """ctx: a window's context to draw in (`bake.preview.window`; closed with its window), else a
        headless one on EGL `device` (`gl.context`). light: a directional light's world travel direction
        whose shadow casters are culled each frame."""
        self.out, (self.w, self.h), self.scale = Path(out), size, scale
        if not (self.out / "level.glb").is_file():
            raise BakeError(f"{self.out}: no level.glb (not a baked directory)")
        if self.w < 1 or self.h < 1:
            raise BakeError(f"preview: size must be at least 1x1, got {self.w}x{self.h}")
        self.owned = ctx is None
        self.ctx = gl.context(device) if ctx is None else ctx
        self.ctx.gc_mode = "auto"  # a reload's GL objects go with their Python wrappers
        self.comp = self.cull = None
        self.proj = hzb.perspective(views.FOV, self.w / self.h, views.NEAR)
        self.light_direction = None if light is None else np.asarray(light, np.float64)
        self.light = None

    def load(self) -> None:
        """(Re)read OUT: level, fields, level volume, lightmap pages and occluders (after a re-bake)."""
        parts, self.splats, self.pages = composite.level_scene(self.out)
        self.objects = [p.obj for p in parts]
        if not self.objects:
            raise BakeError(f"{self.out}: level.glb has no meshes to preview")
        self.comp = composite.Compositor(self.ctx, self.w, self.h, self.scale)
        self.volume = composite.level_volume(self.out)
        self.comp.load(parts, self.splats, self.pages, self.volume)
        self.characters = composite.characters(self.out, {o.name: k + 1 for k, o in enumerate(self.objects)})
        self.comp.load_characters(self.characters)
        meta, occ_v, occ_f = validate.read_occluders(self.out)
        self.bounds = np.stack([[o.vertices.min(axis=0), o.vertices.max(axis=0)] for o in self.objects])
        self.cull = culling.Culler(self.ctx, self.w, self.h) if occ_v is not None else None
        self.occ_mesh = culling.Mesh(self.ctx, occ_v, occ_f) if occ_v is not None else None
        self.margin = float(meta["conservative_tolerance"]) if occ_v is not None else 0.0
        if self.light_direction is not None and occ_v is not None:
            occ_scene = rays.build_scene([(occ_v, occ_f, vertex_normals(occ_v, occ_f))])
            level_box = np.stack([self.bounds[:, 0].min(axis=0), self.bounds[:, 1].max(axis=0)])
            self.light = shadows.build(occ_scene, self.light_direction, level_box)
            self.lit, self.shafts = shadows.shafts(self.light, self.bounds, self.margin)

    def casters(self, view: np.ndarray) -> np.ndarray:
        """The shadow casters (objects) drawn for the light from `view`, on the GPU against the pyramid
        the culler holds (the camera's, built for this view)."""
        return self.lit & self.cull.test(view @ self.light.to_world, self.proj, self.shafts, views.NEAR,
                                         margin=self.margin)

    def frames(self, views_: list[np.ndarray], screenshots: Path | None = None) -> dict:
        """Render every view (module docstring); `screenshots/view_<k>.png` (16-bit gray composite AO) when
        given. Returns the statistics (per view and totals)."""
        rows = []
        for k, view in enumerate(views_):
            start = time.perf_counter()
            frame = self.comp.render(view, self.proj)
            covered = frame["id"] > 0
            row = {"view": k, "composite_ms": (time.perf_counter() - start) * 1e3, "covered": float(covered.mean()),
                   "mean_ao": float(frame["ao"][covered].mean()) if covered.any() else 1.0}
            if self.cull is not None:
                row.update(self._cull(view, frame["id"]))
            if screenshots is not None:
                atomic_write(Path(screenshots) / f"view_{k}.png", images.png16_bytes(frame["ao"]))
            rows.append(row)
        totals = {"views": len(rows), "objects": len(self.objects), "fields": len(self.splats),
                  "renderer": gl.renderer(self.ctx), "size": [self.w, self.h], "scale": self.scale}
        if self.cull is not None:
            culled, hidden = sum(r["culled"] for r in rows), sum(r["hidden"] for r in rows)
            totals.update({"false_culls": sum(r["false_culls"] for r in rows),
                           "mismatches": sum(r["mismatches"] for r in rows),
                           "cull_rate": culled / hidden if hidden else 0.0})
        if self.light is not None:
            totals.update({"casters_culled": sum(r["casters_culled"] for r in rows) / max(len(rows), 1) / len(self.objects),
                           "shadow_mismatches": sum(r["shadow_mismatches"] for r in rows)})
        return {"totals": totals, "views": rows}

    def _cull(self, view: np.ndarray, ids: np.ndarray) -> dict:
        """The GPU HZB of every object's bounds against the occluders; false culls against the frame's ids,
        mismatches against `bake.visibility.hzb` on the same depth."""
        visible, reference = self.cull.judge(self.occ_mesh, view, self.proj, self.bounds, views.NEAR, self.margin)
        seen = culling.seen(ids, len(self.objects))
        row = {"culled": int((~visible).sum()), "hidden": int((~seen).sum()),
               "false_culls": int((seen & ~visible).sum()), "mismatches": int((reference != visible).sum()),
               "gpu_ms": self.cull.timings.culling()}
        if self.light is not None:
            drawn = self.casters(view)
            row["shadow_test_ms"] = self.cull.timings.tests
            cpu = shadows.drawn(hzb.build_pyramid(self.cull.read_depth()), view, self.proj, views.NEAR, self.light,
                                self.lit, self.shafts, self.margin)
            row.update({"casters_culled": int((~drawn).sum()), "shadow_mismatches": int((cpu != drawn).sum())})
        return row

    def close(self) -> None:
        # Wrappers collected after this must not release their GL names: in another context made since
        # (a later preview, a test's), the same names are that context's objects.
        self.ctx.gc_mode = None
        if self.owned:
            self.ctx.release()  # with every object made in it


def run(out: Path, size: tuple[int, int] = (640, 360), count: int = 4, seed: int = 0,
        given: list[tuple[np.ndarray, np.ndarray]] = (), screenshots: Path | None = None,
        scale: int = 2, device: int | None = None, light: np.ndarray | None = None) -> dict:
    """Render the frames of OUT once (`Previewer`). Returns the statistics."""
    preview = Previewer(out, size, scale, device, light=light)
    try:
        preview.load()
        return preview.frames(cameras(preview.objects, count, seed, list(given)), screenshots)
    finally:
        preview.close()


def _gray(values: np.ndarray, most: int = 512) -> bytes:
    """An 8-bit gray PNG of values in [0, 1] (h, w), every k-th pixel so its longer side is at most `most`."""
    step = max(1, -(-max(values.shape) // most))
    v = np.clip(np.nan_to_num(values[::step, ::step], nan=1.0), 0.0, 1.0)
    return images.png_rgb_bytes(np.repeat((v * 255).round().astype(np.uint8)[..., None], 3, axis=2))


def view_pictures(preview: "Previewer", views_: list[np.ndarray]) -> list[tuple[str, bytes]]:
    """The composite AO of each view, as report pictures."""
    return [(f"view {k}: composite AO", _gray(preview.comp.render(v, preview.proj)["ao"])) for k, v in enumerate(views_)]


def field_pictures(preview: "Previewer", fields: int = 4) -> list[tuple[str, bytes]]:
    """For up to `fields` fields (one per distinct field) the slice of nodes at their object's base (the
    floor it stands on), evaluated for an upward normal (object frame), 0.25 m wide pixels at most 8 x
    enlarged: the report's pictures of what the fields hold (`bake preview --report`)."""
    out = []
    distinct = {}
    for s in preview.splats:  # instances share their values: one picture per field
        distinct.setdefault(hashlib.sha256(s.field.values.tobytes()).hexdigest(), s.field)
    for f in list(distinct.values())[:fields]:
        ny = f.values.shape[1]
        base = f.lo[1] + f.distance  # the box is the object's grown by D on every side
        row = int(np.clip(round((base - f.lo[1]) / (f.hi[1] - f.lo[1]) * (ny - 1)), 0, ny - 1))
        a = f.values[:, row].astype(np.float64)  # (nz, nx, 4)
        ao = np.clip(a[..., 3] + (2.0 / np.sqrt(3.0)) * a[..., 1], 0.0, 1.0)
        zoom = max(1, min(8, 256 // max(ao.shape)))
        out.append((f"field {f.name}: nodes at its base, upward normal", _gray(np.kron(ao, np.ones((zoom, zoom))))))
    return out


def write_stats(path: Path, stats: dict) -> None:
    atomic_write(Path(path), canonical_json(stats))
