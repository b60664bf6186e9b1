"""Sample views of a level, as a player sees it: seeded cameras at eye height over its ground. Validation
judges the occluders from them; the occluders stage ranks its sources from others (another seed)."""
from __future__ import annotations

import math

import numpy as np

from . import hzb
from ..raytrace import rays

EYE_HEIGHT = 1.7
FOV = math.radians(60.0)
NEAR = 0.05


def cameras(scene: rays.RayScene, lo: np.ndarray, hi: np.ndarray, count: int, seed: int) -> list[np.ndarray]:
    """`count` view matrices at eye height over the level's ground: positions drawn (seeded) over the
    middle 80% of the level's xz extent, dropped onto the first surface below (kept when it lies within
    0.3 of the lowest such surface, the ground, and the eye is not inside geometry), random yaw, pitch
    within +-10 degrees."""
    rng = np.random.default_rng(seed)
    out: list[np.ndarray] = []
    margin = 0.1 * (hi - lo)
    for _ in range(20):
        n = max(4 * count, 64)
        xz = rng.uniform([lo[0] + margin[0], lo[2] + margin[2]], [hi[0] - margin[0], hi[2] - margin[2]], (n, 2))
        top = np.c_[xz[:, 0], np.full(n, hi[1] + 1.0), xz[:, 1]]
        t = rays.first_hit(scene, scene.to_local(top), np.tile(np.float32([0, -1, 0]), (n, 1)), math.inf)
        hit = t < rays.MISS
        if not hit.any():
            break
        ground = top[:, 1] - t
        ok = hit & (ground <= ground[hit].min() + 0.3)
        eyes = np.c_[xz[:, 0], ground + EYE_HEIGHT, xz[:, 1]][ok]
        inside = rays.back_hits(scene, np.repeat(scene.to_local(eyes), 6, axis=0),
                                np.tile(np.float32([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1],
                                                    [0, 0, -1]]), (len(eyes), 1)), math.inf)
        eyes = eyes[inside.reshape(-1, 6).mean(axis=1) <= 0.5]
        for eye in eyes:
            yaw, pitch = rng.uniform(0, 2 * math.pi), math.radians(rng.uniform(-10, 10))
            look = np.array([math.cos(pitch) * math.sin(yaw), math.sin(pitch), math.cos(pitch) * math.cos(yaw)])
            out.append(hzb.look_at(eye, eye + look))
            if len(out) == count:
                return out
    return out
