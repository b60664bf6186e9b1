"""character_ao: the ZH table against the exact sphere form factor, ellipsoids against Embree at aspect
ratios 1 to 100, the tangent-cone solid angle, stiff cases, the rig of a market character, the files."""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner
from scipy import stats

from bake import config, fields, pipeline
from bake.ao import estimator, sampling
from bake.raytrace import rays
from bake.characters import occlusion, stage as character_ao, table
from bake.characters.ellipsoids import Ellipsoid, dominant_joints, face_joints, fit, inertia_fit, surface_samples
from bake.formats.images import read_exr
from bake.scene import load_level
from bake.cli import main
from conftest import FAMILY_ALPHA, write_level

TAB = {v: table.build(256, v) for v in table.VARIANTS}
MARKET_GLB = Path(__file__).resolve().parents[1] / "assets" / "market" / "market.glb"


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_table_against_the_exact_sphere_form_factor_both_variants():
    """Over d in [1.001, 100] x theta in [0, pi] (horizon crossing included): the ZH table equals its
    formula at the texels and differs from the continuous formula only by linear interpolation, bounded
    per interval by h^2/8 max|a''| (a'' = (1 - x)^(-3/2) / 8; the last interval, where a'' is unbounded, by
    a(1) - a(x_{N-2})); b is linear in x. The fit is least squares per x, so its RMS is the smaller; both
    end texels are exact (x = 0: nothing; x = 1: F = (1 + cos theta) / 2); the half-float error is printed."""
    x = table.texel_x(256)
    a, b = table.zh(x)
    np.testing.assert_array_equal(TAB["zh"], np.stack([a, b], 1))
    d = np.geomspace(1.001, 100.0, 400)
    theta = np.linspace(0.0, np.pi, 181)
    D, T = np.meshgrid(d, theta, indexing="ij")
    X = 1.0 / D ** 2
    a_c, b_c = table.zh(X)
    continuous = np.clip(a_c + b_c * np.cos(T), 0, 1)
    tabled = table.occlusion(TAB["zh"], X, np.cos(T))
    h = 1.0 / 255
    i = np.minimum(np.floor(X / h).astype(int), 254)
    with np.errstate(divide="ignore"):
        bound = np.where(i < 254, h * h / 8 * (1.0 - (i + 1) * h) ** -1.5 / 8,
                         table.zh(1.0)[0] - table.zh(254 * h)[0])
    assert np.all(np.abs(tabled - continuous) <= bound + 1e-15)
    errs = {v: table.errors(t) for v, t in TAB.items()}
    exact = table.exact(X, T)
    print(f"\nZH table vs exact: max {errs['zh']['max']:.4f}, RMS {errs['zh']['rms']:.4f}; continuous 2-band: max "
          f"{np.abs(continuous - exact).max():.4f}; fit: max {errs['fit']['max']:.4f}, RMS {errs['fit']['rms']:.4f}")
    assert errs["fit"]["rms"] < 0.6 * errs["zh"]["rms"] and errs["fit"]["max"] < errs["zh"]["max"]
    assert errs["zh"]["max"] <= np.abs(continuous - exact).max() + bound.max()
    for t in TAB.values():
        np.testing.assert_allclose(t[0], [0.0, 0.0], atol=1e-15)
        np.testing.assert_allclose(t[-1], [0.5, 0.5], atol=1e-9)
    half = max(np.abs(t.astype(np.float16).astype(np.float64) - t).max() for t in TAB.values())
    print(f"half-float storage error of the table: {half:.2e}")
    assert half <= 2.0 ** -12  # values in [0, 0.51): half an ulp of 0.5 at most


def test_table_terms_map_into_the_field_encoding():
    """A = (-(sqrt(3)/2) b s, 1 - a): fields.evaluate(A, n) = 1 - clamp(a + b n.s, 0, 1) for any a, b, s,
    n; and an ellipsoid's `field_values` reproduce its occlusion, so it composes with fields."""
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0, 0.6, 500), rng.uniform(0, 0.6, 500)
    s, n = unit(rng.normal(size=(500, 3))), unit(rng.normal(size=(500, 3)))
    A = np.c_[-(math.sqrt(3) / 2) * b[:, None] * s, 1 - a]
    np.testing.assert_allclose(fields.evaluate(A, n), 1 - np.clip(a + b * np.einsum("ij,ij->i", n, s), 0, 1),
                               atol=1e-12)
    e = Ellipsoid("e", -1, np.array([1.0, 2.0, 3.0]), np.eye(3), np.array([0.5, 0.2, 0.3]), 1.0)
    pts = e.centre + unit(rng.normal(size=(500, 3))) * rng.uniform(0.6, 3.0, (500, 1))
    for tab in TAB.values():
        vals = occlusion.field_values(e, tab, pts, "cone")
        np.testing.assert_allclose(fields.evaluate(vals, n), 1 - occlusion.occlusion(e, tab, pts, n, "cone"),
                                   atol=1e-12)
        composed = fields.compose(np.stack([vals, np.tile(fields.IDENTITY, (500, 1))]), "fixed")
        np.testing.assert_allclose(composed, vals, atol=1e-15)


def ellipsoid_scene(radii, subdivisions=6):
    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = s.vertices * radii
    nrm = unit(s.vertex_normals / radii)
    return rays.build_scene([(v, s.faces, nrm)]), v, s.faces


def test_tangent_cone_solid_angle_and_axis_match_ray_counts():
    """The cone mapping's core: the solid angle of an ellipsoid (aspect 1 to 100, a near-disc) from points
    placed relative to its radii (so each sees a good part of it), against the fraction of 65,536 uniform
    sphere rays that hit its mesh: within 5 binomial SEs plus 1% (the mesh is inscribed: at 6 subdivisions
    its solid angle is below the ellipsoid's by under 1%); and the cone's axis against the mean direction
    of the hits (an elliptic cone's centroid lies on its axis), within 0.05 rad."""
    rng = np.random.default_rng(1)
    dirs = unit(rng.normal(size=(1 << 16, 3))).astype(np.float32)
    for radii in ([1, 1, 1], [1, 0.5, 0.5], [1, 0.1, 0.1], [1, 0.01, 0.01], [1, 0.7, 0.3], [1, 1, 0.001]):
        radii = np.array(radii, float)
        scene, v, _ = ellipsoid_scene(radii, 6)
        e = Ellipsoid("e", -1, np.zeros(3), np.eye(3), radii, 1.0)
        pts = np.array([[0.0, 1.5, 0.0], [0.7, 1.2, 0.0], [0.5, 0.9, 1.1], [0.3, 2.0, 2.0], [0.9, 0.6, 0.0]]) * radii
        pts[:, 2] += np.where(radii[2] < 0.01, 0.2, 0.0)  # off the near-disc's plane
        omega, axis, inside = occlusion.cone(e, pts)
        assert not inside.any()
        for p, om, ax in zip(pts, omega, axis):
            hit = rays.occluded(scene, np.tile(scene.to_local(p[None]), (len(dirs), 1)), dirs, np.inf)
            frac = hit.mean()
            se = np.sqrt(frac * (1 - frac) / len(dirs))
            assert frac > 6 * se and abs(om / (4 * np.pi) - frac) <= 5 * se + 0.01 * frac, (radii, p, om, frac)
            mean_dir = unit(dirs[hit].mean(axis=0, dtype=np.float64))
            assert np.arccos(np.clip(mean_dir @ ax, -1, 1)) < 0.05, (radii, p)


def _receivers(radii, rng, n):
    """Receivers around an ellipsoid: half in a box of twice its long radius, half near its surface (within
    three short radii), random normals; none inside (or within 2% of) it."""
    e = Ellipsoid("g", -1, np.zeros(3), np.eye(3), radii * 1.02, 1.0)
    box = rng.uniform(-2.0, 2.0, (n, 3)) * radii.max()
    surf = unit(rng.normal(size=(n, 3))) * radii
    near = surf + unit(surf / radii ** 2) * rng.uniform(0.0, 3.0, (n, 1)) * radii.min()
    pts = np.concatenate([box, near])
    pts = pts[~e.inside(pts)]
    return pts, unit(rng.normal(size=pts.shape))


def test_ellipsoids_against_embree_at_aspect_ratios_1_to_100():
    """Tessellated ellipsoids (icosphere, 6 subdivisions) of aspect 1, 2, 4, 10, 100; Embree's binary,
    unbounded hemisphere AO (1024 rays) as the truth. The unit-sphere transform degrades with the aspect
    ratio; the tangent-cone mapping does not: its RMS is below the transform's at every aspect > 1, and
    at aspect 1 (a sphere) both are the table's own error against the exact form factor, within Monte
    Carlo. The error table is printed."""
    rng = np.random.default_rng(2)
    print("\naspect  mapping      table  RMS     max     (receivers, mean truth SE)")
    for aspect in (1, 2, 4, 10, 100):
        radii = np.array([1.0, 1.0 / aspect, 1.0 / aspect])
        scene, _, _ = ellipsoid_scene(radii)
        e = Ellipsoid("e", -1, np.zeros(3), np.eye(3), radii, 1.0)
        pts, normals = _receivers(radii, rng, 1200)
        truth = estimator.estimate(scene, pts, normals, sampling.object_key(aspect, "e"),
                                   estimator.RaySettings(samples=1024, inside_threshold=None))
        rms = {}
        for mapping in occlusion.MAPPINGS:
            for variant, tab in TAB.items():
                err = occlusion.ao([e], tab, pts, normals, mapping) - truth.ao
                rms[mapping, variant] = float(np.sqrt(np.mean(err ** 2)))
                print(f"{aspect:6d}  {mapping:11s}  {variant:5s}  {rms[mapping, variant]:.4f}  "
                      f"{np.abs(err).max():.4f}  ({len(pts)}, {truth.se.mean():.4f})")
        for variant in TAB:
            if aspect == 1:
                q = stats.t.ppf(1 - FAMILY_ALPHA / (2 * len(pts)), sampling.REPLICATES - 1)
                err = occlusion.ao([e], TAB[variant], pts, normals, "cone") - truth.ao
                # The tessellated sphere is inscribed: its occlusion is a little smaller (2.5e-3 at 6 levels).
                assert np.all(np.abs(err) <= table.errors(TAB[variant])["max"] + q * truth.se + 0.005)
                assert rms["cone", variant] == pytest.approx(rms["unit_sphere", variant], abs=1e-9)
            else:
                assert rms["cone", variant] < rms["unit_sphere", variant]


def test_stiff_receivers_and_radii():
    """On the surface (d = 1) the table gives the exact (1 + cos theta) / 2; inside: fully occluded;
    d = 1e6 radii: AO 1 to 1e-11; radii 1e-4 and 1e4 give the same AO at scaled positions; a flat disc
    (a zero radius) is the disc's exact form factor on its axis, sin^2 a, within the table's error;
    NaN and infinite receivers are unoccluded; nothing is NaN or infinite."""
    tab = TAB["fit"]
    e = Ellipsoid("s", -1, np.zeros(3), np.eye(3), np.ones(3), 1.0)
    theta = np.linspace(0, np.pi, 37)
    n = np.c_[np.sin(theta), np.zeros(37), -np.cos(theta)]  # angle theta to the direction of the centre
    on = np.tile([0.0, 0.0, 1.0], (37, 1))
    for mapping in occlusion.MAPPINGS:
        np.testing.assert_allclose(occlusion.occlusion(e, tab, on, n, mapping), (1 + np.cos(theta)) / 2, atol=2e-3)
        inside = np.array([[0.0, 0.0, 0.0], [0.3, -0.2, 0.5], [0.0, 0.0, 0.999]])
        np.testing.assert_array_equal(occlusion.occlusion(e, tab, inside, unit(np.ones((3, 3))), mapping), 1.0)
        far = occlusion.ao([e], tab, np.array([[1e6, 0, 0]]), np.array([[-1.0, 0, 0]]), mapping)
        assert 1 - 1e-11 <= far[0] <= 1
        rng = np.random.default_rng(3)
        pts, normals = rng.uniform(-3, 3, (200, 3)), unit(rng.normal(size=(200, 3)))
        base = Ellipsoid("b", -1, np.array([0.2, 0.1, 0.0]), trimesh.transformations.random_rotation_matrix(
            rng.random(3))[:3, :3], np.array([1.0, 0.4, 0.2]), 1.0)
        ref = occlusion.ao([base], tab, pts, normals, mapping)
        for scale in (1e-4, 1e4):
            scaled = Ellipsoid("b", -1, base.centre * scale, base.rotation, base.radii * scale, 1.0)
            np.testing.assert_allclose(occlusion.ao([scaled], tab, pts * scale, normals, mapping), ref, atol=1e-9)
        bad = np.array([[np.nan, 0, 0], [np.inf, 1, 1], [0, 5, 0]])
        out = occlusion.ao([base], tab, bad, np.array([[0, 1.0, 0], [0, 1, 0], [np.nan, 0, 0]]), mapping)
        np.testing.assert_array_equal(out, 1.0)
    disc = Ellipsoid("d", -1, np.zeros(3), np.eye(3), np.array([1.0, 1.0, 0.0]), 1.0)
    h = np.array([0.1, 0.5, 1.0, 3.0])
    pts = np.c_[np.zeros(4), np.zeros(4), h]
    got = occlusion.occlusion(disc, tab, pts, np.tile([0.0, 0.0, -1.0], (4, 1)), "cone")
    np.testing.assert_allclose(got, 1.0 / (1.0 + h ** 2), atol=table.errors(tab)["max"])
    edge_on = occlusion.occlusion(disc, tab, np.array([[2.0, 0.0, 0.0]]), np.array([[-1.0, 0.0, 0.0]]), "cone")
    assert np.all(np.isfinite(got)) and edge_on[0] == pytest.approx(0.0, abs=1e-9)


def test_fit_recovers_an_ellipsoid_and_holds_its_coverage():
    """The fitting rule on a tessellated ellipsoid (coverage 1) gives it back (its vertices lie on it, so
    the minimum-volume enclosing ellipsoid is it); with coverage c, at least that fraction of the sampled
    area is inside; a flat part (a disc) gets a finite thin ellipsoid holding it."""
    rot = trimesh.transformations.rotation_matrix(0.7, [1, 2, 3])[:3, :3]
    radii = np.array([0.3, 0.8, 2.0])
    s = trimesh.creation.icosphere(subdivisions=3)
    v = (s.vertices * radii) @ rot.T + [5.0, -1.0, 2.0]
    centre, axes, got = fit(v, s.faces, 1.0)
    np.testing.assert_allclose(centre, [5.0, -1.0, 2.0], atol=1e-4)
    shape = axes * got ** 2 @ axes.T
    np.testing.assert_allclose(shape, rot * radii ** 2 @ rot.T, atol=2e-4)
    pts, w = surface_samples(v, s.faces)
    for c in (0.5, 0.9):
        e = Ellipsoid("e", -1, *fit(v, s.faces, c), 0.0)
        assert w[e.inside(pts)].sum() / w.sum() >= c - 1e-9
    theta = np.linspace(0, 2 * np.pi, 33)[:-1]
    dv = np.c_[np.cos(theta), np.sin(theta), np.zeros(32)]
    dv = np.vstack([[0.0, 0.0, 0.0], dv])
    df = np.c_[np.zeros(32, int), np.arange(1, 33), np.r_[np.arange(2, 33), 1]]
    centre, axes, r = fit(dv, df, 1.0)
    assert np.all(np.isfinite(r)) and r.min() > 0 and r.max() == pytest.approx(1.0, rel=0.05)
    assert inertia_fit(dv, df) is None  # no volume: the "cover" rule takes over


def test_inertia_rule_gives_back_an_ellipsoid_and_a_box_its_known_ellipsoid():
    """The inertia rule on a tessellated ellipsoid: its radii within the tessellation (the mesh is
    inscribed); on a box of half-sizes h (12 triangles): radii sqrt(5/3) h exactly, its solid's moments."""
    rot = trimesh.transformations.rotation_matrix(0.4, [3, 1, 2])[:3, :3]
    radii = np.array([0.3, 0.8, 2.0])
    s = trimesh.creation.icosphere(subdivisions=5)
    centre, axes, got = inertia_fit((s.vertices * radii) @ rot.T + [1.0, 2.0, 3.0], s.faces)
    np.testing.assert_allclose(centre, [1.0, 2.0, 3.0], atol=1e-6)
    np.testing.assert_allclose(axes * got ** 2 @ axes.T, rot * radii ** 2 @ rot.T, rtol=2e-3, atol=2e-3)
    h = np.array([0.17, 0.09, 0.1])
    b = trimesh.creation.box(extents=2 * h)
    centre, axes, got = inertia_fit(np.asarray(b.vertices) + 5.0, np.asarray(b.faces))
    np.testing.assert_allclose(centre, [5.0, 5.0, 5.0], atol=1e-12)
    np.testing.assert_allclose(np.sort(got), np.sort(np.sqrt(5 / 3) * h), rtol=1e-12)


@pytest.fixture(scope="module")
def market_bake(tmp_path_factory):
    out = tmp_path_factory.mktemp("chars")
    cfg = config.Config(stages={"vertex_ao": {"receivers": []}, "lightmap_ao": {"receivers": []},
                                "ao_fields": {"receivers": [], "measure": []}})
    level = load_level(MARKET_GLB, cfg.tags)
    plan = pipeline.make_plan(level, cfg, out)
    return plan, pipeline.run(plan, 2)


def test_market_characters_get_10_to_16_ellipsoids_that_cover_their_parts(market_bake):
    """Each skinned humanoid: 10-16 ellipsoids, whose AO around it is closer to Embree's than that of
    ellipsoids covering the parts (fit "cover"); each one's reported coverage is the share of its part's
    surface inside it, recomputed here from a denser sampling (the market's parts are boxes, capsules and a
    sphere: their inertia ellipsoids hold at least half of them); the JSON's bone-local ellipsoid, mapped by
    its joint's world matrix, is the world one; at the bind pose (the market's rest pose) the same."""
    plan, rep = market_bake
    sp = next(s for s in plan.stages if s.name == character_ao.NAME)
    rows = rep["stages"][character_ao.NAME]["objects"]
    assert len(rows) == 3
    for task in sp.tasks:
        obj = task.objects[0]
        meta = json.loads((plan.out / "characters" / f"{obj.name}.json").read_text())
        assert 10 <= len(meta["ellipsoids"]) <= 16
        owner = face_joints(obj.faces, dominant_joints(obj.skin.weights, obj.skin.joints))
        for entry in meta["ellipsoids"]:
            j = obj.skin.joint_names.index(entry["bone"])
            w = entry["world"]
            e = Ellipsoid(entry["bone"], j, np.array(w["centre"]), np.array(w["rotation"]), np.array(w["radii"]), 0)
            tri = obj.vertices[obj.faces[owner == j]]
            k = max(400, 40000 // len(tri))  # independent uniform points on each triangle
            bary = np.random.default_rng(j).dirichlet(np.ones(3), (len(tri), k))
            area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
            pts = np.einsum("mkc,mcd->mkd", bary, tri).reshape(-1, 3)
            dense = np.repeat(area, k)[e.inside(pts)].sum() / (k * area.sum())
            assert entry["coverage"] == pytest.approx(dense, abs=0.02) and entry["coverage"] >= 0.5
            m = obj.skin.joint_worlds[j]
            loc, world = entry["local"], entry["world"]
            np.testing.assert_allclose(m[:3, :3] @ loc["centre"] + m[:3, 3], world["centre"], atol=1e-9)
            lin = m[:3, :3] @ np.array(loc["rotation"]) * loc["radii"]
            wlin = np.array(world["rotation"]) * world["radii"]
            np.testing.assert_allclose(lin @ lin.T, wlin @ wlin.T, atol=1e-9)
            np.testing.assert_allclose(entry["world_bind"]["centre"], world["centre"], atol=1e-5)
    # docs/measurements.md's claim for the default fit: its AO is closer to Embree's than the covering fit's.
    task = sp.tasks[0]
    cover = character_ao.bake(dataclasses.replace(task, settings=dataclasses.replace(task.settings, fit="cover")))
    row = rows[0]
    assert row["representation"]["points"] > 100 and row["representation"]["mean"] < cover.check["mean"]


def test_table_file_and_report(market_bake):
    """zh_table.exr: one row of 256 float R = a, G = b; the header names the variant written and carries
    both variants' errors; the report and manifest agree; loading a character gives back its ellipsoids."""
    plan, rep = market_bake
    channels, header = read_exr(plan.out / "characters" / "zh_table.exr")
    assert channels["R"].shape == (1, 256) and channels["R"].dtype == np.float32
    assert header["bake_table_variant"] == "fit"
    errs = json.loads(header["bake_table_errors"])
    assert errs["fit"]["rms"] < errs["zh"]["rms"]
    entry = rep["stages"][character_ao.NAME]["table"]
    assert entry["variant"] == "fit" and entry["errors"] == errs
    np.testing.assert_allclose(channels["R"][0], TAB["fit"][:, 0].astype(np.float32))
    manifest = json.loads((plan.out / "manifest.json").read_text())
    assert "characters/zh_table.exr" in manifest["files"] and "characters/character_0.json" in manifest["files"]
    ells, tab, mapping = character_ao.load(plan.out / "characters" / "character_0.json")
    assert mapping == "cone" and len(ells) >= 10 and tab.shape == (256, 2)


def test_self_occlusion_leaves_out_the_receivers_own_part(market_bake):
    """A character's vertices under its own ellipsoids: finite, in [0, 1], darker where parts face each
    other than its mean; its own part and ellipsoids it lies in are left out (equal to the product over
    the others computed by hand)."""
    plan, _ = market_bake
    obj = next(o for o in plan.level.objects if o.name == "character_0")
    ells, tab, _ = character_ao.load(plan.out / "characters" / "character_0.json")
    ells = [Ellipsoid(e.bone, obj.skin.joint_names.index(e.bone), e.centre, e.rotation, e.radii, e.coverage)
            for e in ells]
    dom = dominant_joints(obj.skin.weights, obj.skin.joints)
    ao = occlusion.self_ao(ells, tab, obj.vertices, obj.normals, dom)
    assert np.all(np.isfinite(ao)) and ao.min() >= 0 and ao.max() <= 1 and ao.min() < 0.8
    k = 123
    by_hand = 1.0
    for e in ells:
        if e.joint != dom[k] and not e.inside(obj.vertices[k:k + 1])[0]:
            by_hand *= 1 - occlusion.occlusion(e, tab, obj.vertices[k:k + 1], obj.normals[k:k + 1])[0]
    assert ao[k] == pytest.approx(by_hand, abs=1e-12)


def test_bone_local_and_bind_frames_of_a_posed_rig():
    """A joint posed away from its bind pose (level pose = R * bind): the JSON's local ellipsoid is the world
    one in the joint's frame, and world_bind is it carried back to the bind pose, not the level pose."""
    from bake.scene import SceneObject, Skin
    from bake.stage import Context
    from bake.tasks import Task

    bind = np.eye(4)
    bind[:3, 3] = [0.0, 1.0, 0.0]
    pose = np.eye(4)
    pose[:3, :3] = trimesh.transformations.rotation_matrix(0.8, [0, 0, 1])[:3, :3]
    world = pose @ bind  # the joint's world matrix at the level's pose
    s = trimesh.creation.icosphere(subdivisions=4)
    local_v = s.vertices * [0.1, 0.4, 0.1] + [0.0, 0.4, 0.0]  # a limb along the joint's y
    v = local_v @ world[:3, :3].T + world[:3, 3]
    n = len(v)
    skin = Skin(["arm"], world[None], np.linalg.inv(bind)[None], np.zeros((n, 4), np.int64),
                np.c_[np.ones(n), np.zeros((n, 3))])
    obj = SceneObject("c", 0, 0, v, unit(v), np.asarray(s.faces), [], frozenset({"character"}), skin=skin)
    settings = character_ao.Settings()
    res = character_ao.bake(Task(character_ao.NAME, "", "c", [obj], settings, [obj], False))
    files = character_ao.outputs([(Task(character_ao.NAME, "", "c", [obj], settings, [obj], False), res)],
                                 Context(character_ao.NAME, settings, "", "")).files
    entry = json.loads(files["characters/c.json"])["ellipsoids"][0]

    def shape(f):
        lin = np.array(f["rotation"]) * f["radii"]
        return lin @ lin.T

    np.testing.assert_allclose(entry["local"]["centre"], [0.0, 0.4, 0.0], atol=1e-3)
    np.testing.assert_allclose(np.sort(entry["local"]["radii"]), [0.1, 0.1, 0.4], rtol=0.01)
    np.testing.assert_allclose(shape(entry["local"]), np.diag(np.array([0.1, 0.4, 0.1]) ** 2), atol=2e-3)
    np.testing.assert_allclose(entry["world_bind"]["centre"], [0.0, 1.4, 0.0], atol=1e-3)
    np.testing.assert_allclose(shape(entry["world_bind"]), shape(entry["local"]), atol=1e-9)
    w = world[:3, :3]
    np.testing.assert_allclose(shape(entry["world"]), w @ shape(entry["local"]) @ w.T, atol=1e-9)
    assert entry["joint"] == 0


def test_duplicate_joint_slots_are_summed_and_field_values_survive_nan():
    """A vertex naming one joint in two slots (0.3 + 0.3) is dominated by it, not by another at 0.4; NaN and
    infinite points give the identity A in the field encoding."""
    joints = np.array([[1, 1, 2, 0]])
    weights = np.array([[0.3, 0.3, 0.4, 0.0]])
    assert dominant_joints(weights, joints)[0] == 1
    e = Ellipsoid("e", -1, np.zeros(3), np.eye(3), np.array([1.0, 0.3, 0.3]), 1.0)
    pts = np.array([[np.nan, 0, 0], [np.inf, 0, 0], [2.0, 0, 0]])
    for mapping in occlusion.MAPPINGS:
        vals = occlusion.field_values(e, TAB["fit"], pts, mapping)
        np.testing.assert_array_equal(vals[:2], np.tile(fields.IDENTITY, (2, 1)))
        assert np.all(np.isfinite(vals)) and vals[2, 3] < 1


def test_unskinned_character_gets_one_ellipsoid_and_no_characters_no_table(tmp_path):
    """A character without a skin: one ellipsoid for its surface. A level without characters writes no
    characters folder and says why the stage is left out."""
    s = trimesh.creation.capsule(height=1.0, radius=0.2)
    cfg = config.Config(stages={"vertex_ao": {"receivers": []}, "lightmap_ao": {"receivers": []},
                                "ao_fields": {"receivers": [], "measure": []}})
    level = write_level(tmp_path / "l.glb", [{"name": "statue", "vertices": s.vertices, "faces": s.faces,
                                              "tags": ["character"]}])
    plan = pipeline.make_plan(load_level(level, cfg.tags), cfg, tmp_path / "o")
    pipeline.run(plan)
    meta = json.loads((tmp_path / "o" / "characters" / "statue.json").read_text())
    assert len(meta["ellipsoids"]) == 1 and meta["ellipsoids"][0]["bone"] == "statue"
    level = write_level(tmp_path / "m.glb", [{"name": "rock", "vertices": s.vertices, "faces": s.faces}])
    rep = pipeline.run(pipeline.make_plan(load_level(level, cfg.tags), cfg, tmp_path / "o"))
    assert rep["stages"][character_ao.NAME]["status"] == "skipped"
    assert not (tmp_path / "o" / "characters").exists()


def test_debug_picture_command(tmp_path):
    """`bake ellipsoids LEVEL NAME --png F` writes a front and side view; an unknown name is one error line."""
    png = tmp_path / "c.png"
    res = CliRunner().invoke(main, ["ellipsoids", str(MARKET_GLB), "character_1", "--png", str(png), "--size", "64"])
    assert res.exit_code == 0, res.output
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and int.from_bytes(data[16:20], "big") == 128
    res = CliRunner().invoke(main, ["ellipsoids", str(MARKET_GLB), "nobody", "--png", str(png)])
    assert res.exit_code == 2 and "nobody: no such object" in res.output
