"""Rendered error against time, ours and Blender's Cycles, for lightmaps and vertex AO (issue 30's measure).

The rendered error of a bake is the RMS, over random area-weighted points of the receivers' surfaces, of
what a renderer shows there minus AO traced independently at that point. What a renderer shows is the
lightmap read bilinearly at the point's lightmap UV on its page, or the vertex values interpolated. The
trace uses REFERENCE_RAYS rays against the structural objects, and its noise is taken out in quadrature.
Points the trace finds inside other geometry are left out, and so are points on faces lying flat on
another surface (a wall's bottom on the floor) and points under a piece standing on their surface (every
probe ray meets a back face, open shells too: `bake.ao.estimator.under_pieces`): nobody sees them.

Both sides bake the same structural-only copy of the level (`vs_blender.structural_copy`) with the same
quantity: binary occlusion within --distance, cosine weighted (our falloff 0), 2 threads each. Blender
bakes OUR level.glb (`vs_blender_cycles.py`), so it has our UV layout, our vertices and our normals
(Cycles' AO follows the shading normals, our imported ones). Its margin is written (`--blender-margin`
texels, extended, as an artist bakes); a bilinear tap Blender never wrote reads 0, and the share of
points that touch one is printed. Both sides are read at the same surface points.

Time is our stage's wall seconds from the report (charts, raster, rays, fill, seams: everything) and
Blender's `bpy.ops.object.bake` seconds. Curves are measured at --our-samples and --blender-samples.

The ratio is read at Blender's rendered error at each of its sample counts: Blender's time over that of
our fastest bake at or below that error (any sample count, any density of --our-densities, any
points_per_vertex of --our-fit-points: the representation is ours to choose); '>=' where that is our
cheapest bake. Our own reported representation error and its 95% bound are printed beside the measured
one, so the report is seen not to claim less than a user sees. The plot is error against seconds per
level and kind (--plot).

Usage: PYTHONPATH=. python benchmarks/rendered_error.py [LEVEL ...] [--kinds lightmap vertex]
       [--our-samples 16 32 64 128 256] [--our-densities 2 3] [--our-fit-points 1 2]
       [--blender-samples 16 64 256] [--points 8000] [--plot PNG] [--reuse]
       PYTHONPATH=. python benchmarks/rendered_error.py [LEVEL ...] --defaults [--points 8000]

With --defaults, our bake at the configuration's defaults alone (every stage, no overrides), measured as a
viewer sees it: a face shows its lightmap where it has one, else its vertex values; each against AO traced
with its stage's quantity and occluders (structural objects: the structural ones; any other: itself).
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

import vs_blender as vb
from bake import config, pipeline, tasks as tasks_mod
from bake.ao import estimator, sampling
from bake.formats import images
from bake.raytrace import rays
from bake.preview.composite import level_scene
from bake.registry import STAGES
from bake.scene import load_level
from bake.stage import error_figures

#: Rays of the independent trace at each surface point.
REFERENCE_RAYS = 4096


def surface_points(out: Path, kind: str, count: int, seed: int, shown: bool = False) -> dict:
    """Random area-weighted points on the receivers of our baked OUT (lightmapped faces, or faces whose
    vertices carry `_AO`; with `shown`, only those a renderer shows the vertex values of: not lightmapped):
    world points, unit shading normals, the index of each point's object in `level_scene`'s parts, and
    what reads a value there: per point its lightmap page and texel coordinates, or its 3 vertices
    (global ids) and barycentric weights."""
    parts, _, pages = level_scene(out)
    rng = np.random.default_rng(seed)
    tri = []
    offset = 0
    for k, part in enumerate(parts):
        obj = part.obj
        if kind == "lightmap":
            faces = [(np.arange(start, start + n), page) for start, n, page in part.maps]
        else:
            has = np.zeros(len(obj.vertices), bool)
            for p in obj.primitives:
                has[p.start:p.start + p.count] = True
            keep = has[obj.faces].all(axis=1)
            for start, n, _ in part.maps if shown else ():
                keep[start:start + n] = False
            faces = [(np.flatnonzero(keep), -1)]
        for ids, page in faces:
            tri.append((obj.vertices[obj.faces[ids]], obj.normals[obj.faces[ids]], part.uv[obj.faces[ids]],
                        obj.faces[ids] + offset, np.full(len(ids), page), np.full(len(ids), k)))
        offset += len(obj.vertices)
    v, n, uv, fv, page, owner = (np.concatenate([t[i] for t in tri]) for i in range(6))
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    pick = rng.choice(len(v), count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)  # uniform in the triangle
    pts = np.einsum("pk,pkx->px", w, v[pick])
    nrm = np.einsum("pk,pkx->px", w, n[pick])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    out_ = {"points": pts, "normals": nrm, "weights": w, "vertices": fv[pick], "page": page[pick], "part": owner[pick],
            "triangles": v[pick], "triangle_normals": n[pick],
            "all_vertices": np.concatenate([p.obj.vertices for p in parts]),
            "all_normals": np.concatenate([p.obj.normals for p in parts])}
    if kind == "lightmap":
        # glTF UVs (origin top left) to texel coordinates of the page: bilinear reads at texel centres.
        uvp = np.einsum("pk,pkx->px", w, uv[pick])
        sizes = np.array([pages[k].shape[::-1] for k in page[pick]], float)
        out_["texel"] = uvp * sizes - 0.5
    return out_


def read_lightmap(pts: dict, page_images: dict[int, np.ndarray]) -> tuple[np.ndarray, float]:
    """Bilinear reads of each point on its page; pixels below 0 (never written) read 0. (values, share of
    points with a tap on such a pixel)."""
    values, touched = np.zeros(len(pts["page"])), np.zeros(len(pts["page"]), bool)
    for k, image in page_images.items():
        at = pts["page"] == k
        xy = pts["texel"][at]
        x0 = np.clip(np.floor(xy).astype(int), 0, np.array(image.shape[::-1]) - 2)
        taps = [image[x0[:, 1] + dy, x0[:, 0] + dx] for dy in (0, 1) for dx in (0, 1)]
        touched[at] = np.any(np.stack(taps) < 0, axis=0)
        values[at] = images.bilinear(np.maximum(image, 0.0), xy + 0.5)
    return values, float(touched.mean())


def read_vertices(pts: dict, vertex_values: np.ndarray) -> np.ndarray:
    """The vertex values interpolated at each point (barycentric)."""
    return np.einsum("pk,pk->p", pts["weights"], vertex_values[pts["vertices"]])


def reference(level: Path, cfg: config.Config, pts: dict, distance: float, jobs: int, falloff: float = 0.0,
              occluders: list | None = None) -> estimator.Estimate:
    """AO within `distance` (w = (1 - t/D)^falloff; 0: binary) at the points against `occluders` (scene
    objects; None: the level's structural objects), REFERENCE_RAYS; points on faces lying on another
    surface (`rays.covered_faces`: a wall's bottom on the floor, which nobody sees) count as inside
    geometry, like points the trace finds inside."""
    if occluders is None:
        occluders = [o for o in load_level(level, cfg.tags).objects if "structural" in o.tags]
    scene = tasks_mod.occluder_scene(occluders)
    est = estimator.estimate(scene, pts["points"], pts["normals"], sampling.object_key(7, "rendered"),
                             estimator.RaySettings(samples=REFERENCE_RAYS, distance=distance, falloff=falloff),
                             jobs=jobs)
    k = len(pts["points"])
    covered = rays.covered_faces(scene, pts["triangles"].reshape(-1, 3), np.arange(3 * k).reshape(k, 3),
                                 pts["triangle_normals"].reshape(-1, 3))
    # Under a piece standing on the surface, by the stages' own rule: nobody sees it, open shells included.
    est.inside = est.inside | covered | estimator.under_pieces(scene, pts["points"], pts["normals"])[0]
    return est


def our_vertex_values(out: Path) -> np.ndarray:
    """Our `_AO` per vertex of level.glb, in `level_scene`'s vertex order (1 where none)."""
    parts, _, _ = level_scene(out)
    return np.concatenate([p.ao for p in parts])


def blender_vertex_values(pts: dict, table: np.ndarray) -> np.ndarray:
    """Blender's vertex AO (rows: position, normal, AO) on our vertices (`surface_points`' level), matched
    by position and normal."""
    pos, nrm = pts["all_vertices"], pts["all_normals"]
    keys = np.column_stack([table[:, :3], vb.NORMAL_WEIGHT * table[:, 3:6]])
    dist, idx = cKDTree(keys).query(np.column_stack([pos, vb.NORMAL_WEIGHT * nrm]))
    values = table[idx, 6]
    values[dist > vb.MATCH_TOLERANCE] = np.nan
    return values


def figures(got: np.ndarray, truth: estimator.Estimate) -> dict:
    """The rendered error figures over the points outside geometry that have a value."""
    ok = ~truth.inside & np.isfinite(got)
    return error_figures(got[ok] - truth.ao[ok], truth.se[ok])


def ratio(ours: list[tuple[float, float]], error: float, seconds: float) -> str:
    """Blender's `seconds` over the time of our fastest bake (seconds, error) at or below rendered `error`;
    '>=' when that is our cheapest bake of all (a cheaper one might reach it too)."""
    good = [t for t, e in ours if e <= error]
    if not good:
        return "(ours never that low)"
    return f"{'>= ' if min(good) == min(t for t, _ in ours) else ''}{seconds / min(good):.1f}"


def run(level: Path, kind: str, args, plot: dict) -> None:
    """Both sides' curves for one level and kind, printed; the points added to `plot`."""
    work = args.work / level.stem
    work.mkdir(parents=True, exist_ok=True)
    cfg = config.load(args.config, set(STAGES))
    copy = vb.structural_copy(level, cfg, work / "structural.glb")
    method = "least_squares" if kind == "vertex" else None
    ours, first = [], None
    # Our curve: the sample counts at the default density, then (lightmaps) the cheapest count at each
    # other density asked: the representation is ours to choose, Blender's side keeps the default layout.
    # Vertex AO: the cheapest count at each other points_per_vertex asked (the least-squares fit's points:
    # the same vertices, fewer rays).
    runs = [(samples, None) for samples in args.our_samples]
    runs += [(min(args.our_samples), d) for d in (args.our_densities if kind == "lightmap" else args.our_fit_points)]
    for samples, density in runs:
        out = work / (f"ours_{kind}_s{samples}" + (f"_d{density:g}" if density else ""))
        sets = vb.stage_overrides(kind, method, samples, 1, args.distance)
        if density:
            sets.append(f"lightmap_ao.texels_per_unit={density}" if kind == "lightmap"
                        else f"vertex_ao.points_per_vertex={density}")
        rep, _, _ = vb.bake_ours(copy, out, args.config, sets, args.jobs, args.reuse)
        stage = rep["stages"]["lightmap_ao" if kind == "lightmap" else "vertex_ao"]
        rep_fig = stage["totals"]["representation"]
        label = f"{samples:4d}" + ((f" at {density:g} texels/unit" if kind == "lightmap" else
                                    f" at {density:g} fit points per vertex") if density else "")
        ours.append((out, label, stage["totals"]["seconds"], (rep_fig["rms"], rep_fig.get("rms_bound", math.nan))))
        first = first or out
    pts = surface_points(first, kind, args.points, 3)
    truth = reference(copy, cfg, pts, args.distance, args.jobs)
    print(f"{level.stem} {kind}: {len(pts['points'])} points, {int((~truth.inside).sum())} outside geometry, "
          f"reference mean SE {truth.se[~truth.inside].mean():.4f}")
    curve = []
    for k, (out, samples, seconds, reported) in enumerate(ours):
        at, true = pts, truth
        if k >= len(args.our_samples) and kind == "lightmap":  # another layout: its own points, drawn alike
            at = surface_points(out, kind, args.points, 3)
            true = reference(copy, cfg, at, args.distance, args.jobs)
        got = read_lightmap(at, {k: p for k, (p, _) in vb.read_pages(out).items()})[0] if kind == "lightmap" \
            else read_vertices(at, our_vertex_values(out))
        f = figures(got, true)
        curve.append((seconds, f["rms"]))
        print(f"  ours    samples {samples}: {seconds:7.2f} s, rendered error {f['rms']:.4f} (raw {f['rms_raw']:.4f}), "
              f"reported representation {reported[0]:.4f} (95% bound {reported[1]:.4f})")
    pages = {k: p.shape for k, (p, _) in vb.read_pages(first).items()}
    runs, _ = vb.blender_runs(kind, first / "level.glb", work, args, {k: (s[1], s[0]) for k, s in pages.items()})
    blender, last = [], None
    for r in runs:
        if kind == "lightmap":
            got, unwritten = read_lightmap(pts, r.values)
        else:
            got, unwritten = read_vertices(pts, blender_vertex_values(pts, r.values[0])), 0.0
        f = figures(got, truth)
        blender.append((r.seconds, f["rms"]))
        last = got
        print(f"  blender samples {r.samples:4d}: {r.seconds:7.2f} s, rendered error {f['rms']:.4f} (raw {f['rms_raw']:.4f}), "
              f"unwritten taps {unwritten:.1%}; time ratio at this error: {ratio(curve, f['rms'], r.seconds)}")
    # Where the two sides' largest bakes differ by more than vb.OUTLIER, they treat the geometry
    # differently (Cycles hits a coplanar neighbour or the surface a face stands on at t = 0: AO 0).
    # Apart, for the reader: the rendered error above counts them, as a viewer sees them.
    largest = ours[len(args.our_samples) - 1][0]  # the most samples at the default density
    ours_last = read_lightmap(pts, {k: p for k, (p, _) in vb.read_pages(largest).items()})[0] \
        if kind == "lightmap" else read_vertices(pts, our_vertex_values(largest))
    agree = np.abs(last - ours_last) <= vb.OUTLIER
    fo, fb = figures(np.where(agree, ours_last, np.nan), truth), figures(np.where(agree, last, np.nan), truth)
    print(f"  where the largest bakes agree within {vb.OUTLIER} ({agree[~truth.inside].mean():.1%} of the points): "
          f"ours {fo['rms']:.4f}, Blender {fb['rms']:.4f}; the others: Blender reads "
          f"{np.nanmean(np.where(~agree & ~truth.inside, last, np.nan)):.3f} where the trace reads "
          f"{np.nanmean(np.where(~agree & ~truth.inside, truth.ao, np.nan)):.3f}")
    plot[f"{level.stem} {kind}"] = (curve, blender)


def at_defaults(level: Path, args) -> None:
    """Our bake at the configuration's defaults (no overrides, every stage), as a viewer sees it: the
    lightmap where a face is lightmapped, else the vertex values, each against AO traced with its stage's
    quantity (distance, falloff) and occluders (a structural object: the structural objects; any other:
    itself, self AO); characters left out (character_ao). Printed per level and kind, the worst objects
    beside the stage's own figure."""
    cfg = config.load(args.config, set(STAGES))
    level, out = level.resolve(), args.work / level.stem / "defaults"
    out.parent.mkdir(parents=True, exist_ok=True)
    rep, _, _ = vb.bake_ours(level, out, args.config, [], args.jobs, args.reuse)
    objects = {o.name: o for o in load_level(level, cfg.tags).objects}
    structural = [o for o in objects.values() if "structural" in o.tags]
    parts, _, pages = level_scene(out)
    for kind, stage in (("lightmap", "lightmap_ao"), ("vertex", "vertex_ao")):
        pts = surface_points(out, kind, args.points, 3, shown=True)
        settings_for = pipeline.stage_settings(STAGES[stage], cfg)[1]
        got = read_lightmap(pts, pages)[0] if kind == "lightmap" else read_vertices(pts, our_vertex_values(out))
        diff, se = np.full(len(got), np.nan), np.zeros(len(got))
        for k in np.unique(pts["part"]):
            at = pts["part"] == k
            obj = objects[parts[k].obj.name]
            if "character" in obj.tags:  # its _AO is character_ao's analytic term, measured by that stage
                continue
            sub = {key: pts[key][at] for key in ("points", "normals", "triangles", "triangle_normals")}
            quantity = settings_for(obj)  # the object's own settings: the pipeline file's, its extras'
            truth = reference(level, cfg, sub, quantity.distance, args.jobs, quantity.falloff,
                              structural if "structural" in obj.tags else [obj])
            ok = ~truth.inside
            diff[np.flatnonzero(at)[ok]] = got[at][ok] - truth.ao[ok]
            se[np.flatnonzero(at)[ok]] = truth.se[ok]
        ok = np.isfinite(diff)
        if not ok.any():
            print(f"{level.stem} at the defaults, {kind} ({stage}): no surface a renderer shows this way")
            continue
        f = error_figures(diff[ok], se[ok])
        print(f"{level.stem} at the defaults, {kind} ({stage}): {rep['stages'][stage]['totals']['seconds']:.2f} s, "
              f"{int(ok.sum())} points outside geometry, rendered error {f['rms']:.4f} (raw {f['rms_raw']:.4f}, "
              f"95% bound {f['rms_bound']:.4f}); the stage reports "
              f"{rep['stages'][stage]['totals']['representation']['rms']:.4f}")
        reported = {o["name"]: o.get("representation", {}).get("rms", math.nan)
                    for o in rep["stages"][stage]["objects"]}
        rows = []
        for k in np.unique(pts["part"][ok]):
            at = ok & (pts["part"] == k)
            fo = error_figures(diff[at], se[at])
            rows.append((fo["rms"], parts[k].obj.name, int(at.sum()), fo["rms_raw"]))
        for rms, name, count, raw in sorted(rows, reverse=True)[:8]:
            print(f"  {name:24s} {count:5d} points: {rms:.4f} (raw {raw:.4f}); "
                  f"the stage reports {reported.get(name, math.nan):.4f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("levels", nargs="*", type=Path,
                    default=[vb.ROOT / "assets/market/market.glb", vb.ROOT / "assets/monastery/monastery.glb"])
    ap.add_argument("-c", "--config", type=Path, default=vb.ROOT / "pipeline.yaml")
    ap.add_argument("--work", type=Path, default=vb.ROOT / "build/rendered_error")
    ap.add_argument("--blender-python", type=Path, default=Path("/tmp/bpyenv/bin/python"))
    ap.add_argument("--blender-margin", type=int, default=16)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--distance", type=float, default=2.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1])
    ap.add_argument("--kinds", nargs="+", default=["lightmap", "vertex"], choices=("lightmap", "vertex"))
    ap.add_argument("--our-samples", type=int, nargs="+", default=[16, 32, 64, 128, 256])
    ap.add_argument("--blender-samples", type=int, nargs="+", default=[16, 64, 256])
    ap.add_argument("--our-densities", type=float, nargs="*", default=[],
                    help="lightmaps: also bake at these texels per unit (the cheapest sample count)")
    ap.add_argument("--our-fit-points", type=float, nargs="*", default=[],
                    help="vertex AO: also bake at these points_per_vertex (the cheapest sample count)")
    ap.add_argument("--points", type=int, default=8000)
    ap.add_argument("--plot", type=Path, default=None)
    ap.add_argument("--reuse", action="store_true", help="keep the timed runs already in --work")
    ap.add_argument("--defaults", action="store_true",
                    help="measure our bake at the configuration's defaults only, as a viewer sees it (no Blender)")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    vb.warm_up(args.work, args)
    if args.defaults:
        for level in args.levels:
            at_defaults(level, args)
        return
    plot: dict = {}
    for level in args.levels:
        for kind in args.kinds:
            run(level, kind, args, plot)
    if args.plot:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, axes = plt.subplots(1, len(plot), figsize=(4.5 * len(plot), 4), squeeze=False)
        for ax, (name, (ours, blender)) in zip(axes[0], plot.items()):
            for label, pts, style in (("ours", ours, "o-"), ("Blender Cycles", blender, "s--")):
                pts = sorted(pts)
                ax.plot([s for s, _ in pts], [e for _, e in pts], style, label=label)
            ax.set(title=name, xlabel="stage seconds (2 threads)", ylabel="rendered error (RMS)", xlim=(0, None),
                   ylim=(0, None))
            ax.grid(True, alpha=0.3)
            ax.legend()
        fig.tight_layout()
        fig.savefig(args.plot, dpi=110)
        print(f"wrote {args.plot}")
    (args.work / "rendered_error.json").write_text(json.dumps(
        {k: {"ours": o, "blender": b} for k, (o, b) in plot.items()}, indent=1))


if __name__ == "__main__":
    main()
