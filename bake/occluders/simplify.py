"""Simplify each connected part of the welded occluder mesh (fast-simplification's quadric decimation) and
prove it conservative: no occluder surface may stand in front of the visual surface it replaces by more
than the tolerance, or the HZB would cull what is visible.

The check samples each simplified triangle (corners, edge midpoints, centroid) and looks for the visual
surface around each sample: the nearest hit over 64 directions (a Sobol sphere net, so the true distance is
overestimated by at most about 4% on a flat surface, which only makes the check stricter). A sample is
behind the visual surface, and safe, when that nearest hit is a back face (inside a solid, or under a
one-sided surface); otherwise its distance is how far it stands in front. A part that violates the
tolerance is re-simplified keeping more triangles (twice the share, three times), and failing that keeps
its welded triangles, which are the visual surface itself.
"""
from __future__ import annotations

from dataclasses import dataclass

import fast_simplification
import numpy as np

from .. import rays, sampling

#: Directions searched around each sample for the visual surface.
SEARCH_DIRECTIONS = 64
#: Parts with fewer triangles are kept as they are.
MIN_PART = 16


@dataclass
class Simplified:
    """The simplified mesh, and per part: triangles before and after, the worst measured violation
    (world units in front of the visual surface, 0 if none) and how many simplification tries it took
    (0: kept as welded)."""

    vertices: np.ndarray
    faces: np.ndarray
    before: np.ndarray
    after: np.ndarray
    violation: np.ndarray
    tries: np.ndarray


def _samples(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = vertices[faces]
    mids = (tri + np.roll(tri, -1, axis=1)) / 2.0
    return np.concatenate([vertices[np.unique(faces)], mids.reshape(-1, 3), tri.mean(axis=1)])


def front_distance(scene: rays.RayScene, points: np.ndarray, limit: float, seed: int = 0) -> np.ndarray:
    """How far each point (n, 3) stands in front of the visual surface of `scene` (0 when behind it, or on
    it); `limit` (world) when no visual surface is within it."""
    if not len(points):
        return np.zeros(0)
    net = sampling.sobol_net(SEARCH_DIRECTIONS, seed)
    dirs = sampling.sphere_directions(net, np.zeros((1, 1, 2)))
    k = len(dirs)
    org = np.repeat(scene.to_local(points), k, axis=0)
    t, back = rays.hits(scene, org, np.tile(dirs, (len(points), 1)), limit)
    t, back = t.reshape(-1, k).astype(np.float64), back.reshape(-1, k)
    nearest = np.argmin(t, axis=1)
    rows = np.arange(len(points))
    return np.where(back[rows, nearest], 0.0, np.minimum(t[rows, nearest], limit))


def simplify(vertices: np.ndarray, faces: np.ndarray, part: np.ndarray, scene: rays.RayScene, keep: float,
             tolerance: float) -> Simplified:
    """Simplify each part (`part` per triangle) to about `keep` of its triangles, checked against the
    visual `scene` with `tolerance` (world units). keep = 1: nothing is simplified (nor checked)."""
    out_v, out_f = [], []
    count = int(part.max(initial=-1)) + 1
    before, after = np.zeros(count, np.int64), np.zeros(count, np.int64)
    violation, tries = np.zeros(count), np.zeros(count, np.int64)
    offset = 0
    for p in range(count):
        pf = faces[part == p]
        used, local = np.unique(pf, return_inverse=True)
        pv, pf = vertices[used], local.reshape(-1, 3)
        before[p] = len(pf)
        best = (pv, pf)
        if keep < 1 and len(pf) >= MIN_PART:
            share = keep
            for attempt in range(1, 4):
                sv, sf = fast_simplification.simplify(pv, pf, target_reduction=1.0 - share)
                worst = float(front_distance(scene, _samples(sv, sf), 4.0 * tolerance + 1e-9).max(initial=0.0))
                violation[p] = worst
                if len(sf) and worst <= tolerance:
                    best, tries[p] = (np.asarray(sv, np.float64), np.asarray(sf, np.int64)), attempt
                    break
                share = 1.0 - (1.0 - share) / 2.0
            else:
                violation[p] = 0.0  # kept as welded: the visual surface itself
        out_v.append(best[0])
        out_f.append(best[1] + offset)
        offset += len(best[0])
        after[p] = len(best[1])
    v = np.concatenate(out_v) if out_v else np.zeros((0, 3))
    f = np.concatenate(out_f) if out_f else np.zeros((0, 3), np.int64)
    return Simplified(v, f, before, after, violation, tries)
