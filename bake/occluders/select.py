"""Choose what occludes: keep the sources' pieces whose absence would let the HZB see farther, leave out the
rest (leaving triangles out never makes a false cull, only fewer culls).

A piece is a connected component of one source object's mesh, by index, before welding (the boxes a wall
is built from, a ground grid, one quad of a mesh stored face by face). The HZB culls with the farthest
depth of a tile (`bake.visibility.hzb.build_pyramid`): a pixel is *critical* in a sample view (`bake.visibility.views.cameras`,
eye height over the ground, a seed of the stage's own) when its first piece hides something farther than
the farthest source depth of its TILE x TILE tile: without that piece the tile would see farther and cull
less. Pixels where the piece lies in front of nearer things (an ornament on a wall, a post before a
facade) or where the tile sees the sky anyway are not critical. Pieces are ranked by critical pixels per
triangle (a triangle costs the same to render wherever it is), the best kept up to `share` of all
critical pixels; then the kept set is rendered and, where its depth is farther than the source tile's
(holes that pieces left out together open), the missing first pieces are added, a few rounds.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..visibility import hzb, views
from ..raytrace import rays
from .simplify import piece_triangles

#: A ray is continued past its first piece at most this many times (entering and leaving its own solid).
CONTINUATIONS = 4
#: Sample views' resolution (pixels): enough to see a window frame from across a square.
SIZE = (160, 90)
#: Rounds of adding the first pieces of pixels the kept set opened.
FILL_ROUNDS = 3
#: Relative depth slack of "farther" (float rounding of two renders of one surface).
SLACK = 1e-4


@dataclass
class Views:
    """Per sample view (pixels row-major, SIZE): the first source piece (-1: none), and the farthest source
    view depth of the pixel's tile (+inf: the tile sees past the sources)."""

    first: list[np.ndarray]
    tile_far: list[np.ndarray]


def _tile_far(depth: np.ndarray, tile: int) -> np.ndarray:
    """Per pixel of a view depth (H, W): the farthest depth of its tile of the max pyramid (level log2 tile)."""
    level = hzb.build_pyramid(depth)[tile.bit_length() - 1]
    h, w = depth.shape
    return np.repeat(np.repeat(level, tile, axis=0), tile, axis=1)[:h, :w].ravel()


def _hit_beyond(scene: rays.RayScene, org: np.ndarray, dirs: np.ndarray, along: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Each ray's next hit past distance `along` (k,) from its world origin (org (k, 3), float32 unit dirs):
    its distance from the origin and the triangle hit (-1: none, distance about rays.MISS). The ray starts
    the origin offset of its magnitude past `along` (`rays.offset_step`), as any ray leaves a surface."""
    local = scene.to_local(org + dirs * along[:, None])
    step = rays.offset_step(np.abs(local).max(axis=1))
    t, prim = scene.engine.intersect(local + dirs * step[:, None], dirs, rays.MISS)
    return along + step + t, prim


def _critical_view(scene: rays.RayScene, piece: np.ndarray, view: np.ndarray, tile: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One sample view's first piece per pixel (-1: none), its tile's farthest source depth per pixel, and
    the first piece of each critical pixel."""
    w, h = SIZE
    org, dirs, cos = hzb.pixel_rays(view, hzb.perspective(views.FOV, w / h, views.NEAR), w, h)
    dirs = dirs.astype(np.float32)
    t, prim = scene.engine.intersect(scene.to_local(org), dirs, rays.MISS)
    first = np.where(prim >= 0, piece[np.maximum(prim, 0)], -1)
    depth = np.where(prim >= 0, t * cos, np.inf)
    # Behind the first piece: the next other piece's depth; nothing (the sky, or a ray that stays in its
    # own piece's solid for every continuation) is -inf: no object stands behind the last surface.
    behind = np.full(len(prim), -np.inf)
    along = np.where(prim >= 0, t, 0.0).astype(np.float64)
    active = np.flatnonzero(prim >= 0)
    for _ in range(CONTINUATIONS):
        if not len(active):
            break
        next_at, p2 = _hit_beyond(scene, org[active], dirs[active], along[active])
        hit = p2 >= 0
        other = hit & (piece[np.maximum(p2, 0)] != first[active])
        # The back of another closed piece: the ray was inside it since it left the last surface (an
        # ornament flush on a wall, whose back face the wall's front coincides with).
        entered = np.where(rays.back_faces(scene, dirs[active], p2), along[active], next_at)
        behind[active[other]] = entered[other] * cos[active[other]]
        same = hit & ~other
        along[active[same]] = next_at[same]
        active = active[same]
    far = _tile_far(depth.reshape(h, w), tile)
    return first, far, first[behind > far * (1 + SLACK)]


def critical_pixels(scene: rays.RayScene, piece: np.ndarray, cams: list[np.ndarray], tile: int, jobs: int = 1
                    ) -> tuple[np.ndarray, Views]:
    """Per piece (pieces,): its critical pixels over the sample views `cams` (module docstring), and the
    views' first pieces and tile depths. scene: the sources' triangles, `piece` the piece of each; views
    on `jobs` threads (results do not depend on it)."""
    per_view = rays.parallel_map(lambda view: _critical_view(scene, piece, view, tile), cams, jobs)
    out = np.zeros(int(piece.max(initial=-1)) + 1, np.int64)
    for _, _, critical in per_view:
        np.add.at(out, critical, 1)
    return out, Views([v[0] for v in per_view], [v[1] for v in per_view])


def best_per_triangle(critical: np.ndarray, triangles: np.ndarray, share: float) -> np.ndarray:
    """Per piece: whether it is among the pieces that, the most critical pixels per triangle first, hold
    `share` of all critical pixels (ties broken by piece index; a piece with none never)."""
    order = np.lexsort((np.arange(len(critical)), -critical / np.maximum(triangles, 1)))
    before = np.cumsum(critical[order]) - critical[order]  # held by the pieces ranked above
    keep = np.zeros(len(critical), bool)
    keep[order] = (before < share * critical.sum()) & (critical[order] > 0)
    return keep


def _holes_view(visual: rays.RayScene, kept: rays.RayScene | None, keep: np.ndarray, view: np.ndarray,
                first: np.ndarray, far: np.ndarray) -> np.ndarray:
    """The first pieces (not kept) of one view's pixels where the kept pieces' depth is farther than the
    source tile's and a source surface lies between the two."""
    w, h = SIZE
    proj = hzb.perspective(views.FOV, w / h, views.NEAR)
    depth = hzb.render(kept, view, proj, w, h)[0].ravel().astype(np.float64) if kept else np.full(w * h, np.inf)
    hole = np.flatnonzero((first >= 0) & (depth > far * (1 + SLACK)) & ~keep[np.maximum(first, 0)])
    if not len(hole):
        return hole
    org, dirs, cos = hzb.pixel_rays(view, proj, w, h)
    org, dirs, cos = org[hole], dirs[hole].astype(np.float32), cos[hole]
    along = far[hole] * (1 + SLACK) / cos
    onto = np.zeros(len(hole), bool)
    active = np.arange(len(hole))
    # From the tile's depth itself, not `_hit_beyond` (no offset first): a surface just past it counts.
    for _ in range(CONTINUATIONS):  # past the backs of closed pieces: from inside a solid, its far side
        t, prim = visual.engine.intersect(visual.to_local(org[active] + dirs[active] * along[active, None]),
                                          dirs[active], rays.MISS)
        inside = rays.back_faces(visual, dirs[active], prim)
        onto[active] = (prim >= 0) & ~inside & ((along[active] + t) * cos[active] < depth[hole[active]])
        step = rays.offset_step(np.abs(visual.to_local(org[active])).max(axis=1) + along[active])
        along[active] += np.where(inside, t + step, 0.0)
        active = active[inside]
        if not len(active):
            break
    return first[hole[onto]]


def fill_holes(visual: rays.RayScene, vertices: np.ndarray, faces: np.ndarray, piece: np.ndarray, keep: np.ndarray,
               triangles: np.ndarray, share: float, cams: list[np.ndarray], seen: Views, jobs: int = 1) -> np.ndarray:
    """`keep` (per piece) with pieces added where the kept pieces open a hole onto a source surface
    (`_holes_view`): per round, the most hole pixels per triangle (`triangles` per piece) up to `share` of
    the round's hole pixels (FILL_ROUNDS rounds; views on `jobs` threads)."""
    keep = keep.copy()
    for _ in range(FILL_ROUNDS):
        chosen = faces[keep[piece]]
        kept = rays.build_scene([(vertices, chosen, np.tile([0.0, 0.0, 1.0], (len(vertices), 1)))]) \
            if len(chosen) else None
        holes = np.zeros(len(keep), np.int64)
        for found in rays.parallel_map(lambda k: _holes_view(visual, kept, keep, cams[k], seen.first[k],
                                                             seen.tile_far[k]), range(len(cams)), jobs):
            np.add.at(holes, found, 1)
        if not holes.any():
            break
        keep |= best_per_triangle(holes, triangles, share)
    return keep


def choose(visual: rays.RayScene, vertices: np.ndarray, faces: np.ndarray, piece: np.ndarray, cams: list[np.ndarray],
           tile: int, share: float, jobs: int = 1, cost: np.ndarray | None = None) -> np.ndarray:
    """Per piece (`piece` per face of the sources `faces` over `vertices`, world): whether it occludes
    (module docstring): the most critical per triangle (`cost` per piece, default its triangles after the
    exact merge, `piece_triangles`) up to `share`, holes filled; views on `jobs` threads (results do not
    depend on it)."""
    critical, seen = critical_pixels(visual, piece, cams, tile, jobs)
    cost = piece_triangles(vertices, faces, piece) if cost is None else cost
    keep = best_per_triangle(critical, cost, share)
    return fill_holes(visual, vertices, faces, piece, keep, cost, share, cams, seen, jobs)
