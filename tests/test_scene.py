"""Level import: tags, transforms, skins, OBJ, and every validation error or warning, each naming the object."""
from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import trimesh

from bake.formats import gltf
from bake.files import BakeError
from bake.scene import add_mesh, load_level
from conftest import quad, write_level


def _tri(name="tri", **kw):
    v, f = quad((0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0))
    return {"name": name, "vertices": v, "faces": f, **kw}


def test_tags_from_extras_and_globs_untagged_props_are_rigid(tmp_path):
    path = write_level(tmp_path / "l.glb", [_tri("wall_01", tags=["occluder"]), _tri("crate_1"),
                                            _tri("table", tags=["field"]), _tri("hero", tags=["character"])])
    level = load_level(path, {"structural": ["wall_*"], "field": ["crate_*"]})
    tags = {o.name: set(o.tags) for o in level.objects}
    assert tags == {"wall_01": {"structural", "occluder"}, "crate_1": {"field", "rigid"},
                    "table": {"field", "rigid"}, "hero": {"character"}}


def test_unknown_tag_is_an_error_naming_the_object(tmp_path):
    path = write_level(tmp_path / "l.glb", [_tri("lamp", tags=["shiny"])])
    with pytest.raises(BakeError, match=r"^lamp: unknown tag"):
        load_level(path)


def test_node_transforms_reach_world_space(tmp_path):
    m = np.eye(4)
    m[:3, 3] = (10, 20, 30)
    m[:3, :3] = np.diag([2, 2, 2])
    level = load_level(write_level(tmp_path / "l.glb", [_tri(matrix=m)]))
    obj = level.objects[0]
    np.testing.assert_allclose(obj.vertices[2], (12, 22, 30))
    np.testing.assert_allclose(obj.normals, np.tile([0, 0, 1.0], (4, 1)))


def test_nan_position_is_an_error_and_names_the_object(tmp_path):
    v, f = quad((0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0))
    v[1, 2] = np.nan
    path = write_level(tmp_path / "l.glb", [{"name": "broken_crate", "vertices": v, "faces": f}])
    with pytest.raises(BakeError, match=r"^broken_crate: 1 vertex position\(s\) are NaN or Inf$"):
        load_level(path)


def test_degenerate_triangles_are_dropped_with_a_warning(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [2, 0, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2], [0, 1, 3], [0, 0, 4], [0, 2, 4]])  # collinear, repeated index, fine, fine
    level = load_level(write_level(tmp_path / "l.glb", [{"name": "ramp", "vertices": v, "faces": f}]))
    assert level.warnings == ["ramp: dropped 2 degenerate or zero-area triangle(s)"]
    assert len(level.objects[0].faces) == 2


def test_thin_but_valid_triangles_are_kept(tmp_path):
    """A 100:1 sliver is a real triangle, not a degenerate one."""
    v = np.array([[0, 0, 0], [100, 0, 0], [0, 1, 0]], float)
    level = load_level(write_level(tmp_path / "l.glb", [{"name": "sliver", "vertices": v, "faces": [[0, 1, 2]]}]))
    assert level.warnings == [] and len(level.objects[0].faces) == 1


def test_all_degenerate_mesh_is_an_empty_mesh_error(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], float)
    path = write_level(tmp_path / "l.glb", [{"name": "line", "vertices": v, "faces": [[0, 1, 2]]}])
    with pytest.raises(BakeError, match=r"^line: empty mesh"):
        load_level(path)


def test_absurd_size_is_an_error(tmp_path):
    m = np.diag([1e9, 1e9, 1e9, 1.0])
    with pytest.raises(BakeError, match=r"^huge: absurd size"):
        load_level(write_level(tmp_path / "l.glb", [_tri("huge", matrix=m)]))


def test_indices_past_the_vertices_are_an_error(tmp_path):
    v, _ = quad((0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0))
    path = write_level(tmp_path / "l.glb", [{"name": "bad_idx", "vertices": v, "faces": [[0, 1, 9]]}])
    with pytest.raises(BakeError, match=r"^bad_idx: primitive 0: indices reach past"):
        load_level(path)


def _gltf_with_buffer_uri(tmp_path, uri):
    doc = gltf.read(write_level(tmp_path / "base.glb", [_tri()]))
    js = dict(doc.json)
    js["buffers"] = [{"uri": uri, "byteLength": len(doc.buffers[0])}]
    path = tmp_path / "level" / "l.gltf"
    path.parent.mkdir(exist_ok=True)
    (tmp_path / "secret.bin").write_bytes(doc.buffers[0])
    (path.parent / "data.bin").write_bytes(doc.buffers[0])
    path.write_text(json.dumps(js))
    return path


@pytest.mark.parametrize("uri", ["../secret.bin", "/etc/passwd", "file:///etc/passwd"])
def test_external_uri_outside_the_level_folder_is_refused(tmp_path, uri):
    with pytest.raises(BakeError, match="refused"):
        load_level(_gltf_with_buffer_uri(tmp_path, uri))


def test_external_buffer_inside_the_folder_loads(tmp_path):
    level = load_level(_gltf_with_buffer_uri(tmp_path, "data.bin"))
    assert len(level.objects) == 1


def test_declared_count_larger_than_buffer_is_an_error(tmp_path):
    path = write_level(tmp_path / "l.glb", [_tri("liar")])
    doc = gltf.read(path)
    doc.json["accessors"][0]["count"] = 1000
    js = json.dumps(doc.json).encode()
    js += b" " * (-len(js) % 4)
    body = doc.buffers[0]
    data = struct.pack("<III", gltf.GLB_MAGIC, 2, 28 + len(js) + len(body)) + struct.pack("<II", len(js), gltf.CHUNK_JSON)
    path.write_bytes(data + js + struct.pack("<II", len(body), gltf.CHUNK_BIN) + body)
    with pytest.raises(BakeError, match=r"^liar: primitive 0: POSITION: accessor 0 declares 1000 elements"):
        load_level(path)


def test_obj_with_missing_material_library_loads(tmp_path):
    box = trimesh.creation.box()
    lines = ["mtllib missing.mtl", "o crate"] + [f"v {x} {y} {z}" for x, y, z in box.vertices]
    lines += ["usemtl wood"] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in box.faces]
    lines += ["o plank", "v 0 0 2", "v 1 0 2", "v 1 1 2", "f 9 10 11"]
    (tmp_path / "l.obj").write_text("\n".join(lines) + "\n")
    level = load_level(tmp_path / "l.obj", {"structural": ["plank"]})
    assert sorted(o.name for o in level.objects) == ["crate", "plank"]
    assert {o.name: set(o.tags) for o in level.objects}["plank"] == {"structural"}


@pytest.mark.parametrize("encoding", ["latin-1", "utf-8-sig"])
def test_obj_from_an_older_exporter_loads_whatever_its_encoding(tmp_path, encoding):
    """Latin-1 names (bytes that are not UTF-8) and a UTF-8 byte-order mark: the objects load, named."""
    box = trimesh.creation.box()
    lines = ["mtllib caf\u00e9.mtl", "o caisse_\u00e9tag\u00e8re"] + [f"v {x} {y} {z}" for x, y, z in box.vertices]
    lines += ["usemtl m\u00e9tal"] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in box.faces]
    (tmp_path / "l.obj").write_bytes(("\n".join(lines) + "\n").encode(encoding))
    level = load_level(tmp_path / "l.obj")
    assert [o.name for o in level.objects] == ["caisse_\u00e9tag\u00e8re"] and len(level.objects[0].faces) == 12


def test_skinned_mesh_is_posed_by_its_joints(tmp_path):
    """A skinned triangle whose only joint is moved by +5 in x: world positions follow the joint."""
    v, f = quad((0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0))
    w = gltf.Writer()
    attrs = {"JOINTS_0": w.add_accessor(np.zeros((4, 4), np.uint8)),
             "WEIGHTS_0": w.add_accessor(np.tile(np.array([1, 0, 0, 0], np.float32), (4, 1)))}
    node = add_mesh(w, "hero", v, f, extras={"bake": {"tags": ["character"]}}, attributes=attrs)
    w.json["nodes"].append({"name": "root", "translation": [5, 0, 0]})
    w.json["scenes"][0]["nodes"].append(len(w.json["nodes"]) - 1)
    ibm = w.add_accessor(np.eye(4, dtype=np.float32).reshape(1, 16))
    w.json["skins"] = [{"joints": [len(w.json["nodes"]) - 1], "inverseBindMatrices": ibm}]
    w.json["nodes"][node]["skin"] = 0
    (tmp_path / "l.glb").write_bytes(w.glb())
    obj = load_level(tmp_path / "l.glb").objects[0]
    assert obj.skinned
    np.testing.assert_allclose(obj.vertices, v + [5, 0, 0])


def test_lines_only_mesh_is_skipped_with_a_warning(tmp_path):
    path = write_level(tmp_path / "l.glb", [_tri("floor"), _tri("spline")])
    doc = gltf.read(path)
    doc.json["meshes"][1]["primitives"][0]["mode"] = 1
    (tmp_path / "m.glb").write_bytes(gltf.Writer(doc).glb())
    level = load_level(tmp_path / "m.glb")
    assert [o.name for o in level.objects] == ["floor"]
    assert level.warnings == ["spline: skipped: points or lines only, no surface to bake"]


def _mutated(tmp_path, mutate):
    """A valid one-quad level as .gltf JSON with an embedded buffer, changed by `mutate(json)`."""
    import base64

    doc = gltf.read(write_level(tmp_path / "base.glb", [_tri("quad")]))
    js = json.loads(json.dumps(doc.json))
    js["buffers"] = [{"byteLength": len(doc.buffers[0]),
                      "uri": "data:application/octet-stream;base64," + base64.b64encode(doc.buffers[0]).decode()}]
    mutate(js)
    path = tmp_path / "m.gltf"
    path.write_text(json.dumps(js))
    return path


def _set(path: str, value):
    def mutate(js):
        *keys, last = path.split(".")
        target = js
        for k in keys:
            target = target[int(k)] if k.isdigit() else target[k]
        target[last] = value
    return mutate


@pytest.mark.parametrize("mutate, message", [
    (_set("nodes.0.matrix", [1, 0, 0]), r"^node 'quad': 'matrix' must be 16 finite numbers"),
    (_set("nodes.0.mesh", 7), r"^quad: 'mesh' must be an integer \[0, 0\], got 7"),
    (_set("nodes.0.extras", "oops"), r"^quad: extras.bake must be an object"),
    (_set("scene", 4), r"^the level: 'scene' must be an integer"),
    (_set("accessors.1.componentType", 5126), r"^quad: primitive 0: indices must be an unsigned integer"),
    (_set("meshes.0.primitives.0.attributes.NORMAL", 1), r"^quad: primitive 0: NORMAL has 6 elements, POSITION 4"),
    (_set("nodes.0.skin", 3), r"^quad: skin 3 does not exist"),
    (_set("nodes", {"0": {}}), r"^m.gltf: 'nodes' must be a list of objects"),
    (_set("buffers.0.uri", "data:application/octet-stream;base64,@@@"), r"data URI is not valid base64"),
])
def test_malformed_gltf_is_one_clear_error(tmp_path, mutate, message):
    """Each structural defect is a BakeError naming the object and the problem, never a traceback."""
    path = _mutated(tmp_path, mutate)
    if "skin" in message:
        js = json.loads(path.read_text())
        js["meshes"][0]["primitives"][0]["attributes"]["JOINTS_0"] = 0  # as many as POSITION
        path.write_text(json.dumps(js))
    with pytest.raises(BakeError, match=message):
        load_level(path)


def test_zero_scale_node_is_skipped_with_a_warning(tmp_path):
    level = load_level(write_level(tmp_path / "l.glb", [_tri("kept"), _tri("hidden", matrix=np.diag([0, 0, 0, 1.0]))]))
    assert [o.name for o in level.objects] == ["kept"]
    assert level.warnings == ["hidden: skipped: zero scale (a hidden object)"]


def test_primitives_sharing_positions_without_normals_get_one_normal(tmp_path):
    """Two primitives (two materials) over one POSITION accessor of a bent sheet, no NORMAL: the vertices
    on the material border get one normal from both primitives' faces, not one per primitive."""
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 1], [2, 1, 1]], float)
    path = write_level(tmp_path / "l.glb", [{"name": "sheet", "vertices": v, "faces": [[0, 1, 2], [0, 2, 3]]}])
    doc = gltf.read(path)
    w = gltf.Writer(doc)
    second = dict(w.json["meshes"][0]["primitives"][0])
    second["indices"] = w.add_accessor(np.array([1, 4, 5, 1, 5, 2], np.uint32), target=gltf.ELEMENT_ARRAY_BUFFER)
    w.json["meshes"][0]["primitives"].append(second)
    (tmp_path / "two.glb").write_bytes(w.glb())
    obj = load_level(tmp_path / "two.glb").objects[0]
    first, again = obj.primitives
    np.testing.assert_allclose(obj.normals[first.start:first.start + 6], obj.normals[again.start:again.start + 6])
    assert not np.allclose(obj.normals[1], [0, 0, 1])  # the border vertex leans towards the bent half


def test_normals_computed_without_input_normals_give_one_receiver_per_surface_point(tmp_path):
    """A sphere split along a seam (its vertices on one side stored twice, as a UV seam does) and a box of
    24 vertices, neither with NORMAL: the seam copies get bit-identical normals, so they bake as one
    receiver (one AO value per surface point); the box stays flat across its 90-degree edges."""
    from bake import tasks

    s = trimesh.creation.icosphere(3)
    v, f = s.vertices, s.faces.copy()
    right = v[f].mean(axis=1)[:, 0] > 0
    dup = np.unique(f[right])
    remap = np.arange(len(v))
    remap[dup] = len(v) + np.arange(len(dup))
    f[right] = remap[f[right]]
    b = trimesh.creation.box()
    bv = b.vertices[b.faces].reshape(-1, 3)
    level = load_level(write_level(tmp_path / "l.glb", [
        {"name": "sphere", "vertices": np.concatenate([v, v[dup]]), "faces": f},
        {"name": "box", "vertices": bv, "faces": np.arange(len(bv)).reshape(-1, 3)}]))
    sphere, box_obj = level.objects
    first, _ = tasks.unique_vertices(sphere)
    used = np.unique(sphere.faces)
    assert len(first) == len(np.unique(sphere.vertices, axis=0)) < len(sphere.vertices)
    np.testing.assert_allclose(np.linalg.norm(sphere.normals[used] - sphere.vertices[used] /
                                              np.linalg.norm(sphere.vertices[used], axis=1)[:, None], axis=1), 0,
                               atol=0.02)
    assert np.allclose(np.abs(box_obj.normals).max(axis=1), 1.0)
