"""level_volume stage: the structural meshes' occlusion on a sparse lattice of bricks (`bricks`), for the
receivers the lightmaps and structural vertex AO do not cover: props (static or moving) and characters.
Anchors: Unity's Adaptive Probe Volumes sky occlusion (L0 + L1 visibility per probe, bricks), Godot's
LightmapGI probes. Stored in the fields' 2-band encoding (`bake.fields.field`), so the runtime composes
it by the same product as the fields and the characters: self AO x level volume x props' fields x
characters. Structural objects do not read it: their own bake already holds the structural occlusion.

Which bricks: the lattice covers the structure's bounds grown by D (not below its floor). A brick farther than D from every
structural triangle reads exactly the identity and is not stored; nor is one whose every node is inside
geometry (16 probe rays, `inside_threshold`). Per node of the stored bricks: full-sphere RQMC rays
against every structural object (`moments.visibility`: the fields' estimator with this stage's D and
p); nodes inside geometry take the mean of their outside lattice neighbours, ring by ring.
A receiver's AO error, whatever its normal, is at most se(Vbar) + 2 |se(v)| (`moments.MOMENTS`).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy import ndimage

from ..ao import estimator, sampling
from ..formats import images
from ..raytrace import rays
from .. import tasks as tasks_mod
from ..files import BakeError, canonical_json, npy_bundle, read_npy_bundle
from ..scene import Level, SceneObject
from ..stage import Context, Cost, Outputs, Row, Stage, error_figures
from ..tasks import Task
from . import bricks, field as field_mod, moments

NAME = "level_volume"
#: Where the volume is written, inside OUT: <FOLDER>/<STEM>.exr and .json.
FOLDER, STEM = "volume", "level_volume"
#: The task's name (one per level).
TASK = "level"
#: Default node spacing, as a share of D: the falloff (1 - t/D)^p is resolved by 8 nodes.
SPACING_PER_D = 1.0 / 8.0


@dataclass(frozen=True)
class Settings(estimator.RaySettings):
    """level_volume parameters (pipeline.yaml `stages.level_volume`; one bake per level, so per-object
    overrides are refused).

    `receivers`: the stage runs when some object that is not structural carries one of these tags (and the
    level has structural objects); every object that is not structural reads the volume (the sidecar names
    the structural ones). Judged after: changing it re-bakes nothing. `voxel_size`: node spacing, world
    units (None: D / 8). `max_nodes`: the most distinct nodes baked; a denser lattice is widened to fit,
    with a warning. `check_points` held-out points about the stored bricks' outside nodes, random normals,
    each against hemisphere AO of `check_samples` rays.
    """

    receivers: tuple[str, ...] = ("rigid", "field", "character")
    voxel_size: float | None = None
    max_nodes: int = 1 << 20
    samples: int = 128
    distance: float = 4.0
    falloff: float = 1.0
    check_points: int = 1024
    check_samples: int = 1024

    #: Settings that decide whether the stage runs, not what it bakes: not in the cache key.
    JUDGED_AFTER = ("receivers",)

    def __post_init__(self):
        super().__post_init__()
        if not 0 < self.distance < math.inf:
            raise ValueError(f"'distance' must be finite and > 0 (the volume covers the structure grown by D), "
                             f"got {self.distance}")
        if self.voxel_size is not None and not 0 < self.voxel_size < math.inf:
            raise ValueError(f"'voxel_size' must be a finite number > 0 or null, got {self.voxel_size}")
        if not bricks.NODES ** 3 <= self.max_nodes <= 1 << 26:
            raise ValueError(f"'max_nodes' must be in [{bricks.NODES ** 3}, {1 << 26}], got {self.max_nodes}")
        if not 0 <= self.check_points <= 1 << 16 or not 1 <= self.check_samples <= estimator.MAX_SAMPLES:
            raise ValueError(f"'check_points' must be in [0, 65536] and 'check_samples' in "
                             f"[1, {estimator.MAX_SAMPLES}]")


@dataclass
class Result(Cost):
    """The level volume: its layout, A per stored brick's nodes (b, NODES, NODES, NODES, 4) float32 and
    whether each is valid (outside geometry, (b, NODES, NODES, NODES)), bricks near structure before the inside test (`candidates`), and per distinct lattice node (ascending ids):
    the AO error bound, the rays that counted, whether it is inside geometry; check: the volume against
    hemisphere AO at held-out points (`check_error`)."""

    layout: bricks.Layout
    values: np.ndarray
    valid: np.ndarray
    candidates: int
    se: np.ndarray
    samples: np.ndarray
    inside: np.ndarray
    check: dict = field(default_factory=dict)

    def row(self) -> Row:
        """Bricks stored (of those near structure), distinct nodes, node spacing, nodes inside geometry,
        rays per node that counted, runtime memory (half RGBA bricks + 32-bit brick grid), mean Vbar, the
        held-out error per place (`places`); the AO error bound per node (noise) and the volume against
        traced AO at held-out points (representation)."""
        return Row({"bricks": len(self.layout.ids), "candidate_bricks": self.candidates, "nodes": len(self.se),
                    "voxel_size": self.layout.spacing, "inside_nodes": int(np.count_nonzero(self.inside)),
                    "samples": float(self.samples.mean()) if self.samples.size else 0.0,
                    "memory_bytes": bricks.memory_bytes(self.layout),
                    "mean_visibility": float(self.values[..., 3].mean()) if self.values.size else 1.0,
                    "held_out": self.check.get("places", {})},
                   noise=self.se, representation={k: v for k, v in self.check.items() if k != "places"})


def tasks(level: Level, settings_for: Callable[[SceneObject], Settings]) -> list[Task]:
    """One task for the level when it has structural objects and objects carrying a `receivers` tag that
    are not structural: the structural objects are its objects and its occluders. One bake per level, so
    per-object `extras.bake.level_volume` is refused (BakeError naming the object)."""
    structural = [o for o in level.objects if "structural" in o.tags]
    if not structural:
        return []
    own = next((o for o in level.objects if NAME in o.settings), None)
    if own is not None:
        raise BakeError(f"{own.name}: extras.bake.{NAME}: the level volume is one bake per level; set it in the "
                        f"pipeline file's stages.{NAME}")
    s = settings_for(structural[0])
    if not any(o.tags & set(s.receivers) and "structural" not in o.tags for o in level.objects):
        return []
    return [Task(NAME, STAGE.version(s), TASK, structural, s, structural, True)]


def idle(settings: Settings) -> str:
    """Why the stage has nothing to do."""
    return (f"no structural objects, or none tagged {', '.join(settings.receivers)} to receive their occlusion"
            if settings.receivers else "receivers: [] (off)")


#: Most bricks in the lattice's bounding grid (a byte each while the stored ones are chosen): a lattice
#: denser than that is widened first.
MAX_GRID_BRICKS = 1 << 24


def _surface_points(objects: list[SceneObject], step: float) -> np.ndarray:
    """Points (p, 3) on every triangle of `objects` such that each point of a triangle lies within `step`
    of one: its barycentric lattice of n = ceil(longest edge / step) steps a side (its vertices alone for
    most), so a sub-triangle's edges are at most `step`."""
    out = []
    for o in objects:
        tri = o.vertices[o.faces]
        edge = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1, initial=0.0)
        n = np.maximum(1, np.ceil(edge / step)).astype(np.int64)
        for k in np.unique(n):
            i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1), indexing="ij")
            keep = i + j <= k
            w = np.stack([i[keep], j[keep]], axis=1) / k
            t = tri[n == k]
            out.append((t[:, None, 0] + w[None, :, :1] * (t[:, None, 1] - t[:, None, 0])
                        + w[None, :, 1:] * (t[:, None, 2] - t[:, None, 0])).reshape(-1, 3))
    return np.concatenate(out) if out else np.zeros((0, 3))


def _near(objects: list[SceneObject], lo: np.ndarray, spacing: float, dims: np.ndarray, d: float) -> np.ndarray:
    """Bricks (bool, z, y, x) within D of some triangle of `objects`: the bricks holding its surface points
    (`_surface_points`, one brick apart at most), dilated by a ball of the bricks whose boxes come within
    D + that step of them (Euclidean gap between brick boxes): conservative."""
    size = bricks.BRICK * spacing
    pts = _surface_points(objects, size)
    ijk = np.clip(np.floor((pts - lo) / size).astype(np.int64), 0, dims - 1)
    touched = np.zeros(tuple(dims[::-1]), bool)
    touched[ijk[:, 2], ijk[:, 1], ijk[:, 0]] = True
    reach = d + size
    r = math.ceil(reach / size)
    gap = np.maximum(np.abs(np.arange(-r - 1, r + 2)) - 1, 0) * size
    ball = gap[:, None, None] ** 2 + gap[None, :, None] ** 2 + gap[None, None, :] ** 2 < reach * reach
    return ndimage.binary_dilation(touched, ball)


def _grid(bmin: np.ndarray, bmax: np.ndarray, spacing: float, d: float) -> tuple[np.ndarray, np.ndarray]:
    """The lattice's node (0, 0, 0) and brick dims: the structure's bounds grown by a whole number of
    spacings >= D, but not below its lowest point (glTF's +Y is up: receivers stand on the level, not under
    it), so its lowest faces (a floor) lie on the bottom layer of nodes."""
    pad = math.ceil(d / spacing * (1 - 1e-9)) * spacing
    lo = bmin - pad * np.array([1.0, 0.0, 1.0])
    dims = np.maximum(1, np.ceil((bmax + pad - lo) / (spacing * bricks.BRICK) * (1 - 1e-9)).astype(np.int64))
    return lo, dims


def layout(objects: list[SceneObject], s: Settings, scene: rays.RayScene, jobs: int = 1,
           progress: Callable[[int], None] | None = None
           ) -> tuple[bricks.Layout, int, np.ndarray, np.ndarray, np.ndarray, list[str], int]:
    """The stored bricks over `objects` (structural, world) (module docstring): (layout, bricks near
    structure, the stored bricks' distinct lattice node ids (ascending), each brick node's position in
    them (b, NODES^3), whether each is inside geometry, warnings, probe rays cast). A brick is stored when one of its nodes is outside geometry, so
    an open sliver against a wall keeps its brick. The spacing is widened (with a warning) until the
    near bricks' distinct nodes fit `max_nodes`."""
    verts = np.concatenate([o.vertices for o in objects])
    bmin, bmax = verts.min(axis=0), verts.max(axis=0)
    asked = s.voxel_size if s.voxel_size is not None else s.distance * SPACING_PER_D
    spacing = asked
    while True:
        lo, dims = _grid(bmin, bmax, spacing, s.distance)
        if math.prod(dims.tolist()) > MAX_GRID_BRICKS:
            spacing *= (math.prod(dims.tolist()) / MAX_GRID_BRICKS) ** (1 / 3) * 1.01
            continue
        near = _near(objects, lo, spacing, dims, s.distance)
        z, y, x = np.nonzero(near)
        candidates = bricks.Layout(lo, float(spacing), tuple(int(v) for v in dims),
                                   np.sort(x + dims[0] * (y + dims[1] * z)))
        node_ids, inverse = np.unique(candidates.nodes(), return_inverse=True)
        if len(node_ids) <= s.max_nodes:
            break
        spacing *= (len(node_ids) / s.max_nodes) ** (1 / 3) * 1.01
    warnings = [] if spacing <= asked * (1 + 1e-9) else [
        f"level volume: node spacing raised from {asked:.4g} to {spacing:.4g} to fit max_nodes {s.max_nodes}"]
    inside, cast = moments.inside_points(scene, candidates.positions(node_ids), s.inside_threshold, jobs, progress)
    keep = ~inside[inverse.reshape(len(candidates.ids), -1)].all(axis=1) if len(candidates.ids) else \
        np.zeros(0, bool)
    kept = bricks.Layout(lo, float(spacing), candidates.dims, candidates.ids[keep])
    ids, kept_inverse = np.unique(kept.nodes(), return_inverse=True)
    return (kept, len(candidates.ids), ids, kept_inverse.reshape(len(kept.ids), -1),
            inside[np.searchsorted(node_ids, ids)], warnings, cast)


def _lattice_edges(ids: np.ndarray, node_dims: np.ndarray) -> np.ndarray:
    """Pairs of positions (e, 2) in the sorted lattice node ids `ids` that are neighbours along an axis."""
    nx, ny, _ = node_dims
    ijk = np.stack([ids % nx, ids // nx % ny, ids // (nx * ny)], axis=1)
    pairs = []
    for axis, stride in enumerate((1, nx, nx * ny)):
        ok = ijk[:, axis] < node_dims[axis] - 1
        pos = np.searchsorted(ids, ids[ok] + stride)
        pos = np.minimum(pos, len(ids) - 1)
        hit = ids[pos] == ids[ok] + stride
        pairs.append(np.stack([np.flatnonzero(ok)[hit], pos[hit]], axis=1))
    return np.concatenate(pairs) if pairs else np.zeros((0, 2), np.int64)


def bake(task: Task, jobs: int = 1, progress: Callable[[int], None] | None = None,
         scene: rays.RayScene | None = None) -> Result:
    """Lay out the bricks, trace their distinct nodes, fill inside nodes, check at held-out points."""
    start = time.perf_counter()
    s = task.settings
    scene = scene or tasks_mod.occluder_scene(task.scene_objects)
    lay, candidates, ids, inverse, inside, warnings, probe_rays = layout(task.scene_objects, s, scene, jobs, progress)
    vis = moments.visibility(scene, lay.positions(ids), s, sampling.object_key(s.seed, NAME), jobs, progress,
                             inside=inside)
    filled, _ = tasks_mod.fill_from_neighbours(np.c_[vis.values, vis.se], ~vis.inside,
                                               _lattice_edges(ids, lay.node_dims))
    n = bricks.NODES
    values = filled[:, :4].astype(np.float32)[inverse.reshape(-1)].reshape(len(lay.ids), n, n, n, 4)
    valid = ~vis.inside[inverse.reshape(-1)].reshape(len(lay.ids), n, n, n)
    # The check reads what a runtime reads: the values rounded to half, as stored.
    volume = bricks.Volume(lay, values.astype(np.float16).astype(np.float32), valid, s.distance, s.falloff)
    check, check_rays = check_error(volume, scene, lay.positions(ids[~inside]), s)
    return Result(lay, values, valid, candidates, filled[:, 4].astype(np.float32), vis.samples.astype(np.int32),
                  vis.inside, check, warnings=warnings, rays=probe_rays + vis.rays + check_rays,
                  seconds=time.perf_counter() - start)


def check_error(volume: bricks.Volume, scene: rays.RayScene, open_nodes: np.ndarray, s: Settings
                ) -> tuple[dict, int]:
    """The volume's error where receivers read it: at up to `check_points` held-out points, each uniform in
    a cube of one spacing about an outside node chosen at random (`open_nodes` (c, 3), world), with a
    random unit normal, the sampled volume's AO against hemisphere AO there (`estimator.estimate`, same D,
    p, inside test and replicates, `check_samples` rays; points it finds inside geometry are left out).
    2-band representation, interpolation, half storage and sampling error together. Returns
    (`error_figures` with `places`: the RMS and points per place a point stands, `places`; rays cast)."""
    count = min(s.check_points, len(open_nodes))
    if not count:
        return {**error_figures(np.zeros(0), np.zeros(0)), "places": {}}, 0
    rng = np.random.default_rng(s.seed)
    pick = np.sort(rng.choice(len(open_nodes), count, replace=False))
    points = open_nodes[pick] + (rng.random((count, 3)) - 0.5) * volume.layout.spacing
    normals = rng.normal(size=(count, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    truth = estimator.estimate(scene, points, normals, sampling.object_key(s.seed, NAME + "\0check"),
                               estimator.RaySettings(samples=s.check_samples, distance=s.distance,
                                                     falloff=s.falloff, seed=s.seed, replicates=s.replicates,
                                                     inside_threshold=s.inside_threshold))
    ok = ~truth.inside
    diff = field_mod.evaluate(bricks.sample(volume, points[ok]), normals[ok]) - truth.ao[ok]
    place, place_rays = places(scene, points[ok], volume.layout.spacing, s.distance)
    by_place = {}
    for name in PLACES:
        figures = error_figures(diff[place == name], truth.se[ok][place == name])
        by_place.update({f"{name}_rms": figures["rms"], f"{name}_points": figures["points"]})
    return {**error_figures(diff, truth.se[ok]), "places": by_place}, truth.rays + place_rays


#: Where a held-out point stands (`places`).
PLACES = ("near_walls", "covered", "open")
#: The axis directions the places are told by.
_AXES = np.concatenate([np.eye(3), -np.eye(3)]).astype(np.float32)


def places(scene: rays.RayScene, points: np.ndarray, spacing: float, distance: float) -> tuple[np.ndarray, int]:
    """Per world point (n, 3), where it stands: "near_walls" when structure lies within 2 node spacings along
    one of the six axes (a cell of its may straddle a wall: where leaks show), else "covered" when the ray
    up (+Y) meets structure within D (under a roof or an arcade, inside a room), else "open"; and the rays
    cast."""
    org = np.repeat(scene.to_local(points).astype(np.float32), len(_AXES), axis=0)
    t = rays.first_hit(scene, org, np.tile(_AXES, (len(points), 1)), np.inf).reshape(len(points), len(_AXES))
    near = t.min(axis=1, initial=np.inf) <= 2 * spacing
    covered = t[:, 1] <= distance
    return np.where(near, PLACES[0], np.where(covered, PLACES[1], PLACES[2])), t.size


def estimate_rays(task: Task) -> int:
    """About the rays the bake casts: its structure's near bricks' nodes (before the inside test) times
    rays per node and probe."""
    s = task.settings
    objects = task.scene_objects
    verts = np.concatenate([o.vertices for o in objects])
    spacing = s.voxel_size if s.voxel_size is not None else s.distance * SPACING_PER_D
    extent = verts.max(axis=0) - verts.min(axis=0) + 2 * s.distance
    nodes = min(s.max_nodes, int(np.prod(np.ceil(extent / spacing) + 1)))
    return nodes * (s.replicates * s.net_size + estimator.INSIDE_RAYS)


def bake_tasks(tasks: list[Task], jobs: int = 1, progress: Callable[[int], None] | None = None) -> list[Result]:
    """Bake the level's task with every thread."""
    return [bake(t, jobs, progress) for t in tasks]


def result_bytes(result: Result) -> bytes:
    """A result as cache bytes (`files.npy_bundle`: layout, check and warnings as JSON, then the arrays)."""
    lay = result.layout
    return npy_bundle({"origin": lay.lo.tolist(), "spacing": lay.spacing, "dims": list(lay.dims),
                       "candidates": result.candidates, "check": result.check, "warnings": result.warnings},
                      [lay.ids, result.values, result.valid, result.se, result.samples, result.inside])


def load_result(task: Task, data: bytes) -> Result:
    """A cached result of `task` (0 rays and 0 s this run), from `result_bytes` output."""
    meta, (ids, values, valid, se, samples, inside) = read_npy_bundle(data, 6, "cached level volume")
    if len(values) != len(ids) or valid.shape != values.shape[:-1]:
        raise BakeError("cached level volume does not match its bricks; delete OUT/cache and re-bake")
    lay = bricks.Layout(np.array(meta["origin"]), float(meta["spacing"]), tuple(meta["dims"]), ids)
    return Result(lay, values, valid, meta["candidates"], se, samples, inside, meta["check"], warnings=meta["warnings"],
                  cached=True)


def outputs(rows: list[tuple[Task, Result]], context: Context) -> Outputs:
    """OUT/volume/level_volume.exr (half RGBA brick atlas, `bricks.to_atlas`) and its JSON sidecar."""
    out: dict[str, bytes] = {}
    for task, r in rows:
        lay, s = r.layout, task.settings
        columns, rows_ = bricks.atlas_shape(len(lay.ids))
        out[f"{FOLDER}/{STEM}.exr"] = images.exr_bytes(bricks.atlas_channels(r.values, r.valid),
                                                       context.exr_attributes(s))
        out[f"{FOLDER}/{STEM}.json"] = canonical_json({
            "texture": f"{STEM}.exr", "encoding": field_mod.ENCODING.replace("(object frame)", "(world frame)"),
            "origin": lay.lo.tolist(), "spacing": lay.spacing, "brick_cells": bricks.BRICK,
            "brick_nodes": bricks.NODES, "brick_dims": list(lay.dims), "bricks": lay.ids.tolist(),
            "grid": "node (i, j, k) at origin + spacing (i, j, k); brick (x, y, z) holds nodes x brick_cells .. "
                    "(x + 1) brick_cells (and so on), its faces repeated in its neighbours; bricks: the stored "
                    "bricks' ids x + brick_dims[0] (y + brick_dims[1] z), ascending; a point in no stored brick "
                    "reads the identity (0, 0, 0, 1)",
            "atlas": {"columns": columns, "rows": rows_, "width": columns * bricks.NODES ** 2,
                      "height": rows_ * bricks.NODES,
                      "order": "brick k is the tile at column k % columns, row k // columns, row 0 at the top; in "
                               "a tile, slice z is the brick_nodes-wide strip z from the left, in it column = x "
                               "node, row = y node",
                      "channels": "R, G, B, A: the encoding; V: 1 where the node is valid, 0 inside geometry "
                                  "(drop its trilinear weight and renormalise; a cell with no valid node reads "
                                  "the plain trilinear)"},
            "bounds_world": [lay.lo.tolist(), (lay.lo + np.array(lay.dims) * bricks.BRICK * lay.spacing).tolist()],
            "structural": sorted(o.name for o in task.objects),
            "distance": s.distance, "falloff": s.falloff, "samples": s.samples,
            "memory_bytes": bricks.memory_bytes(lay),
        })
    return Outputs(out)


STAGE = Stage(NAME, __name__, Settings, tasks, bake_tasks, estimate_rays, result_bytes, load_result, outputs,
              idle=idle, folder=FOLDER, patterns=("*.exr", "*.json"), counts=("bricks", "nodes"))
