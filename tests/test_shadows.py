"""Shadow-caster culling (bake.visibility.shadows): the light frame, hidden casters, clamped shafts against
closed forms, and no false shadow cull against the exact per-pixel check from random cameras."""
from __future__ import annotations

import math

import numpy as np
import pytest

from bake.raytrace import rays
from bake.scene import vertex_normals
from bake.visibility import hzb, shadows
from conftest import box, merge

MARGIN = 0.05


def scene_of(*parts):
    v, f = merge(*parts)
    return rays.build_scene([(v, f, vertex_normals(v, f))]), v, f


@pytest.mark.parametrize("direction", [shadows.sun(30, 35), [0, -1, 0], [0, 1, 0], [1e-9, -1, 0], [3, -0.1, 2]])
def test_frame_is_right_handed_with_z_along_the_light(direction):
    m = shadows.frame(direction)
    r = m[:3, :3]
    assert np.allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    assert np.allclose(r[:, 2], np.asarray(direction) / np.linalg.norm(direction))


def test_bad_direction_is_refused():
    with pytest.raises(ValueError, match="nonzero"):
        shadows.frame([0, 0, 0])


def test_light_boxes_enclose_every_corner():
    rng = np.random.default_rng(1)
    to_light = np.linalg.inv(shadows.frame(shadows.sun(77, 41)))
    lo = rng.uniform(-5, 5, (20, 3))
    aabbs = np.stack([lo, lo + rng.uniform(0.1, 3, (20, 3))], axis=1)
    lb = shadows.light_boxes(to_light, aabbs)
    pts = rng.uniform(aabbs[:, 0], aabbs[:, 1], (500, 20, 3))
    local = pts @ to_light[:3, :3].T + to_light[:3, 3]
    assert (local >= lb[:, 0] - 1e-12).all() and (local <= lb[:, 1] + 1e-12).all()


def test_a_caster_behind_a_wall_is_hidden_from_the_light_and_an_open_one_is_clamped_to_the_ground():
    """Sun straight down: a roof (a slab at y 4..4.2 over x, z in [-5, 5]) hides a crate under it; a crate in
    the open casts its shaft down to the ground's top (y 0) and no farther."""
    ground = box([-20, -1, -20], [20, 0, 20])
    roof = box([-5, 4, -5], [5, 4.2, 5])
    scene, _, _ = scene_of(ground, roof)
    level = np.array([[-20, -1, -20], [20, 6, 20]], float)
    light = shadows.build(scene, [0, -1, 0], level, resolution=256)
    crates = np.array([[[-1, 0, -1], [1, 1, 1]],          # under the roof
                       [[10, 0, 10], [11, 1.5, 11]],      # in the open
                       [[10, 5, 10], [11, 6, 11]]])       # in the air, over the open ground
    lit, shaft = shadows.shafts(light, crates, MARGIN)
    assert lit.tolist() == [False, True, True]
    # Light depth is -y plus a constant: the ground's top (y 0) lies at depth z(0), the crate's top at z(top).
    z_of = lambda y: float((np.linalg.inv(light.to_world) @ [0, y, 0, 1])[2])  # noqa: E731
    for k, top in ((1, 1.5), (2, 6.0)):
        assert shaft[k, 0, 2] == pytest.approx(z_of(top), abs=1e-9)
        assert shaft[k, 1, 2] == pytest.approx(z_of(0.0) + MARGIN, abs=1e-5)


def test_a_shaft_over_open_sky_reaches_the_far_end_of_the_level():
    scene, _, _ = scene_of(box([-20, -1, -20], [-10, 0, -10]))
    level = np.array([[-20, -1, -20], [20, 6, 20]], float)
    light = shadows.build(scene, shadows.sun(0, 60), level, resolution=128)
    lit, shaft = shadows.shafts(light, np.array([[[5, 0, 5], [6, 1, 6]]], float), MARGIN)
    assert lit[0] and shaft[0, 1, 2] == light.z_max


def test_nan_caster_is_lit_and_never_culled():
    scene, _, _ = scene_of(box([-20, -1, -20], [20, 0, 20]))
    light = shadows.build(scene, [0, -1, 0], np.array([[-20, -1, -20], [20, 6, 20]], float), resolution=64)
    lit, shaft = shadows.shafts(light, np.array([[[np.nan, 0, 0], [1, 1, 1]]]), MARGIN)
    view = hzb.look_at(np.array([0, 1.7, 15.0]), np.array([0, 1.7, 0.0]))
    proj = hzb.perspective(math.radians(60), 2.0, 0.05)
    pyramid = hzb.build_pyramid(hzb.render(scene, view, proj, 64, 32, 0.05)[0])
    assert lit[0]
    with pytest.warns(hzb.HZBWarning):
        assert shadows.drawn(pyramid, view, proj, 0.05, light, lit, shaft, MARGIN)[0]


def test_the_exact_check_blames_a_culled_caster_only_where_nothing_drawn_shades_the_pixel():
    """Sun straight down: a crate over the ground at (0.5, 0.5), a roof over another at (10.5, 0.5)."""
    ground = box([-20, -1, -20], [20, 0, 20])
    crate, covered, roof = box([0, 2, 0], [1, 3, 1]), box([10, 2, 0], [11, 3, 1]), box([8, 6, -2], [13, 7, 3])
    scene, _, _ = scene_of(ground, crate, covered, roof)
    face_object = np.repeat(np.arange(4), 12)
    points = np.array([[0.5, 0.0, 0.5], [5.0, 0.0, 5.0], [10.5, 0.0, 0.5]])
    check = lambda drawn: shadows.falsely_culled(scene, face_object, points, [0, -1, 0],  # noqa: E731
                                                 np.array(drawn), 50.0).tolist()
    assert check([True, False, False, True]) == [False, True, False, False]  # the roof shades under `covered`
    assert check([True, False, False, False]) == [False, True, True, True]
    assert check([True, True, True, True]) == [False] * 4
    assert check([False] * 4) == [False, True, True, True]  # the ground shades no point on itself


def test_no_false_shadow_culls_from_random_cameras_and_lights():
    """A street: ground, two rows of buildings (the occluders), crates and posts (casters only) scattered
    among them. From random eye-height cameras and four suns, every caster the exact check needs is drawn,
    and some are culled (the test can fail both ways)."""
    rng = np.random.default_rng(7)
    ground = box([-30, -1, -30], [30, 0, 30])
    buildings = [box([x, 0, z], [x + 6, rng.uniform(4, 12), z + 6]) for x in (-24, -14, 8, 18)
                 for z in (-24, -12, 0, 12)]
    occ, ov, of = scene_of(ground, *buildings)
    props = []
    for _ in range(60):
        lo = np.r_[rng.uniform(-28, 26), 0.0, rng.uniform(-28, 26)]
        if rng.random() < 0.3:
            lo[1] = rng.uniform(0, 8)  # hanging signs and lamps
        props.append(box(lo, lo + rng.uniform([0.3, 0.3, 0.3], [2, 4, 2])))
    objs = [ground, *buildings, *props]
    visual, _, _ = scene_of(*objs)
    face_object = np.repeat(np.arange(len(objs)), [len(f) for _, f in objs])
    bounds = np.stack([[v.min(axis=0), v.max(axis=0)] for v, _ in objs])
    level = np.stack([bounds[:, 0].min(axis=0), bounds[:, 1].max(axis=0)])
    w, h, near = 160, 90, 0.05
    proj = hzb.perspective(math.radians(60), w / h, near)
    drawn_total, frames, blamed = 0, 0, 0
    for direction in shadows.LIGHTS:
        light = shadows.build(occ, direction, level, resolution=256)
        lit, shaft = shadows.shafts(light, bounds, MARGIN)
        for _ in range(6):
            eye = np.r_[rng.uniform(-4, 4), 1.7, rng.uniform(-28, 28)]
            yaw = rng.uniform(0, 2 * math.pi)
            view = hzb.look_at(eye, eye + [math.sin(yaw), 0.0, math.cos(yaw)])
            pyramid = hzb.build_pyramid(hzb.render(occ, view, proj, w, h, near)[0])
            drawn = shadows.drawn(pyramid, view, proj, near, light, lit, shaft, MARGIN)
            origins, dirs, _ = hzb.pixel_rays(view, proj, w, h)
            t, prim = visual.engine.intersect(visual.to_local(origins), dirs.astype(np.float32), rays.MISS)
            points = (origins + dirs * t[:, None].astype(np.float64))[prim >= 0]
            bad = shadows.falsely_culled(visual, face_object, points, light.direction, drawn, 200.0)
            assert not bad.any(), np.flatnonzero(bad)
            # The check itself finds the culls that matter: with nothing culled but the props, some shade.
            props_off = np.arange(len(objs)) < 1 + len(buildings)
            blamed += int(shadows.falsely_culled(visual, face_object, points, light.direction, props_off, 200.0).sum())
            drawn_total += int(drawn.sum())
            frames += 1
    culled = 1 - drawn_total / (frames * len(objs))
    assert blamed > 0 and culled > 0.2, (blamed, culled)


@pytest.fixture(scope="module")
def occluders_out(tmp_path_factory):
    from click.testing import CliRunner
    from bake.cli import main
    from conftest import write_level
    from test_validate import _objects

    folder = tmp_path_factory.mktemp("shadows")
    level = write_level(folder / "lvl.glb", _objects())
    out = folder / "out"
    res = CliRunner().invoke(main, ["level", str(level), "-o", str(out), "-c", "pipeline.yaml", "--only", "occluders"])
    assert res.exit_code == 0, res.output
    return out


def test_validate_shadows_reports_the_share_culled_and_no_false_cull(occluders_out, tmp_path):
    import json
    from click.testing import CliRunner
    from bake.cli import main

    report = tmp_path / "v.json"
    res = CliRunner().invoke(main, ["validate", str(occluders_out), "--cameras", "8", "--shadows", "--json",
                                    str(report)])
    assert res.exit_code == 0, res.output
    figures = json.loads(report.read_text())["figures"]
    assert figures["shadow_false_culls"] == 0 and figures["shadow_frames"] == 8 * len(shadows.LIGHTS)
    assert 0.0 < figures["shadow_culled"] < 1.0
    res = CliRunner().invoke(main, ["validate", str(occluders_out), "--cameras", "2", "--light", "0,0,0"])
    assert res.exit_code == 2 and "nonzero direction" in res.output


def test_preview_gpu_shadow_decisions_equal_the_reference(occluders_out, tmp_path):
    """The previewer culls casters on the GPU (shafts against the camera's pyramid) as the numpy reference
    does on the same depth, from seeded cameras and a low sun."""
    import json
    from click.testing import CliRunner
    from bake.cli import main

    stats = tmp_path / "stats.json"
    light = ",".join(str(x) for x in shadows.sun(200, 30))
    res = CliRunner().invoke(main, ["preview", str(occluders_out), "--headless", "--cameras", "6", "--size", "160x90",
                                    "--light", light, "--stats", str(stats)])
    assert res.exit_code == 0, res.output
    data = json.loads(stats.read_text())
    assert data["totals"]["shadow_mismatches"] == 0
    assert sum(v["casters_culled"] for v in data["views"]) > 0
