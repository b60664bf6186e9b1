"""glTF 2.0 container I/O: read .gltf/.glb safely, decode accessors, append data, write one .glb.

Only the container is handled here (JSON + binary buffers). What the nodes mean is `bake.scene`'s job.
Security (docs/references.md, "Ecosystem conventions"): every external URI is resolved and refused when it
leaves the level's folder, is absolute, or uses a scheme other than `data:`; every accessor's declared
count is checked against the real size of its buffer view before anything is allocated.
"""
from __future__ import annotations

import base64
import copy
import json
import struct
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import unquote

import numpy as np

from ..files import BakeError, shown

GLB_MAGIC = 0x46546C67
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942
ARRAY_BUFFER = 34962
ELEMENT_ARRAY_BUFFER = 34963

COMPONENT_DTYPES = {
    5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32,
}
DTYPE_COMPONENTS = {np.dtype(v): k for k, v in COMPONENT_DTYPES.items()}
TYPE_SIZES = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
SIZE_TYPES = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4", 16: "MAT4"}


@dataclass
class Document:
    """A glTF asset in memory: its JSON and the bytes of each of its buffers (index = buffer index)."""

    json: dict
    buffers: list[bytes] = field(default_factory=list)
    path: Path | None = None


#: Largest data: URI payload read (base64 characters): bigger buffers belong in the GLB or a .bin file.
MAX_DATA_URI = 64 << 20
#: Largest buffer read (bytes): far above any level a bake handles on one machine.
MAX_BUFFER = 4 << 30


def _resolve_uri(uri: str, base: Path, what: str, declared: int | None = None, used: int | None = None) -> bytes:
    """Bytes behind a glTF URI: a data URI, or a relative path that must stay inside `base`. With
    `declared` (a buffer's byteLength) the data must hold that many bytes; with `used`, only the first
    `used` bytes are read (what the bufferViews reach), never the rest of a huge file."""
    if not isinstance(uri, str) or "\0" in unquote(uri):
        raise BakeError(f"{what}: URI must be a string without NUL characters")
    if uri.startswith("data:"):
        head, _, payload = uri.partition(",")
        if not head.endswith(";base64"):
            raise BakeError(f"{what}: only base64 data URIs are supported")
        if len(payload) > MAX_DATA_URI:
            raise BakeError(f"{what}: data URI of {len(payload) / 2 ** 20:.0f} MiB exceeds the "
                            f"{MAX_DATA_URI >> 20} MiB cap: store the buffer in the GLB or a .bin file")
        size = len(payload) // 4 * 3 - len(payload[-2:]) + len(payload[-2:].rstrip("="))
        if used is not None:
            payload = payload[:-(-used // 3) * 4]  # the base64 quads holding the first `used` bytes
        try:
            data = base64.b64decode(payload, validate=True)[:used]
        except ValueError:
            raise BakeError(f"{what}: data URI is not valid base64") from None
    else:
        if ":" in uri.split("/")[0] or uri.startswith("/") or uri.startswith("\\"):
            raise BakeError(f"{what}: external URI '{shown(uri)}' refused (absolute path or scheme)")
        try:
            target = (base / unquote(uri)).resolve()
            if not target.is_relative_to(base.resolve()):
                raise BakeError(f"{what}: external URI '{shown(uri)}' refused (leaves the level's folder)")
            if not target.is_file():
                raise BakeError(f"{what}: external file '{shown(uri)}' not found")
            size = target.stat().st_size
            with open(target, "rb") as f:
                data = f.read(-1 if used is None else used)
        except OSError as e:  # a name too long for the file system, a folder without permission...
            raise BakeError(f"{what}: external file '{shown(uri)}' cannot be read ({e.strerror})") from None
    if declared is not None and size < declared:
        raise BakeError(f"{what} holds {size} bytes, declares {declared}")
    return data


#: Top-level arrays whose items are objects (glTF 2.0 schema).
_OBJECT_ARRAYS = ("accessors", "animations", "buffers", "bufferViews", "cameras", "images", "materials", "meshes",
                  "nodes", "samplers", "scenes", "skins", "textures")


def _type_problem(js: dict) -> str | None:
    """The first place where the JSON's types are not the schema's, for the properties this tool reads
    (what a careless exporter or a fuzzer gets wrong: a string in `targets`, an int in `extensionsUsed`,
    `indices: 1.5`, a node named 5), or None. Checked once where the JSON is read, so no reader later
    meets a type it does not expect."""
    def index(v) -> bool:
        return isinstance(v, int) and not isinstance(v, bool) and v >= 0

    for key in ("extensionsUsed", "extensionsRequired"):
        v = js.get(key, [])
        if not isinstance(v, list) or not all(isinstance(e, str) for e in v):
            return f"'{key}' must be a list of strings"
    for key in _OBJECT_ARRAYS:
        v = js.get(key, [])
        if not isinstance(v, list) or not all(isinstance(e, dict) for e in v):
            return f"'{key}' must be a list of objects"
        for i, item in enumerate(v):
            if not isinstance(item.get("name", ""), str):
                return f"{key}[{i}].name must be a string"
    for i, node in enumerate(js.get("nodes", [])):
        for k in ("mesh", "skin", "camera"):
            if k in node and not index(node[k]):
                return f"nodes[{i}].{k} must be an index (an integer >= 0)"
        if not isinstance(node.get("children", []), list) or not all(index(c) for c in node.get("children", [])):
            return f"nodes[{i}].children must be a list of indices"
    for i, mesh in enumerate(js.get("meshes", [])):
        prims = mesh.get("primitives", [])
        if not isinstance(prims, list) or not all(isinstance(p, dict) for p in prims):
            return f"meshes[{i}].primitives must be a list of objects"
        for j, prim in enumerate(prims):
            where = f"meshes[{i}].primitives[{j}]"
            targets = prim.get("targets", [])
            if not isinstance(targets, list):
                return f"{where}.targets must be a list"
            for attrs in [prim.get("attributes", {})] + targets:
                if not isinstance(attrs, dict) or not all(isinstance(k, str) and index(v) for k, v in attrs.items()):
                    return f"{where}: attributes and targets must map names to accessor indices"
            for k in ("indices", "material", "mode"):
                if k in prim and not index(prim[k]):
                    return f"{where}.{k} must be an integer >= 0"
    return None


def read(path: Path) -> Document:
    """Read a .gltf or .glb file; external buffers are loaded (safely), images are left untouched."""
    path = Path(path)
    if path.stat().st_size > MAX_BUFFER:
        raise BakeError(f"{path.name}: {path.stat().st_size / 2 ** 30:.1f} GiB, over the {MAX_BUFFER >> 30} GiB "
                        f"this tool reads")
    data = path.read_bytes()
    bin_chunk = None
    if data[:4] == b"glTF":
        if len(data) < 20:
            raise BakeError(f"{path.name}: truncated GLB header")
        magic, version, length = struct.unpack_from("<III", data, 0)
        if version != 2:
            raise BakeError(f"{path.name}: GLB version {version} is not 2")
        if length != len(data):
            raise BakeError(f"{path.name}: GLB header declares {length} bytes, the file has {len(data)}")
        offset, chunks = 12, []
        while offset < length:
            if offset + 8 > length:
                raise BakeError(f"{path.name}: GLB chunk header at byte {offset} is truncated")
            clen, ctype = struct.unpack_from("<II", data, offset)
            if clen % 4:
                raise BakeError(f"{path.name}: GLB chunk at byte {offset} has a length not a multiple of 4 ({clen})")
            if offset + 8 + clen > length:
                raise BakeError(f"{path.name}: GLB chunk at byte {offset} runs past the end of the file")
            if ctype in (CHUNK_JSON, CHUNK_BIN) and any(t == ctype for t, _ in chunks):
                raise BakeError(f"{path.name}: GLB has a second {'JSON' if ctype == CHUNK_JSON else 'BIN'} chunk")
            chunks.append((ctype, data[offset + 8: offset + 8 + clen]))
            offset += 8 + clen
        if not chunks or chunks[0][0] != CHUNK_JSON:
            raise BakeError(f"{path.name}: GLB has no JSON chunk first")
        if any(t == CHUNK_BIN for t, _ in chunks[2:]) or (len(chunks) > 1 and chunks[1][0] != CHUNK_BIN
                                                            and any(t == CHUNK_BIN for t, _ in chunks)):
            raise BakeError(f"{path.name}: GLB's BIN chunk must come right after the JSON chunk")
        try:
            doc_json = json.loads(chunks[0][1].decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise BakeError(f"{path.name}: GLB JSON chunk is not valid JSON ({e})") from None
        except RecursionError:
            raise BakeError(f"{path.name}: GLB JSON nested deeper than the parser allows") from None
        bin_chunk = next((c for t, c in chunks[1:] if t == CHUNK_BIN), None)
    else:
        try:
            doc_json = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise BakeError(f"{path.name}: not a glTF file ({e})") from None
        except RecursionError:
            raise BakeError(f"{path.name}: JSON nested deeper than the parser allows") from None
    asset = doc_json.get("asset") if isinstance(doc_json, dict) else None
    if not isinstance(asset, dict) or str(asset.get("version", "")).split(".")[0] != "2":
        raise BakeError(f"{path.name}: not glTF 2.0 (asset.version missing or not 2.x)")
    problem = _type_problem(doc_json)
    if problem:
        raise BakeError(f"{path.name}: {problem}")
    buffers, used = [], _used(doc_json)
    for i, buf in enumerate(doc_json.get("buffers", [])):
        if not isinstance(buf, dict):
            raise BakeError(f"{path.name}: buffer {i} is not an object")
        declared = integer(buf, "byteLength", f"{path.name}: buffer {i}", lo=1)
        if min(declared, used.get(i, 0)) > MAX_BUFFER:
            raise BakeError(f"{path.name}: buffer {i}: its bufferViews use over the {MAX_BUFFER >> 30} GiB "
                            f"this tool reads")
        if "uri" in buf:
            content = _resolve_uri(buf["uri"], path.parent, f"{path.name}: buffer {i}", declared,
                                   min(declared, used.get(i, 0)))
            declared = len(content)
        elif i == 0 and bin_chunk is not None:
            content = bin_chunk
        else:
            raise BakeError(f"{path.name}: buffer {i} has no data")
        if len(content) < declared:
            raise BakeError(f"{path.name}: buffer {i} holds {len(content)} bytes, declares {declared}")
        buffers.append(content)
    for i, img in enumerate(doc_json.get("images", [])):
        if isinstance(img, dict) and "uri" in img:  # exists, stays inside, a data: URI under the cap
            _resolve_uri(img["uri"], path.parent, f"{path.name}: image {i}", used=0)
    return Document(doc_json, buffers, path)


def _used(js: dict) -> dict:
    """Per buffer index, the bytes its bufferViews reach (absent: none uses it); views are checked later."""
    out: dict = {}
    for v in js.get("bufferViews", []):
        ints = [v.get(k, 0) for k in ("byteOffset", "byteLength")] if isinstance(v, dict) else [None]
        if all(isinstance(x, int) and not isinstance(x, bool) for x in ints):
            b = v.get("buffer")
            if isinstance(b, int) and not isinstance(b, bool):
                out[b] = max(out.get(b, 0), ints[0] + ints[1])
    return out


#: Elements one accessor may declare: far above any real mesh, far below an allocation that takes a machine down.
MAX_COUNT = 1 << 28
#: Sparse index component types allowed by the glTF 2.0 specification (unsigned only).
SPARSE_INDEX_TYPES = (5121, 5123, 5125)


def integer(obj: dict, key: str, what: str, default: int | None = None, lo: int = 0, hi: int | None = None) -> int:
    """`obj[key]` as a checked int in [lo, hi] (glTF indices, counts, offsets); BakeError naming `what` if not."""
    value = obj.get(key, default) if isinstance(obj, dict) else None
    if isinstance(value, bool) or not isinstance(value, int) or value < lo or (hi is not None and value > hi):
        bound = f"[{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise BakeError(f"{what}: '{key}' must be an integer {bound}, got {value!r}")
    return value


def _view_bytes(doc: Document, view_index: int, what: str) -> tuple[bytes, int, int, dict]:
    """(buffer bytes, start, length, view) of a buffer view, bounds-checked."""
    views = doc.json.get("bufferViews", [])
    if not 0 <= view_index < len(views):
        raise BakeError(f"{what}: bufferView {view_index} does not exist")
    view = views[view_index]
    where = f"{what}: bufferView {view_index}"
    buf_index = integer(view, "buffer", where, hi=len(doc.buffers) - 1)
    start, length = integer(view, "byteOffset", where, 0), integer(view, "byteLength", where, lo=1)
    if start + length > len(doc.buffers[buf_index]):
        raise BakeError(f"{where} runs past the end of its buffer")
    return doc.buffers[buf_index], start, length, view


def accessor(doc: Document, index: int, what: str = "accessor") -> np.ndarray:
    """Decode accessor `index` to an array of shape (count, components) (SCALAR: (count,)).

    Integer data stays integer; `normalized` accessors are converted to float32 in [0, 1] / [-1, 1].
    Interleaved views (byteStride) and sparse accessors are supported. Every size, offset and stride is
    checked against the real bytes before anything is read or allocated.
    """
    accs = doc.json.get("accessors", [])
    if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < len(accs):
        raise BakeError(f"{what}: accessor {index!r} does not exist")
    acc = accs[index]
    where = f"{what}: accessor {index}"
    dtype = np.dtype(COMPONENT_DTYPES.get(acc.get("componentType"), np.void)).newbyteorder("<")
    if dtype.kind == "V" or acc.get("type") not in TYPE_SIZES:
        raise BakeError(f"{where} has an unsupported component type or type")
    ncomp, count = TYPE_SIZES[acc["type"]], integer(acc, "count", where, hi=MAX_COUNT)
    elem = ncomp * dtype.itemsize
    if "bufferView" in acc:
        buf, start, length, view = _view_bytes(doc, integer(acc, "bufferView", where), where)
        stride = integer(view, "byteStride", where, default=elem, lo=elem, hi=max(252, elem))
        offset = integer(acc, "byteOffset", where, 0)
        if count and offset + stride * (count - 1) + elem > length:
            raise BakeError(f"{where} declares {count} elements, its bufferView is too small")
        raw = np.frombuffer(buf, dtype=np.uint8, count=length, offset=start)[offset: offset + stride * count]
        if stride == elem:
            out = np.frombuffer(raw[: count * elem].tobytes(), dtype=dtype).reshape(count, ncomp)
        else:
            rows = np.lib.stride_tricks.as_strided(raw, shape=(count, elem), strides=(stride, 1))
            out = np.frombuffer(np.ascontiguousarray(rows).tobytes(), dtype=dtype).reshape(count, ncomp)
    else:
        out = np.zeros((count, ncomp), dtype=dtype)
    if "sparse" in acc:
        sp = acc["sparse"]
        if not isinstance(sp, dict) or not isinstance(sp.get("indices"), dict) or not isinstance(sp.get("values"), dict):
            raise BakeError(f"{where}: sparse needs 'indices' and 'values'")
        if sp["indices"].get("componentType") not in SPARSE_INDEX_TYPES:
            raise BakeError(f"{where}: sparse indices must be unsigned integers")
        n = integer(sp, "count", where, lo=1, hi=count)
        idx_acc = {"componentType": sp["indices"]["componentType"], "type": "SCALAR", "count": n,
                   "bufferView": sp["indices"].get("bufferView"), "byteOffset": sp["indices"].get("byteOffset", 0)}
        val_acc = {"componentType": acc["componentType"], "type": acc["type"], "count": n,
                   "bufferView": sp["values"].get("bufferView"), "byteOffset": sp["values"].get("byteOffset", 0)}
        tmp = Document({"accessors": [idx_acc, val_acc], "bufferViews": doc.json.get("bufferViews", [])}, doc.buffers)
        idx = accessor(tmp, 0, where).astype(np.int64)
        if np.any(idx >= count):
            raise BakeError(f"{where} has sparse indices out of range")
        out = out.copy()
        out[idx] = accessor(tmp, 1, where).reshape(-1, ncomp)
    if acc.get("normalized") and dtype.kind in "iu":
        info = np.iinfo(dtype)
        out = np.maximum(out.astype(np.float32) / info.max, -1.0)
    return out[:, 0] if ncomp == 1 else out


#: Extensions that refer to no accessor or bufferView of their own (with every KHR_materials_* one).
PRUNE_SAFE_EXTENSIONS = {"KHR_texture_transform", "KHR_lights_punctual", "KHR_mesh_quantization",
                         "KHR_texture_basisu"}


class Writer:
    """Builds one GLB: starts from a document (its data merged into a single binary buffer) and appends.

    Every bufferView is aligned to 4 bytes, as glTF requires for vertex data.
    """

    def __init__(self, doc: Document | None = None):
        self.json = copy.deepcopy(doc.json) if doc else {"asset": {"version": "2.0"}}
        self.json["asset"] = {**self.json.get("asset", {}), "version": "2.0", "generator": "conviction-bake"}
        self.chunks: list[bytes] = []
        self.size = 0
        if doc:
            self._merge_buffers(doc)

    def _append(self, data: bytes) -> int:
        pad = (-self.size) % 4
        if pad:
            self.chunks.append(b"\0" * pad)
            self.size += pad
        offset = self.size
        self.chunks.append(data)
        self.size += len(data)
        return offset

    def _merge_buffers(self, doc: Document) -> None:
        bases = [self._append(b) for b in doc.buffers]
        for view in self.json.get("bufferViews", []):
            view["byteOffset"] = bases[view.get("buffer", 0)] + view.get("byteOffset", 0)
            view["buffer"] = 0
        for img in self.json.get("images", []):
            if "uri" in img:
                data = _resolve_uri(img.pop("uri"), doc.path.parent if doc.path else Path("."), "image")
                img["bufferView"] = self.add_view(data)
                img.setdefault("mimeType", "image/png" if data[:4] == b"\x89PNG" else "image/jpeg")

    def add_view(self, data: bytes, target: int | None = None, stride: int | None = None) -> int:
        """Append raw bytes as a new bufferView; returns its index."""
        view = {"buffer": 0, "byteOffset": self._append(data), "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        if stride is not None:
            view["byteStride"] = stride
        views = self.json.setdefault("bufferViews", [])
        views.append(view)
        return len(views) - 1

    def add_accessor(self, array: np.ndarray, target: int | None = ARRAY_BUFFER, minmax: bool = False,
                     normalized: bool = False) -> int:
        """Append `array` (shape (count,) or (count, k), a glTF component dtype) as a new accessor."""
        array = np.ascontiguousarray(array)
        if array.dtype not in DTYPE_COMPONENTS:
            raise ValueError(f"dtype {array.dtype} is not a glTF component type")
        ncomp = 1 if array.ndim == 1 else array.shape[1]
        acc = {"bufferView": self.add_view(array.astype(array.dtype.newbyteorder("<")).tobytes(), target),
               "componentType": DTYPE_COMPONENTS[array.dtype], "count": int(array.shape[0]),
               "type": SIZE_TYPES[ncomp]}
        if normalized:
            acc["normalized"] = True
        if minmax and array.shape[0]:
            flat = array.reshape(array.shape[0], ncomp)
            cast = float if array.dtype.kind == "f" else int
            acc["min"] = [cast(v) for v in flat.min(axis=0)]
            acc["max"] = [cast(v) for v in flat.max(axis=0)]
        accs = self.json.setdefault("accessors", [])
        accs.append(acc)
        return len(accs) - 1

    def prune(self) -> None:
        """Drop accessors and bufferViews nothing refers to any more (a rebuilt primitive's old data), like
        glTF-Transform's `prune`. Left alone when the document uses an extension that may refer to either
        (any but PRUNE_SAFE_EXTENSIONS)."""
        js = self.json
        if any(not e.startswith("KHR_materials_") and e not in PRUNE_SAFE_EXTENSIONS
               for e in js.get("extensionsUsed", [])):
            return
        accessor_refs = []  # (container, key) pairs holding an accessor index
        for mesh in js.get("meshes", []):
            for prim in mesh.get("primitives", []):
                for attrs in [prim.get("attributes", {})] + prim.get("targets", []):
                    accessor_refs += [(attrs, k) for k in attrs]
                if "indices" in prim:
                    accessor_refs.append((prim, "indices"))
        accessor_refs += [(skin, "inverseBindMatrices") for skin in js.get("skins", [])
                          if "inverseBindMatrices" in skin]
        for anim in js.get("animations", []):
            accessor_refs += [(smp, k) for smp in anim.get("samplers", []) for k in ("input", "output") if k in smp]
        keep = sorted({c[k] for c, k in accessor_refs})
        new_index = {old: new for new, old in enumerate(keep)}
        for c, k in accessor_refs:
            c[k] = new_index[c[k]]
        js["accessors"] = [js["accessors"][i] for i in keep]
        view_refs = [(acc, "bufferView") for acc in js["accessors"] if "bufferView" in acc]
        for acc in js["accessors"]:
            sp = acc.get("sparse", {})
            view_refs += [(sp[part], "bufferView") for part in ("indices", "values") if part in sp]
        view_refs += [(img, "bufferView") for img in js.get("images", []) if "bufferView" in img]
        kept_views = sorted({c[k] for c, k in view_refs})
        body = b"".join(self.chunks)
        self.chunks, self.size = [], 0
        views, new_view = [], {}
        for old in kept_views:
            view = dict(js["bufferViews"][old])
            start = view["byteOffset"]
            view["byteOffset"] = self._append(body[start:start + view["byteLength"]])
            new_view[old] = len(views)
            views.append(view)
        for c, k in view_refs:
            c[k] = new_view[c[k]]
        js["bufferViews"] = views
        for key in ("accessors", "bufferViews"):
            if not js[key]:
                del js[key]

    def glb(self) -> bytes:
        """The GLB bytes: header, JSON chunk (space-padded), BIN chunk (zero-padded)."""
        body = b"".join(self.chunks)
        body += b"\0" * ((-len(body)) % 4)
        doc = self.json
        if body:
            doc["buffers"] = [{"byteLength": len(body)}]
        else:
            doc.pop("buffers", None)
        js = json.dumps(doc, separators=(",", ":"), sort_keys=True).encode()
        js += b" " * ((-len(js)) % 4)
        out = [struct.pack("<III", GLB_MAGIC, 2, 12 + 8 + len(js) + (8 + len(body) if body else 0)),
               struct.pack("<II", len(js), CHUNK_JSON), js]
        if body:
            out += [struct.pack("<II", len(body), CHUNK_BIN), body]
        return b"".join(out)
