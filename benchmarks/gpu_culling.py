"""GPU HZB speed (`bake.visibility.culling`): the market's occluders to depth, the pyramid, and 20,000 box tests,
at a given buffer size, as GPU milliseconds (time-elapsed queries) and wall milliseconds (with read-back),
against numpy's `bake.visibility.hzb` on the same depth. Medians over the cameras. On llvmpipe the "GPU" is the CPU.
Usage: python benchmarks/gpu_culling.py OUT [--width 512] [--height 256] [--boxes 20000] [--cameras 16]
(OUT: a baked market, `bake level assets/market/market.glb -o OUT`)
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from bake.formats import gltf
from bake.visibility import hzb, views
from bake import tasks
from bake.gpu import gl
from bake.visibility import culling
from bake.scene import load_level


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--boxes", type=int, default=20000)
    ap.add_argument("--cameras", type=int, default=16)
    args = ap.parse_args()
    manifest = json.loads((args.out / "manifest.json").read_text())
    level = load_level(Path(manifest["inputs"][0]["path"]))
    doc = gltf.read(args.out / "occluders" / "occluders.glb")
    prim = doc.json["meshes"][0]["primitives"][0]
    ov = gltf.accessor(doc, prim["attributes"]["POSITION"]).astype(np.float64)
    of = gltf.accessor(doc, prim["indices"]).astype(np.int64).reshape(-1, 3)
    bounds = np.stack([[o.vertices.min(axis=0), o.vertices.max(axis=0)] for o in level.objects])
    lo, hi = bounds[:, 0].min(axis=0), bounds[:, 1].max(axis=0)
    rng = np.random.default_rng(0)
    # 20,000 boxes: the objects' bounds jittered and scaled over the level.
    pick = rng.integers(0, len(bounds), args.boxes)
    centre = rng.uniform(lo, hi, (args.boxes, 3))
    half = (bounds[pick, 1] - bounds[pick, 0]) / 2 * rng.uniform(0.2, 1.0, (args.boxes, 1))
    boxes = np.stack([centre - half, centre + half], axis=1)
    ctx = gl.context()
    cull = culling.Culler(ctx, args.width, args.height)
    mesh = culling.Mesh(ctx, ov, of)
    proj = hzb.perspective(views.FOV, args.width / args.height, views.NEAR)
    rows = []
    for view in views.cameras(tasks.occluder_scene(level.objects), lo, hi, args.cameras, 0):
        t0 = time.perf_counter()
        cull.depth(mesh, view, proj)
        cull.pyramid()
        vis = cull.test(view, proj, boxes, views.NEAR)
        wall = time.perf_counter() - t0
        depth = cull.read_depth()
        t0 = time.perf_counter()
        ref = hzb.test_aabbs(hzb.build_pyramid(depth), view, proj, boxes, views.NEAR)
        cpu = time.perf_counter() - t0
        t = cull.timings
        rows.append((t.depth, t.pyramid, t.tests, wall * 1e3, cpu * 1e3, int((vis != ref).sum()), (~vis).mean()))
    r = np.median(np.array(rows), axis=0)
    print(f"{gl.renderer(ctx)}, {args.width} x {args.height}, {len(of)} occluder triangles, {args.boxes} boxes, "
          f"{len(rows)} cameras (medians)")
    print(f"  GPU ms: depth {r[0]:.3f}, pyramid {r[1]:.3f}, tests {r[2]:.3f}; wall with read-back {r[3]:.2f} ms")
    print(f"  numpy bake.visibility.hzb pyramid + tests on the same depth: {r[4]:.2f} ms; decisions differing: "
          f"{int(np.array(rows)[:, 5].sum())}; culled {r[6]:.3f}")


if __name__ == "__main__":
    main()
