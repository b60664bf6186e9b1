"""`bake study`: error against samples per sampler on an exact scene, the adaptive modes' promises, outputs."""
from __future__ import annotations

import json

import numpy as np
from click.testing import CliRunner

from bake import study
from bake.cli import main


def test_rqmc_converges_faster_than_random_and_adaptive_targets_hold(monkeypatch):
    """Table top over a floor (exact, Howell B-3), ray backend: the RMS error of plain random points falls
    as samples^-0.5 (the central limit theorem: within 0.1 of it over 4000 receivers), Sobol RQMC's
    faster (steeper than -0.6: about -0.75 for an integrand with edges). Each adaptive mode's achieved
    RMS error is within its target (the standard errors are conservative; `target_error` needs the rule of
    three for receivers whose replicates agree, or it stops them at the first pass)."""
    monkeypatch.setattr(study, "RAY_SAMPLES", (16, 32, 64, 128, 256))
    monkeypatch.setattr(study, "TARGETS", (0.02, 0.01))
    result = study.run(study.analytic_scene("table", 4000), jobs=2, peel=False)
    slopes = {k: m["slope_samples"] for k, m in result["methods"].items()}
    print(slopes, result["adaptive"])
    assert abs(slopes["ray random"] + 0.5) < 0.1
    assert slopes["ray sobol"] < -0.6
    for a in result["adaptive"]:
        assert a["achieved_rms_error"] <= a["target"], a


def test_cli_writes_json_png_and_the_report_picture(tmp_path, monkeypatch):
    """`bake study --scene sphere-plane -o OUT` (peel included, small): study.json with every method's runs,
    a PNG, and OUT's report.html re-rendered with the plot when OUT holds a bake's report."""
    monkeypatch.setattr(study, "RAY_SAMPLES", (16, 64))
    monkeypatch.setattr(study, "PEEL_SAMPLES", (16, 32))
    monkeypatch.setattr(study, "PEEL_RESOLUTIONS", (64,))
    monkeypatch.setattr(study, "TARGETS", (0.05,))
    (tmp_path / "report.json").write_text(json.dumps({"level": "x", "seconds": 1.0, "jobs": 1, "warnings": [],
                                                      "stages": {}, "totals": {}}))
    res = CliRunner().invoke(main, ["study", "--scene", "sphere-plane", "-o", str(tmp_path), "--receivers", "300"])
    assert res.exit_code == 0, res.output
    data = json.loads((tmp_path / "study.json").read_text())
    assert set(data["methods"]) == {"ray sobol", "ray random", "peel sobol 64", "peel random 64"}
    assert all(len(m["runs"]) == 2 and np.isfinite(m["slope_seconds"]) for m in data["methods"].values())
    assert (tmp_path / "study.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "bake study: error against seconds" in (tmp_path / "report.html").read_text()
    assert "slope of error" in res.output
    bad = CliRunner().invoke(main, ["study"])
    assert bad.exit_code == 2 and "give a LEVEL or --scene" in bad.output


def test_field_sweep_on_the_market_table(monkeypatch):
    """`field_sweep`: the market's table_00 field against Embree's hemisphere AO on the floor around it (the
    field is baked at the origin, read where the table stands): for each backend its error against the
    2-band value falls with samples, and it is far below having no field (AO 1 everywhere)."""
    from bake import config, pipeline
    from bake.fields import stage as fields_stage
    from bake.scene import load_level

    monkeypatch.setattr(study, "FIELD_VOXELS", (0.25,))
    monkeypatch.setattr(study, "FIELD_SAMPLES", (16, 256))
    root = study.Path(__file__).resolve().parent.parent
    cfg = config.load(root / "pipeline.yaml", set(pipeline.STAGES))
    level = load_level(root / "assets" / "market" / "market.glb", cfg.tags)
    fs = study.field_sweep(level, pipeline.stage_settings(fields_stage.STAGE, cfg)[1], "table_00", jobs=2,
                           spacing=0.1, reference_samples=1024)
    assert fs["object"] == "table_00" and fs["points"] > 500
    for backend in ("ray", "peel"):
        low, high = (r for r in fs["runs"] if r["backend"] == backend)
        assert high["rms_vs_two_band"] < low["rms_vs_two_band"], backend
        assert 0 < high["rms_error"] < fs["no_field_rms_error"] / 2
