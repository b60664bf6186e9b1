"""The AO error a player sees, measured independently of the bake: per rigid (self-AO) object of a baked
level, AO ray-traced at random visible points inside its triangles against the baked AO read there (the
`_AO` vertex attribute interpolated, or the lightmap texel read bilinearly where the object is lightmapped).

The reference is this script's own: points uniform over the surface (numpy's generator, area-weighted),
cosine-weighted random directions, `--rays` per point, straight embreex queries against the object's mesh
alone; points under other parts of the object (most of 32 probe rays over their hemisphere hitting back
faces first) are left out. Prints per object the RMS error, the share of points more than 0.3 too dark,
the reference's noise, and the representation RMS the bake reported for it.

Usage: python benchmarks/surface_ao_error.py OUT [--points 4000] [--rays 1024] [--distance 4] [--falloff 1]
       [--only NAME ...] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from embreex import rtcore_scene as rtcs
from embreex.mesh_construction import TriangleMesh

from bake.formats import gltf
from bake.scene import load_level

PROBES = 32


def _embree(vertices: np.ndarray, faces: np.ndarray):
    scene = rtcs.EmbreeScene()
    TriangleMesh(scene, vertices.astype(np.float32), faces.astype(np.int32))
    return scene


def _frames(n: np.ndarray):
    a = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t = np.cross(n, a)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    return t, np.cross(n, t)


def reference(vertices, faces, normals, count, rays, distance, falloff, rng):
    """(face, barycentrics, AO, its standard error, visible) at `count` uniform surface points."""
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(cross, axis=1) / 2
    face = rng.choice(len(faces), count, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(count)), rng.random(count)
    bary = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], 1)
    pos = np.einsum("pc,pcd->pd", bary, tri[face])
    nrm = np.einsum("pc,pcd->pd", bary, normals[faces[face]])
    geo = cross[face] / np.linalg.norm(cross[face], axis=1, keepdims=True)
    geo *= np.sign(np.einsum("ij,ij->i", geo, nrm))[:, None]
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    centre = (vertices.min(0) + vertices.max(0)) / 2
    scene = _embree(vertices - centre, faces)
    org = (pos - centre + geo * 1e-4 * max(1.0, np.abs(vertices).max())).astype(np.float32)
    # Visibility: a point whose probe rays (its hemisphere) mostly hit back faces first lies under another
    # part of the object (inside it, or under a face on its own plane), where no player sees it.
    probe = directions(rng, nrm, PROBES)
    out = scene.run(np.repeat(org, PROBES, 0), probe, query="INTERSECT", output=1)
    prim = out["primID"]
    front = cross * np.sign(np.einsum("ij,ij->i", cross, normals[faces].sum(1)))[:, None]
    back = np.zeros(len(prim), bool)
    back[prim >= 0] = np.einsum("ij,ij->i", probe[prim >= 0], front[prim[prim >= 0]]) > 0
    visible = back.reshape(count, PROBES).mean(1) <= 0.5
    ao, se = trace(scene, org, nrm, rays, distance, falloff, rng)
    return face, bary, ao, se, visible


def directions(rng: np.random.Generator, nrm: np.ndarray, k: int) -> np.ndarray:
    """k cosine-weighted random directions about each unit normal (n, 3): float32 (n k, 3), point-major."""
    t, b = _frames(nrm)
    u1, u2 = rng.random((len(nrm), k)), rng.random((len(nrm), k))
    r, phi = np.sqrt(u1), 2 * np.pi * u2
    z = np.sqrt(np.maximum(0, 1 - u1))
    d = r[..., None] * (np.cos(phi)[..., None] * t[:, None] + np.sin(phi)[..., None] * b[:, None]) + \
        z[..., None] * nrm[:, None]
    return d.reshape(-1, 3).astype(np.float32)


def trace(scene, org: np.ndarray, nrm: np.ndarray, rays: int, distance: float, falloff: float,
          rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(AO, its standard error) at float32 origins (n, 3) in `scene`'s frame with unit normals (n, 3):
    1 - mean (1 - t/D)^p over `rays` cosine-weighted random directions, straight embreex DISTANCE queries."""
    dirs = directions(rng, nrm, rays)
    tfar = np.full(len(dirs), distance, np.float32)
    hit_t = scene.run(np.repeat(org, rays, 0), dirs, dists=tfar, query="DISTANCE")
    hit_t = np.minimum(hit_t, distance).reshape(len(org), rays)
    w = np.where(hit_t < distance, np.clip(1 - hit_t / distance, 0, 1) ** falloff, 0.0)
    return 1 - w.mean(1), w.std(1, ddof=1) / np.sqrt(rays)


def _lightmap(doc, prim_json):
    """(image (h, w) in [0, 1], texCoord set) of a primitive's occlusionTexture, or None."""
    mat = doc.json["materials"][prim_json["material"]] if "material" in prim_json else {}
    occ = mat.get("occlusionTexture")
    if occ is None:
        return None
    import zlib
    import struct
    view = doc.json["bufferViews"][doc.json["images"][doc.json["textures"][occ["index"]]["source"]]["bufferView"]]
    data = doc.buffers[0][view.get("byteOffset", 0):view.get("byteOffset", 0) + view["byteLength"]]
    pos, idat, size = 8, b"", None
    while pos < len(data):
        n, kind = struct.unpack(">I4s", data[pos:pos + 8])
        if kind == b"IHDR":
            size = struct.unpack(">II", data[pos + 8:pos + 16])
        elif kind == b"IDAT":
            idat += data[pos + 8:pos + 8 + n]
        pos += 12 + n
    w, h = size
    rows = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, 2 * w + 1)
    return rows[:, 1:].copy().view(">u2").astype(np.float64).reshape(h, w) / 65535.0, occ.get("texCoord", 0)


def _bilinear(img, uv):
    h, w = img.shape
    x, y = uv[:, 0] * w - 0.5, uv[:, 1] * h - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    xs = [np.clip(x0, 0, w - 1), np.clip(x0 + 1, 0, w - 1)]
    ys = [np.clip(y0, 0, h - 1), np.clip(y0 + 1, 0, h - 1)]
    return ((1 - fy) * ((1 - fx) * img[ys[0], xs[0]] + fx * img[ys[0], xs[1]]) +
            fy * ((1 - fx) * img[ys[1], xs[0]] + fx * img[ys[1], xs[1]]))


def baked_objects(out: Path):
    """Per node of level.glb with baked AO: (the object, the stage whose data it carries, a function of
    (face, barycentrics) giving the baked AO there)."""
    level = load_level(out / "level.glb")
    doc = gltf.read(out / "level.glb")
    for obj in level.objects:
        prims = [doc.json["meshes"][obj.mesh]["primitives"][p.primitive] for p in obj.primitives]
        if all("_AO" in p["attributes"] for p in prims) and not any(_lightmap(doc, p) for p in prims):
            ao = np.concatenate([gltf.accessor(doc, p["attributes"]["_AO"]) for p in prims]).astype(np.float64)
            yield obj, "vertex_ao", (lambda f, b, ao=ao, faces=obj.faces: np.einsum("pc,pc->p", b, ao[faces[f]]))
        elif all(_lightmap(doc, p) for p in prims) and len(prims) == 1:
            img, tc = _lightmap(doc, prims[0])
            uv = gltf.accessor(doc, prims[0]["attributes"][f"TEXCOORD_{tc}"]).astype(np.float64)
            yield obj, "lightmap_ao", (lambda f, b, uv=uv, img=img, faces=obj.faces:
                        _bilinear(img, np.einsum("pc,pcd->pd", b, uv[faces[f]])))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--points", type=int, default=4000)
    ap.add_argument("--rays", type=int, default=1024)
    ap.add_argument("--distance", type=float, default=4.0)
    ap.add_argument("--falloff", type=float, default=1.0)
    ap.add_argument("--only", nargs="*", help="object names (default: every self-AO object)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    manifest = json.loads((args.out / "manifest.json").read_text())
    level = load_level(Path(manifest["inputs"][0]["path"]))
    rigid = {o.name for o in level.objects if "structural" not in o.tags and "character" not in o.tags}
    report = json.loads((args.out / "report.json").read_text())
    reported = {(name, o["name"]): o.get("representation", {}) for name, st in report["stages"].items()
                if st["status"] == "ran" for o in st["objects"]}
    rows, seen = [], set()
    print(f"{'object':<16} {'baked as':<11} {'rms':>6} {'>0.3 dark':>9} {'ref se':>7} {'reported rms':>12} {'points':>6} {'s':>5}")
    for obj, stage, read in baked_objects(args.out):
        if obj.name not in rigid or (args.only and obj.name not in args.only) or obj.mesh in seen:
            continue
        seen.add(obj.mesh)  # instances of one mesh are one bake
        start = time.perf_counter()
        rng = np.random.default_rng(12345)
        face, bary, ref, se, vis = reference(obj.vertices, obj.faces, obj.normals, args.points, args.rays,
                                             args.distance, args.falloff, rng)
        diff = read(face[vis], bary[vis]) - ref[vis]
        rms = float(np.sqrt(np.mean(diff ** 2)))
        dark = float(np.mean(diff < -0.3))
        rep = reported.get((stage, obj.name), {}).get("rms")
        rows.append({"object": obj.name, "stage": stage, "rms": rms, "too_dark": dark, "reference_se": float(se[vis].mean()),
                     "reported_rms": rep, "points": int(vis.sum())})
        print(f"{obj.name:<16} {stage:<11} {rms:6.3f} {dark:9.1%} {se[vis].mean():7.4f} "
              f"{'-' if rep is None else f'{rep:.3f}':>12} {vis.sum():6d} {time.perf_counter() - start:5.1f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
