"""vertex_ao stage: per-vertex ambient occlusion, baked with Embree (DESIGN.md, "The AO quantity").

AO(x) = 1 - (1/pi) * integral over the hemisphere of w(t(x, w)) (n.w) dw, with w(t) = (1 - t/D)^p for
t < D, else 0 (p = 0: binary within D). Estimated by cosine-weighted RQMC (`bake.sampling`):
AO ~ 1 - mean(w(t_i)), standard error from the spread of the replicate means.
Receivers tagged `structural` are occluded by every structural object; all others by themselves alone
(self AO, Hill 2010: props carry their own AO, structures their mutual AO). Vertices that share position
and normal are baked once, so UV splits get no seams. A mesh instanced by several nodes with the same
shape (equal metric L^T L of the world linear part) is baked once and keeps one shared `_AO`.
"""
from __future__ import annotations

import functools
import io
import math
import sys
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy import sparse

from . import rays, sampling
from .files import BakeError, code_version, sha256_bytes
from .scene import Level, SceneObject
from .settings import as_dict

NAME = "vertex_ao"
#: Hash of this stage's code and the libraries that shape its results (part of the cache key).
CODE_VERSION = code_version([sys.modules[__name__], sampling, rays], ["embreex", "numpy", "scipy"])
#: Rays per receiver beyond which more samples buy nothing a bake needs (and cost gigabytes of directions).
MAX_SAMPLES = 1 << 16
#: Probe rays per receiver for the buried-receiver test (one Sobol net, its own rotation stream).
INSIDE_RAYS = 16
_INSIDE_SALT = np.uint64(0x5EED_1A51DE)
#: Rays per block handed to one thread: large enough for Embree's batching, small enough for memory.
BLOCK_RAYS = 1 << 18


@dataclass(frozen=True)
class Settings:
    """vertex_ao parameters (pipeline.yaml `stages.vertex_ao`, or `extras.bake.vertex_ao` per object)."""

    #: Tags whose objects get per-vertex AO.
    receivers: tuple[str, ...] = ("rigid", "structural")
    #: Rays per receiver per pass; rounded up to 16 replicates x a power of two (>= 16).
    samples: int = 256
    #: Cutoff distance D in world units (> 0, or inf): hits farther than D do not occlude.
    distance: float = math.inf
    #: Falloff exponent p >= 0 of w(t) = (1 - t/D)^p; 0 is binary occlusion within D.
    falloff: float = 0.0
    #: Adaptive mode: add passes to receivers whose standard error is above this (None: one pass).
    target_error: float | None = None
    #: Adaptive mode's cap on rays per receiver.
    max_samples: int = 1024
    #: Seed of the Sobol scramble and of every per-receiver rotation.
    seed: int = 0
    #: A receiver whose 16 probe rays (unbounded, whatever D) hit back faces more often than this fraction
    #: is buried inside geometry (a prop's part sunk into another). It is moved along its largest face, with
    #: that face's normal, to the first spot whose back fraction is at most half this, and baked there; with
    #: no such spot it takes the mean of its unburied neighbours; in a part with none it stays 0 (fully
    #: occluded: nobody sees it). None: off.
    inside_threshold: float | None = 0.5

    def __post_init__(self):
        if not 1 <= self.samples <= MAX_SAMPLES or not 1 <= self.max_samples <= MAX_SAMPLES:
            raise ValueError(f"'samples' and 'max_samples' must be in [1, {MAX_SAMPLES}]")
        if not self.distance >= 0:
            raise ValueError(f"'distance' must be >= 0 or inf, got {self.distance}")
        if not 0 <= self.falloff < math.inf:
            raise ValueError(f"'falloff' must be a finite number >= 0, got {self.falloff}")
        if self.inside_threshold is not None and not 0 < self.inside_threshold <= 1:
            raise ValueError(f"'inside_threshold' must be in (0, 1] or null, got {self.inside_threshold}")
        if self.target_error is not None and not self.target_error > 0:
            raise ValueError(f"'target_error' must be > 0 or null, got {self.target_error}")

    @property
    def net_size(self) -> int:
        """Points per replicate: samples / 16, rounded up to a power of two."""
        return 1 << max(0, math.ceil(math.log2(max(1, math.ceil(self.samples / sampling.REPLICATES)))))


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


def _weights(scene: rays.RayScene, origins: np.ndarray, dirs: np.ndarray, settings: Settings) -> np.ndarray:
    """Occlusion weight w(t) in [0, 1] per ray: OCCLUDED queries (bool) when binary, distances otherwise."""
    d, p = settings.distance, settings.falloff
    if p == 0 or math.isinf(d):
        return rays.occluded(scene, origins, dirs, d)
    t = rays.first_hit(scene, origins, dirs, d).astype(np.float64)
    return np.where(t < d, np.power(np.clip(1.0 - t / d, 0.0, 1.0), p), 0.0)


def block_rays(origins: np.ndarray, normals: np.ndarray, net: np.ndarray, key: np.uint64, chunk: np.ndarray,
               replicate_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rays of receivers `chunk` for replicates `replicate_ids`: float32 origins and directions (k, 3).

    origins: offset ray origins of all receivers (scene frame); normals: their unit normals (world).
    Receiver-major, then replicate, then net point: the layout `estimate` reduces.
    """
    shifts = sampling.receiver_shifts(key, chunk, replicate_ids)
    dirs = sampling.hemisphere_directions(normals[chunk], net, shifts)
    return np.repeat(origins[chunk], len(replicate_ids) * len(net), axis=0), dirs


def _back_fraction(scene: rays.RayScene, origins: np.ndarray, normals: np.ndarray, key: np.uint64,
                   settings: Settings, idx: np.ndarray, jobs: int, progress) -> np.ndarray:
    """Fraction of receivers `idx`'s probe rays whose first hit, at any distance, is a back face."""
    probe_net = sampling.sobol_net(INSIDE_RAYS, settings.seed + 1)

    def probe(chunk: np.ndarray) -> np.ndarray:
        org, dirs = block_rays(origins, normals, probe_net, key ^ _INSIDE_SALT, chunk, np.zeros(1, np.int64))
        back = rays.back_hits(scene, org, dirs, math.inf)
        if progress:
            progress(len(back))
        return back.reshape(len(chunk), -1).mean(axis=1)

    chunks = np.array_split(idx, max(1, math.ceil(len(idx) * INSIDE_RAYS / BLOCK_RAYS)))
    return np.concatenate(rays.parallel_map(probe, chunks, jobs))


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
    per_pass = sampling.REPLICATES * m
    net = sampling.sobol_net(m, settings.seed)
    s1, s2 = np.zeros(n), np.zeros(n)
    reps = np.zeros(n, np.int64)
    inside, moved = np.zeros(n, bool), np.zeros(n, bool)
    if n == 0 or settings.distance == 0:
        return Estimate(np.ones(n), np.zeros(n), reps, 0, inside, moved)
    origins = rays.offset_origins(scene.to_local(points), normals)
    normals = np.array(normals, np.float64)
    block = max(1, BLOCK_RAYS // per_pass)
    total_rays = 0
    if settings.inside_threshold is not None:
        inside = _back_fraction(scene, origins, normals, key, settings, np.arange(n), jobs, progress) > \
            settings.inside_threshold
        total_rays += n * INSIDE_RAYS
        for step in (0.25, 0.5, 0.75, 1.0) if toward is not None else ():
            idx = np.flatnonzero(inside)
            if not len(idx):
                break
            spot, spot_n = points[idx] + step * (toward[0][idx] - points[idx]), toward[1][idx]
            trial, trial_n = origins.copy(), normals.copy()
            trial[idx], trial_n[idx] = rays.offset_origins(scene.to_local(spot), spot_n), spot_n
            fraction = _back_fraction(scene, trial, trial_n, key, settings, idx, jobs, progress)
            free = idx[fraction <= settings.inside_threshold / 2]
            total_rays += len(idx) * INSIDE_RAYS
            origins[free], normals[free], inside[free], moved[free] = trial[free], trial_n[free], False, True
    active = np.flatnonzero(~inside)
    while len(active):
        first = reps[active[0]]
        replicate_ids = np.arange(first, first + sampling.REPLICATES)

        def run(chunk: np.ndarray) -> np.ndarray:
            org, dirs = block_rays(origins, normals, net, key, chunk, replicate_ids)
            w = _weights(scene, org, dirs, settings)
            if progress:
                progress(len(w))
            return w.reshape(len(chunk), sampling.REPLICATES, m).mean(axis=2)

        means = np.concatenate(rays.parallel_map(run, np.array_split(active, math.ceil(len(active) / block)), jobs))
        s1[active] += means.sum(axis=1)
        s2[active] += np.square(means).sum(axis=1)
        reps[active] += sampling.REPLICATES
        total_rays += len(active) * per_pass
        if settings.target_error is None:
            break
        r = reps[active]
        se_active = _standard_error(s1[active], s2[active], r)
        active = active[(se_active > settings.target_error) & (r * m + per_pass <= settings.max_samples)]
    # Buried receivers cast no AO rays: they read as fully occluded until `bake` fills them.
    done = np.maximum(reps, 2)
    ao = np.where(reps > 0, np.clip(1.0 - s1 / done, 0.0, 1.0), 0.0)
    return Estimate(ao, _standard_error(s1, s2, done), reps * m, total_rays, inside, moved)


def _standard_error(s1: np.ndarray, s2: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Standard error of the mean of r replicate means, from their sum s1 and sum of squares s2."""
    return np.sqrt(np.maximum(s2 - s1 * s1 / r, 0.0) / (r * (r - 1)))


@dataclass
class Task:
    """One bake: a receiver group (one object, or the instances of one mesh) against its occluder set."""

    name: str
    objects: list[SceneObject]
    settings: Settings
    occluders: list[SceneObject]
    structural: bool

    @functools.cached_property
    def key(self) -> str:
        """Cache key: stage code version, settings, receiver geometry and occluder-set geometry."""
        parts = [NAME, CODE_VERSION, repr(sorted(as_dict(self.settings).items())), self.name,
                 self.objects[0].geometry_hash()] + [o.geometry_hash() for o in self.occluders]
        return sha256_bytes("\0".join(parts).encode())

    @functools.cached_property
    def receivers(self) -> tuple[np.ndarray, np.ndarray]:
        """`unique_receivers` of the first object, computed once per task (plan, bake and cache all ask)."""
        return unique_receivers(self.objects[0])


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


def _same_shape(a: SceneObject, b: SceneObject) -> bool:
    """Whether two instances of a mesh have the same world shape up to a rigid motion (equal L^T L).

    The tolerance, 1e-5 relative, accepts float32-rounded rotations (glTF stores quaternions as float32)
    and changes AO far less than its sampling error.
    """
    ma, mb = a.linear.T @ a.linear, b.linear.T @ b.linear
    return bool(np.allclose(ma, mb, rtol=0.0, atol=1e-5 * np.abs(ma).max()))


def tasks(level: Level, settings_for: Callable[[SceneObject], Settings]) -> list[Task]:
    """Group the level's receivers into tasks; instanced self-AO meshes share a task when shapes match."""
    structural = [o for o in level.objects if "structural" in o.tags]
    out: list[Task] = []
    for obj in level.objects:
        s = settings_for(obj)
        if not obj.tags & set(s.receivers):
            continue
        if "structural" in obj.tags:
            out.append(Task(obj.name, [obj], s, structural, True))
            continue
        match = next((t for t in out if not t.structural and not obj.skinned and not t.objects[0].skinned
                      and t.objects[0].mesh == obj.mesh and t.settings == s and _same_shape(t.objects[0], obj)),
                     None)
        if match:
            match.objects.append(obj)
        else:
            out.append(Task(obj.name, [obj], s, [obj], False))
    return out


def unique_receivers(obj: SceneObject) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the first vertex of each distinct (position, normal) pair, and each vertex's pair index.

    Exact float64 equality: UV-split copies of one input vertex are bit-identical after the transform, and
    rounding (to float32, say) would merge distinct vertices 3 mm apart 1e5 units from the origin.
    """
    rows = np.concatenate([obj.vertices, obj.normals], axis=1)
    _, first, inverse = np.unique(rows, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return first[order], rank[inverse.ravel()]


def occluder_scene(objects: list[SceneObject]) -> rays.RayScene:
    """One Embree scene of `objects`' world geometry, with their normals deciding front and back."""
    return rays.build_scene((o.vertices, o.faces, o.normals) for o in objects)


def bake(task: Task, jobs: int = 1, progress: Callable[[int], None] | None = None,
         scene: rays.RayScene | None = None) -> Result:
    """Bake one task: estimate AO at its unique receivers against its occluder scene, expand to vertices.

    `scene` is the task's occluder scene when the caller already built it (structural tasks share one).
    """
    start = time.perf_counter()
    obj = task.objects[0]
    scene = scene or occluder_scene(task.occluders)
    first, inverse = task.receivers
    key = sampling.object_key(task.settings.seed, task.name)
    corners = inverse[obj.faces]
    points, normals = obj.vertices[first], obj.normals[first]
    est = estimate(scene, points, normals, key, task.settings, jobs, progress,
                   _largest_faces(obj, corners, points, normals))
    filled, resolved = fill_from_neighbours(np.stack([est.ao, est.se], 1), ~est.inside, corners)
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


def fill_from_neighbours(values: np.ndarray, valid: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(values (n, k), valid (n,)) where each invalid row took the mean of its valid neighbours' rows along
    the edges of `faces` (m, 3), ring by ring inward; rows with no valid vertex in their part keep theirs
    and stay invalid."""
    if valid.all():
        return values, valid
    n = len(values)
    i = faces[:, [0, 1, 2, 1, 2, 0]].ravel()
    j = faces[:, [1, 2, 0, 0, 1, 2]].ravel()
    adjacency = sparse.csr_matrix((np.ones(len(i)), (i, j)), shape=(n, n))
    adjacency.data[:] = 1.0
    values, valid = values.astype(np.float64), valid.copy()
    while True:
        counts = adjacency @ valid.astype(np.float64)
        grow = ~valid & (counts > 0)
        if not grow.any():
            return values, valid
        values[grow] = (adjacency @ np.where(valid[:, None], values, 0.0))[grow] / counts[grow, None]
        valid |= grow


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


#: A task expected to cast at least this many rays is baked with all threads; smaller ones share them.
BIG_TASK_RAYS = 1 << 21


def bake_tasks(tasks: list[Task], jobs: int = 1, progress: Callable[[int], None] | None = None) -> list[Result]:
    """Bake several tasks, results in input order. Structural tasks share one Embree scene of all
    structural objects. Big tasks use every thread in turn; small ones (about one block of rays) run side
    by side, one thread each, so a level of many small props still keeps every core busy."""
    structural = next((t.occluders for t in tasks if t.structural), None)
    shared = occluder_scene(structural) if structural else None
    results: dict[int, Result] = {}
    small = []
    for i, t in enumerate(tasks):
        if estimate_rays(t) >= BIG_TASK_RAYS:
            results[i] = bake(t, jobs, progress, shared if t.structural else None)
        else:
            small.append(i)
    done = rays.parallel_map(lambda i: bake(tasks[i], 1, progress, shared if tasks[i].structural else None),
                             small, jobs)
    results.update(zip(small, done))
    return [results[i] for i in range(len(tasks))]
