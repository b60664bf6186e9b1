"""Shared test scaffolding: small levels written as real glTF files and baked through the real pipeline."""
from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats

from bake import config, pipeline
from bake.formats import gltf
from bake.ao import sampling
from bake.vertex_ao import stage as vertex_ao
from bake.scene import add_mesh, load_level


def grid(n: int, x0: float, x1: float, y0: float, y1: float, z: float = 0.0):
    """A flat n x n-quad grid in the plane z (normal +z): (vertices, faces, normals)."""
    xs, ys = np.linspace(x0, x1, n + 1), np.linspace(y0, y1, n + 1)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    v = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], 1)
    i = np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]
    a, b, c, d = i, i + (n + 1), i + (n + 2), i + 1
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return v, f, np.tile([0.0, 0.0, 1.0], (len(v), 1))


def quad(p0, p1, p2, p3):
    """Two triangles p0 p1 p2, p0 p2 p3 (no normals: the importer computes them)."""
    return np.array([p0, p1, p2, p3], float), np.array([[0, 1, 2], [0, 2, 3]])


def box(lo, hi):
    """An axis-aligned box mesh (vertices, faces) between corners lo and hi."""
    import trimesh

    b = trimesh.creation.box(bounds=np.array([lo, hi], float))
    return np.asarray(b.vertices), np.asarray(b.faces)


def merge(*parts):
    """(vertices, faces) pieces as one mesh."""
    verts, faces, off = [], [], 0
    for v, f in parts:
        verts.append(v)
        faces.append(f + off)
        off += len(v)
    return np.concatenate(verts), np.concatenate(faces)


def json_paths(value, prefix=()):
    """Every path (tuple of keys and indices) in a JSON tree, the root's () first."""
    yield prefix
    if isinstance(value, dict):
        for k, v in value.items():
            yield from json_paths(v, prefix + (k,))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from json_paths(v, prefix + (i,))


def glb_bytes(js: dict, body: bytes) -> bytes:
    """A GLB of JSON `js` and BIN chunk `body` (both padded), as a careless exporter might write it."""
    text = json.dumps(js).encode()
    text += b" " * (-len(text) % 4)
    body += b"\0" * (-len(body) % 4)
    return (struct.pack("<III", gltf.GLB_MAGIC, 2, 28 + len(text) + len(body))
            + struct.pack("<II", len(text), gltf.CHUNK_JSON) + text + struct.pack("<II", len(body), gltf.CHUNK_BIN) + body)


def write_level(path: Path, objects: list[dict]) -> Path:
    """Write a .glb whose nodes are `objects`: dicts with name, vertices, faces, and optional normals,
    tags, settings (extras.bake.<stage>), matrix (4x4), attributes (name -> float array per vertex),
    skinned (True: every vertex bound to one joint node at the origin, inverse bind the identity), or
    instance_of (the name of an earlier object whose mesh this node shares; no vertices or faces)."""
    w = gltf.Writer()
    nodes = {}
    for o in objects:
        extras = {"bake": {"tags": list(o.get("tags", [])), **o.get("settings", {})}}
        if "instance_of" in o:
            node = {"name": o["name"], "mesh": w.json["nodes"][nodes[o["instance_of"]]]["mesh"], "extras": extras}
            if o.get("matrix") is not None:
                node["matrix"] = [float(v) for v in np.asarray(o["matrix"], np.float64).T.ravel()]
            w.json["nodes"].append(node)
            w.json["scenes"][0]["nodes"].append(len(w.json["nodes"]) - 1)
            nodes[o["name"]] = len(w.json["nodes"]) - 1
            continue
        attrs = {k: w.add_accessor(np.asarray(v, np.float32)) for k, v in o.get("attributes", {}).items()}
        if o.get("skinned"):
            n = len(o["vertices"])
            attrs["JOINTS_0"] = w.add_accessor(np.zeros((n, 4), np.uint8))
            attrs["WEIGHTS_0"] = w.add_accessor(np.tile(np.float32([1, 0, 0, 0]), (n, 1)))
        nodes[o["name"]] = add_mesh(w, o["name"], o["vertices"], o["faces"], o.get("normals"), extras,
                                    o.get("matrix"), attrs)
        if o.get("skinned"):
            w.json["nodes"].append({"name": f"{o['name']}_joint"})
            w.json["scenes"][0]["nodes"].append(len(w.json["nodes"]) - 1)
            ibm = w.add_accessor(np.eye(4, dtype=np.float32).ravel()[None], target=None)
            w.json.setdefault("skins", []).append({"joints": [len(w.json["nodes"]) - 1], "inverseBindMatrices": ibm})
            w.json["nodes"][nodes[o["name"]]]["skin"] = len(w.json["skins"]) - 1
    path.write_bytes(w.glb())
    return path


@dataclass
class Baked:
    """One baked object: world vertices and normals, its `_AO` read back from level.glb, and the SE."""

    vertices: np.ndarray
    normals: np.ndarray
    ao: np.ndarray
    se: np.ndarray
    samples: np.ndarray


def read_ao(glb: Path) -> dict[str, np.ndarray]:
    """Node name -> concatenated `_AO` of its mesh's primitives, read from a written GLB."""
    doc = gltf.read(glb)
    out = {}
    for node in doc.json["nodes"]:
        if "mesh" in node:
            prims = doc.json["meshes"][node["mesh"]]["primitives"]
            if all("_AO" in p["attributes"] for p in prims):
                out[node["name"]] = np.concatenate([gltf.accessor(doc, p["attributes"]["_AO"]) for p in prims])
    return out


def bake_objects(tmp: Path, objects: list[dict], jobs: int = 1, **settings) -> dict[str, Baked]:
    """Write `objects` as a level, bake vertex_ao with `settings` through the pipeline, read results back."""
    tmp.mkdir(parents=True, exist_ok=True)
    level_path = write_level(tmp / "level.glb", objects)
    # coarse: warn: these tests read every object's vertex AO, even one too coarse for it.
    cfg = config.Config(stages={"vertex_ao": {"receivers": ["rigid", "structural"], "coarse": "warn", **settings},
                                "lightmap_ao": {"receivers": []}, "ao_fields": {"receivers": [], "measure": []},
                                "character_ao": {"receivers": []}, "level_volume": {"receivers": []}, "occluders": {"sources": []}})
    level = load_level(level_path, cfg.tags)
    plan = pipeline.make_plan(level, cfg, tmp / "out")
    pipeline.run(plan, jobs)
    ao = read_ao(tmp / "out" / "level.glb")
    out = {}
    for task in plan.stages[0].tasks:
        res = vertex_ao.load_result(task, pipeline.cache_path(plan.out, "vertex_ao", task.key).read_bytes())
        for obj in task.objects:
            np.testing.assert_array_equal(ao[obj.name], res.ao)
            out[obj.name] = Baked(obj.vertices, obj.normals, res.ao, res.se, res.samples)
    return out


#: The chance that a correct baker fails one scene's check: each bound below is set at this family-wise level.
FAMILY_ALPHA = 1e-3


def assert_within_error(ao, se, samples, lo, hi, what: str):
    """Receivers' AO against the exact value, known to lie in [lo, hi] (lo = hi unless the scene has a
    representation error, such as tessellation, whose interval the test derives).

    The reported SE comes from R replicate means (`sampling.REPLICATES`, the default), so (value - exact) / SE
    follows Student's t with R - 1 degrees of freedom, whose tails are heavier than the normal's. With n
    receivers and FAMILY_ALPHA:
    1. every receiver with SE > 0 lies within q SE, q = t quantile at 1 - alpha / (2 n) (Bonferroni);
       one with SE 0 (all replicates equal, typically no hit) within ln(n / alpha) / N: an occluded
       fraction p escapes all N rays with probability about exp(-N p);
    2. "4 SE": no more receivers lie beyond 4 SE than the binomial (1 - alpha) quantile of the t tail
       2 P(t > 4) allows;
    3. no bias: the pooled error sum(value - target) / sqrt(sum SE^2) lies within the normal quantile.
    """
    n = len(ao)
    df = sampling.REPLICATES - 1
    err = np.maximum(lo - ao, ao - hi)
    q = stats.t.ppf(1 - FAMILY_ALPHA / (2 * n), df)
    tol = np.where(se > 0, q * se, np.log(n / FAMILY_ALPHA) / samples)
    beyond4 = int(np.count_nonzero((se > 0) & (err > 4 * se)))
    allowed4 = int(stats.binom.ppf(1 - FAMILY_ALPHA, int(np.count_nonzero(se > 0)), 2 * stats.t.sf(4, df)))
    pooled = np.sqrt(np.sum(se ** 2))
    z_lo, z_hi = np.sum(ao - lo) / pooled, np.sum(ao - hi) / pooled
    z_max = stats.norm.ppf(1 - FAMILY_ALPHA / 2)
    rmse = float(np.sqrt(np.mean(np.maximum(err, 0.0) ** 2)))
    print(f"{what}: {n} receivers, RMSE {rmse:.5f} (beyond the exact interval), mean SE {se.mean():.5f}, "
          f"max err/tol {np.max(err / tol):.2f} (q = {q:.2f}), beyond 4 SE {beyond4} (allowed {allowed4}), "
          f"pooled bias z in [{z_hi:.2f}, {z_lo:.2f}]")
    bad = err > tol
    assert not bad.any(), f"{what}: {bad.sum()} receivers outside their bound, worst {np.argmax(err / tol)}"
    assert beyond4 <= allowed4, f"{what}: {beyond4} receivers beyond 4 SE, more than {allowed4}"
    assert z_lo >= -z_max and z_hi <= z_max, f"{what}: biased, pooled z in [{z_hi:.2f}, {z_lo:.2f}]"
    return rmse


@dataclass
class Lightmapped:
    """One lightmapped object as written: its page (read from the EXR), where its rectangle sits, its
    triangles from level.glb (world corners (m, 3, 3), page texel UVs (m, 3, 2) of the set its material's
    occlusionTexture names), and from the cache its
    covered texels (page x, y), their SE and samples, and the rectangle's flags."""

    page: np.ndarray
    header: dict
    rect: tuple[int, int, int, int]
    corners: np.ndarray
    uv: np.ndarray
    x: np.ndarray
    y: np.ndarray
    value: np.ndarray
    se: np.ndarray
    samples: np.ndarray
    flags: np.ndarray
    result: object


def read_lightmapped(out: Path, plan, name: str) -> Lightmapped:
    """Read object `name`'s lightmap back from a baked directory: EXR page, glTF triangles, cached result."""
    import json

    from bake.formats.images import read_exr
    from bake.lightmaps import stage as lightmap_ao

    sp = next(s for s in plan.stages if s.name == lightmap_ao.NAME)
    task = next(t for t in sp.tasks if t.name == name)
    res = lightmap_ao.load_result(task, pipeline.cache_path(out, lightmap_ao.NAME, task.key).read_bytes())
    for exr in sorted((out / "lightmaps").glob("page_*.exr")):
        channels, header = read_exr(exr)
        rects = json.loads(header["bake_rectangles"])
        if name in rects:
            break
    else:
        raise AssertionError(f"{name} is on no page")
    page = channels["Y"].astype(np.float64)
    x0, y0, w, h = rects[name]
    doc = gltf.read(out / "level.glb")
    node = next(n for n in doc.json["nodes"] if n.get("name") == name)
    corners, uvs = [], []
    for prim in doc.json["meshes"][node["mesh"]]["primitives"]:
        pos = gltf.accessor(doc, prim["attributes"]["POSITION"]).astype(np.float64)
        uv_set = doc.json["materials"][prim["material"]]["occlusionTexture"]["texCoord"]
        uv = gltf.accessor(doc, prim["attributes"][f"TEXCOORD_{uv_set}"]).astype(np.float64) * page.shape[::-1]
        idx = gltf.accessor(doc, prim["indices"]).astype(np.int64).reshape(-1, 3)
        corners.append(pos[idx])
        uvs.append(uv[idx])
    ty, tx = np.divmod(res.texels, w)
    return Lightmapped(page, header, (x0, y0, w, h), np.concatenate(corners), np.concatenate(uvs), tx + x0,
                       ty + y0, page[ty + y0, tx + x0], res.se.astype(np.float64), res.samples, res.flags, res)


def bake_lightmaps(tmp: Path, objects: list[dict], jobs: int = 1, **settings):
    """Write `objects` as a level, bake lightmap_ao (vertex_ao off) with `settings`; (plan, report)."""
    tmp.mkdir(parents=True, exist_ok=True)
    level_path = write_level(tmp / "level.glb", objects)
    cfg = config.Config(stages={"vertex_ao": {"receivers": []}, "lightmap_ao": settings,
                                "ao_fields": {"receivers": [], "measure": []},
                                "character_ao": {"receivers": []}, "level_volume": {"receivers": []}, "occluders": {"sources": []}})
    level = load_level(level_path, cfg.tags)
    plan = pipeline.make_plan(level, cfg, tmp / "out")
    return plan, pipeline.run(plan, jobs)


def footprint_means(lm: Lightmapped, fn, k: int = 24) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, min and max of fn(world points (n, 3)) over each covered texel's footprint, found independently
    of the baker's clipping: a k x k grid of points in the texel square, kept where they fall inside one of
    the object's UV triangles (barycentric test), mapped to the world by the barycentrics. Texels no grid
    point reaches (a sliver of coverage) get NaN."""
    g = (np.arange(k) + 0.5) / k
    gx, gy = np.meshgrid(g, g, indexing="ij")
    pts = np.stack([lm.x[:, None] + gx.ravel(), lm.y[:, None] + gy.ravel()], axis=2).reshape(-1, 2)
    world = np.full((len(pts), 3), np.nan)
    for uv, corners in zip(lm.uv, lm.corners):
        lo, hi = uv.min(axis=0), uv.max(axis=0)
        texels = np.flatnonzero((lm.x + 1 >= lo[0]) & (lm.x <= hi[0]) & (lm.y + 1 >= lo[1]) & (lm.y <= hi[1]))
        near = (texels[:, None] * k * k + np.arange(k * k)).ravel()
        if not len(near):
            continue
        m = np.array([uv[1] - uv[0], uv[2] - uv[0]]).T
        if abs(np.linalg.det(m)) < 1e-12:
            continue
        b = np.linalg.solve(m, (pts[near] - uv[0]).T).T
        inside = (b >= 0).all(axis=1) & (b.sum(axis=1) <= 1)
        sel = near[inside]
        bary = np.concatenate([1 - b[inside].sum(axis=1, keepdims=True), b[inside]], axis=1)
        world[sel] = bary @ corners
    ok = ~np.isnan(world[:, 0])
    vals = np.full(len(pts), np.nan)
    vals[ok] = fn(world[ok])
    per = vals.reshape(len(lm.x), k * k)
    reached = ~np.isnan(per).all(axis=1)
    mean, lo, hi = np.full((3, len(per)), np.nan)
    mean[reached] = np.nanmean(per[reached], axis=1)
    lo[reached], hi[reached] = np.nanmin(per[reached], axis=1), np.nanmax(per[reached], axis=1)
    return mean, lo, hi
