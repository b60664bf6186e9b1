"""The Embree ray backend (embreex): one `EmbreeScene` of float32 triangles, queried in large batches.

`EmbreeScene.run` releases the GIL, so blocks of rays from several Python threads run in parallel.
The backend interface it implements is `bake.raytrace.rays.Engine` (docs/ARCHITECTURE.md, "Ray backends").
"""
from __future__ import annotations

import numpy as np
from embreex import rtcore_scene as rtcs
from embreex.mesh_construction import TriangleMesh

#: Embree's "no hit" distance, and the largest finite ray length passed to it.
MISS = np.float32(1e37)


class Engine:
    """Ray queries against triangles (vertices (n, 3) float32, faces (m, 3) int32, the scene's frame)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.embree = rtcs.EmbreeScene()
        TriangleMesh(self.embree, np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(faces, np.int32))

    @staticmethod
    def _tfar(n: int, limit: float) -> np.ndarray:
        return np.full(n, min(float(limit), float(MISS)), np.float32)

    def occluded(self, origins: np.ndarray, dirs: np.ndarray, limit: float) -> np.ndarray:
        """Whether each ray hits anything within `limit` (Embree OCCLUDED query), bool (n,)."""
        return self.embree.run(origins, dirs, dists=self._tfar(len(origins), limit), query="OCCLUDED") != -1

    def first_hit(self, origins: np.ndarray, dirs: np.ndarray, limit: float) -> np.ndarray:
        """Distance to each ray's first hit, `limit` (at most MISS) where none is within it, float32 (n,)."""
        cap = self._tfar(len(origins), limit)
        return np.minimum(self.embree.run(origins, dirs, dists=cap, query="DISTANCE"), cap)

    def intersect(self, origins: np.ndarray, dirs: np.ndarray, limit: float) -> tuple[np.ndarray, np.ndarray]:
        """(first-hit distance as `first_hit`, the triangle hit or -1) per ray (one INTERSECT query)."""
        cap = self._tfar(len(origins), limit)
        out = self.embree.run(origins, dirs, dists=cap, query="INTERSECT", output=1)
        prim = out["primID"]
        return np.where(prim >= 0, np.minimum(out["tfar"], cap), cap), prim
