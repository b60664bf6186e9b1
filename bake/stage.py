"""The stage interface: everything the pipeline needs of a bake stage, so `pipeline.run` is one loop over
the registry (`bake.registry`) and a new stage touches only its own module (docs/ARCHITECTURE.md, "Stages").

A stage is a `Stage` value of plain functions, not a class to inherit from. Its results satisfy `Result`;
`Result.row()` gives the report row, with the error figures of what it baked: the noise (per receiver
standard errors) and the representation error (the baked representation measured against an independent
trace), either or both.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import numpy as np

from .formats import gltf
from . import versions
from .files import canonical_json
from .scene import Level, Primitive, SceneObject
from .raytrace.rays import BACKEND_MODULES
from .settings import as_dict
from .tasks import Task

#: A stage's code version with an optional backend's code, once per process (`Stage.version`).
_with_backend = functools.lru_cache(maxsize=None)(versions.code_version)

#: progress(rays done) callback of a bake, or None.
Progress = Callable[[int], None] | None


@dataclass
class Row:
    """A result's report row: the stage's own per-object fields; `noise`, the standard error of each
    receiver (None: the stage has no Monte Carlo error of its own); `representation`, the error of the
    baked representation where a user reads it, measured against an independent trace (`error_figures`),
    or None."""

    fields: dict
    noise: np.ndarray | None = None
    representation: dict | None = None


@dataclass(kw_only=True)
class Cost:
    """The part of a result every stage has (`Result`): rays cast and seconds taken this run (0 when cached),
    whether it came from the cache, the warnings a user should see. Results are dataclasses deriving it."""

    rays: int = 0
    seconds: float = 0.0
    cached: bool = False
    warnings: list[str] = field(default_factory=list)


class Result(Protocol):
    """What a stage's task result carries for the pipeline: its cost this run (0 when `cached`), the
    warnings a user should see, and its report row."""

    rays: int
    seconds: float
    cached: bool
    warnings: list[str]

    def row(self) -> Row: ...


#: How much too dark a point must read to count in `too_dark` (the share a player sees as black patches).
TOO_DARK = 0.3


#: The one-sided 95% point of the standard normal.
Z95 = 1.645


def error_figures(diff: np.ndarray, reference_se: np.ndarray) -> dict:
    """A representation error's figures from diff = baked - reference at independent points (signed, (P,))
    and the reference's standard errors there: points; rms, with the reference's noise taken out
    (sqrt(max(mean diff^2 - mean se^2, 0)): the noise is independent of the baked value) and as measured
    (rms_raw); rms_bound, its one-sided 95% upper bound over the points drawn (the noise-free mean square,
    floored at 0, plus 1.645 of mean diff^2's standard error: a figure from a thousand points can read less
    than a user sees, and where the noise explains all of the error the bound is the least error these
    points could have told from none, never 0); mean, p95 and max of
    |diff|; too_dark, the share of points more than TOO_DARK too dark; the reference's mean SE."""
    if not diff.size:
        return {"points": 0, "rms": 0.0, "rms_raw": 0.0, "rms_bound": 0.0, "mean": 0.0, "p95": 0.0, "max": 0.0,
                "too_dark": 0.0, "mean_se": 0.0}
    sq = np.square(diff)
    mse = float(np.mean(sq))
    noise = float(np.mean(np.square(reference_se)))
    spread = float(np.std(sq) / math.sqrt(diff.size))
    ad = np.abs(diff)
    return {"points": int(diff.size), "rms": math.sqrt(max(mse - noise, 0.0)),
            "rms_raw": math.sqrt(mse), "rms_bound": math.sqrt(max(mse - noise, 0.0) + Z95 * spread),
            "mean": float(ad.mean()), "p95": float(np.percentile(ad, 95)),
            "max": float(ad.max()), "too_dark": float(np.mean(diff < -TOO_DARK)),
            "mean_se": float(reference_se.mean())}


@dataclass
class MeshEdit:
    """What one stage writes into one node's mesh in level.glb. `group` names the data: nodes whose groups
    agree in every stage share a mesh, others get a copy. `attributes`: per vertex of the object (first
    axis: its concatenated primitives' vertices), added to each primitive as float accessors."""

    group: str
    attributes: dict[str, np.ndarray] = field(default_factory=dict)


#: rewrite(document, primitive json, object, primitive, its slice of every stage's attributes) -> the
#: primitives (json) that replace it wholesale (new vertices, UVs, material: the lightmaps; several when
#: its triangles lie on several lightmap pages).
Rewrite = Callable[[gltf.Document, dict, SceneObject, Primitive, dict[str, np.ndarray]], list[dict]]


@dataclass
class GlbPart:
    """A stage's contribution to level.glb: an edit per node index, and for a stage that rebuilds its nodes'
    primitives, `rewriter(writer)` giving the Rewrite of them (called once per GLB, so it can add shared
    images and materials). At most one stage rewrites a node."""

    edits: dict[int, MeshEdit]
    rewriter: Callable[[gltf.Writer], Rewrite] | None = None


@dataclass
class Outputs:
    """A stage's outputs: files (path relative to OUT -> bytes), more entries for its manifest and report
    section (the lightmap pages), and its part of level.glb."""

    files: dict[str, bytes] = field(default_factory=dict)
    entries: dict = field(default_factory=dict)
    glb: GlbPart | None = None


@dataclass
class Context:
    """What a stage's `outputs` may need besides its results: the stage's name, base settings (the pipeline
    file with --set) and code version, and the input level's hash."""

    stage: str
    settings: Any
    code_version: str
    input_hash: str

    def exr_attributes(self, settings: Any = None) -> dict[str, str]:
        """EXR header attributes of the stage's images: stage, code version, settings (the given ones, else
        the base) and the input hash."""
        return {"bake_stage": self.stage, "bake_code_version": self.code_version,
                "bake_settings": canonical_json(as_dict(settings or self.settings)).decode().strip(),
                "bake_input_sha256": self.input_hash}


def no_outputs(rows: list[tuple[Task, Any]], context: Context) -> Outputs:
    """For stages whose results only reach the report."""
    return Outputs()


def receivers_missing(settings: Any) -> str:
    """Why a stage of `settings.receivers` tags has nothing to do."""
    return f"no objects tagged {', '.join(settings.receivers)}" if settings.receivers else "receivers: [] (off)"


@dataclass(frozen=True)
class Stage:
    """One bake stage.

    name: its key in the pipeline file, the cache and the outputs. module: the dotted module whose import
    graph is its code version (`bake.versions`). Settings: its settings dataclass (`bake.settings.parse`).
    tasks(level, settings_for) -> tasks (`bake.tasks.Task`; settings_for(obj) gives an object's settings
    with its overrides). bake(tasks, jobs, progress) -> results in task order. estimate_rays(task): the
    rays its first pass casts (progress bars). encode(result) -> cache bytes (no timings); decode(task,
    bytes) -> the result, cached. outputs(rows, context) -> Outputs, from (task, result) rows of every
    task. idle(settings): why the stage has nothing to do when it has no tasks. folder and patterns: the
    files in OUT/folder it owns, pruned when a run no longer writes them. counts: per-object report fields
    summed in the stage's totals. memory(task) -> (bytes its result keeps until the outputs are
    written, bytes its bake needs besides): lower bounds (`bake.pipeline.check_memory`). flags(task,
    result) -> what is wrong with a baked object that a user must see (an error above its bound, a
    lowered density): one line each, at the top of the report, in the manifest, and
    errors of `bake validate --strict`.

    Stages that hand work on (vertex_ao passes the props too coarse for vertex AO to the lightmaps): the
    upstream stage's hands_over(rows) gives the tasks it hands on; the downstream stage names it in
    `after` and its tasks take them as a third argument, tasks(level, settings_for, handed). The plan
    knows them when the upstream stage is cached; else the pipeline plans the downstream stage again once
    the upstream one has baked.
    """

    name: str
    module: str
    Settings: type
    tasks: Callable[[Level, Callable[[SceneObject], Any]], list[Task]]
    bake: Callable[[list[Task], int, Progress], list]
    estimate_rays: Callable[[Task], int]
    encode: Callable[[Any], bytes]
    decode: Callable[[Task, bytes], Any]
    outputs: Callable[[list[tuple[Task, Any]], Context], Outputs] = no_outputs
    idle: Callable[[Any], str] = receivers_missing
    folder: str | None = None
    patterns: tuple[str, ...] = ()
    counts: tuple[str, ...] = ()
    after: str | None = None
    hands_over: Callable[[list[tuple[Task, Any]]], list[Task]] | None = None
    memory: Callable[[Task], tuple[int, int]] | None = None
    flags: Callable[[Task, Any], list[str]] | None = None

    @functools.cached_property
    def code_version(self) -> str:
        """The code version of the stage's module and what it imports, derived when first asked."""
        return versions.code_version(self.module)

    def version(self, settings: Any) -> str:
        """The code version of a task with `settings` (part of its cache key): `code_version`, or with the
        code of the optional ray backend the settings select (`rays.BACKEND_MODULES`), which only then runs."""
        extra = BACKEND_MODULES.get(getattr(settings, "backend", None))
        return self.code_version if extra is None else _with_backend(self.module, extra=(extra,))
