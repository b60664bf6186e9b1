"""The stage interface: a stage registered in a few lines (here, in the test) is planned, baked, cached,
written, listed in the manifest, pruned and reported by the pipeline, with no edit to `pipeline.py`."""
from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest

from bake import config, pipeline, registry, report
from bake.scene import load_level
from bake.stage import Cost, Outputs, Row, Stage
from bake.tasks import Task
from conftest import box, write_level

OFF = {"vertex_ao": {"receivers": []}, "lightmap_ao": {"receivers": []}, "ao_fields": {"receivers": [], "measure": []},
       "character_ao": {"receivers": []}, "level_volume": {"receivers": []}, "occluders": {"sources": []}}


@dataclass(frozen=True)
class ToySettings:
    receivers: tuple[str, ...] = ("rigid",)
    scale: float = 1.0


@dataclass
class ToyResult(Cost):
    """A toy result: the object's vertex count times the scale, and a made-up noise per vertex."""

    value: float
    vertices: int

    def row(self) -> Row:
        return Row({"vertices": self.vertices, "value": self.value}, noise=np.full(self.vertices, 0.01))


CALLS = []


def _tasks(level, settings_for):
    return [Task("toy", TOY.code_version, o.name, [o], settings_for(o), [o], False)
            for o in level.objects if o.tags & set(settings_for(o).receivers)]


def _bake(tasks, jobs, progress):
    CALLS.extend(t.name for t in tasks)
    return [ToyResult(len(t.objects[0].vertices) * t.settings.scale, len(t.objects[0].vertices), rays=1,
                      seconds=1e-3) for t in tasks]


TOY = Stage("toy", __name__, ToySettings, _tasks, _bake, lambda t: 1,
            encode=lambda r: json.dumps([r.value, r.vertices]).encode(),
            decode=lambda t, data: ToyResult(*json.loads(data), cached=True),
            outputs=lambda rows, ctx: Outputs({f"toy/{t.name}.txt": f"{r.value:g}\n".encode() for t, r in rows},
                                              {"scale": ctx.settings.scale}),
            folder="toy", patterns=("*.txt",), counts=("vertices",))


@pytest.fixture
def toy(monkeypatch):
    monkeypatch.setitem(registry.STAGES, "toy", TOY)
    CALLS.clear()
    return TOY


def _run(path, out, only=(), **toy_settings):
    cfg = config.Config(stages={**OFF, "toy": toy_settings})
    return pipeline.run(pipeline.make_plan(load_level(path, cfg.tags), cfg, out, only))


def test_a_registered_stage_is_baked_written_cached_pruned_and_reported(tmp_path, toy):
    a, b = box((0, 0, 0), (1, 1, 1)), box((3, 0, 0), (4, 2, 1))
    objects = [{"name": "a", "vertices": a[0], "faces": a[1]}, {"name": "b", "vertices": b[0], "faces": b[1]}]
    level, out = write_level(tmp_path / "level.glb", objects), tmp_path / "out"
    rep = _run(level, out, scale=2.0)
    # Baked and written: one file per task, in the manifest with its hash and in the stage's entry.
    assert CALLS == ["a", "b"] and (out / "toy" / "a.txt").read_text() == "16\n"
    manifest = json.loads((out / "manifest.json").read_text())
    assert {"toy/a.txt", "toy/b.txt"} <= set(manifest["files"])
    entry = manifest["stages"]["toy"]
    assert entry["files"] == ["toy/a.txt", "toy/b.txt"] and entry["scale"] == 2.0
    assert entry["tasks"] == 2 and entry["vertices"] == 16 and entry["mean_se"] == pytest.approx(0.01)
    assert entry["code_version"] == TOY.code_version and manifest["settings"]["stages"]["toy"]["scale"] == 2.0
    # Reported: per object rows with its own fields and noise figures, totals, the summary table.
    st = rep["stages"]["toy"]
    assert [o["name"] for o in st["objects"]] == ["a", "b"] and st["objects"][0]["value"] == 16
    assert st["totals"]["rays"] == 2 and st["totals"]["p95_se"] == pytest.approx(0.01)
    assert any(r[0] == "toy" for r in report.summary_rows(rep))
    # Cached: nothing re-baked, the same bytes written.
    first = (out / "manifest.json").read_bytes()
    CALLS.clear()
    rep = _run(level, out, scale=2.0)
    assert CALLS == [] and rep["stages"]["toy"]["totals"]["cached"] == 2
    assert (out / "manifest.json").read_bytes() == first
    # Pruned: b's file and cache entry go when b does; an engine's file beside them stays, unlisted.
    (out / "toy" / "a.txt.meta").write_text("guid: 1\n")
    write_level(level, objects[:1])
    _run(level, out, scale=2.0)
    assert sorted(p.name for p in (out / "toy").iterdir()) == ["a.txt", "a.txt.meta"]
    assert len(list((out / "cache" / "toy").iterdir())) == 1
    manifest = json.loads((out / "manifest.json").read_text())
    assert "toy/b.txt" not in manifest["files"] and "toy/a.txt.meta" not in manifest["files"]
    # A changed setting re-bakes; --only another stage keeps the toy's outputs, rebuilt from its cache.
    _run(level, out, scale=3.0)
    assert CALLS == ["a"] and (out / "toy" / "a.txt").read_text() == "24\n"
    CALLS.clear()
    _run(level, out, only=("vertex_ao",), scale=3.0)
    assert CALLS == [] and "toy/a.txt" in json.loads((out / "manifest.json").read_text())["files"]


def test_a_stage_without_inputs_is_skipped_and_says_why(tmp_path, toy):
    a = box((0, 0, 0), (1, 1, 1))
    level = write_level(tmp_path / "level.glb", [{"name": "a", "vertices": a[0], "faces": a[1], "tags": ["field"]}])
    rep = _run(level, tmp_path / "out", receivers=["character"])
    assert rep["stages"]["toy"] == {"status": "skipped", "reason": "no objects tagged character"}
    assert not (tmp_path / "out" / "toy").exists()


@pytest.mark.parametrize("true_rms", [0.0, 0.02, 0.05])
def test_the_representation_bound_covers_the_true_error_and_is_never_0(true_rms):
    """error_figures over 1,000 points whose difference is a representation error of RMS `true_rms` plus
    the reference's own noise (SE 0.01 to 0.03 per point, as a 256-ray trace): over 400 draws the one-sided
    95% bound lies at or above the true RMS in at least 92% (a binomial 95% draw falls below that with
    probability 0.004), never below the noise-free figure, and above 0 every time (the old bound read 0
    in 28 of these 400 draws at true RMS 0: the check that can catch it)."""
    from bake.stage import error_figures
    rng = np.random.default_rng(5)
    covered = 0
    for _ in range(400):
        se = rng.uniform(0.01, 0.03, 1000)
        rep = true_rms * rng.choice([-1.0, 1.0], 1000) * rng.uniform(0.5, 1.5, 1000) / np.sqrt(13 / 12)
        f = error_figures(rep + rng.normal(0.0, se), se)
        assert f["rms_bound"] >= f["rms"] and f["rms_bound"] > 0
        covered += f["rms_bound"] >= np.sqrt(np.mean(np.square(rep)))
    assert covered >= 0.92 * 400
