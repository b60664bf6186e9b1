"""Shadow-caster culling for a directional light, the numpy reference (Hill 2010's visibility extension,
after CC shadow volumes: Lloyd, Wend, Govindaraju, Manocha, "CC Shadow Volumes", EGSR 2004).

Light space: x right, y up, z along the light's travel direction (depth grows away from the light); an
orthographic buffer over the level's bounds, row 0 on top (largest y), texel (r, c) covering
x in [x_min + c s, x_min + (c + 1) s], y in [y_max - (r + 1) s, y_max - r s]. Its depth is the light-space
z of the occluders' first surface at each texel centre (+inf where none), in `bake.visibility.hzb`'s
farthest-depth pyramid. The light and the occluders are static, so all of it is computed once per light.

Per caster (a world AABB):
- hidden from the light when its nearest light depth is behind the farthest occluder depth over its
  light-space rectangle by more than `margin`: everything it could shade the occluders already shade;
- else its shadow shaft is its light-space box extended along the light up to that farthest occluder
  depth plus `margin` (past it every light ray of the rectangle has met an occluder: the shadow is clamped),
  or to the level's far end where some texel sees no occluder;
- from a camera, the shaft (a light-space box) is tested against the camera's HZB (`hzb.test_aabbs` with
  the view composed with light-to-world, so the box keeps its orientation); a caster whose shaft is
  hidden or off screen shades no visible pixel.
A caster is drawn into the shadow map when it is lit and its shaft is visible.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..raytrace import rays
from . import hzb


def sun(azimuth: float, elevation: float) -> np.ndarray:
    """The world travel direction (3,) of a sun at `azimuth` (degrees from +Z toward +X) and `elevation`
    (degrees above the horizon): downward, away from it."""
    az, el = math.radians(azimuth), math.radians(elevation)
    return -np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])


#: The default lights of `bake validate --shadows`: four suns around the sky, low to high.
LIGHTS = tuple(sun(a, e) for a, e in ((30, 35), (120, 50), (210, 65), (300, 42)))


@dataclass
class Light:
    """A directional light's occluder buffer. direction: unit world travel direction (3,); to_world: light
    space -> world (4, 4); x_min, y_max: the buffer's corner (light units); texel: its side (world units);
    z_min, z_max: the level's light-depth range; pyramid: `hzb.build_pyramid` of the occluder depth."""

    direction: np.ndarray
    to_world: np.ndarray
    x_min: float
    y_max: float
    texel: float
    z_min: float
    z_max: float
    pyramid: list[np.ndarray]

    @property
    def to_light(self) -> np.ndarray:
        return np.linalg.inv(self.to_world)


def frame(direction: np.ndarray) -> np.ndarray:
    """Light space -> world (4, 4) rotation of a travel direction: z = the direction, y as near world +Y as
    it can be (world +Z for a light straight up or down)."""
    d = np.asarray(direction, np.float64)
    norm = np.linalg.norm(d)
    if not np.isfinite(norm) or norm == 0:
        raise ValueError(f"light direction must be a finite nonzero vector, got {direction}")
    d = d / norm
    hint = np.array([0.0, 0.0, 1.0]) if abs(d[1]) > 0.99 else np.array([0.0, 1.0, 0.0])
    x = np.cross(hint, d)
    x /= np.linalg.norm(x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2] = x, np.cross(d, x), d
    return m


def _corners(aabbs: np.ndarray) -> np.ndarray:
    """The 8 corners (N, 8, 3) of AABBs (N, 2, 3)."""
    aabbs = np.asarray(aabbs, np.float64).reshape(-1, 2, 3)
    bits = (np.arange(8)[:, None] >> np.arange(3)) & 1
    return np.where(bits[None].astype(bool), aabbs[:, None, 1], aabbs[:, None, 0])


def light_boxes(to_light: np.ndarray, aabbs: np.ndarray) -> np.ndarray:
    """Light-space AABBs (N, 2, 3) enclosing world AABBs (N, 2, 3)."""
    pts = _corners(aabbs) @ to_light[:3, :3].T + to_light[:3, 3]
    return np.stack([pts.min(axis=1), pts.max(axis=1)], axis=1)


def build(occluders: rays.RayScene, direction: np.ndarray, bounds: np.ndarray, resolution: int = 512) -> Light:
    """The light's occluder buffer over world `bounds` (2, 3): `resolution` texels on the longer side of
    the bounds' light-space rectangle. A texel's depth is the farthest of rays at its 4 corners and its
    centre against the occluder scene: a texel an occluder's edge crosses reads what lies past the edge,
    so a caster just beside an occluder is not taken as hidden (a texel-centre buffer hid a crate 0.5 m
    beside a building's corner whose light passed it)."""
    to_world = frame(direction)
    box = light_boxes(np.linalg.inv(to_world), np.asarray(bounds, np.float64).reshape(1, 2, 3))[0]
    extent = box[1] - box[0]
    texel = max(extent[0], extent[1], 1e-9) / resolution
    width, height = (max(1, math.ceil(extent[i] / texel)) for i in (0, 1))
    start = box[0, 2] - max(extent[2], 1.0) * 1e-3  # in front of everything in the bounds

    def depth(xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        X, Y = np.meshgrid(xs, ys)
        local = np.stack([X.ravel(), Y.ravel(), np.full(X.size, start)], axis=1)
        origins = local @ to_world[:3, :3].T + to_world[:3, 3]
        dirs = np.tile(to_world[:3, 2], (len(origins), 1))
        t, prim = occluders.engine.intersect(occluders.to_local(origins), dirs.astype(np.float32), rays.MISS)
        return np.where(prim >= 0, start + t, np.inf).reshape(len(ys), len(xs))

    corner = depth(box[0, 0] + np.arange(width + 1) * texel, box[1, 1] - np.arange(height + 1) * texel)
    centre = depth(box[0, 0] + (np.arange(width) + 0.5) * texel, box[1, 1] - (np.arange(height) + 0.5) * texel)
    farthest = np.maximum.reduce([centre, corner[:-1, :-1], corner[:-1, 1:], corner[1:, :-1], corner[1:, 1:]])
    return Light(to_world[:3, 2].copy(), to_world, float(box[0, 0]), float(box[1, 1]), float(texel),
                 float(box[0, 2]), float(box[1, 2]), hzb.build_pyramid(farthest.astype(np.float32)))


def shafts(light: Light, aabbs: np.ndarray, margin: float = 0.0, texels: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """(lit (N,) bool, shadow shafts (N, 2, 3) light-space boxes) of world AABBs (N, 2, 3) (module
    docstring). NaN boxes are lit with the level's whole depth range."""
    boxes = light_boxes(light.to_light, aabbs)
    nan = ~np.isfinite(boxes).all(axis=(1, 2))
    boxes = np.where(nan[:, None, None], 0.0, boxes)
    height, width = light.pyramid[0].shape
    s, slack = light.texel, hzb.PIXEL_SLACK
    x0 = np.clip(np.floor((boxes[:, 0, 0] - light.x_min) / s - slack), 0, width - 1).astype(np.int64)
    x1 = np.clip(np.floor((boxes[:, 1, 0] - light.x_min) / s + slack), 0, width - 1).astype(np.int64)
    y0 = np.clip(np.floor((light.y_max - boxes[:, 1, 1]) / s - slack), 0, height - 1).astype(np.int64)
    y1 = np.clip(np.floor((light.y_max - boxes[:, 0, 1]) / s + slack), 0, height - 1).astype(np.int64)
    farthest = hzb.farthest_over(light.pyramid, x0, x1, y0, y1, texels).astype(np.float64)
    near = boxes[:, 0, 2]
    lit = nan | ~(near > farthest + margin)
    far = np.where(np.isfinite(farthest), farthest + margin, light.z_max)
    out = boxes.copy()
    out[:, 1, 2] = np.maximum(far, near)
    out[nan] = [[-np.inf] * 3, [np.inf] * 3]
    return lit, out


def drawn(pyramid: list[np.ndarray], view: np.ndarray, proj: np.ndarray, near: float, light: Light,
          lit: np.ndarray, shaft: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Casters (N,) drawn into the shadow map from one camera: lit, and the shaft visible against the
    camera's occluder pyramid (view, proj, near as `hzb.test_aabbs`)."""
    return lit & hzb.test_aabbs(pyramid, view @ light.to_world, proj, shaft, near, margin=margin)


#: Surfaces a check ray is carried past, at most, looking for one that is drawn.
ROUNDS = 16


def falsely_culled(visual: rays.RayScene, face_object: np.ndarray, points: np.ndarray, direction: np.ndarray,
                   drawn: np.ndarray, reach: float) -> np.ndarray:
    """The exact check: casters (N,) whose culling changes a visible pixel. Per visible world point (P, 3),
    one ray from `reach` up the light to just before the point through the visual scene (faces owned by
    objects `face_object`): a point that something shades but no drawn caster does is lit where it should
    be dark, and the culled casters its ray meets are blamed."""
    d = np.asarray(direction, np.float64) / np.linalg.norm(direction)
    blamed = np.zeros(len(drawn), bool)
    if not len(points):
        return blamed
    # Stop short of the point's own surface: a few origin offsets (`rays.offset_step`) and the float32
    # rounding of a ray `reach` long.
    step = rays.offset_step(np.abs(visual.to_local(points)).max(axis=1)).astype(np.float64)
    left = reach - 4 * step - 1e-5 * reach
    origins = points - d * reach
    dirs = np.tile(d.astype(np.float32), (len(points), 1))
    live = np.arange(len(points))
    shaded = np.zeros(len(points), bool)  # something lies between the light and the point
    reached = np.zeros(len(points), bool)  # its ray got to the point meeting only culled casters
    met = []  # (point, culled caster) pairs along the way
    for _ in range(ROUNDS):
        t, prim = visual.engine.intersect(visual.to_local(origins[live]), dirs[live], rays.MISS)
        t = t.astype(np.float64)
        hit = (prim >= 0) & (t < left[live])
        owner = face_object[np.where(hit, prim, 0)]
        shaded[live[hit]] = True
        reached[live[~hit]] = True
        on = hit & ~drawn[owner]  # a culled caster: carried on past it; a drawn one ends the ray
        met.append((live[on], owner[on]))
        step_on = t[on] + 2 * step[live[on]]
        origins[live[on]] += d * step_on[:, None]
        left[live[on]] -= step_on
        live = live[on]
        if not len(live):
            break
    changed = shaded & reached
    for pts, owners in met:
        blamed[owners[changed[pts]]] = True
    return blamed
