"""Write a baked level directory: level.glb with `_AO` vertex attributes and lightmaps, and manifest.json."""
from __future__ import annotations

import copy

import numpy as np

from . import gltf
from .files import atomic_write, canonical_json, sha256_file
from .report import error_stats
from .settings import as_dict

# glTF sampler constants (OpenGL enums).
LINEAR, LINEAR_MIPMAP_LINEAR, CLAMP_TO_EDGE = 9729, 9987, 33071
#: Files of the baked directory that hold measurements (timings), not baked data: not hashed in the manifest.
MEASUREMENT_FILES = ("report.json", "report.html")


def level_glb(level, vertex_rows: list[tuple], lightmap_rows: list[tuple] = (), atlas=None) -> bytes:
    """The input level as one GLB: each per-vertex baked primitive with a `_AO` attribute (FLOAT SCALAR in
    [0, 1]), each lightmapped one rebuilt with lightmap UVs (TEXCOORD_1, or the next free set) and a material
    whose occlusionTexture, on those UVs, is its page's 16-bit PNG.

    vertex_rows / lightmap_rows: (Task, Result) pairs of vertex_ao / lightmap_ao; atlas: their
    `pages.Atlas`. Nodes of one mesh whose baked data come from the same tasks share the mesh; a node whose
    data differ (structural AO of an instanced mesh) gets its own mesh copy, and nodes that were not baked
    keep the original mesh.
    """
    writer = gltf.Writer(level.document)
    js = writer.json
    ao_of = {o.node: (t.name, r.ao) for t, r in vertex_rows for o in t.objects}
    lm_of = {o.node: (t.name, r, p) for (t, r), p in zip(lightmap_rows, atlas.placements if atlas else [])
             for o in t.objects}
    lightmap = _Lightmaps(writer, atlas) if lightmap_rows else None
    by_mesh: dict[int, list] = {}
    for obj in level.objects:
        by_mesh.setdefault(obj.mesh, []).append(obj)
    for mesh, objs in sorted(by_mesh.items()):
        original = copy.deepcopy(js["meshes"][mesh])

        def group_of(o):
            return ao_of.get(o.node, (None,))[0], lm_of.get(o.node, (None,))[0]

        # Distinct task pairs in first-seen order, unbaked nodes first so they keep the original mesh.
        groups = sorted(dict.fromkeys(group_of(o) for o in objs), key=lambda g: g != (None, None))
        for gi, g in enumerate(groups):
            if g == (None, None):
                continue
            members = [o for o in objs if group_of(o) == g]
            target = mesh
            if gi > 0:
                js["meshes"].append(copy.deepcopy(original))
                target = len(js["meshes"]) - 1
                js["meshes"][target]["name"] = f"{original.get('name', 'mesh')}@{members[0].name}"
            first = members[0]
            ao = np.clip(ao_of[first.node][1], 0.0, 1.0).astype(np.float32) if g[0] else None
            for prim in first.primitives:
                out = js["meshes"][target]["primitives"][prim.primitive]
                if g[1]:
                    lightmap.rebuild(level.document, out, first, prim, ao, *lm_of[first.node][1:])
                else:
                    out["attributes"]["_AO"] = writer.add_accessor(ao[prim.start:prim.start + prim.count])
            for o in members:
                js["nodes"][o.node]["mesh"] = target
    if lightmap_rows:
        writer.prune()  # the rebuilt primitives' old vertex data
    return writer.glb()


class _Lightmaps:
    """Writes lightmapped primitives into a GLB: page textures, per (material, page) materials."""

    def __init__(self, writer: gltf.Writer, atlas):
        self.writer, self.atlas = writer, atlas
        js = writer.json
        samplers = js.setdefault("samplers", [])
        samplers.append({"name": "lightmap", "magFilter": LINEAR, "minFilter": LINEAR_MIPMAP_LINEAR,
                         "wrapS": CLAMP_TO_EDGE, "wrapT": CLAMP_TO_EDGE})
        self.textures = []
        for k, png in enumerate(atlas.png):
            js.setdefault("images", []).append({"bufferView": writer.add_view(png), "mimeType": "image/png",
                                                "name": f"lightmap_page_{k}"})
            js.setdefault("textures", []).append({"sampler": len(samplers) - 1, "source": len(js["images"]) - 1})
            self.textures.append(len(js["textures"]) - 1)
        self.materials: dict[tuple, int] = {}

    def material(self, original: int | None, page: int, uv_set: int) -> int:
        """The material `original` (None: the glTF default) with the page as occlusionTexture on TEXCOORD_n
        (its own occlusionTexture, if any, gives way: the level's AO replaces it)."""
        if (original, page, uv_set) not in self.materials:
            js = self.writer.json
            mat = copy.deepcopy(js["materials"][original]) if original is not None else {}
            mat["name"] = f"{mat.get('name', 'default')}@lightmap_page_{page}"
            mat["occlusionTexture"] = {"index": self.textures[page], "texCoord": uv_set}
            js.setdefault("materials", []).append(mat)
            self.materials[(original, page, uv_set)] = len(js["materials"]) - 1
        return self.materials[(original, page, uv_set)]

    def rebuild(self, doc, out: dict, obj, prim, ao, result, placement) -> None:
        """Rewrite primitive json `out` of `obj` with its lightmap vertices: every attribute (and morph target)
        gathered through the layout's vertex map, `_AO` too when baked, plus the lightmap UVs and material.
        The lightmap UVs are TEXCOORD_1, unless the input has a TEXCOORD_1 of its own that the charts did
        not come from (use_existing_uvs): then the next free set, so the input's textures keep theirs.
        Triangle strips and fans become lists; degenerate triangles the import dropped stay dropped."""
        lay = result.layout
        _, width, height = self.atlas.pages[placement.page]
        src_face = lay.vmap[lay.faces[:, 0]]
        faces = lay.faces[(src_face >= prim.start) & (src_face < prim.start + prim.count)]
        add = self.writer.add_accessor
        if not len(faces):  # every triangle degenerate: the primitive stays as it was, with its _AO
            if ao is not None:
                out["attributes"]["_AO"] = add(ao[prim.start:prim.start + prim.count])
            return
        used, local = np.unique(faces, return_inverse=True)
        src = lay.vmap[used] - prim.start

        uv_set = 1
        if "TEXCOORD_1" in out["attributes"] and not lay.from_input_uvs:
            uv_set = 1 + max(int(name[9:]) for name in out["attributes"] if name.startswith("TEXCOORD_"))
        lightmap_uv = f"TEXCOORD_{uv_set}"

        def gather(attributes: dict) -> dict:
            return {name: add(np.ascontiguousarray(gltf.accessor(doc, acc, obj.name)[src]),
                              minmax=name == "POSITION")
                    for name, acc in attributes.items() if name != lightmap_uv}

        attrs = gather(out["attributes"])
        if ao is not None:
            attrs["_AO"] = add(ao[prim.start:prim.start + prim.count][src])
        uv = (lay.uv[used] + [placement.x, placement.y]) / [width, height]
        attrs[lightmap_uv] = add(uv.astype(np.float32))
        # glTF numbers TEXCOORD_n from 0 without gaps: a primitive without UVs gets the lightmap UVs twice.
        attrs.setdefault("TEXCOORD_0", attrs[lightmap_uv])
        out["attributes"] = attrs
        if "targets" in out:
            out["targets"] = [gather(t) for t in out["targets"]]
        out["indices"] = add(local.reshape(-1).astype(np.uint32), target=gltf.ELEMENT_ARRAY_BUFFER)
        out.pop("mode", None)
        out["material"] = self.material(out.get("material"), placement.page, uv_set)


def _stage_stats(rows: list[tuple]) -> dict:
    se = np.concatenate([r.se for _, r in rows]) if rows else np.zeros(0)
    return {"tasks": len(rows), "objects": sum(len(t.objects) for t, _ in rows),
            "receivers": int(sum(r.receivers for _, r in rows)), **error_stats(se)}


def write_manifest(plan, results: dict[str, list[tuple]], version: str, stage_versions: dict[str, str],
                   extras: dict[str, dict] | None = None) -> None:
    """manifest.json: inputs and hashes, settings, code version, every baked file and its hash, stats.

    Holds no timings, so equal inputs and settings give a byte-identical manifest. extras: more per-stage
    entries (the lightmap pages).
    """
    extras = extras or {}
    out = plan.out
    files = {}
    for path in sorted(p for p in out.rglob("*") if p.is_file()):
        rel = path.relative_to(out).as_posix()
        # The cache is the bake's own working state (deleting it only costs a re-bake), not an output.
        if rel != "manifest.json" and rel not in MEASUREMENT_FILES and not path.name.startswith(".") \
                and not rel.startswith("cache/"):
            files[rel] = sha256_file(path)
    manifest = {
        "code_version": version,
        "inputs": [{"name": plan.level.path.name, "path": str(plan.level.path.resolve()),
                    "sha256": plan.level.input_hash}],
        "settings": {"tags": plan.config.tags,
                     "stages": {sp.name: as_dict(sp.settings) for sp in plan.stages if sp.name in results}},
        # A stage left out by --only whose cached results were complete is recorded as the full bake did.
        "stages": {sp.name: ({"code_version": stage_versions[sp.name], **_stage_stats(results[sp.name]),
                              **extras.get(sp.name, {})} if sp.name in results else {"skipped": sp.skipped})
                   for sp in plan.stages},
        "files": files,
    }
    atomic_write(out / "manifest.json", canonical_json(manifest))

