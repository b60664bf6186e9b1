"""lightmap_ao stage: AO baked into lightmap texels of structural meshes (Hill 2010 bakes them "like lightmaps").

Per object (`bake.tasks`): xatlas charts in the object's own texel rectangle (`charts`), conservative
rasterization into covered texels (`raster`), then the shared RQMC estimator (`bake.ao.estimator`) with each
ray's origin spread over its texel's footprint on the surface, the normal there, and the direction: one
4D Owen-scrambled Sobol net per replicate (dimensions 0-1 direction, 2-3 position), shifted per texel and
replicate. A texel value is thus the AO averaged over its footprint. Texels whose probe rays mostly hit
closed back faces are inside geometry: they cast no AO rays and are filled from their chart (`fill`); in
the others some of whose probe rays started inside (a texel under a wall's base), AO rays that start
inside are left out; the rest (nearly all) take bounded occlusion queries. Texels partly under an open
piece take their open part's AO (`straddle`); the valid texels are denoised within their charts
(`denoise`); then dilation into the padding, and least-squares seam reduction (`seams`). Rectangles go onto shared pages
at write time (`pages`).
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..ao import estimator, inside, sampling, surface
from ..formats import images
from ..raytrace import rays
from .. import tasks as tasks_mod
from ..files import BakeError, npy_bundle, read_npy_bundle, sha256_bytes
from ..scene import Level, SceneObject
from ..settings import as_dict
from ..stage import Context, Cost, GlbPart, MeshEdit, Outputs, Row, Stage
from ..tasks import Task
from . import charts, denoise, fill, glb, pages, raster, seams, straddle

NAME = "lightmap_ao"
#: Where the pages are written, inside OUT.
FOLDER = "lightmaps"
#: Texel flags in a result's `flags` image.
COVERED, INVALID, UNRESOLVED, PADDING = 1, 2, 4, 8
#: One net point whose direction is the normal (u1 = 0: `sampling._local_directions`) and whose footprint
#: point is the median of the texel's area (0.5, 0.5): a texel's receiver for the shared-direction backends.
_MEDIAN = np.array([[0.0, 0.0, 0.5, 0.5]])
#: Largest page side: 16384 is the largest texture every current GPU API guarantees.
MAX_PAGE = 16384


@dataclass(frozen=True)
class Settings(estimator.RaySettings):
    """lightmap_ao parameters (pipeline.yaml `stages.lightmap_ao`, or `extras.bake.lightmap_ao` per object).

    `inside_threshold`: a texel whose 16 probe rays (from points of its footprint, unbounded) hit closed
    back faces more often than this is inside geometry; it is filled from its chart's valid texels. In the
    others, AO rays that start inside geometry (a closed back face first) are left out, so a texel partly
    under a wall reads the AO of its free part, not a dark line (None: no inside handling at all).
    """

    #: Tags whose objects get lightmaps.
    receivers: tuple[str, ...] = ("structural",)
    #: Texel density, texels per world unit (per side).
    texels_per_unit: float = 6.0
    #: Rays per texel per pass: a texel's value is its footprint's mean AO, whose noise at 64 rays is well
    #: below what 6 texels per unit can represent (docs/measurements.md, "the lightmap defaults").
    samples: int = 64
    #: Largest side of one object's texel rectangle; a bigger object is split over pieces of this side.
    max_resolution: int = 1024
    #: Most texels one object's surface may take at `texels_per_unit`; more lowers its density, with a
    #: warning and a flag (None: no budget; the memory check still refuses what cannot fit).
    max_texels: int | None = None
    #: Side of the shared atlas pages (a page shrinks to the power of two its content needs).
    page_size: int = 1024
    #: Texels of space around every chart, dilated so bilinear taps and mips never read unbaked texels.
    padding: int = 2
    #: Smooth the texels' noise within each chart, guided by their SE (`bake.lightmaps.denoise`).
    denoise: bool = True
    #: Keep the input's TEXCOORD_1 islands as the charts (scaled to the density and repacked).
    use_existing_uvs: bool = False
    #: Texel density of the props vertex_ao hands over (too coarse for vertex AO: `vertex_ao.coarse`).
    props_texels_per_unit: float = 16.0
    #: Held-out surface points where the representation error (bilinear texel reads against traced AO) is
    #: measured, traced with `samples` rays each.
    check_points: int = 1024
    #: Representation RMS above which an object is flagged (`flags`; None: never).
    max_error: float | None = 0.08

    #: Settings applied to a baked result (`flags`), not in the cache key: changing them re-bakes nothing.
    JUDGED_AFTER = ("max_error",)

    def __post_init__(self):
        super().__post_init__()
        for name in ("texels_per_unit", "props_texels_per_unit"):
            if not 0 < getattr(self, name) < math.inf:
                raise ValueError(f"'{name}' must be a finite number > 0, got {getattr(self, name)}")
        if self.max_texels is not None and not 1 <= self.max_texels <= 1 << 34:
            raise ValueError(f"'max_texels' must be in [1, 2^34] or null, got {self.max_texels}")
        if self.max_error is not None and not 0 < self.max_error <= 1:
            raise ValueError(f"'max_error' must be in (0, 1] or null, got {self.max_error}")
        if not 16 <= self.check_points <= 1 << 20:
            raise ValueError(f"'check_points' must be in [16, {1 << 20}], got {self.check_points}")
        if not 16 <= self.page_size <= MAX_PAGE or self.page_size & (self.page_size - 1):
            raise ValueError(f"'page_size' must be a power of two in [16, {MAX_PAGE}] (mipmapped), "
                             f"got {self.page_size}")
        if not 1 <= self.padding <= 64:
            raise ValueError(f"'padding' must be in [1, 64] (bilinear taps need 1), got {self.padding}")
        if not 4 * self.padding < self.max_resolution <= self.page_size:
            raise ValueError(f"'max_resolution' must be in ({4 * self.padding}, page_size = {self.page_size}], "
                             f"got {self.max_resolution}")


@dataclass
class Result(Cost):
    """One object's lightmap rectangle and its cost.

    layout: charts and UVs (texel units of the rectangle); image (h, w) float32 final AO; flags (h, w)
    uint8 (COVERED, INVALID found inside geometry, UNRESOLVED: its chart had no valid texel, PADDING:
    dilated); per covered texel (ids y * w + x, ascending): se and samples (the rays that counted: those
    that started outside geometry). stats: zero-area UV triangles, seam discontinuity before and after;
    warnings: density clamps;
    phases: seconds per phase of this run's bake (empty when cached); representation: the error at held-out
    surface points (`check_error`).
    """

    layout: charts.Layout
    image: np.ndarray
    flags: np.ndarray
    texels: np.ndarray
    se: np.ndarray
    samples: np.ndarray
    stats: dict
    phases: dict = field(default_factory=dict)
    representation: dict = field(default_factory=dict)

    def row(self) -> Row:
        """Per object: texels, charts, density, inside-geometry texels found, filled from their chart and
        unresolved (their chart had none valid), seams before and after, phase times; the noise per texel."""
        flags = self.flags
        invalid = np.count_nonzero(flags & INVALID)
        unresolved = np.count_nonzero(flags & UNRESOLVED)
        return Row({"texels": self.receivers, "width": int(flags.shape[1]), "height": int(flags.shape[0]),
                "charts": int(len(np.unique(self.layout.chart[self.layout.chart >= 0]))),
                "texels_per_unit": self.layout.density,
                "samples": float(self.samples.mean()) if self.samples.size else 0.0,
                "mean_ao": float(self.ao.mean()) if self.receivers else 1.0,
                "invalid_found": int(invalid), "invalid_filled": int(invalid - unresolved),
                "invalid_unresolved": int(unresolved),
                "padding_texels": int(np.count_nonzero(flags & PADDING)),
                "zero_area_uv_faces": self.stats["zero_area_uv_faces"],
                "covered_faces": self.stats["covered_faces"], "straddling_texels": self.stats["straddling_texels"],
                "seams_before": self.stats["seams_before"], "seams_after": self.stats["seams_after"],
                "phase_seconds": self.phases}, noise=self.se, representation=self.representation)

    @property
    def receivers(self) -> int:
        return len(self.texels)

    @property
    def ao(self) -> np.ndarray:
        """Final AO of the covered texels."""
        return self.image.ravel()[self.texels]


def tasks(level: Level, settings_for: Callable[[SceneObject], Settings], handed: list[Task] = ()) -> list[Task]:
    """The level's lightmap tasks (`bake.tasks.group`), and one per task vertex_ao hands over (its objects
    too coarse for vertex AO; those already lightmapped left out): the same occluders and AO quantity
    (D, falloff, samples, seed...) as its vertex bake, at `props_texels_per_unit`. With `use_existing_uvs`,
    the input UV1 is part of the cache key."""
    out = tasks_mod.group(level, settings_for, NAME, STAGE.version)
    taken = {o.node for t in out for o in t.objects}
    quantity = [f.name for f in dataclasses.fields(estimator.RaySettings)]
    for vt in handed:
        if taken.isdisjoint(o.node for o in vt.objects):
            own = settings_for(vt.objects[0])
            s = dataclasses.replace(own, texels_per_unit=own.props_texels_per_unit,
                                    **{k: getattr(vt.settings, k) for k in quantity})
            out.append(Task(NAME, STAGE.version(s), vt.name, vt.objects, s, vt.occluders, vt.structural))
    for t in out:
        uv1 = t.objects[0].uv1
        if t.settings.use_existing_uvs and uv1 is not None:
            t.key_extra = sha256_bytes(uv1.tobytes())
    return out


def _rays_for(fp: raster.Footprint, pt: raster.Patches, net: np.ndarray | sampling.Sequence,
              key: np.uint64) -> estimator.RaysFor:
    """Rays of texels (indices into fp.texels) for given replicates: per ray a footprint point (just off the
    surface), the interpolated normal there and a cosine direction about it."""

    def rays_for(chunk: np.ndarray, replicate_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return raster.texel_rays(fp, pt, chunk, *sampling.pass_samples(net, key, fp.texels[chunk], replicate_ids, 4))

    return rays_for


def bake(task: Task, jobs: int = 1, progress: Callable[[int], None] | None = None,
         scene: rays.RayScene | None = None) -> Result:
    """Chart, rasterize, bake, denoise, fill, dilate and de-seam one object's lightmap rectangle."""
    start = time.perf_counter()
    clock = _Phases()
    obj, s = task.subject, task.settings
    try:
        lay, warnings = charts.layout(obj, s.texels_per_unit, s.max_resolution, s.padding, s.use_existing_uvs,
                                      s.max_texels)
    except ValueError as e:
        raise BakeError(str(e)) from None
    clock.lap("charts")
    scene = scene or tasks_mod.occluder_scene(task.scene_objects)
    clock.lap("scene")
    # Faces lying on another surface (a wall's bottom on the floor) are seen by nobody: left out of the
    # footprints, so a texel straddling the contact reads the face above, not open space under the floor.
    hidden = rays.covered_faces(scene, obj.vertices, obj.faces, obj.normals)
    fp = raster.rasterize(lay, hidden)
    pt = raster.patches(fp, obj, lay, scene.centre)
    clock.lap("raster")
    key = sampling.object_key(s.seed, task.name)
    n = len(fp.texels)
    back = np.zeros(n)
    probe_cast = 0
    if n and s.distance > 0 and s.inside_threshold is not None:
        # Only texels that could be inside a closed piece are probed (`bake.ao.inside`): the rest read 0.
        probe = np.flatnonzero(inside.maybe_inside(scene, *raster.footprint_boxes(fp, pt)))
        # Every texel's whole probe: besides the threshold, any back face says its AO rays need the long test.
        back[probe], probe_cast = estimator.back_fraction(scene, probe_rays(fp, pt, s, key), probe, jobs, progress)
    invalid = back > s.inside_threshold if s.inside_threshold is not None else np.zeros(n, bool)
    clock.lap("probe")
    if s.distance > 0:
        # Texels none of whose probe rays started inside: their AO rays are taken as starting outside.
        def medians():  # shared directions: each texel a single point, its footprint's median, the normal there
            org, nrm = raster.texel_rays(fp, pt, np.arange(n), _MEDIAN, np.zeros((n, 1, 4)))
            return org, nrm.astype(np.float64)

        acc = estimator.run(scene, n, np.flatnonzero(~invalid), s, key, jobs, progress, ao_rays(fp, pt, s, key),
                            medians, back > 0)
        raw, se, samples = acc.finish()
        cast = acc.rays
        # A texel with under two replicates outside geometry has no error estimate: it is inside, too.
        invalid |= acc.reps < 2
        clock.lap("ao_rays")
        chosen = straddle.candidates(fp.texels, fp.chart, raw, ~invalid, lay.width, lay.height)
        under, mean, mean_se, covered_all, straddle_cast = straddle.visible_means(
            scene, fp, pt, chosen, s, sampling.object_key(s.seed, f"{task.name}\0straddle"), jobs, progress)
        raw[under], se[under] = mean, mean_se
        invalid[under[covered_all]] = True
        cast += straddle_cast
        clock.lap("straddle")
    else:  # D = 0: nothing can occlude
        raw, se, samples, cast, under = np.ones(n), np.zeros(n), np.zeros(n, np.int64), 0, np.zeros(0, np.int64)
        clock.lap("ao_rays")
    h, w = lay.height, lay.width
    if s.denoise and s.distance > 0:
        raw = _denoised(raw, se, ~invalid, fp, h, w, jobs)
        clock.lap("denoise")
    values, unresolved = fill.fill_invalid(np.stack([raw, se], 1), ~invalid, fp.texels, fp.chart, lay.width)
    flags = np.zeros(h * w, np.uint8)
    flags[fp.texels] = COVERED | np.where(invalid, INVALID, 0) | np.where(unresolved, UNRESOLVED, 0)
    image = np.zeros(h * w)
    image[fp.texels] = values[:, 0]
    covered = (flags > 0).reshape(h, w)
    image, known = fill.dilate(image.reshape(h, w), covered, s.padding)
    flags.reshape(h, w)[known & ~covered] = PADDING
    clock.lap("fill")
    seam = seams.find(obj, lay, hidden)
    before = seams.discontinuity(seam, image)
    image = np.clip(seams.reduce(seam, image, covered), 0.0, 1.0)
    stats = {"zero_area_uv_faces": fp.zero_area_faces, "covered_faces": int(hidden.sum()), "seams_before": before,
             "seams_after": seams.discontinuity(seam, image), "straddling_texels": int(len(under))}
    clock.lap("seams")
    image = image.astype(np.float32)
    representation, check_rays = check_error(task, lay, image, scene, jobs, progress, ~hidden)
    clock.lap("check")
    return Result(lay, image, flags.reshape(h, w), fp.texels, values[:, 1].astype(np.float32),
                  samples.astype(np.int32), stats, clock.seconds, representation, warnings=warnings,
                  rays=cast + probe_cast + check_rays, seconds=time.perf_counter() - start)


def _denoised(raw: np.ndarray, se: np.ndarray, valid: np.ndarray, fp: raster.Footprint, h: int, w: int,
              jobs: int) -> np.ndarray:
    """The texels' AO (fp.texels order) with the valid ones denoised in the layout's (h, w) grid
    (`bake.lightmaps.denoise`, within their charts); the others as they were (filled next)."""
    grid = np.zeros((2, h * w))
    chart = np.full(h * w, -1, np.int64)
    grid[:, fp.texels[valid]] = np.stack([raw, se])[:, valid]
    chart[fp.texels[valid]] = fp.chart[valid]
    filtered = denoise.denoise(grid[0].reshape(h, w), grid[1].reshape(h, w), chart.reshape(h, w), jobs)
    return np.where(valid, filtered.ravel()[fp.texels], raw)


def check_error(task: Task, lay: charts.Layout, image: np.ndarray, scene: rays.RayScene, jobs: int = 1,
                progress: Callable[[int], None] | None = None, seen: np.ndarray | None = None) -> tuple[dict, int]:
    """The representation error a user sees (`surface.held_out_error`): the lightmap read bilinearly at
    held-out points of the object's surface (spread over the layout's own triangles, `seen` of them when
    given, read at their lightmap UVs) against AO traced there with the stage's settings."""
    obj, s = task.subject, task.settings
    faces = lay.faces if seen is None else lay.faces[seen]

    def read(pts: surface.Points) -> np.ndarray:
        return images.bilinear(image, np.einsum("pc,pcd->pd", pts.bary, lay.uv[faces[pts.face]]))

    return surface.held_out_error(scene, obj.vertices[lay.vmap], faces, obj.normals[lay.vmap], read, s,
                                  s.check_points, task.name, jobs, progress)


def ao_rays(fp: raster.Footprint, pt: raster.Patches, s: Settings, key: np.uint64) -> estimator.RaysFor:
    """The AO rays of a layout's texels (`_rays_for` with the stage's Sobol net)."""
    return _rays_for(fp, pt, s.sequence(4), key)


def probe_rays(fp: raster.Footprint, pt: raster.Patches, s: Settings, key: np.uint64) -> estimator.RaysFor:
    """The inside-geometry probe rays of a layout's texels (`_rays_for`, `estimator.probe_net`: not the seed's)."""
    return _rays_for(fp, pt, estimator.probe_net(4), estimator.INSIDE_SALT)


class _Phases:
    """Wall-clock seconds per phase of a bake, for the report (never cached: timings are not results)."""

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self.last = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.seconds[name] = round(now - self.last, 6)
        self.last = now


def _texels(task: Task) -> float:
    """The texels of `task`'s surface at its density (within `max_texels`)."""
    s = task.settings
    texels = charts.surface_area(task.subject) * s.texels_per_unit ** 2
    return min(texels, s.max_texels) if s.max_texels is not None else texels


def estimate_rays(task: Task) -> int:
    """Rays the first pass of `task` will cast, from its area at its density (for progress bars)."""
    s = task.settings
    probe = estimator.INSIDE_RAYS if s.inside_threshold is not None else 0
    return int(_texels(task) * (s.replicates * s.net_size + probe))


def memory(task: Task) -> tuple[int, int]:
    """Lower bounds of a task's memory (`Stage.memory`): its rectangle's texels (at least its surface at
    the density, within `max_texels`) kept as float32 AO, flags, SE and samples (13 bytes), and while
    baking at least the float64 image, values and probe fractions (40)."""
    texels = _texels(task)
    return int(13 * texels), int(40 * texels)


def bake_tasks(tasks: list[Task], jobs: int = 1, progress: Callable[[int], None] | None = None) -> list[Result]:
    """Bake several tasks, results in input order (`bake.tasks.bake_all`)."""
    return tasks_mod.bake_all(tasks, bake, estimate_rays, jobs, progress)


def result_bytes(result: Result) -> bytes:
    """A result as cache bytes (`files.npy_bundle`: stats and warnings as JSON, then the arrays). No timings."""
    lay = result.layout
    return npy_bundle({"stats": result.stats, "warnings": result.warnings, "representation": result.representation,
                       "width": lay.width,
                       "height": lay.height, "density": lay.density, "from_input_uvs": lay.from_input_uvs,
                       "pieces": lay.pieces},
                      [lay.vmap, lay.faces, lay.uv, lay.chart, result.image, result.flags, result.texels,
                       result.se, result.samples])


def load_result(task: Task, data: bytes) -> Result:
    """A cached result of `task` (0 rays and 0 s this run), from `result_bytes` output."""
    meta, arrays = read_npy_bundle(data, 9, f"{task.name}: cached lightmap")
    vmap, faces, uv, chart, image, flags, texels, se, samples = arrays
    if len(faces) != len(task.objects[0].faces) or vmap.max(initial=0) >= len(task.objects[0].vertices):
        raise BakeError(f"{task.name}: cached lightmap does not match the object; delete OUT/cache and re-bake")
    lay = charts.Layout(vmap, faces, uv, chart, meta["width"], meta["height"], meta["density"],
                        meta["from_input_uvs"], meta["pieces"])
    return Result(lay, image, flags, texels, se, samples, meta["stats"], representation=meta["representation"],
                  warnings=meta["warnings"], cached=True)


def outputs(rows: list[tuple[Task, Result]], context: Context) -> Outputs:
    """The rectangles on shared pages (`pages.build`): `lightmaps/page_<k>.exr` (half, header: stage,
    settings, input hash), the pages' statistics, and level.glb's lightmapped primitives (`glb`)."""
    atlas = pages.build([(t.name, r.image, r.flags, r.layout.pieces) for t, r in rows],
                        context.settings.page_size, context.exr_attributes())
    placed = {o.node: (r, p) for (t, r), p in zip(rows, atlas.placements) for o in t.objects}
    stats = [{"file": f"{FOLDER}/{name}", "width": w, "height": h, "covered_texels": page.covered,
              "filled_texels": page.filled, "objects": page.objects}
             for name, (page, w, h) in zip(atlas.exr, atlas.pages)]  # both in page order
    # Rectangles baked with other settings than the stage's (overrides, props handed over by vertex_ao,
    # whose AO settings are theirs): the page headers carry the stage's, so the entry says which.
    own = {t.name: as_dict(t.settings) for t, _ in rows if t.settings != context.settings}
    return Outputs({f"{FOLDER}/{name}": data for name, data in atlas.exr.items()},
                   {"pages": stats, **({"object_settings": own} if own else {})},
                   GlbPart({o.node: MeshEdit(t.name) for t, _ in rows for o in t.objects},
                           lambda writer: glb.Lightmaps(writer, atlas, placed).rewrite))


def flags(task: Task, result: Result) -> list[str]:
    """What a user must see of an object's lightmap: its representation error above `max_error` (with the
    figure as measured beside the one with the trace's noise taken out) and a density lower than asked.
    Unresolved texels (a chart with no texel outside geometry: faces buried in other pieces, as where the
    market's building boxes join) are counted in the row, not flagged: nobody sees them."""
    s, rep, out = task.settings, result.representation, []
    if s.max_error is not None and rep.get("rms", 0.0) > s.max_error:
        out.append(f"{task.name}: lightmap representation error {rep['rms']:.3f} RMS ({rep['rms_raw']:.3f} as "
                   f"measured, max {rep['max']:.2f}) exceeds max_error {s.max_error:g}")
    if result.layout.density < s.texels_per_unit * (1 - 1e-9):
        out.append(f"{task.name}: lightmap density {result.layout.density:.4g} texels/unit, lower than the "
                   f"{s.texels_per_unit:g} asked")
    return out


STAGE = Stage(NAME, __name__, Settings, tasks, bake_tasks, estimate_rays, result_bytes, load_result, outputs,
              folder=FOLDER, patterns=("page_*.exr",), after="vertex_ao", memory=memory, flags=flags,
              counts=("texels", "invalid_found", "invalid_filled", "invalid_unresolved", "padding_texels"))
