"""Ellipsoids on a character's primary bones (Hill 2010: the capsules an artist sees "are really ellipsoids").

Each bone's part is the set of triangles it dominates: the joint with the largest weight at most of the
triangle's corners (the first corner's on a three-way tie). The part's surface is sampled by area
(SAMPLES_PER_FACE points per triangle, the centroids of its 4 x 4 subdivision), and the fitting rule is:
centre at the area-weighted mean, axes the principal axes of the area-weighted covariance, radii
sqrt(eigenvalue) times the `coverage` quantile of the samples' Mahalanobis distance, so that fraction of
the part's surface area lies inside (by construction; the surface of an ellipsoid is all at one
Mahalanobis distance, so its radii come back exactly). Sampling the area, not the vertices, keeps the
fit independent of the tessellation (a capsule whose vertices all sit on its caps). A bone is primary
when its ellipsoid holds at least `min_volume` of the character's total ellipsoid volume, or when `bones`
names it. An object without a skin gets one ellipsoid for its whole surface. Radii are at least
MIN_RADIUS of the largest, so a flat part stays a (thin) ellipsoid.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Smallest radius, relative to the ellipsoid's largest: keeps flat parts invertible.
MIN_RADIUS = 1e-6



@dataclass(frozen=True)
class Ellipsoid:
    """An ellipsoid in world space at the level's pose: centre (3,), rotation (3, 3) whose columns are
    its axes, radii (3,) along them (world units); the bone it rides (joint index into the skin, -1 for
    an unskinned object) and the fraction of its part's surface area inside it."""

    bone: str
    joint: int
    centre: np.ndarray
    rotation: np.ndarray
    radii: np.ndarray
    coverage: float

    def inside(self, points: np.ndarray) -> np.ndarray:
        """Whether world points (n, 3) lie inside (or on) the ellipsoid."""
        q = (np.asarray(points, np.float64) - self.centre) @ self.rotation / self.radii
        return np.einsum("ij,ij->i", q, q) <= 1.0 + 1e-12

    def volume(self) -> float:
        return float(4.0 / 3.0 * np.pi * np.prod(self.radii))


def surface_samples(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Area samples of triangles: points (m * SAMPLES_PER_FACE, 3) and their areas (weights)."""
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    return np.einsum("kc,mcd->mkd", _BARY, tri).reshape(-1, 3), np.repeat(area / len(_BARY), len(_BARY))


def _subdivision_centroids(k: int) -> np.ndarray:
    """Barycentric centroids (k^2, 3) of the k x k subdivision of a triangle (equal areas)."""
    out = []
    for i in range(k):
        for j in range(k - i):
            out.append([(i + 1 / 3) / k, (j + 1 / 3) / k])
            if i + j < k - 1:
                out.append([(i + 2 / 3) / k, (j + 2 / 3) / k])
    uv = np.array(out)
    return np.c_[1.0 - uv.sum(axis=1), uv]


_BARY = _subdivision_centroids(4)
SAMPLES_PER_FACE = len(_BARY)


def fit(points: np.ndarray, weights: np.ndarray, coverage: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centre, rotation, radii) of the ellipsoid of weighted world points (n >= 1, 3) by the fitting rule
    above; weights > 0 (areas)."""
    points, w = np.asarray(points, np.float64), np.asarray(weights, np.float64)
    w = w / w.sum() if w.sum() > 0 else np.full(len(points), 1.0 / len(points))
    centre = w @ points
    rel = points - centre
    lam, axes = np.linalg.eigh((rel * w[:, None]).T @ rel)
    if np.linalg.det(axes) < 0:
        axes[:, 0] = -axes[:, 0]  # a rotation, not a reflection
    if lam.max() <= 0:  # all samples at one point: a tiny sphere there
        return centre, axes, np.full(3, MIN_RADIUS)
    lam = np.maximum(lam, (MIN_RADIUS * np.sqrt(lam.max())) ** 2)
    sigma = np.sqrt(lam)
    dist = np.linalg.norm(rel @ axes / sigma, axis=1)
    order = np.argsort(dist, kind="stable")
    k = min(int(np.searchsorted(np.cumsum(w[order]), coverage * (1.0 - 1e-12))), len(order) - 1)
    radii = sigma * max(float(dist[order[k]]), 1e-12)
    return centre, axes, np.maximum(radii, MIN_RADIUS * radii.max())


def dominant_joints(weights: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """Per vertex, the joint whose weight is largest (ties: the first)."""
    return joints[np.arange(len(joints)), np.argmax(weights, axis=1)]


def face_joints(faces: np.ndarray, vertex_joints: np.ndarray) -> np.ndarray:
    """Per triangle, the joint dominating most of its corners (a three-way tie: the first corner's)."""
    c = vertex_joints[faces]
    return np.where(c[:, 1] == c[:, 2], c[:, 1], c[:, 0])


def area_inside(e: "Ellipsoid", points: np.ndarray, weights: np.ndarray) -> float:
    """The fraction of the sampled area inside ellipsoid `e`."""
    return float(weights[e.inside(points)].sum() / weights.sum()) if weights.sum() > 0 else 1.0


def _ellipsoid(bone: str, joint: int, vertices: np.ndarray, faces: np.ndarray, coverage: float) -> Ellipsoid:
    pts, w = surface_samples(vertices, faces)
    centre, rotation, radii = fit(pts, w, coverage)
    e = Ellipsoid(bone, joint, centre, rotation, radii, 0.0)
    return Ellipsoid(bone, joint, centre, rotation, radii, area_inside(e, pts, w))


def character_ellipsoids(obj, coverage: float, min_volume: float, bones: tuple[str, ...] = ()) -> list[Ellipsoid]:
    """The ellipsoids of one character object (`bake.scene.SceneObject`): per primary bone, or one."""
    if obj.skin is None:
        return [_ellipsoid(obj.name, -1, obj.vertices, obj.faces, coverage)]
    owner = face_joints(obj.faces, dominant_joints(obj.skin.weights, obj.skin.joints))
    parts = [_ellipsoid(name, j, obj.vertices, obj.faces[owner == j], coverage)
             for j, name in enumerate(obj.skin.joint_names) if np.count_nonzero(owner == j) >= 2]
    total = sum(e.volume() for e in parts)
    return [e for e in parts if e.bone in bones or (not bones and e.volume() >= min_volume * total)]
