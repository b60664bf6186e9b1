"""ao_fields stage: a directional AO volume per `field` object (Hill 2010: "average + directional visibility,
like second order SH"), so a moving table still darkens the floor under it.

Per node of the object's grid (`grid`): the full-sphere visibility moments against the object alone
(`moments.visibility`; docs/ARCHITECTURE.md, "The AO quantity"). Boundary nodes are the identity by
construction (`grid`) and cast no rays. A node whose probe rays mostly hit closed back faces is inside the
object: it takes the mean of its outside 6-neighbours, ring by ring inward (extrapolation from outside, so
a receiver beside the object is not darkened by the inside, which nobody sees).

Which props get a field: those tagged `field` always; rigid props tagged neither `field` nor `no_field`
when they measurably darken their surroundings (`darkening`: the most its field would darken a receiver
one voxel from its bounds, against `threshold`), so a level nobody tagged has contact shadows under its
props and a pebble costs nothing. The report row says which (`field`: tagged, measured or none).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..ao import estimator, sampling
from ..formats import images
from ..raytrace import rays
from .. import tasks as tasks_mod
from ..files import BakeError, canonical_json, file_stems, npy_bundle, read_npy_bundle, sha256_bytes
from ..geometry import affine
from ..scene import Level, SceneObject
from ..stage import Context, Cost, Outputs, Row, Stage, error_figures
from ..tasks import Task
from . import field as field_mod, grid as grid_mod, moments

NAME = "ao_fields"
#: Where the fields are written, inside OUT.
FOLDER = "fields"
#: Node flags in a result.
BOUNDARY, INSIDE = 1, 2
#: Largest nodes per axis: 512^3 RGBA half is 1 GiB.
MAX_NODES = 512
#: Occluded nodes (at most) where the 2-band representation is checked against hemisphere AO, per field.
CHECK_NODES = 128
#: The normals it is checked for: the six axis directions (world).
CHECK_NORMALS = np.concatenate([np.eye(3), -np.eye(3)])


@dataclass(frozen=True)
class Settings(estimator.RaySettings):
    """ao_fields parameters (pipeline.yaml `stages.ao_fields`, or `extras.bake.ao_fields` per object).

    `distance` is the field's reach D (world units, finite): the box is the object's bounds grown by D.
    `receivers`: tags whose props always get a field; `measure`: tags whose props (not `no_field`, not
    skinned, not structural or characters) get one when their `darkening` reaches `threshold`.
    `inside_threshold`: a node whose 16 probe rays hit closed back faces more often than this is inside
    the object and is filled from its outside neighbours (None: no test, every node is traced). A node on
    the object's surface (aligned sizes put whole faces of nodes there) is a receiver, not inside: under
    the contact rule its rays into the object meet it at t = 0 and the others leave it, so a face node
    reads Vbar = 1/2, an edge node 3/4, and the contact shadow at a prop's foot does not depend on where
    the grid lands.
    """

    receivers: tuple[str, ...] = ("field",)
    measure: tuple[str, ...] = ("rigid",)  # tags of the props whose field is decided by `darkening`
    threshold: float = 0.05  # the darkening (AO) at one voxel from a measured prop that earns it a field
    voxel_size: float = 0.25  # largest node spacing, world units
    resolution: int | None = None  # nodes along the box's longest side instead (None: voxel_size)
    max_resolution: int = 64  # most nodes per axis; a bigger box gets wider voxels, with a warning
    distance: float = 1.0
    inside_threshold: float | None = 0.1

    def __post_init__(self):
        super().__post_init__()
        if not 0 < self.distance < math.inf:
            raise ValueError(f"'distance' must be finite and > 0 (a field's box is its object grown by D), "
                             f"got {self.distance}")
        if not 0 < self.voxel_size < math.inf:
            raise ValueError(f"'voxel_size' must be a finite number > 0, got {self.voxel_size}")
        if not 2 <= self.max_resolution <= MAX_NODES:
            raise ValueError(f"'max_resolution' must be in [2, {MAX_NODES}], got {self.max_resolution}")
        if not 0 <= self.threshold <= 1:
            raise ValueError(f"'threshold' must be in [0, 1] (a darkening of AO), got {self.threshold}")
        if self.resolution is not None and not 2 <= self.resolution <= self.max_resolution:
            raise ValueError(f"'resolution' must be in [2, max_resolution = {self.max_resolution}] or null, "
                             f"got {self.resolution}")


#: Why a prop has a field, or has none (`Result.decision`).
TAGGED, MEASURED, NONE = "tagged", "measured", "none"
#: Tags that keep a prop from a measured field (structure and characters have their own AO terms).
NOT_MEASURED = frozenset({"structural", "character", "no_field"})
#: Probe points along each side of each face of a measured prop's grown bounds (`darkening`).
PROBE_SIDE = 7


@dataclass
class Result(Cost):
    """One field: grid (object space; None when a measured prop got none), the world voxel size used, A per
    node (count, 4) float32 in storage order (x fastest), flags per node (BOUNDARY, INSIDE); per interior
    (non-boundary) node, ids ascending in `interior`: the AO error bound (an inside node's is its
    neighbours') and the rays that counted; check: the field's error against hemisphere AO measured beside
    some nodes (`check_error`); decision (TAGGED, MEASURED or NONE) and the measured `darkening` (None when
    tagged); warnings: clamped or under-resolved grids."""

    grid: grid_mod.Grid | None
    voxel: float
    values: np.ndarray
    flags: np.ndarray
    interior: np.ndarray
    se: np.ndarray
    samples: np.ndarray
    check: dict = field(default_factory=dict)
    decision: str = TAGGED
    darkening: float | None = None

    def row(self) -> Row:
        """Per prop: whether it got a field and why (`field`, `darkening`); per field: dims, nodes, world
        voxel size, nodes inside the object, rays per node that counted, and the mean visibility Vbar over
        all nodes; the AO error bound per interior node (noise) and the sampled field against hemisphere AO
        (representation, `check_error`)."""
        why = {"field": self.decision, "darkening": self.darkening}
        if self.grid is None:
            return Row({**why, "dims": [], "nodes": 0, "voxel_size": self.voxel, "inside_nodes": 0})
        return Row({**why, "dims": list(self.grid.dims), "nodes": self.grid.count, "voxel_size": self.voxel,
                    "inside_nodes": int(np.count_nonzero(self.flags & INSIDE)),
                    "samples": float(self.samples.mean()) if self.samples.size else 0.0,
                    "mean_visibility": float(self.values[:, 3].mean())}, noise=self.se, representation=self.check)


def _local(obj: SceneObject) -> np.ndarray:
    """The object's vertices in its own frame."""
    return (obj.vertices - obj.translation) @ np.linalg.inv(obj.linear).T


def object_grid(obj: SceneObject, s: Settings) -> tuple[grid_mod.Grid, float]:
    """The grid of `obj` under settings `s` (`grid.make_grid`)."""
    # `resolution`, when given, decides the spacing instead of voxel_size (its documented meaning).
    voxel = None if s.resolution is not None else s.voxel_size
    return grid_mod.make_grid(_local(obj), obj.linear, s.distance, voxel, s.resolution, s.max_resolution)


def measured(obj: SceneObject, s: Settings) -> bool:
    """Whether `obj`'s field is decided by measurement: it carries a `measure` tag, no `receivers` tag, none
    of NOT_MEASURED, and is not skinned (a field baked at one pose would not follow it)."""
    return bool(obj.tags & set(s.measure)) and not obj.tags & (set(s.receivers) | NOT_MEASURED) and not obj.skinned


def tasks(level: Level, settings_for: Callable[[SceneObject], Settings]) -> list[Task]:
    """One task per field object (tagged, then measured), instances of one mesh with the same shape sharing
    it (`bake.tasks.group`); the occluder is always the object alone, even when it is also structural; the
    first instance's linear part, and whether it is measured, are part of the cache key (its translation
    is not: `Task.subject`)."""
    out = tasks_mod.group(level, settings_for, NAME, STAGE.version) + \
        tasks_mod.group(level, settings_for, NAME, STAGE.version, measured)
    for t in out:
        t.occluders, t.structural = [t.objects[0]], False
        # The result is in the object's frame, baked at the origin (`Task.subject`): equal shapes under
        # another linear part are another field, a move is the same one.
        t.key_extra = sha256_bytes(t.objects[0].linear.tobytes() + bytes([measured(t.objects[0], t.settings)]))
    return out


def darkening(scene: rays.RayScene, obj: SceneObject, s: Settings, voxel: float, key: np.uint64,
              jobs: int = 1) -> tuple[float, int]:
    """The most a field of `obj` would darken a receiver one voxel from its bounds (a field's nodes come no
    closer): over points on its world bounds grown by `voxel` (PROBE_SIDE^2 on each face), the 2-band AO
    of the worst normal, 1 - clip(Vbar - 2 |v|, 0, 1) (the receiver facing the prop). Returns (it, rays)."""
    lo, hi = obj.vertices.min(axis=0) - voxel, obj.vertices.max(axis=0) + voxel
    t = np.linspace(0.0, 1.0, PROBE_SIDE)
    u, w = (a.ravel() for a in np.meshgrid(t, t, indexing="ij"))
    faces = []
    for axis in range(3):
        a, b = [i for i in range(3) if i != axis]
        for side in (0.0, 1.0):
            f = np.empty((len(u), 3))
            f[:, axis], f[:, a], f[:, b] = side, u, w
            faces.append(f)
    points = lo + np.unique(np.concatenate(faces), axis=0) * (hi - lo)
    vis = moments.visibility(scene, points, s, key, jobs)
    worst = vis.values[:, 3] - 2.0 / field_mod.SQRT3 * np.linalg.norm(vis.values[:, :3], axis=1)
    return float(np.max(1.0 - np.clip(worst, 0.0, 1.0))), vis.rays


def grid_warnings(name: str, s: Settings, voxel: float) -> list[str]:
    """What a user should know about a field's grid: voxels widened to fit max_resolution, or wider than D."""
    out = []
    asked = s.voxel_size if s.resolution is None else None
    if asked is not None and voxel > asked * (1 + 1e-9):
        out.append(f"{name}: field voxel size raised from {asked:g} to {voxel:.4g} to fit max_resolution "
                   f"{s.max_resolution} nodes per axis")
    if voxel > s.distance:
        out.append(f"{name}: field voxels ({voxel:.4g}) are wider than its reach D = {s.distance:g}, so the "
                   f"field cannot resolve its falloff")
    return out


def bake(task: Task, jobs: int = 1, progress: Callable[[int], None] | None = None,
         scene: rays.RayScene | None = None, measure: bool = True) -> Result:
    """A measured prop's `darkening` against the threshold first (measure=False: bake its field anyway);
    then trace the interior nodes of the object's field, fill inside nodes, encode in the object's frame."""
    start = time.perf_counter()
    obj, s = task.subject, task.settings
    grid, voxel = object_grid(obj, s)
    scene = scene or tasks_mod.occluder_scene(task.scene_objects)
    decision, dark, probe_rays = TAGGED, None, 0
    if measure and measured(task.objects[0], s):
        dark, probe_rays = darkening(scene, obj, s, voxel, sampling.object_key(s.seed, task.name + "\0measure"), jobs)
        decision = MEASURED if dark >= s.threshold else NONE
        if decision == NONE:
            empty = np.zeros(0)
            return Result(None, voxel, np.zeros((0, 4), np.float32), empty.astype(np.uint8), empty.astype(np.int64),
                          empty.astype(np.float32), empty.astype(np.int32), decision=NONE, darkening=dark,
                          rays=probe_rays, seconds=time.perf_counter() - start)
    flags = np.where(grid.boundary(), BOUNDARY, 0).astype(np.uint8)
    interior = np.flatnonzero(flags == 0)
    vis = moments.visibility(scene, grid.nodes()[interior] @ obj.linear.T + obj.translation, s,
                     sampling.object_key(s.seed, task.name), jobs, progress)
    flags[interior[vis.inside]] |= INSIDE
    values = np.tile(field_mod.IDENTITY, (grid.count, 1))
    values[interior] = vis.values
    # rgb in the object's frame: directions turn with the object (`field.rotation`).
    values[:, :3] = values[:, :3] @ field_mod.rotation(obj.linear)
    se = np.zeros(grid.count)
    se[interior] = vis.se
    filled, _ = tasks_mod.fill_from_neighbours(np.c_[values, se], ~(flags & INSIDE).astype(bool), grid.edges())
    values = filled[:, :4].astype(np.float32)
    baked = field_mod.Field(task.name, values.reshape(grid.dims[::-1] + (4,)), grid.lo, grid.hi,
                            affine(obj.linear, obj.translation), s.distance, s.falloff)
    occluded = interior[~vis.inside & (vis.values[:, 3] < 1.0)]
    check, check_rays = check_error(baked, scene, grid, occluded, s,
                                    sampling.object_key(s.seed, task.name + "\0check"))
    return Result(grid, voxel, values, flags, interior,
                  filled[interior, 4].astype(np.float32), vis.samples.astype(np.int32), check, decision, dark,
                  warnings=grid_warnings(task.name, s, voxel), rays=probe_rays + vis.rays + check_rays,
                  seconds=time.perf_counter() - start)


def check_error(field: field_mod.Field, scene: rays.RayScene, grid: grid_mod.Grid, candidates: np.ndarray,
                s: Settings, key: np.uint64) -> tuple[dict, int]:
    """The field's own error where receivers read it, measured (docs/references.md: the 2-band error is
    inherent: measured and reported): at up to CHECK_NODES points, one beside each of some
    occluded outside nodes `candidates` (evenly spread over them), offset by (0.31, 0.17, 0.43) of a cell
    so no point sits on a node or, by an aligned size, on a face's plane, the sampled field's AO for the six
    axis normals against hemisphere AO there (`estimator.estimate`, same D, p and samples; points it finds
    inside the object are left out). 2-band representation, interpolation and sampling error together.
    Returns ({points, mean, p95, max of |field - AO|, mean_se of the reference}, rays cast)."""
    if not len(candidates):
        return error_figures(np.zeros(0), np.zeros(0)), 0
    pick = candidates[np.unique(np.linspace(0, len(candidates) - 1, min(CHECK_NODES, len(candidates))).astype(int))]
    cell = (grid.hi - grid.lo) / (np.array(grid.dims) - 1)
    local = grid.nodes()[pick] + np.array([0.31, 0.17, 0.43]) * cell
    world = local @ field.transform[:3, :3].T + field.transform[:3, 3]
    k = len(CHECK_NORMALS)
    points, normals = np.repeat(world, k, axis=0), np.tile(CHECK_NORMALS, (len(pick), 1))
    truth = estimator.estimate(scene, points, normals, key,
                               estimator.RaySettings(samples=s.samples, distance=s.distance, falloff=s.falloff,
                                                  seed=s.seed))
    ok = ~truth.inside
    if not ok.any():
        return error_figures(np.zeros(0), np.zeros(0)), truth.rays
    diff = field_mod.evaluate(field_mod.sample(field, points[ok]), normals[ok]) - truth.ao[ok]
    return error_figures(diff, truth.se[ok]), truth.rays


def estimate_rays(task: Task) -> int:
    """Rays the first pass of `task` will cast: its interior nodes times rays per node."""
    s = task.settings
    nx, ny, nz = object_grid(task.subject, s)[0].dims
    probe = estimator.INSIDE_RAYS if s.inside_threshold is not None else 0
    return (nx - 2) * (ny - 2) * (nz - 2) * (s.replicates * s.net_size + probe)


def memory(task: Task) -> tuple[int, int]:
    """Lower bounds of a task's memory (`Stage.memory`): its grid's nodes kept as float32 RGBA, SE and
    samples, flags and interior indices (33 bytes), and while baking the float64 values and the filled
    copy (72)."""
    nodes = math.prod(object_grid(task.subject, task.settings)[0].dims)
    return 33 * nodes, 72 * nodes


def bake_tasks(tasks: list[Task], jobs: int = 1, progress: Callable[[int], None] | None = None) -> list[Result]:
    """Bake several tasks, results in input order (`bake.tasks.bake_all`)."""
    return tasks_mod.bake_all(tasks, bake, estimate_rays, jobs, progress)


def result_bytes(result: Result) -> bytes:
    """A result as cache bytes (`files.npy_bundle`: grid, check and warnings as JSON, then the arrays). No
    timings."""
    g = result.grid
    box = {"lo": g.lo.tolist(), "hi": g.hi.tolist(), "dims": list(g.dims)} if g is not None else {"dims": None}
    return npy_bundle({**box, "voxel": result.voxel, "check": result.check, "warnings": result.warnings,
                       "decision": result.decision, "darkening": result.darkening},
                      [result.values, result.flags, result.interior, result.se, result.samples])


def load_result(task: Task, data: bytes) -> Result:
    """A cached result of `task` (0 rays and 0 s this run), from `result_bytes` output."""
    meta, (values, flags, interior, se, samples) = read_npy_bundle(data, 5, f"{task.name}: cached field")
    grid = grid_mod.Grid(np.array(meta["lo"]), np.array(meta["hi"]), tuple(meta["dims"])) \
        if meta["dims"] is not None else None
    if values.shape != ((grid.count if grid is not None else 0), 4):
        raise BakeError(f"{task.name}: cached field does not match its grid; delete OUT/cache and re-bake")
    return Result(grid, meta["voxel"], values, flags, interior, se, samples, meta["check"], meta["decision"],
                  meta["darkening"], warnings=meta["warnings"], cached=True)


def files(task: Task, result: Result, folder: str, attributes: dict[str, str],
          stems: dict[str, str]) -> dict[str, bytes]:
    """The field's outputs, paths relative to OUT: `<folder>/<stem of the task>.exr`, the half RGBA slice
    atlas (`grid.to_atlas`) with string header `attributes`, shared by the task's instances, and one
    `<folder>/<stem of the object>.json` sidecar per instance with its own transform. `stems`: object
    name -> safe file stem (`files.file_stems`); the sidecar keeps the real name."""
    g, s = result.grid, task.settings
    atlas = grid_mod.to_atlas(result.values, g.dims, field_mod.IDENTITY)
    texture = f"{stems[task.name]}.exr"
    out = {f"{folder}/{texture}": images.exr_bytes({c: atlas[..., i] for i, c in enumerate("RGBA")},
                                                   {**attributes, "bake_object": task.name})}
    columns, rows = grid_mod.atlas_shape(g.dims)
    for obj in task.objects:
        m = affine(obj.linear, obj.translation)
        world = g.corners() @ obj.linear.T + obj.translation
        out[f"{folder}/{stems[obj.name]}.json"] = canonical_json({
            "object": obj.name, "texture": texture, "encoding": field_mod.ENCODING,
            "dims": list(g.dims), "grid": "nodes: node i of n along an axis at lo + i (hi - lo) / (n - 1); "
                                          "boundary nodes on the box hold the identity (0, 0, 0, 1)",
            "bounds_object": [g.lo.tolist(), g.hi.tolist()],
            "bounds_world": [world.min(axis=0).tolist(), world.max(axis=0).tolist()],
            "transform": m.tolist(),
            "atlas": {"columns": columns, "rows": rows, "width": columns * g.dims[0], "height": rows * g.dims[1],
                      "order": "z-major: slice z is the tile at column z % columns, row z // columns, row 0 "
                               "at the top; in a tile, column = x node, row = y node"},
            "distance": s.distance, "falloff": s.falloff, "samples": s.samples,
            "voxel_size": result.voxel, "spacing_world": g.spacing(obj.linear).tolist(),
        })
    return out


def outputs(rows: list[tuple[Task, Result]], context: Context) -> Outputs:
    """Each field's EXR atlas and per-instance JSON sidecars (`files`; none for a measured prop that got
    no field); the EXR header carries the object's own settings (with its overrides)."""
    stems = file_stems([o.name for t, _ in rows for o in t.objects])
    out: dict[str, bytes] = {}
    for t, r in rows:
        if r.grid is not None:
            out.update(files(t, r, FOLDER, context.exr_attributes(t.settings), stems))
    return Outputs(out)


STAGE = Stage(NAME, __name__, Settings, tasks, bake_tasks, estimate_rays, result_bytes, load_result, outputs,
              folder=FOLDER, patterns=("*.exr", "*.json"), counts=("nodes", "inside_nodes"), memory=memory)
