"""Depth peel against Embree on the same shared directions, per stage of a level (issue 16's cross-validation).

For some tasks of each ray stage (vertex_ao, lightmap_ao, ao_fields) of a level's plan, the task is baked
with `backend: ray-shared` (Embree answering the peel's shared directions) and with `backend: peel` at two
resolutions; the outputs differ by the peel's discretisation only. Prints per stage and resolution the RMS
and mean absolute difference of the baked values (vertex AO; covered lightmap texels; the fields' four
channels), the seconds and the time per million ray-equivalents (receiver-direction pairs) of each backend.
Then, for the vertex tasks' receivers and one replicate's directions, the receiver-direction pairs each
backend calls occluded and the other not, split by Embree's hit distance: at t = 0 (a receiver lying on
another surface, where Embree reports hits for rays leaving it and the peel does not: a rule, constant in
resolution) and beyond (the peel's discretisation, falling as the resolution rises).
Usage: PYTHONPATH=. python benchmarks/peel_vs_embree.py [--level assets/market/market.glb] [-c pipeline.yaml]
       [--samples 64] [--tasks 3] [--resolutions 256 1024] [--jobs 2]
"""
from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

from bake import config, pipeline, registry, tasks as tasks_mod
from bake.ao import estimator
from bake.raytrace import rays
from bake.gpu import gl
from bake.scene import load_level


def values(stage: str, result) -> np.ndarray:
    """The baked numbers a user gets from one task's result."""
    if stage == "vertex_ao":
        return np.asarray(result.ao, np.float64)
    if stage == "lightmap_ao":
        return result.image.ravel()[result.texels].astype(np.float64)
    return np.asarray(result.values, np.float64).ravel()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--level", default="assets/market/market.glb")
    ap.add_argument("-c", "--config", default="pipeline.yaml")
    ap.add_argument("--samples", type=int, default=64)
    ap.add_argument("--tasks", type=int, default=3, help="tasks per stage (the first by name)")
    ap.add_argument("--resolutions", type=int, nargs=2, default=[256, 1024])
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()

    cfg = config.load(Path(args.config), set(registry.STAGES))
    level = load_level(Path(args.level), cfg.tags)
    plan = pipeline.make_plan(level, cfg, Path(tempfile.mkdtemp()) / "out")
    from bake.raytrace import peel

    print(f"{args.level}: {args.samples} shared directions per receiver, {args.tasks} tasks per stage, "
          f"GL renderer: {gl.renderer(peel._context())}")
    for sp in plan.stages:
        if sp.name not in ("vertex_ao", "lightmap_ao", "ao_fields") or not sp.tasks:
            continue
        stage = registry.STAGES[sp.name]
        todo = sorted(sp.tasks, key=lambda t: t.name)[:args.tasks]
        print(f"{sp.name}: tasks {', '.join(t.name for t in todo)}")
        runs = {}
        for label, kw in [("ray-shared", {"backend": "ray-shared"})] + [
                (f"peel {r}", {"backend": "peel", "peel_resolution": r}) for r in args.resolutions]:
            vals, seconds, rays_ = [], 0.0, 0
            for task in todo:
                s = dataclasses.replace(task.settings, samples=args.samples, target_error=None,
                                        target_rms_error=None, **kw)
                start = time.perf_counter()
                res = stage.bake([dataclasses.replace(task, settings=s)], args.jobs)[0]
                seconds += time.perf_counter() - start
                rays_ += res.rays
                vals.append(values(sp.name, res))
            runs[label] = (np.concatenate(vals), seconds, rays_)
            print(f"  {label:<11} {seconds:8.2f} s  {rays_:>12,} rays (with the checks: Embree)  "
                  f"{seconds / max(rays_, 1) * 1e6:7.3f} s per Mray")
        ref = runs["ray-shared"][0]
        for label, (v, _, _) in runs.items():
            if label != "ray-shared":
                d = v - ref
                print(f"  {label} - ray-shared: RMS {np.sqrt(np.mean(d ** 2)):.5f}, mean |d| {np.abs(d).mean():.5f}, "
                      f"max |d| {np.abs(d).max():.4f} over {len(d):,} values")
        if sp.name == "vertex_ao":
            pairs(todo, args.samples, args.resolutions)


def pairs(todo, samples: int, resolutions) -> None:
    """The pair counts of the module docstring for vertex tasks `todo`."""
    for task in todo:
        scene = tasks_mod.occluder_scene(task.scene_objects)
        first, _ = task.receivers
        nrm = task.subject.normals[first]
        org = rays.offset_origins(scene.to_local(task.subject.vertices[first]), nrm)
        s = dataclasses.replace(task.settings, samples=samples)
        dirs = estimator.shared_directions(s, np.uint64(1), np.arange(1))[0]
        up = (nrm @ dirs.T) > 0
        t0, _ = scene.engine.intersect_along(org, dirs, s.distance)
        hit0 = (t0 < s.distance) & up
        contact = hit0 & (t0 <= rays.offset_step(np.abs(org).max(axis=1))[:, None])
        for r in resolutions:
            t1, _ = rays.along_engine(scene, "peel", r).intersect_along(org, dirs, s.distance, nrm)
            hit1 = (t1 < s.distance) & up
            print(f"  {task.name} peel {r}: {int(up.sum()):,} pairs; Embree only at t = 0: "
                  f"{int((contact & ~hit1).sum()):,}, Embree only beyond: {int((hit0 & ~contact & ~hit1).sum()):,}, "
                  f"peel only: {int((hit1 & ~hit0).sum()):,}")


if __name__ == "__main__":
    main()
