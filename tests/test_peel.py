"""The depth-peel backend (`bake.raytrace.peel`) against Embree on the same shared directions and against the exact
form factor, with its discretisation bound derived per receiver; and its stiff cases. Runs on llvmpipe."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import trimesh

from bake.ao import analytic, estimator, sampling
from bake.raytrace import peel, rays
from conftest import assert_within_error, quad


def _sphere_scene(height: float):
    s = trimesh.creation.icosphere(4, radius=1.0)
    v = s.vertices + [0.0, 0.0, height]
    r_in = float(np.min(np.abs(np.einsum("ij,ij->i", s.face_normals, s.vertices[s.faces[:, 0]]))))
    gv, gf = quad((-6, -6, 0), (6, -6, 0), (6, 6, 0), (-6, 6, 0))
    scene = rays.build_scene([(v, s.faces, s.vertex_normals), (gv, gf, np.tile([0, 0, 1.0], (4, 1)))])
    return scene, r_in


def _receivers(n: int = 1500, seed: int = 5):
    xy = np.random.default_rng(seed).uniform(-4.0, 4.0, (n, 2))
    xy = xy[np.hypot(xy[:, 0], xy[:, 1]) > 1.05]
    return np.c_[xy, np.zeros(len(xy))], np.tile([0.0, 0.0, 1.0], (len(xy), 1))


def _bound(points, dirs, centre, r, r_in, h, scene) -> np.ndarray:
    """Per receiver, the cosine-weighted share of the shared directions whose peel answer may differ from
    the ray's (module `bake.raytrace.peel`'s two error sources), averaged over replicates as the estimate is:
    (1) coverage judged at pixel centres, up to delta = h / sqrt 2 from the ray (h the engine's pixel; the
    triangles tested exactly are those seen there and their neighbours, so this is a superset): the ray passes the centre
    at rho in [r_in - delta, r + delta] (the tessellated sphere lies between the balls r_in and r); (2) the
    bias: the r-ball's entry distance at offset rho + delta (the nearest the sphere's near side can be at
    the pixel centre) within eps0: nearer hits are not counted (distances are exact on the plane of the
    triangle seen, so the receiver's own ground needs no slope bias)."""
    reps = dirs.shape[0]
    out = np.zeros(len(points))
    local = scene.to_local(points).astype(np.float64)
    eps0 = float(rays.offset_step(np.array([np.abs(np.r_[scene.vertices.ravel(), local.ravel()]).max()]))[0])
    for r_ in range(reps):
        cos = np.maximum(dirs[r_] @ np.array([0, 0, 1.0]), 0.0)  # ground receivers: n = +z
        amb = np.zeros((len(points), len(cos)), bool)
        for j, w in enumerate(dirs[r_].astype(np.float64)):
            if cos[j] <= 0:
                continue
            delta = h / math.sqrt(2.0)
            to_c = centre - points
            along = to_c @ w
            rho = np.linalg.norm(to_c - along[:, None] * w, axis=1)
            band = (rho >= r_in - delta) & (rho <= r + delta)
            edge = np.minimum(rho + delta, r)
            entry = along - np.sqrt(np.maximum(r * r - edge * edge, 0.0))
            near = (rho < r + delta) & (entry < eps0)
            amb[:, j] = band | near
        out += (amb * cos).sum(axis=1) / cos.sum()
    return out / reps


@pytest.mark.parametrize("height", [2.0, 0.5], ids=["above_horizon", "horizon_crossing"])
def test_sphere_over_plane_peel_within_its_derived_bound(height):
    """Ground receivers under a unit sphere: the peel estimate differs from Embree's on the same directions
    by at most the derived discretisation bound at every receiver, at two resolutions; the bound and the
    mean difference fall as the resolution rises (about as h); against the exact form factor (Quilez,
    Snyder) the peel estimate lies within its bound plus the estimator's error."""
    scene, r_in = _sphere_scene(height)
    points, normals = _receivers()
    centre = np.array([0.0, 0.0, height])
    settings = estimator.RaySettings(samples=128, inside_threshold=None)
    key = sampling.object_key(0, "ground")
    org = rays.offset_origins(scene.to_local(points), normals)
    idx = np.arange(len(points))
    dirs = estimator.shared_directions(settings, key, np.arange(settings.replicates))
    ray = estimator.run_along(scene, len(points), org, normals, idx, settings, key).finish()[0]
    to_c = centre - points
    d = np.linalg.norm(to_c, axis=1)
    theta = np.arccos(to_c[:, 2] / d)
    lo, hi = 1.0 - analytic.sphere(d, 1.0, theta), 1.0 - analytic.sphere(d, r_in, theta)
    means = {}
    for res in (128, 512):
        peeled = dataclasses.replace(settings, backend="peel", peel_resolution=res)
        ao, se, samples = estimator.run_along(scene, len(points), org, normals, idx, peeled, key).finish()
        bound = _bound(points, dirs, centre, 1.0, r_in, rays.along_engine(scene, "peel", res).h, scene)
        diff = np.abs(ao - ray)
        assert np.all(diff <= bound + 1e-9), f"res {res}: {np.count_nonzero(diff > bound + 1e-9)} receivers beyond"
        assert_within_error(ao, se, samples, lo - bound, hi + bound, f"peel {res}, h={height}")
        means[res] = (diff.mean(), bound.mean())
        print(f"res {res}: mean |peel - embree| {diff.mean():.5f}, RMS {np.sqrt(np.mean(diff ** 2)):.5f}, "
              f"mean bound {bound.mean():.5f}")
    # 4x the resolution: an O(h) error falls 4x; at least 2x here (the counts of flipped directions are
    # noisy). The bound keeps the tessellation's share (the band between r_in and r), which does not fall.
    assert means[512][0] < means[128][0] / 2 and means[512][1] < means[128][1]


def _engine_answers(parts, points, dirs, normals=None, **kw):
    """(t, prim) of the peel and of Embree under the contact rule (`rays.intersect`), each (n, k)."""
    scene = rays.build_scene(parts)
    local = scene.to_local(points) if normals is None else rays.offset_origins(scene.to_local(points), normals)
    peeled = peel.Engine(scene.vertices, scene.faces, **kw).intersect_along(local, dirs, math.inf, normals)
    n, k = len(local), len(dirs)
    t, prim = rays.intersect(scene, np.repeat(local, k, axis=0), np.tile(np.float32(dirs), (n, 1)), math.inf)
    return peeled, (t.reshape(n, k), prim.reshape(n, k))


def test_receivers_on_an_occluder_and_coplanar_layers():
    """A receiver lying on another surface (t = 0: a decal quad exactly on the ground) is not occluded by
    it (it lies behind the receiver's offset origin, as with the ray backend); two coincident overhead
    quads peel as one layer and give Embree's hit distance."""
    ground = quad((-2, -2, 0), (2, -2, 0), (2, 2, 0), (-2, 2, 0))
    decal = quad((-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0))
    top = quad((-1, -1, 1), (1, -1, 1), (1, 1, 1), (-1, 1, 1))
    up = np.tile([0.0, 0.0, 1.0], (4, 1))
    parts = [(v, f, up) for v, f in (ground, decal, top, top)]
    pts = np.c_[np.random.default_rng(1).uniform(-0.9, 0.9, (200, 2)), np.zeros(200)]
    nrm = np.tile([0.0, 0.0, 1.0], (200, 1))
    dirs = np.array([[0.0, 0.0, 1.0], [0.3, 0.1, 0.95], [-0.2, 0.4, 0.9]], np.float32)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    (t, prim), _ = _engine_answers(parts, pts, dirs, nrm)
    ahead = pts[:, None, :2] + dirs[None, :, :2] / dirs[None, :, 2:3]  # where each ray meets z = 1
    under = np.all(np.abs(ahead) < 0.99, axis=2)
    # Distances are exact on the triangle met (not the pixel centre's depth): to the origin offset, 1.5e-5.
    col = np.nonzero(under)[1]
    assert np.all(np.abs(t[under] - 1.0 / dirs[col, 2]) <= 1e-4)
    assert np.all(prim[under] >= 4), "the decal and the ground at t = 0 must not count"
    beside = np.any(np.abs(ahead) > 1.01, axis=2)  # within a pixel of the top's edge: either answer
    assert np.all(prim[beside] == -1)


def test_an_edge_neighbour_behind_a_nearer_occluder():
    """A floor of two triangles sharing an edge with a far wall, a column between the receiver and the
    wall: the wall, an edge neighbour of the floor triangle seen at the receiver's pixel, is met first in
    the layer order but lies farther along the ray; the column is the hit (Embree's distance and
    triangle), so a cutoff D between the two still finds the ray occluded."""
    floor = (np.array([[-1, -1, 0], [6, -1, 0], [6, 1, 0], [-1, 1, 0]], float), np.array([[0, 1, 2], [0, 2, 3]]))
    wall = (np.array([[6, -1, 0], [6, 1, 0], [6, 1, 4], [6, -1, 4]], float), np.array([[0, 1, 2], [0, 2, 3]]))
    column = trimesh.creation.box((0.4, 0.4, 4.0))
    column.apply_translation((2.0, 0.0, 2.0))
    parts = [(floor[0], floor[1], np.tile([0, 0, 1.0], (4, 1))), (wall[0], wall[1], np.tile([-1.0, 0, 0], (4, 1))),
             (column.vertices, column.faces, column.vertex_normals)]
    pts = np.array([[0.0, 0.0, 0.0]])
    nrm = np.array([[0.0, 0.0, 1.0]])
    w = np.array([[1.0, 0.0, 0.5]], np.float32) / np.float32(math.sqrt(1.25))
    (t, prim), (t_ray, prim_ray) = _engine_answers(parts, pts, w, nrm)
    np.testing.assert_allclose(t, t_ray, atol=1e-4)
    assert prim[0, 0] == prim_ray[0, 0] and prim[0, 0] >= 4


def test_a_receiver_on_another_surface():
    """A box standing on the floor: receivers on its side faces at the floor lie on the floor's plane. The
    peel occludes the directions entering the floor's front (below it) and not those leaving it (Embree,
    like Cycles, reports t = 0 hits for both; under the contact rule, rays answer as the peel does);
    receivers at the box's top corners lie just off the
    neighbouring top face, which occludes nothing (the exact inside test, not the pixel centre's)."""
    floor = quad((-3, -3, 0), (3, -3, 0), (3, 3, 0), (-3, 3, 0))
    crate = trimesh.creation.box((1.0, 1.0, 1.0))
    crate.apply_translation((0.0, 0.0, 0.5))
    parts = [(floor[0], floor[1], np.tile([0, 0, 1.0], (4, 1))), (crate.vertices, crate.faces, crate.vertex_normals)]
    ys = np.linspace(-0.45, 0.45, 10)
    pts = np.r_[np.c_[np.full(10, 0.5), ys, np.zeros(10)], np.c_[np.full(10, 0.5), ys, np.ones(10)]]
    nrm = np.tile([1.0, 0.0, 0.0], (20, 1))
    dirs = np.array([[0.6, 0.0, -0.8], [0.6, 0.0, 0.8], [0.8, 0.6, 0.0]], np.float32)
    (t, prim), (t_ray, prim_ray) = _engine_answers(parts, pts, dirs, nrm)
    np.testing.assert_array_equal(prim >= 0, prim_ray >= 0)  # the ray backend's contact rule is the same
    floor_hit = prim[:10] >= 0
    assert np.all(floor_hit[:, 0]) and np.all(t[:10, 0] < 1e-4), "below the floor: occluded at t = 0"
    assert not floor_hit[:, 1:].any(), "leaving the floor's plane upward or level: free"
    assert np.all(prim[10:, 1:] == -1), "just off the top face's edge: nothing occludes"
    np.testing.assert_allclose(t[10:, 0], 1.25, atol=1e-4)  # down and out: the floor, 1.25 away


def test_a_direction_grazing_a_wall():
    """Receivers on a wall (normal +x) along a direction 0.06 degrees off its plane: the wall does not
    occlude itself (the bias grows as tan(theta), capped at 1e3, and the cosine weight is 1e-3); a post
    standing in front of the wall along that direction is found at Embree's distance."""
    wall = quad((0, -3, 0), (0, 3, 0), (0, 3, 3), (0, -3, 3))
    post = trimesh.creation.box((0.26, 0.2, 3.0))
    post.apply_translation((0.17, 1.5, 1.5))
    parts = [(wall[0], wall[1], np.tile([1.0, 0, 0], (4, 1))), (post.vertices, post.faces, post.vertex_normals)]
    pts = np.c_[np.zeros(50), np.linspace(-2.0, -1.0, 50), np.full(50, 1.5)]
    nrm = np.tile([1.0, 0.0, 0.0], (50, 1))
    a = math.radians(0.06)
    dirs = np.array([[math.sin(a), math.cos(a), 0.0], [0.1, 0.995, 0.0]], np.float32)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    (t, prim), (t_ray, prim_ray) = _engine_answers(parts, pts, dirs, nrm)
    assert np.all(prim[:, 0] == -1) and np.all(prim_ray[:, 0] == -1)
    both = (prim[:, 1] >= 0) & (prim_ray[:, 1] >= 0)
    assert both.sum() > 10
    np.testing.assert_allclose(t[both, 1], t_ray[both, 1], atol=0.05)


def test_far_from_the_origin_peels_as_at_the_origin():
    """A level 1e5 from the origin: depths are taken in the scene's frame (triangles rebased to their box
    centre before float32 rounding), so the peel's answers equal those at the origin."""
    scene_parts = lambda off: [(v + off, f, n) for v, f, n in [  # noqa: E731
        (*quad((-3, -3, 0), (3, -3, 0), (3, 3, 0), (-3, 3, 0)), np.tile([0, 0, 1.0], (4, 1))),
        (*quad((-1, -1, 1), (1, -1, 1), (1, 1, 1), (-1, 1, 1)), np.tile([0, 0, -1.0], (4, 1)))]]
    pts = np.c_[np.random.default_rng(2).uniform(-2.5, 2.5, (300, 2)), np.zeros(300)]
    nrm = np.tile([0.0, 0.0, 1.0], (300, 1))
    dirs = estimator.shared_directions(estimator.RaySettings(samples=64), np.uint64(7), np.arange(1))[0]
    far = np.array([1e5, -3e4, 2e4])
    (t0, p0), _ = _engine_answers(scene_parts(0.0), pts, dirs, nrm)
    (t1, p1), _ = _engine_answers(scene_parts(far), pts + far, dirs, nrm)
    np.testing.assert_array_equal(p0, p1)
    np.testing.assert_allclose(t0, t1, atol=1e-4)


def test_a_scene_larger_than_the_largest_texture_is_tiled():
    """Receivers whose window needs more pixels than a texture side (forced to 64 here) are peeled in tiles
    of one pixel grid: the same surfaces as one render, depths to float32 rounding."""
    ground = quad((-5, -5, 0), (5, -5, 0), (5, 5, 0), (-5, 5, 0))
    boxes = [trimesh.creation.box((0.5, 0.5, 1.0)) for _ in range(6)]
    for k, b in enumerate(boxes):
        b.apply_translation((-3.5 + 1.4 * k, 0.8 * (k % 3) - 1.0, 0.5))
    parts = [(ground[0], ground[1], np.tile([0, 0, 1.0], (4, 1)))] + [(b.vertices, b.faces, b.vertex_normals)
                                                                    for b in boxes]
    pts = np.c_[np.random.default_rng(3).uniform(-4.5, 4.5, (400, 2)), np.zeros(400)]
    nrm = np.tile([0.0, 0.0, 1.0], (400, 1))
    dirs = estimator.shared_directions(estimator.RaySettings(samples=64), np.uint64(9), np.arange(1))[0]
    (t_one, p_one), _ = _engine_answers(parts, pts, dirs, nrm, resolution=300)
    (t_tiles, p_tiles), _ = _engine_answers(parts, pts, dirs, nrm, resolution=300, max_side=64)
    np.testing.assert_array_equal(p_one, p_tiles)
    np.testing.assert_allclose(t_one, t_tiles, atol=1e-5)  # the same surfaces; depths interpolated in another viewport
    assert (p_one >= 0).mean() > 0.02


def _bake_all(level_path, out, jobs: int, **ray):
    """The three ray stages with `ray` settings (64 samples), through the pipeline."""
    from bake import config, pipeline
    from bake.scene import load_level

    common = {"samples": 64, **ray}
    cfg = config.Config(stages={"vertex_ao": {"receivers": ["rigid"], "coarse": "warn", "method": "point", **common},
                                "lightmap_ao": {"texels_per_unit": 8.0, **common},
                                "ao_fields": {"voxel_size": 0.2, **common},
                                "character_ao": {"receivers": []}, "level_volume": {"receivers": []}, "occluders": {"sources": []}})
    plan = pipeline.make_plan(load_level(level_path, cfg.tags), cfg, out)
    pipeline.run(plan, jobs)
    return plan


def test_peel_backend_through_the_pipeline(tmp_path):
    """`backend: peel` for vertex_ao, lightmap_ao and ao_fields through `bake level`: the outputs do not
    depend on the thread count (byte for byte), and each stage's values converge to Embree's on the same
    directions (`ray-shared`) as the resolution rises (the mean difference does not grow at 4x the
    resolution, and is under 0.01 there: the crate's own faces are judged exactly, so its vertex AO equals
    Embree's)."""
    from bake.files import sha256_file
    from bake.lightmaps import stage as lightmap_ao
    from bake import pipeline
    from bake.vertex_ao import stage as vertex_ao
    from bake.fields import stage as ao_fields
    from conftest import box, write_level

    floor = quad((-3, -3, 0), (3, -3, 0), (3, 3, 0), (-3, 3, 0))
    wall = quad((-3, 2, 0), (3, 2, 0), (3, 2, 1.5), (-3, 2, 1.5))
    # Lifted off the floor: a receiver lying on another surface is where the backends differ by rule, not
    # by resolution (`test_a_receiver_on_another_surface`).
    crate_v, crate_f = box((-0.4, -0.4, 0.3), (0.4, 0.4, 1.1))
    level = write_level(tmp_path / "level.glb", [
        {"name": "floor", "vertices": floor[0], "faces": floor[1], "tags": ["structural"]},
        {"name": "wall", "vertices": wall[0], "faces": wall[1], "tags": ["structural"]},
        {"name": "crate", "vertices": crate_v, "faces": crate_f, "tags": ["rigid", "field"]}])
    ref = _bake_all(level, tmp_path / "ref", 2, backend="ray-shared")
    plans = {res: _bake_all(level, tmp_path / f"p{res}", 2, backend="peel", peel_resolution=res) for res in (64, 256)}
    _bake_all(level, tmp_path / "p64j1", 1, backend="peel", peel_resolution=64)
    hashes = [{p.relative_to(d).as_posix(): sha256_file(p) for p in sorted(d.rglob("*")) if p.is_file()
               and p.name not in ("report.json", "report.html")} for d in (tmp_path / "p64", tmp_path / "p64j1")]
    assert hashes[0] == hashes[1] and any(k.startswith("lightmaps/") for k in hashes[0])

    def results(plan, name, module):
        sp = next(s for s in plan.stages if s.name == name)
        return [module.load_result(t, pipeline.cache_path(plan.out, name, t.key).read_bytes()) for t in sp.tasks]

    readers = {"vertex_ao": (vertex_ao, lambda r: r.ao), "lightmap_ao": (lightmap_ao, lambda r: r.image.ravel()[r.texels]),
               "ao_fields": (ao_fields, lambda r: r.values.ravel())}
    for name, (module, read) in readers.items():
        base = np.concatenate([read(r) for r in results(ref, name, module)]).astype(np.float64)
        diffs = [np.abs(np.concatenate([read(r) for r in results(plans[res], name, module)]) - base).mean()
                 for res in (64, 256)]
        print(name, diffs)
        assert diffs[1] <= diffs[0] and diffs[1] < 0.01, name
