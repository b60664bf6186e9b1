"""Noise per ray against the replicates a pass is split into: the lightmap AO of a level's biggest
structural objects baked with two seeds, noise = RMS(a - b) / sqrt(2) over the texels both find outside
geometry, beside the reported standard error (its RMS should match the noise), for replicates x net points.

The replicates are blocks of one Sobol sequence (`bake.ao.sampling.Sequence`), so their count leaves the
noise alone; what it changes is the standard error: fewer degrees of freedom with fewer replicates, and
more conservative with more (about R^(1/4)). Binary AO within D = 2, as `benchmarks/vs_blender.py` bakes.

Usage: python benchmarks/replicates_noise.py [LEVEL] [--objects 3] [--runs 16x4 8x8 4x16 ...] (replicates x points)
"""
from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

from bake import config, pipeline
from bake.lightmaps import stage as lightmap_ao
from bake.scene import load_level


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("level", type=Path, nargs="?", default=Path("assets/market/market.glb"))
    ap.add_argument("--objects", type=int, default=3)
    ap.add_argument("--runs", nargs="+", default=["16x4", "8x8", "4x16", "16x16", "8x32", "4x64"],
                    help="REPLICATES x NET_POINTS")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    off = {"receivers": []}
    cfg = config.load(Path("pipeline.yaml"), set(pipeline.STAGES))
    cfg = config.Config(cfg.tags, {"vertex_ao": off, "lightmap_ao": {"distance": 2.0, "falloff": 0.0},
                                   "ao_fields": off, "character_ao": off, "occluders": {"sources": []}})
    plan = pipeline.make_plan(load_level(args.level, cfg.tags), cfg, Path("build/replicates_noise"))
    stage = next(s for s in plan.stages if s.name == lightmap_ao.NAME)
    tasks = sorted(stage.tasks, key=lambda t: -len(t.objects[0].faces))[:args.objects]
    print(f"{args.level}: {', '.join(t.name for t in tasks)}")
    print(f"{'replicates':>10} {'points':>6} {'samples':>7} {'noise':>7} {'rms SE':>7} {'seconds':>8}")
    for run in args.runs:
        reps, points = (int(x) for x in run.split("x"))
        start = time.perf_counter()
        baked = []
        for seed in (0, 1):
            ao, se = [], []
            for t in tasks:
                s = dataclasses.replace(t.settings, seed=seed, samples=points * reps, replicates=reps)
                r = lightmap_ao.bake(dataclasses.replace(t, settings=s), args.jobs)
                outside = (r.flags.ravel()[r.texels] & lightmap_ao.INVALID) == 0
                ao.append(r.ao)
                se.append(np.where(outside, r.se, np.nan))
            baked.append((np.concatenate(ao), np.concatenate(se)))
        (a, sa), (b, sb) = baked
        both = ~np.isnan(sa) & ~np.isnan(sb)
        noise = np.sqrt(np.mean((a[both] - b[both]) ** 2) / 2)
        print(f"{reps:>10} {points:>6} {points * reps:>7} {noise:>7.4f} {np.sqrt(np.mean(sa[both] ** 2)):>7.4f} "
              f"{(time.perf_counter() - start) / 2:>8.1f}")


if __name__ == "__main__":
    main()
