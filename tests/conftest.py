"""Shared test scaffolding: small levels written as real glTF files and baked through the real pipeline."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats

from bake import config, gltf, pipeline, sampling, vertex_ao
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


def write_level(path: Path, objects: list[dict]) -> Path:
    """Write a .glb whose nodes are `objects`: dicts with name, vertices, faces, and optional normals,
    tags, settings (extras.bake.<stage>), matrix (4x4)."""
    w = gltf.Writer()
    for o in objects:
        extras = {"bake": {"tags": list(o.get("tags", [])), **o.get("settings", {})}}
        add_mesh(w, o["name"], o["vertices"], o["faces"], o.get("normals"), extras, o.get("matrix"))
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
    cfg = config.Config(stages={"vertex_ao": {"receivers": ["rigid", "structural"], **settings},
                                "lightmap_ao": {"receivers": []}})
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

    The reported SE comes from 16 replicate means, so (value - exact) / SE follows Student's t with 15
    degrees of freedom, whose tails are heavier than the normal's. With n receivers and FAMILY_ALPHA:
    1. every receiver with SE > 0 lies within q SE, q = t15 quantile at 1 - alpha / (2 n) (Bonferroni);
       one with SE 0 (all replicates equal, typically no hit) within ln(n / alpha) / N: an occluded
       fraction p escapes all N rays with probability about exp(-N p);
    2. "4 SE": no more receivers lie beyond 4 SE than the binomial (1 - alpha) quantile of the t15 tail
       2 P(t15 > 4) = 1.2e-3 allows;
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
