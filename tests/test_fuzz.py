"""Property-based fuzzing (hypothesis, derandomized: the same examples every run) of the importer and the
pipeline file: whatever the mutation, the result is a level or one `BakeError` line, never another
exception; every level that loads is written (`output.level_glb`) as a glTF the Khronos validator accepts.
The long run, through whole bakes, is benchmarks/fuzz.py."""
from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings, strategies as st

from bake import config, output, pipeline
from bake.formats import gltf
from bake.files import BakeError
from bake.formats.gltf_validator import validate_many
from bake.scene import load_level
from bake.cli import STAGES
from conftest import box, glb_bytes, json_paths, write_level

FUZZ = settings(max_examples=150, derandomize=True, deadline=None, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
JSON = st.recursive(st.none() | st.booleans() | st.integers(-3, 2 ** 33) | st.floats(-1e39, 1e39)
                    | st.sampled_from(["", "x", "5", "CON", "../a", "data:,", "a" * 120]),
                    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=3),
                    max_leaves=6)


@pytest.fixture(scope="module")
def seed(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fuzz_seed")
    fv, ff = box((-2, -0.1, -2), (2, 0.0, 2))
    cv, cf = box((-0.3, 0.0, -0.3), (0.3, 0.6, 0.3))
    path = write_level(folder / "seed.glb", [{"name": "floor", "vertices": fv, "faces": ff, "tags": ["structural"]},
                                             {"name": "crate", "vertices": cv, "faces": cf,
                                              "matrix": np.diag([1.0, 2.0, 1.0, 1.0])}])
    return path.read_bytes(), gltf.read(path)


def _edit(js, edits):
    """Apply (path choice, new value or None to delete) edits to a copy of `js`; edits after every path is
    deleted leave the empty document as it is."""
    js = json.loads(json.dumps(js))
    for choice, value in edits:
        paths = [p for p in json_paths(js) if p]
        if not paths:
            break
        path = paths[choice % len(paths)]
        parent = js
        for k in path[:-1]:
            parent = parent[k]
        if value is None and isinstance(parent, dict):
            del parent[path[-1]]
        else:
            parent[path[-1]] = value
    return js


def _one_line(fn) -> object | None:
    """fn()'s value, or None when it raised a one-line BakeError; any other exception fails the test."""
    try:
        return fn()
    except BakeError as e:
        assert "\n" not in str(e) and str(e), repr(e)
        return None


@pytest.fixture(scope="module")
def loaded(tmp_path_factory):
    """Levels that loaded, written out at the end and validated in one Node.js process."""
    folder = tmp_path_factory.mktemp("fuzz_out")
    paths = []
    yield lambda level: paths.append(_write(folder / f"out{len(paths)}.glb", output.level_glb(level, [])))
    reports = validate_many(paths)
    bad = [(p.name, r["issues"]["messages"][0]["code"]) for p, r in zip(paths, reports) if r["issues"]["numErrors"]]
    assert not bad, bad


def _write(path, data):
    path.write_bytes(data)
    return path


@FUZZ
@given(edits=st.lists(st.tuples(st.integers(0, 10 ** 6), JSON | st.none()), min_size=1, max_size=3))
def test_mutated_gltf_json_loads_or_is_one_error_line(seed, loaded, tmp_path, edits):
    data, doc = seed
    path = tmp_path / "m.glb"
    path.write_bytes(glb_bytes(_edit(doc.json, edits), doc.buffers[0]))
    level = _one_line(lambda: load_level(path))
    if level is not None:
        loaded(level)


@FUZZ
@given(flips=st.lists(st.tuples(st.integers(0, 10 ** 6), st.integers(0, 255)), min_size=1, max_size=6),
       cut=st.none() | st.integers(0, 10 ** 6))
def test_mutated_glb_bytes_load_or_are_one_error_line(seed, loaded, tmp_path, flips, cut):
    data = bytearray(seed[0])
    for i, b in flips:
        data[i % len(data)] = b
    if cut is not None:
        del data[cut % len(data):]
    path = tmp_path / "b.glb"
    path.write_bytes(bytes(data))
    level = _one_line(lambda: load_level(path))
    if level is not None:
        loaded(level)


@FUZZ
@given(edits=st.lists(st.tuples(st.integers(0, 10 ** 6), JSON | st.none()), min_size=1, max_size=3),
       raw=st.none() | st.binary(max_size=8))
def test_mutated_pipeline_file_loads_or_is_one_error_line(tmp_path, edits, raw):
    cfg = yaml.safe_load(open("pipeline.yaml").read())
    text = yaml.safe_dump(_edit(cfg, edits)).encode()
    if raw is not None:
        text = raw + text
    path = tmp_path / "p.yaml"
    path.write_bytes(text)
    cfg = _one_line(lambda: config.load(path, set(STAGES)))
    if cfg is not None:
        for stage in STAGES.values():
            _one_line(lambda: pipeline.stage_settings(stage, cfg))
