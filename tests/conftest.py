"""Shared test scaffolding: small levels written as real glTF files and baked through the real pipeline."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bake import config, gltf, pipeline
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
    cfg = config.Config(stages={"vertex_ao": {"receivers": ["rigid", "structural"], **settings}})
    level = load_level(level_path, cfg.tags)
    plan = pipeline.make_plan(level, cfg, tmp / "out")
    pipeline.run(plan, jobs)
    ao = read_ao(tmp / "out" / "level.glb")
    out = {}
    for task in plan.stages[0].tasks:
        data = np.load(pipeline.cache_path(plan.out, "vertex_ao", task.key))
        for obj in task.objects:
            np.testing.assert_array_equal(ao[obj.name], data[:, 0])
            out[obj.name] = Baked(obj.vertices, obj.normals, data[:, 0], data[:, 1], data[:, 2])
    return out


#: Two-sided tail of 4 normal standard deviations: the confidence level of "4 SE".
ALPHA_4SIGMA = 6.3e-5


def assert_within_error(ao, se, samples, lo, hi, what: str):
    """Each receiver's AO must lie in [lo - tol, hi + tol], tol = 4 SE + ln(1/alpha) / N.

    [lo, hi] is the exact value, widened by whatever representation error the scene has (tessellation).
    4 SE: the estimator's own error. ln(1/alpha)/N (about 9.7/N): a count-based estimator cannot see what
    its N rays miss; an occluded fraction p escapes all of them with probability about exp(-N p), so at the
    same confidence as 4 SE (alpha = 6.3e-5) fractions up to ln(1/alpha)/N can go unseen with SE 0.
    """
    tol = 4.0 * se + np.log(1.0 / ALPHA_4SIGMA) / samples
    err = np.maximum(lo - ao, ao - hi)
    rmse = float(np.sqrt(np.mean(np.maximum(err, 0.0) ** 2)))
    print(f"{what}: {len(ao)} receivers, RMSE {rmse:.5f} (beyond the tessellation interval), "
          f"mean SE {se.mean():.5f}, max err/tol {np.max(err / tol):.2f}")
    bad = err > tol
    assert not bad.any(), f"{what}: {bad.sum()} receivers outside the error bound, worst {np.argmax(err / tol)}"
    return rmse
