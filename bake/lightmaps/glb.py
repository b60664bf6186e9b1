"""The lightmap stage's part of level.glb: page textures, and each lightmapped primitive rebuilt on its
lightmap vertices with lightmap UVs and a material whose occlusionTexture is its page."""
from __future__ import annotations

import copy

import numpy as np

from ..formats import gltf
from ..scene import Primitive, SceneObject
from .pages import Atlas

# glTF sampler constants (OpenGL enums).
LINEAR, LINEAR_MIPMAP_LINEAR, CLAMP_TO_EDGE = 9729, 9987, 33071


class Lightmaps:
    """Writes lightmapped primitives into a GLB: page textures, per (material, page) materials."""

    def __init__(self, writer: gltf.Writer, atlas: Atlas, placed: dict[int, tuple]):
        """placed: node index -> (its lightmap result, the `pages.Placement` of each piece of its rectangle)."""
        self.writer, self.atlas, self.placed = writer, atlas, placed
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

    def rewrite(self, doc: gltf.Document, out: dict, obj: SceneObject, prim: Primitive,
                extra: dict[str, np.ndarray]) -> list[dict]:
        """The primitives replacing primitive json `out` of `obj`: one per lightmap page its triangles lie on
        (most often one), on its lightmap vertices: every attribute (and morph target) gathered through the
        layout's vertex map, the other stages' `extra` attributes (this primitive's vertices: `_AO` when
        baked) too, plus the lightmap UVs and material (`bake.stage.Rewrite`).
        The lightmap UVs are TEXCOORD_1, unless the input has a TEXCOORD_1 of its own that the charts did
        not come from (use_existing_uvs): then the next free set, so the input's textures keep theirs.
        Triangle strips and fans become lists; degenerate triangles the import dropped stay dropped."""
        result, placements = self.placed[obj.node]
        lay = result.layout
        src_face = lay.vmap[lay.faces[:, 0]]
        faces = lay.faces[(src_face >= prim.start) & (src_face < prim.start + prim.count)]
        if not len(faces):  # every triangle degenerate: the primitive stays as it was, with its _AO
            out["attributes"].update({name: self.writer.add_accessor(a) for name, a in extra.items()})
            return [out]
        # A triangle's piece of the rectangle, from its UV centroid (charts never straddle two pieces).
        piece = np.clip((lay.uv[faces, 1].mean(axis=1) // lay.piece_height).astype(np.int64), 0, lay.pieces - 1)
        page = np.array([p.page for p in placements])[piece]
        return [self._primitive(doc, copy.deepcopy(out), obj, prim, extra, lay, faces[page == k], placements,
                                piece[page == k], int(k)) for k in np.unique(page)]

    def _primitive(self, doc: gltf.Document, out: dict, obj: SceneObject, prim: Primitive,
                   extra: dict[str, np.ndarray], lay, faces: np.ndarray, placements: list, piece: np.ndarray,
                   page: int) -> dict:
        """`out` rebuilt on the lightmap triangles `faces` (rows of the layout's faces, in pieces `piece`)
        that lie on `page`."""
        _, width, height = self.atlas.pages[page]
        add = self.writer.add_accessor
        used, local = np.unique(faces, return_inverse=True)
        src = lay.vmap[used] - prim.start
        # Each lightmap vertex in its piece's place on the page (a vertex belongs to one chart, so one piece).
        vertex_piece = np.zeros(len(lay.uv), np.int64)
        vertex_piece[faces.ravel()] = np.repeat(piece, 3)
        offset = np.array([[p.x, p.y - k * lay.piece_height] for k, p in enumerate(placements)], np.float64)

        uv_set = 1
        if "TEXCOORD_1" in out["attributes"] and not lay.from_input_uvs:
            uv_set = 1 + max(int(name[9:]) for name in out["attributes"] if name.startswith("TEXCOORD_"))
        lightmap_uv = f"TEXCOORD_{uv_set}"

        def gather(attributes: dict) -> dict:
            return {name: add(np.ascontiguousarray(gltf.accessor(doc, acc, obj.name)[src]),
                              minmax=name == "POSITION")
                    for name, acc in attributes.items() if name != lightmap_uv}

        attrs = gather(out["attributes"])
        attrs.update({name: add(a[src]) for name, a in extra.items()})
        uv = (lay.uv[used] + offset[vertex_piece[used]]) / [width, height]
        attrs[lightmap_uv] = add(uv.astype(np.float32))
        # glTF numbers TEXCOORD_n from 0 without gaps: a primitive without UVs gets the lightmap UVs twice.
        attrs.setdefault("TEXCOORD_0", attrs[lightmap_uv])
        out["attributes"] = attrs
        if "targets" in out:
            out["targets"] = [gather(t) for t in out["targets"]]
        out["indices"] = add(local.reshape(-1).astype(np.uint32), target=gltf.ELEMENT_ARRAY_BUFFER)
        out.pop("mode", None)
        out["material"] = self.material(out.get("material"), page, uv_set)
        return out
