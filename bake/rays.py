"""Ray queries against one Embree scene per occluder set, in large batches across threads.

Geometry is rebased to the set's bounding-box centre before it is rounded to float32 (Embree's precision),
so a level far from the origin keeps its full precision. Ray origins leave the surface by an integer ULP
offset along the normal (Waechter & Binder, "A Fast and Robust Method for Avoiding Self-Intersection",
Ray Tracing Gems ch. 6), which scales with the coordinate's magnitude, unlike a constant epsilon.
`EmbreeScene.run` releases the GIL, so blocks of rays run in parallel Python threads.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable, Iterable, TypeVar

import numpy as np
from embreex import rtcore_scene as rtcs
from embreex.mesh_construction import TriangleMesh
from scipy import sparse
from scipy.sparse import csgraph

T = TypeVar("T")
R = TypeVar("R")

# Ray Tracing Gems ch. 6, listing 6-1.
_ORIGIN = np.float32(1.0 / 32.0)
_FLOAT_SCALE = np.float32(1.0 / 65536.0)
_INT_SCALE = np.float32(256.0)
#: Embree's "no hit" distance, and the largest finite ray length we pass it.
MISS = np.float32(1e37)


@dataclass
class RayScene:
    """An Embree scene of world-space triangles, stored relative to `centre` (world units, float64).

    front: (triangles, 3) float32, each triangle's front direction: its geometric normal, turned to the side
    its vertex normals point to (so a mesh whose winding disagrees with its normals is still judged by its
    normals, and a grazing ray on a smooth-shaded box, whose corner normals lean 55 degrees off a face, is
    judged by the face's own plane); primID indexes it.
    closed: (triangles,) whether each of the triangle's edges is shared with another triangle (by position):
    only a closed surface has an inside, so only its back faces say a point is inside geometry.
    """

    embree: rtcs.EmbreeScene
    centre: np.ndarray
    triangles: int
    front: np.ndarray
    closed: np.ndarray

    def to_local(self, points: np.ndarray) -> np.ndarray:
        """World points (n, 3) float64 -> this scene's float32 frame."""
        return (np.asarray(points, np.float64) - self.centre).astype(np.float32)


def build_scene(parts: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> RayScene:
    """One Embree scene from (vertices (n, 3) world float64, faces (m, 3) int, unit normals (n, 3)), merged."""
    parts = list(parts)
    lo = np.min([v.min(axis=0) for v, _, _ in parts], axis=0)
    hi = np.max([v.max(axis=0) for v, _, _ in parts], axis=0)
    centre = (lo + hi) / 2.0
    offsets = np.cumsum([0] + [len(v) for v, _, _ in parts[:-1]])
    verts = np.concatenate([v for v, _, _ in parts]) - centre
    faces = np.concatenate([f + o for (_, f, _), o in zip(parts, offsets)])
    front = np.concatenate([_front(v, f, n) for v, f, n in parts]).astype(np.float32)
    closed = np.concatenate([closed_triangles(v, f) for v, f, _ in parts])
    scene = rtcs.EmbreeScene()
    TriangleMesh(scene, verts.astype(np.float32), faces.astype(np.int32))
    return RayScene(scene, centre, len(faces), front, closed)


def _front(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Per face: the geometric normal (v1 - v0) x (v2 - v0), negated where it disagrees with the sum of the
    face's vertex normals (`RayScene.front`)."""
    tri = vertices[faces]
    geo = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    side = np.einsum("ij,ij->i", geo, normals[faces].sum(axis=1))
    return np.where((side < 0)[:, None], -geo, geo)


def closed_triangles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per face (m, 3): whether its connected piece (faces joined by edges, as pairs of positions) is a
    closed surface, every edge of the piece shared by exactly two faces. A box is closed even with split
    normals, and each of several boxes in one mesh on its own; a table top, an awning or a tessellated
    ground is open, however many of its edges are interior."""
    rows = np.ascontiguousarray(vertices, np.float64) + 0.0  # -0.0 becomes 0.0: equal bytes, equal points
    _, pos = np.unique(rows.view(np.dtype((np.void, rows.dtype.itemsize * 3))).ravel(), return_inverse=True)
    ends = pos.ravel()[faces][:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    ends.sort(axis=1)
    _, edge, uses = np.unique(ends[:, 0] * np.int64(len(rows)) + ends[:, 1], return_inverse=True,
                              return_counts=True)
    edge = edge.ravel()
    face = np.repeat(np.arange(len(faces)), 3)
    # Faces and edges as one bipartite graph: its components are the mesh's connected pieces.
    m = len(faces)
    graph = sparse.csr_matrix((np.ones(len(edge)), (face, m + edge)), shape=(m + len(uses), m + len(uses)))
    _, piece = csgraph.connected_components(graph, directed=False)
    open_piece = np.zeros(piece.max(initial=-1) + 1, bool)
    np.logical_or.at(open_piece, piece[face], uses[edge] != 2)
    return ~open_piece[piece[:m]]


def offset_origins(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Move float32 points (n, 3) off their surface along unit normals (n, 3).

    The step is 256 ULPs of the point's largest coordinate magnitude (Ray Tracing Gems 6-1 uses each
    component's own ULP; a point of a huge mesh with one coordinate near 0, such as (1e5, 0, 0), then gets
    almost no offset along that axis although Embree's hit error there scales with 1e5). Near the origin
    (all |p| < 1/32) the ULP is tiny, so a fixed 1/65536 * n is used instead, as in the listing.
    """
    p = np.ascontiguousarray(points, np.float32)
    n = np.asarray(normals, np.float32)
    return (p + n * offset_step(np.abs(p).max(axis=1))[:, None]).astype(np.float32)


def offset_step(magnitude: np.ndarray) -> np.ndarray:
    """The origin offset (float32, scene units) for points whose largest coordinate magnitude is given."""
    big = np.asarray(magnitude, np.float32)
    return np.where(big < _ORIGIN, _FLOAT_SCALE, _INT_SCALE * np.spacing(big)).astype(np.float32)


def first_hit(scene: RayScene, origins: np.ndarray, dirs: np.ndarray, limit: float) -> np.ndarray:
    """Distance to the first hit along each ray, capped at `limit` (no hit within it: `limit`).

    origins: (n, 3) float32 in the scene's frame; dirs: (n, 3) unit float32; limit: world units (inf ok).
    """
    tfar = np.full(len(origins), min(float(limit), float(MISS)), np.float32)
    t = scene.embree.run(origins, dirs, dists=tfar, query="DISTANCE")
    return np.minimum(t, np.float32(min(float(limit), float(MISS))))


def occluded(scene: RayScene, origins: np.ndarray, dirs: np.ndarray, limit: float) -> np.ndarray:
    """Whether each ray hits anything within `limit` world units (Embree OCCLUDED query), bool (n,)."""
    tfar = np.full(len(origins), min(float(limit), float(MISS)), np.float32)
    return scene.embree.run(origins, dirs, dists=tfar, query="OCCLUDED") != -1


def hits(scene: RayScene, origins: np.ndarray, dirs: np.ndarray, limit: float) -> tuple[np.ndarray, np.ndarray]:
    """Per ray: the distance to its first hit, capped at `limit` (as `first_hit`), and whether that hit is
    the back (dir . front > 0) of a closed triangle (one Embree INTERSECT query).

    A ray from outside a closed surface reaches its front first, so a closed back face seen first says the
    origin is inside geometry (lightmapper.h, Unity's backFaceTolerance). The back of an open surface is
    seen from outside (under a one-sided table top), so it is no evidence of inside.
    """
    cap = np.float32(min(float(limit), float(MISS)))
    out = scene.embree.run(origins, dirs, dists=np.full(len(origins), cap, np.float32), query="INTERSECT", output=1)
    prim = out["primID"]
    hit = prim >= 0
    back = np.zeros(len(prim), bool)
    back[hit] = (np.einsum("ij,ij->i", dirs[hit], scene.front[prim[hit]]) > 0) & scene.closed[prim[hit]]
    return np.where(hit, np.minimum(out["tfar"], cap), cap), back


def back_hits(scene: RayScene, origins: np.ndarray, dirs: np.ndarray, limit: float) -> np.ndarray:
    """Whether each ray's first hit within `limit` is the back of a closed triangle, bool (n,) (`hits`)."""
    return hits(scene, origins, dirs, limit)[1]


def parallel_map(fn: Callable[[T], R], items: Iterable[T], jobs: int) -> list[R]:
    """`[fn(x) for x in items]` on `jobs` threads, results in input order (so outputs never depend on jobs)."""
    items = list(items)
    if jobs <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        return list(pool.map(fn, items))
