"""GPU hierarchical-Z culling (`bake.visibility.culling`) on Mesa llvmpipe: the pyramid and every box decision
equal `bake.visibility.hzb`'s on the same depth buffer, odd sizes and stiff boxes included, and validation on the GPU
finds the same culls as on Embree."""
from __future__ import annotations

import math

import numpy as np
import pytest
from click.testing import CliRunner

from bake.visibility import hzb
from bake.gpu import gl
from bake.visibility import culling
from bake.cli import main
from conftest import write_level
from test_validate import _objects

NEAR = 0.05


@pytest.fixture(scope="module")
def ctx():
    context = gl.context()
    yield context
    context.release()


def _camera(w: int, h: int, eye=(0.3, 1.1, 4.0), target=(0.0, 0.8, -10.0)):
    return hzb.look_at(eye, target), hzb.perspective(math.radians(60), w / h, NEAR)


def _random_boxes(rng: np.random.Generator, n: int, scale: float = 20.0) -> np.ndarray:
    """Boxes of every size around and in front of the camera: tiny to huge, some crossing the near plane,
    behind it, off screen, flat (zero extent on an axis), plus NaN and infinite bounds."""
    centre = rng.uniform([-scale, -2, -3 * scale], [scale, 6, 6], (n, 3))
    half = np.exp(rng.uniform(np.log(1e-4), np.log(scale), (n, 3)))
    half[rng.random(n) < 0.05, rng.integers(0, 3)] = 0.0
    boxes = np.stack([centre - half, centre + half], axis=1)
    boxes[rng.random(n) < 0.01, 0, 0] = np.nan
    boxes[rng.random(n) < 0.01, 1, 2] = np.inf
    huge = rng.random(n) < 0.005  # finite, but the six coordinates' sum overflows
    boxes[huge] = [[-1e308, 9e307, 9e307], [1e308, 1e308, 1e308]]
    return boxes


def _occluders(rng: np.random.Generator, k: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """k random quads (walls) in front of the camera and a ground plane: vertices, faces."""
    verts, faces = [], []
    for i in range(k):
        x, z = rng.uniform(-15, 15), rng.uniform(-40, -2)
        w, hgt, yaw = rng.uniform(0.5, 6), rng.uniform(0.5, 5), rng.uniform(0, math.pi)
        d = np.array([math.cos(yaw), 0, math.sin(yaw)]) * w / 2
        base = np.array([x, 0, z])
        verts += [base - d, base + d, base + d + [0, hgt, 0], base - d + [0, hgt, 0]]
        faces += [[4 * i, 4 * i + 1, 4 * i + 2], [4 * i, 4 * i + 2, 4 * i + 3]]
    n = len(verts)
    verts += [[-60, 0, -60], [60, 0, -60], [60, 0, 60], [-60, 0, 60]]
    faces += [[n, n + 1, n + 2], [n, n + 2, n + 3]]
    return np.array(verts, float), np.array(faces)


@pytest.mark.parametrize("size", [(1, 1), (3, 5), (1023, 257), (256, 128)])
def test_gpu_pyramid_and_decisions_equal_the_reference_on_the_same_depth(ctx, size):
    """Rendered walls: the GPU's pyramid equals `hzb.build_pyramid` of its depth buffer exactly (odd sizes
    replicate their last row and column, never drop one), and 20,000 boxes of every kind get exactly
    `hzb.test_aabbs`' decisions on that buffer, with a margin too. The scene culls some and keeps some,
    so both answers are exercised."""
    w, h = size
    rng = np.random.default_rng(w * 7 + h)
    cull = culling.Culler(ctx, w, h)
    mesh = culling.Mesh(ctx, *_occluders(rng))
    view, proj = _camera(w, h)
    cull.depth(mesh, view, proj)
    cull.pyramid()
    depth = cull.read_depth()
    reference = hzb.build_pyramid(depth)
    gpu = cull.read_pyramid()
    assert len(gpu) == len(reference)
    for a, b in zip(gpu, reference):
        np.testing.assert_array_equal(a, b)
    boxes = _random_boxes(rng, 20_000)
    for margin in (0.0, 0.05):
        with pytest.warns(hzb.HZBWarning):
            expect = hzb.test_aabbs(reference, view, proj, boxes, NEAR, margin=margin)
        got = cull.test(view, proj, boxes, NEAR, margin=margin)
        np.testing.assert_array_equal(got, expect)
    if w * h > 15:
        assert 0.05 < (~expect).mean() < 0.95
    mesh.release()
    cull.release()


def test_gpu_decisions_on_a_given_depth_buffer_with_holes_and_steps(ctx):
    """A random depth buffer with +inf holes uploaded as is: every level and decision as the reference's."""
    rng = np.random.default_rng(3)
    w, h = 317, 191
    depth = rng.uniform(1, 50, (h, w)).astype(np.float32)
    depth[rng.random((h, w)) < 0.1] = np.inf
    depth[:, : w // 3] = 5.0  # a near step
    cull = culling.Culler(ctx, w, h)
    cull.upload_depth(depth)
    cull.pyramid()
    reference = hzb.build_pyramid(depth)
    for a, b in zip(cull.read_pyramid(), reference):
        np.testing.assert_array_equal(a, b)
    view, proj = _camera(w, h)
    boxes = _random_boxes(rng, 20_000)
    with pytest.warns(hzb.HZBWarning):
        expect = hzb.test_aabbs(reference, view, proj, boxes, NEAR)
    np.testing.assert_array_equal(cull.test(view, proj, boxes, NEAR), expect)
    cull.release()


def test_stiff_cases(ctx):
    """No occluders: depth +inf everywhere, nothing on screen culled, an off-screen box culled. A box
    crossing the near plane and a NaN box in front of a wall that hides everything: visible; a box
    behind it: culled; a camera-containing box: visible. A 0 x 0 buffer is an error."""
    w, h = 64, 48
    cull = culling.Culler(ctx, w, h)
    view, proj = hzb.look_at([0, 0, 0], [0, 0, -1]), hzb.perspective(math.radians(60), w / h, NEAR)
    empty = culling.Mesh(ctx, np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    cull.depth(empty, view, proj)
    assert np.isinf(cull.read_depth()).all()
    cull.pyramid()
    boxes = np.array([[[-1, -1, -30], [1, 1, -20]], [[500, 0, -15], [501, 1, -14]]], float)
    np.testing.assert_array_equal(cull.test(view, proj, boxes, NEAR), [True, False])
    wall = culling.Mesh(ctx, np.array([[-50, -50, -10], [50, -50, -10], [50, 50, -10], [-50, 50, -10.0]]),
                        np.array([[0, 1, 2], [0, 2, 3]]))
    cull.depth(wall, view, proj)
    np.testing.assert_allclose(cull.read_depth(), 10.0, rtol=1e-6)
    cull.pyramid()
    stiff = np.array([[[-1, -1, -0.5], [1, 1, 0.01]],     # crosses the near plane
                      [[np.nan, 0, -30], [1, 1, -20]],    # NaN
                      [[-1, -1, -30], [1, 1, -20]],       # behind the wall
                      [[-5, -5, -5], [5, 5, 5]]], float)  # contains the camera
    np.testing.assert_array_equal(cull.test(view, proj, stiff, NEAR), [True, True, False, True])
    assert cull.test(view, proj, np.zeros((0, 2, 3)), NEAR).shape == (0,)
    with pytest.raises(ValueError, match="at least 1 x 1"):
        culling.Culler(ctx, 0, 0)
    cull.release()


def test_gpu_id_buffer_sees_what_embree_sees(ctx):
    """The id pass and Embree's pixel-centre rays see the same object at a pixel except where a centre lies
    within the rasterizer's vertex snapping (1/256 pixel on llvmpipe) of an edge: under one pixel per edge
    crossing; every object Embree sees on 4 or more pixels has GPU pixels too, and no other appears."""
    rng = np.random.default_rng(5)
    v, f = _occluders(rng, 30)
    ids = np.repeat(np.arange(1, 32), 4)
    w, h = 256, 128
    cull = culling.Culler(ctx, w, h)
    view, proj = _camera(w, h)
    gpu_ids = cull.ids(culling.Mesh(ctx, v, f, ids), view, proj)
    from bake.raytrace import rays
    _, prim = hzb.render(rays.build_scene([(v, f, np.tile([0.0, 0.0, 1.0], (len(v), 1)))]), view, proj, w, h, NEAR)
    embree_ids = np.where(prim >= 0, prim // 2 + 1, 0)
    # Pixels next to an id change: where an edge crosses (4-neighbour differences in Embree's image).
    edges = np.zeros((h, w), bool)
    step_x, step_y = embree_ids[:, 1:] != embree_ids[:, :-1], embree_ids[1:] != embree_ids[:-1]
    edges[:, 1:] |= step_x
    edges[:, :-1] |= step_x
    edges[1:] |= step_y
    edges[:-1] |= step_y
    differ = gpu_ids != embree_ids
    assert not (differ & ~edges).any()  # every difference on an edge pixel
    assert np.count_nonzero(differ) <= np.count_nonzero(edges) // 2
    counts = np.bincount(embree_ids.ravel(), minlength=32)
    assert set(np.flatnonzero(counts >= 4)) <= set(np.unique(gpu_ids)) <= set(np.unique(embree_ids))
    cull.release()


def test_validate_on_the_gpu_matches_embree(tmp_path):
    """`bake validate --gpu` on a small level: no GPU/reference mismatch, no false cull, and the same culls
    as the Embree check (both rasterize pixel centres; the occluders there are axis-aligned boxes)."""
    level = write_level(tmp_path / "lvl.glb", _objects())
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["level", str(level), "-o", str(out), "-c", "pipeline.yaml",
                                    "--only", "occluders"])
    assert res.exit_code == 0, res.output
    from bake import validate as validate_mod
    cpu = validate_mod.validate(out, 16).figures
    gpu = validate_mod.validate(out, 16, gpu=True).figures
    assert gpu["gpu_mismatches"] == 0 and gpu["false_culls"] == 0
    assert gpu["culled"] == cpu["culled"] > 0 and gpu["power"] == cpu["power"]
    res = CliRunner().invoke(main, ["validate", str(out), "--cameras", "4", "--gpu"])
    assert res.exit_code == 0 and "gpu_mismatches 0" in res.output, res.output
