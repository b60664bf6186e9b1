"""vertex_ao stage: per-vertex ambient occlusion, baked with Embree (DESIGN.md, "The AO quantity").

AO(x) = 1 - (1/pi) * integral over the hemisphere of w(t(x, w)) (n.w) dw, with w(t) = (1 - t/D)^p for
t < D, else 0 (p = 0: binary within D). Estimated by cosine-weighted RQMC (`bake.sampling`):
AO ~ 1 - mean(w(t_i)), standard error from the spread of the replicate means.
Receivers and occluders are grouped into tasks by `bake.tasks`. Vertices that share position and normal
are baked once, so UV splits get no seams; instances of one mesh with the same shape share one `_AO`.
"""
from __future__ import annotations

import io
import sys
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import estimator, rays, sampling, tasks as tasks_mod
from .files import BakeError, code_version
from .scene import Level, SceneObject
from .tasks import Task

NAME = "vertex_ao"
#: Hash of this stage's code and the libraries that shape its results (part of the cache key).
CODE_VERSION = code_version([sys.modules[__name__], estimator, tasks_mod, sampling, rays],
                            ["embreex", "numpy", "scipy"])
INSIDE_RAYS = estimator.INSIDE_RAYS


@dataclass(frozen=True)
class Settings(estimator.RaySettings):
    """vertex_ao parameters (pipeline.yaml `stages.vertex_ao`, or `extras.bake.vertex_ao` per object).

    A buried receiver (`inside_threshold`: a prop's part sunk into another) is moved along its largest
    face, with that face's normal, to the first spot whose back fraction is at most half the threshold,
    and baked there; with no such spot it takes the mean of its unburied neighbours; in a part with none it
    stays 0 (fully occluded: nobody sees it).
    """

    #: Tags whose objects get per-vertex AO.
    receivers: tuple[str, ...] = ("rigid", "structural")


@dataclass
class Estimate:
    """AO per receiver: value in [0, 1], its standard error, the rays it took; which receivers are still
    buried (AO 0, SE 0, no AO rays) and which were moved out of burial and baked at the new spot."""

    ao: np.ndarray
    se: np.ndarray
    samples: np.ndarray
    rays: int
    inside: np.ndarray
    moved: np.ndarray


def block_rays(origins: np.ndarray, normals: np.ndarray, net: np.ndarray, key: np.uint64, chunk: np.ndarray,
               replicate_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rays of receivers `chunk` for replicates `replicate_ids`: float32 origins and directions (k, 3).

    origins: offset ray origins of all receivers (scene frame); normals: their unit normals (world).
    Receiver-major, then replicate, then net point: the layout `estimate` reduces.
    """
    shifts = sampling.receiver_shifts(key, chunk, replicate_ids)
    dirs = sampling.hemisphere_directions(normals[chunk], net, shifts)
    return np.repeat(origins[chunk], len(replicate_ids) * len(net), axis=0), dirs


def estimate(scene: rays.RayScene, points: np.ndarray, normals: np.ndarray, key: np.uint64,
             settings: Settings, jobs: int = 1, progress: Callable[[int], None] | None = None,
             toward: tuple[np.ndarray, np.ndarray] | None = None) -> Estimate:
    """AO at receivers (points (n, 3) world, unit normals (n, 3)) against `scene`.

    `key` (`sampling.object_key`) and the receiver's index select its random rotations, so a receiver's
    value depends on its identity and the settings only. Adaptive passes follow `target_error`.
    Buried receivers (`inside_threshold`) are moved along the surface toward `toward` = (points (n, 3)
    inside a face of theirs, that face's unit normals (n, 3)) in steps of a quarter, to the first spot
    whose back fraction is at most half the threshold, and baked there with that normal (Godot's
    "unocclude" and Bakery push samples out the same way); those still buried cast no AO rays.
    """
    n = len(points)
    m = settings.net_size
    inside, moved = np.zeros(n, bool), np.zeros(n, bool)
    if n == 0 or settings.distance == 0:
        return Estimate(np.ones(n), np.zeros(n), np.zeros(n, np.int64), 0, inside, moved)
    origins = rays.offset_origins(scene.to_local(points), normals)
    normals = np.array(normals, np.float64)
    probe_net = sampling.sobol_net(INSIDE_RAYS, settings.seed + 1)

    def probe(org: np.ndarray, nrm: np.ndarray) -> estimator.RaysFor:
        return lambda chunk, reps: block_rays(org, nrm, probe_net, key ^ estimator.INSIDE_SALT, chunk, reps)

    probe_rays = 0
    if settings.inside_threshold is not None:
        inside = estimator.back_fraction(scene, probe(origins, normals), np.arange(n), jobs, progress) > \
            settings.inside_threshold
        probe_rays += n * INSIDE_RAYS
        for step in (0.25, 0.5, 0.75, 1.0) if toward is not None else ():
            idx = np.flatnonzero(inside)
            if not len(idx):
                break
            spot, spot_n = points[idx] + step * (toward[0][idx] - points[idx]), toward[1][idx]
            trial, trial_n = origins.copy(), normals.copy()
            trial[idx], trial_n[idx] = rays.offset_origins(scene.to_local(spot), spot_n), spot_n
            fraction = estimator.back_fraction(scene, probe(trial, trial_n), idx, jobs, progress)
            free = idx[fraction <= settings.inside_threshold / 2]
            probe_rays += len(idx) * INSIDE_RAYS
            origins[free], normals[free], inside[free], moved[free] = trial[free], trial_n[free], False, True
    net = sampling.sobol_net(m, settings.seed)
    acc = estimator.run_passes(scene, n, lambda chunk, reps: block_rays(origins, normals, net, key, chunk, reps),
                               np.flatnonzero(~inside), settings, jobs, progress)
    # Buried receivers cast no AO rays: they read as fully occluded until `bake` fills them.
    ao, se, samples = acc.finish()
    return Estimate(ao, se, samples, acc.rays + probe_rays, inside, moved)


@dataclass
class Result:
    """A task's output: per-vertex AO and standard error of its first object (float32), and its cost.

    Buried receivers: `moved` were baked at a spot moved along their face; `filled` took the mean of their
    unburied neighbours (value and SE both borrowed, samples 0); `unresolved` had neither and read 0.
    """

    ao: np.ndarray
    se: np.ndarray
    samples: np.ndarray
    rays: int = 0
    seconds: float = 0.0
    receivers: int = 0
    cached: bool = False
    moved: int = 0
    filled: int = 0
    unresolved: int = 0

    #: Per object counts of buried receivers (moved out and baked, filled from neighbours, left at 0),
    #: summed in the stage's report totals.
    COUNTS = ("buried_moved", "buried_filled", "buried_unresolved")

    def report_fields(self) -> dict:
        """This stage's own per-object report fields."""
        return {"receivers": self.receivers, "vertices": int(len(self.ao)),
                "samples": float(self.samples.mean()) if self.samples.size else 0.0,
                "mean_ao": float(self.ao.mean()) if self.ao.size else 1.0, "buried_moved": self.moved,
                "buried_filled": self.filled, "buried_unresolved": self.unresolved}


def tasks(level: Level, settings_for: Callable[[SceneObject], Settings]) -> list[Task]:
    """Group the level's receivers into tasks (`bake.tasks.group`)."""
    return tasks_mod.group(level, settings_for, NAME, CODE_VERSION)


def bake(task: Task, jobs: int = 1, progress: Callable[[int], None] | None = None,
         scene: rays.RayScene | None = None) -> Result:
    """Bake one task: estimate AO at its unique receivers against its occluder scene, expand to vertices.

    `scene` is the task's occluder scene when the caller already built it (structural tasks share one).
    """
    start = time.perf_counter()
    obj = task.objects[0]
    scene = scene or tasks_mod.occluder_scene(task.occluders)
    first, inverse = task.receivers
    key = sampling.object_key(task.settings.seed, task.name)
    corners = inverse[obj.faces]
    points, normals = obj.vertices[first], obj.normals[first]
    est = estimate(scene, points, normals, key, task.settings, jobs, progress,
                   _largest_faces(obj, corners, points, normals))
    filled, resolved = tasks_mod.fill_from_neighbours(np.stack([est.ao, est.se], 1), ~est.inside,
                                                       tasks_mod.face_edges(corners))
    ao, se = filled[:, 0], filled[:, 1]
    return Result(ao[inverse].astype(np.float32), se[inverse].astype(np.float32),
                  est.samples[inverse].astype(np.int32), est.rays, time.perf_counter() - start, len(first),
                  moved=int(est.moved.sum()), filled=int((est.inside & resolved).sum()),
                  unresolved=int((~resolved).sum()))


def _largest_faces(obj: SceneObject, corners: np.ndarray, points: np.ndarray,
                   normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each receiver (points, normals (n, 3)), the centroid and unit normal (the direction of the sum of
    its vertex normals) of its largest adjacent face; ties: the first face; no face: the receiver's own.
    Where a buried receiver is moved to. The mean of all adjacent centroids would not do: for a vertex in
    the middle of a post piercing a plank it is the vertex itself."""
    tri = obj.vertices[obj.faces]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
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
    """A result as cache bytes: .npy of float64 (1 + vertices, 3): a header row of the buried-receiver
    counts (moved, filled, unresolved), then AO, standard error, samples per vertex. No timings."""
    buf = io.BytesIO()
    rows = np.stack([result.ao, result.se, result.samples], 1).astype(np.float64)
    np.save(buf, np.concatenate([[[result.moved, result.filled, result.unresolved]], rows]), allow_pickle=False)
    return buf.getvalue()


def load_result(task: Task, data: bytes) -> Result:
    """A cached result of `task` (0 rays and 0 s this run), from `result_bytes` output."""
    head, arr = np.split(np.load(io.BytesIO(data), allow_pickle=False), [1])
    if arr.shape != (len(task.objects[0].vertices), 3):
        raise BakeError(f"{task.name}: cached result does not match the object; delete OUT/cache and re-bake")
    moved, filled, unresolved = (int(c) for c in head[0])
    return Result(arr[:, 0].astype(np.float32), arr[:, 1].astype(np.float32), arr[:, 2].astype(np.int32),
                  receivers=len(task.receivers[0]), cached=True, moved=moved, filled=filled,
                  unresolved=unresolved)


def estimate_rays(task: Task) -> int:
    """Rays the first pass of `task` will cast (for progress bars; adaptive passes add to it)."""
    probe = INSIDE_RAYS if task.settings.inside_threshold is not None else 0
    return len(task.receivers[0]) * (sampling.REPLICATES * task.settings.net_size + probe)


def bake_tasks(tasks: list[Task], jobs: int = 1, progress: Callable[[int], None] | None = None) -> list[Result]:
    """Bake several tasks, results in input order (`bake.tasks.bake_all`)."""
    return tasks_mod.bake_all(tasks, bake, estimate_rays, jobs, progress)
