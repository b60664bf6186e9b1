"""Inner boxes for closed detail: a closed piece whose triangles cost more than a box (a baluster, a lantern,
a carved post) occludes as the largest axis-aligned box found inside the level's solids within its bounds,
12 triangles, when that box keeps most of the piece's silhouette (the "inner hull" family of conservative
occluder proxies; docs/references.md, "Occluders").

Per piece: a GRID^3 lattice of points over its bounds, each inside a solid when most of 6 axis rays first
meet the back of a closed surface (`rays.hits`); from the inside point nearest the bounds' centre, the box of
lattice cells grows one face at a time while the next slab is all inside (a compiled loop). The box spans
the grown cells' centres, so it stays within the solid between the lattice points; it is then proven as
every occluder triangle is (`simplify.front_distance` at its surface samples within the tolerance) and
dropped if it fails. A box covering less than MIN_COVER of the piece's bounds on each of its three axis
views is not offered: it would trade too much of the piece's silhouette for its triangles.
"""
from __future__ import annotations

import numpy as np

from ..compiled import compiled
from ..raytrace import rays
from ..visibility import hzb, views as views_mod
from .simplify import _samples, front_distance, seen_through

#: Lattice points per axis over a piece's bounds.
GRID = 7
#: Triangles of a box.
BOX_TRIANGLES = 12
#: The least share of a piece's bounds the box must cover seen along each axis.
MIN_COVER = 0.3

_AXES = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.float32)
_BOX_FACES = np.array([[0, 3, 2], [0, 1, 3], [4, 7, 5], [4, 6, 7], [0, 5, 1], [0, 4, 5],
                       [2, 7, 6], [2, 3, 7], [0, 6, 4], [0, 2, 6], [1, 7, 3], [1, 5, 7]])


def box_mesh(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed outward-wound triangle meshes of AABBs (B, 2, 3): vertices (8B, 3), faces (12B, 3)."""
    bits = (np.arange(8)[:, None] >> np.array([2, 1, 0])) & 1  # corner k: x bit 2, y bit 1, z bit 0
    verts = np.where(bits[None].astype(bool), boxes[:, None, 1], boxes[:, None, 0]).reshape(-1, 3)
    faces = (_BOX_FACES[None] + 8 * np.arange(len(boxes))[:, None, None]).reshape(-1, 3)
    return verts, faces


@compiled
def _grow(inside, seed):  # pragma: no cover
    """Per piece (P, G, G, G) inside lattice and seed cell (P, 3) (-1: none): the grown box's first and last
    cells (P, 2, 3); a face of the box moves out while the slab beyond it is all inside."""
    n, g = inside.shape[0], inside.shape[1]
    out = np.full((n, 2, 3), -1, np.int64)
    for p in range(n):
        if seed[p, 0] < 0:
            continue
        lo = seed[p].copy()
        hi = seed[p].copy()
        grew = True
        while grew:
            grew = False
            for axis in range(3):
                for side in range(2):
                    at = lo[axis] - 1 if side == 0 else hi[axis] + 1
                    if at < 0 or at >= g:
                        continue
                    ok = True
                    a0, a1 = (axis + 1) % 3, (axis + 2) % 3
                    for i in range(lo[a0], hi[a0] + 1):
                        for j in range(lo[a1], hi[a1] + 1):
                            c = np.empty(3, np.int64)
                            c[axis], c[a0], c[a1] = at, i, j
                            if not inside[p, c[0], c[1], c[2]]:
                                ok = False
                                break
                        if not ok:
                            break
                    if ok:
                        if side == 0:
                            lo[axis] = at
                        else:
                            hi[axis] = at
                        grew = True
        out[p, 0], out[p, 1] = lo, hi
    return out


def inner_boxes(scene: rays.RayScene, bounds: np.ndarray, tolerance: float, jobs: int = 1,
                views: list[np.ndarray] = (), pixels: tuple[int, int] = (160, 90)) -> tuple[np.ndarray, np.ndarray]:
    """(boxes (P, 2, 3) world, ok (P,)) inside the solids of `scene` within each piece's world `bounds`
    (P, 2, 3) (module docstring); ok says the box was found, covers MIN_COVER and passed the proof: at its
    surface samples and, from sample `views` (`pixels` wide and high), in image space (`simplify.seen_through`: a
    slit the box closes)."""
    n = len(bounds)
    boxes = np.zeros((n, 2, 3))
    if not n:
        return boxes, np.zeros(0, bool)
    t = (np.arange(GRID) + 0.5) / GRID
    lattice = np.stack(np.meshgrid(t, t, t, indexing="ij"), axis=-1).reshape(-1, 3)  # (G^3, 3) in [0, 1]
    size = bounds[:, 1] - bounds[:, 0]
    pts = bounds[:, None, 0] + lattice[None] * size[:, None]  # (P, G^3, 3)
    local = scene.to_local(pts.reshape(-1, 3))
    k = len(_AXES)

    def back_share(i: int) -> np.ndarray:
        block = local[i:i + (1 << 15)]
        _, back = rays.hits(scene, np.repeat(block, k, axis=0), np.tile(_AXES, (len(block), 1)), rays.MISS)
        return back.reshape(-1, k).mean(axis=1)

    share = np.concatenate(rays.parallel_map(back_share, range(0, len(local), 1 << 15), jobs))
    inside = (share > 0.5).reshape(n, GRID, GRID, GRID)
    centre = np.array([(GRID - 1) / 2.0] * 3)
    cells = np.stack(np.meshgrid(*[np.arange(GRID)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    dist = np.where(inside.reshape(n, -1), ((cells - centre) ** 2).sum(axis=1)[None], np.inf)
    best = dist.argmin(axis=1)
    seed = np.where(np.isfinite(dist.min(axis=1))[:, None], cells[best], -1)
    grown = _grow(inside, seed.astype(np.int64))
    found = grown[:, 0, 0] >= 0
    step = size / GRID
    boxes = bounds[:, None, 0] + (grown + 0.5) * step[:, None]
    extent = boxes[:, 1] - boxes[:, 0]
    cover = extent / np.maximum(size, 1e-30)
    silhouette = np.stack([cover[:, 1] * cover[:, 2], cover[:, 0] * cover[:, 2], cover[:, 0] * cover[:, 1]], axis=1)
    ok = found & (extent > 0).all(axis=1) & (silhouette >= MIN_COVER).all(axis=1)
    if ok.any():
        v, f = box_mesh(boxes[ok])
        p, nrm = _samples(v, f)
        # Rays as long as the largest piece: a sample deep in a solid sees its walls only that far.
        reach = float(np.linalg.norm(size[ok], axis=1).max()) + 4.0 * tolerance
        far = front_distance(scene, p, nrm, reach, jobs=jobs)
        worst = far.reshape(int(ok.sum()), -1).max(axis=1)
        if len(views):
            w, h = pixels
            proj = hzb.perspective(views_mod.FOV, w / h, views_mod.NEAR)
            depth = [d for d, _ in rays.parallel_map(
                lambda view: hzb.render(scene, view, proj, w, h, views_mod.NEAR), views, jobs)]
            owner = np.repeat(np.arange(int(ok.sum())), BOX_TRIANGLES)
            worst = np.maximum(worst, seen_through(v, f, owner, int(ok.sum()), views, depth, proj, pixels, jobs))
        ok[np.flatnonzero(ok)[worst > tolerance]] = False
    return boxes, ok
