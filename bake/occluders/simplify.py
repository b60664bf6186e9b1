"""Simplify the chosen occluder triangles inward-safe (meshoptimizer's simplifier with an absolute error
bound, pruning components smaller than it) and prove it conservative: no occluder surface may stand in
front of the visual surface it replaces by more than the tolerance, or the HZB would cull what is visible.

The simplifier's error is the distance the surface may move, either way: with half the tolerance the
result is within it by construction, and the proof judges every part anyway. It samples each triangle
the simplifier changed (its corners and the centroids of its 3 x 3 subdivision; one it left as it was is
the welded visual surface, within the weld's largest move) and measures, per sample, how far it stands
from the visual surface:
- inside: when most of 32 directions (a Sobol sphere net) first meet closed back faces, the sample is
  inside a solid, behind the surface: safe;
- otherwise the larger of the nearest front-face hit over those directions (a bulge in front of a wall;
  overestimated by some percent on a flat surface, which only makes the check stricter) and the
  nearest hit along the triangle's own normal, either way (a triangle bridging a doorway or a window
  is near the opening's edges but finds nothing along its normal: the gap is measured, not hidden).
A part (connected by shared vertices) that violates the tolerance is simplified again with a quarter of
the error, and failing that keeps its welded triangles, which are the visual surface itself.
"""
from __future__ import annotations

from dataclasses import dataclass

import meshoptimizer
import numpy as np

from ..visibility import hzb, views as views_mod
from ..raytrace import rays
from ..ao import sampling
from ..geometry import face_normals

#: Directions searched around each sample for the visual surface.
SEARCH_DIRECTIONS = 32
#: Points per block of the check (times SEARCH_DIRECTIONS rays).
BLOCK = 1 << 14


@dataclass
class Simplified:
    """The simplified mesh (over the input's vertices), and per part: triangles before and after, the worst
    measured violation (world units in front of the visual surface, 0 if none) and how many tries it took
    (0: kept as welded)."""

    faces: np.ndarray
    before: np.ndarray
    after: np.ndarray
    violation: np.ndarray
    tries: np.ndarray


#: Simplification modes: "exact" merges only what moves no surface (coplanar regions, collinear borders:
#: an error of EXACT_SHARE of the mesh's extent, float rounding); "bounded" also moves surfaces within a
#: share of the tolerance (ERRORS, tried in turn per part, capped at MAX_ERROR_SHARE of the extent). A
#: bounded collapse can close a hole or slit thinner than its error, which no distance bound forbids:
#: the proof's samples and sample views catch what they see, not every sub-pixel slit.
MODES = ("none", "exact", "bounded")
EXACT_SHARE = 1e-6
ERRORS = (0.5, 0.125)
MAX_ERROR_SHARE = 0.01


def _decimate(vertices: np.ndarray, faces: np.ndarray, error: float) -> np.ndarray:
    """meshoptimizer's simplification of faces (m, 3) as far as `error` (world units) allows; components
    smaller than it are pruned (leaving triangles out is always safe). Indices into `vertices`."""
    if not len(faces):
        return faces
    idx = np.ascontiguousarray(faces, np.uint32).ravel()
    out = np.zeros_like(idx)
    n = meshoptimizer.simplify(out, idx, np.ascontiguousarray(vertices, np.float32), target_index_count=3,
                               target_error=float(error), options=meshoptimizer.SIMPLIFY_ERROR_ABSOLUTE |
                               meshoptimizer.SIMPLIFY_PRUNE)
    return out[:n].reshape(-1, 3).astype(np.int64)


def piece_triangles(vertices: np.ndarray, faces: np.ndarray, piece: np.ndarray) -> np.ndarray:
    """Per piece (connected by index, `piece` per face): its triangles after the "exact" merge, what it
    costs as an occluder (a wall of 200 coplanar triangles costs 2)."""
    extent = float(np.ptp(vertices[faces.ravel()], axis=0).max()) if len(faces) else 0.0
    merged = _decimate(vertices, faces, EXACT_SHARE * extent)
    vertex_piece = np.zeros(len(vertices), np.int64)
    vertex_piece[faces.ravel()] = np.repeat(piece, 3)
    return np.bincount(vertex_piece[merged[:, 0]], minlength=int(piece.max(initial=-1)) + 1)


_GRID = sampling.triangle_grid(3)


def _samples(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sample points of triangles (corners, and the centroids of a 3 x 3 subdivision) and the unit normal
    of the triangle each lies on."""
    tri = vertices[faces]
    normal = face_normals(vertices, faces)
    grid = np.concatenate([np.eye(3), _GRID])
    pts = np.einsum("kc,mcd->mkd", grid, tri).reshape(-1, 3)
    return pts, np.repeat(normal, len(grid), axis=0)


def front_distance(scene: rays.RayScene, points: np.ndarray, normals: np.ndarray, limit: float,
                   seed: int = 0, jobs: int = 1) -> np.ndarray:
    """How far each point (n, 3), on a surface with unit normals (n, 3), stands in front of the visual
    surface of `scene` (module docstring); `limit` (world) when no visual surface is within it. Blocks of
    points run on `jobs` threads (results do not depend on it)."""
    if len(points) > BLOCK:  # in blocks: 32 rays per point would otherwise hold gigabytes at once
        return np.concatenate(rays.parallel_map(
            lambda i: front_distance(scene, points[i:i + BLOCK], normals[i:i + BLOCK], limit, seed),
            range(0, len(points), BLOCK), jobs))
    if not len(points):
        return np.zeros(0)
    net = sampling.sobol_net(SEARCH_DIRECTIONS, seed)
    dirs = sampling.sphere_directions(net, np.zeros((1, 1, 2)))
    k = len(dirs)
    local = scene.to_local(points)
    t, back = rays.hits(scene, np.repeat(local, k, axis=0), np.tile(dirs, (len(points), 1)), limit)
    t, back = t.reshape(-1, k).astype(np.float64), back.reshape(-1, k)
    inside = back.mean(axis=1) > 0.5
    near = np.where(back, limit, np.minimum(t, limit)).min(axis=1)
    along = np.full(len(points), float(limit))
    for side in (1.0, -1.0):
        ts, _ = rays.hits(scene, local, (side * normals).astype(np.float32), limit)
        along = np.minimum(along, ts.astype(np.float64))
    return np.where(inside, 0.0, np.minimum(np.maximum(near, along), limit))


def seen_through(vertices: np.ndarray, faces: np.ndarray, owner: np.ndarray, count: int, views: list[np.ndarray],
                 visual_depth: list[np.ndarray], proj: np.ndarray, size: tuple[int, int], jobs: int = 1) -> np.ndarray:
    """Per part (count,): the most its triangles (`owner` each) stand in front of the visual surface in
    the sample views (view depth of the visual scene per view, `visual_depth`; +inf where the visual
    scene shows nothing, so an occluder surface over a gap is infinitely far in front). It catches what
    surface samples can miss: a hole or slit thinner than the simplifier's error, closed, so a pixel that
    saw through it now sees the occluder. Views render on `jobs` threads (results do not depend on it)."""
    worst = np.zeros(count)
    if not len(faces):
        return worst
    scene = rays.build_scene([(vertices, faces, np.tile([0.0, 0.0, 1.0], (len(vertices), 1)))])
    w, h = size
    rendered = rays.parallel_map(lambda view: hzb.render(scene, view, proj, w, h, views_mod.NEAR), views, jobs)
    for (depth, prim), seen in zip(rendered, visual_depth):
        hit = prim >= 0
        np.maximum.at(worst, owner[prim[hit]], seen[hit] - depth[hit])
    return worst


def _kept_as_they_were(simple: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per triangle of `simple`: whether it is one of `faces` (the same corners in the same turn)."""
    def turned(tri: np.ndarray) -> np.ndarray:  # each triangle started at its smallest corner
        first = tri.argmin(axis=1)[:, None]
        return np.take_along_axis(tri, (first + np.arange(3)) % 3, axis=1)

    rows, inverse = np.unique(np.concatenate([turned(simple), turned(faces)]), axis=0, return_inverse=True)
    inverse = inverse.ravel()
    among = np.zeros(len(rows), bool)
    among[inverse[len(simple):]] = True
    return among[inverse[:len(simple)]]


def simplify(vertices: np.ndarray, faces: np.ndarray, part: np.ndarray, scene: rays.RayScene,
             tolerance: float, views: list[np.ndarray] = (), size: tuple[int, int] = (160, 90),
             mode: str = "exact", jobs: int = 1, welded: float = np.inf) -> Simplified:
    """Simplify `faces` (a part per face, by shared vertices, `part`) checked against the visual `scene` with
    `tolerance` (world units), at surface samples and, from the sample `views` (view matrices; `size`
    pixels), in image space (`seen_through`): all parts at once, then the parts that fail again with a
    smaller error, then the still failing ones kept as welded (`MODES`; "none" keeps every triangle).
    Vertices are shared with the input (meshoptimizer keeps them). welded: the farthest the weld moved
    a vertex of the input (`weld.weld`; a chain can take one beyond its tolerance); when under a quarter
    of `tolerance`, a triangle the simplifier left as it was is the visual surface and skips the surface
    samples (the image-space proof still sees it)."""
    count = int(part.max(initial=-1)) + 1
    # A level much smaller than the tolerance would lose every part to pruning: the error stays a small
    # share of the level's size too.
    extent = float(np.ptp(vertices[faces.ravel()], axis=0).max()) if len(faces) else 0.0
    vertex_part = np.zeros(len(vertices), np.int64)
    vertex_part[faces.ravel()] = np.repeat(part, 3)
    before = np.bincount(part, minlength=count)
    violation, tries = np.zeros(count), np.zeros(count, np.int64)
    kept = np.zeros(count, bool)
    done: list[np.ndarray] = []
    pending = np.ones(count, bool)
    w, h = size
    proj = hzb.perspective(views_mod.FOV, w / h, views_mod.NEAR)
    visual_depth = [d for d, _ in rays.parallel_map(lambda view: hzb.render(scene, view, proj, w, h, views_mod.NEAR),
                                                     views, jobs)]
    errors = {"none": (), "exact": (EXACT_SHARE * extent,),
              "bounded": tuple(min(share * tolerance, MAX_ERROR_SHARE * extent) for share in ERRORS)}[mode]
    for attempt, error in enumerate(errors, start=1):
        simple = _decimate(vertices, faces[pending[part]], error)
        owner = vertex_part[simple[:, 0]]
        check = ~_kept_as_they_were(simple, faces) if welded < tolerance / 4 else np.ones(len(simple), bool)
        pts, nrm = _samples(vertices, simple[check])
        far = front_distance(scene, pts, nrm, 4.0 * tolerance + 1e-9, jobs=jobs)
        worst = np.zeros(count)
        np.maximum.at(worst, np.repeat(owner[check], len(far) // max(int(check.sum()), 1)), far)
        worst = np.maximum(worst, seen_through(vertices, simple, owner, count, views, visual_depth, proj, size, jobs))
        ok = pending & (worst <= tolerance)
        violation[pending] = worst[pending]
        tries[ok] = attempt
        done.append(simple[ok[owner]])
        pending &= ~ok
        if not pending.any():
            break
    kept[pending] = True
    violation[pending] = 0.0  # kept as welded: the visual surface itself
    done.append(faces[kept[part]])
    out = np.concatenate(done) if done else np.zeros((0, 3), np.int64)
    after = np.bincount(vertex_part[out[:, 0]], minlength=count) if len(out) else np.zeros(count, np.int64)
    return Simplified(out, before, after, violation, tries)
