"""The level AO volume's error where receivers stand, its size and its bake seconds, per sample count.

For each level: bakes the level_volume stage (pipeline.yaml's settings, `samples` swept), then at held-out
points in named regions (random in a box, random unit normals; points the reference finds inside geometry
left out) compares the volume's AO (`bricks.sample` + `fields.evaluate`, values rounded to half as stored)
with hemisphere AO traced against the structural meshes (4096 rays, its noise taken out in quadrature).
"Near walls": points of the open-space set whose nearest structural hit along the 6 axes is within 1 m.

With --preview OUT (a baked market): the previewer's field term (fields and volume, characters off, full
resolution) against `bake.fields` at the same pixels, on three market views.

Usage: PYTHONPATH=. python benchmarks/level_volume_error.py [--samples 64,128,256] [--points 1500]
       PYTHONPATH=. python benchmarks/level_volume_error.py --preview OUT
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


#: Market views (eye, target): a character under the arcade, the shop, a crate and a lamp post on the square.
VIEWS = [((-9.5, 1.6, -0.5), (-13.5, 1.0, -3.0)), ((-13.6, 1.6, 16.4), (-16.5, 0.6, 13.3)),
         ((2.6, 1.5, -4.2), (0.3, 0.4, -9.5))]


def preview_agreement(out: Path) -> None:
    """Print, per view, RMS and max of the previewer's field term minus `bake.fields` at its pixels."""
    from bake.preview import headless
    from bake.visibility import hzb

    p = headless.Previewer(out, (640, 360), 1)
    p.load()
    names = np.array([""] + [o.name for o in p.objects])
    for eye, target in VIEWS:
        p.comp.draw(hzb.look_at(np.array(eye), np.array(target)), p.proj, characters=False)
        img = p.comp.read()
        ok = img["id"] > 0
        pts, nrm, ids = img["position"][ok], img["normal"][ok].astype(np.float64), img["id"][ok]
        values = []
        for s in p.splats:
            v = field_mod.sample(s.field, pts, s.transform)
            v[ids == s.own] = field_mod.IDENTITY
            values.append(v)
        if p.volume is not None:
            b = bricks.sample(p.volume, pts)
            b[np.isin(names[ids], p.volume.structural)] = field_mod.IDENTITY
            values.append(b)
        d = img["field"][ok] - field_mod.evaluate(field_mod.compose(np.stack(values), "fixed"), nrm)
        print(f"view from {eye}: {ok.sum()} pixels, RMS {math.sqrt(np.mean(d ** 2)):.2e}, max {np.abs(d).max():.2e}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", default="64,128,256")
    ap.add_argument("--points", type=int, default=1500)
    ap.add_argument("--levels", default="market,monastery")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--max-nodes", type=int, default=None, help="Override level_volume.max_nodes.")
    ap.add_argument("--preview", type=Path, default=None, help="A baked market OUT: the previewer's agreement.")
    args = ap.parse_args()
    if args.preview is not None:
        preview_agreement(args.preview)
        return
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
