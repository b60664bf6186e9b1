"""Hierarchical-Z occlusion culling, the numpy reference (Hill 2010; docs/ARCHITECTURE.md, "Runtime visibility").

Conventions, shared with the previewer:
- Cameras are glTF's: a camera looks down its local -Z, +Y up. `view` (4x4) maps world to view space
  (the inverse of the camera's world matrix); `proj` (4x4) is a glTF perspective projection (`perspective`).
- Depth is the view-space distance along the view axis, d = -z_view (> 0 in front; +inf where nothing
  is hit). Larger is farther. The pyramid keeps the farthest depth (max) of the texels it covers.
- Pixels: column i covers NDC x in [2i/W - 1, 2(i+1)/W - 1]; row 0 is the top (NDC y = +1). Buffers are
  rendered with one ray per pixel centre (`render`).
- Level L texel t covers level-0 pixels [t 2^L, (t+1) 2^L - 1]: every level halves with ceil, and an odd
  level's last texel reads its one remaining child (the edge is replicated), so no texel is ever dropped.
A box is culled only if its nearest depth is behind the farthest occluder depth of every texel its
screen rectangle touches, read at the finest level where the rectangle touches at most 4 x 4 (or 2 x 2)
texels (every one of them is read: niagara's floor-to-ceil fix is built in). Boxes crossing the near plane or
behind the camera, and boxes with NaN bounds (warned), are visible; a box entirely off screen has no
pixel and is culled.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from ..raytrace import rays


#: Pixels a screen rectangle is widened by on each side, beyond its corners' rounding bound.
PIXEL_SLACK = 1e-3
#: A bound on the relative rounding of a float32 sum of four terms and its reciprocal (8 float32 epsilons).
ROUNDING = 8.0 * float(np.finfo(np.float32).eps)


class HZBWarning(UserWarning):
    """Bounds the test could not judge (NaN): reported visible."""


def perspective(yfov: float, aspect: float, znear: float, zfar: float | None = None) -> np.ndarray:
    """glTF's perspective projection (infinite when zfar is None), row-major 4x4 (yfov in radians)."""
    f = 1.0 / math.tan(yfov / 2.0)
    m = np.zeros((4, 4))
    m[0, 0], m[1, 1], m[3, 2] = f / aspect, f, -1.0
    if zfar is None:
        m[2, 2], m[2, 3] = -1.0, -2.0 * znear
    else:
        m[2, 2], m[2, 3] = (zfar + znear) / (znear - zfar), 2.0 * zfar * znear / (znear - zfar)
    return m


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """The view matrix (world -> view) of a camera at `eye` looking at `target` (down its -Z)."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    back = eye - target
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    if np.linalg.norm(right) < 1e-12:
        right = np.cross([1.0, 0.0, 0.0], back)
    right /= np.linalg.norm(right)
    true_up = np.cross(back, right)
    world = np.eye(4)
    world[:3, 0], world[:3, 1], world[:3, 2], world[:3, 3] = right, true_up, back, eye
    return np.linalg.inv(world)


def build_pyramid(depth: np.ndarray) -> list[np.ndarray]:
    """The farthest-depth MIP chain of a depth buffer (H, W): level 0 is the buffer (float32), each next
    level ceil(H/2) x ceil(W/2) holds the max of its (up to) 2 x 2 children, down to 1 x 1."""
    level = np.asarray(depth, np.float32)
    if level.ndim != 2 or 0 in level.shape:
        raise ValueError(f"depth must be a non-empty 2D array, got shape {level.shape}")
    out = [level]
    while level.shape != (1, 1):
        h, w = level.shape
        padded = np.pad(level, ((0, h % 2), (0, w % 2)), mode="edge")
        level = padded.reshape((h + 1) // 2, 2, (w + 1) // 2, 2).max(axis=(1, 3))
        out.append(level)
    return out


@dataclass
class ScreenBoxes:
    """Boxes on screen: whether each is forced visible (crossing the near plane, behind the camera, NaN),
    off screen, its nearest depth, and its touched pixel rectangle [x0, x1] x [y0, y1] (inclusive, clamped)."""

    forced: np.ndarray
    offscreen: np.ndarray
    near: np.ndarray
    x0: np.ndarray
    x1: np.ndarray
    y0: np.ndarray
    y1: np.ndarray
    nan: np.ndarray


def depth_range(view: np.ndarray, aabbs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(nearest, farthest) view depth of world AABBs (N, 2, 3), in closed form and float64: the centre's
    depth less, and plus, the half-extents' reach along the view axis."""
    aabbs = np.asarray(aabbs, np.float64).reshape(-1, 2, 3)
    z = view[2]
    centre, reach = -z[3], 0.0
    for i in range(3):  # column by column: (N, 3) @ (3,) matmuls are slow in numpy
        lo, hi = aabbs[:, 0, i], aabbs[:, 1, i]
        centre = centre - (lo + hi) * (0.5 * z[i])
        reach = reach + (hi - lo) * (0.5 * abs(z[i]))
    return centre - reach, centre + reach


def project_boxes(view: np.ndarray, proj: np.ndarray, aabbs: np.ndarray, near: float, width: int,
                  height: int) -> ScreenBoxes:
    """Screen rectangles of world AABBs (N, 2, 3) (min and max corners) for a width x height buffer. The
    projection's w row must give the view depth (glTF's: w = -z_view), so x_ndc = clip.x / d."""
    aabbs = np.asarray(aabbs, np.float64).reshape(-1, 2, 3)
    # A NaN or an infinity anywhere, or coordinates so large that their sum overflows (the box arithmetic
    # below would): summed left to right, as the GPU test does (`bake.preview.shaders.TEST_CS`).
    flat = aabbs.reshape(-1, 6)
    total = flat[:, 0].copy()
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(1, 6):
            total += flat[:, k]
    nan = ~np.isfinite(total)
    boxes = np.where(nan[:, None, None], 0.0, aabbs)
    # Columns as contiguous arrays: the sums below are plain elementwise numpy (tiny matmuls are slow).
    c = [np.ascontiguousarray(boxes[:, 0, i] + boxes[:, 1, i]) * 0.5 for i in range(3)]
    h = [np.ascontiguousarray(boxes[:, 1, i] - boxes[:, 0, i]) * 0.5 for i in range(3)]
    signs = [(((np.arange(8) >> i) & 1) * 2.0 - 1.0)[:, None].astype(np.float32) for i in range(3)]

    def corners(row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A view- or clip-space coordinate (the affine row of a 4x4 applied to world points) of the 8
        corners, (8, N) float32: the centre's value plus signed half-extent terms, summed in float32
        (corner-major, so reductions over the corners run along the long axis); and a bound (N,) on each
        value's rounding error: ROUNDING * (|centre value| + sum |terms|), all in float64."""
        base = c[0] * row[0] + c[1] * row[1] + c[2] * row[2] + row[3]
        terms = [h[i] * row[i] for i in range(3)]
        err = ROUNDING * (np.abs(base) + np.abs(terms[0]) + np.abs(terms[1]) + np.abs(terms[2]))
        t32 = [t.astype(np.float32) for t in terms]
        return base.astype(np.float32) + signs[0] * t32[0] + signs[1] * t32[1] + signs[2] * t32[2], err

    m = proj @ view
    nearest, _ = depth_range(view, boxes)
    d, d_err = corners(view[2])
    x, x_err = corners(m[0])
    y, y_err = corners(m[1])
    # The rectangle comes from float32 corners (twice as fast as float64); it is widened by the bound of
    # their rounding, |d(x/d)| <= (dx + |x/d| dd) / d_min + a few ulps of |x/d|, so it never loses a pixel
    # (float32 without the bound dropped 15 columns of a box 1e5 long starting 0.2 in front of the camera).
    forced = nan | (nearest <= near) | (nearest - d_err <= 0.0)
    inv = np.float32(1.0) / np.where(forced, np.float32(1.0), -d)
    x *= inv
    y *= inv
    d_min = np.where(forced, 1.0, nearest - d_err)  # below every corner's float32 depth
    spans = []
    for vals, err in ((x, x_err), (y, y_err)):
        lo_v, hi_v = vals.min(axis=0).astype(np.float64), vals.max(axis=0).astype(np.float64)
        reach = np.maximum(np.abs(lo_v), np.abs(hi_v)) * (1.0 + 1e-5)
        bound = (err + reach * d_err) / d_min + 4.0 * ROUNDING * reach
        spans.append((lo_v - bound, hi_v + bound))
    (xl, xh), (yl, yh) = spans
    u0 = (xl + 1.0) / 2.0 * width - PIXEL_SLACK
    u1 = (xh + 1.0) / 2.0 * width + PIXEL_SLACK
    v0 = (1.0 - yh) / 2.0 * height - PIXEL_SLACK
    v1 = (1.0 - yl) / 2.0 * height + PIXEL_SLACK
    offscreen = ~forced & ((u1 < 0) | (u0 > width) | (v1 < 0) | (v0 > height))
    x0 = np.clip(np.floor(u0), 0, width - 1).astype(np.int64)
    x1 = np.clip(np.floor(u1), 0, width - 1).astype(np.int64)
    y0 = np.clip(np.floor(v0), 0, height - 1).astype(np.int64)
    y1 = np.clip(np.floor(v1), 0, height - 1).astype(np.int64)
    return ScreenBoxes(forced, offscreen, nearest, x0, x1, y0, y1, nan)


def test_aabbs(pyramid: list[np.ndarray], view: np.ndarray, proj: np.ndarray, aabbs: np.ndarray,
               near: float, texels: int = 4, margin: float = 0.0) -> np.ndarray:
    """Visible mask (N,) of world AABBs (N, 2, 3) against a farthest-depth pyramid (`build_pyramid`) of the
    occluders seen by the camera (view, proj, near plane distance `near`). See the module's conventions.
    The level read is the finest where the rectangle touches at most `texels` texels per axis (4, DESIGN's
    4 x 4; 2 reads at most 2 x 2 but culls less: 88% of the full-resolution culls on the test's 1023 x 511
    buffers, against 94.5% with 4), and every touched texel there is read.
    margin: a box is culled only when its nearest depth is behind the occluders by more than this (the
    occluders' conservative tolerance: they may stand that far in front of the surfaces they replace).
    NaN bounds are visible, with an HZBWarning naming how many."""
    if texels < 2:
        raise ValueError(f"texels must be >= 2, got {texels}")
    height, width = pyramid[0].shape
    sb = project_boxes(view, proj, aabbs, near, width, height)
    if sb.nan.any():
        warnings.warn(f"{int(sb.nan.sum())} box(es) with NaN bounds: treated as visible", HZBWarning, stacklevel=2)
    farthest = farthest_over(pyramid, sb.x0, sb.x1, sb.y0, sb.y1, texels)
    culled = ~sb.forced & (sb.offscreen | (sb.near > farthest + margin))
    return ~culled


def farthest_over(pyramid: list[np.ndarray], x0: np.ndarray, x1: np.ndarray, y0: np.ndarray, y1: np.ndarray,
                  texels: int = 4) -> np.ndarray:
    """The farthest depth (N,) float32 over level-0 pixel rectangles [x0, x1] x [y0, y1] (inclusive, inside
    the buffer), read at the finest level where each touches at most `texels` texels per axis, every
    touched texel read (the read `test_aabbs` makes)."""
    # The finest level where the rectangle touches at most `texels` texels per axis: start from the level
    # its span alone allows, then step up where the rectangle straddles one texel more.
    span = np.maximum(x1 - x0, y1 - y0)
    level = np.zeros(len(span), np.int64)
    wide = span >= texels
    level[wide] = np.floor(np.log2(span[wide] / (texels - 1))).astype(np.int64)
    for _ in range(3):
        over = (((x1 >> level) - (x0 >> level)) >= texels) | (((y1 >> level) - (y0 >> level)) >= texels)
        level += over
    level = np.minimum(level, len(pyramid) - 1)
    # All levels in one flat array: one gather per texel of the footprint, for every box at once.
    flat = np.concatenate([p.ravel() for p in pyramid])
    offset = np.cumsum([0] + [p.size for p in pyramid])[level]
    shapes = np.array([p.shape for p in pyramid])
    th, tw = shapes[level, 0], shapes[level, 1]
    tx0, ty0 = x0 >> level, y0 >> level
    tx1, ty1 = np.minimum(x1 >> level, tw - 1), np.minimum(y1 >> level, th - 1)
    farthest = np.full(len(level), -np.inf, np.float32)
    for dy in range(texels):
        row = offset + np.minimum(ty0 + dy, ty1) * tw
        for dx in range(texels):
            np.maximum(farthest, flat[row + np.minimum(tx0 + dx, tx1)], out=farthest)
    return farthest


def pixel_rays(view: np.ndarray, proj: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One ray per pixel centre: world origins (H*W, 3) (the camera position), unit world directions, and
    each direction's cosine to the view axis (view depth = hit distance * cosine). Row-major from the top."""
    cam = np.linalg.inv(view)
    u = ((np.arange(width) + 0.5) / width) * 2.0 - 1.0
    v = 1.0 - ((np.arange(height) + 0.5) / height) * 2.0
    X, Y = np.meshgrid(u / proj[0, 0], v / proj[1, 1])
    local = np.stack([X.ravel(), Y.ravel(), -np.ones(X.size)], axis=1)
    local /= np.linalg.norm(local, axis=1, keepdims=True)
    dirs = local @ cam[:3, :3].T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return np.tile(cam[:3, 3], (len(dirs), 1)), dirs, -local[:, 2]


def render(scene: rays.RayScene, view: np.ndarray, proj: np.ndarray, width: int, height: int,
           near: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(view depth (H, W) float32, +inf where nothing is hit; the primID hit per pixel, -1 for none) of a
    ray scene, one ray per pixel centre, starting at the near plane."""
    origins, dirs, cos = pixel_rays(view, proj, width, height)
    start = near / cos
    org = scene.to_local(origins + dirs * start[:, None])
    t, prim = scene.engine.intersect(org, dirs.astype(np.float32), rays.MISS)
    depth = np.where(prim >= 0, (t + start) * cos, np.inf).astype(np.float32)
    return depth.reshape(height, width), prim.reshape(height, width)
