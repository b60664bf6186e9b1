"""Bake tasks: which receivers a ray stage bakes together, against which occluders, under which cache key.

Receivers tagged `structural` are occluded by every structural object; all others by themselves alone
(self AO, Hill 2010: props carry their own AO, structures their mutual AO). A mesh instanced by several
nodes with the same shape (equal metric L^T L of the world linear part) is baked once for all of them.
"""
from __future__ import annotations

import functools
import weakref
from dataclasses import dataclass
from typing import Callable, TypeVar

import numpy as np
from scipy import sparse

from . import geometry
from .raytrace import rays
from .files import sha256_bytes
from .scene import Level, SceneObject
from .settings import as_dict


R = TypeVar("R")


@dataclass
class Task:
    """One bake of a stage: a receiver group (one object, or the instances of one mesh) against its occluders."""

    stage: str
    code_version: str
    name: str
    objects: list[SceneObject]
    settings: object
    occluders: list[SceneObject]
    structural: bool
    #: More input the stage's result depends on (the input UV1 a lightmap keeps), hashed into the key.
    key_extra: str = ""

    @functools.cached_property
    def key(self) -> str:
        """Cache key: stage and its code version, settings (but those its Settings class lists in
        JUDGED_AFTER: thresholds applied to a result, not inputs of it), receiver geometry and occluder-set
        geometry."""
        judged = getattr(type(self.settings), "JUDGED_AFTER", ())
        settings = sorted((k, v) for k, v in as_dict(self.settings).items() if k not in judged)
        parts = [self.stage, self.code_version, repr(settings), self.name,
                 self.subject.geometry_hash, self.key_extra] + [o.geometry_hash for o in self.scene_objects]
        return sha256_bytes("\0".join(parts).encode())

    @functools.cached_property
    def subject(self) -> SceneObject:
        """The object the stage bakes: the first receiver in world space when structural; a self-AO task's at
        the origin (`SceneObject.at_origin`), its only occluder too, so a moved prop keeps its key and its
        bytes, and its coordinates keep their precision however far from the origin it stands."""
        return self.objects[0] if self.structural else self.objects[0].at_origin

    @property
    def scene_objects(self) -> list[SceneObject]:
        """The occluders in the subject's frame: the structural set as it is, or the subject alone."""
        return self.occluders if self.structural else [self.subject]

    @functools.cached_property
    def receivers(self) -> tuple[np.ndarray, np.ndarray]:
        """`unique_vertices` of the subject, computed once per task (plan, bake and cache all ask)."""
        return unique_vertices(self.subject)


def same_shape(a: SceneObject, b: SceneObject) -> bool:
    """Whether two instances of a mesh have the same world shape up to a rigid motion (equal L^T L).

    The tolerance, 1e-5 relative, accepts float32-rounded rotations (glTF stores quaternions as float32)
    and changes AO far less than its sampling error.
    """
    ma, mb = a.linear.T @ a.linear, b.linear.T @ b.linear
    return bool(np.allclose(ma, mb, rtol=0.0, atol=1e-5 * np.abs(ma).max()))


#: Scenes of per-receiver occluder sets may hold this many times the structural triangles in all, or
#: NEAR_SETS_TRIANGLES if more (about 2 s of Embree builds), before all receivers share one scene.
NEAR_SETS_LIMIT = 4
NEAR_SETS_TRIANGLES = 1 << 20


def within(a: np.ndarray, b: np.ndarray, distance: float) -> bool:
    """Whether two boxes (2, 3) (min and max corners) come closer than `distance`, plus a margin for the
    rays' origin offset (256 float32 ULPs of the coordinates, `rays.offset_origins`; 1e-4 relative covers it)."""
    gap = np.maximum(0.0, np.maximum(b[0] - a[1], a[0] - b[1]))
    margin = 1e-4 * (1.0 + max(np.abs(a).max(), np.abs(b).max()))
    return bool(np.linalg.norm(gap) < distance + margin)


def group(level: Level, settings_for: Callable[[SceneObject], object], stage: str,
          version: Callable[[object], str], select: Callable[[SceneObject, object], bool] | None = None
          ) -> list[Task]:
    """The stage's tasks: objects carrying one of their settings' `receivers` tags (or those select(object,
    its settings) picks); instanced self-AO meshes share a task when their shapes match. version(settings):
    a task's code version (`bake.stage.Stage.version`).

    A structural receiver's occluders are the structural objects whose bounds come within its cutoff D of
    its own: nothing farther can be hit within D, and a point inside geometry is inside a closed piece that
    reaches it, so its AO is the same (but where far geometry is buried inside that piece, an inside ray
    now meets the piece's back face instead: the point counts as inside). Editing a building re-bakes only
    the structures near it. When the near sets' scenes would add up to more than NEAR_SETS_LIMIT times the
    structural triangles and more than NEAR_SETS_TRIANGLES (a D as wide as a big level), every structural
    receiver takes them all, in one shared scene.
    """
    def selected(obj: SceneObject, s) -> bool:
        return select(obj, s) if select is not None else bool(obj.tags & set(s.receivers))

    structural = [o for o in level.objects if "structural" in o.tags]
    bounds = {o.node: geometry.bounds(o.vertices) for o in structural}
    near_sets: dict[int, list[SceneObject]] = {}
    for obj in structural:
        s = settings_for(obj)
        if selected(obj, s):
            near_sets[obj.node] = [o for o in structural
                                   if o is obj or within(bounds[o.node], bounds[obj.node], s.distance)]
    distinct = {tuple(o.node for o in near): near for near in near_sets.values()}
    total = sum(len(o.faces) for near in distinct.values() for o in near)
    if total > max(NEAR_SETS_LIMIT * sum(len(o.faces) for o in structural), NEAR_SETS_TRIANGLES):
        near_sets = {node: structural for node in near_sets}
    out: list[Task] = []
    for obj in level.objects:
        s = settings_for(obj)
        if not selected(obj, s):
            continue
        if "structural" in obj.tags:
            out.append(Task(stage, version(s), obj.name, [obj], s, near_sets[obj.node], True))
            continue
        match = next((t for t in out if not t.structural and not obj.skinned and not t.objects[0].skinned
                      and t.objects[0].mesh == obj.mesh and t.settings == s and same_shape(t.objects[0], obj)),
                     None)
        if match:
            match.objects.append(obj)
        else:
            out.append(Task(stage, version(s), obj.name, [obj], s, [obj], False))
    return out


def unique_vertices(obj: SceneObject) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the first vertex of each distinct (position, normal) pair, and each vertex's pair index.

    Exact float64 equality: UV-split copies of one input vertex are bit-identical after the transform, and
    rounding (to float32, say) would merge distinct vertices 3 mm apart 1e5 units from the origin.
    """
    pair = geometry.positions(np.concatenate([obj.vertices, obj.normals], axis=1))
    first = np.full(pair.max(initial=-1) + 1, len(pair))
    np.minimum.at(first, pair, np.arange(len(pair)))
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return first[order], rank[pair]


def fill_from_neighbours(values: np.ndarray, valid: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(values (n, k), valid (n,)) where each invalid row took the mean of its valid neighbours' rows along
    `edges` (e, 2) (undirected), ring by ring inward; rows with no valid row connected keep theirs and stay
    invalid. Vertices use their mesh's edges, texels their chart's grid."""
    if valid.all():
        return values, valid
    n = len(values)
    i, j = np.concatenate([edges[:, 0], edges[:, 1]]), np.concatenate([edges[:, 1], edges[:, 0]])
    adjacency = sparse.csr_matrix((np.ones(len(i)), (i, j)), shape=(n, n))
    adjacency.data[:] = 1.0
    # Only the invalid rows and their neighbours take part: the rings read nothing else, and a small
    # graph makes each ring cheap (a lightmap's invalid texels are a few percent of its texels).
    near = np.flatnonzero(~valid | (adjacency @ (~valid).astype(np.float64) > 0))
    adjacency = adjacency[near][:, near]
    values, valid = values.astype(np.float64), valid.copy()
    part, known = values[near], valid[near]
    while True:
        counts = adjacency @ known.astype(np.float64)
        grow = ~known & (counts > 0)
        if not grow.any():
            values[near], valid[near] = part, known
            return values, valid
        part[grow] = (adjacency @ np.where(known[:, None], part, 0.0))[grow] / counts[grow, None]
        known |= grow


def face_edges(faces: np.ndarray) -> np.ndarray:
    """The three edges (3m, 2) of each triangle of faces (m, 3)."""
    return faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)


#: Each live object's `rays.faces_info`, by id (an entry leaves with its object): tasks whose occluders
#: overlap build scenes of the same objects, and the closed pieces of a big one cost as much as its BVH.
_FACES_INFO: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _faces_info(obj: SceneObject) -> tuple[np.ndarray, np.ndarray]:
    key = id(obj)
    got = _FACES_INFO.get(key)
    if got is None:
        got = _FACES_INFO[key] = rays.faces_info(obj.vertices, obj.faces, obj.normals)
        weakref.finalize(obj, _FACES_INFO.pop, key, None)
    return got


def occluder_scene(objects: list[SceneObject]) -> rays.RayScene:
    """One Embree scene of `objects`' world geometry, with their normals deciding front and back."""
    return rays.build_scene([(o.vertices, o.faces, o.normals) for o in objects],
                            info=[_faces_info(o) for o in objects])


#: A task expected to cast at least this many rays is baked with all threads; smaller ones share them.
BIG_TASK_RAYS = 1 << 21


def bake_all(tasks: list[Task], bake: Callable[..., R], estimate_rays: Callable[[Task], int], jobs: int = 1,
             progress: Callable[[int], None] | None = None) -> list[R]:
    """Bake several tasks with bake(task, jobs, progress, scene), results in input order. Structural tasks
    with the same occluder set share its Embree scene, built when the set's first task comes and freed after
    its last. A set with a big task bakes its big tasks with every thread in turn, then its small ones (about
    one block of rays) side by side; sets of small tasks only, and self-AO tasks, run side by side, one
    thread each, so many small props or buildings keep every core busy (at most `jobs` scenes in memory)."""
    groups: dict[tuple[int, ...] | None, list[int]] = {}
    for i, t in enumerate(tasks):
        groups.setdefault(tuple(o.node for o in t.occluders) if t.structural else None, []).append(i)
    big = {i for i, t in enumerate(tasks) if estimate_rays(t) >= BIG_TASK_RAYS}
    results: dict[int, R] = {}

    def run_unit(members: list[int], threads: int) -> None:
        """Bake tasks of one occluder set (or self-AO tasks) with one scene, `threads` each."""
        scene = occluder_scene(tasks[members[0]].occluders) if tasks[members[0]].structural else None
        for i in members:
            results[i] = bake(tasks[i], threads, progress, scene)

    units: list[list[int]] = []
    for key, members in groups.items():
        if key is None:
            units += [[i] for i in members if i not in big]
            for i in members:
                if i in big:
                    run_unit([i], jobs)
        elif any(i in big for i in members):
            scene = occluder_scene(tasks[members[0]].occluders)
            for i in members:
                if i in big:
                    results[i] = bake(tasks[i], jobs, progress, scene)
            small = [i for i in members if i not in big]
            results.update(zip(small, rays.parallel_map(lambda i: bake(tasks[i], 1, progress, scene), small, jobs)))
            scene = None  # freed before the next set's scene is built
        else:
            units.append(members)
    rays.parallel_map(lambda unit: run_unit(unit, 1), units, jobs)
    return [results[i] for i in range(len(tasks))]
