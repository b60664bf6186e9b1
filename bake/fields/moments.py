"""Full-sphere visibility moments at points, in the fields' encoding (`field.encode`): what a prop's field
and the level volume store per node. Per point: full-sphere RQMC rays (uniform directions from the shared
Sobol net, rotated per point and replicate), occlusion weighted by w(t) = (1 - t/D)^p; kept per
replicate: mean w and mean w * direction, so Vbar = 1 - mean(w) and v = -mean(w * direction) (the
integral of the direction over the sphere is exactly 0: a point nothing occludes is exactly the identity).
A receiver's AO error, whatever its normal, is at most se(Vbar) + 2 |se(v)| (AO = Vbar + 2 v.n).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..ao import estimator, sampling
from ..raytrace import rays
from . import field as field_mod

#: Per ray: occlusion weight, and weight times direction; error bound of the AO whatever the normal.
MOMENTS = estimator.Moments(4, lambda w, d: np.concatenate([w[:, None], w[:, None] * d], axis=1),
                            lambda se: se[:, 0] + 2.0 * np.linalg.norm(se[:, 1:4], axis=1))


@dataclass
class Visibility:
    """Full-sphere visibility at points: A (n, 4) with rgb in the world frame, the AO error bound (n,)
    (an inside point's is its neighbours' once filled), whether each point is inside geometry, the rays
    that counted per point, and all rays cast."""

    values: np.ndarray
    se: np.ndarray
    inside: np.ndarray
    samples: np.ndarray
    rays: int


def _sphere_rays(origins: np.ndarray, net: np.ndarray | sampling.Sequence, rotations: np.uint64) -> estimator.RaysFor:
    """Full-sphere rays from `origins` (n, 3, scene frame): the net rotated per point and replicate."""
    def make(chunk: np.ndarray, replicate_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dirs = sampling.sphere_directions(*sampling.pass_samples(net, rotations, chunk, replicate_ids))
        return np.repeat(origins[chunk], len(dirs) // max(len(chunk), 1), axis=0), dirs
    return make


def inside_points(scene: rays.RayScene, points: np.ndarray, threshold: float | None, jobs: int = 1,
                  progress: Callable[[int], None] | None = None) -> tuple[np.ndarray, int]:
    """Whether each world point (n, 3) is inside geometry (its 16 full-sphere probe rays hit closed back faces
    more often than `threshold`; None: none is), and the rays cast."""
    if threshold is None or not len(points):
        return np.zeros(len(points), bool), 0
    probe = _sphere_rays(scene.to_local(points), estimator.probe_net(), estimator.INSIDE_SALT)
    fraction, cast = estimator.back_fraction(scene, probe, np.arange(len(points)), jobs, progress, threshold)
    return fraction > threshold, cast


def visibility(scene: rays.RayScene, points: np.ndarray, s: estimator.RaySettings, key: np.uint64, jobs: int = 1,
               progress: Callable[[int], None] | None = None, inside: np.ndarray | None = None) -> Visibility:
    """The encoded visibility moments at world points (n, 3) against `scene` (the field's nodes, or any
    point a test wants the 2-band value of without a grid). Points inside (`inside_threshold`; or `inside`
    (n,) when the caller has probed them already) cast no AO rays and read the identity here; the stages
    fill them. A point's rays depend on its index and `key`."""
    # Rays start at the node itself. A node on a face's plane (aligned sizes make that common) is on the
    # surface, a receiver like a point just outside it: the contact rule (`rays.contacts`) counts the face
    # for the rays going into the object and carries the others past, so it is not taken as inside.
    origins = scene.to_local(points)
    n = len(points)
    inside, probe_rays = inside_points(scene, points, s.inside_threshold, jobs, progress) if inside is None \
        else (np.asarray(inside, bool), 0)
    # Shared directions: nodes lie on no surface, so the peel bias is eps0 alone; the whole sphere (no normals).
    acc = estimator.run(scene, n, np.flatnonzero(~inside), s, key, jobs, progress,
                        _sphere_rays(origins, s.sequence(), key), lambda: (origins, None), moments=MOMENTS)
    means = acc.means()  # points without rays read 0 occlusion: the identity
    return Visibility(field_mod.encode(1.0 - means[:, 0], -means[:, 1:4]), MOMENTS.error(acc.errors()), inside,
                      acc.used, acc.rays + probe_rays)


