"""Points spread over a mesh's surface and the AO traced at them: the samples least-squares vertex baking
fits, and the held-out points where every surface stage measures its representation error (what a user
sees: the baked value interpolated there against AO traced there, docs/references.md, "Least-squares vertex
baking")."""
from __future__ import annotations

import dataclasses

from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import estimator, sampling
from ..raytrace import rays
from ..geometry import face_areas, face_cross
from ..stage import error_figures


@dataclass
class Points:
    """Points on triangles: the face of each (P,), barycentrics (P, 3) of its corners, world positions and
    unit shading normals (P, 3), and the area each stands for (P,) (the surface's area / P)."""

    face: np.ndarray
    bary: np.ndarray
    positions: np.ndarray
    normals: np.ndarray
    weight: np.ndarray


def spread(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, count: int, seed: int) -> Points:
    """`count` points over the triangles (vertices (n, 3) world, faces (m, 3), unit vertex normals (n, 3)) in
    proportion to their area: per point one 3D Owen-scrambled Sobol point (the first `count` of the
    sequence); dimension 0 picks the face through the cumulative area, so faces get their share of points
    stratified, and dimensions 1-2 give uniform barycentrics (a, b, c) = (1 - sqrt(u), sqrt(u) (1 - v),
    sqrt(u) v) (Turk 1990). Normals are the barycentric mix of the corners', normalised."""
    area = face_areas(vertices, faces)
    total = float(area.sum())
    if count <= 0 or not len(faces) or total <= 0:
        empty = np.zeros((0, 3))
        return Points(np.zeros(0, np.int64), empty, empty, empty, np.zeros(0))
    net = sampling.sobol_net(count, seed, 3)[:count]
    cdf = np.cumsum(area) / total
    face = np.minimum(np.searchsorted(cdf, net[:, 0], side="right"), len(faces) - 1)
    su = np.sqrt(net[:, 1])
    bary = np.stack([1.0 - su, su * (1.0 - net[:, 2]), su * net[:, 2]], axis=1)
    corners = faces[face]
    positions = np.einsum("pc,pcd->pd", bary, vertices[corners])
    mixed = np.einsum("pc,pcd->pd", bary, normals[corners])
    length = np.linalg.norm(mixed, axis=1, keepdims=True)
    geo = face_cross(vertices, faces)[face]
    geo /= np.maximum(np.linalg.norm(geo, axis=1, keepdims=True), 1e-300)
    # Corner normals that cancel (a knife edge) leave the face's own normal.
    shading = np.where(length > 1e-12, mixed / np.maximum(length, 1e-300), geo)
    return Points(face, bary, positions, shading, np.full(count, total / count))


def seeds(seed: int, name: str, purpose: str) -> tuple[int, np.uint64]:
    """(the Sobol seed of an object's point set, the key of their rays), its own per object and purpose.
    Where the points lie does not depend on `seed`, only their rays do: a re-bake with another seed then
    differs by the ray noise the standard error reports (a least-squares fit whose points moved with the
    seed differed 5x more than its SE said, `benchmarks/vs_blender.py`)."""
    return int(sampling.object_key(0, f"{name}\0{purpose}")), sampling.object_key(seed, f"{name}\0{purpose}")


#: Fewest rays of the held-out check's reference per point (a bake's own count when it is more).
REFERENCE_SAMPLES = 256


def held_out_error(scene: rays.RayScene, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray,
                   read: Callable[[Points], np.ndarray], settings: estimator.RaySettings, count: int, name: str,
                   jobs: int = 1, progress: Callable[[int], None] | None = None) -> tuple[dict, int]:
    """The representation error a user sees: the baked values `read` at `count` held-out points spread
    over object `name`'s surface (points and rays of their own, `seeds`, independent of anything fitted)
    against the AO traced there with `settings`, at least REFERENCE_SAMPLES rays (buried points not moved: one
    inside geometry, or under a piece standing on the surface (`estimator.under_pieces`), is not visible
    surface and is left out), always by the ray backend: with `backend: peel` the error a user
    sees includes the peel's discretisation. (`bake.stage.error_figures`, rays)."""
    seed, key = seeds(settings.seed, name, "held-out points")
    pts = spread(vertices, faces, normals, count, seed)
    # A reference of at least REFERENCE_SAMPLES rays: with a bake's own 16 its noise, taken out of the
    # figure, swallowed the error (0.000 reported where a user saw 0.041, benchmarks/rendered_error.py).
    ref = dataclasses.replace(settings, backend="ray", samples=max(settings.samples, REFERENCE_SAMPLES),
                              max_samples=max(settings.max_samples, REFERENCE_SAMPLES))
    est = estimator.estimate(scene, pts.positions, pts.normals, key, ref, jobs, progress)
    ok = ~est.inside
    under, under_rays = estimator.under_pieces(scene, pts.positions[ok], pts.normals[ok])
    ok[ok] = ~under
    keep = Points(pts.face[ok], pts.bary[ok], pts.positions[ok], pts.normals[ok], pts.weight[ok])
    return error_figures(read(keep) - est.ao[ok], est.se[ok]), est.rays + under_rays


def interpolate(values: np.ndarray, faces: np.ndarray, points: Points) -> np.ndarray:
    """Per-vertex values (n,) or (n, k) linearly interpolated at the points, as a rasteriser would."""
    return np.einsum("pc,pc...->p...", points.bary, values[faces[points.face]])
