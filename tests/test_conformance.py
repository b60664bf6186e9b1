"""Inputs the Khronos validator rejects (`bake.formats.conformance`, `bake.formats.gltf.read`): each refused with one
error line (exit 2, nothing written) or repaired with a warning so that the level.glb written validates;
and reads bounded by what the bufferViews use."""
from __future__ import annotations

import base64
import json
import re
import resource
import struct

import numpy as np
import pytest
from click.testing import CliRunner

from bake.formats import gltf
from bake.files import BakeError
from bake.formats.gltf_validator import validate_many
from bake.scene import load_level
from bake.cli import main
from conftest import box, glb_bytes, write_level

SETS = ["--set", "vertex_ao.samples=16", "--set", "lightmap_ao.receivers=[]", "--set", "ao_fields.receivers=[]",
        "--set", "occluders.sources=[]"]


def _level(tmp_path):
    """A floor and a crate; returns the document read back."""
    fv, ff = box((-2, -0.1, -2), (2, 0.0, 2))
    cv, cf = box((-0.3, 0.0, -0.3), (0.3, 0.6, 0.3))
    path = write_level(tmp_path / "base.glb", [{"name": "floor", "vertices": fv, "faces": ff, "tags": ["structural"]},
                                               {"name": "crate", "vertices": cv, "faces": cf,
                                                "normals": (cv - [0, 0.3, 0]) / np.linalg.norm(cv - [0, 0.3, 0], axis=1)[:, None]}])
    return gltf.read(path)


def _bake(tmp_path, data: bytes, name="lvl.glb"):
    level = tmp_path / name
    level.write_bytes(data)
    return CliRunner().invoke(main, ["level", str(level), "-o", str(tmp_path / "out"), "-c", "pipeline.yaml", *SETS])


def _normals_off(js, doc):
    """The crate's NORMAL accessor scaled by 3 (and one vector zeroed): ACCESSOR_VECTOR3_NON_UNIT."""
    acc = js["meshes"][1]["primitives"][0]["attributes"]["NORMAL"]
    n = gltf.accessor(doc, acc) * 3
    n[0] = 0
    view = js["bufferViews"][js["accessors"][acc]["bufferView"]]
    body = bytearray(doc.buffers[0])
    body[view["byteOffset"]:view["byteOffset"] + n.nbytes] = n.astype("<f4").tobytes()
    return bytes(body)


REPAIRS = {
    "min/max recomputed": (lambda js, d: js["accessors"][0].update(min=[-9.0, 0.0, 0.0], max=[1.0]), "min/max"),
    "POSITION without bounds": (lambda js, d: [js["accessors"][0].pop(k) for k in ("min", "max")], "min/max"),
    "normals normalized": (_normals_off, "NORMAL vector(s) not of unit length"),
    "skin on a rigid mesh": (lambda js, d: (js.setdefault("skins", []).append({"joints": [0]}),
                                            js["nodes"][1].update(skin=0)), "skin on a mesh without joints"),
    "dangling camera": (lambda js, d: js["nodes"][1].update(camera=4), "camera 4 does not exist: dropped"),
    "dangling material": (lambda js, d: js["meshes"][1]["primitives"][0].update(material=2),
                          "material 2 does not exist: dropped"),
    "morph weights, no targets": (lambda js, d: js["nodes"][1].update(weights=[0.5]), "'weights' do not match"),
    "required, not used": (lambda js, d: js.update(extensionsRequired=["KHR_texture_transform"]),
                           "required but was not listed as used: added"),
}


def test_repairs_warn_and_the_output_validates(tmp_path):
    """Each repair: exit 0, a warning naming what was repaired, the input rejected by the validator and
    the written level.glb accepted."""
    inputs, outputs = [], []
    for k, (name, (edit, warning)) in enumerate(REPAIRS.items()):
        doc = _level(tmp_path)
        js = json.loads(json.dumps(doc.json))
        body = edit(js, doc)
        folder = tmp_path / f"case{k}"
        folder.mkdir()
        data = glb_bytes(js, body if isinstance(body, bytes) else doc.buffers[0])
        res = _bake(folder, data)
        assert res.exit_code == 0, (name, res.output)
        assert warning in res.output, (name, res.output)
        inputs.append(folder / "lvl.glb")
        outputs.append(folder / "out" / "level.glb")
    reports = validate_many(inputs + outputs)
    for name, rin, rout in zip(REPAIRS, reports[:len(inputs)], reports[len(inputs):]):
        assert rin["issues"]["numErrors"] > 0, name  # the input really was invalid
        assert rout["issues"]["numErrors"] == 0, (name, rout["issues"]["messages"][:3])


@pytest.mark.parametrize("edit, message", [
    (lambda js: js["nodes"][1].update(matrix=[1, 0.5, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]),
     r"node 1 \('crate'\): 'matrix' is not translation x rotation x scale"),
    (lambda js: js["meshes"][1]["primitives"][0].update(targets=[{}]), r"morph target 0 has no attributes"),
    (lambda js: js.update(extensionsRequired=["KHR_draco_mesh_compression"],
                          extensionsUsed=["KHR_draco_mesh_compression"]),
     r"requires the glTF extension KHR_draco_mesh_compression"),
    (lambda js: js["meshes"][1]["primitives"][0]["attributes"].update(TEXCOORD_0=99),
     r"TEXCOORD_0: accessor 99 does not exist"),
    (lambda js: js["accessors"].append({"bufferView": 0, "componentType": 5126, "count": 10 ** 6, "type": "VEC3"}),
     r"accessor \d+ declares 1000000 elements, its bufferView is too small"),
    (lambda js: js["meshes"][1]["primitives"][0]["attributes"].update(TEXCOORD_0=js["meshes"][1]["primitives"][0]["indices"]),
     r"crate: primitive 0: TEXCOORD_0 has 36 elements, POSITION 8"),
    (lambda js: js["accessors"][0].update(count=0), r"accessor 0: 'count' must be an integer >= 1, got 0"),
], ids=["non-TRS matrix", "empty morph target", "draco required", "missing accessor", "accessor too long",
        "unequal counts", "count 0"])
def test_refusals_are_one_line_and_write_nothing(tmp_path, edit, message):
    doc = _level(tmp_path)
    js = json.loads(json.dumps(doc.json))
    edit(js)
    res = _bake(tmp_path, glb_bytes(js, doc.buffers[0]))
    assert res.exit_code == 2 and not (tmp_path / "out").exists(), res.output
    errors = [ln for ln in res.output.splitlines() if not ln.startswith("warning: ")]
    assert len(errors) == 1 and errors[0].startswith("error: "), res.output
    assert re.search(message, errors[0]), errors[0]


def _chunks(doc) -> tuple[bytes, bytes]:
    text = json.dumps(doc.json).encode()
    return text + b" " * (-len(text) % 4), doc.buffers[0]


@pytest.mark.parametrize("build, message", [
    (lambda j, b: struct.pack("<III", gltf.GLB_MAGIC, 2, 12 + 8 + len(j) + 8 + len(b) + 3)
     + struct.pack("<II", len(j), gltf.CHUNK_JSON) + j + struct.pack("<II", len(b) + 3, gltf.CHUNK_BIN) + b + b"\0\0\0",
     "length not a multiple of 4"),
    (lambda j, b: struct.pack("<III", gltf.GLB_MAGIC, 2, 12 + 8 + len(j) + 2 * (8 + len(b)))
     + struct.pack("<II", len(j), gltf.CHUNK_JSON) + j + 2 * (struct.pack("<II", len(b), gltf.CHUNK_BIN) + b),
     "a second BIN chunk"),
    (lambda j, b: struct.pack("<III", gltf.GLB_MAGIC, 2, 12 + 8 + len(j) + 8 + len(b))
     + struct.pack("<II", len(j), gltf.CHUNK_JSON) + j + struct.pack("<II", len(b) + 64, gltf.CHUNK_BIN) + b,
     "runs past the end of the file"),
    (lambda j, b: struct.pack("<III", gltf.GLB_MAGIC, 2, 12 + 8 + len(j) + 8 + len(b) + 4)
     + struct.pack("<II", len(j), gltf.CHUNK_JSON) + j + struct.pack("<II", len(b), gltf.CHUNK_BIN) + b,
     "header declares"),
], ids=["unaligned chunk", "duplicate chunk", "chunk too big", "length mismatch"])
def test_glb_container_errors_are_refused(tmp_path, build, message):
    """The GLB container errors the validator reports (GLB_CHUNK_LENGTH_UNALIGNED, GLB_DUPLICATE_CHUNK,
    GLB_CHUNK_TOO_BIG, GLB_LENGTH_MISMATCH) were accepted silently; now one line each."""
    path = tmp_path / "c.glb"
    path.write_bytes(build(*_chunks(_level(tmp_path))))
    assert validate_many([path])[0]["issues"]["numErrors"] > 0
    with pytest.raises(BakeError, match=message):
        gltf.read(path)


def _external(tmp_path, uri: str, byte_length: int, name: str = "ext.gltf"):
    """The level as .gltf (`name`) with its buffer at `uri` (declared `byte_length`)."""
    doc = _level(tmp_path)
    js = json.loads(json.dumps(doc.json))
    js["buffers"] = [{"uri": uri, "byteLength": byte_length}]
    path = tmp_path / name
    path.write_text(json.dumps(js))
    return path, doc.buffers[0]


def test_a_huge_buffer_file_is_read_only_as_far_as_its_views_reach(tmp_path):
    """A 6 GiB buffer file (sparse on disk) whose views use its first few hundred bytes: the level loads
    and the process grows by far less than the file (MemoryError before)."""
    path, body = _external(tmp_path, "big.bin", 6 << 30)
    with open(tmp_path / "big.bin", "wb") as f:
        f.write(body)
        f.truncate(6 << 30)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    level = load_level(path)
    assert len(level.objects) == 2 and len(level.document.buffers[0]) <= len(body)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 200 << 10  # KiB: under 200 MiB


def test_data_uris_are_capped_and_read_as_far_as_used(tmp_path):
    """A data: URI beyond 64 MiB of base64 is refused in one line (1.3 GB RSS for 48 bytes used before); a
    smaller one with unused tail bytes decodes only what the views use."""
    doc = _level(tmp_path)
    small, body = _external(tmp_path, "data:application/octet-stream;base64,"
                            + base64.b64encode(doc.buffers[0] + b"\0" * 4096).decode(), len(doc.buffers[0]) + 4096)
    assert len(gltf.read(small).buffers[0]) <= len(body)
    big, _ = _external(tmp_path, "data:application/octet-stream;base64," + "A" * ((gltf.MAX_DATA_URI // 4 + 1) * 4),
                       16, "big.gltf")
    with pytest.raises(BakeError, match=r"^big.gltf: buffer 0: data URI of 64 MiB exceeds the 64 MiB cap"):
        gltf.read(big)
    assert np.all(np.isfinite(load_level(small).objects[0].vertices))
