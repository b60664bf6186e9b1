"""occluders stage: the level's occluder mesh for HZB culling (Hill 2010: "artists tag structural meshes,
then we weld them all up, possibly simplify and convert to fixed-size chunks"). Sources: objects tagged
`structural` or `occluder`, less those tagged `no_occluder`, welded (`weld`), buried triangles dropped,
parts simplified and proven conservative (`simplify`), cut into chunks of K triangles (`chunks`).
Outputs OUT/occluders/occluders.glb (one mesh; chunk k is index range [3Kk, 3K(k+1))) and occluders.json.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..ao import estimator
from ..formats import gltf
from ..raytrace import rays
from .. import tasks as tasks_mod
from ..visibility import views as views_mod
from ..files import canonical_json, npy_bundle, read_npy_bundle
from ..scene import Level, SceneObject, add_mesh, vertex_normals
from ..stage import Context, Cost, Outputs, Row, Stage
from ..tasks import Task
from . import chunks, proxies as proxies_mod, select as select_mod, simplify as simplify_mod, weld as weld_mod

NAME = "occluders"
#: Where the occluder mesh is written, inside OUT.
FOLDER = "occluders"


@dataclass(frozen=True)
class Settings:
    """occluders parameters (pipeline.yaml `stages.occluders`)."""

    #: Tags whose objects are occluder sources.
    sources: tuple[str, ...] = ("structural", "occluder")
    #: Tags that keep an object out, whatever else it carries.
    exclude: tuple[str, ...] = ("no_occluder",)
    #: Vertices closer than this (world units) are merged.
    weld_tolerance: float = 1e-3
    #: Keep only the pieces whose absence would let the HZB see farther in sample views (`select`); false:
    #: keep every piece.
    select: bool = True
    #: Sample views the pieces are ranked from (eye height over the ground; not validation's cameras).
    select_views: int = 96
    #: The pieces kept hold this share of the critical pixels in those views, the most per triangle first.
    select_share: float = 0.9
    #: HZB tile (sample-view pixels, a power of 2) whose farthest depth a piece's absence must increase for
    #: its pixel to be critical: larger tiles value only what completes the cover of bigger screen areas.
    select_tile: int = 16
    #: Simplification of the kept triangles (meshoptimizer, proven per part, `simplify.MODES`): "exact"
    #: merges coplanar regions only; "bounded" also moves surfaces within half the tolerance; "none".
    simplify: str = "exact"
    #: Largest distance an occluder surface may stand in front of the visual surface (world units).
    conservative_tolerance: float = 0.05
    #: Triangles per chunk (K).
    chunk_triangles: int = 128
    #: Drop triangles buried inside closed geometry.
    drop_buried: bool = True
    #: Closed pieces costing more than a box occlude as the box found inside them (`proxies`), when it keeps
    #: enough of their silhouette and passes the proof.
    proxies: bool = True
    seed: int = 0

    def __post_init__(self):
        if not 0 <= self.weld_tolerance < math.inf:
            raise ValueError(f"'weld_tolerance' must be a finite number >= 0, got {self.weld_tolerance}")
        if self.simplify not in simplify_mod.MODES:
            raise ValueError(f"'simplify' must be one of {list(simplify_mod.MODES)}, got {self.simplify!r}")
        if not 0 < self.select_share <= 1:
            raise ValueError(f"'select_share' must be in (0, 1], got {self.select_share}")
        if self.select_tile not in [1 << k for k in range(8)]:
            raise ValueError(f"'select_tile' must be a power of 2 in [1, 128], got {self.select_tile}")
        if not 1 <= self.select_views <= 4096:
            raise ValueError(f"'select_views' must be in [1, 4096], got {self.select_views}")
        if not 0 < self.conservative_tolerance < math.inf:
            raise ValueError(f"'conservative_tolerance' must be a finite number > 0, got {self.conservative_tolerance}")
        if not 1 <= self.chunk_triangles <= 65536:
            raise ValueError(f"'chunk_triangles' must be in [1, 65536], got {self.chunk_triangles}")


@dataclass
class Result(Cost):
    """The chunked occluder mesh (vertices, faces padded to whole chunks), per-chunk bounds, and stats."""

    vertices: np.ndarray
    faces: np.ndarray
    bounds: np.ndarray
    stats: dict

    def row(self) -> Row:
        """The mesh's statistics (triangles before and after, parts, worst violation, chunks)."""
        return Row(dict(self.stats))


def tasks(level: Level, settings_for: Callable[[SceneObject], Settings]) -> list[Task]:
    """One task for the whole level: every source object, welded together (settings are the level's)."""
    chosen = []
    for obj in level.objects:
        s = settings_for(obj)
        if obj.tags & set(s.sources) and not obj.tags & set(s.exclude):
            chosen.append(obj)
    if not chosen:
        return []
    s = settings_for(chosen[0])
    return [Task(NAME, STAGE.version(s), NAME, chosen, s, chosen, True)]


def bake(task: Task, jobs: int = 1, progress: Callable[[int], None] | None = None,
         scene: rays.RayScene | None = None) -> Result:
    """Choose the pieces the HZB would see past without (`select`), weld them, drop buried triangles,
    simplify and prove each part, chunk (module docstring)."""
    start = time.perf_counter()
    s = task.settings
    objs = task.objects
    offsets = np.cumsum([0] + [len(o.vertices) for o in objs[:-1]])
    verts = np.concatenate([o.vertices for o in objs])
    faces = np.concatenate([o.faces + off for o, off in zip(objs, offsets)])
    visual = scene or tasks_mod.occluder_scene(objs)
    piece = weld_mod.parts(faces, len(verts))
    warnings = []
    keep = np.ones(int(piece.max(initial=-1)) + 1, bool)
    sample_views = views_mod.cameras(visual, verts.min(axis=0), verts.max(axis=0), s.select_views, s.seed + 1)
    views_found = len(sample_views)
    cost = simplify_mod.piece_triangles(verts, faces, piece) if s.proxies or (s.select and views_found) else None
    boxes, boxed = _proxies(visual, verts, faces, piece, cost, s, sample_views, jobs) if s.proxies \
        else (np.zeros((len(keep), 2, 3)), None)
    if s.select and views_found:
        if boxed is not None:
            cost = np.where(boxed, proxies_mod.BOX_TRIANGLES, cost)
        keep = select_mod.choose(visual, verts, faces, piece, sample_views, s.select_tile, s.select_share,
                                 jobs, cost)
    elif s.select:  # nothing to rank by: every piece stays (leaving them in is what the stage did without choosing)
        warnings.append("occluders: no sample view found over the level's ground: every piece kept")
    as_box = keep & boxed if boxed is not None else np.zeros(len(keep), bool)
    faces = faces[(keep & ~as_box)[piece]]
    selected = len(faces) + proxies_mod.BOX_TRIANGLES * int(as_box.sum())
    extent = float(np.ptp(verts, axis=0).max())
    tolerance = min(s.weld_tolerance, 1e-3 * extent)
    if tolerance != s.weld_tolerance:
        warnings.append(f"occluders: weld_tolerance {s.weld_tolerance:g} is large for a level {extent:.3g} units "
                        f"across; welded within {tolerance:.3g} instead")
    v, f, moved = weld_mod.weld(verts, faces, tolerance) if len(faces) else (verts[:0], faces, 0.0)
    welded = len(f)
    cast = 0
    if s.drop_buried and len(f):
        hidden = weld_mod.buried(v, f, visual, s.seed, jobs=jobs)
        cast += 2 * len(f) * estimator.INSIDE_RAYS
        f = f[~hidden]
    part = weld_mod.parts(f, len(v))
    simp = simplify_mod.simplify(v, f, part, visual, s.conservative_tolerance, sample_views, select_mod.SIZE,
                                 s.simplify, jobs, moved)
    if progress:
        progress(cast)
    used, local = np.unique(simp.faces, return_inverse=True)
    box_v, box_f = proxies_mod.box_mesh(boxes[as_box])
    out_v, out_f = np.concatenate([v[used], box_v]), np.concatenate([local.reshape(-1, 3), box_f + len(used)])
    padded, bounds, pad = chunks.chunk(out_v, out_f, s.chunk_triangles)
    empty = None if len(out_f) else ("no source piece hides anything in the sample views" if s.select and
                                     selected == 0 else "no occluder triangles left")
    if empty:
        warnings.append(f"occluders: {empty}: the occluder set is empty")
    stats = {"sources": [o.name for o in objs], "triangles_before": int(len(piece)),
             "pieces": int(piece.max(initial=-1) + 1), "views": views_found,
             "pieces_selected": int(np.count_nonzero(keep)), "proxies": int(as_box.sum()),
             "proxies_offered": int(boxed.sum()) if boxed is not None else 0,
             "triangles_selected": int(selected), "triangles_welded": int(welded),
             "buried_dropped": int(welded - len(f)), "parts": int(len(simp.before)),
             "triangles_after": int(len(out_f)), "reduction": float(len(out_f) / max(len(piece), 1)),
             "parts_kept_whole": int(np.count_nonzero((simp.tries == 0) & (simp.before > 0))),
             "parts_resimplified": int(np.count_nonzero(simp.tries > 1)),
             "worst_violation": float(simp.violation.max(initial=0.0)), "tolerance": s.conservative_tolerance,
             "chunks": int(len(bounds)), "chunk_triangles": s.chunk_triangles, "padding_triangles": int(pad),
             "chunk_fill": float(len(out_f) / max(len(padded), 1)), "empty": empty}
    return Result(out_v, padded, bounds, stats, rays=cast, seconds=time.perf_counter() - start,
                  warnings=warnings)


def _proxies(visual: rays.RayScene, verts: np.ndarray, faces: np.ndarray, piece: np.ndarray, cost: np.ndarray,
             s: Settings, sample_views: list[np.ndarray], jobs: int) -> tuple[np.ndarray, np.ndarray]:
    """(per piece: its inner box (pieces, 2, 3) world, whether it is offered): closed pieces (every face on
    a closed surface of the visual scene, whose faces are `faces` in order) costing (`cost` triangles) more
    than a box."""
    count = int(piece.max(initial=-1)) + 1
    closed = np.ones(count, bool)
    np.logical_and.at(closed, piece, visual.piece >= 0)
    lo = np.full((count, 3), np.inf)
    hi = np.full((count, 3), -np.inf)
    corner = verts[faces]
    np.minimum.at(lo, piece, corner.min(axis=1))
    np.maximum.at(hi, piece, corner.max(axis=1))
    boxes = np.stack([lo, hi], axis=1)
    boxed = np.zeros(count, bool)
    candidates = np.flatnonzero(closed & (cost > proxies_mod.BOX_TRIANGLES))
    if len(candidates):
        inner, ok = proxies_mod.inner_boxes(visual, boxes[candidates], s.conservative_tolerance, jobs,
                                            sample_views, select_mod.SIZE)
        boxes[candidates] = inner
        boxed[candidates[ok]] = True
    return boxes, boxed


def estimate_rays(task: Task) -> int:
    return 2 * sum(len(o.faces) for o in task.objects) * estimator.INSIDE_RAYS


def bake_tasks(tasks: list[Task], jobs: int = 1, progress: Callable[[int], None] | None = None) -> list[Result]:
    return [bake(t, jobs, progress) for t in tasks]


def result_bytes(result: Result) -> bytes:
    return npy_bundle({"stats": result.stats, "warnings": result.warnings},
                      [result.vertices, result.faces, result.bounds])


def load_result(task: Task, data: bytes) -> Result:
    meta, (v, f, b) = read_npy_bundle(data, 3, f"{task.name}: cached occluders")
    return Result(v, f, b, meta["stats"], cached=True, warnings=meta["warnings"])


def outputs(rows: list[tuple[Task, Result]], context: Context) -> Outputs:
    """`occluders/occluders.glb` (one mesh, positions and the chunked indices) and `occluders/occluders.json`
    of the level's one occluder task."""
    (_, result), = rows
    v, f = result.vertices, result.faces
    st = result.stats
    meta = {"chunk_triangles": st["chunk_triangles"], "chunks": st["chunks"],
            "index_ranges": "chunk k is indices [3 K k, 3 K (k + 1)); padding triangles repeat one vertex",
            "chunk_bounds": result.bounds.tolist(), "sources": st["sources"],
            "triangles_before": st["triangles_before"], "triangles_after": st["triangles_after"],
            "padding_triangles": st["padding_triangles"], "worst_violation": st["worst_violation"],
            "conservative_tolerance": st["tolerance"], "empty": st["empty"]}
    files = {f"{FOLDER}/occluders.json": canonical_json(meta)}
    if len(f):  # an empty set is the sidecar alone, saying why (glTF has no empty mesh)
        w = gltf.Writer()
        add_mesh(w, "occluders", v, f, normals=vertex_normals(v, f))
        files[f"{FOLDER}/occluders.glb"] = w.glb()
    return Outputs(files)


STAGE = Stage(NAME, __name__, Settings, tasks, bake_tasks, estimate_rays, result_bytes, load_result, outputs,
              idle=lambda s: f"no objects tagged {', '.join(s.sources)}", folder=FOLDER, patterns=("occluders.*",))
