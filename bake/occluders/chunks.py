"""Cut the occluder mesh into fixed-size chunks of K triangles (Hill 2010: "convert to fixed-size chunks"):
triangles in Morton order of their centroids (10 bits per axis over the mesh's bounds), so each chunk is
spatially compact and its bounds tight, then K at a time; the last chunk is padded with degenerate
triangles (one index three times), so chunk k is exactly the index range [3Kk, 3K(k+1))."""
from __future__ import annotations

import numpy as np


def _spread(x: np.ndarray) -> np.ndarray:
    """Interleave the low 10 bits of x with two zero bits each (for a 30-bit Morton code)."""
    x = x.astype(np.uint64) & np.uint64(0x3FF)
    for shift, mask in ((16, 0x030000FF), (8, 0x0300F00F), (4, 0x030C30C3), (2, 0x09249249)):
        x = (x | (x << np.uint64(shift))) & np.uint64(mask)
    return x


def morton_order(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The triangles' order along the Morton curve of their centroids (ties: input order)."""
    c = vertices[faces].mean(axis=1)
    lo, hi = c.min(axis=0), c.max(axis=0)
    q = np.floor((c - lo) / np.where(hi > lo, hi - lo, 1.0) * 1023.0).astype(np.int64)
    code = _spread(q[:, 0]) | (_spread(q[:, 1]) << np.uint64(1)) | (_spread(q[:, 2]) << np.uint64(2))
    return np.argsort(code, kind="stable")


def chunk(vertices: np.ndarray, faces: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, int]:
    """(faces in chunk order, padded to a multiple of k with degenerate triangles (m', 3); per-chunk bounds
    (c, 2, 3) of their real triangles; the number of padding triangles)."""
    ordered = faces[morton_order(vertices, faces)] if len(faces) else faces.reshape(0, 3)
    pad = (-len(ordered)) % k
    last = ordered[-1, 0] if len(ordered) else 0
    padded = np.concatenate([ordered, np.full((pad, 3), last, ordered.dtype)])
    count = len(padded) // k
    bounds = np.zeros((count, 2, 3))
    for c in range(count):
        real = ordered[c * k:(c + 1) * k]
        pts = vertices[real.ravel()]
        bounds[c] = [pts.min(axis=0), pts.max(axis=0)]
    return padded, bounds, pad
