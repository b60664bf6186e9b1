"""A debug picture of a character's ellipsoids over its mesh: front and side orthographic views, the mesh
ray-cast with Embree and shaded by its face normals, each ellipsoid's front surface (exact ray-ellipsoid
intersection) blended over it in its own colour, and its silhouette outlined."""
from __future__ import annotations

import math

import numpy as np

from ..formats import images
from .. import tasks
from ..files import BakeError
from .ellipsoids import Ellipsoid, character_ellipsoids


def _hit_ellipsoid(e: Ellipsoid, origins: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Distance along `direction` from each origin to the ellipsoid's front surface (inf: missed)."""
    o = (origins - e.centre) @ e.rotation / e.radii
    d = (direction @ e.rotation) / e.radii
    a, b, c = d @ d, o @ d, np.einsum("ij,ij->i", o, o) - 1.0
    disc = b * b - a * c
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    return np.where(disc >= 0, t, np.inf)


def render(obj, ellipsoids: list[Ellipsoid], size: int = 512) -> np.ndarray:
    """RGB (size, 2 * size, 3) uint8: the front view (looking down -z) beside the side view (down -x)."""
    lo, hi = obj.vertices.min(axis=0), obj.vertices.max(axis=0)
    centre, half = (lo + hi) / 2.0, 0.55 * float((hi - lo).max())
    scene = tasks.occluder_scene([obj])
    palette = np.array([[230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48],
                        [145, 30, 180], [70, 240, 240], [240, 50, 230], [210, 245, 60], [250, 190, 212],
                        [0, 128, 128], [220, 190, 255], [170, 110, 40], [128, 0, 0], [170, 255, 195],
                        [128, 128, 0]], np.float64)
    views = []
    g = (np.arange(size) + 0.5) / size * 2.0 - 1.0
    for direction, right in ((np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0])),
                             (np.array([-1.0, 0.0, 0.0]), np.array([0.0, 0.0, -1.0]))):
        up = np.cross(right, direction)
        u, v = np.meshgrid(g, -g)
        origins = centre + half * (u.ravel()[:, None] * right + v.ravel()[:, None] * up) - 4.0 * half * direction
        dirs = np.tile(direction, (len(origins), 1)).astype(np.float32)
        prim = scene.engine.intersect(scene.to_local(origins), dirs, math.inf)[1]
        shade = np.full(len(origins), 40.0)
        hit = prim >= 0
        front = scene.front[prim[hit]]
        shade[hit] = 90.0 + 140.0 * np.abs(front @ direction) / np.maximum(np.linalg.norm(front, axis=1), 1e-30)
        img = np.repeat(shade[:, None], 3, axis=1)
        for k, e in enumerate(ellipsoids):
            t_e = _hit_ellipsoid(e, origins, direction)
            over = np.isfinite(t_e)
            img[over] = 0.55 * img[over] + 0.45 * palette[k % len(palette)]
            edge = over.reshape(size, size)
            rim = edge & ~(np.roll(edge, 1, 0) & np.roll(edge, -1, 0) & np.roll(edge, 1, 1) & np.roll(edge, -1, 1))
            img[rim.ravel()] = palette[k % len(palette)]
        views.append(img.reshape(size, size, 3))
    return np.clip(np.concatenate(views, axis=1), 0, 255).astype(np.uint8)


def debug_png(level, settings_for, name: str, size: int = 512) -> tuple[bytes, list[Ellipsoid]]:
    """The picture (`render`) of object `name` of an imported level as PNG bytes, with the ellipsoids the
    character_ao stage fits to it under its settings (`settings_for(obj)`). Raises BakeError."""
    obj = next((o for o in level.objects if o.name == name), None)
    if obj is None:
        raise BakeError(f"{name}: no such object in {level.path.name}")
    if not 16 <= size <= 4096:
        raise BakeError(f"--size must be in [16, 4096], got {size}")
    s = settings_for(obj)
    ells = character_ellipsoids(obj, s.fit, s.coverage, s.min_volume, s.bones)
    return images.png_rgb_bytes(render(obj, ells, size)), ells
