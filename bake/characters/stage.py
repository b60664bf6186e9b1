"""character_ao stage: ellipsoids on each `character` object's primary bones (`ellipsoids`), the unit
sphere's zonal-harmonics table (`table`) written once per bake, and the measured error of the analytic
proxy: its AO around the character against Embree AO from the character's own mesh.
"""
from __future__ import annotations

import functools
import json
import time
from dataclasses import dataclass
from pathlib import Path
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
from . import ellipsoids as ellipsoids_mod, occlusion, table as table_mod
from .ellipsoids import Ellipsoid

NAME = "character_ao"
#: Where the table and the characters' ellipsoids are written, inside OUT.
FOLDER = "characters"
TABLE_FILE = "zh_table.exr"
#: Points around a character where the proxy's AO is checked against Embree, on the floor and in the air.
CHECK_POINTS = 256


@dataclass(frozen=True)
class Settings:
    """character_ao parameters (pipeline.yaml `stages.character_ao`, or `extras.bake.character_ao`)."""

    #: Tags whose objects get ellipsoids.
    receivers: tuple[str, ...] = ("character",)
    #: Texels of the 1D table (>= 256).
    table_size: int = 256
    #: Which table to write: "zh" (2-band projection), "fit" (least squares to the exact form factor), or
    #: "auto" (the one with the smaller RMS error against the exact form factor).
    table_variant: str = "auto"
    #: How a receiver meets an ellipsoid: "cone" (its exact tangent cone's solid angle) or "unit_sphere".
    mapping: str = "cone"
    #: How a part's ellipsoid is fitted (`ellipsoids`): "inertia" (the solid's equivalent ellipsoid of
    #: inertia) or "cover" (enclosing `coverage` of its surface area).
    fit: str = "inertia"
    #: With fit "cover": the fraction of a part's surface area its ellipsoid holds.
    coverage: float = 0.9
    #: A bone is primary when its ellipsoid holds at least this share of the character's ellipsoid volume.
    min_volume: float = 0.01
    #: Primary bones by joint node name instead (empty: by min_volume).
    bones: tuple[str, ...] = ()
    #: Embree rays per check point (the error figures), and their seed.
    check_samples: int = 256
    seed: int = 0

    def __post_init__(self):
        if not 256 <= self.table_size <= 65536:
            raise ValueError(f"'table_size' must be in [256, 65536], got {self.table_size}")
        if self.table_variant not in ("auto",) + table_mod.VARIANTS:
            raise ValueError(f"'table_variant' must be auto, zh or fit, got {self.table_variant!r}")
        if self.mapping not in occlusion.MAPPINGS:
            raise ValueError(f"'mapping' must be one of {list(occlusion.MAPPINGS)}, got {self.mapping!r}")
        if self.fit not in ellipsoids_mod.RULES:
            raise ValueError(f"'fit' must be one of {list(ellipsoids_mod.RULES)}, got {self.fit!r}")
        if not 0 < self.coverage <= 1:
            raise ValueError(f"'coverage' must be in (0, 1], got {self.coverage}")
        if not 0 <= self.min_volume < 1:
            raise ValueError(f"'min_volume' must be in [0, 1), got {self.min_volume}")
        if not 16 <= self.check_samples <= estimator.MAX_SAMPLES:
            raise ValueError(f"'check_samples' must be in [16, {estimator.MAX_SAMPLES}], got {self.check_samples}")


@dataclass
class Result(Cost):
    """One character's ellipsoids (world, level pose), the fraction of all its vertices inside one, and
    the check of the proxy's AO against Embree (`check`)."""

    ellipsoids: list[Ellipsoid]
    covered: float
    check: dict

    def row(self) -> Row:
        """Per character: its ellipsoids and bones, the share of its vertices inside one, the least part
        coverage; the proxy is analytic, so no noise of its own: its representation error (`check_error`)."""
        return Row({"ellipsoids": len(self.ellipsoids), "bones": [e.bone for e in self.ellipsoids],
                    "vertices_covered": self.covered,
                    "part_coverage_min": min((e.coverage for e in self.ellipsoids), default=0.0)},
                   representation=self.check)


@functools.lru_cache(maxsize=4)
def table(size: int, variant: str) -> tuple[np.ndarray, str, dict]:
    """(the table (size, 2), the variant written, errors of both against the exact form factor, with the
    written table's float32 storage error and what half floats would add): computed once per process."""
    built = {v: table_mod.build(size, v) for v in table_mod.VARIANTS}
    errs = {v: table_mod.errors(t) for v, t in built.items()}
    chosen = min(table_mod.VARIANTS, key=lambda v: errs[v]["rms"]) if variant == "auto" else variant
    tab = built[chosen]
    # The file stores 32-bit floats; a half-float copy (what a GPU texture might hold) would err by this.
    errs["float32_storage"] = float(np.abs(tab.astype(np.float32).astype(np.float64) - tab).max())
    errs["half_float_storage"] = float(np.abs(tab.astype(np.float16).astype(np.float64) - tab).max())
    return tab, chosen, errs


def tasks(level: Level, settings_for: Callable[[SceneObject], Settings]) -> list[Task]:
    """One task per character object (skinned objects are never instanced); its occluder is itself. The
    table is one per bake: its settings cannot differ between objects."""
    out = tasks_mod.group(level, settings_for, NAME, STAGE.version)
    for t in out[1:]:
        first = out[0].settings
        if (t.settings.table_size, t.settings.table_variant) != (first.table_size, first.table_variant):
            raise BakeError(f"{t.name}: extras.bake.character_ao sets table_size or table_variant; the table is "
                            f"one per bake, set them in stages.character_ao")
    for t in out:  # ellipsoids are fitted and kept in world space: a moved (unskinned) character is another
        t.key_extra = sha256_bytes(t.objects[0].translation.tobytes())
    return out


def _check_points(obj: SceneObject, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Half on the floor (the character's lowest point) within its footprint grown by its height, normal +y;
    half in the air around it (its box grown by half its height), random normals."""
    lo, hi = obj.vertices.min(axis=0), obj.vertices.max(axis=0)
    h = float(hi[1] - lo[1]) or float(np.ptp(obj.vertices, axis=0).max())
    k = CHECK_POINTS // 2
    floor = np.c_[rng.uniform(lo[0] - h, hi[0] + h, k), np.full(k, lo[1]), rng.uniform(lo[2] - h, hi[2] + h, k)]
    air = rng.uniform(lo - h / 2, hi + h / 2, (CHECK_POINTS - k, 3))
    normals = np.concatenate([np.tile([0.0, 1.0, 0.0], (k, 1)), rng.normal(size=(CHECK_POINTS - k, 3))])
    return np.concatenate([floor, air]), normals / np.linalg.norm(normals, axis=1, keepdims=True)


def check_error(obj: SceneObject, ells: list[Ellipsoid], tab: np.ndarray, s: Settings) -> tuple[dict, int]:
    """The proxy's AO (binary, unbounded, as the table) at CHECK_POINTS points around the character against
    Embree's hemisphere AO from its mesh (`estimator.estimate`); points inside the mesh or an ellipsoid are
    left out. ({points, mean, p95, max of |proxy - AO|, mean_se of the reference}, rays cast)."""
    rng = np.random.default_rng(s.seed)
    points, normals = _check_points(obj, rng)
    scene = tasks_mod.occluder_scene([obj])
    truth = estimator.estimate(scene, points, normals, sampling.object_key(s.seed, obj.name + "\0check"),
                               estimator.RaySettings(samples=s.check_samples, seed=s.seed))
    ok = ~truth.inside
    for e in ells:
        ok &= ~e.inside(points)
    if not ok.any():
        return error_figures(np.zeros(0), np.zeros(0)), truth.rays
    diff = occlusion.ao(ells, tab, points[ok], normals[ok], s.mapping) - truth.ao[ok]
    return error_figures(diff, truth.se[ok]), truth.rays


def bake(task: Task, jobs: int = 1, progress: Callable[[int], None] | None = None,
         scene: rays.RayScene | None = None) -> Result:
    """Fit one character's ellipsoids and check them."""
    start = time.perf_counter()
    obj, s = task.objects[0], task.settings
    ells = ellipsoids_mod.character_ellipsoids(obj, s.fit, s.coverage, s.min_volume, s.bones)
    warnings = []
    missing = sorted(set(s.bones) - {e.bone for e in ells})
    if missing:
        warnings.append(f"{obj.name}: bones {missing} dominate fewer than 2 triangles or are not joints of its skin")
    if not ells:
        raise BakeError(f"{obj.name}: no primary bone (try a lower character_ao.min_volume)")
    inside = np.zeros(len(obj.vertices), bool)
    for e in ells:
        inside |= e.inside(obj.vertices)
    check, cast = check_error(obj, ells, table(s.table_size, s.table_variant)[0], s)
    if progress:
        progress(cast)
    return Result(ells, float(inside.mean()), check, rays=cast, seconds=time.perf_counter() - start,
                  warnings=warnings)


def estimate_rays(task: Task) -> int:
    return CHECK_POINTS * (sampling.REPLICATES * estimator.RaySettings(samples=task.settings.check_samples).net_size
                           + estimator.INSIDE_RAYS)


def bake_tasks(tasks: list[Task], jobs: int = 1, progress: Callable[[int], None] | None = None) -> list[Result]:
    return tasks_mod.bake_all(tasks, bake, estimate_rays, jobs, progress)


def result_bytes(result: Result) -> bytes:
    """Cache bytes (`files.npy_bundle`): bones, joints, coverage, check and warnings as JSON; centres,
    rotations and radii as arrays."""
    ells = result.ellipsoids
    meta = {"bones": [e.bone for e in ells], "joints": [e.joint for e in ells],
            "coverage": [e.coverage for e in ells], "covered": result.covered, "check": result.check,
            "warnings": result.warnings}
    return npy_bundle(meta, [np.array([e.centre for e in ells]).reshape(-1, 3),
                             np.array([e.rotation for e in ells]).reshape(-1, 3, 3),
                             np.array([e.radii for e in ells]).reshape(-1, 3)])


def load_result(task: Task, data: bytes) -> Result:
    meta, (centres, rotations, radii) = read_npy_bundle(data, 3, f"{task.name}: cached ellipsoids")
    ells = [Ellipsoid(b, j, c, r, rr, cov) for b, j, c, r, rr, cov in
            zip(meta["bones"], meta["joints"], centres, rotations, radii, meta["coverage"])]
    return Result(ells, meta["covered"], meta["check"], cached=True, warnings=meta["warnings"])


def _in_frame(e: Ellipsoid, to_frame: np.ndarray) -> dict:
    """The ellipsoid mapped by a 4x4 affine map: centre, rotation (rows of a 3x3, columns = axes) and radii
    (from the eigen-decomposition of L L^T, exact for any linear part L = A R diag(r))."""
    lin = to_frame[:3, :3] @ e.rotation * e.radii
    lam, axes = np.linalg.eigh(lin @ lin.T)
    if np.linalg.det(axes) < 0:
        axes[:, 0] = -axes[:, 0]
    return {"centre": (to_frame[:3, :3] @ e.centre + to_frame[:3, 3]).tolist(), "rotation": axes.tolist(),
            "radii": np.sqrt(np.maximum(lam, 0.0)).tolist()}


def outputs(rows: list[tuple[Task, Result]], context: Context) -> Outputs:
    """The stage's outputs, paths relative to OUT: `characters/zh_table.exr` (one row, float R = a, G = b;
    header: variant, both errors, the x rule) and `characters/<stem>.json` per character (`files.file_stems`);
    and the table's manifest entry."""
    settings, folder = context.settings, FOLDER
    stems = file_stems([t.name for t, _ in rows])
    tab, variant, errs = table(settings.table_size, settings.table_variant)
    header = {**context.exr_attributes(), "bake_table_variant": variant,
              "bake_table_x": "texel i of N at x = sin^2(alpha) = 1/d^2 = i/(N-1); R = a(x), G = b(x); "
                              "O = clamp(a + b n.s, 0, 1)",
              "bake_table_errors": canonical_json(errs).decode().strip()}
    out = {f"{folder}/{TABLE_FILE}": images.exr_bytes({"R": tab[None, :, 0], "G": tab[None, :, 1]}, header,
                                                       half=False)}
    for task, res in rows:
        obj = task.objects[0]
        entries = []
        for e in res.ellipsoids:
            try:
                if obj.skin is not None and e.joint >= 0:
                    to_local = np.linalg.inv(obj.skin.joint_worlds[e.joint])
                    bind = np.linalg.inv(obj.skin.inverse_binds[e.joint]) @ to_local
                else:
                    to_local = np.linalg.inv(affine(obj.linear, obj.translation))
                    bind = np.eye(4)
            except np.linalg.LinAlgError:
                raise BakeError(f"{obj.name}: joint {e.bone} has a singular world or inverse bind matrix") from None
            entries.append({"bone": e.bone, "joint": e.joint, "coverage": e.coverage,
                            "local": _in_frame(e, to_local), "world": _in_frame(e, np.eye(4)),
                            "world_bind": _in_frame(e, bind)})
        out[f"{folder}/{stems[obj.name]}.json"] = canonical_json({
            "object": obj.name, "table": TABLE_FILE, "mapping": task.settings.mapping, "ellipsoids": entries,
            "space": "local: the bone's joint frame (the object's frame without a skin); world: the level's "
                     "pose; world_bind: the bind pose; rotation columns are the axes, radii along them"})
    return Outputs(out, {"table": {"file": f"{folder}/{TABLE_FILE}", "size": settings.table_size,
                                   "variant": variant, "errors": errs}})


def load(path: Path) -> tuple[list[Ellipsoid], np.ndarray, str]:
    """(ellipsoids in world space at the level's pose, the table (N, 2), the mapping) from a character's
    JSON sidecar and the table EXR it names."""
    path = Path(path)
    meta = json.loads(path.read_text())
    channels, _ = images.read_exr(path.parent / meta["table"])
    tab = np.stack([channels["R"][0], channels["G"][0]], axis=1).astype(np.float64)
    ells = [Ellipsoid(e["bone"], e["joint"], np.array(e["world"]["centre"]), np.array(e["world"]["rotation"]),
                      np.array(e["world"]["radii"]), e["coverage"]) for e in meta["ellipsoids"]]
    return ells, tab, meta["mapping"]


STAGE = Stage(NAME, __name__, Settings, tasks, bake_tasks, estimate_rays, result_bytes, load_result, outputs,
              folder=FOLDER, patterns=("*.exr", "*.json"), counts=("ellipsoids",))
