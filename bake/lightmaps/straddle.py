"""Texels partly under a piece that stands on (or through) their surface: their AO over the footprint
points a viewer can see.

A texel's value is the mean AO over its footprint. Where a wall or a block stands on the floor, part of a
floor texel's footprint lies under it and reads 0, and bilinear reads carry that 0 into the open floor
beside the piece. Closed pieces are handled by the estimator already (rays starting inside are left out);
real levels' detail is often open shells (a wall's faces with no bottom), where one ray cannot tell a
point under the piece from one under a one-sided roof: a footprint point is under a piece by
`rays.under_piece` (all of its hemisphere rays meet back faces).

Candidates are texels darker by more than JUMP than a valid neighbour of their chart. A candidate with some
of its POINTS footprint points under a piece takes the mean AO of its other points (their own rays); one
with all of them under is invalid, filled from its chart as texels inside geometry are.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from ..ao import estimator, sampling
from ..raytrace import rays
from . import raster

#: Footprint points per candidate texel.
POINTS = 8
#: How much darker than a neighbour of its chart a texel must be to be a candidate.
JUMP = 0.2
#: Texels of a candidate's neighbourhood (8-connected).
_NEIGHBOURS = [(dx, dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dx or dy]


def candidates(texels: np.ndarray, chart: np.ndarray, ao: np.ndarray, valid: np.ndarray, width: int,
               height: int) -> np.ndarray:
    """Indices (into `texels`, ids y * width + x) of valid texels darker by more than JUMP than a valid
    8-neighbour of the same chart."""
    where = np.full(width * height, -1, np.int64)
    where[texels] = np.arange(len(texels))
    x, y = texels % width, texels // width
    brightest = np.full(len(texels), -np.inf)
    for dx, dy in _NEIGHBOURS:
        inside = (x + dx >= 0) & (x + dx < width) & (y + dy >= 0) & (y + dy < height)
        other = np.full(len(texels), -1, np.int64)
        other[inside] = where[(y[inside] + dy) * width + x[inside] + dx]
        ok = other >= 0
        ok[ok] = valid[other[ok]] & (chart[other[ok]] == chart[ok])
        brightest[ok] = np.maximum(brightest[ok], ao[other[ok]])
    return np.flatnonzero(valid & (brightest - ao > JUMP))


def _nets() -> tuple[np.ndarray, np.ndarray]:
    """(points net (POINTS, 4): footprint coordinates in dims 2-3, direction dims 0 so the 'ray' is the
    normal; probe net (POINTS * rays.UNDER_RAYS, 4): each point rays.UNDER_RAYS times, cosine directions)."""
    where = sampling.sobol_net(POINTS, estimator.UNDER_SEED + 1)
    dirs = sampling.sobol_net(rays.UNDER_RAYS, estimator.UNDER_SEED)
    points = np.column_stack([np.zeros((POINTS, 2)), where])
    probes = np.column_stack([np.tile(dirs, (POINTS, 1)), np.repeat(where, rays.UNDER_RAYS, axis=0)])
    return points, probes


def visible_means(scene: rays.RayScene, fp: raster.Footprint, pt: raster.Patches, chosen: np.ndarray,
                  settings: estimator.RaySettings, key: np.uint64, jobs: int = 1,
                  progress: Callable[[int], None] | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """For texels `chosen` (indices into fp.texels): (those with a footprint point under a piece, their AO
    over their other points, its SE, whether all their points are under one, rays cast). AO at each point
    by `estimator.estimate` with `settings` at 1 / POINTS of its samples (at least one per replicate), so
    a texel takes about the rays of any other."""
    empty = np.zeros(0, np.int64), np.zeros(0), np.zeros(0), np.zeros(0, bool), 0
    if not len(chosen):
        return empty
    points_net, probe_net = _nets()
    zero = np.zeros((len(chosen), 1, 4))
    org, dirs = raster.texel_rays(fp, pt, chosen, probe_net, zero)
    under, cast = rays.under_piece(scene, org, dirs)
    under = under.reshape(len(chosen), POINTS)
    if progress:
        progress(cast)
    some = under.any(axis=1)
    if not some.any():
        return empty[:4] + (cast,)
    texels, under = chosen[some], under[some]
    org, nrm = raster.texel_rays(fp, pt, texels, points_net, zero[:len(texels)])
    free = ~under.ravel()
    per_point = dataclasses.replace(settings, samples=max(settings.replicates, settings.samples // POINTS),
                                    target_error=None, target_rms_error=None)
    est = estimator.estimate(scene, org[free].astype(np.float64) + scene.centre, nrm[free].astype(np.float64),
                             key, per_point, jobs, progress)
    ao, var = np.zeros(under.size), np.zeros(under.size)
    seen = free.copy()
    seen[free] = ~est.inside
    ao[np.flatnonzero(free)] = est.ao
    var[np.flatnonzero(free)] = np.square(est.se)
    seen = seen.reshape(under.shape)
    count = seen.sum(axis=1)
    mean = np.where(count > 0, (ao.reshape(under.shape) * seen).sum(axis=1) / np.maximum(count, 1), 0.0)
    se = np.sqrt((var.reshape(under.shape) * seen).sum(axis=1)) / np.maximum(count, 1)
    return texels, mean, se, count == 0, cast + est.rays
