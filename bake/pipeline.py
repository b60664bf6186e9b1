"""Plan and run a bake: which stages and objects need work (content-hash cache), then run and write.

Data flows one way (DESIGN.md): import -> plan -> stages -> write -> report. A stage whose inputs the
scene lacks is left out and the plan says why; a task whose cache key (geometry + settings + stage code
version) has a result in OUT/cache is not re-baked.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from . import __version__, config as config_mod, output, report, settings as settings_mod, vertex_ao
from .files import BakeError, atomic_write, canonical_json, file_stems
from .characters import stage as character_ao
from .fields import stage as ao_fields
from .lightmaps import pages, stage as lightmap_ao
from .occluders import stage as occluders
from .scene import Level, SceneObject, load_level

#: Why a stage left out by `--only` did not run (its cached results are kept).
NOT_SELECTED = "not selected (--only)"
#: The stages in run order. Each has NAME, CODE_VERSION, Settings, tasks(level, settings_for), estimate_rays(task)
#: bake_tasks(tasks, jobs, progress), result_bytes(result) and load_result(task, data) for the cache, and
#: report_row(result) with the keys of COUNTS summed per stage.
STAGES = {vertex_ao.NAME: vertex_ao, lightmap_ao.NAME: lightmap_ao, ao_fields.NAME: ao_fields,
          character_ao.NAME: character_ao, occluders.NAME: occluders}
#: Where lightmap pages, AO fields and character files are written, inside OUT.
LIGHTMAPS = "lightmaps"
FIELDS = "fields"
CHARACTERS = "characters"


@dataclass
class StagePlan:
    """One stage's part of the plan: its tasks, which are cached, or why it is left out."""

    name: str
    settings: object
    tasks: list = field(default_factory=list)
    cached: dict[str, bool] = field(default_factory=dict)
    skipped: str | None = None


@dataclass
class Plan:
    level: Level
    config: config_mod.Config
    out: Path
    stages: list[StagePlan]


def cache_path(out: Path, stage: str, key: str) -> Path:
    """Where a task's result is kept between bakes."""
    return out / "cache" / stage / f"{key}.npy"


def stage_settings(stage, cfg: config_mod.Config) -> tuple[object, Callable[[SceneObject], object]]:
    """The stage's settings from the pipeline file, and a function giving an object's (with its overrides)."""
    base = cfg.stages.get(stage.NAME, {})
    parsed = settings_mod.parse(stage.Settings, base, f"stages.{stage.NAME}")

    def settings_for(obj: SceneObject):
        own = obj.settings.get(stage.NAME, {})
        if not isinstance(own, dict):
            raise BakeError(f"{obj.name}: extras.bake.{stage.NAME} must be a mapping")
        return settings_mod.parse(stage.Settings, {**base, **own}, f"{obj.name}: extras.bake.{stage.NAME}")

    return parsed, settings_for


def make_plan(level: Level, cfg: config_mod.Config, out: Path, only: tuple[str, ...] = ()) -> Plan:
    """Decide the work for `level` into `out`: per stage its tasks, cached or not, or why it is skipped."""
    unknown = sorted(set(only) - set(STAGES))
    if unknown:
        raise BakeError(f"--only: unknown stage(s) {unknown} (known: {sorted(STAGES)})")
    stages = []
    for name, stage in STAGES.items():
        base, settings_for = stage_settings(stage, cfg)
        sp = StagePlan(name, base)
        # A stage --only leaves out still gets its tasks: its cached results, when complete, keep their
        # part of the outputs (level.glb's AO, the manifest's entries) exactly as the full bake wrote them.
        sp.tasks = stage.tasks(level, settings_for)
        sp.cached = {t.name: cache_path(out, name, t.key).is_file() for t in sp.tasks}
        if not sp.tasks:  # whatever --only says: a stage without inputs has nothing to keep either
            sp.skipped = f"no objects tagged {', '.join(base.receivers)}"
        elif only and name not in only:
            sp.skipped = NOT_SELECTED
        stages.append(sp)
    return Plan(level, cfg, Path(out), stages)


def describe(plan: Plan) -> list[str]:
    """Human-readable lines: what would run and why."""
    lines = [f"level {plan.level.path} ({len(plan.level.objects)} objects) -> {plan.out}",
             f"pipeline: {plan.config.path or 'built-in defaults'}"]
    for w in plan.level.warnings:
        lines.append(f"warning: {w}")
    for sp in plan.stages:
        if sp.skipped:
            lines.append(f"{sp.name}: skipped: {sp.skipped}")
            continue
        fresh = [t for t in sp.tasks if not sp.cached[t.name]]
        lines.append(f"{sp.name}: {len(fresh)} to bake, {len(sp.tasks) - len(fresh)} unchanged (cached)")
        for t in sp.tasks:
            why = "unchanged: cached" if sp.cached[t.name] else "new or changed"
            inst = f" x{len(t.objects)} instances" if len(t.objects) > 1 else ""
            lines.append(f"  {t.name}{inst}: {why}")
    return lines


def _thread_safe(tick: Callable[[int], None]) -> Callable[[int], None]:
    lock = threading.Lock()

    def locked(n: int) -> None:
        with lock:
            tick(n)

    return locked


def run(plan: Plan, jobs: int = 1, progress: Callable[[str, int], Callable[[int], None]] | None = None) -> dict:
    """Run the plan's stages, write OUT (cache, level.glb, report, manifest), return the report dict.

    progress(stage, total_rays) returns a callback taking rays done; None runs silently.
    """
    start = time.perf_counter()
    out = plan.out
    results: dict[str, list[tuple]] = {}
    walls: dict[str, float] = {}
    for sp in plan.stages:
        stage = STAGES[sp.name]
        if sp.skipped == NOT_SELECTED and sp.tasks and all(sp.cached.values()):
            results[sp.name] = _rows(out, sp, stage, {})
        if sp.skipped:
            continue
        stage_start = time.perf_counter()
        fresh = [t for t in sp.tasks if not sp.cached[t.name]]
        total = sum(stage.estimate_rays(t) for t in fresh) if progress else 0
        tick = _thread_safe(progress(sp.name, total)) if progress and fresh else None
        baked = dict(zip((t.name for t in fresh), stage.bake_tasks(fresh, jobs, tick)))
        results[sp.name] = _rows(out, sp, stage, baked)
        walls[sp.name] = time.perf_counter() - stage_start
    lm_rows = results.get(lightmap_ao.NAME, [])
    atlas = _atlas(plan, lm_rows) if lm_rows else None
    files = {f"{LIGHTMAPS}/{name}": data for name, data in (atlas.exr.items() if atlas else [])}
    files["level.glb"] = output.level_glb(plan.level, results.get(vertex_ao.NAME, []), lm_rows, atlas)
    extras = {lightmap_ao.NAME: {"pages": page_stats(atlas)}} if atlas else {}
    field_rows = results.get(ao_fields.NAME, [])
    if field_rows:
        fields = _field_files(plan, field_rows)
        files.update(fields)
        extras[ao_fields.NAME] = {"files": sorted(fields)}
    character_rows = results.get(character_ao.NAME, [])
    if character_rows:
        sp = next(sp for sp in plan.stages if sp.name == character_ao.NAME)
        chars, entry = character_ao.files(character_rows, CHARACTERS, _exr_attributes(plan, character_ao, sp.settings),
                                          file_stems([t.name for t, _ in character_rows]), sp.settings)
        files.update(chars)
        extras[character_ao.NAME] = {**entry, "files": sorted(chars)}
    for _, res in results.get(occluders.NAME, []):
        occ = occluders.files(res)
        files.update(occ)
        extras[occluders.NAME] = {"files": sorted(occ)}
    rep = report.build(plan, results, walls, jobs, time.perf_counter() - start, extras)
    files["report.json"] = canonical_json(rep)
    files["report.html"] = report.html_bytes(rep).encode()
    for name, data in files.items():
        atomic_write(out / name, data)
    prune_cache(plan)
    prune_outputs(plan, set(files), lightmap_ao.NAME, LIGHTMAPS, ("page_*.exr",))
    prune_outputs(plan, set(files), ao_fields.NAME, FIELDS, ("*.exr", "*.json"))
    prune_outputs(plan, set(files), character_ao.NAME, CHARACTERS, ("*.exr", "*.json"))
    prune_outputs(plan, set(files), occluders.NAME, occluders.FOLDER, ("occluders.*",))
    output.write_manifest(plan, results, __version__, {name: st.CODE_VERSION for name, st in STAGES.items()},
                          extras)
    return rep


def _rows(out: Path, sp: StagePlan, stage, baked: dict) -> list[tuple]:
    """(task, result) of every task of a stage: cached ones loaded, `baked` ones (task name -> result)
    written to the cache."""
    rows = []
    for t in sp.tasks:
        path = cache_path(out, sp.name, t.key)
        if sp.cached[t.name]:
            res = stage.load_result(t, path.read_bytes())
        else:
            res = baked[t.name]
            atomic_write(path, stage.result_bytes(res))
        rows.append((t, res))
    return rows


def _exr_attributes(plan: Plan, stage, settings) -> dict[str, str]:
    """EXR header attributes of a stage's images: stage, code version, settings and input hash."""
    return {"bake_stage": stage.NAME, "bake_code_version": stage.CODE_VERSION,
            "bake_settings": canonical_json(settings_mod.as_dict(settings)).decode().strip(),
            "bake_input_sha256": plan.level.input_hash}


def _atlas(plan: Plan, rows: list[tuple]) -> pages.Atlas:
    """The lightmap pages of this run's lightmap results; EXR headers carry settings and input hash."""
    sp = next(sp for sp in plan.stages if sp.name == lightmap_ao.NAME)
    return pages.build([(t.name, r.image, r.flags) for t, r in rows], sp.settings.page_size,
                       _exr_attributes(plan, lightmap_ao, sp.settings))


def _field_files(plan: Plan, rows: list[tuple]) -> dict[str, bytes]:
    """Each field's EXR atlas and per-instance JSON sidecars (`fields.stage.files`); the EXR header carries
    the object's own settings (with its overrides)."""
    stems = file_stems([o.name for t, _ in rows for o in t.objects])
    out = {}
    for t, r in rows:
        out.update(ao_fields.files(t, r, FIELDS, _exr_attributes(plan, ao_fields, t.settings), stems))
    return out


def page_stats(atlas: pages.Atlas) -> list[dict]:
    """Per page: file, size, texels covered (baked) and filled (covered plus padding), objects on it."""
    return [{"file": f"{LIGHTMAPS}/{name}", "width": w, "height": h, "covered_texels": page.covered,
             "filled_texels": page.filled, "objects": page.objects}
            for name, (page, w, h) in zip(atlas.exr, atlas.pages)]  # both in page order


def prune_outputs(plan: Plan, written: set[str], stage: str, subdir: str, patterns: tuple[str, ...]) -> None:
    """Delete a stage's files in OUT/subdir matching `patterns` that this run did not write (fewer pages,
    a field object removed, or the stage no longer runs), unless --only left the stage out (its outputs
    are kept then). Anything else there (an engine's .meta files, folders) is left alone."""
    if any(sp.name == stage and sp.skipped == NOT_SELECTED for sp in plan.stages):
        return
    folder = plan.out / subdir
    for path in sorted(p for pattern in patterns for p in folder.glob(pattern)) if folder.is_dir() else []:
        if f"{subdir}/{path.name}" not in written and not path.name.startswith(".") and path.is_file():
            path.unlink()
    if folder.is_dir() and not any(folder.iterdir()):
        folder.rmdir()


def prune_cache(plan: Plan) -> None:
    """Delete cached results that no task of this plan uses (stages left out by --only keep theirs)."""
    for sp in plan.stages:
        if sp.skipped == NOT_SELECTED:
            continue
        keep = {cache_path(plan.out, sp.name, t.key) for t in sp.tasks}
        folder = plan.out / "cache" / sp.name
        for path in sorted(folder.glob("*.npy")) if folder.is_dir() else []:
            if path not in keep:
                path.unlink()
        for empty in (folder, folder.parent):  # a stage that no longer runs leaves no empty folders
            if empty.is_dir() and not any(empty.iterdir()):
                empty.rmdir()


def bake_level(level_path: Path, cfg: config_mod.Config, out: Path, only: tuple[str, ...] = (), jobs: int = 1,
               progress=None) -> dict:
    """Import, plan, run and write in one call (the library form of `bake level`)."""
    level = load_level(level_path, cfg.tags)
    return run(make_plan(level, cfg, out, only), jobs, progress)
