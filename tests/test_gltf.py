"""glTF container I/O: interleaved and sparse accessors, round trips, and the real Khronos validator."""
from __future__ import annotations

import numpy as np

from bake import gltf
from bake.gltf_validator import validate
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
