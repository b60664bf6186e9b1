"""What the Khronos glTF-Validator would reject in an input level: refused with one error line, or repaired
with a warning, so the level.glb a bake writes (which starts from the input document) always validates.

Refused (the data a bake needs is broken; guessing would bake the wrong thing): a reference to an array
item that does not exist where the item is needed (UNRESOLVED_REFERENCE of accessors, bufferViews,
buffers, meshes, nodes, images, samplers, animation samplers), an accessor larger than its bufferView
(ACCESSOR_TOO_LONG), a node matrix that is not translation x rotation x scale (NODE_MATRIX_NON_TRS), an
empty morph target (EMPTY_ENTITY), a required extension this tool cannot carry (geometry compression,
instancing, unknown ones). GLB container errors are refused where the file is read (`gltf.read`).

Repaired and warned (metadata a bake can recompute, or optional links it can drop): accessor min/max that
do not match the data, have the wrong length or type, or are missing on POSITION
(ACCESSOR_MIN_MISMATCH, ACCESSOR_MAX_MISMATCH, ARRAY_LENGTH_NOT_IN_LIST, ARRAY_TYPE_MISMATCH,
TYPE_MISMATCH, MESH_PRIMITIVE_POSITION_ACCESSOR_WITHOUT_BOUNDS): recomputed; NORMAL vectors not unit
length (ACCESSOR_VECTOR3_NON_UNIT): normalized (zero ones take their faces' normal); a skin on a mesh
without JOINTS_0 (NODE_SKIN_WITH_NON_SKINNED_MESH): dropped; a node's camera or skin, a
primitive's material or a material's texture that does not exist (UNRESOLVED_REFERENCE): dropped; a
required extension missing from extensionsUsed (UNUSED_EXTENSION_REQUIRED): added.
"""
from __future__ import annotations

import numpy as np

from . import gltf
from ..files import BakeError
from ..geometry import vertex_normals

#: Required extensions a bake carries through unchanged (materials and textures: the bake reads neither).
CARRIED_REQUIRED = ("KHR_materials_", "KHR_texture_transform", "KHR_texture_basisu", "EXT_texture_webp",
                    "KHR_lights_punctual", "KHR_mesh_quantization")
#: The validator's tolerance on a unit vector's length (glTF-Validator `unitLengthThresholdVec3`).
UNIT_TOLERANCE = 0.00674
#: Orthogonality tolerance of a node matrix's columns (cosine of the angle between two columns).
TRS_TOLERANCE = 1e-5
_TEXTURES = ("baseColorTexture", "metallicRoughnessTexture", "normalTexture", "occlusionTexture", "emissiveTexture")


def conform(doc: gltf.Document, name: str) -> list[str]:
    """Refuse (BakeError, one line naming the item) or repair `doc` in place (module docstring); returns
    the warnings of the repairs."""
    warnings: list[str] = []
    js = doc.json
    _extensions(js, name, warnings)
    _hints(js, name, warnings)
    _references(js, len(doc.buffers), name, warnings)
    _matrices(js, name)
    _skins(js, warnings)
    _morph_weights(js, name, warnings)
    _vertex_views(js, name)
    _bounds(doc, name, warnings)
    _normals(doc, name, warnings)
    return warnings


def _extensions(js: dict, name: str, warnings: list[str]) -> None:
    used = js.setdefault("extensionsUsed", []) if js.get("extensionsRequired") else js.get("extensionsUsed", [])
    for ext in js.get("extensionsRequired", []):
        if not ext.startswith(CARRIED_REQUIRED):
            raise BakeError(f"{name}: requires the glTF extension {ext}, which this tool cannot read or carry")
        if ext not in used:
            used.append(ext)
            warnings.append(f"{name}: extension {ext} is required but was not listed as used: added")


#: Optional properties that only hint (dropped with a warning when their value is not one the schema
#: allows): (array, property, allowed values).
_HINTS = (("bufferViews", "target", (34962, 34963)),)
#: Properties whose value changes what the data mean (refused when not one the schema allows).
_ENUMS = (("accessors", "normalized", (True, False)), ("bufferViews", "byteStride", tuple(range(4, 253, 4))))


def _hints(js: dict, name: str, warnings: list[str]) -> None:
    """Schema values of properties the bake passes through without reading (the validator checks them)."""
    if "scene" in js and not js.get("scenes"):
        warnings.append(f"{name}: 'scene' {js.pop('scene')!r} names a scene, but there are none: dropped")
    for array, key, allowed in _HINTS:
        for i, item in enumerate(js.get(array, [])):
            if key in item and not _one_of(item[key], allowed):
                warnings.append(f"{name}: {array}[{i}].{key} {item.pop(key)!r:.40} is not one of {list(allowed)}: "
                                f"dropped")
    for array, key, allowed in _ENUMS:
        for i, item in enumerate(js.get(array, [])):
            if key in item and not _one_of(item[key], allowed):
                raise BakeError(f"{name}: {array}[{i}].{key} {item[key]!r:.40} is not one the glTF schema allows")
    for i, node in enumerate(js.get("nodes", [])):
        if "matrix" in node and any(k in node for k in ("translation", "rotation", "scale")):
            raise BakeError(f"{name}: node {i} has both 'matrix' and translation/rotation/scale")
        q = node.get("rotation")
        if isinstance(q, list) and len(q) == 4 and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                       for v in q):
            length = float(np.linalg.norm(q))
            if not abs(length - 1.0) <= UNIT_TOLERANCE:
                raise BakeError(f"{name}: node {i}: 'rotation' is not a unit quaternion (length {length:.4g})")


def _one_of(value, allowed: tuple) -> bool:
    return any(type(value) is type(a) and value == a for a in allowed)


def _count(js: dict, key: str) -> int:
    value = js.get(key, [])
    return len(value) if isinstance(value, list) else 0


def _arr(obj: dict, key: str, what: str) -> list:
    """obj[key] as a list ([] when absent); BakeError naming it when it is something else."""
    value = obj.get(key, [])
    if not isinstance(value, list):
        raise BakeError(f"{what}: '{key}' must be an array, got {type(value).__name__}")
    return value


def _dicts(obj: dict, key: str, what: str) -> list[dict]:
    """obj[key] as a list of objects (`_arr`)."""
    items = _arr(obj, key, what)
    if not all(isinstance(x, dict) for x in items):
        raise BakeError(f"{what}: '{key}' must be an array of objects")
    return items


def _need(index, size: int, what: str) -> None:
    if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < size:
        raise BakeError(f"{what} {index!r} does not exist (there are {size})")


def _references(js: dict, buffers: int, name: str, warnings: list[str]) -> None:
    """Every index into a top-level array: needed ones must exist, optional ones that do not are dropped."""
    n = {k: _count(js, k) for k in ("accessors", "bufferViews", "meshes", "nodes", "cameras", "skins",
                                    "materials", "textures", "images", "samplers")}
    n["buffers"] = buffers
    for i, view in enumerate(js.get("bufferViews", [])):
        _need(view.get("buffer"), n["buffers"], f"{name}: bufferView {i}: buffer")
    for i, acc in enumerate(js.get("accessors", [])):
        if "bufferView" in acc:
            _need(acc["bufferView"], n["bufferViews"], f"{name}: accessor {i}: bufferView")
        for part in ("indices", "values"):
            sparse = acc.get("sparse", {})
            sp = sparse.get(part, {}) if isinstance(sparse, dict) else {}
            if isinstance(sp, dict) and "bufferView" in sp:
                _need(sp["bufferView"], n["bufferViews"], f"{name}: accessor {i}: sparse {part} bufferView")
    for m, mesh in enumerate(js.get("meshes", [])):
        for p, prim in enumerate(mesh.get("primitives", [])):
            where = f"{name}: mesh {m} primitive {p}"
            for attr, a in prim.get("attributes", {}).items():
                _need(a, n["accessors"], f"{where}: {attr}: accessor")
            for k, target in enumerate(prim.get("targets", [])):
                if not target:
                    raise BakeError(f"{where}: morph target {k} has no attributes")
                for attr, a in target.items():
                    _need(a, n["accessors"], f"{where}: morph target {k} {attr}: accessor")
            if "indices" in prim:
                _need(prim["indices"], n["accessors"], f"{where}: indices: accessor")
            if "material" in prim and not _exists(prim["material"], n["materials"]):
                warnings.append(f"{where}: material {prim.pop('material')!r} does not exist: dropped")
    for i, node in enumerate(js.get("nodes", [])):
        if "camera" in node and not _exists(node["camera"], n["cameras"]):
            warnings.append(f"{name}: node {i}: camera {node.pop('camera')!r} does not exist: dropped")
    for s, skin in enumerate(js.get("skins", [])):
        for j in _arr(skin, "joints", f"{name}: skin {s}"):
            _need(j, n["nodes"], f"{name}: skin {s}: joint node")
        if "skeleton" in skin:
            _need(skin["skeleton"], n["nodes"], f"{name}: skin {s}: skeleton node")
        if "inverseBindMatrices" in skin:
            _need(skin["inverseBindMatrices"], n["accessors"], f"{name}: skin {s}: inverseBindMatrices accessor")
    for k, scene in enumerate(js.get("scenes", [])):
        for i in _arr(scene, "nodes", f"{name}: scene {k}"):
            _need(i, n["nodes"], f"{name}: scene {k}: node")
    for m, mat in enumerate(js.get("materials", [])):
        for holder in (mat, mat.get("pbrMetallicRoughness", {})):
            for key in _TEXTURES:
                info = holder.get(key) if isinstance(holder, dict) else None
                if isinstance(info, dict) and not _exists(info.get("index"), n["textures"]):
                    del holder[key]
                    warnings.append(f"{name}: material {m}: {key} names texture {info.get('index')!r}, which does "
                                    f"not exist: dropped")
    for t, tex in enumerate(js.get("textures", [])):
        for key, array in (("source", "images"), ("sampler", "samplers")):
            if key in tex:
                _need(tex[key], n[array], f"{name}: texture {t}: {key}")
    for i, img in enumerate(js.get("images", [])):
        if "bufferView" in img:
            _need(img["bufferView"], n["bufferViews"], f"{name}: image {i}: bufferView")
    for a, anim in enumerate(js.get("animations", [])):
        samplers = _dicts(anim, "samplers", f"{name}: animation {a}")
        for c, ch in enumerate(_dicts(anim, "channels", f"{name}: animation {a}")):
            _need(ch.get("sampler"), len(samplers), f"{name}: animation {a} channel {c}: sampler")
            if not isinstance(ch.get("target"), dict):
                raise BakeError(f"{name}: animation {a} channel {c}: 'target' must be an object")
            if "node" in ch["target"]:
                _need(ch["target"]["node"], n["nodes"], f"{name}: animation {a} channel {c}: target node")
        for k, smp in enumerate(samplers):
            for key in ("input", "output"):
                _need(smp.get(key), n["accessors"], f"{name}: animation {a} sampler {k}: {key} accessor")


def _exists(index, size: int) -> bool:
    return not isinstance(index, bool) and isinstance(index, int) and 0 <= index < size


def _matrices(js: dict, name: str) -> None:
    """glTF requires a node matrix to be T * R * S: last row (0, 0, 0, 1), orthogonal columns."""
    for i, node in enumerate(js.get("nodes", [])):
        if "matrix" not in node or not isinstance(node["matrix"], list) or len(node["matrix"]) != 16:
            continue  # a matrix of the wrong shape is the scene's error, with the node's name
        try:
            m = np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T
        except (TypeError, ValueError, OverflowError):
            continue  # not 16 finite numbers: the scene's error, with the node's name
        if not np.all(np.isfinite(m)):
            continue
        norms = np.linalg.norm(m[:3, :3], axis=0)
        columns = m[:3, :3] / np.where(norms > 0, norms, 1.0)  # a zero scale (a hidden object) is TRS
        cosines = np.abs(columns.T @ columns - np.diag(columns.T @ columns).clip(0, 1) * np.eye(3))
        if not np.array_equal(m[3], [0, 0, 0, 1]) or cosines.max() > TRS_TOLERANCE:
            raise BakeError(f"{name}: node {i} ({node.get('name', '')!r}): 'matrix' is not translation x "
                            f"rotation x scale (a shear or a projective row), which glTF requires")


def _skinned(js: dict, node: dict) -> bool:
    """Whether the node's mesh exists and has joints (JOINTS_0) on a primitive: it needs a skin."""
    meshes = js.get("meshes", [])
    if not _exists(node.get("mesh"), len(meshes)):
        return False
    return any("JOINTS_0" in p.get("attributes", {}) for p in meshes[node["mesh"]].get("primitives", []))


def _skins(js: dict, warnings: list[str]) -> None:
    """A skin (existing or not) on a node whose mesh has no joints is dropped: a rigid mesh loses nothing.
    A mesh with joints needs its skin; a missing one is the scene's error, with the object's name."""
    for i, node in enumerate(js.get("nodes", [])):
        if "skin" in node and not _skinned(js, node):
            del node["skin"]
            warnings.append(f"node {i} ({node.get('name', '')!r}): skin on a mesh without joints (JOINTS_0): "
                            f"dropped (baked as a rigid mesh)")


def _morph_weights(js: dict, name: str, warnings: list[str]) -> None:
    """Default morph weights must have one number per morph target (NODE_WEIGHTS_INVALID, MESH_INVALID_WEIGHTS):
    weights that do not are dropped (they only pick a default pose the bake never reads)."""
    meshes = js.get("meshes", [])
    targets = [len(_arr(mesh["primitives"][0], "targets", name)) if mesh.get("primitives") else 0 for mesh in meshes]
    for m, mesh in enumerate(meshes):
        if "weights" in mesh and len(_arr(mesh, "weights", f"{name}: mesh {m}")) != targets[m]:
            del mesh["weights"]
            warnings.append(f"{name}: mesh {m}: 'weights' do not match its {targets[m]} morph target(s): dropped")
    for i, node in enumerate(js.get("nodes", [])):
        if "weights" in node:
            n = targets[node["mesh"]] if _exists(node.get("mesh"), len(meshes)) else 0
            if len(_arr(node, "weights", f"{name}: node {i}")) != n or n == 0:
                del node["weights"]
                warnings.append(f"{name}: node {i}: 'weights' do not match its mesh's {n} morph target(s): dropped")


def _vertex_views(js: dict, name: str) -> None:
    """Per primitive, every attribute has POSITION's count (MESH_PRIMITIVE_UNEQUAL_ACCESSOR_COUNT); a
    bufferView that distinct vertex-attribute accessors share (anywhere in the document) has a byteStride
    (MESH_PRIMITIVE_ACCESSOR_WITHOUT_BYTESTRIDE); every accessor has a count >= 1 (VALUE_NOT_IN_RANGE)."""
    accs = js.get("accessors", [])
    for i, acc in enumerate(accs):
        if not (isinstance(acc.get("count"), int) and acc["count"] >= 1):
            raise BakeError(f"{name}: accessor {i}: 'count' must be an integer >= 1, got {acc.get('count')!r:.40}")
    views = js.get("bufferViews", [])
    shared: dict = {}  # bufferView -> {vertex accessor: where it is used}, over the whole document
    for m, mesh in enumerate(js.get("meshes", [])):
        for p, prim in enumerate(mesh.get("primitives", [])):
            where = f"{mesh.get('name') or f'mesh {m}'}: primitive {p}"
            for attrs in [prim.get("attributes", {})] + prim.get("targets", []):
                counts = {k: accs[a]["count"] for k, a in attrs.items()}
                first = counts.get("POSITION", next(iter(counts.values()), 0))
                odd = sorted(k for k, c in counts.items() if c != first)
                if odd:
                    raise BakeError(f"{where}: {odd[0]} has {counts[odd[0]]} elements, POSITION {first}")
                for k, a in attrs.items():
                    if "bufferView" in accs[a]:
                        shared.setdefault(accs[a]["bufferView"], {}).setdefault(a, f"{where}: {k}")
    for v, users in shared.items():
        if len(users) > 1 and "byteStride" not in views[v]:
            raise BakeError(f"{' and '.join(sorted(users.values())[:2])}: their accessors share bufferView {v}, "
                            f"which has no byteStride")


def _raw(doc: gltf.Document, i: int, what: str) -> np.ndarray:
    """Accessor i's values in its component type (normalized ones not scaled), (count, components)."""
    acc = doc.json["accessors"][i]
    if acc.get("normalized"):
        doc = gltf.Document({**doc.json, "accessors": [{k: v for k, v in acc.items() if k != "normalized"}]},
                            doc.buffers)
        i = 0
    values = gltf.accessor(doc, i, what)
    return values.reshape(len(values), gltf.TYPE_SIZES[acc["type"]])


def _bounds(doc: gltf.Document, name: str, warnings: list[str]) -> None:
    """Every accessor read once (refused when its data run past its view); min/max recomputed where they
    are given or required (POSITION, animation inputs) and do not match."""
    js = doc.json
    required = {a for mesh in js.get("meshes", []) for prim in mesh.get("primitives", [])
                for a in [prim.get("attributes", {}).get("POSITION")] if a is not None}
    required |= {s.get("input") for anim in js.get("animations", []) for s in anim.get("samplers", [])}
    # Where an accessor is used, for the error line: the mesh (named as its nodes are, when they carry its
    # name), primitive and attribute.
    users: dict[int, str] = {}
    for m, mesh in enumerate(js.get("meshes", [])):
        for p, prim in enumerate(mesh.get("primitives", [])):
            for attr, a in list(prim.get("attributes", {}).items()) + [("indices", prim.get("indices"))]:
                users.setdefault(a, f"{mesh.get('name') or f'mesh {m}'}: primitive {p}: {attr}")
    fixed = []
    for i, acc in enumerate(js.get("accessors", [])):
        values = _raw(doc, i, users.get(i, name))
        if not ("min" in acc or "max" in acc or i in required) or not len(values):
            continue
        ncomp = values.shape[1]
        if values.dtype.kind == "f":
            lo, hi = [float(v) for v in values.min(axis=0)], [float(v) for v in values.max(axis=0)]
        else:
            lo, hi = [int(v) for v in values.min(axis=0)], [int(v) for v in values.max(axis=0)]
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            continue  # non-finite data: the scene refuses it where the accessor is used
        if acc.get("min") != lo or acc.get("max") != hi or len(lo) != ncomp:
            acc["min"], acc["max"] = lo, hi
            fixed.append(i)
    if fixed:
        warnings.append(f"{name}: {len(fixed)} accessor(s) had min/max missing or not matching their data "
                        f"(first: accessor {fixed[0]}): recomputed")


def _normals(doc: gltf.Document, name: str, warnings: list[str]) -> None:
    """NORMAL accessors with vectors off unit length (the validator's tolerance) replaced by normalized
    copies in a new buffer; zero or non-finite vectors take the area-weighted normal of their faces."""
    js = doc.json
    done: set[int] = set()
    for m, mesh in enumerate(js.get("meshes", [])):
        for p, prim in enumerate(mesh.get("primitives", [])):
            a = prim.get("attributes", {}).get("NORMAL")
            if a is None or a in done or "POSITION" not in prim["attributes"]:
                continue
            done.add(a)
            where = f"{name}: mesh {m} primitive {p}"
            n = gltf.accessor(doc, a, f"{where}: NORMAL")
            if n.ndim != 2 or n.shape[1] != 3 or n.dtype.kind != "f":
                continue  # not a float VEC3: the scene refuses it with the object's name
            length = np.linalg.norm(n.astype(np.float64), axis=1)
            bad = ~(np.abs(length - 1.0) <= UNIT_TOLERANCE)
            if not bad.any():
                continue
            pos = gltf.accessor(doc, prim["attributes"]["POSITION"], f"{where}: POSITION").astype(np.float64)
            if pos.shape != n.shape:
                continue  # counts differ: the scene refuses it
            if "indices" in prim and prim.get("mode", 4) == 4:
                idx = gltf.accessor(doc, prim["indices"], f"{where}: indices").astype(np.int64).ravel()
                faces = idx[:len(idx) // 3 * 3].reshape(-1, 3)
            else:
                faces = np.arange(len(pos) // 3 * 3).reshape(-1, 3)
            faces = faces[((faces >= 0) & (faces < len(pos))).all(axis=1)]
            fixed = n.astype(np.float64)
            ok = bad & np.isfinite(length) & (length > 1e-12)
            fixed[ok] /= length[ok, None]
            zero = bad & ~ok
            fixed[zero] = vertex_normals(pos, faces)[zero]
            data = fixed.astype("<f4").tobytes()
            doc.buffers.append(data)
            js.setdefault("buffers", []).append({"byteLength": len(data)})
            js.setdefault("bufferViews", []).append({"buffer": len(js["buffers"]) - 1, "byteLength": len(data),
                                                     "target": gltf.ARRAY_BUFFER})
            js["accessors"][a] = {"bufferView": len(js["bufferViews"]) - 1, "componentType": 5126,
                                  "count": len(fixed), "type": "VEC3"}
            warnings.append(f"{where}: {int(bad.sum())} NORMAL vector(s) not of unit length: normalized"
                            + (f" ({int(zero.sum())} zero or non-finite ones took their faces' normal)" if zero.any()
                               else ""))
