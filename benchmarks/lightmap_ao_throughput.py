"""Lightmap stage throughput: per structural object of a level, texels, rays and seconds per phase (charts,
raster, probe, AO rays, fill, seams), and the AO rays' rate against raw Embree on exactly the same rays.

Each AO ray has its own footprint point and normal (compiled generation). Texels none of whose probe rays
started inside geometry (nearly all) take the query raw Embree would: OCCLUDED within D when binary,
DISTANCE within D with a falloff; the few straddling ones an unbounded INTERSECT (to leave out the rays
that start inside). The ratio of the stage's AO pass to the raw query on the same rays is what generation
and the straddling texels cost on top.
Usage: python benchmarks/lightmap_ao_throughput.py [--level assets/market/market.glb] [--jobs 2] [--samples 256]
       [--distance 2] [--falloff 0]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from bake.ao import estimator, sampling
from bake.raytrace import rays
from bake import tasks
from bake.lightmaps import charts, raster, stage
from bake.scene import load_level


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--level", default="assets/market/market.glb")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--samples", type=int, default=256)
    ap.add_argument("--distance", type=float, default=2.0)
    ap.add_argument("--falloff", type=float, default=0.0)
    ap.add_argument("--texels-per-unit", type=float, default=4.0)
    args = ap.parse_args()

    level = load_level(args.level)
    settings = stage.Settings(samples=args.samples, distance=args.distance, falloff=args.falloff,
                              texels_per_unit=args.texels_per_unit)
    todo = stage.tasks(level, lambda o: settings)
    scene = tasks.occluder_scene(todo[0].occluders)
    print(f"{args.level}: {len(todo)} lightmapped objects, {scene.triangles:,} occluder triangles, "
          f"{settings.net_size * settings.replicates} rays per texel, {args.jobs} thread(s)")
    phases: dict[str, float] = {}
    total_rays = total_s = 0.0
    for task in todo:
        res = stage.bake(task, args.jobs, scene=scene)
        total_rays += res.rays
        total_s += res.seconds
        for k, v in res.phases.items():
            phases[k] = phases.get(k, 0.0) + v
        print(f"  {task.name:<20} {res.receivers:>7,} texels {res.rays:>12,} rays {res.seconds:7.2f} s  "
              + " ".join(f"{k} {v:.2f}" for k, v in res.phases.items()))
    print(f"total: {total_rays:,.0f} rays in {total_s:.2f} s = {total_rays / total_s / 1e6:.2f} Mrays/s overall; "
          + ", ".join(f"{k} {100 * v / total_s:.0f}%" for k, v in phases.items()))

    # The AO rays of the biggest object, generated once, traced raw, against the stage's own pass.
    task = max(todo, key=lambda t: charts.surface_area(t.objects[0]))
    lay, _ = charts.layout(task.objects[0], settings.texels_per_unit, settings.max_resolution, settings.padding)
    fp = raster.rasterize(lay)
    pt = raster.patches(fp, task.objects[0], lay, scene.centre)
    key = sampling.object_key(settings.seed, task.name)
    gen = stage.ao_rays(fp, pt, settings, key)
    n_blocks = max(1, len(fp.texels) * settings.samples // estimator.BLOCK_RAYS)
    blocks = np.array_split(np.arange(len(fp.texels)), n_blocks)
    reps = np.arange(settings.replicates)
    t0 = time.perf_counter()
    batches = rays.parallel_map(lambda b: gen(b, reps), blocks, args.jobs)
    t_gen = time.perf_counter() - t0
    n = sum(len(o) for o, _ in batches)
    for query in ("OCCLUDED" if args.falloff == 0 else "DISTANCE", "INTERSECT"):
        t0 = time.perf_counter()
        rays.parallel_map(lambda od: scene.engine.embree.run(od[0], od[1], dists=np.full(len(od[0]), args.distance,
                                                                                 np.float32), query=query),
                          batches, args.jobs)
        print(f"{task.name}: raw {query:<9} {n / (time.perf_counter() - t0) / 1e6:6.2f} Mrays/s")
    probe = stage.probe_rays(fp, pt, settings, key)
    back, _ = estimator.back_fraction(scene, probe, np.arange(len(fp.texels)), args.jobs, None)
    t0 = time.perf_counter()
    estimator.run_passes(scene, len(fp.texels), gen, np.arange(len(fp.texels)), settings, args.jobs, None, back > 0)
    t_stage = time.perf_counter() - t0
    print(f"{task.name}: ray generation alone {n / t_gen / 1e6:6.2f} Mrays/s; the stage's AO pass "
          f"{n / t_stage / 1e6:6.2f} Mrays/s ({np.mean(back > 0):.1%} of texels straddle geometry)")


if __name__ == "__main__":
    main()
