"""Level import: glTF/GLB/OBJ -> validated world-space objects with tags and per-object settings.

The import (docs/ARCHITECTURE.md, "Data flow"). Every check runs before any work, and bad input raises
`BakeError` with one line naming the object and the problem (the CLI turns it into exit code 2).
Recoverable defects (degenerate triangles) are dropped and reported as warnings that name the object and
the count.
"""
from __future__ import annotations

import dataclasses
import fnmatch
import io
import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .formats import conformance, gltf
from . import tags as tags_mod
from .files import BakeError, sha256_bytes, shown
from .geometry import face_cross, positions, ranks, vertex_normals

#: Coordinates beyond this magnitude cannot be resolved to a unit in float32 (Embree's precision).
MAX_COORDINATE = 1e7
#: Faces meeting at a position within this angle share a computed normal (Unity's import default, 60
#: degrees): smooth across UV seams, flat across hard edges.
CREASE_ANGLE = np.radians(60.0)
#: Positions shared by more faces than this are smooth (no crease test there).
MAX_CREASE_FACES = 64
#: A triangle is degenerate when |cross| <= this * (longest edge)^2: a needle thinner than 1e-10 of its length.
DEGENERATE_RELATIVE_AREA = 1e-10


@dataclass
class Primitive:
    """Where one glTF primitive's vertices sit inside its object's concatenated arrays."""

    mesh: int
    primitive: int
    start: int
    count: int


@dataclass
class Skin:
    """A skinned object's rig at the level's pose: joint node names (J,), their world matrices (J, 4, 4)
    (joint local -> world), inverse bind matrices (J, 4, 4) (world at bind -> joint local), and per vertex
    its joint indices and weights (n, k)."""

    joint_names: list[str]
    joint_worlds: np.ndarray
    inverse_binds: np.ndarray
    joints: np.ndarray
    weights: np.ndarray


@dataclass
class SceneObject:
    """One node with a mesh, in world space (float64), as the bake stages see it.

    vertices: (n, 3) world positions; normals: (n, 3) unit world normals; faces: (m, 3) int64 into vertices.
    linear / translation: the node's world transform (3x3 linear part, translation; identity for skinned
    meshes, whose vertices are posed into world space), so that instanced meshes can be baked once and a
    field baked in the object's frame moves with it. tags: the object's tags; settings: extras.bake per stage.
    """

    name: str
    node: int
    mesh: int
    vertices: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    primitives: list[Primitive]
    tags: frozenset[str]
    settings: dict = field(default_factory=dict)
    linear: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    skinned: bool = False
    #: (n, 2) the input's TEXCOORD_1 (lightmap UVs) when every primitive has one, else None.
    uv1: np.ndarray | None = None
    #: The rig of a skinned object (None otherwise).
    skin: Skin | None = None
    #: (n, 3) the vertices less the translation, computed without it (local @ linear^T), so they are the
    #: same bits wherever the object is moved (`at_origin`); None: vertices - translation.
    shape: np.ndarray | None = None

    @functools.cached_property
    def geometry_hash(self) -> str:
        """Content hash of the world-space geometry (positions, normals, faces), computed once (every
        stage's keys ask; the arrays are never changed in place)."""
        return sha256_bytes(self.vertices.tobytes() + self.normals.tobytes() + self.faces.tobytes())

    @functools.cached_property
    def at_origin(self) -> "SceneObject":
        """This object translated to the origin (its `shape`, world axes and scale kept): what a self-AO bake
        sees, so moving a prop changes neither its cache key nor a bit of its result."""
        shape = self.vertices - self.translation if self.shape is None else self.shape
        return dataclasses.replace(self, vertices=shape, translation=np.zeros(3))


@dataclass
class Level:
    """An imported level: its objects, the source document (for writing output) and what import noticed."""

    path: Path
    name: str
    document: gltf.Document
    objects: list[SceneObject]
    input_hash: str
    warnings: list[str] = field(default_factory=list)


def _quat_matrix(q) -> np.ndarray:
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _numbers(node: dict, key: str, n: int, default: list[float]) -> np.ndarray:
    value = node.get(key, default)
    try:
        arr = np.asarray(value, dtype=np.float64) if isinstance(value, list) and len(value) == n and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value) else None
    except OverflowError:  # an integer beyond float64
        arr = None
    if arr is None or not np.all(np.isfinite(arr)):
        raise BakeError(f"node '{node.get('name', '')}': '{key}' must be {n} finite numbers, got {value!r}")
    return arr


def node_matrix(node: dict) -> np.ndarray:
    """The node's local 4x4 transform (glTF: column-major `matrix`, or T * R * S)."""
    if "matrix" in node:
        return _numbers(node, "matrix", 16, []).reshape(4, 4).T
    m = np.eye(4)
    m[:3, :3] = _quat_matrix(_numbers(node, "rotation", 4, [0, 0, 0, 1])) * _numbers(node, "scale", 3, [1, 1, 1])
    m[:3, 3] = _numbers(node, "translation", 3, [0, 0, 0])
    return m


def world_matrices(doc_json: dict) -> dict[int, np.ndarray]:
    """World matrix of every node reachable from the default scene (or scene 0, or all roots)."""
    nodes = doc_json.get("nodes", [])
    scenes = doc_json.get("scenes", [])
    if scenes:
        roots = scenes[gltf.integer(doc_json, "scene", "the level", 0, hi=len(scenes) - 1)].get("nodes", [])
    else:
        children = {c for n in nodes for c in n.get("children", [])}
        roots = [i for i in range(len(nodes)) if i not in children]
    out: dict[int, np.ndarray] = {}
    stack = [(r, np.eye(4)) for r in reversed(roots)]
    while stack:
        i, parent = stack.pop()
        if i in out or not 0 <= i < len(nodes):
            raise BakeError(f"node {i}: the node hierarchy has a cycle or a missing node")
        out[i] = parent @ node_matrix(nodes[i])
        stack.extend((c, out[i]) for c in reversed(nodes[i].get("children", [])))
    return out


def _triangles(mode: int, idx: np.ndarray) -> np.ndarray:
    """Triangle list (m, 3) from glTF primitive indices for modes 4 (list), 5 (strip), 6 (fan)."""
    if mode == 4:
        return idx[: len(idx) // 3 * 3].reshape(-1, 3)
    n = max(len(idx) - 2, 0)
    if n == 0:
        return np.zeros((0, 3), np.int64)
    k = np.arange(n)
    if mode == 5:
        even = (k % 2) == 0
        return np.stack([idx[k], np.where(even, idx[k + 1], idx[k + 2]), np.where(even, idx[k + 2], idx[k + 1])], 1)
    return np.stack([np.full(n, idx[0]), idx[k + 1], idx[k + 2]], 1)


def _skin_rig(doc: gltf.Document, skin_index: int, worlds: dict[int, np.ndarray],
              what: str) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(joint names, joint world matrices (J, 4, 4), inverse bind matrices (J, 4, 4)) of a skin."""
    skins = doc.json.get("skins", [])
    if isinstance(skin_index, bool) or not isinstance(skin_index, int) or not 0 <= skin_index < len(skins):
        raise BakeError(f"{what}: skin {skin_index!r} does not exist")
    skin = skins[skin_index]
    joints = skin.get("joints", [])
    if "inverseBindMatrices" in skin:
        ibm = gltf.accessor(doc, skin["inverseBindMatrices"], what).reshape(-1, 4, 4).transpose(0, 2, 1)
        if len(ibm) < len(joints):
            raise BakeError(f"{what}: skin {skin_index} has fewer inverse bind matrices than joints")
    else:
        ibm = np.broadcast_to(np.eye(4), (len(joints), 4, 4))
    nodes = doc.json.get("nodes", [])
    names = [str(nodes[j].get("name") or f"node_{j}") if isinstance(j, int) and 0 <= j < len(nodes) else f"joint_{k}"
             for k, j in enumerate(joints)]
    return names, np.stack([worlds.get(j, np.eye(4)) for j in joints]), np.array(ibm[:len(joints)])


def _object_name(doc_json: dict, i: int, used: set[str]) -> str:
    node = doc_json["nodes"][i]
    meshes = doc_json.get("meshes", [])
    mesh = meshes[node["mesh"]] if isinstance(node["mesh"], int) and 0 <= node["mesh"] < len(meshes) else {}
    name = node.get("name") or mesh.get("name") or f"node_{i}"
    if name in used:
        name = f"{name}#{i}"
    used.add(name)
    return name


def _float_vec3(doc: gltf.Document, prim: dict, attr: str, what: str) -> np.ndarray:
    """A primitive's POSITION or NORMAL: must be a float VEC3 accessor (glTF 2.0, 3.7.2.1)."""
    index = prim["attributes"][attr]
    acc = doc.json.get("accessors", [])[index] if isinstance(index, int) and 0 <= index < len(
        doc.json.get("accessors", [])) else {}
    if acc.get("componentType") != 5126 or acc.get("type") != "VEC3":
        raise BakeError(f"{what}: {attr} is not a float VEC3 accessor")
    return gltf.accessor(doc, index, what).astype(np.float64)


def _read_primitive(doc: gltf.Document, prim: dict, name: str, p: int):
    """(positions, normals or None, triangles) of one triangle primitive, or None for other modes."""
    what = f"{name}: primitive {p}"
    mode = prim.get("mode", 4)
    if mode not in (4, 5, 6) or "POSITION" not in prim.get("attributes", {}):
        return None
    pos = _float_vec3(doc, prim, "POSITION", what)
    if not np.all(np.isfinite(pos)):
        bad = int(np.count_nonzero(~np.isfinite(pos).all(axis=1)))
        raise BakeError(f"{name}: {bad} vertex position(s) are NaN or Inf")
    if "indices" in prim:
        idx = gltf.accessor(doc, prim["indices"], what)
        if idx.dtype.kind != "u" or idx.ndim != 1:
            raise BakeError(f"{what}: indices must be an unsigned integer SCALAR accessor")
        idx = idx.astype(np.int64)
    else:
        idx = np.arange(len(pos))
    if idx.size and idx.max() >= len(pos):
        raise BakeError(f"{what}: indices reach past its {len(pos)} vertices")
    nrm = _float_vec3(doc, prim, "NORMAL", what) if "NORMAL" in prim["attributes"] else None
    if nrm is not None and nrm.shape != pos.shape:
        raise BakeError(f"{what}: NORMAL count differs from POSITION count")
    return pos, nrm, _triangles(mode, idx)


def _unique_pairs(a: np.ndarray, b: np.ndarray, b_count: int) -> np.ndarray:
    """The distinct pairs (a, b) of integer arrays (b < b_count), sorted by a then b, as rows (k, 2)."""
    key = np.sort(a.astype(np.int64) * max(b_count, 1) + b)
    key = key[np.r_[True, key[1:] != key[:-1]]] if len(key) else key
    return np.stack(np.divmod(key, max(b_count, 1)), axis=1)


def welded_normals(vertices: np.ndarray, faces: np.ndarray, crease: float = CREASE_ANGLE) -> np.ndarray:
    """Normals (n, 3) for a mesh without them, one per surface point: vertex v gets the area-weighted sum of
    the normals of every face at its position (vertices welded by exact position) within `crease` radians
    of one of v's own faces. So copies of a vertex split by a UV seam on a smooth surface get bit-identical
    normals (the same faces, summed in the same order) and bake as one receiver, while the copies on the
    two sides of a hard edge (a box's 24 vertices) stay flat. A vertex in no face, or at a position of
    more than MAX_CREASE_FACES faces (a fan's centre: the pairs would grow with the square of it), takes
    the sum of every face at its position; one with none at all gets +Z."""
    m = len(faces)
    pos = positions(vertices)
    cross = face_cross(vertices, faces)
    unit = cross / np.maximum(np.linalg.norm(cross, axis=1, keepdims=True), 1e-300)
    corner_v, corner_f = faces.ravel(), np.repeat(np.arange(m), 3)
    corner_p = pos.ravel()[corner_v]
    # Faces at each position: (position, face) pairs, sorted by position.
    at = _unique_pairs(corner_p, corner_f, m)
    start = np.searchsorted(at[:, 0], np.arange(pos.max(initial=-1) + 2))
    count = start[corner_p + 1] - start[corner_p]
    count[count > MAX_CREASE_FACES] = 0
    k = np.repeat(np.arange(len(corner_v)), count)  # corner of each (corner, candidate face) pair
    within = ranks(count)
    g = at[start[corner_p[k]] + within, 1]
    # Faces exactly at the crease (a hexagonal prism's 60 degrees) are smooth whatever the rounding of cos.
    keep = np.einsum("ij,ij->i", unit[corner_f[k]], unit[g]) >= np.cos(crease) - 1e-9
    pairs = _unique_pairs(corner_v[k][keep], g[keep], m)  # sorted: the same order for copies
    acc = np.zeros((len(vertices), 3))
    np.add.at(acc, pairs[:, 0], cross[pairs[:, 1]])
    # A vertex no face of its own uses (another primitive's, over a shared accessor) takes its position's.
    at_position = np.zeros((len(start) - 1, 3))
    np.add.at(at_position, at[:, 0], cross[at[:, 1]])
    unused = np.ones(len(vertices), bool)
    unused[corner_v[count > 0]] = False
    acc[unused] = at_position[pos.ravel()[unused]]
    length = np.linalg.norm(acc, axis=1)
    acc[length == 0] = (0.0, 0.0, 1.0)
    return acc / np.where(length == 0, 1.0, length)[:, None]


def _skin_blend(doc: gltf.Document, node: dict, prims: list[Primitive], worlds, name: str,
                n: int) -> tuple[np.ndarray, Skin]:
    """Per-vertex skinning matrices (n, 4, 4) at the level's pose, sum_k w_k world(joint_k) IBM(joint_k),
    and the rig."""
    names, joint_worlds, ibm = _skin_rig(doc, node["skin"], worlds, name)
    mats = joint_worlds @ ibm
    meshes = doc.json["meshes"]
    blend = np.zeros((n, 4, 4))
    all_j, all_w = np.zeros((n, 4), np.int64), np.zeros((n, 4))
    for q in prims:
        attrs = meshes[q.mesh]["primitives"][q.primitive]["attributes"]
        if "WEIGHTS_0" not in attrs:
            raise BakeError(f"{name}: skinned primitive {q.primitive} has JOINTS_0 but no WEIGHTS_0")
        j = gltf.accessor(doc, attrs["JOINTS_0"], name).astype(np.int64).reshape(q.count, -1)
        w = gltf.accessor(doc, attrs["WEIGHTS_0"], name).astype(np.float64).reshape(q.count, -1)
        if j.shape != w.shape or j.max(initial=0) >= len(mats):
            raise BakeError(f"{name}: JOINTS_0 names a joint the skin lacks, or does not match WEIGHTS_0")
        blend[q.start:q.start + q.count] = np.einsum("vk,vkij->vij", w, mats[j])
        all_j[q.start:q.start + q.count, :j.shape[1]] = j[:, :4]
        all_w[q.start:q.start + q.count, :w.shape[1]] = w[:, :4]
    weightless = np.abs(np.linalg.det(blend[:, :3, :3])) < 1e-12
    if weightless.any():
        raise BakeError(f"{name}: {int(weightless.sum())} vertices have zero skin weights or a singular pose")
    return blend, Skin(names, joint_worlds, ibm, all_j, all_w)


def _load_object(doc: gltf.Document, i: int, name: str, world: np.ndarray, worlds, warnings: list[str]):
    """Concatenate a node's triangle primitives into one world-space object, checking everything.

    Returns None (with a warning) for objects there is nothing to bake on: points/lines, zero scale.
    """
    node = doc.json["nodes"][i]
    meshes = doc.json.get("meshes", [])
    mesh_index = gltf.integer(node, "mesh", name, hi=len(meshes) - 1)
    prims, raw, offset = [], [], 0
    for p, prim in enumerate(meshes[mesh_index].get("primitives", [])):
        read = _read_primitive(doc, prim, name, p)
        if read is not None and len(read[0]) and len(read[2]):
            prims.append(Primitive(mesh_index, p, offset, len(read[0])))
            raw.append(read)
            offset += len(read[0])
    if not prims:
        if any(prim.get("mode", 4) in (0, 1, 2, 3) for prim in meshes[mesh_index].get("primitives", [])):
            warnings.append(f"{name}: skipped: points or lines only, no surface to bake")
            return None
        raise BakeError(f"{name}: empty mesh (no triangle primitives with positions)")
    local = np.concatenate([r[0] for r in raw])
    faces_all = np.concatenate([r[2] + q.start for r, q in zip(raw, prims)])
    computed = welded_normals(local, faces_all) if any(r[1] is None for r in raw) else None
    local_n = np.concatenate([r[1] if r[1] is not None else computed[q.start:q.start + q.count]
                              for r, q in zip(raw, prims)])
    skinned = "skin" in node and all("JOINTS_0" in meshes[mesh_index]["primitives"][q.primitive]["attributes"]
                                     for q in prims)
    rig = None
    if skinned:
        blend, rig = _skin_blend(doc, node, prims, worlds, name, len(local))
        world_v = np.einsum("vij,vj->vi", blend[:, :3, :3], local) + blend[:, :3, 3]
        world_n = np.einsum("vji,vj->vi", np.linalg.inv(blend[:, :3, :3]), local_n)
        linear, translation, shape = np.eye(3), np.zeros(3), world_v
    else:
        linear, translation = world[:3, :3], world[:3, 3]
        if abs(np.linalg.det(linear)) <= 1e-12 * np.prod(np.linalg.norm(linear, axis=0)) or not linear.any():
            warnings.append(f"{name}: skipped: zero scale (a hidden object)")
            return None
        shape = local @ linear.T
        world_v = shape + translation
        world_n = local_n @ np.linalg.inv(linear)
    if not np.all(np.isfinite(world_v)) or np.abs(world_v).max() > MAX_COORDINATE:
        raise BakeError(f"{name}: absurd size: world coordinates beyond {MAX_COORDINATE:g} units (or non-finite)")
    length = np.linalg.norm(world_n, axis=1)
    broken = ~np.isfinite(length) | (length < 1e-20)
    if broken.any():
        world_n[broken] = vertex_normals(world_v, faces_all)[broken]
        length[broken] = 1.0
    # Judged on the shape (translation-free), so a move never changes which faces a self-AO bake keeps.
    faces_all = _drop_degenerate(shape, faces_all, name, warnings)
    return SceneObject(name, i, mesh_index, world_v, world_n / length[:, None], faces_all, prims, frozenset(),
                       linear=linear, translation=translation, skinned=skinned, uv1=_uv1(doc, prims, name),
                       skin=rig, shape=shape)


def _uv1(doc: gltf.Document, prims: list[Primitive], name: str) -> np.ndarray | None:
    """The object's TEXCOORD_1 (n, 2) float64 when every primitive has a 2-component one per vertex, else
    None (a stage that wants it says so: nothing else reads it, so it never fails a load)."""
    meshes = doc.json["meshes"]
    parts = []
    for q in prims:
        attrs = meshes[q.mesh]["primitives"][q.primitive]["attributes"]
        if "TEXCOORD_1" not in attrs:
            return None
        uv = gltf.accessor(doc, attrs["TEXCOORD_1"], f"{name}: TEXCOORD_1")
        if uv.ndim != 2 or uv.shape != (q.count, 2):
            return None
        parts.append(uv.astype(np.float64))
    return np.concatenate(parts)


def _drop_degenerate(vertices: np.ndarray, faces: np.ndarray, name: str, warnings: list[str]) -> np.ndarray:
    """Faces without degenerate or zero-area triangles (warned with their count); none left is an error."""
    e0 = vertices[faces[:, 1]] - vertices[faces[:, 0]]
    e1 = vertices[faces[:, 2]] - vertices[faces[:, 0]]
    e2 = vertices[faces[:, 2]] - vertices[faces[:, 1]]
    longest = np.max([np.einsum("ij,ij->i", e, e) for e in (e0, e1, e2)], axis=0)
    degenerate = np.linalg.norm(face_cross(vertices, faces), axis=1) <= DEGENERATE_RELATIVE_AREA * longest
    if degenerate.any():
        warnings.append(f"{name}: dropped {int(degenerate.sum())} degenerate or zero-area triangle(s)")
        faces = faces[~degenerate]
    if len(faces) == 0:
        raise BakeError(f"{name}: empty mesh (no triangles with area)")
    return faces


def _tags(extras_bake: dict, name: str, rules: dict[str, list[str]], skinned: bool) -> tuple[frozenset[str], list]:
    """Tags from extras.bake.tags and the pipeline's name-glob rules, resolved by `tags.RULES` (untagged
    props become `rigid`), and the rules that applied."""
    given = extras_bake.get("tags", [])
    if not isinstance(given, list) or not all(isinstance(t, str) for t in given):
        raise BakeError(f"{name}: extras.bake.tags must be a list of tag names, got {given!r}")
    tags = set(given)
    tags |= {tag for tag, globs in rules.items() for g in globs if fnmatch.fnmatchcase(name, g)}
    unknown = tags - tags_mod.KNOWN
    if unknown:
        raise BakeError(f"{name}: unknown tag(s) {shown(sorted(unknown))} (known: {sorted(tags_mod.KNOWN)})")
    return tags_mod.resolve(tags, skinned)


def _obj_document(path: Path) -> gltf.Document:
    """An OBJ as a glTF document: one node per object/group. Missing materials are ignored (AO needs none)."""
    import trimesh

    data = path.read_bytes()
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:  # an older exporter's Latin-1 names: every byte is a Latin-1 character
        text = data.decode("latin-1")
    try:
        # Given as UTF-8 text: trimesh's own encoding guess needs a package this project does not install.
        loaded = trimesh.load(io.BytesIO(text.encode("utf-8")), file_type="obj", force="scene", process=False,
                              split_objects=True, split_groups=True, group_material=False, skip_materials=True)
    except Exception as e:  # trimesh raises many types for malformed files
        raise BakeError(f"{path.name}: cannot read OBJ ({e})") from None
    writer = gltf.Writer()
    for name, mesh in loaded.geometry.items():
        if not isinstance(mesh, trimesh.Trimesh):
            continue  # point clouds and paths have no surface
        bad = int(np.count_nonzero(~(np.abs(mesh.vertices) <= np.finfo(np.float32).max)))
        if bad:  # checked before the float32 cast, which would warn and turn them into Inf
            raise BakeError(f"{path.name}: object {name}: {bad} vertex coordinate(s) are NaN, Inf or beyond "
                            f"float32's range (3.4e38)")
        add_mesh(writer, name, np.asarray(mesh.vertices), np.asarray(mesh.faces))
    return gltf.Document(writer.json, [b"".join(writer.chunks)], path)


def add_mesh(writer: gltf.Writer, name: str, vertices: np.ndarray, faces: np.ndarray,
             normals: np.ndarray | None = None, extras: dict | None = None, matrix: np.ndarray | None = None,
             attributes: dict[str, int] | None = None) -> int:
    """Append a node with a one-primitive mesh to a glTF being written; returns the node index.

    vertices: (n, 3) float positions (object space); faces: (m, 3) indices; normals optional (n, 3);
    extras: node extras (e.g. {"bake": {"tags": [...]}}); matrix: 4x4 node transform (row-major numpy).
    """
    js = writer.json
    attrs = {"POSITION": writer.add_accessor(np.asarray(vertices, np.float32), minmax=True)}
    if normals is not None:
        attrs["NORMAL"] = writer.add_accessor(np.asarray(normals, np.float32))
    attrs.update(attributes or {})
    ind = writer.add_accessor(np.asarray(faces, np.uint32).ravel(), target=gltf.ELEMENT_ARRAY_BUFFER)
    js.setdefault("meshes", []).append({"name": name, "primitives": [{"attributes": attrs, "indices": ind}]})
    node = {"name": name, "mesh": len(js["meshes"]) - 1}
    if extras:
        node["extras"] = extras
    if matrix is not None and not np.allclose(matrix, np.eye(4)):
        node["matrix"] = [float(v) for v in np.asarray(matrix, np.float64).T.ravel()]
    js.setdefault("nodes", []).append(node)
    js.setdefault("scenes", [{"nodes": []}])
    js.setdefault("scene", 0)
    js["scenes"][0]["nodes"].append(len(js["nodes"]) - 1)
    return len(js["nodes"]) - 1


def load_level(path: Path, tag_rules: dict[str, list[str]] | None = None) -> Level:
    """Import a level (.gltf, .glb or .obj) into validated world-space objects. Raises BakeError."""
    path = Path(path)
    if not path.is_file():
        raise BakeError(f"{path}: level file not found")
    suffix = path.suffix.lower()
    if suffix not in (".gltf", ".glb", ".obj"):
        raise BakeError(f"{path.name}: unsupported level format '{suffix}' (use .gltf, .glb or .obj)")
    warnings: list[str] = []
    applied: dict = {}
    objects, used = [], set()
    where = path.name
    try:
        doc = _obj_document(path) if suffix == ".obj" else gltf.read(path)
        warnings += conformance.conform(doc, path.name)
        where = "the node hierarchy"
        worlds = world_matrices(doc.json)
        for i in sorted(worlds):
            node = doc.json["nodes"][i]
            if "mesh" not in node:
                continue
            name = where = _object_name(doc.json, i, used)
            extras = node.get("extras", {})
            extras = extras.get("bake", {}) if isinstance(extras, dict) else None
            if not isinstance(extras, dict):
                raise BakeError(f"{name}: extras.bake must be an object")
            obj = _load_object(doc, i, name, worlds[i], worlds, warnings)
            if obj is None:
                continue
            obj.tags, rules = _tags(extras, name, tag_rules or {}, obj.skinned)
            for rule in rules:
                applied.setdefault(rule, []).append(name)
            obj.settings = {k: v for k, v in extras.items() if k != "tags"}
            objects.append(obj)
    except (KeyError, IndexError, TypeError, ValueError, AttributeError, np.linalg.LinAlgError) as e:
        # The last resort for structures the checks above do not name: still one line, still exit 2.
        raise BakeError(f"{where}: malformed glTF in {path.name} ({type(e).__name__}: {e})") from None
    if not objects:
        raise BakeError(f"{path.name}: the level has no meshes")
    warnings += tags_mod.warnings(applied)
    data = path.read_bytes() + b"".join(doc.buffers)
    return Level(path, path.stem, doc, objects, sha256_bytes(data), warnings)
