"""vertex_ao stage: per-vertex ambient occlusion, baked through the ray backend (docs/stages.md, "vertex_ao").

AO(x) = 1 - (1/pi) * integral over the hemisphere of w(t(x, w)) (n.w) dw, with w(t) = (1 - t/D)^p for
t < D, else 0 (p = 0: binary within D) (docs/ARCHITECTURE.md, "The AO quantity"), estimated by
cosine-weighted RQMC (`bake.ao.estimator`). Receivers are the object's distinct (position, normal) pairs, so
UV splits get no seams; instances of one mesh with the same shape share one `_AO`.

Two methods give the receivers' values. `least_squares` (the default; Kavan, Bargteil & Sloan 2011):
AO traced at points spread over the triangles (`bake.ao.surface`), and the vertex values whose linear
interpolation best fits it over the surface (`bake.vertex_ao.fit`); points inside geometry do not count.
`point`: AO at the vertex itself (buried vertices moved along their face or filled from neighbours).
Either way the representation error, the interpolated values against AO traced at held-out points, is
measured and reported beside the noise.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..ao import estimator, sampling, surface
from ..raytrace import rays
from .. import tasks as tasks_mod
from . import fit as vertex_fit
from ..files import BakeError, npy_bundle, read_npy_bundle
from ..geometry import face_areas
from ..scene import Level, SceneObject
from ..stage import TOO_DARK, Cost, GlbPart, MeshEdit, Outputs, Row, Stage
from ..tasks import Task

NAME = "vertex_ao"
METHODS = ("least_squares", "point")
#: Held-out points an object's representation error is measured at, at least (when check_points allows).
MIN_CHECK_POINTS = 256
#: What happens to an object too coarse for max_error (its representation error's 95% bound above it).
COARSE = ("lightmap", "warn")


@dataclass(frozen=True)
class Settings(estimator.RaySettings):
    """vertex_ao parameters (pipeline.yaml `stages.vertex_ao`, or `extras.bake.vertex_ao` per object).

    `samples` is rays per receiver either way: least_squares spreads points_per_vertex points per receiver
    over the surface with samples / points_per_vertex rays each (at least 16, so below 16 x
    points_per_vertex samples it costs more; adaptive passes run per point, so with target_error it can
    cost up to points_per_vertex times more). With `point`, a buried receiver (`inside_threshold`: a prop's part sunk into another) is moved
    along its largest face, with that face's normal, to the first spot whose back fraction is at most half
    the threshold, and baked there; with no such spot it takes the mean of its unburied neighbours; in a
    part with none it stays 0 (fully occluded: nobody sees it). With `least_squares`, points inside
    geometry carry no weight and the regulariser fills the vertices they leave undetermined.
    """

    #: Settings applied to a baked result (`_judged`), not in the cache key: changing them re-bakes nothing.
    JUDGED_AFTER = ("max_error", "coarse")

    #: Tags whose objects get per-vertex AO.
    receivers: tuple[str, ...] = ("rigid", "structural")
    #: "least_squares" (fit to AO over the surface) or "point" (AO at each vertex).
    method: str = "least_squares"
    #: least_squares: surface points per receiver.
    points_per_vertex: float = 4.0
    #: least_squares: the smoothness weight, relative to the mean vertex mass (`bake.vertex_ao.fit`).
    regularization: float = 1e-3
    #: Held-out surface points where the representation error is measured (their own points and rays): as
    #: many as the object has receivers, at least 256 (the RMS to about 5%), at most this.
    check_points: int = 1024
    #: An object whose representation error's 95% upper bound (RMS, reference noise removed) exceeds this
    #: is too coarse for vertex AO (None: never).
    max_error: float | None = 0.05
    #: What a too coarse object gets: "lightmap" (its AO baked into the lightmap pages instead, with a
    #: warning) or "warn" (only the warning; it keeps its vertex AO).
    coarse: str = "lightmap"

    def __post_init__(self):
        super().__post_init__()
        if self.method not in METHODS:
            raise ValueError(f"'method' must be one of {list(METHODS)}, got {self.method!r}")
        if not 0.25 <= self.points_per_vertex <= 64:
            raise ValueError(f"'points_per_vertex' must be in [0.25, 64], got {self.points_per_vertex}")
        if not 0 < self.regularization < math.inf:
            raise ValueError(f"'regularization' must be a finite number > 0, got {self.regularization}")
        if not 16 <= self.check_points <= 1 << 20:
            raise ValueError(f"'check_points' must be in [16, {1 << 20}], got {self.check_points}")
        if self.max_error is not None and not 0 < self.max_error <= 1:
            raise ValueError(f"'max_error' must be in (0, 1] or null, got {self.max_error}")
        if self.coarse not in COARSE:
            raise ValueError(f"'coarse' must be one of {list(COARSE)}, got {self.coarse!r}")
        per = math.ceil(max(self.samples, self.max_samples) / self.points_per_vertex)
        if per > estimator.MAX_SAMPLES:  # the fit's and the held-out check's points (`point_settings`)
            raise ValueError(f"'points_per_vertex' {self.points_per_vertex} with samples up to "
                             f"{max(self.samples, self.max_samples)} asks {per} rays per surface point, over "
                             f"{estimator.MAX_SAMPLES}")

    @property
    def point_settings(self) -> "Settings":
        """The settings each surface point (fit or held-out) is traced with: samples / points_per_vertex rays
        (adaptive cap likewise), at least 16."""
        per = max(16, math.ceil(self.samples / self.points_per_vertex))
        return dataclasses.replace(self, samples=per, max_samples=max(per, math.ceil(self.max_samples /
                                                                                      self.points_per_vertex)))


@dataclass
class Result(Cost):
    """A task's output: per-vertex AO, standard error and the rays behind each value, of its first object
    (float32), and its cost.

    point method, buried receivers: `moved` were baked at a spot moved along their face; `filled` took the
    mean of their unburied neighbours (value and SE both borrowed, samples 0); `unresolved` had neither
    and read 0. least_squares: `points` fitted, `points_inside` of them inside geometry (not counted).
    representation: the error at held-out surface points (`bake.stage.error_figures`); coarse: too coarse
    for max_error (`_too_coarse`: its 95% bound above it) with `coarse: lightmap`, handed to the lightmap
    stage (`hands_over`).
    """

    ao: np.ndarray
    se: np.ndarray
    samples: np.ndarray
    receivers: int = 0
    method: str = "least_squares"
    moved: int = 0
    filled: int = 0
    unresolved: int = 0
    points: int = 0
    points_inside: int = 0
    representation: dict = field(default_factory=dict)
    coarse: bool = False

    def row(self) -> Row:
        """Per object: method, receivers, vertices, samples, mean AO, buried receivers or fitted points; the
        noise per vertex and the representation error."""
        return Row({"method": self.method, "receivers": self.receivers, "vertices": int(len(self.ao)),
                    "samples": float(self.samples.mean()) if self.samples.size else 0.0,
                    "mean_ao": float(self.ao.mean()) if self.ao.size else 1.0, "buried_moved": self.moved,
                    "buried_filled": self.filled, "buried_unresolved": self.unresolved, "points": self.points,
                    "points_inside": self.points_inside, "lightmapped": self.coarse}, noise=self.se,
                   representation=self.representation)


def tasks(level: Level, settings_for: Callable[[SceneObject], Settings]) -> list[Task]:
    """Group the level's receivers into tasks (`bake.tasks.group`)."""
    return tasks_mod.group(level, settings_for, NAME, STAGE.version)


def _fit_count(task: Task) -> int:
    return max(1, math.ceil(task.settings.points_per_vertex * len(task.receivers[0])))


def _check_count(task: Task) -> int:
    return min(task.settings.check_points, max(MIN_CHECK_POINTS, len(task.receivers[0])))


def bake(task: Task, jobs: int = 1, progress: Callable[[int], None] | None = None,
         scene: rays.RayScene | None = None) -> Result:
    """Bake one task: values at its unique receivers (least squares or point), expanded to vertices, and
    the representation error at held-out points.

    `scene` is the task's occluder scene when the caller already built it (structural tasks share one).
    """
    start = time.perf_counter()
    obj, s = task.subject, task.settings
    scene = scene or tasks_mod.occluder_scene(task.scene_objects)
    first, inverse = task.receivers
    corners = inverse[obj.faces]
    points, normals = obj.vertices[first], obj.normals[first]
    if s.method == "point":
        key = sampling.object_key(s.seed, task.name)
        est = estimator.estimate(scene, points, normals, key, s, jobs, progress,
                                 _largest_faces(obj, corners, points, normals))
        filled, resolved = tasks_mod.fill_from_neighbours(np.stack([est.ao, est.se], 1), ~est.inside,
                                                           tasks_mod.face_edges(corners))
        ao, se, samples, cast = filled[:, 0], filled[:, 1], est.samples, est.rays
        counts = {"moved": int(est.moved.sum()), "filled": int((est.inside & resolved).sum()),
                  "unresolved": int((~resolved).sum())}
    else:
        ao, se, samples, cast, counts = _least_squares(task, scene, points, corners, normals, jobs, progress)
    representation, check_rays = surface.held_out_error(
        scene, points, corners, normals, lambda pts: surface.interpolate(ao, corners, pts), s.point_settings,
        _check_count(task), task.name, jobs, progress)
    return _judged(task, Result(ao[inverse].astype(np.float32), se[inverse].astype(np.float32),
                                samples[inverse].astype(np.int32), len(first), s.method, representation=representation,
                                rays=cast + check_rays, seconds=time.perf_counter() - start, **counts))


def _too_coarse(s: Settings, rep: dict) -> bool:
    """Whether a representation error (`bake.stage.error_figures`) is too coarse for max_error: its 95%
    upper bound exceeds it (the held-out points' RMS alone kept objects a viewer sees above it)."""
    return s.max_error is not None and rep.get("rms_bound", rep.get("rms", 0.0)) > s.max_error


def _judged(task: Task, result: Result) -> Result:
    """The result with its coarseness (`coarse`) and warning set from the task's max_error and coarse,
    which are judged after the bake (baked or loaded), so changing them re-bakes nothing (`_too_coarse`)."""
    s, rep = task.settings, result.representation
    rms = rep.get("rms", 0.0)
    bound = rep.get("rms_bound", rms)
    too_coarse = _too_coarse(s, rep)
    result.coarse = too_coarse and s.coarse == "lightmap"
    result.warnings = []
    if too_coarse:
        then = "its AO goes into the lightmap pages instead" if s.coarse == "lightmap" else "it keeps it (coarse: warn)"
        result.warnings.append(
            f"{task.name}: per-vertex AO differs from the traced surface AO by {rms:.3f} RMS (95% bound {bound:.3f}, "
            f"max_error {s.max_error:g}; {rep['too_dark']:.1%} of the surface more than {TOO_DARK:g} too dark): "
            f"the mesh is too coarse for vertex AO; {then}")
    return result


def _least_squares(task: Task, scene: rays.RayScene, points: np.ndarray, corners: np.ndarray, normals: np.ndarray,
                   jobs: int, progress) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, dict]:
    """(AO, SE, rays behind each value, rays cast, counts) per receiver by least squares (`bake.vertex_ao.fit`).
    The fit is linear in the points' values, so the fit of their mean is the mean of the fits
    of the replicate slots, and the SE is those fits' spread: fitted as their deviations from the mean
    (an exactly constant signal then has SE exactly 0). The slots share the points' positions, so the SE
    is the rays' noise, not where the points fell (that is in the representation error). A vertex's
    `samples` counts the rays of every visible point in its faces, whatever its weight there."""
    s = task.settings
    seed, key = surface.seeds(s.seed, task.name, "fit points")
    pts = surface.spread(points, corners, normals, _fit_count(task), seed)
    est = estimator.estimate(scene, pts.positions, pts.normals, key, s.point_settings, jobs, progress,
                             replicates=True)
    valid = ~est.inside
    mean = est.replicates.mean(axis=1, keepdims=True)
    fits = vertex_fit.fit(points, corners, pts, np.concatenate([mean, est.replicates - mean], axis=1), valid,
                          s.regularization)
    r = est.replicates.shape[1]
    ao = np.clip(fits[:, 0], 0.0, 1.0)
    se = np.sqrt(np.square(fits[:, 1:]).sum(axis=1) / (r * (r - 1)))
    samples = np.bincount(corners[pts.face[valid]].ravel(), weights=np.repeat(est.samples[valid], 3),
                          minlength=len(points))
    return ao, se, samples, est.rays, {"points": len(pts.face), "points_inside": int(est.inside.sum())}


def _largest_faces(obj: SceneObject, corners: np.ndarray, points: np.ndarray,
                   normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each receiver (points, normals (n, 3)), the centroid and unit normal (the direction of the sum of
    its vertex normals) of its largest adjacent face; ties: the first face; no face: the receiver's own.
    Where a buried receiver is moved to. The mean of all adjacent centroids would not do: for a vertex in
    the middle of a post piercing a plank it is the vertex itself."""
    tri = obj.vertices[obj.faces]
    area = face_areas(obj.vertices, obj.faces)
    rec = corners.ravel()
    face = np.repeat(np.arange(len(obj.faces)), 3)
    order = np.lexsort((face, -area[face], rec))
    rec, face = rec[order], face[order]
    firsts = np.flatnonzero(np.r_[True, rec[1:] != rec[:-1]])
    rec, face = rec[firsts], face[firsts]
    front = obj.normals[obj.faces[face]].sum(axis=1)
    length = np.linalg.norm(front, axis=1, keepdims=True)
    centroids, face_normals = points.copy(), np.array(normals, np.float64)
    centroids[rec] = tri[face].mean(axis=1)
    face_normals[rec] = np.where(length > 0, front / np.where(length > 0, length, 1.0), normals[rec])
    return centroids, face_normals


def result_bytes(result: Result) -> bytes:
    """A result as cache bytes (`files.npy_bundle`: method, counts, representation error and warnings as
    JSON, then AO, standard error and samples per vertex). No timings."""
    meta = {"method": result.method, "receivers": result.receivers, "moved": result.moved, "filled": result.filled,
            "unresolved": result.unresolved, "points": result.points, "points_inside": result.points_inside,
            "representation": result.representation}
    return npy_bundle(meta, [result.ao, result.se, result.samples])


def load_result(task: Task, data: bytes) -> Result:
    """A cached result of `task` (0 rays and 0 s this run), from `result_bytes` output."""
    meta, (ao, se, samples) = read_npy_bundle(data, 3, f"{task.name}: cached vertex AO")
    if ao.shape != (len(task.objects[0].vertices),):
        raise BakeError(f"{task.name}: cached result does not match the object; delete OUT/cache and re-bake")
    return _judged(task, Result(ao, se, samples, cached=True, **meta))


def estimate_rays(task: Task) -> int:
    """Rays the first pass of `task` will cast (for progress bars; adaptive passes add to it)."""
    s = task.settings
    probe = estimator.INSIDE_RAYS if s.inside_threshold is not None else 0
    per_point = s.replicates * s.point_settings.net_size + probe
    fitted = len(task.receivers[0]) * (s.replicates * s.net_size + probe) if s.method == "point" else \
        _fit_count(task) * per_point
    return fitted + _check_count(task) * per_point


def bake_tasks(tasks: list[Task], jobs: int = 1, progress: Callable[[int], None] | None = None) -> list[Result]:
    """Bake several tasks, results in input order (`bake.tasks.bake_all`)."""
    return tasks_mod.bake_all(tasks, bake, estimate_rays, jobs, progress)


def outputs(rows: list[tuple[Task, Result]], context) -> Outputs:
    """No files of its own: each baked node gets a `_AO` vertex attribute (float in [0, 1]) in level.glb;
    instances baked together share it. Objects handed to the lightmaps (`coarse`) get none."""
    return Outputs(glb=GlbPart({o.node: MeshEdit(t.name, {"_AO": np.clip(r.ao, 0.0, 1.0).astype(np.float32)})
                                for t, r in rows if not r.coarse for o in t.objects}))


def hands_over(rows: list[tuple[Task, Result]]) -> list[Task]:
    """The tasks whose objects are too coarse for vertex AO, for the lightmap stage (`coarse: lightmap`)."""
    return [t for t, r in rows if r.coarse]


def flags(task: Task, result: Result) -> list[str]:
    """What a user must see of an object's vertex AO: a representation error too coarse for `max_error`
    (`_too_coarse`) that it keeps (`coarse: warn`; one handed to the lightmaps is judged there). Unresolved
    (buried) vertices are counted in the row, not flagged."""
    s, rep, out = task.settings, result.representation, []
    if _too_coarse(s, rep) and not result.coarse:
        out.append(f"{task.name}: vertex AO representation error {rep['rms']:.3f} RMS ({rep['rms_raw']:.3f} as "
                   f"measured, max {rep['max']:.2f}): its 95% bound {rep.get('rms_bound', rep['rms']):.3f} "
                   f"exceeds max_error {s.max_error:g}")
    return out


STAGE = Stage(NAME, __name__, Settings, tasks, bake_tasks, estimate_rays, result_bytes, load_result, outputs,
              flags=flags, counts=("buried_moved", "buried_filled", "buried_unresolved", "points", "points_inside",
                      "lightmapped"), hands_over=hands_over)
