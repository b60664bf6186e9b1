"""Which receivers could be inside closed geometry, before any probe ray is cast.

A ray's first hit is a closed back face only if its origin is inside that closed surface (from outside,
a closed, consistently wound surface is entered through its front), and a point inside a closed piece is
inside the piece's box. So a receiver whose box (its footprint's, or its point) overlaps no closed piece's
box has a back-face fraction of exactly 0, and its probe rays are not cast. (The piece a receiver lies
on cannot be left out: real closed pieces pass through themselves, the market's buildings are boxes
joined along edges, and 22,525 of its wall texels were inside their own building's other boxes.) The
boxes are found through a uniform grid (numpy: each piece listed in the cells its box, grown by the
largest receiver's half size, touches; each receiver tested against the pieces of its centre's cell). On the market 78% of the lightmap texels still need the probe, on the
monastery 25%; there, 33 texels of 284k read 0 where the probe saw back faces from outside a box: faces
whose normals point into their piece.
"""
from __future__ import annotations

import numpy as np

from ..geometry import ranks
from ..raytrace.rays import RayScene

#: Grid cells per axis: about 2 per cube root of the pieces, at most 64.
_MAX_CELLS = 64
#: Receivers tested per block (memory: their candidate pairs).
_BLOCK = 1 << 16


def maybe_inside(scene: RayScene, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Per receiver box [lo, hi] ((n, 3) each, the scene's float32 frame; a point: lo = hi): whether it
    overlaps the box of a closed piece (`RayScene.piece_bounds`), bool (n,). The boxes are compared grown
    by 2^-16 of the scene's size, so rounding of the receivers' float32 frame never leaves one out."""
    lo, hi = np.asarray(lo, np.float64).reshape(-1, 3), np.asarray(hi, np.float64).reshape(-1, 3)
    n, bounds = len(lo), scene.piece_bounds.astype(np.float64)
    out = np.zeros(n, bool)
    if not len(bounds) or not n:
        return out
    eps = float(np.abs(bounds).max()) * 2.0 ** -16 + 1e-30
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    # A piece's box overlaps a receiver's only if it holds the receiver's centre once grown by the
    # largest receiver half size: listing it in every cell of that grown box finds it from the centre.
    grown = np.stack([bounds[:, 0] - half.max(axis=0) - eps, bounds[:, 1] + half.max(axis=0) + eps], axis=1)
    glo, ghi = grown[:, 0].min(axis=0), grown[:, 1].max(axis=0)
    cells = int(min(_MAX_CELLS, max(1, round(2 * len(bounds) ** (1 / 3)))))
    size = np.maximum(ghi - glo, 1e-30) / cells
    start, items = _grid(grown, glo, size, cells)
    for b in range(0, n, _BLOCK):
        c = _cell(centre[b:b + _BLOCK], glo, size, cells)
        first, count = start[c], start[c + 1] - start[c]
        owner = np.repeat(np.arange(len(c)), count)
        piece = items[ranks(count) + np.repeat(first, count)]
        r = owner + b
        ok = ((lo[r] - eps <= bounds[piece, 1]) & (hi[r] + eps >= bounds[piece, 0])).all(axis=1)
        out[r[ok]] = True
    return out


def _cell(points: np.ndarray, glo: np.ndarray, size: np.ndarray, cells: int) -> np.ndarray:
    """The grid cell (x fastest) of each point (n, 3), clamped to the grid."""
    i = np.clip(np.floor((points - glo) / size).astype(np.int64), 0, cells - 1)
    return (i[:, 2] * cells + i[:, 1]) * cells + i[:, 0]


def _grid(boxes: np.ndarray, glo: np.ndarray, size: np.ndarray, cells: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR lists (start (cells^3 + 1,), items) of the boxes (k, 2, 3) touching each cell."""
    i0 = np.clip(np.floor((boxes[:, 0] - glo) / size).astype(np.int64), 0, cells - 1)
    i1 = np.clip(np.floor((boxes[:, 1] - glo) / size).astype(np.int64), 0, cells - 1)
    span = i1 - i0 + 1
    count = span.prod(axis=1)
    box = np.repeat(np.arange(len(boxes)), count)
    k = ranks(count)  # the item's rank among its box's cells
    sx, sy = span[box, 0], span[box, 1]
    x, y, z = i0[box, 0] + k % sx, i0[box, 1] + (k // sx) % sy, i0[box, 2] + k // (sx * sy)
    cell = (z * cells + y) * cells + x
    order = np.argsort(cell, kind="stable")
    start = np.concatenate([[0], np.cumsum(np.bincount(cell, minlength=cells ** 3))])
    return start, box[order]
