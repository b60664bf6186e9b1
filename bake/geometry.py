"""Triangle and transform helpers every stage shares: face normals and areas, affine 4x4 matrices, bounds.

All in whatever space the caller's points are in (world or object); lengths in that space's units.
"""
from __future__ import annotations

import numpy as np


def positions(vertices: np.ndarray) -> np.ndarray:
    """Per row of vertices (n, k) (positions, or positions and normals): the index of its exact value among
    the distinct rows (in lexicographic order, last column first; -0.0 and 0.0 are one). A lexsort of the
    columns: np.unique over rows sorts byte strings, 10x slower."""
    rows = np.asarray(vertices, np.float64) + 0.0
    order = np.lexsort(rows.T)
    sorted_rows = rows[order]
    new = np.r_[True, (sorted_rows[1:] != sorted_rows[:-1]).any(axis=1)] if len(rows) else np.zeros(0, bool)
    pos = np.empty(len(rows), np.int64)
    pos[order] = np.cumsum(new) - 1
    return pos


def ranks(counts: np.ndarray) -> np.ndarray:
    """For groups of `counts` (k,) consecutive items, each item's rank in its group: (sum(counts),)
    0, 1, ..., counts[0] - 1, 0, 1, ... (CSR lists expanded without a Python loop)."""
    counts = np.asarray(counts, np.int64)
    return np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)


def face_cross(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per face (m, 3): (v1 - v0) x (v2 - v0), the geometric normal scaled by twice the area (winding order)."""
    tri = vertices[faces]
    return np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per face (m,): triangle area (units squared)."""
    return 0.5 * np.linalg.norm(face_cross(vertices, faces), axis=1)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per face (m, 3): unit geometric normal (winding order); a zero-area face gets (0, 0, 0)."""
    n = face_cross(vertices, faces)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def affine(linear: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """The 4x4 matrix x -> linear @ x + translation, from a linear part (3, 3) and a translation (3,)."""
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = linear, translation
    return m


def bounds(points: np.ndarray) -> np.ndarray:
    """(2, 3): the min and max corners of points (n, 3)."""
    return np.stack([points.min(axis=0), points.max(axis=0)])


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (n, 3), unit length; vertices in no face get +Z."""
    face_n = face_cross(vertices, faces)
    acc = np.zeros_like(vertices)
    for c in range(3):
        np.add.at(acc, faces[:, c], face_n)
    length = np.linalg.norm(acc, axis=1)
    acc[length == 0] = (0.0, 0.0, 1.0)
    return acc / np.where(length == 0, 1.0, length)[:, None]
