"""Lightmap charts: xatlas segments an object into charts and packs them into the object's own texel rectangle.

Each object gets its own rectangle (its charts packed by xatlas at the object's texel density, plus a
margin of `padding` texels on every side); `bake.lightmaps.pages` then packs the rectangles of all receiver
objects into shared pages. An object whose charts do not fit one rectangle of `max_resolution` at the
density asked (a big building, tens of thousands of small charts each with its padding) has the charts
xatlas cut shelf-packed into pieces of that size, stacked into one tall rectangle of `pieces` equal pieces
that go onto pages one by one: the density asked is kept. A rectangle depends only on its object's geometry and settings, so an unchanged
object keeps its baked texels when other objects change (the cache stays valid), and moving a rectangle by
whole texels on a page leaves every texel value exact.
"""
from __future__ import annotations

import math
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import xatlas

from ..geometry import face_areas
from ..scene import SceneObject

@dataclass
class Layout:
    """An object's lightmap layout in its own texel rectangle (texel units: x right, y down, texel (i, j)
    covers [i, i + 1) x [j, j + 1)).

    vmap: (k,) object vertex of each lightmap vertex (xatlas splits vertices along chart seams);
    faces: (m, 3) lightmap vertices of each object face, in the object's face order; uv: (k, 2) float64;
    chart: (m,) chart of each face (-1: xatlas left it out); density: texels per world unit used;
    from_input_uvs: whether the charts are the input's TEXCOORD_1 islands (`use_existing_uvs`).
    """

    vmap: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    chart: np.ndarray
    width: int
    height: int
    density: float
    from_input_uvs: bool = False
    pieces: int = 1

    @property
    def piece_height(self) -> int:
        """Rows of one piece of the rectangle."""
        return self.height // self.pieces


#: Linux's per-thread states: xatlas's worker threads are found and watched there.
_TASKS = Path("/proc/self/task")
#: Held while an atlas starts its worker threads, so the threads that appear are that atlas's own.
_STARTING = threading.Lock()
#: Longest wait for an atlas's workers to sleep before it is destroyed anyway (seconds).
_SETTLE_S = 5.0


def _threads() -> set[str]:
    """Ids of this process's threads (empty where /proc is not there)."""
    try:
        return set(os.listdir(_TASKS))
    except OSError:
        return set()


def _settle(workers: set[str]) -> None:
    """Return once every thread in `workers` sleeps (state S) or is gone, or after _SETTLE_S.

    xatlas's TaskScheduler destructor sets its workers' wake-up flag and notifies without taking their
    mutex (jpcy/xatlas, source/xatlas/xatlas.cpp, ~TaskScheduler and workerThread): a worker between its
    wait predicate and the wait misses it, and the join never returns, holding the GIL. A worker asleep in
    its wait is woken by that notify, so an atlas is destroyed only when its workers sleep."""
    deadline, pause = time.monotonic() + _SETTLE_S, 1e-5
    for tid in workers:
        while time.monotonic() < deadline:
            try:
                state = (_TASKS / tid / "stat").read_text().rsplit(")", 1)[1].split()[0]
            except (OSError, IndexError):
                break  # the thread is gone
            if state == "S":
                break
            time.sleep(pause)
            pause = min(2 * pause, 1e-3)


def _xatlas(obj: SceneObject, density: float, padding: int, uvs: np.ndarray | None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, int]:
    """Charts of `obj` packed at `density` texels per world unit by xatlas; with `uvs` (n, 2), the charts
    are their islands (xatlas `use_input_mesh_uvs`), scaled to the density and repacked. Returns xatlas's
    (vertex map, faces, uv in [0, 1], each vertex's chart, width, height); the atlas is destroyed here."""
    centre = (obj.vertices.min(axis=0) + obj.vertices.max(axis=0)) / 2
    with _STARTING:
        before = _threads()
        atlas = xatlas.Atlas()
        workers = _threads() - before
    try:
        # Positions in texel units, relative to the object's centre: float32 keeps its precision far from
        # the origin, and xatlas packs at 1 texel per unit.
        atlas.add_mesh(((obj.vertices - centre) * density).astype(np.float32), obj.faces.astype(np.uint32),
                       obj.normals.astype(np.float32), None if uvs is None else uvs.astype(np.float32))
        options = xatlas.ChartOptions()
        options.use_input_mesh_uvs = uvs is not None
        pack = xatlas.PackOptions()
        pack.texels_per_unit = 1.0
        pack.padding = padding
        pack.bilinear = True  # a texel of space around every chart, for bilinear taps and dilation
        atlas.generate(options, pack)
        vmap, faces, uv = atlas.get_mesh(0)
        _, charts = atlas.get_mesh_vertex_assignment(0)
        result = vmap, faces, uv, charts, int(atlas.width), int(atlas.height)
    finally:
        _settle(workers)
        del atlas
    return result


def surface_area(obj: SceneObject) -> float:
    """World surface area of the object's faces (world units squared)."""
    return float(face_areas(obj.vertices, obj.faces).sum())


def layout(obj: SceneObject, texels_per_unit: float, max_resolution: int, padding: int,
           use_existing_uvs: bool = False, max_texels: int | None = None) -> tuple[Layout, list[str]]:
    """Chart and pack `obj` at `texels_per_unit`, the density asked: a rectangle wider or taller than
    `max_resolution` texels (margins included) is split over as many pieces of `max_resolution` as its
    charts need (module docstring). The density is lowered only when the object's surface at it exceeds
    `max_texels` (None: no budget), or when one chart alone is larger than a piece, each with a warning
    giving the density used. With `use_existing_uvs`, the input's TEXCOORD_1 islands are the charts when it
    has a usable set (every primitive, finite); else xatlas cuts charts, with a warning. Returns the layout
    and the warnings."""
    warnings = []
    uvs = obj.uv1 if use_existing_uvs else None
    if use_existing_uvs and (uvs is None or not np.isfinite(uvs).all()):
        warnings.append(f"{obj.name}: use_existing_uvs: no usable TEXCOORD_1 (missing on a primitive, not "
                        f"a VEC2 per vertex, or not finite): charts generated")
        uvs = None
    density = float(texels_per_unit)
    area = surface_area(obj)
    if max_texels is not None and area * density ** 2 > max_texels:
        density = math.sqrt(max_texels / area)
        warnings.append(f"{obj.name}: lightmap at {texels_per_unit:g} texels/unit would take "
                        f"{area * texels_per_unit ** 2:.4g} texels, over max_texels {max_texels}: density lowered "
                        f"to {density:.4g} texels/unit")
    vmap, faces, uv, charts, width, height = _xatlas(obj, density, padding, uvs)
    uv = uv.astype(np.float64) * [width, height]
    chart = charts.astype(np.int64)[faces[:, 0]]
    chart[chart == np.iinfo(np.uint32).max] = -1  # xatlas's "no chart"
    w, h, pieces = width + 2 * padding, height + 2 * padding, 1
    if max(w, h) <= max_resolution:
        uv += padding
    else:
        uv, scale, pieces = _pieces(uv, charts.astype(np.int64), 1.0, padding, max_resolution)
        w, h = max_resolution, pieces * max_resolution
        if scale < 1.0:
            density *= scale
            warnings.append(f"{obj.name}: a chart of its lightmap at {texels_per_unit:g} texels/unit would exceed "
                            f"max_resolution {max_resolution}: density lowered to {density:.4g} texels/unit")
    return Layout(vmap.astype(np.int64), faces.astype(np.int64), uv, chart, int(w), int(h), density,
                  uvs is not None, pieces), warnings


def _pieces(uv: np.ndarray, vertex_chart: np.ndarray, scale: float, padding: int, side: int
            ) -> tuple[np.ndarray, float, int]:
    """xatlas's charts (lightmap vertex UVs (k, 2) in texels, each vertex's chart, no chart = 2^32 - 1)
    scaled by `scale` and shelf-packed into square pieces of `side` texels stacked in y, each chart in a box
    of its covered texels plus `padding` on every side. Packing the charts xatlas already cut, rather than
    asking xatlas for several atlases (which charts the mesh again and packs 3x slower: monastery 8.7 s
    against 0.1 s), costs nothing in space for the many small charts that need pieces. The scale is
    lowered if a chart's box would not fit a piece. Returns the UVs, the scale used and the pieces."""
    has = vertex_chart != np.iinfo(np.uint32).max
    ids, of = np.unique(vertex_chart[has], return_inverse=True)
    lo = np.full((len(ids), 2), np.inf)
    hi = np.full((len(ids), 2), -np.inf)
    np.minimum.at(lo, of, uv[has])
    np.maximum.at(hi, of, uv[has])
    extent = hi - lo
    # A box's side is at most `side`: ceil(extent * scale) + 2 padding <= side.
    scale = min(scale, (side - 2 * padding - 1) / max(extent.max(initial=0.0), 1e-12))
    cover = np.maximum(np.ceil(extent * scale), 1.0)  # texels a chart centred in them covers
    box = (cover + 2 * padding).astype(np.int64)
    corner = _shelves(box, side)
    # Each chart centred in its covered texels, `padding` in from its box's corner.
    start = corner + padding + (cover - extent * scale) / 2
    out = np.zeros_like(uv)
    out[has] = (uv[has] - lo[of]) * scale + start[of]
    return out, scale, int(corner[:, 1].max(initial=0)) // side + 1


def _shelves(box: np.ndarray, side: int) -> np.ndarray:
    """Corners (n, 2) (x, y; y over stacked pieces of side x side) of boxes (n, 2) of at most `side`, put
    on shelves: tallest first, left to right, a new shelf when a row is full, a new piece when a shelf
    would cross the piece's bottom (a loop over charts, not texels: 30k charts in 0.05 s)."""
    order = np.lexsort((np.arange(len(box)), -box[:, 0], -box[:, 1]))
    corner = np.zeros_like(box)
    x = y = shelf = 0
    for i in order.tolist():
        bw, bh = int(box[i, 0]), int(box[i, 1])
        if x + bw > side:  # next shelf
            x, y, shelf = 0, y + shelf, 0
        if y % side + bh > side:  # next piece
            x, y, shelf = 0, (y // side + 1) * side, 0
        corner[i] = x, y
        x += bw
        shelf = max(shelf, bh)
    return corner
