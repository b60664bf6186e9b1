"""Plan and run a bake: which stages and objects need work (content-hash cache), then run and write.

Data flows one way (docs/ARCHITECTURE.md): import -> plan -> stages -> write -> report. The stages are
`bake.registry.STAGES`, each a `bake.stage.Stage`; nothing here names one. A stage whose inputs the scene
lacks is left out and the plan says why; a task whose cache key (geometry + settings + the stage's code
version) has a result in OUT/cache is not re-baked.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from . import __version__, config as config_mod, output, report, settings as settings_mod
from .files import BakeError, atomic_write, canonical_json, memory_available, remove_stale
from .registry import STAGES
from .scene import Level, SceneObject, load_level
from .stage import Context, Outputs, Stage

#: Why a stage left out by `--only` did not run (its cached results are kept).
NOT_SELECTED = "not selected (--only)"


@dataclass
class StagePlan:
    """One stage's part of the plan: its tasks, which are cached, or why it is left out. A stage `after`
    another that has yet to bake is `pending`: the tasks handed over to it are known once it has."""

    name: str
    settings: object
    settings_for: Callable[[SceneObject], object] | None = None
    tasks: list = field(default_factory=list)
    cached: dict[str, bool] = field(default_factory=dict)
    skipped: str | None = None
    pending: bool = False
    #: Cached results already read (task key -> result): the plan reads an upstream stage's to learn what
    #: it hands over, and the run does not read them again.
    loaded: dict = field(default_factory=dict)


@dataclass
class Plan:
    level: Level
    config: config_mod.Config
    out: Path
    stages: list[StagePlan]
    #: The stages --only asked for (empty: all).
    only: tuple[str, ...] = ()
    #: What the user should know of the plan itself (objects --only leaves without AO).
    warnings: list[str] = field(default_factory=list)


def cache_path(out: Path, stage: str, key: str) -> Path:
    """Where a task's result is kept between bakes."""
    return out / "cache" / stage / f"{key}.npy"


def stage_settings(stage: Stage, cfg: config_mod.Config) -> tuple[object, Callable[[SceneObject], object]]:
    """The stage's settings from the pipeline file, and a function giving an object's (with its overrides)."""
    base = cfg.stages.get(stage.name, {})
    parsed = settings_mod.parse(stage.Settings, base, f"stages.{stage.name}")

    def settings_for(obj: SceneObject):
        own = obj.settings.get(stage.name, {})
        if not isinstance(own, dict):
            raise BakeError(f"{obj.name}: extras.bake.{stage.name} must be a mapping")
        return settings_mod.parse(stage.Settings, {**base, **own}, f"{obj.name}: extras.bake.{stage.name}")

    return parsed, settings_for


def make_plan(level: Level, cfg: config_mod.Config, out: Path, only: tuple[str, ...] = ()) -> Plan:
    """Decide the work for `level` into `out`: per stage its tasks, cached or not, or why it is skipped.

    A stage `only` leaves out keeps its outputs, rebuilt from its cached results, when every task of it is
    cached; when none is, it has no outputs; when some are, its outputs cannot be rebuilt and the plan
    refuses (BakeError), so level.glb never loses a stage's data while its old files stay.
    """
    unknown = sorted(set(only) - set(STAGES))
    if unknown:
        raise BakeError(f"--only: unknown stage(s) {unknown} (known: {sorted(STAGES)})")
    plan = Plan(level, cfg, Path(out), [], tuple(only))
    for name, stage in STAGES.items():
        base, settings_for = stage_settings(stage, cfg)
        sp = StagePlan(name, base, settings_for)
        handed: list = []
        if stage.after:
            upstream = next(u for u in plan.stages if u.name == stage.after)
            if upstream.tasks and all(upstream.cached.values()):
                handed = STAGES[stage.after].hands_over(_rows(plan.out, upstream, STAGES[stage.after], {}))
            else:
                sp.pending = bool(upstream.tasks)
        _set_tasks(plan, sp, handed)
        plan.stages.append(sp)
    return plan


def _set_tasks(plan: Plan, sp: StagePlan, handed: list) -> None:
    """A stage plan's tasks (with the tasks `handed` to it), which are cached, and why it is skipped. When
    --only leaves this stage out, the handed tasks it has no cached result for are dropped with a warning
    naming them and the command that bakes them."""
    stage = STAGES[sp.name]
    sp.tasks = stage.tasks(plan.level, sp.settings_for, handed) if stage.after else \
        stage.tasks(plan.level, sp.settings_for)
    sp.cached = {t.name: cache_path(plan.out, sp.name, t.key).is_file() for t in sp.tasks}
    sp.skipped = None
    if not sp.tasks and not sp.pending:  # whatever --only says: a stage without inputs has nothing to keep
        sp.skipped = stage.idle(sp.settings)
    elif plan.only and sp.name not in plan.only:
        sp.skipped = NOT_SELECTED
        missing = {t.name for t in handed if not sp.cached.get(t.name, True)}
        if missing:
            names = sorted(missing)
            plan.warnings.append(
                f"--only {' '.join(plan.only)}: {stage.after} hands {len(names)} object(s) to {sp.name} "
                f"({', '.join(names[:3])}{', ...' if len(names) > 3 else ''}), which has not baked them: they have "
                f"no AO in level.glb until `bake level {plan.level.path} --only {sp.name}` (or a bake without "
                f"--only) bakes them")
            sp.tasks = [t for t in sp.tasks if t.name not in missing]
            sp.cached = {t.name: sp.cached[t.name] for t in sp.tasks}
        stale = sorted(n for n, hit in sp.cached.items() if not hit)
        if stale and len(stale) < len(sp.tasks):
            raise BakeError(f"--only {' '.join(plan.only)}: {sp.name} is not cached for {len(stale)} of its "
                            f"{len(sp.tasks)} tasks ({', '.join(stale[:3])}{', ...' if len(stale) > 3 else ''}), "
                            f"so its outputs cannot be kept; bake without --only, or add --only {sp.name}")


def memory_needed(plan: Plan, jobs: int = 1) -> tuple[int, dict[str, int]]:
    """A lower bound of the bake's peak memory (bytes), and per stage: every result is kept until the
    outputs are written (`Stage.memory`'s first bound, baked or cached), plus the `jobs` largest bakes'
    working memory at once."""
    kept, working = {}, []
    for sp in plan.stages:
        stage = STAGES[sp.name]
        if sp.skipped or stage.memory is None:
            continue
        bounds = [(stage.memory(t), sp.cached[t.name]) for t in sp.tasks]
        kept[sp.name] = sum(k for (k, _), _ in bounds)
        working += [w for (_, w), cached in bounds if not cached]
    return sum(kept.values()) + sum(sorted(working)[-max(1, jobs):]), kept


def check_memory(plan: Plan, jobs: int = 1) -> None:
    """Refuse (BakeError, before any ray) a bake whose lower bound (`memory_needed`) exceeds the memory
    available, naming the stages' shares and what to lower."""
    available = memory_available()
    need, kept = memory_needed(plan, jobs)
    if available is not None and need > available:
        shares = ", ".join(f"{k} {v / 2 ** 30:.1f} GiB" for k, v in sorted(kept.items(), key=lambda kv: -kv[1]) if v)
        raise BakeError(f"the bake needs at least {need / 2 ** 30:.1f} GiB ({shares}; the rest working memory) and "
                        f"{available / 2 ** 30:.1f} GiB are available: lower lightmap_ao.texels_per_unit or "
                        f"max_resolution, raise ao_fields.voxel_size or lower its max_resolution, or use --jobs 1")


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
        rays = {t.name: STAGES[sp.name].estimate_rays(t) for t in fresh}
        lines.append(f"{sp.name}: {len(fresh)} to bake, {len(sp.tasks) - len(fresh)} unchanged (cached)"
                     + (f", about {sum(rays.values()):,} rays in their first pass" if fresh else "")
                     + (f", and what {STAGES[sp.name].after} hands over once it has baked" if sp.pending else ""))
        for t in sp.tasks:
            why = "unchanged: cached" if sp.cached[t.name] else f"new or changed, about {rays[t.name]:,} rays"
            inst = f" x{len(t.objects)} instances" if len(t.objects) > 1 else ""
            lines.append(f"  {t.name}{inst}: {why}")
    need, _ = memory_needed(plan)
    available = memory_available()
    lines.append(f"memory: at least {need / 2 ** 20:.0f} MiB with one job"
                 + (f" ({available / 2 ** 30:.1f} GiB available)" if available is not None else ""))
    return lines


def _thread_safe(tick: Callable[[int], None]) -> Callable[[int], None]:
    lock = threading.Lock()

    def locked(n: int) -> None:
        with lock:
            tick(n)

    return locked


def run(plan: Plan, jobs: int = 1, progress: Callable[[str, int], Callable[[int], None]] | None = None,
        farm=None) -> dict:
    """Run the plan's stages, write OUT (cache, every stage's outputs, level.glb, report, manifest), return
    the report dict. The manifest lists exactly the files this run wrote, the reports (timings) left out.

    progress(stage, total_rays) returns a callback taking rays done; None runs silently. farm: a
    `bake.farm.Farm` whose workers bake the uncached tasks instead of this process's `jobs` threads
    (the same bytes).
    """
    start = time.perf_counter()
    check_memory(plan, jobs)
    out = plan.out
    if out.is_dir():
        remove_stale(out)  # what a bake killed while writing left behind
    results: dict[str, list[tuple]] = {}
    walls: dict[str, float] = {}
    for sp in plan.stages:
        stage = STAGES[sp.name]
        if sp.pending:  # its upstream stage has baked: the tasks it hands over are known now
            sp.pending = False
            _set_tasks(plan, sp, STAGES[stage.after].hands_over(results.get(stage.after, [])))
            check_memory(plan, jobs)  # with the handed-over tasks counted now
        if sp.skipped == NOT_SELECTED and all(sp.cached.values()):
            results[sp.name] = _rows(out, sp, stage, {})
        if sp.skipped:
            continue
        stage_start = time.perf_counter()
        fresh = [t for t in sp.tasks if not sp.cached[t.name]]
        total = sum(stage.estimate_rays(t) for t in fresh) if progress else 0
        tick = _thread_safe(progress(sp.name, total)) if progress and fresh else None
        if farm is not None and fresh:
            from . import farm as farm_mod

            done = farm_mod.bake(farm, stage, fresh, tick)
        else:
            done = stage.bake(fresh, jobs, tick)
        baked = dict(zip((t.name for t in fresh), done))
        results[sp.name] = _rows(out, sp, stage, baked)
        walls[sp.name] = time.perf_counter() - stage_start
    settings = {sp.name: sp.settings for sp in plan.stages}
    outputs: dict[str, Outputs] = {
        name: STAGES[name].outputs(rows, Context(name, settings[name], STAGES[name].version(settings[name]),
                                             plan.level.input_hash))
        for name, rows in results.items()}
    files: dict[str, bytes] = {}
    for name, o in outputs.items():
        for path in o.files:
            if path in files or path in output.SHARED_FILES:
                raise BakeError(f"{name}: output {path} is written by another stage too")
        files.update(o.files)
    files["level.glb"] = output.level_glb(plan.level, [o.glb for o in outputs.values() if o.glb])
    entries = {name: {**o.entries, **({"files": sorted(o.files)} if o.files else {})}
               for name, o in outputs.items()}
    stats = {name: report.stage_stats(STAGES[name], rows) for name, rows in results.items()}
    rep = report.build(plan, results, walls, jobs, time.perf_counter() - start, stats, entries)
    files["report.json"] = canonical_json(rep)
    files["report.html"] = report.html_bytes(rep, report.study_pictures(out)).encode()
    for name, data in files.items():
        atomic_write(out / name, data)
    prune_cache(plan)
    for stage in STAGES.values():
        prune_outputs(plan.out, set(files), stage)
    manifest = {name: {"code_version": STAGES[name].version(settings[name]), **stats[name], **entries[name]}
                for name in results}
    atomic_write(out / "manifest.json", output.manifest(plan, results, files, __version__, manifest))
    return rep


def _rows(out: Path, sp: StagePlan, stage: Stage, baked: dict) -> list[tuple]:
    """(task, result) of every task of a stage: cached ones loaded, `baked` ones (task name -> result)
    written to the cache."""
    rows = []
    for t in sp.tasks:
        path = cache_path(out, sp.name, t.key)
        if sp.cached[t.name]:
            if t.key not in sp.loaded:
                sp.loaded[t.key] = stage.decode(t, path.read_bytes())
            res = sp.loaded[t.key]
        else:
            res = baked[t.name]
            atomic_write(path, stage.encode(res))
        rows.append((t, res))
    return rows


def prune_outputs(out: Path, written: set[str], stage: Stage) -> None:
    """Delete the stage's files (its folder's `patterns`) that this run did not write: fewer pages, a field
    object removed, the stage no longer runs, or --only left it out with nothing cached. A stage --only
    kept wrote its outputs again from its cache. Anything else there (an engine's .meta files, folders,
    hidden files) is left alone."""
    if stage.folder is None:
        return
    folder = out / stage.folder
    if not folder.is_dir():
        return
    for path in sorted(p for pattern in stage.patterns for p in folder.glob(pattern)):
        if f"{stage.folder}/{path.name}" not in written and not path.name.startswith(".") and path.is_file():
            path.unlink()
    if not any(folder.iterdir()):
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
