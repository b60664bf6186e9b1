"""The ray-backend interface: a second backend, brute-force numpy ray-triangle tests written here, plugs in
through `rays.BACKENDS` and gives the AO Embree gives, with no change to the estimator or the stages."""
from __future__ import annotations

import numpy as np
import pytest

from bake.ao import analytic, estimator, sampling
from bake.raytrace import rays
from conftest import assert_within_error, grid, quad


class BruteForce:
    """Every ray against every triangle (Moller & Trumbore 1997), float64: an independent ground truth."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        tri = np.asarray(vertices, np.float64)[faces]
        self.v0, self.e1, self.e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]

    def intersect(self, origins, dirs, limit):
        o, d = np.asarray(origins, np.float64)[:, None], np.asarray(dirs, np.float64)[:, None]
        p = np.cross(d, self.e2)
        det = np.einsum("nmk,mk->nm", p, self.e1)
        inv = 1.0 / np.where(det == 0, np.inf, det)
        s = o - self.v0
        u = np.einsum("nmk,nmk->nm", s, p) * inv
        q = np.cross(s, self.e1)
        v = np.einsum("nmk,nmk->nm", d, q) * inv
        t = np.einsum("mk,nmk->nm", self.e2, q) * inv
        cap = min(float(limit), float(rays.MISS))
        hit = (det != 0) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0) & (t < cap)
        t = np.where(hit, t, np.inf)
        prim = np.where(hit.any(axis=1), t.argmin(axis=1), -1)
        return np.where(prim >= 0, t.min(axis=1), cap).astype(np.float32), prim

    def occluded(self, origins, dirs, limit):
        return self.intersect(origins, dirs, limit)[1] >= 0

    def first_hit(self, origins, dirs, limit):
        return self.intersect(origins, dirs, limit)[0]


@pytest.fixture
def brute(monkeypatch):
    monkeypatch.setitem(rays.BACKENDS, "brute", BruteForce)
    return "brute"


def _square(z=1.0):
    """A 2 x 2 square of two triangles at height z, facing down (normals -z)."""
    v, f = quad((-1, -1, z), (1, -1, z), (1, 1, z), (-1, 1, z))
    return v, f, np.tile([0.0, 0.0, -1.0], (4, 1))


def test_a_brute_force_backend_gives_embrees_ao_within_its_standard_error(brute):
    """Receivers on the floor under a square: AO through both backends, the same rays, against each other
    and against the exact form factor (`analytic.parallel_rectangle`) within the estimator's error."""
    rng = np.random.default_rng(3)
    xy = rng.uniform(-2.0, 2.0, (200, 2))
    points, normals = np.c_[xy, np.zeros(200)], np.tile([0.0, 0.0, 1.0], (200, 1))
    settings = estimator.RaySettings(samples=256, inside_threshold=None)
    key = sampling.object_key(0, "floor")
    got = {name: estimator.estimate(rays.build_scene([_square()], backend=name), points, normals, key, settings)
           for name in ("embree", brute)}
    a, b = got["embree"], got[brute]
    # The same rays: the backends may differ only on rays through an edge's float32 rounding.
    diff = np.abs(a.ao - b.ao)
    assert np.all(diff <= np.maximum(a.se, b.se)) and np.mean(diff == 0) > 0.9
    exact = 1.0 - analytic.parallel_rectangle(xy[:, 0], xy[:, 1], -1, 1, -1, 1, 1.0)
    assert_within_error(b.ao, b.se, b.samples, exact, exact, "brute-force backend")


def test_shared_directions_agree_with_independent_rays(brute):
    """`hits_along` (receivers along shared directions, what a rasterising backend answers) equals `hits` of
    the same rays, in both backends; back faces of an open square are not evidence of inside."""
    rng = np.random.default_rng(4)
    dirs = rng.normal(size=(32, 3))
    dirs = (dirs / np.linalg.norm(dirs, axis=1, keepdims=True)).astype(np.float32)
    for name in ("embree", brute):
        scene = rays.build_scene([_square()], backend=name)
        pts = scene.to_local(np.c_[rng.uniform(-1.5, 1.5, (50, 2)), rng.uniform(-1, 3, 50)])
        t, back = rays.hits_along(scene, pts, dirs, 10.0)
        t1, back1 = rays.hits(scene, np.repeat(pts, 32, axis=0), np.tile(dirs, (50, 1)), 10.0)
        np.testing.assert_array_equal(t, t1.reshape(50, 32))
        np.testing.assert_array_equal(back, back1.reshape(50, 32))
        assert (t < 10.0).any() and not back.any()


@pytest.mark.parametrize("backend", ["embree", "brute"])
def test_the_contact_rule_is_the_same_for_every_query_and_backend(backend, brute):
    """A crate (closed) standing on a floor (open). From points on the crate's side at the floor (offset
    off the side, so on the floor's plane) a ray into the floor is occluded at t ~ 0, one leaving it is not;
    from points exactly on the crate's bottom edge (as a field node on a face can be), a ray into the crate
    or into the floor is occluded and one into open space is not, whichever face the engine names at the
    edge. OCCLUDED, DISTANCE and INTERSECT queries, and shared directions, give the same answers."""
    floor = quad((-3, -3, 0), (3, -3, 0), (3, 3, 0), (-3, 3, 0))
    import trimesh

    crate = trimesh.creation.box((1.0, 1.0, 1.0))
    crate.apply_translation((0.0, 0.0, 0.5))
    scene = rays.build_scene([(floor[0], floor[1], np.tile([0, 0, 1.0], (4, 1))),
                              (crate.vertices, crate.faces, crate.vertex_normals)], backend)
    ys = np.linspace(-0.45, 0.45, 7)
    side = rays.offset_origins(scene.to_local(np.c_[np.full(7, 0.5), ys, np.zeros(7)]), np.tile([1.0, 0, 0], (7, 1)))
    edge = scene.to_local(np.c_[np.full(7, 0.5), ys, np.zeros(7)])
    dirs = np.float32([[0.6, 0, -0.8], [0.6, 0, 0.8], [0.8, 0.6, 0], [-0.6, 0, 0.8], [-0.6, 0, -0.8]])
    # Expected, per direction: into the floor; up and out; level along the floor; up into the crate;
    # down under the crate (into the floor). The side points' rays into the crate are below their horizon.
    want = {"side": np.array([True, False, False]), "edge": np.array([True, False, False, True, True])}
    for name, points, k in (("side", side, 3), ("edge", edge, 5)):
        o = np.repeat(points, k, axis=0)
        d = np.tile(dirs[:k], (len(points), 1))
        occ = rays.occluded(scene, o, d, 10.0)
        t = rays.first_hit(scene, o, d, 10.0)
        t_hit, back = rays.hits(scene, o, d, 10.0)
        expected = np.tile(want[name], len(points))
        assert np.array_equal(occ, expected), (name, occ.reshape(-1, k))
        assert np.array_equal(t < 10.0, expected) and np.array_equal(t_hit < 10.0, expected), name
        assert np.all(t[expected] < 1e-3) and not back.any(), name  # at the contact, and no back face
        t_along, _ = rays.hits_along(scene, points, dirs[:k], 10.0)
        assert np.array_equal(t_along.ravel() < 10.0, expected), name
    # Beyond the band nothing changes: the crate's far side from a point in front of it is a plain hit.
    far = rays.first_hit(scene, scene.to_local(np.array([[2.0, 0.0, 0.5]])), np.float32([[-1.0, 0, 0]]), 10.0)
    np.testing.assert_allclose(far, 1.5, atol=1e-5)


def test_faces_lying_on_another_surface_are_covered():
    """A closed wall standing on an open floor: the wall's bottom faces lie on the floor facing into it and
    are covered; no other face of the wall is (its side faces meet the floor only along an edge). The
    floor's faces, each only partly under the wall, are not (the inside probes' business, per texel). On a
    closed floor slab, a box's bottom is covered too."""
    import trimesh

    floor_v, floor_f, floor_n = grid(8, -2, 2, -2, 2)
    wall = trimesh.creation.box(bounds=[[-1.0, -0.25, 0.0], [1.0, 0.25, 1.0]])
    parts = [(floor_v, floor_f, floor_n), (wall.vertices, wall.faces, wall.vertex_normals)]
    scene = rays.build_scene(parts)
    on_wall = rays.covered_faces(scene, wall.vertices, wall.faces, wall.vertex_normals)
    np.testing.assert_array_equal(on_wall, wall.face_normals[:, 2] < -0.9)
    assert not rays.covered_faces(scene, floor_v, floor_f, floor_n).any()
    slab = trimesh.creation.box(bounds=[[-2.0, -2.0, -0.2], [2.0, 2.0, 0.0]])
    scene = rays.build_scene([(slab.vertices, slab.faces, slab.vertex_normals),
                              (wall.vertices, wall.faces, wall.vertex_normals)])
    on_slab = rays.covered_faces(scene, wall.vertices, wall.faces, wall.vertex_normals)
    np.testing.assert_array_equal(on_slab, wall.face_normals[:, 2] < -0.9)
    assert not rays.covered_faces(scene, slab.vertices, slab.faces, slab.vertex_normals).any()
