"""`bake validate`: a clean bake passes; an edited EXR, a deleted file and a changed input are each one clear
error and exit 1; the JSON report has severities and the visibility figures."""
from __future__ import annotations

import json

import pytest
import trimesh
from click.testing import CliRunner

from bake.cli import main
from conftest import write_level


def _objects(shift=0.0):
    g = trimesh.creation.box(bounds=[(-8, -0.2, -8), (8, 0, 8)])
    b = trimesh.creation.box(bounds=[(-2 + shift, 0, -6), (2 + shift, 3, -2)])
    c = trimesh.creation.box(bounds=[(3, 0, 1), (3.6, 0.6, 1.6)])
    hidden = trimesh.creation.box(bounds=[(-0.3, 0, -5), (0.3, 0.5, -4)])  # inside the building's shadow
    return [{"name": "ground", "vertices": g.vertices, "faces": g.faces, "tags": ["structural"]},
            {"name": "building", "vertices": b.vertices, "faces": b.faces, "tags": ["structural"]},
            {"name": "crate", "vertices": c.vertices, "faces": c.faces, "tags": ["field"]},
            {"name": "box_behind", "vertices": hidden.vertices, "faces": hidden.faces}]


def bake_objects(folder):
    """`_objects()` written to folder/lvl.glb and baked by every stage at 16 samples into folder/out."""
    level = write_level(folder / "lvl.glb", _objects())
    out = folder / "out"
    res = CliRunner().invoke(main, ["level", str(level), "-o", str(out), "-c", "pipeline.yaml",
                                    "--set", "vertex_ao.samples=16", "--set", "lightmap_ao.samples=16",
                                    "--set", "ao_fields.samples=16"])
    assert res.exit_code == 0, res.output
    return level, out


@pytest.fixture
def baked(tmp_path):
    return bake_objects(tmp_path)


def _validate(out, tmp_path):
    report = tmp_path / "validate.json"
    res = CliRunner().invoke(main, ["validate", str(out), "--json", str(report), "--cameras", "8"])
    return res, json.loads(report.read_text()) if report.exists() else None


def test_clean_bake_validates(baked, tmp_path):
    level, out = baked
    res, rep = _validate(out, tmp_path)
    assert res.exit_code == 0, res.output
    assert rep["errors"] == 0 and all(m["severity"] in ("error", "warning", "info") for m in rep["messages"])
    fig = rep["figures"]
    assert fig["cameras"] == 8 and fig["false_culls"] == 0 and fig["objects"] == 4
    assert 0 <= fig["cull_rate"] <= 1 and fig["occluder_triangles"] > 0


@pytest.mark.parametrize("tamper, code, text", [
    ("edit", "FILE_MODIFIED", "fields/crate.exr: its content differs from the manifest's hash"),
    ("delete", "FILE_MISSING", "lightmaps/page_0.exr: listed in the manifest but missing"),
    ("input", "STALE", "lvl.glb: the input changed since the bake; re-bake"),
])
def test_tampered_output_is_an_error(baked, tmp_path, tamper, code, text):
    level, out = baked
    if tamper == "edit":
        path = out / "fields" / "crate.exr"
        data = bytearray(path.read_bytes())
        data[-10] ^= 0xFF
        path.write_bytes(bytes(data))
    elif tamper == "delete":
        (out / "lightmaps" / "page_0.exr").unlink()
    else:
        write_level(level, _objects(shift=0.5))
    res, rep = _validate(out, tmp_path)
    assert res.exit_code == 1
    errors = [m for m in rep["messages"] if m["severity"] == "error"]
    assert len(errors) == 1 and errors[0]["code"] == code and text in errors[0]["message"]
    assert f"error: {code}: {text}" in res.output


def test_not_a_baked_directory_is_exit_2(tmp_path):
    res = CliRunner().invoke(main, ["validate", str(tmp_path)])
    assert res.exit_code == 2 and "no manifest.json" in res.output


def test_flags_at_the_top_and_strict_validation(tmp_path):
    """An object whose lightmap error exceeds max_error is flagged: one line in the bake's output, at the top
    of report.html, in the report and the manifest; `bake validate` warns, `--strict` exits 1 on it. A
    max_error the bake meets flags nothing, and changing it re-bakes nothing (judged after)."""
    from conftest import box
    floor_v, floor_f = box((-2, -0.1, -2), (2, 0.0, 2))
    wall_v, wall_f = box((-1, 0, -1), (1, 1.5, -0.8))
    level = write_level(tmp_path / "lvl.glb", [
        {"name": "floor", "vertices": floor_v, "faces": floor_f, "tags": ["structural"]},
        {"name": "corner", "vertices": wall_v, "faces": wall_f, "tags": ["structural"]}])
    out = tmp_path / "out"
    base = ["level", str(level), "-o", str(out), "-c", "pipeline.yaml", "--only", "lightmap_ao",
            "--set", "lightmap_ao.samples=32", "--set", "lightmap_ao.texels_per_unit=2"]
    res = CliRunner().invoke(main, base + ["--set", "lightmap_ao.max_error=0.001"])
    assert res.exit_code == 0, res.output
    flags = [line for line in res.output.splitlines() if line.startswith("flag: ")]
    assert flags and all("exceeds max_error 0.001" in f and "as measured" in f for f in flags)
    report = json.loads((out / "report.json").read_text())
    assert report["flags"] == [f[len("flag: "):] for f in flags]
    page = (out / "report.html").read_text()
    assert page.index("flag(s)") < page.index("<table>")
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["stages"]["lightmap_ao"]["flags"] == [f.split(": ", 1)[1] for f in report["flags"]]
    loose = CliRunner().invoke(main, ["validate", str(out), "--cameras", "4"])
    assert loose.exit_code == 0 and "warning: FLAGGED" in loose.output, loose.output
    strict = CliRunner().invoke(main, ["validate", str(out), "--cameras", "4", "--strict"])
    assert strict.exit_code == 1 and "error: FLAGGED: lightmap_ao: floor" in strict.output, strict.output
    res = CliRunner().invoke(main, base + ["--set", "lightmap_ao.max_error=1.0"])
    assert res.exit_code == 0 and "flag: " not in res.output
    assert json.loads((out / "report.json").read_text())["stages"]["lightmap_ao"]["totals"]["cached"] == 2
    assert CliRunner().invoke(main, ["validate", str(out), "--cameras", "4", "--strict"]).exit_code == 0
