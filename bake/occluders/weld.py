"""Weld the occluder sources into one clean mesh: world-space vertices merged within a tolerance,
degenerate and duplicate triangles dropped, and triangles buried inside closed geometry dropped (they add
overdraw, not occlusion: no ray from outside reaches them)."""
from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from ..ao import estimator, sampling
from ..raytrace import rays
from ..geometry import face_areas, face_normals


def weld(vertices: np.ndarray, faces: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Merge vertices closer than `tolerance` (world units; chains merge transitively) into the first of
    their cluster, then drop triangles with a repeated corner and repeated triangles (any corner order or
    winding). Returns (vertices (k, 3), faces (m', 3), the farthest a used vertex moved: a chain can take
    one farther than `tolerance`)."""
    from scipy.spatial import cKDTree  # scipy.spatial: 0.25 s to import, only the occluders need it

    n = len(vertices)
    pairs = cKDTree(vertices).query_pairs(tolerance, output_type="ndarray") if tolerance > 0 else np.zeros((0, 2), int)
    graph = sparse.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, cluster = csgraph.connected_components(graph, directed=False)
    first = np.full(cluster.max() + 1, n)
    np.minimum.at(first, cluster, np.arange(n))
    used, remap = np.unique(first[cluster], return_inverse=True)
    f = remap[faces]
    ok = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[ok]
    _, keep = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    f = f[np.sort(keep)]
    v = vertices[used]
    at = np.unique(faces.ravel())
    moved = float(np.linalg.norm(vertices[at] - vertices[first[cluster[at]]], axis=1).max(initial=0.0))
    return v, f[face_areas(v, f) > 0], moved


def buried(vertices: np.ndarray, faces: np.ndarray, scene: rays.RayScene, seed: int = 0,
           threshold: float = 0.5, jobs: int = 1) -> np.ndarray:
    """Whether each triangle lies inside closed geometry of `scene` (the visual sources): from a point just
    off its centroid on each side, more than `threshold` of 16 probe rays first hit closed back faces."""
    centroid = vertices[faces].mean(axis=1)
    normal = face_normals(vertices, faces)
    net = sampling.sobol_net(estimator.INSIDE_RAYS, seed)
    key = sampling.object_key(seed, "occluders")
    inside = np.ones(len(faces), bool)
    for side in (1.0, -1.0):
        nrm = side * normal
        org = rays.offset_origins(scene.to_local(centroid), nrm)

        def probe(chunk, reps, org=org, nrm=nrm):
            return estimator.block_rays(org, nrm, net, key, chunk, reps)

        inside &= estimator.back_fraction(scene, probe, np.arange(len(faces)), jobs, None, threshold)[0] > threshold
    return inside


def parts(faces: np.ndarray, n: int) -> np.ndarray:
    """Connected part (by shared vertices) of each triangle."""
    i = np.repeat(np.arange(len(faces)), 3)
    graph = sparse.coo_matrix((np.ones(len(i)), (i, len(faces) + faces.ravel())), shape=(len(faces) + n,) * 2)
    _, label = csgraph.connected_components(graph, directed=False)
    return np.unique(label[:len(faces)], return_inverse=True)[1]
