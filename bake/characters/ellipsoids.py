"""Ellipsoids on a character's primary bones (Hill 2010: the capsules an artist sees "are really ellipsoids").

Each bone's part is the set of triangles it dominates: the joint with the largest weight at most of the
triangle's corners (the first corner's on a three-way tie). Two fitting rules:
- "inertia" (`inertia_fit`): the part's equivalent ellipsoid of inertia, the solid ellipsoid with the same
  volume centroid and second moments. It gives back a tessellated ellipsoid, and for other shapes matches
  their bulk rather than their extremes (a box's is sqrt(5/3) times its half-sizes: its corners stick out),
  which is what occlusion sees (market characters: check error 0.015 mean against 0.036 for "cover").
- "cover" (`fit`): the `coverage` fraction of the part's area nearest its centre (area samples,
  SAMPLES_PER_FACE per triangle; distances in the metric of the area-weighted covariance), enclosed by the
  minimum-volume ellipsoid of the triangles those samples lie in (Khachiyan's algorithm on their corners'
  convex hull): at least that fraction of the surface is inside.
Either way each ellipsoid reports the fraction of its part's surface area inside it (`coverage`). A bone is
primary when its ellipsoid holds at least `min_volume` of the character's total ellipsoid volume, or when
`bones` names it. An object without a skin gets one ellipsoid for its whole surface. A flat part (no
volume) takes the "cover" rule's covariance ellipsoid scaled to hold it; radii are at least MIN_RADIUS of
the largest, so it stays a (thin) ellipsoid.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..ao import sampling
from ..geometry import face_areas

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


def surface_samples(vertices: np.ndarray, faces: np.ndarray, bary: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Area samples of triangles: points (m * k, 3) at barycentrics `bary` (k, 3) (default the fit's
    SAMPLES_PER_FACE) and their areas (weights)."""
    bary = _BARY if bary is None else bary
    tri = vertices[faces]
    area = face_areas(vertices, faces)
    return np.einsum("kc,mcd->mkd", bary, tri).reshape(-1, 3), np.repeat(area / len(bary), len(bary))


_BARY = sampling.triangle_grid(4)
SAMPLES_PER_FACE = len(_BARY)
#: Finer samples for the reported coverage (a 16 x 16 subdivision: a box's 12 triangles are big).
_COVERAGE_BARY = sampling.triangle_grid(16)


def fit(vertices: np.ndarray, faces: np.ndarray, coverage: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centre, rotation, radii) of the ellipsoid of a part's triangles (world vertices, faces (m >= 1, 3))
    by the fitting rule above: the enclosing ellipsoid is that of the corners of the triangles whose
    samples are kept (they bound those samples), on the corners' convex hull."""
    from scipy import spatial  # imported where a hull is needed

    points, w = surface_samples(vertices, faces)
    w = w / w.sum() if w.sum() > 0 else np.full(len(points), 1.0 / len(points))
    centre = w @ points
    rel = points - centre
    lam, axes = np.linalg.eigh((rel * w[:, None]).T @ rel)
    if lam.max() <= 0:  # all samples at one point: a tiny sphere there
        return centre, np.eye(3), np.full(3, MIN_RADIUS)
    sigma = np.sqrt(np.maximum(lam, (MIN_RADIUS * np.sqrt(lam.max())) ** 2))
    dist = np.linalg.norm(rel @ axes / sigma, axis=1)
    order = np.argsort(dist, kind="stable")
    k = min(int(np.searchsorted(np.cumsum(w[order]), coverage * (1.0 - 1e-12))), len(order) - 1)
    kept_faces = np.unique(order[:k + 1] // SAMPLES_PER_FACE)
    corners = vertices[np.unique(faces[kept_faces])]
    try:
        hull = corners[spatial.ConvexHull(corners).vertices]
    except spatial.QhullError:  # a flat (or degenerate) part: the covariance ellipsoid, scaled to cover it
        reach = np.linalg.norm((corners - centre) @ axes / sigma, axis=1).max()
        radii = sigma * max(float(reach), 1e-12)
        return centre, _proper(axes), np.maximum(radii, MIN_RADIUS * radii.max())
    origin = hull.mean(axis=0)  # centred: Khachiyan's lifted matrix is ill-conditioned far from the origin
    centre, shape = _min_volume_ellipsoid(hull - origin)
    centre = centre + origin
    lam, axes = np.linalg.eigh(shape)
    radii = 1.0 / np.sqrt(np.maximum(lam, 1e-300))
    return centre, _proper(axes), np.maximum(radii, MIN_RADIUS * radii.max())


def inertia_fit(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(centre, rotation, radii) of the part's equivalent ellipsoid of inertia: the solid ellipsoid with the
    part's volume centroid and second moments (a solid ellipsoid's covariance is diag(r^2) / 5). The solid
    is the union of the tetrahedra from the part's area centroid to its triangles (exact for a closed
    part; an open part is closed by that cone at its cuts). None when it has no volume (a flat part)."""
    points, w = surface_samples(vertices, faces)
    if w.sum() <= 0:
        return None
    o = w @ points / w.sum()
    tri = vertices[faces] - o
    vol = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])) / 6.0
    total = vol.sum()
    if abs(total) <= 1e-9 * float(np.ptp(vertices, axis=0).max()) ** 3:
        return None
    s = tri.sum(axis=1)
    mean = (vol @ s) / (4.0 * total)
    # Second moment of the tetrahedron (0, a, b, c): V/20 (a a^T + b b^T + c c^T + (a+b+c)(a+b+c)^T).
    second = (np.einsum("m,mki,mkj->ij", vol, tri, tri) + np.einsum("m,mi,mj->ij", vol, s, s)) / (20.0 * total)
    lam, axes = np.linalg.eigh(second - np.outer(mean, mean))
    if lam.max() <= 0:
        return None
    radii = np.sqrt(5.0 * np.maximum(lam, (MIN_RADIUS * np.sqrt(lam.max())) ** 2))
    return o + mean, _proper(axes), radii


def _proper(axes: np.ndarray) -> np.ndarray:
    """The axes as a rotation, not a reflection."""
    return axes * np.array([np.sign(np.linalg.det(axes)) or 1.0, 1.0, 1.0])


def _min_volume_ellipsoid(points: np.ndarray, tol: float = 1e-5, iterations: int = 1000):
    """The minimum-volume ellipsoid enclosing points (n, 3) (Khachiyan's algorithm, as in Todd & Yildirim
    2007): (centre, A) with (x - centre)^T A (x - centre) <= 1 inside; slightly enlarged so every point is
    inside despite the stopping tolerance."""
    n = len(points)
    q = np.c_[points, np.ones(n)].T
    u = np.full(n, 1.0 / n)
    for _ in range(iterations):
        x = (q * u) @ q.T
        m = np.einsum("ij,ji->i", q.T, np.linalg.solve(x, q))
        j = int(np.argmax(m))
        step = (m[j] - 4.0) / (4.0 * (m[j] - 1.0))
        if step < tol:
            break
        u *= 1.0 - step
        u[j] += step
    centre = u @ points
    rel = points - centre
    a = np.linalg.inv((rel * u[:, None]).T @ rel) / 3.0
    reach = np.einsum("ij,jk,ik->i", rel, a, rel).max()
    return centre, a / max(reach, 1.0)


def dominant_joints(weights: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """Per vertex, the joint whose summed weight is largest (a joint named in several of a vertex's slots
    counts all of them; ties: the first slot)."""
    same = joints[:, :, None] == joints[:, None, :]
    total = np.einsum("vkl,vl->vk", same, weights)
    return joints[np.arange(len(joints)), np.argmax(total, axis=1)]


def face_joints(faces: np.ndarray, vertex_joints: np.ndarray) -> np.ndarray:
    """Per triangle, the joint dominating most of its corners (a three-way tie: the first corner's)."""
    c = vertex_joints[faces]
    return np.where(c[:, 1] == c[:, 2], c[:, 1], c[:, 0])


def area_inside(e: "Ellipsoid", points: np.ndarray, weights: np.ndarray) -> float:
    """The fraction of the sampled area inside ellipsoid `e`."""
    return float(weights[e.inside(points)].sum() / weights.sum()) if weights.sum() > 0 else 1.0


RULES = ("inertia", "cover")


def _ellipsoid(bone: str, joint: int, vertices: np.ndarray, faces: np.ndarray, rule: str,
               coverage: float) -> Ellipsoid:
    fitted = inertia_fit(vertices, faces) if rule == "inertia" else None
    centre, rotation, radii = fitted if fitted is not None else fit(vertices, faces, coverage)
    e = Ellipsoid(bone, joint, centre, rotation, radii, 0.0)
    return Ellipsoid(bone, joint, centre, rotation, radii,
                     area_inside(e, *surface_samples(vertices, faces, _COVERAGE_BARY)))


def character_ellipsoids(obj, rule: str, coverage: float, min_volume: float,
                         bones: tuple[str, ...] = ()) -> list[Ellipsoid]:
    """The ellipsoids of one character object (`bake.scene.SceneObject`): per primary bone, or one; by
    `rule`: "inertia" (`inertia_fit`; a flat part falls back to "cover") or "cover" (`fit`)."""
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    if obj.skin is None:
        return [_ellipsoid(obj.name, -1, obj.vertices, obj.faces, rule, coverage)]
    owner = face_joints(obj.faces, dominant_joints(obj.skin.weights, obj.skin.joints))
    parts = [_ellipsoid(name, j, obj.vertices, obj.faces[owner == j], rule, coverage)
             for j, name in enumerate(obj.skin.joint_names) if np.count_nonzero(owner == j) >= 2]
    total = sum(e.volume() for e in parts)
    return [e for e in parts if e.bone in bones or (not bones and e.volume() >= min_volume * total)]
