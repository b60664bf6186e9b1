"""Planner, cache, determinism, instancing and output layout of a bake, through the real pipeline."""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys

import numpy as np
import trimesh
from click.testing import CliRunner

from bake import config, files, pipeline, tasks
from bake.formats import gltf
from bake.ao import sampling
from bake.fields import stage as fields_stage
from bake.files import sha256_file
from bake.formats.gltf_validator import validate
from bake.formats.images import read_exr
from bake.scene import add_mesh, load_level
from bake.cli import main
from conftest import bake_objects, box, grid, quad, read_ao, write_level


def _scene():
    """Floor and table top (structural), a crate whose corners are stored twice (same position and normal,
    as at UV seams), and a ring."""
    v, f, nrm = grid(60, -4.0, 4.0, -4.0, 4.0)
    top_v, top_f = quad((-1, -0.5, 1), (1, -0.5, 1), (1, 0.5, 1), (-1, 0.5, 1))
    box = trimesh.creation.box(extents=(0.5, 0.5, 0.5))
    corners = np.concatenate([box.vertices, box.vertices])
    box_faces = np.concatenate([box.faces[:6], box.faces[6:] + 8])
    corner_normals = corners / np.linalg.norm(corners, axis=1)[:, None]
    cup = trimesh.creation.annulus(0.3, 0.5, 0.6, sections=24)
    return [{"name": "floor", "vertices": v, "faces": f, "normals": nrm, "tags": ["structural"]},
            {"name": "top", "vertices": top_v, "faces": top_f, "tags": ["structural"]},
            {"name": "crate", "vertices": corners, "faces": box_faces, "normals": corner_normals},
            {"name": "cup", "vertices": cup.vertices, "faces": cup.faces, "tags": ["field"]}]


def _bake(level_path, out, jobs=1, **settings):
    """Bake vertex_ao with `settings` (lightmaps and fields off: tests/test_lightmaps.py and
    tests/test_fields.py cover them; coarse objects keep their vertex AO)."""
    cfg = config.Config(stages={"vertex_ao": {"coarse": "warn", **settings}, "lightmap_ao": {"receivers": []},
                                "ao_fields": {"receivers": [], "measure": []},
                                "character_ao": {"receivers": []}, "level_volume": {"receivers": []}, "occluders": {"sources": []}})
    return pipeline.run(pipeline.make_plan(load_level(level_path, cfg.tags), cfg, out), jobs)


def _hashes(out):
    return {p.relative_to(out).as_posix(): sha256_file(p) for p in sorted(out.rglob("*")) if p.is_file()
            and p.name not in ("report.json", "report.html")}


def test_outputs_are_byte_identical_across_job_counts(tmp_path):
    """--jobs 1 and --jobs 2 give the same level.glb, manifest and cache, byte for byte. The floor is a big
    task (threads split its blocks); the props are small ones (baked side by side, one thread each)."""
    objs = _scene()
    objs[0]["vertices"], objs[0]["faces"], objs[0]["normals"] = grid(100, -4.0, 4.0, -4.0, 4.0)
    assert 101 * 101 * 256 >= tasks.BIG_TASK_RAYS
    level = write_level(tmp_path / "level.glb", objs)
    _bake(level, tmp_path / "j1", jobs=1)
    _bake(level, tmp_path / "j2", jobs=2)
    h1, h2 = _hashes(tmp_path / "j1"), _hashes(tmp_path / "j2")
    assert "level.glb" in h1 and "manifest.json" in h1 and h1 == h2


def test_unchanged_second_bake_rebakes_nothing(tmp_path):
    level = write_level(tmp_path / "level.glb", _scene())
    first = _bake(level, tmp_path / "out")
    before = _hashes(tmp_path / "out")
    second = _bake(level, tmp_path / "out")
    totals = second["stages"]["vertex_ao"]["totals"]
    assert first["stages"]["vertex_ao"]["totals"]["baked"] == 4
    assert totals["baked"] == 0 and totals["cached"] == 4 and totals["rays"] == 0
    assert all(o["cached"] for o in second["stages"]["vertex_ao"]["objects"])
    assert [o["receivers"] for o in second["stages"]["vertex_ao"]["objects"]] == [
        o["receivers"] for o in first["stages"]["vertex_ao"]["objects"]]
    assert _hashes(tmp_path / "out") == before


def test_changed_object_rebakes_only_what_depends_on_it(tmp_path):
    """A prop's own setting re-bakes that prop; moving a structural object re-bakes the structural ones within
    its reach (here both)."""
    objs = _scene()
    level = write_level(tmp_path / "level.glb", objs)
    _bake(level, tmp_path / "out")
    objs[2]["settings"] = {"vertex_ao": {"samples": 64}}
    write_level(level, objs)
    rep = _bake(level, tmp_path / "out")
    baked = {o["name"] for o in rep["stages"]["vertex_ao"]["objects"] if not o["cached"]}
    assert baked == {"crate"}
    objs[1]["vertices"] = objs[1]["vertices"] + [0, 0, 0.1]
    write_level(level, objs)
    rep = _bake(level, tmp_path / "out")
    baked = {o["name"] for o in rep["stages"]["vertex_ao"]["objects"] if not o["cached"]}
    assert baked == {"floor", "top"}
    assert len(list((tmp_path / "out" / "cache" / "vertex_ao").glob("*.npy"))) == 4  # stale results pruned


def test_stage_without_inputs_is_left_out_and_writes_nothing(tmp_path):
    """No receivers tagged for vertex_ao: the plan says why, no cache folder (an earlier bake's is removed),
    no _AO in the output."""
    level = write_level(tmp_path / "level.glb", _scene())
    _bake(level, tmp_path / "out")
    rep = _bake(level, tmp_path / "out", receivers=["character"])
    assert rep["stages"]["vertex_ao"] == {"status": "skipped", "reason": "no objects tagged character"}
    assert not (tmp_path / "out" / "cache").exists()
    assert read_ao(tmp_path / "out" / "level.glb") == {}


def test_output_glb_passes_khronos_validator_and_keeps_nodes(tmp_path):
    level = write_level(tmp_path / "level.glb", _scene())
    _bake(level, tmp_path / "out")
    out = tmp_path / "out" / "level.glb"
    report = validate(out)
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"][:5]
    src, dst = gltf.read(level).json, gltf.read(out).json
    assert [n["name"] for n in src["nodes"]] == [n["name"] for n in dst["nodes"]]
    assert [n.get("matrix") for n in src["nodes"]] == [n.get("matrix") for n in dst["nodes"]]
    for name, ao in read_ao(out).items():
        assert ao.dtype == np.float32 and np.all((ao >= 0) & (ao <= 1)), name
    acc = dst["accessors"][dst["meshes"][0]["primitives"][0]["attributes"]["_AO"]]
    assert (acc["componentType"], acc["type"]) == (5126, "SCALAR")


def test_manifest_lists_inputs_settings_and_every_baked_file(tmp_path):
    """Every file the bake wrote (the cache is its working state, not an output) with its hash."""
    level = write_level(tmp_path / "level.glb", _scene())
    _bake(level, tmp_path / "out", samples=64)
    out = tmp_path / "out"
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["inputs"][0]["sha256"] == load_level(level).input_hash
    assert manifest["settings"]["stages"]["vertex_ao"]["samples"] == 64
    assert manifest["files"] == {k: v for k, v in _hashes(out).items()
                                 if k != "manifest.json" and not k.startswith("cache/")}
    report = json.loads((out / "report.json").read_text())
    for obj in report["stages"]["vertex_ao"]["objects"]:
        assert {"receivers", "samples", "rays", "seconds", "mean_se", "p95_se"} <= set(obj)
    assert report["stages"]["vertex_ao"]["totals"]["rays_per_second"] > 0


def _instances(tags):
    ring = trimesh.creation.annulus(0.3, 0.5, 0.6, sections=12)
    w = gltf.Writer()
    add_mesh(w, "ring_a", ring.vertices, ring.faces, extras={"bake": {"tags": tags}})
    for k, (x, rot) in enumerate([(0.4, [0, 0, 0.7071068, 0.7071068]), (3.0, [0, 0, 0, 1])]):
        w.json["nodes"].append({"name": f"ring_{'bc'[k]}", "mesh": 0, "translation": [x, 0, 0], "rotation": rot,
                                "extras": {"bake": {"tags": tags}}})
        w.json["scenes"][0]["nodes"].append(len(w.json["nodes"]) - 1)
    return w.glb()


def test_instanced_self_ao_mesh_is_baked_once_and_shared(tmp_path):
    """Three nodes of one mesh (rigid): one task, one `_AO` on the one shared mesh."""
    (tmp_path / "level.glb").write_bytes(_instances(["rigid"]))
    rep = _bake(tmp_path / "level.glb", tmp_path / "out")
    objects = rep["stages"]["vertex_ao"]["objects"]
    assert len(objects) == 1 and objects[0]["instances"] == ["ring_a", "ring_b", "ring_c"]
    doc = gltf.read(tmp_path / "out" / "level.glb").json
    assert len(doc["meshes"]) == 1 and {n["mesh"] for n in doc["nodes"]} == {0}
    assert validate(tmp_path / "out" / "level.glb")["issues"]["numErrors"] == 0


def test_instanced_structural_mesh_gets_a_copy_per_node(tmp_path):
    """Structural AO depends on the neighbours, so each node gets its own mesh with its own `_AO`."""
    (tmp_path / "level.glb").write_bytes(_instances(["structural"]))
    _bake(tmp_path / "level.glb", tmp_path / "out")
    out = tmp_path / "out" / "level.glb"
    doc = gltf.read(out).json
    assert len(doc["meshes"]) == 3 and sorted(n["mesh"] for n in doc["nodes"]) == [0, 1, 2]
    ao = read_ao(out)
    assert not np.array_equal(ao["ring_a"], ao["ring_b"])  # ring_b overlaps ring_a, ring_c stands apart
    assert validate(out)["issues"]["numErrors"] == 0


def test_vertices_sharing_position_and_normal_get_one_value(tmp_path):
    """A UV seam: the grid's middle column duplicated for the right half's faces. Both copies, equal values."""
    v, f, nrm = grid(20, -2.0, 2.0, -2.0, 2.0)
    top_v, top_f = quad((-1, -0.5, 1), (1, -0.5, 1), (1, 0.5, 1), (-1, 0.5, 1))
    seam = np.where(np.isclose(v[:, 0], 0.0))[0]
    dup = np.arange(len(v), len(v) + len(seam))
    right = v[f].mean(axis=1)[:, 0] > 0
    remap = np.arange(len(v))
    remap[seam] = dup
    f = np.where(right[:, None], remap[f], f)
    v, nrm = np.concatenate([v, v[seam]]), np.concatenate([nrm, nrm[seam]])
    b = bake_objects(tmp_path, [
        {"name": "floor", "vertices": v, "faces": f, "normals": nrm, "tags": ["structural"]},
        {"name": "top", "vertices": top_v, "faces": top_f, "tags": ["structural"]}])["floor"]
    np.testing.assert_array_equal(b.ao[seam], b.ao[dup])
    assert np.any(b.ao[seam] < 1.0)


def test_adaptive_passes_reach_the_target_or_the_cap(tmp_path):
    """target_error: every receiver ends with SE <= target or with max_samples rays; cheaper ones stop
    earlier. One whose replicates all agree (SE 0: no ray hit) is not done before the rule of three bounds
    its error (3 / N <= target: 300 rays for 0.01), or its first pass would end it at any target."""
    objs = _scene()[:2]
    base = bake_objects(tmp_path / "base", objs, samples=64, method="point")["floor"]
    adapt = bake_objects(tmp_path / "adapt", objs, samples=64, target_error=0.01, max_samples=1024,
                         method="point")["floor"]
    per_pass = sampling.REPLICATES * 4
    assert np.all((adapt.se <= 0.01) | (adapt.samples + per_pass > 1024))
    assert np.all(adapt.samples[adapt.se == 0] >= 300)
    assert adapt.samples.min() < adapt.samples.max() and adapt.samples.max() > 64
    assert adapt.se.mean() < base.se.mean()


def test_distinct_vertices_far_from_the_origin_stay_distinct(tmp_path):
    """Three vertices 3 mm apart placed 1e5 units out by their node: three receivers (float32 rounding of
    the world positions would merge two of them)."""
    m = np.eye(4)
    m[0, 3] = 1e5
    v = np.array([[0, 0, 0], [0.003, 0, 0], [0, 1, 0]])
    obj = load_level(write_level(tmp_path / "l.glb", [{"name": "t", "vertices": v, "faces": [[0, 1, 2]],
                                                       "matrix": m}])).objects[0]
    first, inverse = tasks.unique_vertices(obj)
    assert len(first) == 3 and list(inverse) == [0, 1, 2]


def test_only_one_stage_keeps_the_others_outputs_and_manifest_as_baked(tmp_path):
    """After a full bake, `--only occluders` rewrites nothing else: level.glb (with its _AO and lightmap
    material), the fields, and the manifest (settings and stats of the stages it left out, from their
    cached results) are byte for byte as the full bake wrote them. The cache is not in the manifest."""
    from bake import config as config_mod

    level = write_level(tmp_path / "level.glb", _scene())
    cfg = config_mod.Config(stages={"vertex_ao": {"samples": 16}, "lightmap_ao": {"samples": 16},
                                    "ao_fields": {"samples": 16}})
    out = tmp_path / "out"
    pipeline.run(pipeline.make_plan(load_level(level, cfg.tags), cfg, out))
    before = _hashes(out)
    pipeline.run(pipeline.make_plan(load_level(level, cfg.tags), cfg, out, only=("occluders",)))
    assert _hashes(out) == before
    manifest = json.loads((out / "manifest.json").read_text())
    assert "lightmap_ao" in manifest["settings"]["stages"] and not any(k.startswith("cache/") for k in manifest["files"])


def test_only_refuses_when_another_stage_is_partly_cached(tmp_path):
    """After the crate changes, `--only occluders` cannot rebuild vertex_ao's outputs from its cache (the
    crate's AO is not baked): the plan refuses in one line naming the stage, exit 2, and OUT is untouched,
    instead of writing a level.glb without vertex AO beside the old files."""
    from click.testing import CliRunner

    from bake.files import BakeError
    from bake.cli import main

    objs = _scene()
    level = write_level(tmp_path / "level.glb", objs)
    cfg = config.Config(stages={"vertex_ao": {"samples": 16}, "lightmap_ao": {"receivers": []},
                                "ao_fields": {"receivers": [], "measure": []}})
    out = tmp_path / "out"
    pipeline.run(pipeline.make_plan(load_level(level, cfg.tags), cfg, out))
    before = _hashes(out)
    objs[2]["vertices"] = objs[2]["vertices"] * 1.5
    write_level(level, objs)
    try:
        pipeline.make_plan(load_level(level, cfg.tags), cfg, out, only=("occluders",))
        raise AssertionError("the plan did not refuse")
    except BakeError as e:
        assert "vertex_ao" in str(e) and "crate" in str(e) and "1 of its 4 tasks" in str(e)
    (tmp_path / "p.yaml").write_text("stages:\n  vertex_ao: {samples: 16}\n  lightmap_ao: {receivers: []}\n"
                                     "  ao_fields: {receivers: []}\n")
    res = CliRunner().invoke(main, ["level", str(level), "-o", str(out), "-c", str(tmp_path / "p.yaml"),
                                    "--only", "occluders"])
    assert res.exit_code == 2 and res.output.count("\n") == 1 and res.output.startswith("error: --only occluders:")
    assert _hashes(out) == before


def _prop_level(path, translation):
    """A crate (rigid: vertex AO, a lightmap and a field of its own, all self AO) turned 30 degrees about z
    and scaled 1.5 at `translation`, beside a structural floor that receives nothing."""
    v, f, nrm = grid(4, -4.0, 4.0, -4.0, 4.0)
    box = trimesh.creation.box(extents=(0.5, 0.7, 0.3))
    c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
    m = np.eye(4)
    m[:3, :3] = 1.5 * np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    m[:3, 3] = translation
    return write_level(path, [{"name": "floor", "vertices": v, "faces": f, "normals": nrm, "tags": ["structural"]},
                              {"name": "crate", "vertices": box.vertices, "faces": box.faces, "matrix": m}])


def _self_ao(level, out):
    on = {"receivers": ["rigid"], "samples": 32}
    cfg = config.Config(stages={"vertex_ao": {**on, "coarse": "warn"}, "lightmap_ao": {**on, "texels_per_unit": 8.0},
                                "ao_fields": on, "character_ao": {"receivers": []}, "level_volume": {"receivers": []}, "occluders": {"sources": []}})
    return pipeline.run(pipeline.make_plan(load_level(level, cfg.tags), cfg, out), 1)


def test_moved_prop_keeps_its_self_ao_bytes_and_rebakes_nothing(tmp_path):
    """Self AO is baked with the prop at the origin (`Task.subject`): moved 1e5 units away, the crate's
    vertex AO, lightmap and field re-bake nothing (0 rays, every task cached), and the outputs are byte for
    byte those of a fresh bake of the moved level; its `_AO`, lightmap page and field texture are those
    baked where it stood (only its transform and the field's sidecar change)."""
    near = _prop_level(tmp_path / "near.glb", [1.0, 2.0, 0.15])
    far = _prop_level(tmp_path / "far.glb", [1e5, -3e4, 0.15])
    _self_ao(near, tmp_path / "out")
    before = _hashes(tmp_path / "out")
    moved = _self_ao(far, tmp_path / "out")
    for name in ("vertex_ao", "lightmap_ao", "ao_fields"):
        totals = moved["stages"][name]["totals"]
        assert totals["baked"] == 0 and totals["cached"] == 1 and totals["rays"] == 0, name
    _self_ao(far, tmp_path / "fresh")
    assert _hashes(tmp_path / "out") == _hashes(tmp_path / "fresh")
    assert _hashes(tmp_path / "out")["fields/crate.json"] != before["fields/crate.json"]
    _self_ao(near, tmp_path / "out_near")
    assert np.array_equal(read_ao(tmp_path / "out_near" / "level.glb")["crate"],
                          read_ao(tmp_path / "fresh" / "level.glb")["crate"])
    for texture in ("lightmaps/page_0.exr", "fields/crate.exr"):  # pixels equal (headers name the input)
        a, b = (read_exr(tmp_path / d / texture)[0] for d in ("out_near", "fresh"))
        assert a.keys() == b.keys() and all(np.array_equal(a[c], b[c]) for c in a), texture


def test_a_bake_killed_while_writing_leaves_temp_files_the_next_bake_removes(tmp_path):
    """kill -9 in the write phase (the process kills itself at its third rename, its temporary file written
    and synced): a temporary file is left in OUT; the next bake removes it (its writer is gone), leaves no
    other, and OUT is as a clean bake's. A live writer's temporary file is kept."""
    level = write_level(tmp_path / "level.glb", _scene())
    script = ("import os, signal, sys\n"
              "calls = []\n"
              "real = os.replace\n"
              "def replace(a, b):\n"
              "    calls.append(a)\n"
              "    if len(calls) == 3:\n"
              "        os.kill(os.getpid(), signal.SIGKILL)\n"
              "    real(a, b)\n"
              "os.replace = replace\n"
              "from bake.cli import main\n"
              "main(sys.argv[1:])\n")
    args = ["level", str(level), "-o", str(tmp_path / "out"), "-c", "pipeline.yaml", "--jobs", "1",
            "--set", "vertex_ao.samples=16", "--set", "lightmap_ao.receivers=[]", "--set", "ao_fields.receivers=[]"]
    proc = subprocess.run([sys.executable, "-c", script, *args], capture_output=True, text=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    left = list((tmp_path / "out").rglob(".*.tmp"))
    assert len(left) == 1
    live = tmp_path / "out" / f".other.glb.{files._HOST}-{os.getpid()}.abc123.tmp"  # this process is alive
    live.write_bytes(b"x")
    assert CliRunner().invoke(main, args).exit_code == 0
    assert list((tmp_path / "out").rglob(".*.tmp")) == [live]
    live.unlink()
    assert CliRunner().invoke(main, ["validate", str(tmp_path / "out"), "--cameras", "4"]).exit_code == 0


def test_a_bake_that_cannot_fit_in_memory_is_refused_before_any_ray(tmp_path, monkeypatch):
    """Fields at 256 nodes along their longest side: the bound is 33 bytes per node of every field (kept
    until written) plus 72 per node of the largest (baking, one job). With one byte less available
    (MemAvailable, read through `pipeline.memory_available`, set here) the bake is one error line naming
    the fields' share, exit 2, nothing written; `bake plan` prints the bound; with one byte more it passes."""
    level = write_level(tmp_path / "level.glb", _scene())
    sets = ["vertex_ao.receivers=[]", "lightmap_ao.receivers=[]", "ao_fields.max_resolution=256",
            "ao_fields.resolution=256"]
    cfg = config.with_overrides(config.load("pipeline.yaml", set(pipeline.STAGES)), sets, set(pipeline.STAGES))
    plan = pipeline.make_plan(load_level(level, cfg.tags), cfg, tmp_path / "out")
    fields = next(sp for sp in plan.stages if sp.name == "ao_fields")
    nodes = [math.prod(fields_stage.object_grid(t.subject, t.settings)[0].dims) for t in fields.tasks]
    need, kept = pipeline.memory_needed(plan)
    assert max(nodes) > 200 ** 3 and kept == {"ao_fields": 33 * sum(nodes)}
    assert need == 33 * sum(nodes) + 72 * max(nodes)
    args = ["level", str(level), "-o", str(tmp_path / "out"), "-c", "pipeline.yaml", "--jobs", "1"] + [
        x for a in sets for x in ("--set", a)]
    monkeypatch.setattr(pipeline, "memory_available", lambda: need - 1)
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 2 and not (tmp_path / "out").exists(), res.output
    assert res.output.count("\n") == 1 and f"needs at least {need / 2 ** 30:.1f} GiB (ao_fields " in res.output
    planned = CliRunner().invoke(main, ["plan", *[a for a in args[1:] if a not in ("--jobs", "1")]]).output
    assert f"memory: at least {need / 2 ** 20:.0f} MiB with one job" in planned, planned
    monkeypatch.setattr(pipeline, "memory_available", lambda: need + 1)
    pipeline.check_memory(plan)


def test_a_moved_unskinned_character_is_baked_again_where_it_stands(tmp_path):
    """Character ellipsoids are fitted and kept in world space, so unlike self AO a moved (unskinned)
    character is baked again: its ellipsoid's world centre follows the node by exactly the move."""
    body_v, body_f = box((-0.2, 0.0, -0.15), (0.2, 1.8, 0.15))

    def bake_at(x):
        m = np.eye(4)
        m[0, 3] = x
        level = write_level(tmp_path / "lvl.glb", [{"name": "hero", "vertices": body_v, "faces": body_f,
                                                    "tags": ["character"], "matrix": m}])
        res = CliRunner().invoke(main, ["level", str(level), "-o", str(tmp_path / "out"), "-c", "pipeline.yaml",
                                        "--only", "character_ao", "--json"])
        assert res.exit_code == 0, res.output
        centre = json.loads((tmp_path / "out" / "characters" / "hero.json").read_text())["ellipsoids"][0]["world"]
        return json.loads(res.output)["stages"]["character_ao"]["totals"], np.array(centre["centre"])

    _, before = bake_at(0.0)
    totals, after = bake_at(3.0)
    assert totals["baked"] == 1 and totals["cached"] == 0
    np.testing.assert_allclose(after - before, [3.0, 0.0, 0.0], atol=1e-9)
