"""AO where surfaces touch: a wall standing on a floor and two crates resting on it, baked through `bake
level` (least squares and the point method), read as a renderer shows it, against an independent trace.

The scene (y up): a 20 m floor of 0.25 m quads (`ground`), a 4 x 2 x 0.2 m wall of 0.25 m quads standing
on it with its front face on a floor grid line (`wall_a`; both structural: vertex AO and lightmaps against
both), a 1.0 m crate (the fields' 0.25 m grid lands on its faces) and a 1.1 m crate (it does not), tagged
field by the default globs. Rows: the wall 2-10 cm above the floor and the floor 2-10 cm in front of the
wall (`_AO` interpolated, the lightmap read bilinearly), every vertex on the contact line (wall base, floor
at the foot), and the floor 2 / 5 / 10 cm in front of each crate under its field alone.

The reference is `surface_ao_error.trace`: cosine-weighted random directions, straight embreex queries,
from origins lifted 1e-4 m into open space (along the normal and away from the other surface), against
the floor and wall (vertex AO, lightmaps) or the crate alone (fields).
Prints per row: the baked mean, the traced mean, the largest |baked - traced| per point, and each bake's
stage seconds. Usage: PYTHONPATH=. python benchmarks/contact_ao.py [--rays 8192] [--jobs 2] [--keep DIR]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import trimesh

from bake.fields import field
from bake.formats import gltf
from bake.scene import load_level
from surface_ao_error import _bilinear, _embree, _lightmap, trace

WALL_FRONT = 0.0  # the wall's front face (z), on a floor grid line
CRATES = {"crate_10": (1.0, 6.0), "crate_11": (1.1, -6.0)}  # name: (side, x of its centre)


def _tessellated_box(lo, hi, step: float) -> trimesh.Trimesh:
    """A closed box between corners lo and hi whose faces are quads of about `step` (welded)."""
    box = trimesh.creation.box(bounds=np.array([lo, hi]))
    while box.edges_unique_length.max() > step * 1.01:
        box = box.subdivide()
    box.merge_vertices()
    return box


def build(path: Path) -> None:
    """Write the contact scene as a GLB."""
    n = 81
    xs = np.linspace(-10, 10, n)
    gx, gz = np.meshgrid(xs, xs, indexing="ij")
    v = np.c_[gx.ravel(), np.zeros(n * n), gz.ravel()]
    i = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    floor = trimesh.Trimesh(v, np.r_[np.c_[i, i + 1, i + n + 1], np.c_[i, i + n + 1, i + n]], process=False)
    scene = trimesh.Scene()
    scene.add_geometry(floor, node_name="ground", geom_name="ground")
    scene.add_geometry(_tessellated_box([-2, 0, WALL_FRONT - 0.2], [2, 2, WALL_FRONT], 0.25),
                       node_name="wall_a", geom_name="wall_a")
    for name, (side, x) in CRATES.items():
        scene.add_geometry(trimesh.creation.box(bounds=[[x - side / 2, 0, -side / 2], [x + side / 2, side, side / 2]]),
                           node_name=name, geom_name=name)
    path.write_bytes(scene.export(file_type="glb"))


def _bake(level: Path, out: Path, jobs: int, *sets: str) -> dict:
    cmd = [sys.executable, "-m", "bake.cli", "level", str(level), "-o", str(out), "--jobs", str(jobs)]
    for s in sets:
        cmd += ["--set", s]
    subprocess.run(cmd, check=True, capture_output=True)
    return json.loads((out / "report.json").read_text())


def _locate(obj, points: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(face, barycentrics) of world points lying on object `obj`'s surface where it faces `normal`: the
    face a short ray down the normal meets."""
    start = (points + normal * 1e-3).astype(np.float32)
    down = np.tile(-normal, (len(points), 1)).astype(np.float32)
    face = _embree(obj.vertices, obj.faces).run(start, down, query="INTERSECT", output=1)["primID"]
    return face, trimesh.triangles.points_to_barycentric(obj.vertices[obj.faces[face]], points)


def _readers(out: Path):
    """Per object name: {"vertex_ao": fn, "lightmap_ao": fn} of (face, barycentrics) -> baked AO."""
    doc = gltf.read(out / "level.glb")
    found = {}
    for obj in load_level(out / "level.glb").objects:
        prims = [doc.json["meshes"][obj.mesh]["primitives"][p.primitive] for p in obj.primitives]
        fns = {}
        if all("_AO" in p["attributes"] for p in prims):
            ao = np.concatenate([gltf.accessor(doc, p["attributes"]["_AO"]) for p in prims]).astype(np.float64)
            fns["vertex_ao"] = lambda f, b, ao=ao, faces=obj.faces: np.einsum("pc,pc->p", b, ao[faces[f]])
        if len(prims) == 1 and _lightmap(doc, prims[0]):
            img, tc = _lightmap(doc, prims[0])
            uv = gltf.accessor(doc, prims[0]["attributes"][f"TEXCOORD_{tc}"]).astype(np.float64)
            fns["lightmap_ao"] = lambda f, b, uv=uv, img=img, faces=obj.faces: \
                _bilinear(img, np.einsum("pc,pcd->pd", b, uv[faces[f]]))
        found[obj.name] = (obj, fns)
    return found


def _traced(parts, points, normals, lift, rays, distance, rng):
    verts = np.concatenate([p.vertices for p in parts])
    faces = np.concatenate([p.faces + sum(len(q.vertices) for q in parts[:k]) for k, p in enumerate(parts)])
    centre = (verts.min(0) + verts.max(0)) / 2
    org = (points + lift * 1e-4 - centre).astype(np.float32)
    return trace(_embree(verts - centre, faces), org, normals, rays, distance, 1.0, rng)[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rays", type=int, default=8192)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--keep", type=Path, help="bake into this directory (kept) instead of a temporary one")
    args = ap.parse_args()
    work = args.keep or Path(tempfile.mkdtemp())
    work.mkdir(parents=True, exist_ok=True)
    level = work / "contact.glb"
    build(level)
    bakes = {m: (_bake(level, work / m, args.jobs, f"vertex_ao.method={m}"), _readers(work / m))
             for m in ("least_squares", "point")}
    objs = bakes["point"][1]
    ground, wall = objs["ground"][0], objs["wall_a"][0]
    rng = np.random.default_rng(7)
    up, out_z = np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])
    k = 64
    x = rng.uniform(-1.5, 1.5, k)
    band = rng.uniform(0.02, 0.10, k)
    wall_pts, floor_pts = np.c_[x, band, np.full(k, WALL_FRONT)], np.c_[x, np.zeros(k), WALL_FRONT + band]
    foot_wall = wall.vertices[(np.abs(wall.vertices[:, 1]) < 1e-6) & (np.abs(wall.vertices[:, 2] - WALL_FRONT) < 1e-6)
                              & (np.abs(wall.vertices[:, 0]) < 1.9)]
    foot_floor = ground.vertices[(np.abs(ground.vertices[:, 2] - WALL_FRONT) < 1e-6) & (np.abs(ground.vertices[:, 0]) < 1.9)]
    rows = [("wall 2-10 cm above the floor", "wall_a", wall_pts, out_z, up),
            ("floor 2-10 cm in front of the wall", "ground", floor_pts, up, out_z),
            ("wall base vertices", "wall_a", foot_wall, out_z, up),
            ("floor vertices at the wall's foot", "ground", foot_floor, up, out_z)]
    structural = [ground, wall]
    print(f"{'row':<38} {'stage / method':<26} {'baked':>6} {'traced':>6} {'max |d|':>7}")
    for what, name, pts, nrm, away in rows:
        normals = np.tile(nrm, (len(pts), 1))
        ref = _traced(structural, pts, normals, nrm + away, args.rays, 4.0, rng)
        for method, (_, readers) in bakes.items():
            obj, fns = readers[name]
            face, bary = _locate(obj, pts, nrm)
            for stage, fn in fns.items():
                if stage == "lightmap_ao" and method == "point":
                    continue  # the lightmaps do not depend on the vertex method
                got = fn(face, bary)
                label = stage if stage == "lightmap_ao" else f"vertex_ao {method}"
                print(f"{what:<38} {label:<26} {got.mean():6.3f} {ref.mean():6.3f} {np.abs(got - ref).max():7.3f}")
    for name, (side, cx) in CRATES.items():
        f = field.load(work / "point" / "fields" / f"{name}.json")
        crate = objs[name][0]
        for gap in (0.02, 0.05, 0.10):
            pts = np.c_[np.full(k, cx), np.zeros(k), np.full(k, side / 2 + gap)]
            pts[:, 0] += rng.uniform(-0.4, 0.4, k) * side
            normals = np.tile(up, (k, 1))
            ref = _traced([crate], pts, normals, up, args.rays, 1.0, rng)
            got = field.ao([f], pts, normals)
            print(f"{f'floor {gap * 100:.0f} cm in front of {name}':<38} {'ao_fields':<26} {got.mean():6.3f} "
                  f"{ref.mean():6.3f} {np.abs(got - ref).max():7.3f}")
    for method, (report, _) in bakes.items():
        secs = {s: round(st["totals"]["seconds"], 2) for s, st in report["stages"].items() if st["status"] == "ran"}
        print(f"{method}: stage seconds {secs}, whole bake {report['seconds']:.1f} s")


if __name__ == "__main__":
    main()
