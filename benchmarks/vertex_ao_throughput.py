"""Baker throughput against raw Embree: rays per second of `estimator.estimate` and of bare
`EmbreeScene.run(..., query='OCCLUDED')` on exactly the same rays, blocks and thread count, and their ratio.

Target (issue 2): the baker sustains >= 0.8 of raw OCCLUDED throughput with 2 threads.
Usage: python benchmarks/vertex_ao_throughput.py [--level assets/market/market.glb] [--jobs 2] [--samples 256]
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import time

import numpy as np

from bake.ao import estimator, sampling
from bake.raytrace import rays
from bake import tasks
from bake.vertex_ao import stage as vertex_ao
from bake.scene import load_level


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--level", default="assets/market/market.glb")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--samples", type=int, default=256)
    ap.add_argument("--distance", type=float, default=4.0, help="cutoff D in world units (binary within D)")
    ap.add_argument("--repeat", type=int, default=3, help="best of this many timings")
    args = ap.parse_args()

    level = load_level(args.level)
    structural = [o for o in level.objects if "structural" in o.tags]
    scene = tasks.occluder_scene(structural)
    firsts = [tasks.unique_vertices(o)[0] for o in structural]
    points = np.concatenate([o.vertices[f] for o, f in zip(structural, firsts)])
    normals = np.concatenate([o.normals[f] for o, f in zip(structural, firsts)])
    # The AO pass alone, so both sides trace exactly the same rays; the buried-receiver probe is timed apart.
    settings = vertex_ao.Settings(samples=args.samples, distance=args.distance, falloff=0.0, inside_threshold=None)
    key = sampling.object_key(settings.seed, "benchmark")
    print(f"{args.level}: {scene.triangles:,} triangles, {len(points):,} receivers, "
          f"{settings.net_size * sampling.REPLICATES} rays each, D = {args.distance}, {args.jobs} thread(s)")

    def best(fn):
        times = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return min(times)

    for jobs in sorted({1, args.jobs}):
        est = {}
        t_baker = best(lambda: est.update(e=estimator.estimate(scene, points, normals, key, settings, jobs)))
        n_rays = est["e"].rays
        origins = rays.offset_origins(scene.to_local(points), normals)
        net = sampling.sobol_net(settings.net_size, settings.seed)
        block = max(1, estimator.BLOCK_RAYS // (sampling.REPLICATES * settings.net_size))
        chunks = np.array_split(np.arange(len(points)), math.ceil(len(points) / block))
        reps = np.arange(sampling.REPLICATES)
        batches = [estimator.block_rays(origins, normals, net, key, c, reps) for c in chunks]
        tfar = [np.full(len(o), args.distance, np.float32) for o, _ in batches]

        def raw():
            rays.parallel_map(lambda i: scene.engine.embree.run(batches[i][0], batches[i][1], dists=tfar[i],
                                                         query="OCCLUDED"), range(len(batches)), jobs)

        t_raw = best(raw)
        baker, bare = n_rays / t_baker / 1e6, n_rays / t_raw / 1e6
        print(f"jobs {jobs}: baker {baker:6.2f} Mrays/s ({t_baker:.3f} s), raw OCCLUDED {bare:6.2f} Mrays/s "
              f"({t_raw:.3f} s), ratio {baker / bare:.3f}")
        probed = dataclasses.replace(settings, inside_threshold=vertex_ao.Settings.inside_threshold)
        t_probed = best(lambda: estimator.estimate(scene, points, normals, key, probed, jobs))
        print(f"         with the buried-receiver probe ({estimator.INSIDE_RAYS} INTERSECT rays per receiver): "
              f"{t_probed:.3f} s, {100 * (t_probed / t_baker - 1):+.1f}%")


if __name__ == "__main__":
    main()
