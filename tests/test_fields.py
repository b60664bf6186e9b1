"""ao_fields: the 2-band encoding against exact references, a table against Embree, composition, transforms,
stiff grids, the output files. Small scenes baked through the real pipeline, read back from the EXR."""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import trimesh

from bake import analytic, config, fields, pipeline, sampling, tasks as tasks_mod, vertex_ao
from bake.fields import grid as grid_mod, stage as ao_fields
from bake.images import read_exr
from bake.scene import load_level
from conftest import FAMILY_ALPHA, assert_within_error, write_level

#: Half-float storage error of a read AO: each of a and rgb is rounded to 11 significant bits (relative
#: error <= 2^-11), a <= 1 and |v| <= 1/4 (a hemisphere of visibility), so |a| + (2/sqrt(3)) |rgb| <= 1.5.
HALF = 1.5 * 2.0 ** -11


def bake_fields(tmp, objects, jobs=1, **settings):
    """Write `objects` as a level and bake ao_fields alone with `settings`; (plan, report)."""
    tmp.mkdir(parents=True, exist_ok=True)
    level_path = write_level(tmp / "level.glb", objects)
    cfg = config.Config(stages={"vertex_ao": {"receivers": []}, "lightmap_ao": {"receivers": []},
                                "ao_fields": settings})
    plan = pipeline.make_plan(load_level(level_path, cfg.tags), cfg, tmp / "out")
    return plan, pipeline.run(plan, jobs)


def baked(plan, name):
    """(the field as written, loaded from its JSON and EXR; its cached result; node SE (nz, ny, nx, 1))."""
    sp = next(s for s in plan.stages if s.name == ao_fields.NAME)
    task = next(t for t in sp.tasks if name in [o.name for o in t.objects])
    res = ao_fields.load_result(task, pipeline.cache_path(plan.out, ao_fields.NAME, task.key).read_bytes())
    se = np.zeros(res.grid.count)
    se[res.interior] = res.se
    nx, ny, nz = res.grid.dims
    return fields.load(plan.out / "fields" / f"{name}.json"), res, se.reshape(nz, ny, nx, 1)


def point_se(field, se_nodes, points, transform=None):
    return fields.corner_max(field, se_nodes, points, transform)[:, 0]


def two_band_sphere(d, theta, r=1.0):
    """The 2-band SH AO of a receiver at distance d from a sphere of radius r (REFERENCES.md, "Zonal
    harmonics"): 1 - [(1 - cos a)/2 + (sin^2 a / 2) cos theta], sin a = r/d, clamped as `evaluate` does."""
    s2 = (r / d) ** 2
    return np.clip(1.0 - ((1.0 - np.sqrt(1.0 - s2)) / 2.0 + s2 / 2.0 * np.cos(theta)), 0.0, 1.0)


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def box(lo, hi):
    b = trimesh.creation.box(bounds=np.array([lo, hi], float))
    return np.asarray(b.vertices), np.asarray(b.faces)


def merge(*parts):
    verts, faces, off = [], [], 0
    for v, f in parts:
        verts.append(v)
        faces.append(f + off)
        off += len(v)
    return np.concatenate(verts), np.concatenate(faces)


def table():
    """A table: top 1.2 x 0.1 x 0.8 at y in [0.7, 0.8], four 0.05 m legs standing on y = 0. Grown by
    D = 1 its box is 3.2 x 2.8 x 2.8: with 0.1 m voxels, y = 0 is a node plane."""
    legs = [box((x - 0.025, 0.0, z - 0.025), (x + 0.025, 0.7, z + 0.025))
            for x in (-0.55, 0.55) for z in (-0.35, 0.35)]
    return merge(box((-0.6, 0.7, -0.4), (0.6, 0.8, 0.4)), *legs)


# The sphere: r = 1, p = 0, D = 2.6. Receivers at d in [1.4, 2.0] and the nodes of their cells
# (at most 0.2 sqrt(3) farther) see the whole sphere within D (its hits are at most sqrt(d^2 - 1) away),
# so their visibility is the unbounded cap's, and the 2-band formula is exact for them.
SPHERE = dict(distance=2.6, falloff=0.0, voxel_size=0.2, samples=256)


@pytest.fixture(scope="module")
def sphere_field(tmp_path_factory):
    s = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    plan, _ = bake_fields(tmp_path_factory.mktemp("sphere"), [
        {"name": "ball", "vertices": s.vertices, "faces": s.faces, "normals": s.vertex_normals,
         "tags": ["field"]}], **SPHERE)
    # The polyhedron lies between the spheres of its inradius and of radius 1, so its occluded set lies
    # between their caps. 2-band AO = 1 - (1/4pi) * integral of O(w) (1 + 2 w.n), and |1 + 2 w.n| <= 3 on
    # the caps' difference (area 2 pi (cos a_in - cos a_1)): within 1.5 (cos a_in - cos a_1).
    tri = s.vertices[s.faces]
    r_in = np.abs(np.einsum("ij,ij->i", unit(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])),
                            tri[:, 0])).min()
    return plan, r_in


def tessellation(d, r_in):
    return 1.5 * (np.sqrt(1.0 - (r_in / d) ** 2) - np.sqrt(1.0 - 1.0 / d ** 2))


def test_sphere_nodes_match_the_two_band_formula(sphere_field):
    """At the nodes themselves (no interpolation) only Monte Carlo, tessellation and half-float storage
    error remain: every node with d in [1.4, 2.35], with random normals, against the 2-band formula."""
    plan, r_in = sphere_field
    f, res, se = baked(plan, "ball")
    nodes = res.grid.nodes()
    d = np.linalg.norm(nodes, axis=1)
    sel = (d >= 1.4) & (d <= 2.0 + 0.2 * math.sqrt(3))
    normals = unit(np.random.default_rng(1).normal(size=(int(sel.sum()), 3)))
    ao = fields.evaluate(f.values.reshape(-1, 4)[sel], normals)
    theta = np.arccos(np.clip(np.einsum("ij,ij->i", normals, -unit(nodes[sel])), -1, 1))
    exact = two_band_sphere(d[sel], theta)
    slack = tessellation(d[sel], r_in) + HALF
    assert_within_error(ao, se.ravel()[sel], np.full(len(ao), 256), exact - slack, exact + slack,
                        "sphere field nodes vs 2-band")


def exact_sphere_field(f, res):
    """The field with each node's exact 2-band value for the unit sphere: Vbar = (1 + cos a) / 2 and
    v = -(sin^2 a / 4) s, s the direction to the centre (the cap's mean visibility and first moment).
    Nodes inside the sphere keep the baked (filled) value; no receiver's cell uses them."""
    nodes = res.grid.nodes()
    d = np.linalg.norm(nodes, axis=1)
    out = f.values.reshape(-1, 4).astype(np.float64)
    ok = d > 1.0
    s2 = 1.0 / d[ok] ** 2
    out[ok] = fields.encode((1.0 + np.sqrt(1.0 - s2)) / 2.0, (s2 / 4.0)[:, None] * unit(nodes[ok]))
    return dataclasses.replace(f, values=out.reshape(f.values.shape))


def test_sphere_field_at_receivers_all_around_matches_the_two_band_formula(sphere_field):
    """Receivers at random points all around (d in [1.4, 2]) with random normals, so the angle to the
    centre covers [0, pi] and the horizon crossing. The sampled field is linear in its nodes, so its
    expectation is the trilinear interpolant of the exact 2-band node values: against that, only Monte
    Carlo (the largest SE of the cell's nodes), tessellation and half-float error remain. The interpolation
    error (the interpolant against the formula itself) is printed, and the representation's own error,
    2-band against the exact form factor, as a table over distance and angle."""
    plan, r_in = sphere_field
    f, res, se = baked(plan, "ball")
    rng = np.random.default_rng(2)
    n = 3000
    u = unit(rng.normal(size=(n, 3)))
    d = rng.uniform(1.4, 2.0, n)
    pts = u * d[:, None]
    normals = unit(rng.normal(size=(n, 3)))
    theta = np.arccos(np.clip(np.einsum("ij,ij->i", normals, -u), -1, 1))
    ao = fields.ao([f], pts, normals)
    expected = fields.ao([exact_sphere_field(f, res)], pts, normals)
    interp = expected - two_band_sphere(d, theta)
    print(f"trilinear interpolation error of the exact 2-band field (h = 0.2 r): RMS "
          f"{np.sqrt(np.mean(interp ** 2)):.5f}, max {np.abs(interp).max():.5f}")
    slack = tessellation(d, r_in) + HALF
    assert_within_error(ao, point_se(f, se, pts), np.full(n, 256), expected - slack, expected + slack,
                        "sphere field vs interpolated 2-band")

    print("\nrepresentation error of the 2-band field against the exact sphere form factor")
    print(f"{'d/r':>5} {'theta':>6} {'field':>7} {'2-band':>7} {'exact':>7} {'field-exact':>11}")
    worst = 0.0
    for dist in (1.4, 1.7, 2.0):
        for deg in (0, 45, 90, 120, 135, 180):
            t = math.radians(deg)
            p = np.array([[dist, 0.0, 0.0]])
            nrm = np.array([[-math.cos(t), math.sin(t), 0.0]])
            got = fields.ao([f], p, nrm)[0]
            two = two_band_sphere(dist, t)
            true = 1.0 - analytic.sphere(dist, 1.0, t)
            worst = max(worst, abs(two - true))
            print(f"{dist:5.2f} {deg:6d} {got:7.4f} {two:7.4f} {true:7.4f} {got - true:11.4f}")
    # The representation error is real and of the size REFERENCES.md's example shows (0.3642 vs 0.2997).
    assert worst > 0.05


TABLE = dict(distance=1.0, falloff=0.0, voxel_size=0.1, samples=256)


def reference_ao(obj, points, normals, samples, **settings):
    """Independent references at world points from Embree against `obj` alone: the hemisphere AO
    (`vertex_ao.estimate`, the ground truth) and the 2-band value with no grid (`ao_fields.visibility`);
    each with its SE."""
    scene = tasks_mod.occluder_scene([obj])
    key = sampling.object_key(7, "reference")
    truth = vertex_ao.estimate(scene, points, normals, key,
                               vertex_ao.Settings(samples=samples, inside_threshold=None, **settings))
    vis = ao_fields.visibility(scene, points, ao_fields.Settings(samples=samples, **settings), key ^ np.uint64(1))
    return truth.ao, truth.se, fields.evaluate(vis.values, normals), vis.se


def test_table_field_on_the_floor_against_embree(tmp_path):
    """A table's field on the floor under and around it against Embree AO from the table alone (same
    points, D and falloff). At floor points on the field's nodes: the field equals the 2-band value there
    within Monte Carlo; so |field - truth| is bounded by the 2-band representation error at those points
    plus sampling: RMSE by RMSE(2-band - truth) + 3 RMS(SE), the max by max|2-band - truth| + the
    Bonferroni t quantile times the largest SE. Midway between nodes the interpolation error adds; those
    figures are printed. The darkening under the top is visible in the profile."""
    v, f = table()
    plan, rep = bake_fields(tmp_path, [{"name": "table", "vertices": v, "faces": f, "tags": ["field"]}], **TABLE)
    fld, res, se = baked(plan, "table")
    obj = plan.level.objects[0]
    assert res.grid.dims == (33, 29, 29)
    xs, zs = np.round(np.arange(-1.5, 1.51, 0.1), 6), np.round(np.arange(-1.3, 1.31, 0.1), 6)
    X, Z = np.meshgrid(xs, zs, indexing="ij")
    nodes = np.stack([X.ravel(), np.zeros(X.size), Z.ravel()], 1)
    mids = nodes[(np.abs(nodes[:, 0]) < 1.5) & (np.abs(nodes[:, 2]) < 1.3)] + [0.05, 0.0, 0.05]
    legs = (np.abs(np.abs(mids[:, 0]) - 0.55) < 0.03) & (np.abs(np.abs(mids[:, 2]) - 0.35) < 0.03)
    mids = mids[~legs]
    up = np.array([0.0, 1.0, 0.0])
    q = __import__("scipy").stats.t.ppf(1 - FAMILY_ALPHA / (2 * len(nodes)), sampling.REPLICATES - 1)
    for what, pts in (("nodes", nodes), ("midway", mids)):
        normals = np.tile(up, (len(pts), 1))
        got = fields.ao([fld], pts, normals)
        got_se = point_se(fld, se, pts)
        truth, truth_se, two, two_se = reference_ao(obj, pts, normals, 1024, distance=1.0, falloff=0.0)
        err, rep_err = got - truth, two - truth
        rmse, worst = np.sqrt(np.mean(err ** 2)), np.abs(err).max()
        print(f"table field on the floor at {what} ({len(pts)} points): RMSE {rmse:.4f}, max {worst:.4f}; "
              f"2-band without grid: RMSE {np.sqrt(np.mean(rep_err ** 2)):.4f}, max {np.abs(rep_err).max():.4f}; "
              f"mean SE field {got_se.mean():.4f}, truth {truth_se.mean():.4f}")
        if what == "nodes":
            combined = np.sqrt(got_se ** 2 + two_se ** 2)
            assert_within_error(got, combined, np.full(len(pts), 256), two - HALF, two + HALF,
                                "table field vs 2-band at nodes")
            total = np.sqrt(got_se ** 2 + two_se ** 2 + truth_se ** 2)
            assert rmse <= np.sqrt(np.mean(rep_err ** 2)) + 3 * np.sqrt(np.mean(total ** 2)) + HALF
            assert worst <= np.abs(rep_err).max() + q * total.max() + HALF
            line = np.abs(pts[:, 2]) < 1e-9
            print("profile along x at z = 0:  x, truth, 2-band, field")
            for x, t, b, g in zip(pts[line, 0], truth[line], two[line], got[line]):
                print(f"  {x:5.2f} {t:.3f} {b:.3f} {g:.3f}")
            centre = got[np.argmin(np.linalg.norm(pts, axis=1))]
            far = got[np.abs(pts[:, 0]) > 1.45].mean()
            assert centre < far - 0.1 and centre < truth.max() - 0.1  # the concave darkening under the top


def test_two_band_error_is_at_most_the_mean_occlusion(tmp_path):
    """|2-band AO - AO| <= 1 - Vbar: their difference is (1/pi) * integral of O(w) K(w), with
    K = max(n.w, 0) - (1 + 2 n.w) / 4 in [-1/4, 1/4] (derived in `bake.fields.field`). Checked on the
    sphere's exact values over a grid of distance and angle, including the horizon crossing."""
    d, theta = np.meshgrid(np.linspace(1.001, 20.0, 200), np.linspace(0, math.pi, 181), indexing="ij")
    two = two_band_sphere(d, theta)
    true = 1.0 - analytic.sphere(d, 1.0, theta)
    vbar = (1.0 + np.sqrt(1.0 - 1.0 / d ** 2)) / 2.0
    assert np.all(np.abs(two - true) <= 1.0 - vbar + 1e-12)
    print(f"sphere: max |2-band - exact| {np.abs(two - true).max():.4f}, "
          f"max ratio to 1 - Vbar {np.max(np.abs(two - true) / (1.0 - vbar)):.3f}")


def test_composition_of_two_fields_matches_the_field_of_their_union(tmp_path):
    """Two crates whose fields overlap, and one object of both. Binary visibility within D, so the union's
    visibility is exactly the product of theirs; the blend differs from the union's field only by the
    2-band product's truncation, which is measured at the same points with the same rays against A, B and
    A + B (V_AB = V_A V_B ray by ray). All three grids share one lattice, so at its nodes there is no
    interpolation: composed - union must equal that truncation error within Monte Carlo. D = 0.95 keeps
    the crates' faces midway between node planes (a node on a face sees exactly half a plane or is
    inside, by a coin's toss, whichever field it belongs to)."""
    a, b = box((-0.6, 0.0, -0.25), (-0.1, 0.5, 0.25)), box((0.1, 0.0, -0.25), (0.6, 0.5, 0.25))
    objs = [{"name": "crate_a", "vertices": a[0], "faces": a[1], "tags": ["field"]},
            {"name": "crate_b", "vertices": b[0], "faces": b[1], "tags": ["field"]}]
    u = merge(a, b)
    objs_u = [{"name": "both", "vertices": u[0], "faces": u[1], "tags": ["field"]}]
    settings = dict(distance=0.95, falloff=0.0, voxel_size=0.1, samples=256)
    plan, _ = bake_fields(tmp_path / "pair", objs, **settings)
    plan_u, _ = bake_fields(tmp_path / "union", objs_u, **settings)
    (fa, _, sa), (fb, _, sb), (fu, _, su) = baked(plan, "crate_a"), baked(plan, "crate_b"), baked(plan_u, "both")
    assert fa.dims == fb.dims == (25, 25, 25) and fu.dims == (32, 25, 25)
    # Lattice nodes (x = -1.55 + 0.1 i, y = -0.95 + 0.1 j, z = -1.2 + 0.1 k) inside both boxes' fields,
    # outside the crates, with random normals.
    xs, ys, zs = np.arange(-8, 8) * 0.1 + 0.05, np.arange(-9, 13) * 0.1 + 0.05, np.arange(-10, 11) * 0.1
    pts = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), -1).reshape(-1, 3)
    solid = (np.abs(np.abs(pts[:, 0]) - 0.35) < 0.25) & (pts[:, 1] > 0) & (pts[:, 1] < 0.5) & \
        (np.abs(pts[:, 2]) < 0.25)
    pts = pts[~solid]
    normals = unit(np.random.default_rng(3).normal(size=(len(pts), 3)))
    key = sampling.object_key(11, "composition")
    point = {}
    for name, objects in (("a", plan.level.objects[:1]), ("b", plan.level.objects[1:]), ("u", plan_u.level.objects)):
        scene = tasks_mod.occluder_scene(objects)
        point[name] = ao_fields.visibility(scene, pts, ao_fields.Settings(**{**settings, "samples": 1024}), key)
    # Unclamped AO: clamping noisy values to [0, 1] would bias the comparison where 2-band AO exceeds 1.
    def raw(values):
        return values[:, 3] + (2.0 / math.sqrt(3.0)) * np.einsum("ij,ij->i", values[:, :3], normals)

    union = raw(fields.sample(fu, pts))
    print(f"{len(pts)} lattice points")
    for product in fields.PRODUCTS:
        composed = raw(fields.compose(np.stack([fields.sample(fa, pts), fields.sample(fb, pts)]), product))
        truncation = raw(fields.compose(np.stack([point["a"].values, point["b"].values]), product)) - \
            raw(point["u"].values)
        diff = composed - union
        print(f"product {product}: |composed - union| RMS {np.sqrt(np.mean(diff ** 2)):.4f} max "
              f"{np.abs(diff).max():.4f}; 2-band product truncation RMS {np.sqrt(np.mean(truncation ** 2)):.4f} "
              f"max {np.abs(truncation).max():.4f}")
        se = np.sqrt((point_se(fa, sa, pts) + point_se(fb, sb, pts)) ** 2 + point_se(fu, su, pts) ** 2
                     + (point["a"].se + point["b"].se + point["u"].se) ** 2)
        assert_within_error(diff, se, np.full(len(pts), 256), truncation - 3 * HALF, truncation + 3 * HALF,
                            f"composed ({product}) - union vs 2-band truncation")


def test_compose_is_the_talks_blend_for_two_and_order_independent():
    """k = 2: P.rgb = B.a A.rgb + A.a B.rgb, P.a = A.B (or A.a B.a). Any k: the same bytes whatever the order
    of the fields; the identity changes nothing; no fields is the identity."""
    rng = np.random.default_rng(4)
    vals = np.concatenate([rng.uniform(-0.3, 0.3, (5, 50, 3)), rng.uniform(0.3, 1.0, (5, 50, 1))], axis=2)
    A, B = vals[0], vals[1]
    for product, alpha in (("dot", np.einsum("ij,ij->i", A, B)), ("fixed", A[:, 3] * B[:, 3])):
        p = fields.compose(vals[:2], product)
        np.testing.assert_allclose(p[:, :3], B[:, 3:] * A[:, :3] + A[:, 3:] * B[:, :3], rtol=1e-14)
        np.testing.assert_allclose(p[:, 3], alpha, rtol=1e-14)
        for k in (3, 5):
            ref = fields.compose(vals[:k], product)
            for perm in list(__import__("itertools").permutations(range(k)))[:24]:
                np.testing.assert_array_equal(fields.compose(vals[list(perm)], product), ref)
        ident = np.broadcast_to(fields.IDENTITY, A.shape)
        np.testing.assert_array_equal(fields.compose(np.stack([A, ident]), product), A)
    np.testing.assert_array_equal(fields.compose(np.zeros((0, 3, 4))), np.tile(fields.IDENTITY, (3, 1)))
