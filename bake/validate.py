"""`bake validate OUT`: CI's check of a baked directory. Messages have a severity like the Khronos
validator's (error, warning, info); any error fails.

1. Files: every file the manifest lists is present with its SHA-256 (else "missing" / "modified").
2. Inputs: each input the manifest names still has its hash (else the bake is "stale").
3. glTF: every .glb written passes the Khronos glTF-Validator with 0 errors.
4. Visibility: from M seeded cameras at eye height over the level's ground (`views.cameras`), the occluder mesh's
   depth and the visual scene's object-ID buffer are rendered with Embree (one ray per pixel centre,
   `bake.visibility.hzb.render`); every object's world bounds are tested against the occluder depth pyramid
   (`bake.visibility.hzb.test_aabbs`, margin = the occluders' conservative tolerance). An object culled while it has
   a visible pixel is a false cull (error); the cull rate is culled / truly hidden; the power is culled /
   culled when the occluder sources' own visual mesh is the occluder (useful, not only safe; `min_power`
   makes a lower one an error). With `--gpu` the same check runs on the GPU (`bake.visibility.culling`:
   rasterized depth and object ids, the pyramid and box tests in compute shaders), and each view's GPU
   decisions must equal `bake.visibility.hzb.test_aabbs` on the GPU's own depth buffer (else GPU_MISMATCH, an error).
5. Shadows (`--shadows`): for each directional light, every object as a shadow caster is culled or drawn
   per camera (`bake.visibility.shadows`: the occluders' light-space HZB, the shafts clamped to it, tested
   against the camera's occluder HZB). The exact check: per visible pixel of the visual scene, a ray from
   the light to it through the visual scene; a pixel something shades but no drawn caster does is lit
   wrongly, and the culled casters on its ray are false shadow culls (error). Figures: casters culled
   (share), milliseconds per frame of the numpy reference.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .formats import gltf, gltf_validator
from .visibility import hzb, shadows
from .raytrace import rays
from . import tasks
from .visibility.views import FOV, NEAR, cameras
from .files import BakeError, sha256_file
from .scene import load_level, vertex_normals

SIZE = (256, 128)


@dataclass
class Report:
    """Messages (severity, code, message) and figures."""

    messages: list[dict] = field(default_factory=list)
    figures: dict = field(default_factory=dict)

    def add(self, severity: str, code: str, message: str) -> None:
        self.messages.append({"severity": severity, "code": code, "message": message})

    @property
    def errors(self) -> int:
        return sum(m["severity"] == "error" for m in self.messages)

    def as_dict(self) -> dict:
        return {"errors": self.errors, "warnings": sum(m["severity"] == "warning" for m in self.messages),
                "messages": self.messages, "figures": self.figures}


def check_files(out: Path, manifest: dict, rep: Report) -> None:
    for rel, sha in sorted(manifest.get("files", {}).items()):
        path = out / rel
        if not path.is_file():
            rep.add("error", "FILE_MISSING", f"{rel}: listed in the manifest but missing")
        elif sha256_file(path) != sha:
            rep.add("error", "FILE_MODIFIED", f"{rel}: its content differs from the manifest's hash (edited after the bake)")
    for inp in manifest.get("inputs", []):
        path = Path(inp["path"])
        if not path.is_file():
            rep.add("warning", "INPUT_MISSING", f"{inp['name']}: the input level is not at {path}; cannot tell if stale")
        elif _level_hash(path) != inp["sha256"]:
            rep.add("error", "STALE", f"{inp['name']}: the input changed since the bake; re-bake")


def _level_hash(path: Path) -> str:
    """The level's input hash as the bake computes it (file bytes plus external buffers)."""
    try:
        return load_level(path).input_hash
    except BakeError:
        return ""


def check_gltf(out: Path, manifest: dict, rep: Report, validator: Path | None = None) -> None:
    """Every glTF the manifest lists through the Khronos validator (`gltf_validator.find` locates it)."""
    files = [rel for rel in sorted(manifest.get("files", {}))
             if rel.endswith((".glb", ".gltf")) and (out / rel).is_file()]
    for rel, report in zip(files, gltf_validator.validate_many([out / rel for rel in files], validator)):
        issues = report["issues"]
        if issues["numErrors"]:
            first = next((m for m in issues["messages"] if m["severity"] == 0), {})
            rep.add("error", "GLTF_INVALID", f"{rel}: {issues['numErrors']} glTF-Validator error(s), first: "
                    f"{first.get('code', '?')} {first.get('message', '')}")
        elif issues["numWarnings"]:
            rep.add("info", "GLTF_WARNINGS", f"{rel}: {issues['numWarnings']} glTF-Validator warning(s)")


def _embree_frames(occ: tuple, objs: list, sources: list, views: list, proj: np.ndarray, bounds: np.ndarray,
                   margin: float, rep: Report, visual: rays.RayScene):
    """Per view (seen, visible, reference visible): Embree renders (one ray per pixel centre) of the
    occluders, the visual scene `visual` and the sources, and the numpy HZB (`bake.visibility.hzb`)."""
    w, h = SIZE
    occ_scene = rays.build_scene([(occ[0], occ[1], vertex_normals(*occ))])
    source_scene = tasks.occluder_scene(sources)
    face_start = np.cumsum([0] + [len(o.faces) for o in objs])
    for view in views:
        depth, _ = hzb.render(occ_scene, view, proj, w, h, NEAR)
        _, prim_ids = hzb.render(visual, view, proj, w, h, NEAR)
        reference = hzb.test_aabbs(hzb.build_pyramid(hzb.render(source_scene, view, proj, w, h, NEAR)[0]), view,
                                   proj, bounds, NEAR, margin=margin)
        seen = np.zeros(len(objs), bool)
        hit = prim_ids[prim_ids >= 0]
        seen[np.unique(np.searchsorted(face_start, hit, side="right") - 1)] = True
        visible = hzb.test_aabbs(hzb.build_pyramid(depth), view, proj, bounds, NEAR, margin=margin)
        yield seen, visible, reference


def _gpu_frames(occ: tuple, objs: list, sources: list, views: list, proj: np.ndarray, bounds: np.ndarray,
                margin: float, rep: Report, visual: rays.RayScene):
    """Per view (seen, visible, reference visible) on the GPU (`bake.visibility.culling`): rasterized occluder
    depth, the compute pyramid and box tests, the visual scene's id buffer; each view's GPU decisions are
    also checked against `bake.visibility.hzb.test_aabbs` on the same depth buffer (a difference is an error).
    `visual` (the Embree scene of the level) is not needed here: the GPU draws the objects themselves."""
    from .visibility import culling
    from .gpu import gl

    w, h = SIZE
    ctx = gl.context()
    try:
        cull = culling.Culler(ctx, w, h)
        occ_mesh = culling.Mesh(ctx, *occ)
        visual_mesh = culling.objects_mesh(ctx, objs)
        source_mesh = culling.objects_mesh(ctx, sources)
        totals = {"depth": 0.0, "pyramid": 0.0, "tests": 0.0, "ids": 0.0}
        mismatches = 0
        for k, view in enumerate(views):
            cull.depth(source_mesh, view, proj)
            cull.pyramid()
            reference = cull.test(view, proj, bounds, NEAR, margin=margin)
            visible, cpu = cull.judge(occ_mesh, view, proj, bounds, NEAR, margin)
            differ = np.flatnonzero(cpu != visible)
            for b in differ:
                rep.add("error", "GPU_MISMATCH", f"{objs[b].name}: camera {k}: the GPU test says "
                        f"{'visible' if visible[b] else 'culled'}, bake.visibility.hzb on the same depth the opposite")
            mismatches += len(differ)
            seen = culling.seen(cull.ids(visual_mesh, view, proj), len(objs))
            for name in totals:  # after the id pass: its time is this view's
                totals[name] += getattr(cull.timings, name)
            yield seen, visible, reference
        rep.figures.update({"gpu": gl.renderer(ctx), "gpu_mismatches": mismatches,
                            **{f"gpu_ms_{name}": t / max(len(views), 1) for name, t in totals.items()}})
    finally:
        ctx.release()  # with every object made in it


def read_occluders(out: Path) -> tuple[dict | None, np.ndarray | None, np.ndarray | None]:
    """OUT's occluders: (occluders.json, vertices (n, 3) float64, faces (m, 3)); (None, None, None) when none
    were baked, (meta, None, None) when the set is empty."""
    meta_path = Path(out) / "occluders" / "occluders.json"
    if not meta_path.is_file():
        return None, None, None
    meta = json.loads(meta_path.read_text())
    if not meta["chunks"]:
        return meta, None, None
    doc = gltf.read(Path(out) / "occluders" / "occluders.glb")
    prim = doc.json["meshes"][0]["primitives"][0]
    return (meta, gltf.accessor(doc, prim["attributes"]["POSITION"]).astype(np.float64),
            gltf.accessor(doc, prim["indices"]).astype(np.int64).reshape(-1, 3))


def check_visibility(out: Path, level_path: Path, rep: Report, count: int, seed: int, gpu: bool = False) -> None:
    meta, ov, of = read_occluders(out)
    if meta is None:
        rep.add("info", "NO_OCCLUDERS", "no occluders were baked: visibility not checked")
        return
    if ov is None:
        rep.add("info", "NO_OCCLUDERS", f"the occluder set is empty ({meta.get('empty')}): visibility not checked")
        return
    level = load_level(level_path)
    objs = level.objects
    bounds = np.stack([[o.vertices.min(axis=0), o.vertices.max(axis=0)] for o in objs])
    lo, hi = bounds[:, 0].min(axis=0), bounds[:, 1].max(axis=0)
    visual = tasks.occluder_scene(objs)
    views = cameras(visual, lo, hi, count, seed)
    if len(views) < count:
        rep.add("warning", "FEW_CAMERAS", f"only {len(views)} of {count} camera positions found over the ground")
    w, h = SIZE
    proj = hzb.perspective(FOV, w / h, NEAR)
    sources = [o for o in objs if o.name in set(meta["sources"])]
    false_culls, culled_total, hidden_total, ahead_culled, ahead_hidden, source_culled = 0, 0, 0, 0, 0, 0
    margin = float(meta["conservative_tolerance"])
    frames = (_gpu_frames if gpu else _embree_frames)((ov, of), objs, sources, views, proj, bounds, margin, rep,
                                                      visual)
    for k, (seen, visible, reference) in enumerate(frames):  # to its end: the GPU's figures come last
        view = views[k]
        # The reference: the occluder sources' own visual mesh as the occluder (what the HZB could cull).
        source_culled += int((~reference).sum())
        bad = np.flatnonzero(seen & ~visible)
        for b in bad:
            rep.add("error", "FALSE_CULL", f"{objs[b].name}: culled from camera {k} but it has a visible pixel")
        false_culls += len(bad)
        culled_total += int((~visible).sum())
        hidden_total += int((~seen).sum())
        # Boxes wholly behind the camera count as visible (the HZB test never culls behind the near plane):
        # the rate among the others says what the occluders do.
        ahead = hzb.depth_range(view, bounds)[1] > NEAR
        ahead_culled += int((~visible & ahead).sum())
        ahead_hidden += int((~seen & ahead).sum())
    rep.figures.update({"cameras": len(views), "objects": len(objs), "false_culls": false_culls,
                        "culled": culled_total, "truly_hidden": hidden_total,
                        "cull_rate": culled_total / hidden_total if hidden_total else 0.0,
                        "cull_rate_ahead": ahead_culled / ahead_hidden if ahead_hidden else 0.0,
                        "source_culled": source_culled,
                        "power": culled_total / source_culled if source_culled else 1.0,
                        "occluder_triangles": meta["triangles_after"],
                        "visual_triangles": int(sum(len(o.faces) for o in objs)),
                        "chunks": meta["chunks"], "chunk_triangles": meta["chunk_triangles"]})


def check_shadows(out: Path, level_path: Path, rep: Report, count: int, seed: int,
                  lights: list[np.ndarray]) -> None:
    """Shadow-caster culling from `count` seeded cameras x `lights` (world travel directions), with its
    exact check (module docstring, 5)."""
    import time

    meta, ov, of = read_occluders(out)
    if ov is None:
        rep.add("info", "NO_OCCLUDERS", "no occluders: shadow casters not checked")
        return
    objs = load_level(level_path).objects
    bounds = np.stack([[o.vertices.min(axis=0), o.vertices.max(axis=0)] for o in objs])
    level_box = np.stack([bounds[:, 0].min(axis=0), bounds[:, 1].max(axis=0)])
    visual = tasks.occluder_scene(objs)
    face_object = np.repeat(np.arange(len(objs)), [len(o.faces) for o in objs])
    occ_scene = rays.build_scene([(ov, of, vertex_normals(ov, of))])
    views = cameras(visual, level_box[0], level_box[1], count, seed)
    w, h = SIZE
    proj = hzb.perspective(FOV, w / h, NEAR)
    margin = float(meta["conservative_tolerance"])
    reach = 2.0 * float(np.linalg.norm(level_box[1] - level_box[0])) + 1.0
    built = [shadows.build(occ_scene, d, level_box) for d in lights]
    cast = [shadows.shafts(light, bounds, margin) for light in built]
    drawn_total, false_culls, seconds = 0, 0, 0.0
    for k, view in enumerate(views):
        pyramid = hzb.build_pyramid(hzb.render(occ_scene, view, proj, w, h, NEAR)[0])
        origins, dirs, _ = hzb.pixel_rays(view, proj, w, h)
        t, prim = visual.engine.intersect(visual.to_local(origins), dirs.astype(np.float32), rays.MISS)
        points = (origins + dirs * t[:, None].astype(np.float64))[prim >= 0]
        for j, (light, (lit, shaft)) in enumerate(zip(built, cast)):
            start = time.perf_counter()
            drawn = shadows.drawn(pyramid, view, proj, NEAR, light, lit, shaft, margin)
            seconds += time.perf_counter() - start
            bad = np.flatnonzero(shadows.falsely_culled(visual, face_object, points, light.direction, drawn, reach))
            for b in bad:
                rep.add("error", "FALSE_SHADOW_CULL", f"{objs[b].name}: culled as a shadow caster from camera {k}, "
                        f"light {j}, but it shades a visible pixel")
            false_culls += len(bad)
            drawn_total += int(drawn.sum())
    frames = len(views) * len(built)
    rep.figures.update({"shadow_lights": len(built), "shadow_frames": frames, "shadow_casters": len(objs),
                        "shadow_false_culls": false_culls,
                        "shadow_culled": 1.0 - drawn_total / (frames * len(objs)) if frames else 0.0,
                        "shadow_lit": float(np.mean([lit.mean() for lit, _ in cast])) if cast else 0.0,
                        "shadow_ms_per_frame": 1000.0 * seconds / frames if frames else 0.0})


def check_flags(manifest: dict, rep: Report, strict: bool) -> None:
    """Each stage's flags (`bake.stage.Stage.flags`: errors above their bound, lowered
    densities): warnings, or errors when `strict`."""
    for name, stage in manifest.get("stages", {}).items():
        for flag in stage.get("flags", []):
            rep.add("error" if strict else "warning", "FLAGGED", f"{name}: {flag}")


def validate(out: Path, count: int = 64, seed: int = 0, min_power: float | None = None, gpu: bool = False,
             validator: Path | None = None, strict: bool = False, lights: list | None = None) -> Report:
    """Check a baked directory (module docstring). Raises BakeError when it has no manifest. min_power: an
    occluder power (culls against the sources' own visual mesh as occluder) below it is an error. gpu: the
    visibility check on the GPU (`bake.visibility.culling`: rasterized depth and ids, compute pyramid and
    tests, each view's decisions checked against `bake.visibility.hzb` on the same depth). validator: the Khronos
    validator's package folder (default: `gltf_validator.find`). strict: the bake's flags are errors.
    lights: directional lights' world travel directions for the shadow-caster check (None: not run)."""
    out = Path(out)
    path = out / "manifest.json"
    if not path.is_file():
        raise BakeError(f"{out}: no manifest.json (not a baked directory)")
    manifest = json.loads(path.read_text())
    rep = Report()
    check_files(out, manifest, rep)
    check_flags(manifest, rep, strict)
    check_gltf(out, manifest, rep, validator)
    inputs = [Path(i["path"]) for i in manifest.get("inputs", []) if Path(i["path"]).is_file()]
    if inputs and not any(m["code"] == "STALE" for m in rep.messages):
        check_visibility(out, inputs[0], rep, count, seed, gpu)
        if lights:
            check_shadows(out, inputs[0], rep, count, seed, [np.asarray(d, np.float64) for d in lights])
    if min_power is not None and rep.figures.get("power", 1.0) < min_power:
        rep.add("error", "POWER_LOW", f"occluders cull {rep.figures['power']:.2f} of what their sources cull "
                                      f"(min_power {min_power:g})")
    return rep
