"""Ray queries against a scene of triangles, through one backend interface (docs/ARCHITECTURE.md, "Ray backends").

A `RayScene` holds what every backend shares: the triangles rebased to their bounding-box centre before
they are rounded to float32 (a level far from the origin keeps its full precision), each triangle's front
and whether its piece is closed; its `engine` answers the queries. `embree` (`bake.raytrace.embree`) is the
default engine; another registers in BACKENDS. Queries take independent rays (origins and directions,
(n, 3) each) or, for a rasterising backend, receivers along shared directions (`intersect_along`).
Ray origins leave the surface by an integer ULP offset along the normal (Waechter & Binder, "A Fast and
Robust Method for Avoiding Self-Intersection", Ray Tracing Gems ch. 6), which scales with the
coordinate's magnitude, unlike a constant epsilon. Every query follows one contact rule (`contacts`): a
surface through a ray's origin (a wall's foot on the floor) counts only where the ray goes into it.
"""
from __future__ import annotations

import importlib
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable, Iterable, Protocol, TypeVar

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from . import embree
from ..geometry import face_cross, positions

T = TypeVar("T")
R = TypeVar("R")

# Ray Tracing Gems ch. 6, listing 6-1.
_ORIGIN = np.float32(1.0 / 32.0)
_FLOAT_SCALE = np.float32(1.0 / 65536.0)
_INT_SCALE = np.float32(256.0)
#: The largest finite ray length a query passes on (Embree's "no hit" distance); longer limits are capped.
MISS = embree.MISS


class Engine(Protocol):
    """A ray backend's queries against one scene's triangles. Origins and points are float32 in the scene's
    frame (`RayScene.to_local`), directions unit float32; `limit` in world units (inf allowed, capped at
    MISS). Both faces of a triangle count (no culling)."""

    def occluded(self, origins: np.ndarray, dirs: np.ndarray, limit: float) -> np.ndarray:
        """Whether each ray (n,) hits anything within `limit`."""

    def first_hit(self, origins: np.ndarray, dirs: np.ndarray, limit: float) -> np.ndarray:
        """Distance to each ray's first hit (n,) float32, min(limit, MISS) where none is within it."""

    def intersect(self, origins: np.ndarray, dirs: np.ndarray, limit: float) -> tuple[np.ndarray, np.ndarray]:
        """(`first_hit` distances, the triangle index hit, -1 for none) per ray."""


class AlongEngine(Protocol):
    """A rasterising backend's one query: receivers along shared directions."""

    def intersect_along(self, points: np.ndarray, dirs: np.ndarray, limit: float,
                        normals: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """First hit of each point (n, 3) along each shared direction (k, 3): (t, prim), each (n, k).
        normals: the points' surface normals (n, 3) or None, for a rasterising backend's depth bias."""


#: Ray backends by name: each builds an Engine from a scene's float32 vertices (n, 3) and int32 faces (m, 3).
BACKENDS: dict[str, Callable[[np.ndarray, np.ndarray], Engine]] = {"embree": embree.Engine}


@dataclass
class RayScene:
    """A scene of world-space triangles, stored relative to `centre` (world units, float64), and the
    backend engine that answers its queries.

    front: (triangles, 3) float32, each triangle's front direction: its geometric normal, turned to the side
    its vertex normals point to (so a mesh whose winding disagrees with its normals is still judged by its
    normals, and a grazing ray on a smooth-shaded box, whose corner normals lean 55 degrees off a face, is
    judged by the face's own plane); a query's triangle index indexes it.
    piece: (triangles,) the closed piece of each triangle (`closed_pieces`, numbered over the scene, -1
    where open): only a closed surface has an inside, so only its back faces say a point is inside
    geometry. piece_bounds: (pieces, 2, 3) float32 each closed piece's box in the scene's frame: a point
    outside every box is outside every closed surface (`inside.maybe_inside`).
    """

    engine: Engine
    centre: np.ndarray
    triangles: int
    front: np.ndarray
    piece: np.ndarray
    piece_bounds: np.ndarray
    #: The triangles in the scene's frame (float32 vertices, int32 faces), for engines built on demand.
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None
    #: Engines of other backends built from them (`along_engine`), by (backend, resolution, distance).
    engines: dict = field(default_factory=dict)

    @property
    def closed(self) -> np.ndarray:
        """(triangles,) whether each triangle's piece is a closed surface."""
        return self.piece >= 0

    def to_local(self, points: np.ndarray) -> np.ndarray:
        """World points (n, 3) float64 -> this scene's float32 frame."""
        return (np.asarray(points, np.float64) - self.centre).astype(np.float32)


def faces_info(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What a scene keeps per face of one mesh (world vertices (n, 3), faces (m, 3), unit normals (n, 3)):
    its front (`_front`, float32 (m, 3)) and its closed piece (`closed_pieces`), for `build_scene`'s `info`."""
    return _front(vertices, faces, normals).astype(np.float32), closed_pieces(vertices, faces)


def build_scene(parts: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]], backend: str = "embree",
                info: list[tuple[np.ndarray, np.ndarray]] | None = None) -> RayScene:
    """One scene from (vertices (n, 3) world float64, faces (m, 3) int, unit normals (n, 3)), merged, queried
    by the named backend (BACKENDS). info: each part's `faces_info` when the caller has it already."""
    parts = list(parts)
    info = info or [faces_info(v, f, n) for v, f, n in parts]
    lo = np.min([v.min(axis=0) for v, _, _ in parts], axis=0)
    hi = np.max([v.max(axis=0) for v, _, _ in parts], axis=0)
    centre = (lo + hi) / 2.0
    offsets = np.cumsum([0] + [len(v) for v, _, _ in parts[:-1]])
    verts = np.concatenate([v for v, _, _ in parts]) - centre
    faces = np.concatenate([f + o for (_, f, _), o in zip(parts, offsets)])
    front = np.concatenate([f for f, _ in info])
    pieces, count = [], 0
    for _, p in info:  # numbered over the scene
        pieces.append(np.where(p >= 0, p + count, -1))
        count += int(p.max(initial=-1)) + 1
    piece = np.concatenate(pieces)
    local = verts.astype(np.float32)
    bounds = np.stack([np.full((count, 3), np.inf, np.float32), np.full((count, 3), -np.inf, np.float32)], axis=1)
    closed = piece >= 0
    corner_piece = np.repeat(piece[closed], 3)
    corners = local[faces[closed].ravel()]
    np.minimum.at(bounds[:, 0], corner_piece, corners)
    np.maximum.at(bounds[:, 1], corner_piece, corners)
    faces = faces.astype(np.int32)
    engine = BACKENDS[backend](local, faces)
    return RayScene(engine, centre, len(faces), front, piece, bounds, local, faces)


#: The AO backends a stage can name (`estimator.RaySettings.backend`): "ray", the scene's own engine on
#: independent rays per receiver; "ray-shared", the same engine on the peel's shared directions (to compare
#: the two direction by direction); "peel", the depth-peel baker (`bake.raytrace.peel`), built on demand from the
#: scene's triangles, which answers shared directions only (`hits_along`).
AO_BACKENDS = ("ray", "ray-shared", "peel")
#: The module of each optional backend, imported by name when a stage's settings select it, so its code
#: (and the GL layer under it) enters a stage's code version only then (`bake.stage.Stage.version`).
BACKEND_MODULES = {"peel": "bake.raytrace.peel"}


def along_engine(scene: RayScene, backend: str, resolution: int | None = None,
                 distance: float = math.inf) -> AlongEngine:
    """The shared-direction engine of an optional backend (BACKEND_MODULES: "peel", the depth-peel engine
    of `scene`'s triangles, `resolution` pixels across the scene's largest side, else h = D / 16 for the
    stage's cutoff `distance`), built once per (backend, resolution, distance)."""
    key = (backend, resolution, distance)
    if key not in scene.engines:
        module = importlib.import_module(BACKEND_MODULES[backend])
        scene.engines[key] = module.Engine(scene.vertices, scene.faces, resolution, front=scene.front,
                                           distance=distance)
    return scene.engines[key]


def _front(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Per face: the geometric normal (v1 - v0) x (v2 - v0), negated where it disagrees with the sum of the
    face's vertex normals (`RayScene.front`)."""
    geo = face_cross(vertices, faces)
    side = np.einsum("ij,ij->i", geo, normals[faces].sum(axis=1))
    return np.where((side < 0)[:, None], -geo, geo)


def closed_triangles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per face (m, 3): whether its connected piece is a closed surface (`closed_pieces`)."""
    return closed_pieces(vertices, faces) >= 0


def closed_pieces(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per face (m, 3): its closed piece (a number from 0, per connected piece), or -1 where its piece is
    open. A face's connected piece (faces joined by edges, as pairs of positions) is a
    closed surface, every edge of the piece shared by an even number of faces. A box is closed even with
    split normals, and each of several boxes in one mesh on its own, and so are boxes touching along
    edges (a crate's battens: such edges have four faces); a table top, an awning or a tessellated ground
    is open (its border edges have one face), however many of its edges are interior. Coincident faces
    (the two sides of a double-sided card, stored as a face and its reverse) count once, so a card stays
    open: a point in front of it is not inside because half its rays meet the reverse face first."""
    corners = positions(vertices)[faces]
    ends = corners[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    ends.sort(axis=1)
    _, edge, uses = np.unique(ends[:, 0] * np.int64(len(vertices)) + ends[:, 1], return_inverse=True,
                              return_counts=True)
    edge = edge.ravel()
    if len(faces):  # edge uses over distinct faces: a face and its coincident copies count once
        _, first = np.unique(np.sort(corners, axis=1), axis=0, return_index=True)
        distinct = np.zeros(len(faces), bool)
        distinct[first] = True
        uses = np.bincount(edge, weights=np.repeat(distinct, 3), minlength=len(uses)).astype(np.int64)
    face = np.repeat(np.arange(len(faces)), 3)
    # Faces and edges as one bipartite graph: its components are the mesh's connected pieces.
    m = len(faces)
    graph = sparse.csr_matrix((np.ones(len(edge)), (face, m + edge)), shape=(m + len(uses), m + len(uses)))
    _, piece = csgraph.connected_components(graph, directed=False)
    open_piece = np.zeros(piece.max(initial=-1) + 1, bool)
    np.logical_or.at(open_piece, piece[face], uses[edge] % 2 == 1)
    number = np.cumsum(~open_piece) - 1
    return np.where(open_piece, -1, number)[piece[:m]]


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


#: The contact window around each ray's origin, in origin offsets (`offset_step`): from half an offset
#: behind it (its own surface lies a whole offset behind) to CONTACT_AHEAD ahead. A surface crossing the
#: ray there is one the origin lies on (a wall's foot on the floor), judged by `contacts`.
CONTACT_BEHIND, CONTACT_AHEAD = np.float32(0.5), np.float32(2.0)
#: How many surfaces through one origin a ray is carried past (a corner of three planes needs three).
CONTACT_ROUNDS = 4


def _window(origins: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per ray origin (n, 3) float32: (how far behind, how far ahead) its contact window reaches."""
    step = offset_step(np.abs(np.asarray(origins, np.float32)).max(axis=1))
    return CONTACT_BEHIND * step, CONTACT_AHEAD * step


def _in_contact(scene: RayScene, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Whether a surface crosses each ray within its contact window: one short occlusion query over the
    longest window (a longer one only sends more rays to `contacts`, which is exact)."""
    behind, ahead = _window(origins)
    if not len(origins):
        return np.zeros(0, bool)
    start = (origins - dirs * behind[:, None]).astype(np.float32)
    return scene.engine.occluded(start, dirs, float((behind + ahead).max()))


def contacts(scene: RayScene, origins: np.ndarray, dirs: np.ndarray,
             limit: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(first-hit distance capped at `limit`, triangle or -1, whether that hit is a contact) per ray under
    the one contact rule of every query (the depth peel's too). A surface crossing the ray within its
    contact window (Embree, like Cycles, may report t ~ 0 either way, or not at all, for a ray from a point
    on a surface: a wall's foot vertex lies on the floor's plane) is one the origin lies on: it counts only
    where the ray goes into something there. Into an open surface is into its front (dir . front < 0,
    the peel's rule). Into a closed piece is where the ray is inside it just past the crossing (asked
    again unbounded, its first hit is that piece's back face): the face the engine names at an edge or a
    corner says nothing (a ray grazing a crate's edge enters the front of one face and stays outside),
    and a crossing named on an open surface may be where a closed piece begins too (a crate's foot on the
    floor). Leaving one solid into another it overlaps is not going into (a buried point stays buried).
    A crossing the ray goes into nothing at is passed, up to CONTACT_ROUNDS of them; past the window,
    hits are the engine's as they are."""
    n = len(origins)
    cap = np.float32(min(float(limit), float(MISS)))
    behind, ahead = _window(origins)
    step = behind / CONTACT_BEHIND
    t, prim, touching = np.full(n, cap, np.float32), np.full(n, -1, np.int64), np.zeros(n, bool)
    at = -behind  # where each ray's current segment starts, along it from its origin
    todo = np.arange(n)
    reach = float(min(float(limit) + float(behind.max(initial=0)), float(MISS)))
    for round_ in range(CONTACT_ROUNDS + 1):
        if not todo.size:
            break
        seg, tri = scene.engine.intersect((origins[todo] + dirs[todo] * at[todo, None]).astype(np.float32),
                                          dirs[todo], reach)
        crossing = at[todo] + seg
        found = (tri >= 0) & (crossing < cap)
        contact = found & (crossing < ahead[todo]) & (round_ < CONTACT_ROUNDS)
        done = todo[~contact]
        t[done] = np.where(found[~contact], np.maximum(crossing[~contact], 0), cap)
        prim[done] = np.where(found[~contact], tri[~contact], -1)
        todo, crossing, tri = todo[contact], crossing[contact], tri[contact]
        past = crossing + step[todo] / 4  # just past the crossing
        into = (scene.piece[tri] < 0) & (np.einsum("ij,ij->i", dirs[todo], scene.front[tri]) < 0)
        if (~into).any():
            c = np.flatnonzero(~into)
            after = scene.engine.intersect((origins[todo[c]] + dirs[todo[c]] * past[c, None]).astype(np.float32),
                                           dirs[todo[c]], math.inf)[1]
            same = (scene.piece[tri[c]] < 0) | (scene.piece[np.maximum(after, 0)] == scene.piece[tri[c]])
            into[c] = back_faces(scene, dirs[todo[c]], after) & same
        hit = todo[into]
        t[hit], prim[hit], touching[hit] = np.maximum(crossing[into], 0), tri[into], True
        at[todo[~into]] = past[~into]
        todo = todo[~into]
    return t, prim, touching


def _intersect(scene: RayScene, origins: np.ndarray, dirs: np.ndarray,
               limit: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`intersect` and whether each hit is a contact (`contacts`)."""
    near = _in_contact(scene, origins, dirs)
    n = len(origins)
    t, prim, touching = np.empty(n, np.float32), np.empty(n, np.int32), np.zeros(n, bool)
    # A ray in contact is asked by `contacts` alone: a query of its own here would be thrown away (from
    # points on a surface, nearly every ray is one).
    far, idx = np.flatnonzero(~near), np.flatnonzero(near)
    if far.size:
        t[far], prim[far] = scene.engine.intersect(origins[far], dirs[far], limit)
    if idx.size:
        t[idx], prim[idx], touching[idx] = contacts(scene, origins[idx], dirs[idx], limit)
    return t, prim, touching


def intersect(scene: RayScene, origins: np.ndarray, dirs: np.ndarray, limit: float) -> tuple[np.ndarray, np.ndarray]:
    """(first-hit distance capped at `limit`, the triangle hit or -1) per ray, under the contact rule
    (`contacts`). origins: (n, 3) float32 in the scene's frame; dirs: (n, 3) unit float32; limit: world
    units (inf ok)."""
    return _intersect(scene, origins, dirs, limit)[:2]


#: Barycentric weights of the points of a face that must all go into a surface at once for it to be covered:
#: its centroid and a point near each corner (a big floor triangle partly under a wall is not covered).
_COVER_POINTS = np.array([[1 / 3, 1 / 3, 1 / 3], [0.8, 0.1, 0.1], [0.1, 0.8, 0.1], [0.1, 0.1, 0.8]])


def covered_faces(scene: RayScene, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Per face of a receiver (world vertices (n, 3), faces (m, 3), vertex normals (n, 3)): whether it lies
    flat on another surface, facing into it (a wall's bottom on the floor, a crate's on the ground, open or
    closed), bool (m,): rays from its centroid and from near each corner along its front all go into a
    surface at once under the contact rule. Nothing sees such a face; a texel of it read beside the face
    above would carry its open-space AO into the contact, and its texels, inside what it lies on, would
    have nothing to be filled from."""
    if not len(faces):
        return np.zeros(0, bool)
    front = _front(np.asarray(vertices, np.float64), faces, np.asarray(normals, np.float64))
    length = np.linalg.norm(front, axis=1, keepdims=True)
    dirs = np.where(length > 0, front / np.maximum(length, 1e-300), 0).astype(np.float32)
    corners = np.asarray(vertices, np.float64)[faces]  # (m, 3, 3)
    points = scene.to_local(np.einsum("kc,mcx->mkx", _COVER_POINTS, corners).reshape(-1, 3))
    k = len(_COVER_POINTS)
    _, ahead = _window(points)
    _, prim, touching = _intersect(scene, points, np.repeat(dirs, k, axis=0), float(ahead.max()))
    return (touching & (prim >= 0)).reshape(-1, k).all(axis=1) & (length[:, 0] > 0)


def first_hit(scene: RayScene, origins: np.ndarray, dirs: np.ndarray, limit: float) -> np.ndarray:
    """Distance to the first hit along each ray, capped at `limit` (no hit within it: `limit`), under the
    contact rule: the rays a surface crosses near their origin are asked by `contacts`, the others by the
    engine's distance query.

    origins: (n, 3) float32 in the scene's frame; dirs: (n, 3) unit float32; limit: world units (inf ok).
    """
    near = _in_contact(scene, origins, dirs)
    t = np.empty(len(origins), np.float32)
    far = np.flatnonzero(~near)
    t[far] = scene.engine.first_hit(origins[far], dirs[far], limit)
    idx = np.flatnonzero(near)
    if idx.size:
        t[idx] = contacts(scene, origins[idx], dirs[idx], limit)[0]
    return t


def occluded(scene: RayScene, origins: np.ndarray, dirs: np.ndarray, limit: float) -> np.ndarray:
    """Whether each ray hits anything within `limit` world units, bool (n,), under the contact rule: the
    rays a surface crosses near their origin are asked by `contacts`, the others by the engine's occlusion
    query."""
    near = _in_contact(scene, origins, dirs)
    out = np.empty(len(origins), bool)
    far = np.flatnonzero(~near)
    out[far] = scene.engine.occluded(origins[far], dirs[far], limit)
    idx = np.flatnonzero(near)
    if idx.size:
        out[idx] = contacts(scene, origins[idx], dirs[idx], limit)[1] >= 0
    return out


def any_back_faces(scene: RayScene, dirs: np.ndarray, prim: np.ndarray) -> np.ndarray:
    """Whether each hit (triangle `prim`, -1 for none, along `dirs` of the same shape + (3,)) is the back
    (dir . front > 0) of a triangle, open or closed."""
    hit = prim >= 0
    back = np.zeros(prim.shape, bool)
    back[hit] = np.einsum("ij,ij->i", dirs[hit], scene.front[prim[hit]]) > 0
    return back


def back_faces(scene: RayScene, dirs: np.ndarray, prim: np.ndarray) -> np.ndarray:
    """Whether each hit (as `any_back_faces`) is the back of a closed triangle."""
    return any_back_faces(scene, dirs, prim) & (scene.piece[np.maximum(prim, 0)] >= 0)


#: Hemisphere rays from a point that must all first meet back faces for it to lie under a piece (`under_piece`).
UNDER_RAYS = 8


def under_piece(scene: RayScene, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, int]:
    """Per surface point, from UNDER_RAYS rays each (origins (n UNDER_RAYS, 3) float32, scene frame, just
    off the surface; unit hemisphere directions; point-major): whether every one first meets a back face,
    open or closed. A point under a wall or a block standing on (or through) its surface is, an open
    shell's (a wall's faces with no bottom) too, which the closed-piece rule of `hits` cannot tell; one
    under a one-sided roof sees a wall's front or the sky somewhere. Nobody sees such a point
    (lightmapper.h and Unity's backface test judge texels by the back faces their rays meet likewise);
    and the rays cast."""
    org, way = origins.reshape(-1, UNDER_RAYS, 3), dirs.reshape(-1, UNDER_RAYS, 3)
    under, cast = np.ones(len(org), bool), 0
    for k in range(UNDER_RAYS):  # ray k only from the points all of whose rays so far met back faces
        idx = np.flatnonzero(under)
        if not idx.size:
            break
        _, prim = intersect(scene, org[idx, k], way[idx, k], math.inf)
        under[idx] = any_back_faces(scene, way[idx, k], prim)
        cast += idx.size
    return under, cast


def hits(scene: RayScene, origins: np.ndarray, dirs: np.ndarray, limit: float) -> tuple[np.ndarray, np.ndarray]:
    """Per ray: the distance to its first hit, capped at `limit` (as `first_hit`), and whether that hit is
    the back (dir . front > 0) of a closed triangle (one intersect query).

    A ray from outside a closed surface reaches its front first, so a closed back face seen first says the
    origin is inside geometry (lightmapper.h, Unity's backFaceTolerance). The back of an open surface is
    seen from outside (under a one-sided table top), so it is no evidence of inside.
    """
    t, prim, touching = _intersect(scene, origins, dirs, limit)
    return t, back_faces(scene, dirs, prim) & ~touching


def hits_along(scene: RayScene, points: np.ndarray, dirs: np.ndarray, limit: float,
               normals: np.ndarray | None = None, backend: str = "ray", resolution: int | None = None,
               distance: float = math.inf) -> tuple[np.ndarray, np.ndarray]:
    """`hits` of each point (n, 3) (scene frame) along each shared direction (k, 3): (t, back), each (n, k),
    answered by `along_engine(scene, backend, resolution, distance)`. normals (n, 3): the receivers' surface
    normals (a rasterising backend may leave directions below a receiver's horizon unresolved)."""
    if backend in BACKEND_MODULES:  # the peel counts a surface through the receiver by the same rule already
        t, prim = along_engine(scene, backend, resolution, distance).intersect_along(points, dirs, limit, normals)
        return t, back_faces(scene, np.broadcast_to(np.asarray(dirs, np.float32), prim.shape + (3,)), prim)
    n, k = len(points), len(dirs)  # the scene's own engine: independent rays along the shared directions
    t, back = hits(scene, np.repeat(np.asarray(points, np.float32), k, axis=0),
                   np.tile(np.asarray(dirs, np.float32), (n, 1)), limit)
    return t.reshape(n, k), back.reshape(n, k)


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
