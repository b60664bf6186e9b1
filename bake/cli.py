"""The `bake` command: parses, calls the `bake` library, prints. Exit codes: 0 clean, 1 validation errors,
2 bad input or usage, 3 an internal error (a bug: one line naming the input; the traceback with --debug)."""
from __future__ import annotations

import os
import math
import sys
from pathlib import Path

import click

from bake import config as config_mod, pipeline, report
from bake.registry import STAGES
from bake.files import BakeError, canonical_json
from bake.scene import load_level

DEFAULT_CONFIG = Path("pipeline.yaml")


def _fail(message: str) -> None:
    click.echo(f"error: {message}", err=True)
    sys.exit(2)


class _ProgressBars:
    """One click progress bar per stage, on stderr; `close` ends the last one before the summary prints."""

    def __init__(self):
        self.bar = None

    def __call__(self, stage: str, total: int):
        self.close()
        self.bar = click.progressbar(length=max(total, 1), label=f"{stage:<10}", file=sys.stderr, show_eta=True)
        return self.bar.update

    def close(self) -> None:
        if self.bar is not None:
            self.bar.render_finish()
            self.bar = None


def plan_options(fn):
    """The arguments `level` and `plan` share: LEVEL, -c, -o, --set, --only."""
    for option in reversed([
        click.argument("level", type=click.Path(path_type=Path)),
        click.option("-c", "--config", "config_path", type=click.Path(dir_okay=False, path_type=Path),
                     help="Pipeline file (default: ./pipeline.yaml if present, else built-in defaults)."),
        click.option("-o", "--out", type=click.Path(file_okay=False, path_type=Path),
                     help="Output directory, and the cache consulted (default: build/<level name>)."),
        click.option("--set", "sets", multiple=True, metavar="STAGE.KEY=VALUE",
                     help="Override one stage parameter, e.g. --set vertex_ao.samples=512 (repeatable)."),
        click.option("--only", multiple=True, metavar="STAGE", help="Only this stage (repeatable)."),
    ]):
        fn = option(fn)
    return fn


def _load(level: Path, config_path: Path | None, sets):
    """(LEVEL imported with the pipeline file's tags, the pipeline file with the overrides). Raises BakeError."""
    if config_path is None and DEFAULT_CONFIG.is_file():
        config_path = DEFAULT_CONFIG
    elif config_path is None:
        # The built-in defaults are not the shipped pipeline.yaml's: a bake run elsewhere would differ.
        click.echo(f"warning: no pipeline file (-c, or {DEFAULT_CONFIG} here): the built-in defaults (no tag "
                   "rules; vertex AO and lightmaps within an unlimited distance, binary)", err=True)
    cfg = config_mod.load(config_path, set(STAGES))
    cfg = config_mod.with_overrides(cfg, list(sets), set(STAGES))
    return load_level(level, cfg.tags), cfg


def _plan(level: Path, config_path: Path | None, out: Path | None, sets, only) -> pipeline.Plan:
    """Import LEVEL with the pipeline file and overrides, and plan its bake into OUT. Raises BakeError."""
    scene, cfg = _load(level, config_path, sets)
    return pipeline.make_plan(scene, cfg, out or Path("build") / level.stem, tuple(only))


class _Guarded(click.Group):
    """Anything the checks did not foresee ends as one line naming the command's input and asking for a
    bug report, exit 3; `bake --debug ...` lets the traceback through instead."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        ctx.meta["words"] = list(args)
        return super().parse_args(ctx, args)

    def invoke(self, ctx: click.Context):
        words = ctx.meta.get("words", [])
        try:
            return super().invoke(ctx)
        except (click.exceptions.Exit, click.exceptions.Abort, click.ClickException, KeyboardInterrupt):
            raise
        except Exception as e:
            if ctx.params.get("debug"):
                raise
            command = next((k for k, w in enumerate(words) if w in self.commands), len(words))
            target = next((w for w in words[command + 1:] if not w.startswith("-")), "bake")
            detail = (str(e).splitlines() or [""])[0][:200]
            click.echo(f"error: {target}: internal error ({type(e).__name__}: {detail}); please report it "
                       f"with the output of 'bake --debug {' '.join(w for w in words if w != '--debug')}'", err=True)
            ctx.exit(3)


@click.group(cls=_Guarded, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="conviction-bake")
@click.option("--debug", is_flag=True, help="Show the traceback of an internal error (exit 3) instead of one line.")
def main(debug: bool) -> None:
    """conviction-bake: bake AO and visibility data for a game level (after Hill, GDC 2010)."""


@main.command()
@plan_options
@click.option("--jobs", "-j", type=click.IntRange(min=1), default=None,
              help="Threads for ray queries (default: all cores). Results do not depend on it.")
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON on stdout instead of a table.")
@click.option("--scheduler", envvar="BAKE_SCHEDULER", default=None, metavar="tcp://HOST:PORT|local:N",
              help="Bake the tasks on a Dask cluster (env BAKE_SCHEDULER); local:N starts N worker processes "
                   "here. The same bytes as without it.")
@click.option("--no-report-pictures", "plain_report", is_flag=True,
              help="report.html with tables only: no views, lightmap pages, plots or 3D view (CI bakes).")
def level(level: Path, config_path, out, sets, only, jobs, as_json, scheduler, plain_report) -> None:
    """Bake LEVEL (.gltf, .glb or .obj) into a baked level directory; report.html shows what was baked
    (views, lightmap pages, plots, a 3D view) unless --no-report-pictures."""
    farm = None
    try:
        the_plan = _plan(level, config_path, out, sets, only)
        for w in the_plan.level.warnings:
            click.echo(f"warning: {w}", err=True)
        if scheduler:
            from bake import farm as farm_mod

            farm = farm_mod.connect(scheduler)
        bars = _ProgressBars() if sys.stderr.isatty() and not as_json else None
        rep = pipeline.run(the_plan, jobs or os.cpu_count() or 1, bars, farm)
        if bars:
            bars.close()
        for w in rep["warnings"][len(the_plan.level.warnings):]:  # the stages' own (a clamped lightmap)
            click.echo(f"warning: {w}", err=True)
        page = None if plain_report else _report_page(the_plan)
    except BakeError as e:
        _fail(str(e))
    finally:
        if farm is not None:
            farm.close()
    if as_json:
        click.echo(canonical_json(rep).decode(), nl=False)
    else:
        click.echo(report.format_table(report.summary_rows(rep)))
        for f in rep["flags"]:
            click.echo(f"flag: {f}")
        click.echo(f"wrote {the_plan.out} in {rep['seconds']:.2f} s"
                   + (f", {len(rep['flags'])} flag(s) (bake validate --strict fails on them)" if rep["flags"] else ""))
        if page is not None:
            click.echo(f"report.html: {page['view_count']} views ({page['views']}), {page['page_bytes'] / 1e6:.1f} MB"
                       + (f" + {page['assets_bytes'] / 1e6:.1f} MB in report/" if "assets_bytes" in page else "")
                       + f", {page['seconds']:.1f} s" + (f" (3D view left out: {page['viewer_missing']})"
                                                        if "viewer_missing" in page else ""))


def _report_page(the_plan) -> dict:
    """report.html with pictures and the 3D view (`bake.webreport.page.write`), the stages' max_error as the
    plots' bounds."""
    from bake.webreport import page as page_mod

    bounds = {sp.name: sp.settings.max_error for sp in the_plan.stages if hasattr(sp.settings, "max_error")}
    return page_mod.write(the_plan.out, bounds)


@main.command()
@plan_options
def plan(level: Path, config_path, out, sets, only) -> None:
    """Print what `bake level LEVEL` would run, what it would skip, and why. Writes nothing."""
    try:
        the_plan = _plan(level, config_path, out, sets, only)
    except BakeError as e:
        _fail(str(e))
    click.echo("\n".join(pipeline.describe(the_plan)))


@main.command()
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Write the report (messages with severity, and figures) to this file.")
@click.option("--cameras", default=64, show_default=True, help="Validation cameras for the visibility check.")
@click.option("--seed", default=0, show_default=True, help="Seed of the camera positions.")
@click.option("--min-power", type=click.FloatRange(0, 1), default=None,
              help="Fail when the occluders cull less than this share of what their sources cull.")
@click.option("--gpu", is_flag=True, help="Run the visibility check on the GPU (OpenGL 4.3 through EGL; "
              "llvmpipe without one), its decisions checked against the numpy reference.")
@click.option("--strict", is_flag=True, help="The bake's flags (an object's error above max_error, a lowered "
              "lightmap density) are errors, not warnings.")
@click.option("--shadows", is_flag=True, help="Also cull shadow casters for directional lights (--light, or four "
              "default suns) and check that no culled caster shades a visible pixel.")
@click.option("--light", "lights", multiple=True, metavar="X,Y,Z",
              help="A directional light's travel direction, world (repeatable; implies --shadows).")
@click.option("--validator", type=click.Path(file_okay=False, path_type=Path),
              help="The Khronos glTF-Validator's npm package folder (default: $BAKE_GLTF_VALIDATOR, the source "
                   "checkout's node_modules, or the user cache, where npm installs it on first use).")
def validate(out: Path, json_path: Path | None, cameras: int, seed: int, min_power: float | None,
             gpu: bool, strict: bool, shadows: bool, lights: tuple[str, ...], validator: Path | None) -> None:
    """Check a baked directory: files against the manifest, inputs unchanged, glTF valid, no object
    culled by the occluders while visible, and with --shadows no shadow caster culled while its shadow is
    seen. Exit 0 clean, 1 on errors, 2 on bad usage."""
    from bake import validate as validate_mod
    from bake.files import atomic_write

    from bake.visibility import shadows as shadows_mod

    directions = [_vector(v, "--light") for v in lights] or (list(shadows_mod.LIGHTS) if shadows else None)
    try:
        rep = validate_mod.validate(out, cameras, seed, min_power, gpu, validator, strict, directions)
    except BakeError as e:
        _fail(str(e))
    for m in rep.messages:
        click.echo(f"{m['severity']}: {m['code']}: {m['message']}")
    if rep.figures:
        click.echo(", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in rep.figures.items()))
    if json_path:
        atomic_write(json_path, canonical_json(rep.as_dict()))
    click.echo(f"{out}: {rep.errors} error(s)")
    sys.exit(1 if rep.errors else 0)


def _vector(value: str, option: str) -> list[float]:
    try:
        parts = [float(x) for x in value.split(",")]
    except ValueError:
        parts = []
    if len(parts) != 3 or not all(map(math.isfinite, parts)) or not any(parts):
        raise click.BadParameter(f"expected a nonzero direction x,y,z, got {value!r}", param_hint=option)
    return parts


def _camera(value: str) -> tuple:
    parts = [float(x) for x in value.split(",")]
    if len(parts) != 6:
        raise click.BadParameter(f"expected eye,target as 6 numbers x,y,z,x,y,z, got {value!r}")
    return parts[:3], parts[3:]


@main.command()
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option("--headless", is_flag=True, help="Render off screen (EGL) and exit; default: a window.")
@click.option("--window", "window_backend", default=None, metavar="BACKEND",
              help="The window's moderngl-window backend: pyglet (default), glfw, sdl2, headless.")
@click.option("--frames", type=int, default=None, help="Window: close after this many frames.")
@click.option("--camera", "given", multiple=True, metavar="X,Y,Z,TX,TY,TZ",
              help="A camera's eye and target, world units (repeatable); default: --cameras seeded views.")
@click.option("--cameras", "count", default=4, show_default=True, help="Seeded eye-height views.")
@click.option("--seed", default=0, show_default=True)
@click.option("--size", default="640x360", show_default=True, help="Frame size WxH.")
@click.option("--full-res", is_flag=True, help="Splat the fields at full resolution, not quarter.")
@click.option("--screenshot", "shots", type=click.Path(file_okay=False, path_type=Path),
              help="Write each view's composite AO here (view_<k>.png).")
@click.option("--stats", "stats_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Write per-view statistics (culling, false culls, GPU ms) as JSON.")
@click.option("--device", type=int, default=None, help="EGL device index (default: a GPU if any, else llvmpipe).")
@click.option("--watch", "watch_level", type=click.Path(dir_okay=False, path_type=Path),
              help="Watch this level file: each save re-bakes into OUT (only what changed) and renders again.")
@click.option("-c", "--config", "config_path", type=click.Path(dir_okay=False, path_type=Path),
              help="With --watch: the pipeline file (default: ./pipeline.yaml if present).")
@click.option("--set", "sets", multiple=True, metavar="STAGE.KEY=VALUE", help="With --watch: an override.")
@click.option("--reloads", type=int, default=None, help="With --watch: stop after this many round trips.")
@click.option("--report", "with_report", is_flag=True,
              help="Rewrite OUT/report.html with its pictures and 3D view, and a few fields' slices.")
@click.option("--jobs", default=os.cpu_count() or 1, show_default=True, help="With --watch: bake threads.")
@click.option("--light", default=None, metavar="X,Y,Z",
              help="A directional light's travel direction (world): cull its shadow casters each frame too.")
def preview(out: Path, headless: bool, window_backend, frames, given, count: int, seed: int, size: str,
            full_res: bool, shots, stats_path, device, watch_level, config_path, sets, reloads, jobs,
            with_report, light) -> None:
    """Preview a baked directory: the AO composite and GPU HZB culling, in a window (WASD QE to fly, drag
    to look; 1 baked AO, 2 fields, 3 characters, 4 level volume, F freeze culling, O occluders, C culled boxes,
    X culled shadow casters (with --light), T timings, Esc) or --headless; with --watch, the artist's loop
    (save the level, see its new AO)."""
    from bake.preview import headless as headless_mod, watch as watch_mod

    try:
        w, h = (int(x) for x in size.lower().split("x"))
        cams = [_camera(c) for c in given]
        direction = None if light is None else _vector(light, "--light")
        if not headless:
            from bake.preview import window

            last = window.open_window(out, (w, h), 1 if full_res else 2, window_backend, frames, seed,
                                      cams[0] if cams else None, direction)
            click.echo(last.summary())
            return
        preview_ = headless_mod.Previewer(out, (w, h), 1 if full_res else 2, device, light=direction)
    except (BakeError, click.BadParameter, ValueError) as e:
        _fail(str(e))
    try:
        preview_.load()
        views_ = headless_mod.cameras(preview_.objects, count, seed, cams)
        stats = preview_.frames(views_, shots)
        if with_report:
            from bake.webreport import page as page_mod

            page_mod.write(out, extra=headless_mod.field_pictures(preview_),
                           lead=headless_mod.view_pictures(preview_, views_))
        if watch_level is not None:
            _, cfg = _load(watch_level, config_path, sets)

            def again() -> dict:
                preview_.load()
                return preview_.frames(views_, shots)["totals"]

            def said(trip: dict) -> None:
                click.echo(f"reloaded in {trip['seconds']:.2f} s" + (f": error: {trip['error']}" if "error" in trip
                           else f" (bake {trip['bake_seconds']:.2f} s, baked {trip['baked']})"))

            stats["reloads"] = watch_mod.watch(watch_level, out, cfg, again, reloads, jobs, said,
                                               on_ready=lambda: click.echo(f"watching {watch_level}"))
    except BakeError as e:
        _fail(str(e))
    finally:
        preview_.close()
    if stats_path:
        headless_mod.write_stats(stats_path, stats)
    click.echo(", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in stats["totals"].items()))


@main.command()
@click.argument("level", type=click.Path(path_type=Path))
@click.argument("name")
@click.option("--png", "png", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Where to write the picture.")
@click.option("-c", "--config", "config_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Pipeline file (default: ./pipeline.yaml if present, else built-in defaults).")
@click.option("--set", "sets", multiple=True, metavar="STAGE.KEY=VALUE", help="Override a parameter (repeatable).")
@click.option("--size", default=512, show_default=True, help="Pixels per view (two views side by side).")
def ellipsoids(level: Path, name: str, png: Path, config_path, sets, size: int) -> None:
    """Debug picture of character NAME's ellipsoids over its mesh (front and side views)."""
    from bake.characters import picture, stage as character_ao
    from bake.files import atomic_write

    try:
        scene, cfg = _load(level, config_path, sets)
        _, settings_for = pipeline.stage_settings(character_ao.STAGE, cfg)
        data, ells = picture.debug_png(scene, settings_for, name, size)
    except BakeError as e:
        _fail(str(e))
    atomic_write(png, data)
    click.echo(f"{png}: {len(ells)} ellipsoids ({', '.join(e.bone for e in ells)})")


#: The sample level `bake study --scene market` reads: in a source checkout, beside the package.
MARKET = Path(__file__).resolve().parents[1] / "assets" / "market" / "market.glb"


@main.command()
@click.argument("level", required=False, type=click.Path(path_type=Path))
@click.option("--scene", "scene_name", type=click.Choice(["sphere-plane", "table", "market"]), default=None,
              help="A built-in scene with an exact reference (market: assets/market/market.glb, traced reference).")
@click.option("-o", "--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Where study.json and study.png go (default: build/study-<scene>; a baked OUT's report.html "
                   "then shows the plot).")
@click.option("--receivers", type=click.IntRange(min=16, max=1 << 20), default=10000, show_default=True,
              help="Receivers sampled from the scene.")
@click.option("--no-peel", is_flag=True, help="Leave out the depth-peel backend (no OpenGL needed).")
@click.option("--jobs", "-j", type=click.IntRange(min=1), default=None, help="Threads (default: all cores).")
def study(level: Path | None, scene_name: str | None, out: Path | None, receivers: int, no_peel: bool,
          jobs: int | None) -> None:
    """Error against run time per backend and sampler (`bake.study`): LEVEL's vertices or a --scene; a
    level's first field object against voxel size too."""
    from bake import study as study_mod

    if (level is None) == (scene_name is None):
        _fail("study: give a LEVEL or --scene (one of them)")
    try:
        lvl = None
        if scene_name in study_mod.SCENES:
            sc = study_mod.analytic_scene(scene_name, receivers)
        else:
            path = level or MARKET
            if not path.is_file() and level is None:
                _fail(f"study --scene market: {MARKET.relative_to(MARKET.parents[2])} comes with the source "
                      "repository, not the installed package: give its path as LEVEL")
            lvl, cfg = _load(path, None, ())
            sc = study_mod.level_scene(lvl, receivers)

        def said(label: str, run: dict) -> None:
            click.echo(f"{label}: {run['samples']} samples, {run['seconds']:.3f} s, RMS error {run['rms_error']:.5f}",
                       err=True)

        threads = jobs or os.cpu_count() or 1
        result = study_mod.run(sc, threads, peel=not no_peel, progress=said)
        if lvl is not None and any("field" in o.tags for o in lvl.objects):
            from bake.fields import stage as fields_stage

            result["fields"] = study_mod.field_sweep(lvl, pipeline.stage_settings(fields_stage.STAGE, cfg)[1],
                                                     jobs=threads, peel=not no_peel)
        paths = study_mod.write(result, out or Path("build") / f"study-{sc.name}")
    except BakeError as e:
        _fail(str(e))
    click.echo(study_mod.table(result))
    click.echo(f"wrote {paths[0]} and {paths[1]}")


if __name__ == "__main__":
    main()
