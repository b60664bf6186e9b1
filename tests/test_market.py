"""The sample level: its script rebuilds what the committed market.glb holds, and it bakes cleanly."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

from bake import config, pipeline
from bake.formats import gltf
from bake.formats.gltf_validator import validate
from bake.scene import load_level

MARKET = Path(__file__).resolve().parents[1] / "assets" / "market"


def _build_module():
    spec = importlib.util.spec_from_file_location("market_build", MARKET / "build.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def _numbers(value):
    """A glTF JSON tree with its floats split out: (the tree, floats replaced by 0.0; the floats in order)."""
    floats = []

    def strip(v):
        if isinstance(v, float):
            floats.append(v)
            return 0.0
        if isinstance(v, dict):
            return {k: strip(x) for k, x in v.items()}
        if isinstance(v, list):
            return [strip(x) for x in v]
        return v
    return strip(value), np.array(floats)


def test_script_rebuilds_the_committed_file(tmp_path):
    """The script rebuilds what the committed file holds: the same JSON (names, tags, hierarchy, counts), every
    accessor's integers equal and floats within float32 rounding of the level's size (trimesh and numpy
    releases may round a normal or a hull vertex differently, which changes bytes but not the scene)."""
    (tmp_path / "market.glb").write_bytes(_build_module().build())
    built, committed = gltf.read(tmp_path / "market.glb"), gltf.read(MARKET / "market.glb")
    (tree_b, floats_b), (tree_c, floats_c) = _numbers(built.json), _numbers(committed.json)
    assert tree_b == tree_c
    np.testing.assert_allclose(floats_b, floats_c, rtol=1e-6, atol=1e-4)
    for i, acc in enumerate(committed.json["accessors"]):
        a, b = gltf.accessor(committed, i), gltf.accessor(built, i)
        if np.issubdtype(a.dtype, np.integer):
            np.testing.assert_array_equal(a, b, err_msg=f"accessor {i}")
        else:  # 100 m across: float32 rounding of positions is ~1e-5 m
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-4, err_msg=f"accessor {i}")


def test_market_content():
    level = load_level(MARKET / "market.glb")
    assert level.warnings == []
    assert len(level.objects) >= 60 and sum(len(o.faces) for o in level.objects) >= 50_000
    chars = [o for o in level.objects if "character" in o.tags]
    assert len(chars) >= 3 and all(o.skinned for o in chars)
    assert sum("structural" in o.tags for o in level.objects) >= 6
    assert validate(MARKET / "market.glb")["issues"]["numErrors"] == 0


def test_market_bakes_and_validates(tmp_path):
    cfg = config.load(MARKET.parents[1] / "pipeline.yaml", set(pipeline.STAGES))
    cfg = config.with_overrides(cfg, ["vertex_ao.samples=16", "lightmap_ao.samples=16", "ao_fields.samples=16"],
                                set(pipeline.STAGES))
    report = pipeline.bake_level(MARKET / "market.glb", cfg, tmp_path, jobs=2)
    totals = report["stages"]["vertex_ao"]["totals"]
    assert totals["objects"] > 30 and totals["rays"] > 0
    lightmaps = report["stages"]["lightmap_ao"]
    structural = sum("structural" in o.tags for o in load_level(MARKET / "market.glb").objects)
    # Every structural object, and the props too coarse for vertex AO, handed over by vertex_ao.
    handed = [o["name"] for o in report["stages"]["vertex_ao"]["objects"] if o["lightmapped"]]
    assert totals["lightmapped"] == len(handed) and lightmaps["totals"]["objects"] == structural + sum(
        n not in {o.name for o in load_level(MARKET / "market.glb").objects if "structural" in o.tags} for n in handed)
    assert lightmaps["pages"] and all((tmp_path / p["file"]).is_file() for p in lightmaps["pages"])
    t = lightmaps["totals"]
    assert t["invalid_filled"] + t["invalid_unresolved"] == t["invalid_found"] > 0
    assert validate(tmp_path / "level.glb")["issues"]["numErrors"] == 0
    fields = report["stages"]["ao_fields"]
    names = {n for o in fields["objects"] for n in o["instances"]}
    assert {"table", "crate", "barrel", "stall", "cart"} <= {n.split("_")[0] for n in names}
    assert all((tmp_path / "fields" / f"{n}.json").is_file() for n in names)
    assert len(fields["objects"]) < len(names)  # instanced crates and barrels share one field each
    occ = report["stages"]["occluders"]["objects"][0]
    assert occ["worst_violation"] <= occ["tolerance"] and occ["triangles_after"] < occ["triangles_before"]
    from bake import validate as validate_mod
    rep = validate_mod.validate(tmp_path, 64, 0)
    print(f"market validation: {rep.figures}")
    assert rep.errors == 0 and rep.figures["false_culls"] == 0 and rep.figures["cameras"] == 64
