"""AO field error against run time: one field object of a level (default the market's table_00) baked at
several sample counts and voxel sizes, read on the floor under and around it (normal +y), against
Embree's hemisphere AO from the object alone (the truth) and the 2-band value at the same points with no
grid (what a perfect grid would give: the representation's own error).

Prints per setting: nodes, rays, seconds, RMSE and max |field - truth|, RMSE |field - 2-band|
(`bake.study.field_sweep`, which `bake study LEVEL` runs too).
Usage: PYTHONPATH=. python benchmarks/ao_fields_error.py [--object table_00] [--jobs 2] [--reference-samples 4096] [--peel]
"""
from __future__ import annotations

import argparse

from bake import config, pipeline, study
from bake.fields import stage
from bake.scene import load_level


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--level", default="assets/market/market.glb")
    ap.add_argument("--pipeline", default="pipeline.yaml")
    ap.add_argument("--object", default="table_00")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--samples", default="64,256,1024")
    ap.add_argument("--voxels", default="0.25,0.125,0.0625")
    ap.add_argument("--spacing", type=float, default=0.05, help="floor receiver spacing, world units")
    ap.add_argument("--reference-samples", type=int, default=4096)
    ap.add_argument("--peel", action="store_true", help="the depth-peel backend too")
    args = ap.parse_args()

    cfg = config.load(args.pipeline, set(pipeline.STAGES))
    level = load_level(args.level, cfg.tags)
    _, settings_for = pipeline.stage_settings(stage.STAGE, cfg)
    study.FIELD_SAMPLES = tuple(int(s) for s in args.samples.split(","))
    study.FIELD_VOXELS = tuple(float(v) for v in args.voxels.split(","))
    result = study.field_sweep(level, settings_for, args.object, args.jobs, args.peel, args.spacing,
                               args.reference_samples)
    print(study.field_table(result))


if __name__ == "__main__":
    main()
