"""The shared RQMC estimator and the inside-geometry tests it relies on (`bake.ao.estimator`, `bake.raytrace.rays`)."""
from __future__ import annotations

import math

import numpy as np
import trimesh

from bake.ao import estimator, sampling
from bake.raytrace import rays
from conftest import grid, quad


def _box(lo, hi):
    b = trimesh.creation.box(bounds=[lo, hi])
    v = np.asarray(b.vertices)[np.asarray(b.faces)].reshape(-1, 3)  # split normals: 3 vertices per face
    return v, np.arange(len(v)).reshape(-1, 3)


def test_closed_triangles_judges_each_connected_piece():
    """A box with split normals is closed, two boxes in one mesh each are; a tessellated grid is open
    although most of its edges are interior, and a quad beside a box in one mesh is open alone."""
    bv, bf = _box((0, 0, 0), (1, 1, 1))
    assert rays.closed_triangles(bv, bf).all()
    signed = bv.copy()
    signed[:6][signed[:6] == 0] = -0.0  # two faces' copies of the corners at -0.0: still the same points
    assert rays.closed_triangles(signed, bf).all()
    two_v = np.concatenate([bv, bv + 3.0])
    assert rays.closed_triangles(two_v, np.concatenate([bf, bf + len(bv)])).all()
    gv, gf, _ = grid(6, 0.0, 1.0, 0.0, 1.0)
    assert not rays.closed_triangles(gv, gf).any()
    qv, qf = quad((5, 5, 5), (6, 5, 5), (6, 6, 5), (5, 6, 5))
    mixed = rays.closed_triangles(np.concatenate([bv, qv]), np.concatenate([bf, qf + len(bv)]))
    assert mixed[:len(bf)].all() and not mixed[len(bf):].any()
    assert rays.closed_triangles(bv, np.zeros((0, 3), np.int64)).shape == (0,)
    # A double-sided card (each face stored again reversed) is open; a box stored twice is still closed.
    assert not rays.closed_triangles(qv, np.concatenate([qf, qf[:, ::-1]])).any()
    assert rays.closed_triangles(bv, np.concatenate([bf, bf])).all()


def _scene_with_box():
    bv, bf = _box((-2, -2, 0), (2, 2, 2))
    normals = trimesh.Trimesh(bv, bf, process=False).vertex_normals
    return rays.build_scene([(bv, bf, np.asarray(normals))])


def test_rays_from_inside_are_found_at_any_distance():
    """From the middle of a closed 4 x 4 x 2 box, every ray's first hit is a back face, even with D = 0.3,
    far shorter than the way to the walls: the inside test is not cut off at D."""
    scene = _scene_with_box()
    dirs = np.random.default_rng(0).normal(size=(512, 3)).astype(np.float32)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origins = np.tile(scene.to_local([[0.0, 0.0, 1.0]]), (512, 1))
    w, outside = estimator.weights_outside(scene, origins, dirs, estimator.RaySettings(distance=0.3))
    assert not outside.any()
    assert not np.asarray(w, bool).any()  # nothing within D


def test_passes_count_only_the_rays_that_started_outside():
    """Receivers inside the box, above it, and straddling (every other ray from each point, as a texel
    half under a wall): with outside_only, the inside one keeps no replicate (AO 0, SE 0, 0 samples), the
    outside one all its rays, the straddling one half, reading the free half's AO; without it, all count."""
    scene = _scene_with_box()
    points = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 3.0], [0.0, 0.0, 3.0]])
    normals = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    settings = estimator.RaySettings(samples=64, distance=math.inf)
    net = sampling.sobol_net(settings.net_size, 0)
    origins = rays.offset_origins(scene.to_local(points), normals)

    def rays_for(chunk, reps):
        shifts = sampling.receiver_shifts(np.uint64(1), chunk, reps)
        dirs = sampling.hemisphere_directions(normals[chunk], net, shifts)
        org = np.repeat(origins[chunk], len(reps) * len(net), axis=0).reshape(len(chunk), -1, 3)
        org[chunk == 2, ::2] = origins[0]  # the straddling receiver: every other ray from inside
        return org.reshape(-1, 3), dirs

    per = sampling.REPLICATES * settings.net_size
    acc = estimator.run_passes(scene, 3, rays_for, np.arange(3), settings, outside_only=True)
    ao, se, used = acc.finish()
    assert list(acc.reps) == [0, sampling.REPLICATES, sampling.REPLICATES] and list(used) == [0, per, per // 2]
    assert ao[0] == 0.0 and se[0] == 0.0 and ao[1] == ao[2] == 1.0
    plain = estimator.run_passes(scene, 3, rays_for, np.arange(3), settings)
    assert list(plain.finish()[2]) == [per, per, per]
    assert plain.finish()[0][0] == 0.0 and plain.finish()[0][2] < 0.6  # counted, rays inside hit the box


def test_back_faces_are_judged_by_the_face_plane_on_smooth_shaded_boxes():
    """A box with shared corners and averaged corner normals (55 degrees off each face): rays from outside,
    grazing included, never see a back face first; rays from inside always do. With the vertex normals'
    sum as the front, a grazing ray at a face read as a back hit, and fields took outside nodes for inside."""
    b = trimesh.creation.box(bounds=[(-0.5, -0.5, -0.5), (0.5, 0.5, 0.5)])
    v, f = np.asarray(b.vertices), np.asarray(b.faces)
    scene = rays.build_scene([(v, f, v / np.linalg.norm(v, axis=1, keepdims=True))])
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(20000, 3))
    dirs = (dirs / np.linalg.norm(dirs, axis=1, keepdims=True)).astype(np.float32)
    outside = np.tile(np.array([[0.0, -0.6, 0.3]], np.float32), (len(dirs), 1))
    inside = np.tile(np.array([[0.1, 0.2, -0.3]], np.float32), (len(dirs), 1))
    t, back = rays.hits(scene, scene.to_local(outside), dirs, math.inf)
    assert (t < 1e30).sum() > 1000 and not back.any()
    assert rays.back_hits(scene, scene.to_local(inside), dirs, math.inf).all()


def test_the_seed_varies_the_rays_not_what_is_inside():
    """Points along a wall's foot, some just inside the wall, some just outside: which ones are inside (and
    moved out) is the same for every seed; the AO values are not (the seed varies the rays)."""
    bv, bf = _box((-2.0, 0.0, -0.1), (2.0, 2.0, 0.1))
    gv, gf, _ = grid(8, -4.0, 4.0, -4.0, 4.0)
    gv = gv[:, [0, 2, 1]]
    v, f = np.concatenate([bv, gv]), np.concatenate([bf, gf[:, [0, 2, 1]] + len(bv)])
    scene = rays.build_scene([(v, f, np.tile([0.0, 1.0, 0.0], (len(v), 1)))])
    z = np.linspace(-0.2, 0.2, 41)
    points = np.stack([np.zeros_like(z), np.full_like(z, 1e-3), z], axis=1)
    normals = np.tile([0.0, 1.0, 0.0], (len(z), 1))
    toward = (points + [0.0, 0.0, 0.3], normals)  # a face point of theirs outside the wall
    runs = [estimator.estimate(scene, points, normals, sampling.object_key(seed, "foot"),
                               estimator.RaySettings(samples=64, distance=1.0), toward=toward)
            for seed in (0, 1, 2)]
    assert runs[0].inside.any() or runs[0].moved.any()
    for other in runs[1:]:
        assert np.array_equal(other.inside, runs[0].inside) and np.array_equal(other.moved, runs[0].moved)
    assert not np.array_equal(runs[1].ao, runs[0].ao)
