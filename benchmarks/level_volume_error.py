"""The level AO volume's error where receivers stand, its size and its bake seconds, per sample count.

For each level: bakes the level_volume stage (pipeline.yaml's settings, `samples` swept), then at held-out
points in named regions (random in a box, random unit normals; points the reference finds inside geometry
left out) compares the volume's AO (`bricks.sample` + `fields.evaluate`, values rounded to half as stored)
with hemisphere AO traced against the structural meshes (4096 rays, its noise taken out in quadrature).
"Near walls": points of the open-space set whose nearest structural hit along the 6 axes is within 1 m.

Usage: PYTHONPATH=. python benchmarks/level_volume_error.py [--samples 64,128,256] [--points 1500]
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from bake import config, pipeline, tasks as tasks_mod
from bake.ao import estimator, sampling
from bake.fields import field as field_mod
from bake.formats import images
from bake.raytrace import rays
from bake.registry import STAGES
from bake.scene import load_level
from bake.stage import error_figures
from bake.fields import bricks, volume as volume_stage

ROOT = Path(__file__).resolve().parents[1]
#: Named boxes (lo, hi) of open space per level, world metres.
REGIONS = {
    "market": {"open square": ((-9, 0.05, -4), (9, 2.0, 4)), "under the arcade": ((-14.9, 0.05, -10), (-12.3, 3.5, 6)),
               "inside the shop": ((-18.8, 0.05, 11.2), (-13.2, 3.2, 16.8)),
               "everywhere": ((-20, 0.05, -20), (20, 6.0, 20))},
    "monastery": {"courtyard": ((-10, 0.05, -5), (0, 2.0, 5)), "everywhere": ((-65, 0.05, -60), (55, 12.0, 59))},
}
LEVELS = {"market": ROOT / "assets/market/market.glb", "monastery": ROOT / "assets/monastery/monastery.glb"}


def near_walls(scene: rays.RayScene, points: np.ndarray, within: float = 1.0) -> np.ndarray:
    """Whether each point's nearest structural hit along the six axis directions is within `within`."""
    dirs = np.concatenate([np.eye(3), -np.eye(3)]).astype(np.float32)
    org = np.repeat(scene.to_local(points).astype(np.float32), 6, axis=0)
    t = rays.first_hit(scene, org, np.tile(dirs, (len(points), 1)), math.inf)
    return t.reshape(-1, 6).min(axis=1) <= within


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", default="64,128,256")
    ap.add_argument("--points", type=int, default=1500)
    ap.add_argument("--levels", default="market,monastery")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--max-nodes", type=int, default=None, help="Override level_volume.max_nodes.")
    args = ap.parse_args()
    cfg = config.load(ROOT / "pipeline.yaml", set(STAGES))
    for name in args.levels.split(","):
        level = load_level(LEVELS[name], cfg.tags)
        _, settings_for = pipeline.stage_settings(volume_stage.STAGE, cfg)
        (task,) = volume_stage.tasks(level, settings_for)
        if args.max_nodes:
            task = dataclasses.replace(task, settings=dataclasses.replace(task.settings, max_nodes=args.max_nodes))
        scene = tasks_mod.occluder_scene(task.scene_objects)
        rng = np.random.default_rng(7)
        regions = {}
        for region, (lo, hi) in REGIONS[name].items():
            pts = np.array(lo) + rng.random((args.points, 3)) * (np.array(hi) - np.array(lo))
            nrm = rng.normal(size=pts.shape)
            nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
            truth = estimator.estimate(scene, pts, nrm, sampling.object_key(7, region), estimator.RaySettings(
                samples=4096, distance=task.settings.distance, falloff=task.settings.falloff), jobs=args.jobs)
            ok = ~truth.inside
            regions[region] = (pts[ok], nrm[ok], truth.ao[ok], truth.se[ok])
        pts, nrm, ao, se = regions["everywhere"]
        near = near_walls(scene, pts)
        regions["near walls"] = (pts[near], nrm[near], ao[near], se[near])
        print(f"{name}: {len(task.scene_objects)} structural objects, D = {task.settings.distance}")
        for samples in (int(v) for v in args.samples.split(",")):
            s = dataclasses.replace(task.settings, samples=samples)
            start = time.perf_counter()
            r = volume_stage.bake(dataclasses.replace(task, settings=s), args.jobs)
            seconds = time.perf_counter() - start
            vol = bricks.Volume(r.layout, r.values.astype(np.float16).astype(np.float32), r.valid, s.distance,
                                s.falloff)
            exr = images.exr_bytes(bricks.atlas_channels(r.values, r.valid), {})
            print(f"  samples {samples}: {seconds:.1f} s, {len(r.layout.ids)} bricks of {r.candidates} near "
                  f"structure, {len(r.se)} nodes at {r.layout.spacing:.3g} m, EXR {len(exr) / 1e6:.2f} MB, memory "
                  f"{bricks.memory_bytes(r.layout) / 1e6:.2f} MB, report rms {r.check['rms']:.4f}")
            for region, (p, n, truth_ao, truth_se) in regions.items():
                got = field_mod.evaluate(bricks.sample(vol, p), n)
                e = error_figures(got - truth_ao, truth_se)
                none = error_figures(1.0 - truth_ao, truth_se)
                print(f"    {region:17s} {e['points']:5d} points: rms {e['rms']:.4f} (raw {e['rms_raw']:.4f}), "
                      f"p95 {e['p95']:.3f}, max {e['max']:.3f}; without the volume rms {none['rms']:.4f}")


if __name__ == "__main__":
    main()
