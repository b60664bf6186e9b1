"""The HZB reference against brute force: pyramids of odd and even sizes, random boxes, stiff boxes."""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from bake.visibility import hzb

PROJ_NEAR = 0.1


def brute_force_visible(depth: np.ndarray, view: np.ndarray, proj: np.ndarray, aabbs: np.ndarray,
                        near: float) -> np.ndarray:
    """The same test at full resolution, box by box: a box is culled iff its
    nearest depth is behind the occluder depth at every pixel of its rectangle."""
    height, width = depth.shape
    sb = hzb.project_boxes(view, proj, aabbs, near, width, height)
    visible = np.ones(len(sb.near), bool)
    for k in range(len(visible)):
        if sb.forced[k]:
            continue
        if sb.offscreen[k]:
            visible[k] = False
            continue
        visible[k] = not sb.near[k] > depth[sb.y0[k]:sb.y1[k] + 1, sb.x0[k]:sb.x1[k] + 1].max()
    return visible


def _random_depth(rng, h, w):
    """A far background with a few near occluder rectangles at random depths, and mild noise."""
    d = np.full((h, w), 100.0)
    for _ in range(12):
        y0, x0 = rng.integers(0, h), rng.integers(0, w)
        y1, x1 = min(h, y0 + rng.integers(1, max(2, h // 2))), min(w, x0 + rng.integers(1, max(2, w // 2)))
        d[y0:y1, x0:x1] = np.minimum(d[y0:y1, x0:x1], rng.uniform(2.0, 30.0))
    return (d * rng.uniform(0.98, 1.02, d.shape)).astype(np.float32)


@pytest.mark.parametrize("shape", [(1, 1), (3, 5), (2, 2), (7, 1), (1, 9), (64, 33), (511, 1023)])
def test_pyramid_levels_hold_the_farthest_depth_of_exactly_their_pixels(shape):
    """Level L texel t is the max over level-0 pixels [t 2^L, (t+1) 2^L - 1] (clamped): odd sizes drop nothing."""
    rng = np.random.default_rng(0)
    depth = rng.uniform(0, 1, shape).astype(np.float32)
    pyr = hzb.build_pyramid(depth)
    assert pyr[-1].shape == (1, 1) and pyr[-1][0, 0] == depth.max()
    for lv, tex in enumerate(pyr):
        assert tex.shape == (math.ceil(shape[0] / 2 ** lv), math.ceil(shape[1] / 2 ** lv))
        s = 2 ** lv
        for ty, tx in [(0, 0), (tex.shape[0] - 1, tex.shape[1] - 1), (tex.shape[0] // 2, tex.shape[1] // 3)]:
            assert tex[ty, tx] == depth[ty * s:(ty + 1) * s, tx * s:(tx + 1) * s].max()


def _camera(w, h):
    return hzb.look_at([0.0, 0.0, 0.0], [0.0, 0.0, -1.0]), hzb.perspective(math.radians(60), w / h, PROJ_NEAR)


@pytest.mark.parametrize("shape", [(1, 1), (5, 3), (64, 64), (257, 129), (511, 1023)])
def test_pyramid_never_culls_what_brute_force_sees_and_culls_most_of_what_it_culls(shape):
    """Random occluder depth and 3,000 random boxes: every box the full-resolution test finds visible is
    visible; at least 90% of the boxes it culls are culled (fixed seed)."""
    h, w = shape
    rng = np.random.default_rng(1)
    depth = _random_depth(rng, h, w)
    view, proj = _camera(w, h)
    n = 3000
    centre = np.c_[rng.uniform(-30, 30, n), rng.uniform(-20, 20, n), -rng.uniform(1, 90, n)]
    half = rng.uniform(0.01, 3.0, (n, 3)) * rng.choice([0.1, 1.0], (n, 1))
    boxes = np.stack([centre - half, centre + half], axis=1)
    pyr = hzb.build_pyramid(depth)
    truth = brute_force_visible(depth, view, proj, boxes, PROJ_NEAR)
    culled_truth = (~truth).sum()
    assert culled_truth > 0
    for texels in (2, 4):
        fast = hzb.test_aabbs(pyr, view, proj, boxes, PROJ_NEAR, texels)
        assert not np.any(truth & ~fast), "the pyramid culled a box the full-resolution test sees"
        rate = (~fast).sum() / culled_truth
        print(f"{shape} {texels}x{texels}: brute force culls {culled_truth} of {n}, the pyramid {(~fast).sum()} "
              f"({rate:.1%})")
    assert rate >= 0.9


def test_stiff_boxes():
    """Crossing the near plane, behind the camera, containing the camera, huge around everything, zero-size
    in front of the occluders: visible. Zero-size behind them: culled. Entirely off screen: culled (no
    pixel). Huge but wholly behind the wall: culled. NaN: visible, with a warning."""
    h, w = 64, 96
    depth = np.full((h, w), 10.0, np.float32)  # a wall 10 m ahead, everywhere
    view, proj = _camera(w, h)
    pyr = hzb.build_pyramid(depth)
    boxes = np.array([
        [[-1, -1, -0.5], [1, 1, 0.05]],      # crosses the near plane
        [[-1, -1, 1], [1, 1, 3]],            # behind the camera
        [[-5, -5, -5], [5, 5, 5]],           # contains the camera
        [[-1e6, -1e6, -1e6], [1e6, 1e6, 1e6]],  # huge, around everything
        [[0.2, 0.1, -5], [0.2, 0.1, -5]],    # zero-size, in front of the wall
        [[0.2, 0.1, -15], [0.2, 0.1, -15]],  # zero-size, behind it
        [[500, 0, -15], [501, 1, -14]],      # off screen
        [[-1, -1, -30], [1, 1, -20]],        # behind the wall
        [[-1e6, -1e6, -1e6], [1e6, 1e6, -20]],  # huge but wholly behind the wall: hidden
    ], float)
    vis = hzb.test_aabbs(pyr, view, proj, boxes, PROJ_NEAR)
    np.testing.assert_array_equal(vis, [True, True, True, True, True, False, False, False, False])
    np.testing.assert_array_equal(vis, brute_force_visible(depth, view, proj, boxes, PROJ_NEAR))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        nan = hzb.test_aabbs(pyr, view, proj, np.array([[[np.nan, 0, -30], [1, 1, -20]]]), PROJ_NEAR)
    assert nan[0] and any(issubclass(c.category, hzb.HZBWarning) for c in caught)


def test_render_gives_view_depth_and_ids_at_pixel_centres():
    """A wall at z = -10 across the view: every pixel's view depth is 10 (not the slant distance)."""
    from bake.raytrace import rays
    v = np.array([[-100, -100, -10], [100, -100, -10], [100, 100, -10], [-100, 100, -10]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    scene = rays.build_scene([(v, f, np.tile([0, 0, 1.0], (4, 1)))])
    view, proj = _camera(32, 16)
    depth, prim = hzb.render(scene, view, proj, 32, 16, PROJ_NEAR)
    np.testing.assert_allclose(depth, 10.0, rtol=1e-5)
    assert (prim >= 0).all()


def _pixel_truth(depth, view, proj, boxes):
    """An independent reference with no screen rectangle: float64 ray/box slab tests through every pixel
    centre; a box is visible when some pixel's ray enters it no deeper than the occluder depth there (or
    starts inside it)."""
    h, w = depth.shape
    origins, dirs, cos = hzb.pixel_rays(view, proj, w, h)
    occ = depth.ravel().astype(np.float64)
    visible = np.zeros(len(boxes), bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        for k, (lo, hi) in enumerate(boxes):
            t0, t1 = (lo - origins) * inv, (hi - origins) * inv
            enter = np.nanmax(np.minimum(t0, t1), axis=1)
            leave = np.nanmin(np.maximum(t0, t1), axis=1)
            hit = (leave >= np.maximum(enter, 0.0))
            visible[k] = np.any(hit & (np.maximum(enter, 0.0) * cos <= occ))
    return visible


def test_never_culls_a_box_some_pixel_ray_sees_big_boxes_near_the_camera_included():
    """Against the slab-test reference (independent of `project_boxes`): random cameras, odd buffers, boxes
    from 1e-3 to 1e5 long starting from 0.2 in front of the camera, straddling the screen edges. No box any
    pixel-centre ray sees in front of the occluders is culled."""
    rng = np.random.default_rng(7)
    for trial in range(12):
        h, w = int(rng.integers(1, 40)), int(rng.integers(1, 60))
        depth = _random_depth(rng, h, w)
        view = hzb.look_at(rng.normal(size=3) * 10, rng.normal(size=3) * 10 + [0, 0, -30])
        proj = hzb.perspective(math.radians(rng.uniform(30, 100)), w / h, PROJ_NEAR)
        cam = np.linalg.inv(view)
        n = 150
        ahead = cam[:3, 3] - cam[:3, 2] * rng.uniform(0.2, 60, (n, 1))  # points in front of the camera
        start = ahead + rng.normal(size=(n, 3)) * rng.uniform(0, 20, (n, 1))
        size = np.exp(rng.uniform(np.log(1e-3), np.log(1e5), (n, 3)))
        lo = np.minimum(start, start + size * rng.choice([-1, 1], (n, 3)))
        boxes = np.stack([lo, lo + size], axis=1)
        # Boxes 1e5 long whose nearest point is 0.19-0.5 in front of the camera, sideways: the case that
        # broke float32 rectangles without their rounding bound.
        fwd, right = -cam[:3, 2], cam[:3, 0]
        for k, near_d in enumerate((0.19, 0.25, 0.5)):
            p0 = cam[:3, 3] + fwd * near_d + right * (0.1 * k)
            p1 = p0 + fwd * 1e5 + right * 3e4
            boxes = np.concatenate([boxes, [[np.minimum(p0, p1) - 0.05, np.maximum(p0, p1) + 0.05]]])
        truth = _pixel_truth(depth, view, proj, boxes)
        for texels in (2, 4):
            fast = hzb.test_aabbs(hzb.build_pyramid(depth), view, proj, boxes, PROJ_NEAR, texels)
            assert not np.any(truth & ~fast), (trial, texels, np.flatnonzero(truth & ~fast))


def test_float32_rectangles_contain_the_exact_float64_rectangle():
    """The rounding bound of `project_boxes`: over random cameras up to 1e3 from the origin and 100,000
    boxes from 1e-4 to 1e5 long starting 0.06 in front, the rectangle never loses a pixel of the one
    computed exactly in float64."""
    rng = np.random.default_rng(3)
    bits = ((np.arange(8)[:, None] >> np.arange(3)) & 1).astype(bool)
    for _ in range(50):
        w, h = int(rng.integers(1, 2000)), int(rng.integers(1, 1200))
        view = hzb.look_at(rng.normal(size=3) * 1e3, rng.normal(size=3) * 1e3 + [0, 0, -30])
        proj = hzb.perspective(math.radians(rng.uniform(20, 120)), w / h, 0.05)
        cam = np.linalg.inv(view)
        n = 2000
        start = cam[:3, 3] - cam[:3, 2] * rng.uniform(0.06, 50, (n, 1)) + rng.normal(size=(n, 3)) * rng.uniform(0, 5, (n, 1))
        size = np.exp(rng.uniform(np.log(1e-4), np.log(1e5), (n, 3)))
        lo = np.minimum(start, start + size * rng.choice([-1, 1], (n, 3)))
        boxes = np.stack([lo, lo + size], axis=1)
        sb = hzb.project_boxes(view, proj, boxes, 0.05, w, h)
        v = np.where(bits[None], boxes[:, None, 1], boxes[:, None, 0]) @ view[:3, :3].T + view[:3, 3]
        clip = v @ proj[:3, :3].T + proj[:3, 3]
        x, y = clip[..., 0] / -v[..., 2], clip[..., 1] / -v[..., 2]
        u0 = np.clip(np.floor((x.min(1) + 1) / 2 * w), 0, w - 1)
        u1 = np.clip(np.floor((x.max(1) + 1) / 2 * w), 0, w - 1)
        v0 = np.clip(np.floor((1 - y.max(1)) / 2 * h), 0, h - 1)
        v1 = np.clip(np.floor((1 - y.min(1)) / 2 * h), 0, h - 1)
        judged = ~sb.forced & ~sb.offscreen
        assert not np.any(judged & ((sb.x0 > u0) | (sb.x1 < u1) | (sb.y0 > v0) | (sb.y1 < v1)))
