"""vertex_ao against the exact form factors of docs/references.md, baked through the real pipeline from glTF."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from bake.ao import analytic, sampling
from bake import tasks
from conftest import assert_within_error, bake_objects, grid, quad


def _sphere(centre, r=1.0, subdivisions=4):
    s = trimesh.creation.icosphere(subdivisions, radius=r)
    return {"name": "sphere", "vertices": s.vertices + centre, "faces": s.faces, "tags": ["structural"]}


def _inscribed_radius(obj) -> float:
    """Smallest distance from the sphere's centre to a face plane: the tessellated sphere holds this ball."""
    v = obj["vertices"] - obj["vertices"].mean(axis=0)
    a, b, c = (v[obj["faces"][:, k]] for k in range(3))
    n = np.cross(b - a, c - a)
    return float(np.min(np.abs(np.einsum("ij,ij->i", n, a)) / np.linalg.norm(n, axis=1)))


def _ground(n=40, half=6.0, **kw):
    v, f, nrm = grid(n, -half, half, -half, half)
    return {"name": "ground", "vertices": v, "faces": f, "normals": nrm, "tags": ["structural"], **kw}


@pytest.mark.parametrize("height", [2.0, 0.5], ids=["above_horizon", "horizon_crossing"])
def test_sphere_over_plane(tmp_path, height):
    """Ground receivers under a unit sphere at `height`: h > r is the above-horizon regime; h < r sinks the
    sphere into the ground so every receiver sees it cross its horizon (Snyder's formula).

    Tessellation error, derived: the icosphere contains the ball of its inscribed radius r_in and lies inside
    the unit ball, so its occluded directions are nested between theirs: 1 - F(r) <= AO <= 1 - F(r_in).
    """
    centre = np.array([0.0, 0.0, height])
    sphere = _sphere(centre)
    r_in = _inscribed_radius(sphere)
    baked = bake_objects(tmp_path, [_ground(), sphere], samples=256, method="point")["ground"]
    p = baked.vertices
    keep = np.hypot(p[:, 0], p[:, 1]) > 1.05  # receivers outside the sphere's footprint on the ground
    to_c = centre - p[keep]
    d = np.linalg.norm(to_c, axis=1)
    theta = np.arccos(to_c[:, 2] / d)
    lo = 1.0 - analytic.sphere(d, 1.0, theta)
    hi = 1.0 - analytic.sphere(d, r_in, theta)
    assert_within_error(baked.ao[keep], baked.se[keep], baked.samples[keep], lo, hi, f"sphere h={height}")
    if height < 1:
        cos2, sin2 = (to_c[:, 2] / d) ** 2, 1.0 / d ** 2
        assert np.all(cos2 < sin2), "every tested receiver must be in the horizon-crossing regime"


def test_perpendicular_wall(tmp_path):
    """A wall x in [-1, 2], z in [0, 1.5] standing at y = 1 on the ground (Howell B-4, two corner walls)."""
    v, f, nrm = grid(40, -3.0, 4.0, -3.0, 0.95)
    wall_v, wall_f = quad((-1, 1, 0), (2, 1, 0), (2, 1, 1.5), (-1, 1, 1.5))
    baked = bake_objects(tmp_path, [
        {"name": "ground", "vertices": v, "faces": f, "normals": nrm, "tags": ["structural"]},
        {"name": "wall", "vertices": wall_v, "faces": wall_f, "tags": ["structural"]}], samples=256,
        method="point")["ground"]
    p = baked.vertices
    exact = 1.0 - analytic.perpendicular_rectangle(p[:, 0], p[:, 1], -1.0, 2.0, 1.0, 1.5)
    assert_within_error(baked.ao, baked.se, baked.samples, exact, exact, "perpendicular wall")


def test_table_top(tmp_path):
    """Floor receivers under and around a table top [-1, 1] x [-0.5, 0.5] at height 1 (four corner rectangles)."""
    v, f, nrm = grid(40, -3.0, 3.0, -3.0, 3.0)
    top_v, top_f = quad((-1, -0.5, 1), (1, -0.5, 1), (1, 0.5, 1), (-1, 0.5, 1))
    baked = bake_objects(tmp_path, [
        {"name": "floor", "vertices": v, "faces": f, "normals": nrm, "tags": ["structural"]},
        {"name": "top", "vertices": top_v, "faces": top_f, "tags": ["structural"]}], samples=256,
        method="point")["floor"]
    p = baked.vertices
    exact = 1.0 - analytic.parallel_rectangle(p[:, 0], p[:, 1], -1.0, 1.0, -0.5, 0.5, 1.0)
    assert_within_error(baked.ao, baked.se, baked.samples, exact, exact, "table top")
    centre = np.argmin(np.linalg.norm(p[:, :2], axis=1))
    assert baked.ao[centre] < 0.7  # the darkening under the top is there: exact 1 - F = 0.553 at the centre


def _wall_scene():
    v, f, nrm = grid(16, -3.0, 4.0, -3.0, 0.95)
    wall_v, wall_f = quad((-1, 1, 0), (2, 1, 0), (2, 1, 1.5), (-1, 1, 1.5))
    return [{"name": "ground", "vertices": v, "faces": f, "normals": nrm, "tags": ["structural"]},
            {"name": "wall", "vertices": wall_v, "faces": wall_f, "tags": ["structural"]}]


@pytest.mark.parametrize("samples,method", [(64, "point"), (256, "point"), (64, "least_squares"),
                                            (256, "least_squares")])
def test_reported_error_matches_spread_across_seeds(tmp_path, samples, method):
    """The reported standard error is conservative, and not by much: over 12 seeds, the RMS of each
    receiver's reported SE is at least the observed spread of its values across seeds (pooled over
    receivers; 10% allowed for that spread's own noise) and at most sqrt(R) times it. The R replicates are
    blocks of one Sobol sequence (`sampling.Sequence`): their spread is that of R independent m-point
    estimates, while their union is an R m-point net. With variance falling as N^-a, the overstatement is
    R^((a - 1) / 2): R^(1/4) = 1.68 for a = 3/2 (a 2D integrand with edges, Owen-scrambled nets), sqrt(R)
    at most (a = 2, smooth). For least squares: the spread of the replicate fits (`vertex_ao._least_squares`)."""
    runs = [bake_objects(tmp_path / f"s{seed}", _wall_scene(), samples=samples, seed=seed, method=method)["ground"]
            for seed in range(12)]
    ao = np.stack([r.ao for r in runs])
    se = np.stack([r.se for r in runs])
    occluded = ao.std(axis=0) > 0
    observed = np.sqrt(np.mean(ao[:, occluded].var(axis=0, ddof=1)))
    reported = np.sqrt(np.mean(se[:, occluded] ** 2))
    print(f"{method}, samples {samples}: observed spread {observed:.5f}, reported SE {reported:.5f}, "
          f"ratio {reported / observed:.3f}")
    r = sampling.REPLICATES
    assert 1 / 1.1 <= reported / observed <= np.sqrt(r)


def _table_scene(n=30, **ground_kw):
    v, f, nrm = grid(n, -3.0, 3.0, -3.0, 3.0)
    top_v, top_f = quad((-1, -0.5, 1), (1, -0.5, 1), (1, 0.5, 1), (-1, 0.5, 1))
    return [{"name": "floor", "vertices": v, "faces": f, "normals": nrm, "tags": ["structural"], **ground_kw},
            {"name": "top", "vertices": top_v, "faces": top_f, "tags": ["structural"], **ground_kw}]


def _matrix(scale=1.0, translate=(0.0, 0.0, 0.0), tilt=0.0):
    c, s = np.cos(tilt), np.sin(tilt)
    m = np.diag([scale, scale, scale, 1.0])
    m[:3, :3] = m[:3, :3] @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    m[:3, 3] = translate
    return m


TRANSFORMS = {
    "translate_1e5": _matrix(translate=(1e5, -1e5, 1e5), tilt=0.3),
    "scale_1e-3": _matrix(scale=1e-3, tilt=0.3),
    "scale_1e3": _matrix(scale=1e3, tilt=0.3),
}


@pytest.mark.parametrize("name", list(TRANSFORMS))
def test_table_top_is_invariant_under_translation_and_scale(tmp_path, name):
    """The table scene placed by a node transform 1e5 units from the origin, or scaled by 1e-3 or 1e3 (and
    tilted, so no axis is special), gives the untransformed scene's exact AO within its errors."""
    m = TRANSFORMS[name]
    baked = bake_objects(tmp_path, _table_scene(matrix=m), samples=256, method="point")["floor"]
    local = (np.linalg.inv(m) @ np.c_[baked.vertices, np.ones(len(baked.vertices))].T).T[:, :3]
    exact = 1.0 - analytic.parallel_rectangle(local[:, 0], local[:, 1], -1.0, 1.0, -0.5, 0.5, 1.0)
    assert_within_error(baked.ao, baked.se, baked.samples, exact, exact, f"table {name}")


@pytest.mark.parametrize("name", list(TRANSFORMS) + ["vertices_at_1e5", "extent_2e5"])
def test_flat_ground_has_no_self_intersection(tmp_path, name):
    """A ground and a coplanar duplicate of it (z-fighting faces), alone: every vertex must be exactly 1.

    Self-intersection speckle (a ray hitting its own or the twin surface) would show as AO < 1. Cases: the
    transforms above; float32 vertex data stored 1e5 from the origin (axis-aligned: tilted float32 data there
    is not coplanar, its rounding makes real bumps of 0.008 units); a tilted ground 2e5 units wide, whose
    vertices sit up to 1e5 from the rebased centre, so the ULP-scaled origin offset is what saves them.
    """
    v, f, nrm = grid(24, -3.0, 3.0, -3.0, 3.0)
    m = TRANSFORMS.get(name)
    if name == "vertices_at_1e5":
        v = v + 1e5
    elif name == "extent_2e5":
        v = v * (1e5 / 3.0) @ _matrix(tilt=0.3)[:3, :3].T
        nrm = nrm @ _matrix(tilt=0.3)[:3, :3].T
    objs = [{"name": n, "vertices": v, "faces": f, "normals": nrm, "tags": ["structural"], "matrix": m}
            for n in ("ground", "ground_twin")]
    baked = bake_objects(tmp_path, objs, samples=256)
    for b in baked.values():
        assert np.all(b.ao == 1.0) and np.all(b.se == 0.0)


@pytest.mark.parametrize("distance", [0.0, 1e-6])
def test_cutoff_near_zero_gives_no_occlusion(tmp_path, distance):
    """D -> 0: nothing is close enough to occlude, so AO is exactly 1 everywhere (falloff 1)."""
    baked = bake_objects(tmp_path, _table_scene(), samples=64, distance=distance, falloff=1.0)
    assert all(np.all(b.ao == 1.0) for b in baked.values())


def test_huge_falloff_exponent_stays_finite_and_monotone(tmp_path):
    """p = 1e6 makes (1 - t/D)^p vanish for any t > 0: AO is finite, in [0, 1], and never below p = 1's AO
    (the weight falls with p), which itself lies below the binary AO within D."""
    runs = {p: bake_objects(tmp_path / str(p), _table_scene(), samples=256, distance=2.0, falloff=p)["floor"]
            for p in (0.0, 1.0, 1e6)}
    huge, one, binary = runs[1e6], runs[1.0], runs[0.0]
    assert np.all(np.isfinite(huge.ao)) and np.all((huge.ao >= 0) & (huge.ao <= 1))
    assert np.all(huge.ao == 1.0)  # the top is 1 unit above the floor: w = (1 - 1/2)^1e6 underflows to 0
    assert np.all(one.ao >= binary.ao - 4 * np.hypot(one.se, binary.se))


def test_concave_corner(tmp_path):
    """Receivers on the inside edge of a floor meeting a wall at 90 degrees, normal bisecting the corner.

    Exact: the open quarter-space w.y > 0, w.z > 0 projects to (1/pi) * int (w.y + w.z)/sqrt(2) dw =
    (pi/2 + pi/2) / (sqrt(2) pi), so AO = 1/sqrt(2). D = 1 keeps the finite planes' ends out of reach.
    """
    n = 20
    xs = np.linspace(-5, 5, n + 1)
    ts = np.linspace(0, 5, n + 1)
    X, T = np.meshgrid(xs, ts, indexing="ij")
    floor = np.stack([X.ravel(), T.ravel(), np.zeros(X.size)], 1)
    wall = np.stack([X.ravel(), np.zeros(X.size), T.ravel()], 1)
    _, f, _ = grid(n, 0, 1, 0, 1)
    nf, nw = np.tile([0.0, 0.0, 1.0], (len(floor), 1)), np.tile([0.0, 1.0, 0.0], (len(wall), 1))
    edge = T.ravel() == 0
    nf[edge] = nw[edge] = np.array([0.0, 1.0, 1.0]) / np.sqrt(2)
    obj = {"name": "corner", "vertices": np.concatenate([floor, wall]), "faces": np.concatenate([f, f + len(floor)]),
           "normals": np.concatenate([nf, nw]), "tags": ["structural"]}
    b = bake_objects(tmp_path, [obj], samples=1024, distance=1.0, method="point")["corner"]
    sel = np.concatenate([edge, edge]) & (np.abs(b.vertices[:, 0]) < 4)
    exact = np.full(sel.sum(), 1.0 / np.sqrt(2.0))
    assert_within_error(b.ao[sel], b.se[sel], b.samples[sel], exact, exact, "concave corner")


def _post_in_plank():
    """A plank (box) pierced by a square post whose middle ring of vertices lies inside the plank: those
    four are buried, the post's end rings are not. Rigid: self AO."""
    plank = trimesh.creation.box(extents=(2.0, 2.0, 0.2))
    square = np.array([[-0.1, -0.1], [0.1, -0.1], [0.1, 0.1], [-0.1, 0.1]])
    rings = np.concatenate([np.c_[square, np.full(4, z)] for z in (-1.0, 0.0, 1.0)])
    sides = [[r * 4 + k, r * 4 + (k + 1) % 4, (r + 1) * 4 + (k + 1) % 4] for r in (0, 1) for k in range(4)]
    sides += [[r * 4 + k, (r + 1) * 4 + (k + 1) % 4, (r + 1) * 4 + k] for r in (0, 1) for k in range(4)]
    caps = [[0, 2, 1], [0, 3, 2], [8, 9, 10], [8, 10, 11]]
    v = np.concatenate([plank.vertices, rings])
    f = np.concatenate([plank.faces, np.array(sides + caps) + 8])
    return {"name": "plank", "vertices": v, "faces": f}, np.arange(12, 16)


def test_buried_vertices_are_moved_out_or_filled(tmp_path):
    """The post's middle ring lies inside the plank: its probe rays hit back faces, so each is moved along
    its faces to the first unburied spot and baked there, instead of reading black (AO 0) and darkening
    the post. A collar wholly inside the plank has no unburied spot nor neighbour: it stays at the defined
    value 0 (fully occluded; nobody sees it). Everything else is untouched."""
    obj, ring = _post_in_plank()
    collar = trimesh.creation.box(extents=(0.4, 0.4, 0.1))
    collar_idx = np.arange(len(obj["vertices"]), len(obj["vertices"]) + 8)
    obj = {**obj, "vertices": np.concatenate([obj["vertices"], collar.vertices]),
           "faces": np.concatenate([obj["faces"], collar.faces + len(obj["vertices"])])}
    on = bake_objects(tmp_path / "on", [obj], samples=64, method="point")["plank"]
    off = bake_objects(tmp_path / "off", [obj], samples=64, inside_threshold=None, method="point")["plank"]
    report = json.loads((tmp_path / "on" / "out" / "report.json").read_text())["stages"]["vertex_ao"]["objects"][0]
    assert (report["buried_moved"], report["buried_filled"], report["buried_unresolved"]) == (4, 0, 8)
    assert np.all(off.ao[ring] < 0.05)  # without the test they read (nearly) fully occluded
    assert np.all(on.ao[ring] > 0.3)
    assert np.all(on.ao[collar_idx] == 0.0)
    rest = np.setdiff1d(np.arange(len(on.ao)), np.concatenate([ring, collar_idx]))
    np.testing.assert_array_equal(on.ao[rest], off.ao[rest])


def test_fill_from_neighbours_grows_ring_by_ring():
    """A path 0-1-2-3-4, 1 to 3 invalid: 1 takes 0's value and 3 takes 4's, then 2 the mean of 1 and 3."""
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 4]])
    valid = np.array([True, False, False, False, True])
    out, now_valid = tasks.fill_from_neighbours(np.array([[1.0], [0.0], [0.0], [0.0], [0.5]]), valid, edges)
    np.testing.assert_allclose(out[:, 0], [1.0, 1.0, 0.75, 0.5, 0.5])
    assert now_valid.all()


def _fan(n=500, depth=0.5):
    """A bowl facing up: one centre vertex used by n triangles, the rim 1 away and `depth` higher (the
    centre sees the rim up to atan(depth) above its horizon: AO about 1 - sin^2 = 0.8; the rim's normals
    lean 27 degrees in: about 0.95)."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    v = np.r_[[[0.0, 0.0, 0.0]], np.c_[np.cos(a), np.sin(a), np.full(n, depth)]]
    f = np.c_[np.zeros(n, int), 1 + np.arange(n), 1 + (np.arange(n) + 1) % n]
    return v, f


def _needles():
    """A zig-zag fold of 40 needle triangles, 1000:1 (1 long, 1e-3 wide), folded 90 degrees in the middle."""
    xs = np.linspace(0, 0.02, 21)
    top = np.c_[xs, np.zeros(21), np.ones(21)]
    mid = np.c_[xs, np.zeros(21), np.zeros(21)]
    out = np.c_[xs, np.ones(21), np.zeros(21)]
    v = np.concatenate([top, mid, out])
    f = [[i, 21 + i, i + 1] for i in range(20)] + [[21 + i, 21 + i + 1, i + 1] for i in range(20)]
    f += [[21 + i, 42 + i, 21 + i + 1] for i in range(20)] + [[42 + i, 42 + i + 1, 21 + i + 1] for i in range(20)]
    return v, np.array(f)


STIFF = {
    # Nothing occludes a lone triangle: every value is exactly 1.
    "single_triangle": lambda: [{"name": "t", "vertices": np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]),
                                 "faces": np.array([[0, 1, 2]])}],
    # The centre of 500 triangles is the bowl's darkest: finite, in [0, 1], below the rim's mean.
    "vertex_of_500_triangles": lambda: [{"name": "t", "vertices": _fan()[0], "faces": _fan()[1]}],
    # Needles 1000:1 folded into a corner: finite, in [0, 1], the fold darker than the free edges.
    "needles_1000_to_1": lambda: [{"name": "t", "vertices": _needles()[0], "faces": _needles()[1]}],
    # A structural box wholly inside another: no visible point, so it reads 0 (nobody sees it).
    "all_vertices_buried": lambda: [
        {"name": "t", "vertices": trimesh.creation.box(extents=(0.5, 0.5, 0.5)).vertices,
         "faces": trimesh.creation.box(extents=(0.5, 0.5, 0.5)).faces, "tags": ["structural"]},
        {"name": "outer", "vertices": trimesh.creation.box(extents=(2, 2, 2)).vertices,
         "faces": trimesh.creation.box(extents=(2, 2, 2)).faces, "tags": ["structural"]}],
}


@pytest.mark.parametrize("name", list(STIFF))
def test_least_squares_stiff_cases_give_finite_values_and_no_warnings(tmp_path, name):
    """Stiff meshes through the least-squares path: finite values in [0, 1], the behaviour stated per case
    in STIFF, and no warning (numpy, scipy's solver) reaching the user (warnings are errors here)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        b = bake_objects(tmp_path, STIFF[name](), samples=256, distance=2.0)["t"]
    assert np.all(np.isfinite(b.ao)) and np.all((b.ao >= 0) & (b.ao <= 1)) and np.all(np.isfinite(b.se))
    if name == "single_triangle":
        assert np.all(b.ao == 1.0) and np.all(b.se == 0.0)
    elif name == "vertex_of_500_triangles":
        assert b.ao[0] < b.ao[1:].mean() - 0.05 and b.ao[0] < 0.9
    elif name == "needles_1000_to_1":
        fold, edges = b.ao[21:42].mean(), np.r_[b.ao[:21], b.ao[42:]].mean()
        assert fold < edges - 0.1
    else:
        assert np.all(b.ao == 0.0)


def test_least_squares_far_from_the_origin_matches_the_origin(tmp_path):
    """The table scene 1e5 units from the origin (tilted), baked by least squares, gives the values the
    untransformed scene gets within their standard errors (4.5 SE: Bonferroni-like over the vertices)."""
    here = bake_objects(tmp_path / "here", _table_scene(), samples=256)["floor"]
    far = bake_objects(tmp_path / "far", _table_scene(matrix=TRANSFORMS["translate_1e5"]), samples=256)["floor"]
    se = np.hypot(here.se, far.se).astype(np.float64)
    assert np.all(np.abs(here.ao.astype(np.float64) - far.ao) <= 4.5 * se + 1e-6)


def _box_on_plate():
    """One prop: a 1 m box standing on a 4 x 4 m plate of two triangles per face, too coarse for vertex AO
    (the plate's AO falls steeply beside the box, its vertices are 2 m away)."""
    plate = trimesh.creation.box(bounds=[[-2, -2, -0.05], [2, 2, 0.0]])
    cube = trimesh.creation.box(bounds=[[-0.5, -0.5, 0.0], [0.5, 0.5, 1.0]])
    v = np.concatenate([plate.vertices, cube.vertices])
    return {"name": "prop", "vertices": v, "faces": np.concatenate([plate.faces, cube.faces + 8])}


def _bake_prop(tmp_path, **vertex):
    from bake import config, pipeline
    from bake.scene import load_level
    from conftest import write_level

    level = write_level(tmp_path / "level.glb", [_box_on_plate()])
    off = {"receivers": []}
    cfg = config.Config(stages={"vertex_ao": {"distance": 2.0, **vertex}, "ao_fields": off, "character_ao": off,
                                "occluders": {"sources": []}})
    plan = pipeline.make_plan(load_level(level, cfg.tags), cfg, tmp_path / "out")
    return plan, pipeline.run(plan)


def test_a_mesh_too_coarse_for_vertex_ao_goes_to_the_lightmaps(tmp_path):
    """The box on a plate: its vertex AO's representation error is far above max_error, so (coarse:
    lightmap, the default) it is baked into the lightmap pages instead, with a warning naming it and the
    figure: level.glb gives it an occlusionTexture on TEXCOORD_1 and no `_AO`, and the lightmap's own
    representation error (bilinear reads against traced AO at held-out points) is within max_error. The
    plan knew of it only once vertex_ao had baked; the next plan lists it, cached."""
    from bake.formats import gltf
    from bake import pipeline
    from bake.scene import load_level

    plan, rep = _bake_prop(tmp_path)
    assert next(sp for sp in plan.stages if sp.name == "lightmap_ao").tasks  # planned once vertex_ao ran
    vrow = rep["stages"]["vertex_ao"]["objects"][0]
    lrow = rep["stages"]["lightmap_ao"]["objects"][0]
    assert vrow["lightmapped"] and lrow["name"] == "prop"
    assert lrow["representation"]["rms"] <= 0.08 < vrow["representation"]["rms"]
    assert any(w.startswith("prop: per-vertex AO differs") and "lightmap pages instead" in w for w in rep["warnings"])
    doc = gltf.read(tmp_path / "out" / "level.glb")
    prim = doc.json["meshes"][doc.json["nodes"][0]["mesh"]]["primitives"][0]
    assert "_AO" not in prim["attributes"] and "TEXCOORD_1" in prim["attributes"]
    assert doc.json["materials"][prim["material"]]["occlusionTexture"]["texCoord"] == 1
    print(f"box on a plate: vertex AO {vrow['representation']['rms']:.3f} RMS, lightmap "
          f"{lrow['representation']['rms']:.3f} RMS")
    cfg = plan.config
    again = pipeline.make_plan(load_level(tmp_path / "level.glb", cfg.tags), cfg, tmp_path / "out")
    lm = next(sp for sp in again.stages if sp.name == "lightmap_ao")
    assert not lm.pending and [t.name for t in lm.tasks] == ["prop"] and all(lm.cached.values())
    assert "prop: unchanged: cached" in "\n".join(pipeline.describe(again))


def test_coarse_warn_keeps_the_vertex_ao_and_warns(tmp_path):
    from conftest import read_ao

    _, rep = _bake_prop(tmp_path, coarse="warn")
    assert rep["stages"]["lightmap_ao"]["status"] == "skipped"
    assert not rep["stages"]["vertex_ao"]["objects"][0]["lightmapped"]
    assert "prop" in read_ao(tmp_path / "out" / "level.glb")
    assert any(w.startswith("prop: per-vertex AO differs") and "coarse: warn" in w for w in rep["warnings"])


def test_only_vertex_ao_bakes_a_fresh_out_and_warns_of_what_it_hands_over(tmp_path):
    """`--only vertex_ao` into a fresh OUT bakes vertex AO; the prop it hands to the lightmaps (too coarse) is
    named in a warning with the command that bakes it, and has neither `_AO` nor a lightmap until that
    command runs; `--only lightmap_ao` then bakes its lightmap, with what vertex_ao cached."""
    from bake import config, pipeline
    from bake.formats import gltf
    from bake.scene import load_level
    from conftest import write_level

    level = write_level(tmp_path / "level.glb", [_box_on_plate()])
    off = {"receivers": []}
    cfg = config.Config(stages={"vertex_ao": {"distance": 2.0}, "ao_fields": off, "character_ao": off,
                                "occluders": {"sources": []}})
    out = tmp_path / "out"
    first = pipeline.run(pipeline.make_plan(load_level(level, cfg.tags), cfg, out, only=("vertex_ao",)))
    assert first["stages"]["vertex_ao"]["objects"][0]["lightmapped"]
    assert first["stages"]["lightmap_ao"]["status"] == "skipped"
    said = [w for w in first["warnings"] if w.startswith("--only vertex_ao")]
    assert len(said) == 1 and "(prop)" in said[0] and "--only lightmap_ao" in said[0], first["warnings"]
    doc = gltf.read(out / "level.glb")
    assert not any("_AO" in p["attributes"] or "material" in p for m in doc.json["meshes"] for p in m["primitives"])
    again = pipeline.run(pipeline.make_plan(load_level(level, cfg.tags), cfg, out, only=("vertex_ao",)))
    assert again["stages"]["vertex_ao"]["totals"]["cached"] == 1
    assert [w for w in again["warnings"] if w.startswith("--only vertex_ao")] == said  # known from the cache now
    second = pipeline.run(pipeline.make_plan(load_level(level, cfg.tags), cfg, out, only=("lightmap_ao",)))
    assert second["stages"]["vertex_ao"]["status"] == "skipped" and not second["warnings"]
    assert [o["name"] for o in second["stages"]["lightmap_ao"]["objects"]] == ["prop"]
    doc = gltf.read(out / "level.glb")
    assert all("occlusionTexture" in doc.json["materials"][p["material"]] and "TEXCOORD_1" in p["attributes"]
               for m in doc.json["meshes"] for p in m["primitives"])


def test_max_error_and_coarse_are_judged_after_the_bake(tmp_path):
    """max_error and coarse only judge a baked result: changing them re-bakes nothing, and the prop that
    was too coarse at 0.08 keeps its vertex AO at 0.5 (no lightmap task for it, its `_AO` back)."""
    from bake import pipeline
    from bake.scene import load_level
    from conftest import read_ao

    plan, _ = _bake_prop(tmp_path)
    cfg = plan.config
    cfg.stages["vertex_ao"]["max_error"] = 0.5
    again = pipeline.make_plan(load_level(tmp_path / "level.glb", cfg.tags), cfg, tmp_path / "out")
    assert all(next(sp for sp in again.stages if sp.name == "vertex_ao").cached.values())
    rep = pipeline.run(again)
    assert rep["stages"]["vertex_ao"]["totals"]["cached"] == 1 and rep["stages"]["lightmap_ao"]["status"] == "skipped"
    assert "prop" in read_ao(tmp_path / "out" / "level.glb") and not any("prop: per-vertex" in w for w in rep["warnings"])


def test_an_object_is_too_coarse_when_its_error_bound_exceeds_max_error(tmp_path):
    """Too coarse is judged on the representation error's 95% upper bound, not its held-out RMS alone: with
    max_error between the two the prop still goes to the lightmaps (warned, no `_AO`); just above the bound
    it keeps its vertex AO. Judged after the bake: neither re-bakes it."""
    from bake import pipeline
    from bake.scene import load_level
    from conftest import read_ao

    plan, rep = _bake_prop(tmp_path)
    fig = next(o for o in rep["stages"]["vertex_ao"]["objects"] if o["name"] == "prop")["representation"]
    assert fig["rms"] < fig["rms_bound"] < 1
    cfg = plan.config
    for max_error, handed in (((fig["rms"] + fig["rms_bound"]) / 2, True), (min(1.0, fig["rms_bound"] + 1e-6), False)):
        cfg.stages["vertex_ao"]["max_error"] = max_error
        again = pipeline.make_plan(load_level(tmp_path / "level.glb", cfg.tags), cfg, tmp_path / "out")
        rep = pipeline.run(again)
        assert rep["stages"]["vertex_ao"]["totals"]["cached"] == 1
        assert ("prop" not in read_ao(tmp_path / "out" / "level.glb")) == handed
        assert any("prop: per-vertex" in w and "95% bound" in w for w in rep["warnings"]) == handed


def test_contact_vertices_read_half_with_the_point_method(tmp_path):
    """A one-sided wall (facing +y) standing on a floor (a grid, facing +z), both structural. A floor
    vertex on the wall's foot lies on the wall's plane inside its extent: under the contact rule every ray
    into the wall's front meets it at t = 0 (w = 1), as from a point just in front of it, and nothing else
    occludes, so AO is exactly 1/2 for any D and falloff; a wall vertex on the floor likewise (every ray
    going down enters the floor's front at t = 0). Embree's either-way t = 0 hits read them near 0."""
    floor_v, floor_f, floor_n = grid(8, -1, 1, -1, 1)
    # Two quads, so the wall has a vertex (0, 0, 0) on the foot away from its ends.
    wall_v = np.array([[-1, 0, 0], [1, 0, 0], [1, 0, 1], [-1, 0, 1], [0, 0, 0], [0, 0, 1]], float)
    wall_f = np.array([[0, 4, 5], [0, 5, 3], [4, 1, 2], [4, 2, 5]])
    objs = [{"name": "floor", "vertices": floor_v, "faces": floor_f, "normals": floor_n, "tags": ["structural"]},
            {"name": "wall", "vertices": wall_v, "faces": wall_f, "normals": np.tile([0, 1.0, 0], (6, 1)),
             "tags": ["structural"]}]
    baked = bake_objects(tmp_path, objs, samples=256, method="point", distance=2.0)
    f, w = baked["floor"], baked["wall"]
    foot = (np.abs(f.vertices[:, 1]) < 1e-9) & (np.abs(f.vertices[:, 0]) < 0.99)
    base = np.flatnonzero((np.abs(w.vertices[:, 2]) < 1e-9) & (np.abs(w.vertices[:, 0]) < 0.99))
    assert foot.sum() == 7 and len(base) == 1
    assert_within_error(f.ao[foot], f.se[foot], f.samples[foot], 0.5, 0.5, "floor at the wall's foot")
    assert_within_error(w.ao[base], w.se[base], w.samples[base], 0.5, 0.5, "wall on the floor")
