"""Tags (`bake.tags`): the precedences where tags contradict, and, over meaning rather than bytes, every
configuration a user can write (tag assignments x object kinds x --only x settings at their extremes)
plans and bakes, or is one error line with exit 2 and OUT as it was; what bakes is a valid glTF."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings, strategies as st

from bake import tags
from bake.ao import estimator
from bake.cli import main
from bake.formats.gltf_validator import validate_many
from bake.scene import load_level
from conftest import box, grid, merge, write_level

STAGES = ("vertex_ao", "lightmap_ao", "ao_fields", "character_ao", "occluders")


@pytest.mark.parametrize("rule", tags.RULES, ids=lambda r: f"{'+'.join(sorted(r.when))}{'-skinned' if r.skinned else ''}")
def test_each_precedence_drops_its_tag_and_keeps_a_role(rule):
    resolved, applied = tags.resolve(set(rule.when), rule.skinned)
    assert rule in applied and rule.drop not in resolved
    assert resolved & tags.ROLES and resolved <= tags.KNOWN
    if not rule.skinned:  # the same tags on a static mesh keep them when no other rule applies
        kept, none = tags.resolve(set(rule.when) - {rule.drop}, False)
        assert not none and set(rule.when) - {rule.drop} <= kept


def test_compatible_tags_are_kept():
    assert tags.resolve({"character", "rigid"}, True) == (frozenset({"character", "rigid"}), [])
    assert tags.resolve({"field"}, False) == (frozenset({"field", "rigid"}), [])
    assert tags.resolve({"structural", "occluder", "no_occluder"}, False)[0] == {"structural", "no_occluder"}
    assert tags.resolve(set(), True) == (frozenset({"rigid"}), [])


def _skinned_box(name, lo, hi, tags_=()):
    v, f = box(lo, hi)
    return {"name": name, "vertices": v, "faces": f, "skinned": True, "tags": list(tags_)}


def test_structural_everything_on_a_level_with_a_character_warns_once_per_rule(tmp_path):
    """`tags: {structural: ["*"]}` on a level with a character and field props: the character keeps its
    role and loses `structural`, the field props theirs, one warning per rule naming the objects."""
    fv, ff, _ = grid(4, -2, 2, -2, 2)
    objects = [{"name": "floor", "vertices": fv, "faces": ff}, _skinned_box("hero", (0, 0, 0), (0.3, 0.3, 1.8), ["character"])]
    for k in range(5):
        v, f = box((k - 2, -1, 0), (k - 1.6, -0.6, 0.4))
        objects.append({"name": f"crate_{k}", "vertices": v, "faces": f, "tags": ["field"]})
    level = load_level(write_level(tmp_path / "l.glb", objects), {"structural": ["*"]})
    by = {o.name: o.tags for o in level.objects}
    assert by["floor"] == {"structural"} and by["hero"] == {"character"}
    assert all(by[f"crate_{k}"] == {"field", "rigid"} for k in range(5))
    said = [w for w in level.warnings if "dropped" in w]
    assert len(said) == 2, level.warnings
    assert said[0].startswith("hero: tagged structural on a skinned mesh")
    assert said[1].startswith("crate_0, crate_1, crate_2 and 2 more: tagged field and structural")


# ---------------------------------------------------------------------------------------------------
# Every configuration: hypothesis over tags, kinds, --only and settings at their extremes.

def _kinds() -> dict[str, dict]:
    """One object of each kind a level holds, around a 4 x 4 m floor."""
    fv, ff, _ = grid(4, -2, 2, -2, 2)
    crate = box((-0.4, -0.4, 0.0), (0.4, 0.4, 0.8))
    v, f = merge(box((0.6, 0.6, 0), (1.0, 1.0, 0.4)), (np.float64([[0.7, 0.7, 0.4]] * 3), np.int64([[0, 1, 2]])))
    sphere = trimesh.creation.icosphere(2, 0.3)
    empty_v = np.float64([[0, 0, 0], [1, 0, 0], [2, 0, 0]])
    return {
        "floor": {"name": "floor", "vertices": fv, "faces": ff},
        "crate": {"name": "crate", "vertices": crate[0], "faces": crate[1]},
        "instance": {"name": "crate_copy", "instance_of": "crate", "matrix": np.array(
            [[1, 0, 0, -1.2], [0, 1, 0, 1.2], [0, 0, 1, 0], [0, 0, 0, 1.0]])},
        "skinned": _skinned_box("hero", (-1.5, -1.5, 0), (-1.2, -1.2, 1.8)),
        "ball": {"name": "ball", "vertices": np.asarray(sphere.vertices) + [1.2, -1.2, 0.3],
                 "faces": np.asarray(sphere.faces)},
        "degenerate": {"name": "post", "vertices": v, "faces": f},  # one zero-area triangle among good ones
        "empty": {"name": "nothing", "vertices": empty_v, "faces": np.int64([[0, 1, 2]])},  # all degenerate
    }


#: Each stage's settings at their extremes: (key, values) drawn from, the defaults otherwise. The bake run
#: keeps the costly ones small (BAKE_LIMITS); the plan run takes them all.
EXTREMES = {
    "vertex_ao": {"samples": [1, 8, estimator.MAX_SAMPLES], "distance": [1e-6, 0.5, "inf"], "falloff": [0, 1e6],
                  "replicates": [2, 64], "max_error": [1e-9, 1], "method": ["point", "least_squares"],
                  "points_per_vertex": [0.25, 64], "check_points": [16], "coarse": ["warn", "lightmap"],
                  "target_error": [None, 1e-9], "max_samples": [8, estimator.MAX_SAMPLES]},
    "lightmap_ao": {"samples": [1, 8, estimator.MAX_SAMPLES], "distance": [1e-6, 0.5, "inf"], "falloff": [0, 1e6],
                    "texels_per_unit": [1e-3, 4, 64], "page_size": [16, 64, 1024], "max_resolution": [8, 1024],
                    "padding": [1, 64], "check_points": [16], "props_texels_per_unit": [1e-3, 64]},
    "ao_fields": {"samples": [1, 8, estimator.MAX_SAMPLES], "distance": [1e-6, 0.5, 1e6], "falloff": [0, 1e6],
                  "voxel_size": [1e-3, 0.25, 1e3], "max_resolution": [2, 64], "resolution": [None, 2]},
    "character_ao": {"coverage": [1e-6, 1], "min_volume": [0, 0.999], "fit": ["inertia", "cover"],
                     "mapping": ["cone", "unit_sphere"], "check_samples": [16]},
    "occluders": {"chunk_triangles": [1, 65536], "weld_tolerance": [0, 1e6], "conservative_tolerance": [1e-9, 1e6],
                  "select_views": [1, 8], "simplify": ["exact", "bounded", "none"], "select": [True, False]},
}
#: In bakes: no more rays than a test can afford (the plan run is where the maximum is tried).
BAKE_LIMITS = {"samples": 16, "max_samples": 16, "select_views": 8}
#: Every ray stage's samples in bakes unless drawn: cheap.
CHEAP = {"vertex_ao": {"samples": 16, "check_points": 16}, "lightmap_ao": {"samples": 8, "check_points": 16},
         "ao_fields": {"samples": 8}, "character_ao": {"check_samples": 16}, "occluders": {"select_views": 8}}


@st.composite
def configurations(draw, bake: bool):
    kinds = _kinds()
    common = sorted(set(kinds) - {"empty"})
    present = draw(st.lists(st.sampled_from(common), min_size=1, max_size=5, unique=True))
    if draw(st.integers(0, 9)) == 5:  # an empty mesh fails the import whatever else: rarely
        present.append("empty")
    if "instance" in present and "crate" not in present:
        present.append("crate")
    present.sort(key=lambda k: k == "instance")  # an instance after the mesh it shares
    objects, rules = [], {}
    for kind in present:
        obj = dict(kinds[kind])
        given = draw(st.lists(st.sampled_from(sorted(tags.KNOWN)), max_size=3, unique=True))
        if draw(st.booleans()):
            obj["tags"] = list(obj.get("tags", [])) + given
        else:
            for tag in given:
                rules.setdefault(tag, []).append(obj["name"])
        objects.append(obj)
    if draw(st.booleans()):  # a glob as wide as a level from elsewhere gets first
        rules.setdefault(draw(st.sampled_from(sorted(tags.KNOWN))), []).append("*")
    stages = {name: dict(CHEAP[name]) if bake else {} for name in STAGES}
    for name in draw(st.lists(st.sampled_from(STAGES), max_size=3, unique=True)):
        for key in draw(st.lists(st.sampled_from(sorted(EXTREMES[name])), min_size=1, max_size=3, unique=True)):
            value = draw(st.sampled_from(EXTREMES[name][key]))
            if bake and key in BAKE_LIMITS and isinstance(value, int) and value > BAKE_LIMITS[key]:
                value = BAKE_LIMITS[key]
            stages[name][key] = value
    only = draw(st.lists(st.sampled_from(STAGES), max_size=2, unique=True))
    return objects, {"tags": rules, "stages": stages}, only


@pytest.fixture(scope="module")
def good_out(tmp_path_factory):
    """An OUT holding a good bake (of the floor and the crate), copied into each case's OUT first."""
    folder = tmp_path_factory.mktemp("good")
    kinds = _kinds()
    level = write_level(folder / "good.glb", [kinds["floor"] | {"tags": ["structural"]}, kinds["crate"]])
    (folder / "p.yaml").write_text(yaml.safe_dump({"stages": {k: dict(v) for k, v in CHEAP.items()}}))
    res = CliRunner().invoke(main, ["level", str(level), "-c", str(folder / "p.yaml"), "-o", str(folder / "out")])
    assert res.exit_code == 0, res.output
    return folder / "out"


def _tree(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


def _case(tmp: Path, good: Path, objects, pipeline_file, only, command: str) -> tuple[int, str, Path]:
    """Write the level and pipeline file, run `bake COMMAND` into a copy of the good OUT: (exit code,
    stderr, OUT). Exit 2 must be one error line and leave OUT's files as they were (cache entries the
    bake wrote before failing may be added)."""
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    level = write_level(tmp / "level.glb", objects)
    (tmp / "pipeline.yaml").write_text(yaml.safe_dump(pipeline_file))
    out = tmp / "out"
    shutil.copytree(good, out)
    before = _tree(out)
    args = [command, str(level), "-c", str(tmp / "pipeline.yaml"), "-o", str(out)] + [
        a for s in only for a in ("--only", s)] + (["--no-report-pictures"] if command == "level" else [])
    res = CliRunner().invoke(main, args)
    assert res.exit_code in (0, 2), f"exit {res.exit_code}: {res.output}"
    if res.exit_code == 2:
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
        after = _tree(out)
        assert {k: v for k, v in after.items() if not k.startswith("cache/")} == \
            {k: v for k, v in before.items() if not k.startswith("cache/")}
        assert all(after.get(k) == v for k, v in before.items())
    return res.exit_code, res.stderr, out


OUTCOMES: dict[str, dict[str, int]] = {"plan": {}, "level": {}, "stages baked": {}}


def _count(command: str, code: int, stderr: str) -> None:
    # An error line is "error: <object or file>: <problem>": counted by its problem's first words.
    key = ("planned" if command == "plan" else "baked") if code == 0 else "error: " + " ".join(stderr.split(": ", 2)[-1].split()[:4])
    OUTCOMES[command][key] = OUTCOMES[command].get(key, 0) + 1


@settings(max_examples=200, derandomize=True, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(case=configurations(bake=False))
def test_every_configuration_plans_or_is_one_line(case, tmp_path, good_out):
    objects, pipeline_file, only = case
    code, err, _ = _case(tmp_path / "case", good_out, objects, pipeline_file, only, "plan")
    _count("plan", code, err)


@pytest.fixture(scope="module")
def baked(tmp_path_factory):
    """level.glb files of cases that baked, validated together in one Node.js process at the end."""
    folder = tmp_path_factory.mktemp("baked")
    paths = []

    def keep(out: Path) -> None:
        paths.append(folder / f"level_{len(paths)}.glb")
        shutil.copy(out / "level.glb", paths[-1])

    yield keep
    reports = validate_many(paths) if paths else []
    bad = [(p.name, r["issues"]["messages"][0]) for p, r in zip(paths, reports) if r["issues"]["numErrors"]]
    assert not bad, bad
    print(f"\nconfigurations: {OUTCOMES}, {len(paths)} level.glb validated")


@settings(max_examples=150, derandomize=True, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(case=configurations(bake=True))
def test_every_configuration_bakes_or_is_one_line_and_writes_a_valid_gltf(case, tmp_path, good_out, baked):
    objects, pipeline_file, only = case
    code, err, out = _case(tmp_path / "case", good_out, objects, pipeline_file, only, "level")
    _count("level", code, err)
    if code == 0:
        report = json.loads((out / "report.json").read_text())
        for name, stage in report["stages"].items():
            if stage.get("totals", {}).get("objects"):
                OUTCOMES["stages baked"][name] = OUTCOMES["stages baked"].get(name, 0) + 1
        baked(out)
