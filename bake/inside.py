"""Which receivers could be inside closed geometry, before any probe ray is cast.

A ray's first hit is a closed back face only if its origin is inside that closed surface (from outside,
a closed, consistently wound surface is entered through its front), and a point inside a closed piece is
inside the piece's box. So a receiver whose box (its footprint's, or its point) overlaps no closed piece's
box has a back-face fraction of exactly 0, and its probe rays are not cast. (The piece a receiver lies
on cannot be left out: real closed pieces pass through themselves, the market's buildings are boxes
joined along edges, and 22,525 of its wall texels were inside their own building's other boxes.) The
boxes are found through a uniform grid: a compiled loop over receivers and the pieces listed in the
cells their box touches. On the market 78% of the lightmap texels still need the probe, on the
monastery 25%; there, 33 texels of 284k read 0 where the probe saw back faces from outside a box: faces
whose normals point into their piece.
"""
from __future__ import annotations

import numpy as np

from .compiled import compiled
from .rays import RayScene

#: Grid cells per axis: about 2 per cube root of the pieces (a piece lists itself in every cell its box
#: touches), at most 64.
_MAX_CELLS = 64


def maybe_inside(scene: RayScene, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Per receiver box [lo, hi] ((n, 3) each, the scene's float32 frame; a point: lo = hi): whether it
    overlaps the box of a closed piece (`RayScene.piece_bounds`), bool (n,). The boxes are compared grown
    by 2^-16 of the scene's size, so rounding of the receivers' float32 frame never leaves one out."""
    n, bounds = len(lo), scene.piece_bounds
    if not len(bounds) or not n:
        return np.zeros(n, bool)
    glo, ghi = bounds[:, 0].min(axis=0).astype(np.float64), bounds[:, 1].max(axis=0).astype(np.float64)
    eps = float(np.abs(np.concatenate([glo, ghi])).max()) * 2.0 ** -16 + 1e-30
    cells = int(min(_MAX_CELLS, max(1, round(2 * len(bounds) ** (1 / 3)))))
    size = np.maximum(ghi - glo, 1e-30) / cells
    start, items = _grid(bounds.astype(np.float64), glo, size, cells)
    out = np.zeros(n, bool)
    _query(np.asarray(lo, np.float64), np.asarray(hi, np.float64), bounds.astype(np.float64), glo, size, cells,
           start, items, eps, out)
    return out


@compiled
def _grid(bounds, glo, size, cells):  # pragma: no cover
    """CSR lists of the pieces whose box touches each cell (x fastest)."""
    count = np.zeros(cells ** 3 + 1, np.int64)
    i0, i1 = np.empty(3, np.int64), np.empty(3, np.int64)
    for p in range(len(bounds)):
        for d in range(3):  # the cells the box touches, clamped to the grid
            i0[d] = min(max(int(np.floor((bounds[p, 0, d] - glo[d]) / size[d])), 0), cells - 1)
            i1[d] = min(max(int(np.floor((bounds[p, 1, d] - glo[d]) / size[d])), 0), cells - 1)
        for z in range(i0[2], i1[2] + 1):
            for y in range(i0[1], i1[1] + 1):
                for x in range(i0[0], i1[0] + 1):
                    count[(z * cells + y) * cells + x + 1] += 1
    start = np.cumsum(count)
    fill = start[:-1].copy()
    items = np.empty(start[-1], np.int64)
    for p in range(len(bounds)):
        for d in range(3):
            i0[d] = min(max(int(np.floor((bounds[p, 0, d] - glo[d]) / size[d])), 0), cells - 1)
            i1[d] = min(max(int(np.floor((bounds[p, 1, d] - glo[d]) / size[d])), 0), cells - 1)
        for z in range(i0[2], i1[2] + 1):
            for y in range(i0[1], i1[1] + 1):
                for x in range(i0[0], i1[0] + 1):
                    c = (z * cells + y) * cells + x
                    items[fill[c]] = p
                    fill[c] += 1
    return start, items


@compiled
def _query(lo, hi, bounds, glo, size, cells, start, items, eps, out):  # pragma: no cover
    i0, i1 = np.empty(3, np.int64), np.empty(3, np.int64)
    for r in range(len(lo)):
        for d in range(3):
            i0[d] = min(max(int(np.floor((lo[r, d] - eps - glo[d]) / size[d])), 0), cells - 1)
            i1[d] = min(max(int(np.floor((hi[r, d] + eps - glo[d]) / size[d])), 0), cells - 1)
        found = False
        for z in range(i0[2], i1[2] + 1):
            for y in range(i0[1], i1[1] + 1):
                for x in range(i0[0], i1[0] + 1):
                    c = (z * cells + y) * cells + x
                    for k in range(start[c], start[c + 1]):
                        p = items[k]
                        if (lo[r, 0] - eps <= bounds[p, 1, 0] and hi[r, 0] + eps >= bounds[p, 0, 0] and
                                lo[r, 1] - eps <= bounds[p, 1, 1] and hi[r, 1] + eps >= bounds[p, 0, 1] and
                                lo[r, 2] - eps <= bounds[p, 1, 2] and hi[r, 2] + eps >= bounds[p, 0, 2]):
                            found = True
                            break
                    if found:
                        break
                if found:
                    break
            if found:
                break
        out[r] = found
