"""glTF container I/O: interleaved and sparse accessors, round trips, and the real Khronos validator."""
from __future__ import annotations

import numpy as np
import pytest

from bake.formats import gltf
from bake.files import BakeError
from bake.formats.gltf_validator import validate
from conftest import quad, write_level


def _doc(json_extra, data: bytes) -> gltf.Document:
    return gltf.Document({"asset": {"version": "2.0"}, "buffers": [{"byteLength": len(data)}], **json_extra}, [data])


def test_interleaved_accessor_with_byte_stride():
    pos = np.arange(12, dtype=np.float32).reshape(4, 3)
    nrm = -pos
    data = np.concatenate([pos, nrm], axis=1).tobytes()
    doc = _doc({"bufferViews": [{"buffer": 0, "byteLength": len(data), "byteStride": 24}],
                "accessors": [{"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3"},
                              {"bufferView": 0, "byteOffset": 12, "componentType": 5126, "count": 4, "type": "VEC3"}]},
               data)
    np.testing.assert_array_equal(gltf.accessor(doc, 0), pos)
    np.testing.assert_array_equal(gltf.accessor(doc, 1), nrm)


def test_sparse_and_normalized_accessors():
    idx = np.array([1, 3], np.uint16).tobytes()
    val = np.array([255, 128], np.uint8).tobytes()
    data = idx + val
    doc = _doc({"bufferViews": [{"buffer": 0, "byteLength": 4}, {"buffer": 0, "byteOffset": 4, "byteLength": 2}],
                "accessors": [{"componentType": 5121, "normalized": True, "count": 4, "type": "SCALAR",
                               "sparse": {"count": 2, "indices": {"bufferView": 0, "componentType": 5123},
                                          "values": {"bufferView": 1}}}]}, data)
    np.testing.assert_allclose(gltf.accessor(doc, 0), [0, 1, 0, 128 / 255])


def test_writer_round_trip_and_validator_accepts_it(tmp_path):
    v, f = quad((0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0))
    path = write_level(tmp_path / "q.glb", [{"name": "q", "vertices": v, "faces": f}])
    doc = gltf.read(path)
    prim = doc.json["meshes"][0]["primitives"][0]
    np.testing.assert_array_equal(gltf.accessor(doc, prim["attributes"]["POSITION"]), v.astype(np.float32))
    np.testing.assert_array_equal(gltf.accessor(doc, prim["indices"]), f.ravel())
    assert validate(path)["issues"]["numErrors"] == 0


def test_validator_reports_a_broken_file(tmp_path):
    """The check is real: a POSITION accessor whose min/max lie about the data is an error."""
    v, f = quad((0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0))
    path = write_level(tmp_path / "q.glb", [{"name": "q", "vertices": v, "faces": f}])
    doc = gltf.read(path)
    doc.json["accessors"][0]["max"] = [0.5, 0.5, 0.5]
    w = gltf.Writer(doc)
    (tmp_path / "bad.glb").write_bytes(w.glb())
    report = validate(tmp_path / "bad.glb")
    assert report["issues"]["numErrors"] > 0
    assert any(m["code"] == "ACCESSOR_MAX_MISMATCH" for m in report["issues"]["messages"])


def _one_view_doc(accessor: dict, view: dict | None = None, data: bytes = bytes(48)) -> gltf.Document:
    return _doc({"bufferViews": [{"buffer": 0, "byteLength": len(data), **(view or {})}],
                 "accessors": [{"componentType": 5126, "type": "VEC3", **accessor}]}, data)


@pytest.mark.parametrize("acc, view, message", [
    ({"bufferView": 0, "count": 2}, {"byteStride": -12}, "'byteStride' must be an integer"),
    ({"bufferView": 0, "count": 2}, {"byteStride": 4}, "'byteStride' must be an integer"),
    ({"bufferView": 0, "count": 2, "byteOffset": -12}, None, "'byteOffset' must be an integer"),
    ({"bufferView": 0, "count": 2, "byteOffset": 1.5}, None, "'byteOffset' must be an integer"),
    ({"count": 10 ** 12}, None, "'count' must be an integer"),
    ({"bufferView": 0}, None, "'count' must be an integer"),
    ({"bufferView": 0, "count": 5}, None, "declares 5 elements, its bufferView is too small"),
    ({"bufferView": 0, "count": 2}, {"byteLength": 4800}, "runs past the end of its buffer"),
])
def test_hostile_accessors_are_refused_before_reading(acc, view, message):
    """Negative or short strides, negative offsets, huge counts: one clear error, nothing read or allocated."""
    with pytest.raises(BakeError, match=message):
        gltf.accessor(_one_view_doc(acc, view), 0, "evil")


def test_sparse_indices_must_be_unsigned():
    data = np.array([-1], np.int8).tobytes() + bytes(3) + np.ones(3, np.float32).tobytes()
    doc = _doc({"bufferViews": [{"buffer": 0, "byteLength": 1}, {"buffer": 0, "byteOffset": 4, "byteLength": 12}],
                "accessors": [{"componentType": 5126, "type": "VEC3", "count": 3,
                               "sparse": {"count": 1, "indices": {"bufferView": 0, "componentType": 5120},
                                          "values": {"bufferView": 1}}}]}, data)
    with pytest.raises(BakeError, match="sparse indices must be unsigned"):
        gltf.accessor(doc, 0, "evil")


def _gltf_text(tmp_path, mutate):
    """A one-triangle .gltf (buffer as a data: URI) with `mutate(json)` applied."""
    import base64
    import json

    data = np.array([0, 0, 0, 1, 0, 0, 0, 1, 0], np.float32).tobytes() + np.array([0, 1, 2], np.uint32).tobytes()
    js = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}],
          "nodes": [{"name": "tri", "mesh": 0}],
          "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
          "buffers": [{"byteLength": len(data), "uri": "data:application/octet-stream;base64,"
                       + base64.b64encode(data).decode()}],
          "bufferViews": [{"buffer": 0, "byteLength": 36}, {"buffer": 0, "byteOffset": 36, "byteLength": 12}],
          "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3",
                         "min": [0, 0, 0], "max": [1, 1, 0]},
                        {"bufferView": 1, "componentType": 5125, "count": 3, "type": "SCALAR"}]}
    text = mutate(js)
    path = tmp_path / "t.gltf"
    path.write_text(text if isinstance(text, str) else json.dumps(js))
    return path


@pytest.mark.parametrize("mutate, message", [
    (lambda js: js["meshes"][0]["primitives"][0].update(indices=1.5), "indices must be an integer"),
    (lambda js: js["meshes"][0]["primitives"][0].update(targets=["x"]), "attributes and targets"),
    (lambda js: js.update(extensionsUsed=[5]), "'extensionsUsed' must be a list of strings"),
    (lambda js: js["nodes"][0].update(name=5), "nodes[0].name must be a string"),
    (lambda js: js["nodes"][0].update(children=[-1]), "children must be a list of indices"),
    (lambda js: js.update(nodes={"0": {}}), "'nodes' must be a list of objects"),
    (lambda js: json_nested(js, 3000), "nested deeper than the parser allows"),
])
def test_wrong_types_are_one_error_naming_the_place(tmp_path, mutate, message):
    """Types the schema forbids, found where the JSON is read: one BakeError naming the file and the place
    (these reached readers as AttributeError / TypeError / RecursionError tracebacks)."""
    with pytest.raises(BakeError, match="t.gltf: .*" + message.replace("[", r"\[").replace("]", r"\]")):
        gltf.read(_gltf_text(tmp_path, mutate))
    gltf.read(_gltf_text(tmp_path, lambda js: None))  # the unmutated file reads


def json_nested(js: dict, depth: int) -> str:
    """The document's text with an array nested `depth` deep in its extras."""
    import json

    return json.dumps(js)[:-1] + ', "extras": ' + "[" * depth + "]" * depth + "}"


@pytest.mark.parametrize("length", [124, 304])
def test_an_image_uri_too_long_for_the_file_system_is_one_short_error_line(tmp_path, length):
    """A 300-character image file name cannot exist (ENAMETOOLONG): one error line that echoes the URI cut
    short, not an internal error."""
    from bake.scene import load_level
    from conftest import box, glb_bytes

    v, f = box((0, 0, 0), (1, 1, 1))
    doc = gltf.read(write_level(tmp_path / "l.glb", [{"name": "crate", "vertices": v, "faces": f}]))
    js = dict(doc.json, images=[{"uri": "x" * (length - 4) + ".png"}], textures=[{"source": 0}],
              materials=[{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}])
    js["meshes"][0]["primitives"][0]["material"] = 0
    (tmp_path / "long.glb").write_bytes(glb_bytes(js, doc.buffers[0]))
    with pytest.raises(BakeError) as e:
        load_level(tmp_path / "long.glb")
    said = str(e.value)
    assert "\n" not in said and f"({length:,} characters)" in said and len(said) < 200, said
    assert ("cannot be read (File name too long)" if length > 255 else "not found") in said
