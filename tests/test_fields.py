"""ao_fields: the 2-band encoding against exact references, a table against Embree, composition, transforms,
stiff grids, the output files. Small scenes baked through the real pipeline, read back from the EXR."""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import trimesh

from bake.ao import analytic, estimator, sampling
from bake.raytrace import rays
from bake import config, fields, pipeline, tasks as tasks_mod
from bake.formats import gltf
from bake.fields import field as field_mod, grid as grid_mod, moments, stage as ao_fields
from bake.formats.images import read_exr
from bake.scene import add_mesh, load_level
from click.testing import CliRunner

from bake.cli import main
from conftest import FAMILY_ALPHA, assert_within_error, box, merge, write_level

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


def corner_max(field: fields.Field, node_values: np.ndarray, points: np.ndarray,
               transform: np.ndarray | None = None) -> np.ndarray:
    """The largest of per-node values (nz, ny, nx, k) over the 8 nodes of each world point's cell (n, k);
    0 outside the box (a node standard error at a sampled point, say: a trilinear mix of estimates has at
    most the largest error of its corners)."""
    inside, i0, _ = field_mod._cell(field, points, transform)
    worst = np.zeros((len(inside), node_values.shape[-1]))
    for idx in field_mod.corners(i0):
        worst = np.maximum(worst, node_values[idx[:, 2], idx[:, 1], idx[:, 0]])
    return np.where(inside[:, None], worst, 0.0)


def point_se(field, se_nodes, points, transform=None):
    return corner_max(field, se_nodes, points, transform)[:, 0]


def two_band_sphere(d, theta, r=1.0):
    """The 2-band SH AO of a receiver at distance d from a sphere of radius r (docs/references.md, "Zonal
    harmonics and the field encoding"): 1 - [(1 - cos a)/2 + (sin^2 a / 2) cos theta], sin a = r/d, clamped as `evaluate` does."""
    s2 = (r / d) ** 2
    return np.clip(1.0 - ((1.0 - np.sqrt(1.0 - s2)) / 2.0 + s2 / 2.0 * np.cos(theta)), 0.0, 1.0)


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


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
    # The representation error is real and of the size docs/references.md's example shows (0.3642 vs 0.2997).
    assert worst > 0.05


TABLE = dict(distance=1.0, falloff=0.0, voxel_size=0.1, samples=256)


def reference_ao(obj, points, normals, samples, **settings):
    """Independent references at world points from Embree against `obj` alone: the hemisphere AO
    (`estimator.estimate`, the ground truth) and the 2-band value with no grid (`moments.visibility`);
    each with its SE, and the 2-band reference's Vbar."""
    scene = tasks_mod.occluder_scene([obj])
    key = sampling.object_key(7, "reference")
    truth = estimator.estimate(scene, points, normals, key,
                               estimator.RaySettings(samples=samples, inside_threshold=None, **settings))
    vis = moments.visibility(scene, points, ao_fields.Settings(samples=samples, **settings), key ^ np.uint64(1))
    return truth.ao, truth.se, fields.evaluate(vis.values, normals), vis.se, vis.values[:, 3]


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
        truth, truth_se, two, two_se, _ = reference_ao(obj, pts, normals, 1024, distance=1.0, falloff=0.0)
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
    """The bound the other tests lean on, checked against the exact sphere form factor (not baking code):
    |2-band AO - AO| <= 1 - Vbar, since their difference is (1/pi) * integral of O(w) K(w) with
    K = max(n.w, 0) - (1 + 2 n.w) / 4 in [-1/4, 1/4]. Over a grid of distance and angle, including the
    horizon crossing, where it is nearly tight."""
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
        point[name] = moments.visibility(scene, pts, ao_fields.Settings(**{**settings, "samples": 1024}), key)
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
            for _ in range(20):
                np.testing.assert_array_equal(fields.compose(vals[rng.permutation(k)], product), ref)
        if product == "fixed":  # chaining the fixed-function blend gives the same, in any order
            chained = vals[0]
            for v in vals[1:]:
                chained = np.concatenate([v[:, 3:] * chained[:, :3] + chained[:, 3:] * v[:, :3],
                                          chained[:, 3:] * v[:, 3:]], axis=1)
            np.testing.assert_allclose(fields.compose(vals, product), chained, rtol=1e-12, atol=1e-15)
        ident = np.broadcast_to(fields.IDENTITY, A.shape)
        np.testing.assert_array_equal(fields.compose(np.stack([A, ident]), product), A)
    np.testing.assert_array_equal(fields.compose(np.zeros((0, 3, 4))), np.tile(fields.IDENTITY, (3, 1)))


def prop():
    """An asymmetric prop: a crate 0.6 x 0.4 x 0.5 with a lid overhanging one side."""
    return merge(box((-0.3, 0.0, -0.25), (0.3, 0.4, 0.25)), box((-0.3, 0.4, -0.25), (0.5, 0.45, 0.35)))


def moved_matrix(angle=0.9, axis=(1.0, 2.0, -0.5), offset=(1000.0, 3.0, -250.0)):
    """A rotation about an oblique axis and a translation far from the origin (row-major 4x4)."""
    m = np.eye(4)
    m[:3, :3] = trimesh.transformations.rotation_matrix(angle, axis)[:3, :3]
    m[:3, 3] = offset
    return m


def test_moved_field_gives_the_ao_of_the_moved_object_baked(tmp_path):
    """A field carried by its object's new transform (`sample(..., transform)`) against a bake of the object
    at that transform, far from the origin. Both grids are the same object-space lattice, so the difference
    is Monte Carlo alone (each point's SE: the largest of its cell's nodes, in both fields)."""
    v, f = prop()
    m = moved_matrix()
    plan, _ = bake_fields(tmp_path / "here", [{"name": "prop", "vertices": v, "faces": f, "tags": ["field"]}],
                          distance=0.8, falloff=0.0, voxel_size=0.1)
    plan_m, _ = bake_fields(tmp_path / "moved", [{"name": "prop", "vertices": v, "faces": f, "tags": ["field"],
                                                 "matrix": m}], distance=0.8, falloff=0.0, voxel_size=0.1)
    (f0, _, s0), (f1, _, s1) = baked(plan, "prop"), baked(plan_m, "prop")
    np.testing.assert_allclose(f1.lo, f0.lo, atol=1e-6)
    np.testing.assert_allclose(f1.hi, f0.hi, atol=1e-6)
    np.testing.assert_allclose(f1.transform, m, atol=1e-6)
    rng = np.random.default_rng(5)
    local = rng.uniform(f0.lo, f0.hi, (4000, 3))
    outside = ~((np.abs(local[:, 0]) < 0.52) & (local[:, 1] > -0.02) & (local[:, 1] < 0.47) & (np.abs(local[:, 2]) < 0.37))
    pts = local[outside] @ m[:3, :3].T + m[:3, 3]
    normals = unit(rng.normal(size=(len(pts), 3)))
    carried = fields.ao([f0], pts, normals, [m])
    rebaked = fields.ao([f1], pts, normals)
    se = np.sqrt(point_se(f0, s0, pts, m) ** 2 + point_se(f1, s1, pts) ** 2)
    assert_within_error(carried - rebaked, se, np.full(len(pts), 256), np.full(len(pts), -2 * HALF),
                        np.full(len(pts), 2 * HALF), "moved field vs field of the moved object")
    # The baked field is not the identity there: the test compares something.
    assert np.mean(rebaked < 0.9) > 0.1


def test_instances_share_one_atlas_and_carry_their_own_transforms(tmp_path):
    """Two nodes of one mesh: one bake, one EXR, a JSON per instance with its own transform and world bounds."""
    v, f = prop()
    m = moved_matrix(offset=(4.0, 0.0, 0.0))
    w = gltf.Writer()
    add_mesh(w, "prop_a", v, f, extras={"bake": {"tags": ["field"]}})
    w.json["nodes"].append({"name": "prop_b", "mesh": 0, "matrix": [float(x) for x in m.T.ravel()],
                            "extras": {"bake": {"tags": ["field"]}}})
    w.json["scenes"][0]["nodes"].append(1)
    tmp_path.mkdir(exist_ok=True)
    (tmp_path / "level.glb").write_bytes(w.glb())
    cfg = config.Config(stages={"vertex_ao": {"receivers": []}, "lightmap_ao": {"receivers": []},
                                "ao_fields": {"distance": 0.5}})
    plan = pipeline.make_plan(load_level(tmp_path / "level.glb", cfg.tags), cfg, tmp_path / "out")
    rep = pipeline.run(plan)
    out = plan.out / "fields"
    assert sorted(p.name for p in out.iterdir()) == ["prop_a.exr", "prop_a.json", "prop_b.json"]
    a, b = (json.loads((out / f"{n}.json").read_text()) for n in ("prop_a", "prop_b"))
    assert a["texture"] == b["texture"] == "prop_a.exr"
    np.testing.assert_allclose(np.array(b["transform"]), m, atol=1e-6)
    fa, fb = fields.load(out / "prop_a.json"), fields.load(out / "prop_b.json")
    world = np.array([[0.0, 0.2, 0.4], [0.45, 0.2, 0.0], [0.0, -0.1, 0.0]]) @ m[:3, :3].T + m[:3, 3]
    np.testing.assert_allclose(fields.sample(fb, world), fields.sample(fa, world, m), atol=1e-12)
    lo, hi = np.array(b["bounds_world"])
    corners = grid_mod.Grid(fa.lo, fa.hi, fa.dims).corners() @ m[:3, :3].T + m[:3, 3]
    np.testing.assert_allclose(lo, corners.min(axis=0), atol=1e-9)
    np.testing.assert_allclose(hi, corners.max(axis=0), atol=1e-9)
    assert [o["instances"] for o in rep["stages"]["ao_fields"]["objects"]] == [["prop_a", "prop_b"]]


def crate(size=0.5):
    return box((-size / 2, 0.0, -size / 2), (size / 2, size, size / 2))


def test_reach_tiny_against_the_voxels_is_warned_and_the_field_is_the_identity(tmp_path):
    """D = 1 mm with 0.25 m voxels: no node is within reach of the crate, so every outside node is exactly
    the identity, inside nodes take it from their neighbours, and the user is told the grid cannot resolve
    the falloff."""
    v, f = crate(1.0)
    plan, rep = bake_fields(tmp_path, [{"name": "crate", "vertices": v, "faces": f, "tags": ["field"]}],
                            distance=0.001, voxel_size=0.25)
    fld, res, _ = baked(plan, "crate")
    assert any("crate: field voxels (0.25) are wider than its reach D = 0.001" in w for w in rep["warnings"])
    np.testing.assert_array_equal(fld.values, np.broadcast_to(fields.IDENTITY, fld.values.shape))
    assert res.flags.any()  # some nodes were inside, and filled


def test_reach_huge_is_clamped_to_max_resolution_and_stays_right_far_away(tmp_path):
    """D = 100 around a 0.5 m crate with max_resolution 24: the voxels widen (warned) to 200.5 / 23 m, so
    the crate is far below one cell. Expected: finite values; receivers 3 to 5 m away facing the crate are
    still darkened (AO < 1), and the coarse field is no worse than no field at all: |field - AO| is at
    most the occlusion 1 - AO, within Monte Carlo (Bonferroni t quantile of both SEs). Printed: the values."""
    v, f = crate(0.5)
    plan, rep = bake_fields(tmp_path, [{"name": "crate", "vertices": v, "faces": f, "tags": ["field"]}],
                            distance=100.0, falloff=0.0, voxel_size=0.25, max_resolution=24, samples=1024)
    fld, res, se = baked(plan, "crate")
    assert max(fld.dims) == 24 and any("voxel size raised from 0.25 to 8.717" in w for w in rep["warnings"])
    assert np.all(np.isfinite(fld.values))
    pts = np.array([[3.0, 0.25, 0.0], [0.0, 0.25, -5.0], [3.0, 3.0, 3.0]])
    normals = -unit(pts - [0.0, 0.25, 0.0])
    got = fields.ao([fld], pts, normals)
    truth, truth_se, _, _, _ = reference_ao(plan.level.objects[0], pts, normals, 4096, distance=100.0,
                                            falloff=0.0)
    q = __import__("scipy").stats.t.ppf(1 - FAMILY_ALPHA / (2 * len(pts)), sampling.REPLICATES - 1)
    tol = (1.0 - truth) + q * np.hypot(point_se(fld, se, pts), truth_se) + HALF
    print(f"far receivers: field {got.round(5)}, truth {truth.round(5)}, tol {tol.round(5)}")
    assert np.all(got < 1.0) and np.all(truth < 1.0)
    assert np.all(np.abs(got - truth) <= tol)


@pytest.mark.parametrize("thickness", [0.0, 0.1])
def test_flat_plate_field_matches_the_two_band_value_under_it(tmp_path, thickness):
    """A 1 x 1 plate at y = 0.5, zero thickness (an open quad) or one voxel thick (a closed box): floor
    receivers at y = 0.2 on the node lattice read the 2-band value there within Monte Carlo, and the hemisphere
    truth within the 2-band bound 1 - Vbar; under the plate it is dark (half the truth's contrast at least)."""
    if thickness:
        v, f = box((-0.5, 0.5 - thickness / 2, -0.5), (0.5, 0.5 + thickness / 2, 0.5))
    else:
        v, f = np.array([[-0.5, 0.5, -0.5], [0.5, 0.5, -0.5], [0.5, 0.5, 0.5], [-0.5, 0.5, 0.5]]), \
            np.array([[0, 2, 1], [0, 3, 2]])
    plan, _ = bake_fields(tmp_path, [{"name": "plate", "vertices": v, "faces": f, "tags": ["field"]}],
                          distance=0.5, falloff=0.0, voxel_size=0.1)
    fld, res, se = baked(plan, "plate")
    assert res.grid.dims[1] == (11 if thickness == 0 else 12)
    y = 0.2 if thickness == 0 else 0.15  # a node plane: y = lo + 0.1 j
    g = np.arange(-9, 10) * 0.1
    X, Z = np.meshgrid(g, g, indexing="ij")
    pts = np.stack([X.ravel(), np.full(X.size, y), Z.ravel()], 1)
    normals = np.tile([0.0, 1.0, 0.0], (len(pts), 1))
    got = fields.ao([fld], pts, normals)
    got_se = point_se(fld, se, pts)
    truth, truth_se, two, two_se, vbar = reference_ao(plan.level.objects[0], pts, normals, 1024, distance=0.5,
                                                      falloff=0.0)
    assert_within_error(got, np.sqrt(got_se ** 2 + two_se ** 2), np.full(len(pts), 256), two - HALF, two + HALF,
                        f"plate {thickness} field vs 2-band")
    # |2-band - AO| <= 1 - Vbar, plus Monte Carlo; the field adds its own difference to the 2-band value.
    q = __import__("scipy").stats.t.ppf(1 - FAMILY_ALPHA / (2 * len(pts)), sampling.REPLICATES - 1)
    assert np.all(np.abs(two - truth) <= 1.0 - vbar + q * np.hypot(two_se, truth_se))
    assert np.all(np.abs(got - truth) <= 1.0 - vbar + q * (got_se + two_se + truth_se) + HALF)
    # Dark under the plate: the field keeps at least half the truth's contrast between the middle and a corner.
    mid, corner = np.argmin(np.linalg.norm(pts[:, [0, 2]], axis=1)), np.argmax(np.linalg.norm(pts[:, [0, 2]], axis=1))
    assert got[corner] - got[mid] > 0.5 * (truth[corner] - truth[mid])


def test_huge_object_is_clamped_to_max_resolution_with_a_warning(tmp_path):
    """A 200 m slab with 0.25 m voxels would need 800+ nodes a side: max_resolution caps it, and the
    warning names the object and the voxel size used."""
    v, f = box((-100.0, 0.0, -100.0), (100.0, 1.0, 100.0))
    plan, rep = bake_fields(tmp_path, [{"name": "slab", "vertices": v, "faces": f, "tags": ["field"]}],
                            distance=1.0, voxel_size=0.25, max_resolution=16, samples=16)
    fld, res, _ = baked(plan, "slab")
    assert fld.dims[0] == fld.dims[2] == 16 and fld.dims[1] == 2
    assert any(w.startswith("slab: field voxel size raised from 0.25 to 13.47") for w in rep["warnings"])


def test_boundary_and_outside_read_the_identity_exactly(tmp_path):
    """Boundary nodes hold (0, 0, 0, 1) in the file itself; receivers on the box's faces, outside it, and NaN
    receivers read exactly the identity, so AO = 1 whatever the normal: no visible box edge."""
    v, f = crate(0.5)
    plan, _ = bake_fields(tmp_path, [{"name": "crate", "vertices": v, "faces": f, "tags": ["field"]}],
                          distance=0.4, voxel_size=0.1)
    fld, res, _ = baked(plan, "crate")
    node_values = fld.values.reshape(-1, 4)
    np.testing.assert_array_equal(node_values[res.grid.boundary()], np.tile(fields.IDENTITY, (int(res.grid.boundary().sum()), 1)))
    assert not np.all(node_values == fields.IDENTITY)
    rng = np.random.default_rng(6)
    face = rng.uniform(fld.lo, fld.hi, (600, 3))
    axis = rng.integers(0, 3, 600)
    face[np.arange(600), axis] = np.where(rng.random(600) < 0.5, fld.lo[axis], fld.hi[axis])
    beyond = rng.uniform(fld.lo - 1.0, fld.hi + 1.0, (600, 3))
    beyond = beyond[np.any((beyond < fld.lo) | (beyond > fld.hi), axis=1)]
    pts = np.concatenate([face, beyond, [[np.nan, 0.0, 0.0], [np.inf, 1.0, 1.0]]])
    values = fields.sample(fld, pts)
    np.testing.assert_array_equal(values, np.tile(fields.IDENTITY, (len(pts), 1)))
    np.testing.assert_array_equal(fields.evaluate(values, unit(rng.normal(size=(len(pts), 3)))), 1.0)


def test_atlas_layout_round_trips_for_odd_slice_counts():
    """z-major tiles, columns = ceil(sqrt(nz)); tiles past the last slice hold the fill value."""
    dims = (3, 2, 5)
    values = np.arange(3 * 2 * 5 * 4, dtype=np.float64).reshape(-1, 4)
    img = grid_mod.to_atlas(values, dims, np.array([-1.0, -1, -1, -1]))
    assert img.shape == (2 * 2, 3 * 3, 4)
    slices = values.reshape(5, 2, 3, 4)
    np.testing.assert_array_equal(img[0:2, 3:6], slices[1])  # slice 1: row 0, column 1
    np.testing.assert_array_equal(img[2:4, 3:6], slices[4])  # slice 4: row 1, column 1
    assert (img[2:4, 6:9] == -1).all()  # no slice 5
    np.testing.assert_array_equal(grid_mod.from_atlas(img, dims), slices)


def test_outputs_manifest_report_determinism_and_pruning(tmp_path):
    """EXR: half RGBA, the atlas size of its sidecar, bake parameters in the header; JSON: what an engine
    needs; the manifest lists both; the report gives time, rays and error per field; two threads give the
    same bytes; a prop that loses its field tag loses its files."""
    v, f = prop()
    t, tf = table()
    objs = [{"name": "prop", "vertices": v, "faces": f, "tags": ["field"]},
            {"name": "table", "vertices": t, "faces": tf, "tags": ["field"], "matrix": moved_matrix(offset=(3, 0, 0))}]
    plan, rep = bake_fields(tmp_path / "a", objs, jobs=1, distance=0.5, voxel_size=0.2, samples=64)
    out = plan.out
    meta = json.loads((out / "fields" / "table.json").read_text())
    channels, header = read_exr(out / "fields" / "table.exr")
    img = channels["RGBA"]
    assert img.dtype == np.float16 and img.shape == (meta["atlas"]["height"], meta["atlas"]["width"], 4)
    assert header["bake_stage"] == "ao_fields" and header["bake_object"] == "table"
    assert json.loads(header["bake_settings"])["distance"] == 0.5
    assert header["bake_input_sha256"] == plan.level.input_hash
    for k in ("object", "texture", "encoding", "dims", "bounds_object", "bounds_world", "transform", "atlas",
              "distance", "falloff", "samples", "voxel_size"):
        assert k in meta
    manifest = json.loads((out / "manifest.json").read_text())
    assert {"fields/prop.exr", "fields/prop.json", "fields/table.exr", "fields/table.json"} <= set(manifest["files"])
    assert manifest["stages"]["ao_fields"]["files"] == sorted(manifest["stages"]["ao_fields"]["files"])
    rows = rep["stages"]["ao_fields"]["objects"]
    for row in rows:
        assert row["rays"] > 0 and row["seconds"] > 0 and 0 < row["mean_se"] <= row["p95_se"] < 0.2
    plan2, _ = bake_fields(tmp_path / "b", objs, jobs=2, distance=0.5, voxel_size=0.2, samples=64)
    for name in ("prop.exr", "prop.json", "table.exr", "table.json"):
        assert (out / "fields" / name).read_bytes() == (plan2.out / "fields" / name).read_bytes()
    objs[1]["tags"] = ["no_field"]
    write_level(tmp_path / "a" / "level.glb", objs)
    cfg = config.Config(stages={"vertex_ao": {"receivers": []}, "lightmap_ao": {"receivers": []},
                                "ao_fields": {"distance": 0.5, "voxel_size": 0.2, "samples": 64}})
    rep = pipeline.run(pipeline.make_plan(load_level(tmp_path / "a" / "level.glb", cfg.tags), cfg, out))
    assert sorted(p.name for p in (out / "fields").iterdir()) == ["prop.exr", "prop.json"]
    assert rep["stages"]["ao_fields"]["totals"]["cached"] == 1


@pytest.mark.parametrize("setting, message", [
    ("ao_fields.distance=inf", "'distance' must be finite and > 0"),
    ("ao_fields.voxel_size=0", "'voxel_size' must be a finite number > 0"),
    ("ao_fields.resolution=1", "'resolution' must be in [2, max_resolution = 64]"),
    ("ao_fields.max_resolution=1000", "'max_resolution' must be in [2, 512]"),
])
def test_bad_field_settings_are_one_line_exit_2(tmp_path, setting, message):
    from click.testing import CliRunner

    from bake.cli import main

    v, f = crate()
    level = write_level(tmp_path / "level.glb", [{"name": "crate", "vertices": v, "faces": f, "tags": ["field"]}])
    res = CliRunner().invoke(main, ["level", str(level), "-o", str(tmp_path / "o"), "--set", setting])
    assert res.exit_code == 2 and message in res.output and len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_node_names_make_safe_distinct_files_and_the_transform_is_in_the_key(tmp_path):
    """Node names with path characters, leading dots or names equal but for case give safe, distinct files
    inside OUT/fields (the sidecar keeps the real name); an engine's .meta file there survives pruning; the
    same world geometry under another transform (vertices moved into the node) is a different field."""
    v, f = crate(0.5)
    objs = [{"name": n, "vertices": v + [2.0 * i, 0, 0], "faces": f, "tags": ["field"]}
            for i, n in enumerate(["props/crate", "../../escaped", ".hidden", "Crate", "crate"])]
    plan, _ = bake_fields(tmp_path / "names", objs, distance=0.3, voxel_size=0.1, samples=16)
    out = plan.out / "fields"
    assert sorted(p.name for p in out.iterdir()) == sorted(
        f"{n}.{e}" for n in ["props_crate", "_.._escaped", "hidden", "Crate", "crate_2"] for e in ("exr", "json"))
    assert not (tmp_path / "escaped.exr").exists()
    assert json.loads((out / "_.._escaped.json").read_text())["object"] == "../../escaped"
    (out / "Crate.exr.meta").write_text("guid: 1")
    bake_fields(tmp_path / "names", objs[:1], distance=0.3, voxel_size=0.1, samples=16)
    assert sorted(p.name for p in out.iterdir()) == ["Crate.exr.meta", "props_crate.exr", "props_crate.json"]

    shifted = [{"name": "crate", "vertices": v + [2.0, 0, 0], "faces": f, "tags": ["field"]}]
    plan, _ = bake_fields(tmp_path / "key", shifted, distance=0.3, voxel_size=0.1, samples=16)
    moved = [{"name": "crate", "vertices": v, "faces": f, "tags": ["field"], "matrix": moved_matrix(0.0, (0, 1, 0), (2, 0, 0))}]
    plan2, rep = bake_fields(tmp_path / "key", moved, distance=0.3, voxel_size=0.1, samples=16)
    assert rep["stages"]["ao_fields"]["totals"]["cached"] == 0
    front = np.array([[2.0, 0.25, 0.3]])
    assert fields.ao([baked(plan2, "crate")[0]], front, np.array([[0.0, 0.0, -1.0]]))[0] < 0.9


def test_inside_nodes_take_the_mean_of_their_outside_neighbours(tmp_path):
    """The defined value inside an object: extrapolated from outside. The 0.6 m crate's faces lie on node
    planes: nodes on its surface count as inside too (`Settings.inside_threshold`). Each inside node next to
    the outside holds the mean of its outside 6-neighbours (float32 rounding), deeper ones the mean of the
    ring before; none is left fully occluded, so a receiver beside the crate is not darkened by the inside
    nobody sees."""
    v, f = crate(0.6)
    plan, _ = bake_fields(tmp_path, [{"name": "crate", "vertices": v, "faces": f, "tags": ["field"]}],
                          distance=0.5, voxel_size=0.1, samples=64)
    fld, res, _ = baked(plan, "crate")
    inside = (res.flags & ao_fields.INSIDE).astype(bool)
    nodes = res.grid.nodes()
    assert inside.sum() >= 5 ** 3 and np.all(np.abs(nodes[inside] - [0, 0.3, 0]).max(axis=1) < 0.3 + 1e-6)
    edges = res.grid.edges()
    values = res.values.astype(np.float64)
    ring = 0
    for i in np.flatnonzero(inside):
        nb = np.concatenate([edges[edges[:, 0] == i, 1], edges[edges[:, 1] == i, 0]])
        out = nb[~inside[nb]]
        if len(out):
            ring += 1
            np.testing.assert_allclose(values[i], values[out].mean(axis=0), atol=1e-6)
    assert ring > 0 and np.all(values[inside, 3] > 0.2)


def test_nodes_on_a_props_surface_are_receivers():
    """A 1 m cube (closed). Nodes exactly on it (a grid aligned with it puts them there) see the cube from
    the outside: on a face half the sphere is the cube's (rays into it meet it at t = 0, w = 1; the rest
    leave it), on an edge a quarter, at a corner an eighth, so Vbar = 1/2, 3/4, 7/8 exactly for any D and
    falloff, whichever face the engine names at an edge. Only nodes strictly inside are inside: of the
    aligned 5^3 lattice over it (0.25 m), its 3^3 interior. The bound: each value is a mean of N binary
    draws, 4.5 binomial sigmas at most (QMC does better)."""
    cube = trimesh.creation.box((1.0, 1.0, 1.0))
    scene = rays.build_scene([(cube.vertices, cube.faces, cube.vertex_normals)])
    s = ao_fields.Settings(samples=256, distance=2.0)
    on = np.array([[0.0, 0.25, 0.5], [-0.5, 0.0, 0.25], [0.0, 0.5, 0.5], [0.5, 0.25, -0.5], [0.5, 0.5, 0.5],
                   [-0.5, -0.5, 0.5]])
    exact = np.array([0.5, 0.5, 0.75, 0.75, 0.875, 0.875])
    vis = moments.visibility(scene, on, s, np.uint64(3))
    assert not vis.inside.any()
    tol = 4.5 * np.sqrt(exact * (1 - exact) / vis.samples)
    assert np.all(np.abs(vis.values[:, 3] - exact) <= tol), (vis.values[:, 3], tol)
    axis = np.linspace(-0.5, 0.5, 5)
    lattice = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    inside = moments.visibility(scene, lattice, s, np.uint64(3)).inside
    np.testing.assert_array_equal(inside, np.all(np.abs(lattice) < 0.49, axis=1))


def test_fields_by_measurement_and_tags(tmp_path):
    """Untagged (rigid) props get a field when their darkening at one voxel reaches the threshold: a 0.6 m
    crate does, a 4 cm pebble does not (no file, the report says why); `field` forces one on a pebble,
    `no_field` keeps one off a crate (no task). The darkening is the 2-band worst-normal AO of the prop's
    own visibility at its grown bounds: a crate's face one voxel away reads far more than the threshold.
    ("chest": the pipeline file tags crate* as field.)"""
    crate_v, crate_f = box((0, 0, 0), (0.6, 0.6, 0.6))
    pebble_v, pebble_f = box((0, 0, 0), (0.04, 0.04, 0.04))
    objects = [{"name": "chest", "vertices": crate_v, "faces": crate_f},
               {"name": "pebble", "vertices": pebble_v + 3, "faces": pebble_f},
               {"name": "gem", "vertices": pebble_v - 3, "faces": pebble_f, "tags": ["field"]},
               {"name": "box_kept_off", "vertices": crate_v + [0, 0, 5], "faces": crate_f, "tags": ["no_field"]}]
    level = write_level(tmp_path / "lvl.glb", objects)
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["level", str(level), "-o", str(out), "-c", "pipeline.yaml", "--only", "ao_fields",
                                    "--set", "ao_fields.samples=64"])
    assert res.exit_code == 0, res.output
    rows = {r["name"]: r for r in json.loads((out / "report.json").read_text())["stages"]["ao_fields"]["objects"]}
    assert set(rows) == {"chest", "pebble", "gem"}
    assert rows["chest"]["field"] == "measured" and rows["chest"]["darkening"] > 0.3
    assert rows["pebble"]["field"] == "none" and rows["pebble"]["darkening"] < 0.05 and rows["pebble"]["nodes"] == 0
    assert rows["gem"]["field"] == "tagged" and rows["gem"]["darkening"] is None
    assert sorted(p.name for p in (out / "fields").glob("*.json")) == ["chest.json", "gem.json"]
    # The threshold decides: above the crate's darkening, no field; the decision is cached with it.
    res = CliRunner().invoke(main, ["level", str(level), "-o", str(out), "-c", "pipeline.yaml", "--only", "ao_fields",
                                    "--set", "ao_fields.samples=64", "--set", "ao_fields.threshold=1.0"])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (out / "fields").glob("*.json")) == ["gem.json"]
