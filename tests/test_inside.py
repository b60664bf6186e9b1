"""Which receivers could be inside closed geometry (`bake.ao.inside`): exactly the boxes overlapping a closed
piece's box (against brute force), and never a receiver whose probe rays see a closed back face."""
from __future__ import annotations


import numpy as np

from bake.ao import estimator, inside
from bake.raytrace import rays
from conftest import grid
from test_estimator import _box


def _scene(rng: np.random.Generator, k: int = 60):
    """k random boxes (closed: some overlapping, some nested, some thin) in one mesh and an open ground."""
    parts_v, parts_f = [], []
    for _ in range(k):
        lo = rng.uniform(-10, 10, 3)
        size = rng.uniform(0.5, 6, 3)
        size[rng.integers(0, 3)] *= 0.02 if rng.random() < 0.2 else 1.0  # some thin as a wall
        v, f = _box(lo, lo + size)
        parts_f.append(f + sum(len(p) for p in parts_v))
        parts_v.append(v)
    gv, gf, gn = grid(8, -12, 12, -12, 12, -10.5)
    v, f = np.concatenate(parts_v), np.concatenate(parts_f)
    return rays.build_scene([(v, f, _normals(v, f)), (gv, gf, gn)]), v, f


def _normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Per-vertex normals of a mesh with 3 vertices per face: its faces' outward normals."""
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return np.repeat(n / np.linalg.norm(n, axis=1, keepdims=True), 3, axis=0)


def _probed(seed: int, n: int):
    """`_scene`, n random points with random unit normals, and their probe rays (`estimator.probe_net`)."""
    rng = np.random.default_rng(seed)
    scene, _, _ = _scene(rng)
    points = rng.uniform(-11, 11, (n, 3)).astype(np.float32)
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    probe = estimator.probe_net()

    def rays_for(chunk, reps):
        return estimator.block_rays(points, normals, probe, estimator.INSIDE_SALT, chunk, reps)

    return scene, points, rays_for


def test_grid_finds_exactly_the_overlapping_piece_boxes():
    """Receiver boxes of every size (points included) against 60 closed pieces' boxes: the grid's answer
    equals a brute-force overlap test with the same slack, and the open ground has no box."""
    rng = np.random.default_rng(1)
    scene, _, _ = _scene(rng)
    assert len(scene.piece_bounds) == 60 and not (scene.piece[-len(grid(8, 0, 1, 0, 1)[1]):] >= 0).any()
    centre = rng.uniform(-13, 13, (5000, 3)).astype(np.float32)
    half = np.where(rng.random((5000, 1)) < 0.3, 0.0, np.exp(rng.uniform(np.log(1e-3), np.log(2), (5000, 3))))
    lo, hi = centre - half, centre + half
    got = inside.maybe_inside(scene, lo, hi)
    b = scene.piece_bounds.astype(np.float64)
    eps = float(np.abs(b).max()) * 2.0 ** -16
    expect = ((lo[:, None] - eps <= b[None, :, 1]) & (hi[:, None] + eps >= b[None, :, 0])).all(axis=2).any(axis=1)
    np.testing.assert_array_equal(got, expect)
    assert 0.1 < got.mean() < 0.9
    empty = rays.build_scene([grid(4, 0, 1, 0, 1)])
    assert not inside.maybe_inside(empty, lo, hi).any()


def test_no_receiver_seeing_a_closed_back_face_is_left_out():
    """Random points (inside boxes, between them, in front of the ground): every one whose 16 probe rays
    meet a closed back face first is within a closed piece's box, so leaving the others unprobed changes
    no back fraction."""
    scene, points, rays_for = _probed(2, 4000)
    back = estimator.back_fraction(scene, rays_for, np.arange(len(points)), 1, None)[0]
    maybe = inside.maybe_inside(scene, points, points)
    assert (back > 0).sum() > 100  # the test sees insides
    assert not (back[~maybe] > 0).any()
    assert (~maybe).sum() > 1000  # and it prunes


def test_half_then_half_probe_decides_the_same_side_of_the_threshold():
    """`estimator.back_fraction` with a threshold casts 8 rays, then 8 more only where the first 8 leave the
    side open: for thresholds 0.1, 0.5 and 0.75 every receiver lands on the side the full 16-ray fraction
    gives, with fewer rays."""
    scene, points, rays_for = _probed(4, 3000)
    idx = np.arange(len(points))
    full, cast_full = estimator.back_fraction(scene, rays_for, idx, 1, None)
    assert cast_full == 16 * len(points) and 0.05 < (full > 0.5).mean() < 0.95
    for threshold in (0.1, 0.5, 0.75):
        part, cast = estimator.back_fraction(scene, rays_for, idx, 2, None, threshold)
        np.testing.assert_array_equal(part > threshold, full > threshold)
        assert cast < cast_full
