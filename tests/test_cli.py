"""The `bake` command: exit codes, one-line errors, nothing damaged on bad input, --json, plan, --set."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from bake import config, pipeline
from bake.vertex_ao import stage as vertex_ao
from bake.scene import load_level
from bake.cli import main
from conftest import grid, quad, write_level


def _level(tmp_path, nan=False):
    v, f, nrm = grid(10, -2.0, 2.0, -2.0, 2.0)
    top_v, top_f = quad((-1, -0.5, 1), (1, -0.5, 1), (1, 0.5, 1), (-1, 0.5, 1))
    if nan:
        top_v[0, 0] = np.nan
    return write_level(tmp_path / "cafe.glb", [
        {"name": "floor", "vertices": v, "faces": f, "normals": nrm, "tags": ["structural"]},
        {"name": "table_top", "vertices": top_v, "faces": top_f, "tags": ["structural"]}])


def test_level_bakes_prints_a_summary_and_defaults_out_to_build(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    level = _level(tmp_path)
    res = CliRunner().invoke(main, ["level", str(level), "--set", "vertex_ao.samples=32", "--jobs", "2"])
    assert res.exit_code == 0, res.output
    assert "vertex_ao" in res.output and "Mrays/s" in res.output
    assert (tmp_path / "build" / "cafe" / "level.glb").is_file()
    # No pipeline file here: the built-in defaults, which are not the shipped pipeline.yaml's, are said.
    assert "warning: no pipeline file" in res.stderr


def test_json_output_is_the_report(tmp_path):
    res = CliRunner().invoke(main, ["level", str(_level(tmp_path)), "-o", str(tmp_path / "o"), "--json",
                                    "--set", "vertex_ao.samples=32"])
    assert res.exit_code == 0
    report = json.loads(res.stdout)
    assert report["stages"]["vertex_ao"]["totals"]["objects"] == 2
    assert report == json.loads((tmp_path / "o" / "report.json").read_text())


def test_bad_input_is_one_line_exit_2_and_earlier_output_survives(tmp_path):
    out = tmp_path / "o"
    runner = CliRunner()
    assert runner.invoke(main, ["level", str(_level(tmp_path)), "-o", str(out), "--set", "vertex_ao.samples=32"]
                         ).exit_code == 0
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    res = runner.invoke(main, ["level", str(_level(tmp_path, nan=True)), "-o", str(out)])
    assert res.exit_code == 2
    assert res.stderr.strip() == "error: table_top: 1 vertex position(s) are NaN or Inf"
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


def test_bad_input_on_a_fresh_output_writes_nothing(tmp_path):
    res = CliRunner().invoke(main, ["level", str(_level(tmp_path, nan=True)), "-o", str(tmp_path / "o")])
    assert res.exit_code == 2 and not (tmp_path / "o").exists()


@pytest.mark.parametrize("args, message", [
    (["--set", "vertex_ao.samples=lots"], "error: stages.vertex_ao: 'samples' must be an integer, got 'lots'"),
    (["--set", "vertex_ao.distance=-1"], "error: stages.vertex_ao: 'distance' must be >= 0 or inf, got -1.0"),
    (["--set", "nonsense"], "error: --set nonsense: expected stage.key=value"),
    (["--set", "vertex_ao.colour=red"], "error: stages.vertex_ao: unknown setting(s) ['colour']"),
    (["--only", "lightning"], "error: --only: unknown stage(s) ['lightning']"),
])
def test_bad_settings_are_one_line_exit_2(tmp_path, args, message):
    res = CliRunner().invoke(main, ["level", str(_level(tmp_path)), "-o", str(tmp_path / "o"), *args])
    assert res.exit_code == 2
    assert res.stderr.startswith(message) and res.stderr.count("\n") == 1


def test_missing_level_file(tmp_path):
    res = CliRunner().invoke(main, ["level", str(tmp_path / "nope.glb")])
    assert res.exit_code == 2 and "level file not found" in res.stderr


def test_plan_says_what_would_run_and_what_is_cached(tmp_path):
    level, out = _level(tmp_path), tmp_path / "o"
    runner = CliRunner()
    first = runner.invoke(main, ["plan", str(level), "-o", str(out)])
    assert first.exit_code == 0 and "vertex_ao: 2 to bake, 0 unchanged" in first.output
    assert not out.exists()
    # The tasks and their first pass's rays (`Stage.estimate_rays`), to size a machine or a farm by.
    cfg = config.load("pipeline.yaml" if Path("pipeline.yaml").is_file() else None, set(pipeline.STAGES))
    plan = pipeline.make_plan(load_level(level, cfg.tags), cfg, out)
    vertex = next(sp for sp in plan.stages if sp.name == "vertex_ao")
    rays = [vertex_ao.STAGE.estimate_rays(t) for t in vertex.tasks]
    assert f"vertex_ao: 2 to bake, 0 unchanged (cached), about {sum(rays):,} rays in their first pass" in first.output
    assert all(f"new or changed, about {r:,} rays" in first.output for r in rays)
    runner.invoke(main, ["level", str(level), "-o", str(out), "--set", "vertex_ao.samples=32"])
    again = runner.invoke(main, ["plan", str(level), "-o", str(out), "--set", "vertex_ao.samples=32"])
    assert "vertex_ao: 0 to bake, 2 unchanged (cached)" in again.output
    skipped = runner.invoke(main, ["plan", str(level), "--set", "vertex_ao.receivers=[character]"])
    assert "vertex_ao: skipped: no objects tagged character" in skipped.output


def test_pipeline_file_tags_and_stage_settings(tmp_path):
    cfg = tmp_path / "p.yaml"
    cfg.write_text("tags:\n  field: ['table_*']\nstages:\n  vertex_ao:\n    samples: 32\n    distance: 2\n")
    res = CliRunner().invoke(main, ["level", str(_level(tmp_path)), "-c", str(cfg), "-o", str(tmp_path / "o"),
                                    "--json"])
    assert res.exit_code == 0
    manifest = json.loads((tmp_path / "o" / "manifest.json").read_text())
    assert manifest["settings"]["stages"]["vertex_ao"]["distance"] == 2.0
    assert manifest["settings"]["tags"] == {"field": ["table_*"]}


def test_console_script_help():
    res = subprocess.run([sys.executable, "-m", "bake.cli", "--help"], capture_output=True, text=True)
    assert res.returncode == 0 and "level" in res.stdout and "plan" in res.stdout


def test_repository_pipeline_file_is_valid(tmp_path):
    """The documented default pipeline parses: known stages, known keys, valid values."""
    from pathlib import Path

    from bake import config, pipeline, settings

    root = Path(__file__).resolve().parents[1]
    cfg = config.load(root / "pipeline.yaml", set(pipeline.STAGES))
    for name, stage in pipeline.STAGES.items():
        settings.parse(stage.Settings, cfg.stages.get(name, {}), name)
    assert cfg.tags["structural"]


@pytest.mark.parametrize("text, message", [
    (b"stages:\n  vertex_ao:\n    samples: 6\xff\xfe4\n", "is UTF-8 text; byte 35 is not"),
    (b"stages: " + b"[" * 1000 + b"]" * 1000 + b"\n", "nested deeper than the YAML parser allows"),
])
def test_unreadable_pipeline_file_is_one_line_exit_2(tmp_path, text, message):
    """A pipeline file that is not UTF-8, or nested 1,000 deep: one error line naming it, exit 2."""
    cfg = tmp_path / "p.yaml"
    cfg.write_bytes(text)
    res = CliRunner().invoke(main, ["plan", str(_level(tmp_path)), "-c", str(cfg)])
    assert res.exit_code == 2 and res.output.count("\n") == 1 and message in res.output, res.output


def test_obj_coordinate_beyond_float32_is_one_line(tmp_path):
    """1e39 in an OBJ: one line naming the file and the object, no numpy overflow warning before it."""
    obj = tmp_path / "big.obj"
    obj.write_text("v 0 0 0\nv 1e39 0 0\nv 0 1 0\nf 1 2 3\n")
    res = subprocess.run([sys.executable, "-W", "default", "-m", "bake.cli", "plan", str(obj)],
                         capture_output=True, text=True)
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and "beyond float32's range" in res.stderr, res.stderr


def test_an_internal_error_is_one_line_exit_3_and_debug_shows_the_traceback(tmp_path, monkeypatch):
    """An exception no check foresaw (here the planner raising one): one line naming the level and
    asking for a report, exit 3; with --debug the exception itself comes through."""
    from bake import pipeline

    def broken(*args, **kwargs):
        raise ZeroDivisionError("unforeseen")

    monkeypatch.setattr(pipeline, "make_plan", broken)
    level = _level(tmp_path)
    res = CliRunner().invoke(main, ["plan", str(level)])
    assert res.exit_code == 3 and res.output.count("\n") == 1, res.output
    assert f"error: {level}: internal error (ZeroDivisionError: unforeseen)" in res.output
    assert "bake --debug plan" in res.output
    res = CliRunner().invoke(main, ["--debug", "plan", str(level)])
    assert isinstance(res.exception, ZeroDivisionError)
