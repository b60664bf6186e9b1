"""HZB speed: the pyramid build of a 512 x 256 depth buffer and 20,000 box queries against it, in ms on one
core (numpy), against the target of 5 ms for the queries. Prints the medians of repeated runs.
Usage: python benchmarks/hzb_queries.py [--boxes 20000] [--width 512] [--height 256] [--repeat 20]
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np

from bake.visibility import hzb


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--boxes", type=int, default=20000)
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--repeat", type=int, default=20)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    depth = np.full((args.height, args.width), 100.0, np.float32)
    for _ in range(40):
        y0, x0 = rng.integers(0, args.height), rng.integers(0, args.width)
        depth[y0:y0 + rng.integers(4, 80), x0:x0 + rng.integers(4, 160)] = rng.uniform(2, 40)
    view = hzb.look_at([0, 0, 0], [0, 0, -1])
    proj = hzb.perspective(math.radians(60), args.width / args.height, 0.1)
    centre = np.c_[rng.uniform(-40, 40, args.boxes), rng.uniform(-20, 20, args.boxes), -rng.uniform(1, 90, args.boxes)]
    half = rng.uniform(0.05, 2.0, (args.boxes, 3))
    boxes = np.stack([centre - half, centre + half], axis=1)
    build, query = [], {2: [], 4: []}
    for _ in range(args.repeat):
        t = time.perf_counter()
        pyr = hzb.build_pyramid(depth)
        build.append(time.perf_counter() - t)
        for texels in query:
            t = time.perf_counter()
            vis = hzb.test_aabbs(pyr, view, proj, boxes, 0.1, texels)
            query[texels].append(time.perf_counter() - t)
    print(f"{args.width}x{args.height} pyramid build: {np.median(build) * 1e3:.2f} ms ({len(pyr)} levels)")
    for texels, times in query.items():
        ms = np.median(times) * 1e3
        print(f"{args.boxes} boxes, {texels}x{texels} reads: {ms:.2f} ms, {args.boxes / ms * 1e3 / 1e6:.1f} M boxes/s, "
              f"{ms / 5.0:.2f}x the 5 ms target, {(~vis).mean():.1%} culled")


if __name__ == "__main__":
    main()
