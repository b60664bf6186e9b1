"""The AO composite of the previewer (Hill 2010's runtime): the level drawn into a G-buffer (position,
normal, baked AO, object id), AO fields splatted as box proxies with the product blend at full or quarter
resolution, upsampled edge-aware, evaluated per pixel with its normal (AO = a + (2/sqrt 3) rgb.n) and
multiplied with the baked AO. The field term must equal `bake.fields.ao(..., product="fixed")` at the
G-buffer's own points and normals (`tests/test_preview_composite.py`)."""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..formats import gltf, images
from ..fields import field as field_mod
from ..scene import load_level
from ..fields import bricks
from . import shaders
from ..visibility.culling import _flip_y, _mat, _translate

#: Largest radii beyond which a character's ellipsoid is not splatted: there it occludes at most a + |b| of
#: the 2-band table at x = 1/144 (measured: 0.0052 with the zh table, 0.0069 with the fit).
ELLIPSOID_REACH = 12.0
#: Depth scale (world units) of the upsample's depth agreement: samples this far from the pixel's point
#: weigh e^-1 as much.
DEPTH_SIGMA = 0.1


@dataclass
class Splat:
    """One field instance to splat: its values (nz, ny, nx, 4), object-space box, object -> world
    transform now, and the id (+1) of the object it belongs to (its own pixels are never darkened)."""

    field: field_mod.Field
    transform: np.ndarray
    own: int


@dataclass
class Part:
    """What the G-buffer draws of one object: vertices (world), normals, faces, its baked AO per vertex
    (`_AO`, 1 where none), and per lightmapped primitive (face range start, count, lightmap UVs of the
    object's vertices (n, 2) or None, page index)."""

    obj: object
    ao: np.ndarray
    uv: np.ndarray
    maps: list


@dataclass
class Character:
    """One character's ellipsoids (world, the level's pose), its 2-band table (N, 2), mapping, and the id
    (+1) of its object (never darkened by its own ellipsoids: the character_ao stage's self AO is apart)."""

    ellipsoids: list
    table: np.ndarray
    mapping: str
    own: int


def characters(out: Path, ids: dict[str, int]) -> list[Character]:
    """The characters of OUT/characters (`bake.characters.stage.load`)."""
    from ..characters import stage as character_stage

    folder = Path(out) / "characters"
    found = []
    for meta in sorted(folder.glob("*.json")) if folder.is_dir() else []:
        ells, tab, mapping = character_stage.load(meta)
        found.append(Character(ells, tab, mapping, ids.get(json.loads(meta.read_text())["object"], 0)))
    return found


def level_scene(out: Path) -> tuple[list[Part], list[Splat], dict[int, np.ndarray]]:
    """The baked level's objects (`bake.scene.load_level` of OUT/level.glb: world space, skins posed) with
    their `_AO` and lightmap primitives, the splats of OUT/fields (object id = index + 1 in that list),
    and the lightmap pages (OUT/lightmaps/page_<k>.exr, Y) by index."""
    out = Path(out)
    level = load_level(out / "level.glb")
    doc = gltf.read(out / "level.glb")
    pages: dict[int, np.ndarray] = {}
    parts = []
    for obj in level.objects:
        ao, uv, maps = np.ones(len(obj.vertices)), np.zeros((len(obj.vertices), 2)), []
        face_start = 0
        for p in obj.primitives:
            prim = doc.json["meshes"][p.mesh]["primitives"][p.primitive]
            attrs = prim["attributes"]
            if "_AO" in attrs:
                ao[p.start:p.start + p.count] = gltf.accessor(doc, attrs["_AO"])
            faces_here = int(np.count_nonzero((obj.faces >= p.start) & (obj.faces < p.start + p.count)) // 3)
            tex = doc.json.get("materials", [{}])[prim["material"]].get("occlusionTexture") \
                if "material" in prim else None
            if tex is not None and f"TEXCOORD_{tex.get('texCoord', 0)}" in attrs:
                name = doc.json["images"][doc.json["textures"][tex["index"]]["source"]].get("name", "")
                if name.startswith("lightmap_page_"):
                    k = int(name.rsplit("_", 1)[1])
                    if k not in pages:
                        pages[k] = images.read_exr(out / "lightmaps" / f"page_{k}.exr")[0]["Y"].astype(np.float32)
                    uv[p.start:p.start + p.count] = gltf.accessor(doc, attrs[f"TEXCOORD_{tex.get('texCoord', 0)}"])
                    maps.append((face_start, faces_here, k))
            face_start += faces_here
        parts.append(Part(obj, ao, uv, maps))
    ids = {part.obj.name: k + 1 for k, part in enumerate(parts)}
    splats = []
    for meta in sorted((out / "fields").glob("*.json")) if (out / "fields").is_dir() else []:
        f = field_mod.load(meta)
        splats.append(Splat(f, f.transform, ids.get(f.name, 0)))
    return parts, splats, pages


def level_volume(out: Path) -> bricks.Volume | None:
    """The level volume of OUT/volume (`bake.fields.bricks.load`), or None when the bake has none."""
    meta = Path(out) / "volume" / "level_volume.json"
    return bricks.load(meta) if meta.is_file() else None


#: Which of (lo, hi) each of a box's corners k = 0..7 takes per axis: x = k & 1, y = k >> 1 & 1, z = k >> 2.
_CORNER_BITS = np.array([[k & 1, k >> 1 & 1, k >> 2] for k in range(8)], bool)


def box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The 8 corners (..., 8, 3) of boxes with min and max corners lo, hi (..., 3), in `_CORNER_BITS` order."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    return np.where(_CORNER_BITS, hi[..., None, :], lo[..., None, :])


#: A box's 12 triangles over its corners k (`box_corners`).
_BOX = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                 [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])


class Compositor:
    """G-buffer, splat and compose passes for one buffer size (width x height, >= 1 x 1); `scale` 1 splats
    at full resolution, 2 at quarter (half each way)."""

    def __init__(self, ctx, width: int, height: int, scale: int = 2):
        if width < 1 or height < 1 or scale not in (1, 2):
            raise ValueError(f"need a size of at least 1 x 1 and scale 1 or 2, got {width} x {height}, {scale}")
        self.ctx, self.width, self.height, self.scale = ctx, width, height, scale
        self.pos = ctx.texture((width, height), 4, dtype="f4")
        self.normal = ctx.texture((width, height), 4, dtype="f4")
        self.ids = ctx.texture((width, height), 1, dtype="u4")
        self.zbuf = ctx.depth_renderbuffer((width, height))
        self.gbuffer = ctx.framebuffer([self.pos, self.normal, self.ids], self.zbuf)
        lw, lh = -(-width // scale), -(-height // scale)
        self.product = ctx.texture((lw, lh), 4, dtype="f4")
        self.product_fbo = ctx.framebuffer([self.product])
        self.result = ctx.texture((width, height), 4, dtype="f4")
        self.result_fbo = ctx.framebuffer([self.result])
        self.gprog = ctx.program(vertex_shader=shaders.GBUFFER_VS, fragment_shader=shaders.GBUFFER_FS)
        self.splat = ctx.program(vertex_shader=shaders.SPLAT_VS, fragment_shader=shaders.SPLAT_FS)
        self.compose = ctx.program(vertex_shader=shaders.COMPOSE_VS, fragment_shader=shaders.COMPOSE_FS)
        self.ellipsoid = ctx.program(vertex_shader=shaders.SPLAT_VS, fragment_shader=shaders.ELLIPSOID_FS)
        self.volume_prog = ctx.program(vertex_shader=shaders.SPLAT_VS,
                                       fragment_shader=shaders.VOLUME_FS % bricks.BRICK)
        self._volume = None
        self._ellipsoids: list = []
        self.fullscreen = ctx.vertex_array(self.compose, [])
        self._level = None
        self._boxes: list = []

    def load(self, parts: list[Part], splats: list[Splat], pages: dict[int, np.ndarray] | None = None,
             volume: bricks.Volume | None = None) -> None:
        """Upload the level (`level_scene`'s parts and lightmap pages), the field splats and the level volume
        (read by every object but the ones it names structural)."""
        objs = [p.obj for p in parts]
        verts = np.concatenate([o.vertices for o in objs]) if objs else np.zeros((0, 3))
        self.centre = (verts.min(axis=0) + verts.max(axis=0)) / 2 if len(verts) else np.zeros(3)
        starts = np.cumsum([0] + [len(o.vertices) for o in objs])
        data = np.zeros(len(verts), [("p", "f4", 3), ("n", "f4", 3), ("ao", "f4"), ("uv", "f4", 2), ("id", "u4")])
        data["p"] = verts - self.centre
        if objs:
            data["n"] = np.concatenate([o.normals for o in objs])
            data["ao"] = np.concatenate([p.ao for p in parts])
            data["uv"] = np.concatenate([p.uv for p in parts])
        data["id"] = np.repeat(np.arange(1, len(objs) + 1), np.diff(starts))
        faces = np.concatenate([o.faces + s for o, s in zip(objs, starts)]) if objs else np.zeros((0, 3))
        self.triangles = len(faces)
        # Draw ranges (first face, faces, page or None, object): the lightmapped primitives apart.
        face_starts = np.cumsum([0] + [len(o.faces) for o in objs])
        self.ranges = []
        for k, (part, f0) in enumerate(zip(parts, face_starts)):
            done = 0
            for start, count, page in sorted(part.maps):
                if start > done:
                    self.ranges.append((f0 + done, start - done, None, k))
                self.ranges.append((f0 + start, count, page, k))
                done = start + count
            if done < len(part.obj.faces):
                self.ranges.append((f0 + done, len(part.obj.faces) - done, None, k))
        self.pages = {}
        for k, image in (pages or {}).items():
            tex = self.ctx.texture(image.shape[::-1], 1, np.ascontiguousarray(image, np.float32).tobytes(), dtype="f4")
            tex.repeat_x = tex.repeat_y = False
            self.pages[k] = tex
        self.blank = self.ctx.texture((1, 1), 1, np.ones(1, np.float32).tobytes(), dtype="f4")
        self.vbo = self.ctx.buffer(data.tobytes() or b"\0" * 40)
        self.ibo = self.ctx.buffer(np.asarray(faces, np.uint32).tobytes() or b"\0" * 12)
        self._level = self.ctx.vertex_array(self.gprog, [(self.vbo, "3f 3f 1f 2f 1u", "in_pos", "in_normal", "in_ao",
                                                           "in_uv", "in_id")], index_buffer=self.ibo,
                                            index_element_size=4)
        self._boxes = [self._box(s) for s in splats]
        self._volume = self._volume_objects(volume, [p.obj.name for p in parts]) if volume is not None else None

    def _volume_objects(self, vol: bricks.Volume, names: list[str]):
        """The level volume's GL objects: its lattice box, the bricks' nodes and their validity as 3D textures
        (bricks x fastest, about a cube of them), the brick grid's lookup (index + 1), which object ids read
        it."""
        lay = vol.layout
        top = lay.lo + np.array(lay.dims) * bricks.BRICK * lay.spacing
        vbo = self.ctx.buffer((box_corners(lay.lo, top)[_BOX.ravel()] - self.centre).astype(np.float32).tobytes())
        vao = self.ctx.vertex_array(self.volume_prog, [(vbo, "3f", "in_pos")])
        count, n = max(1, len(lay.ids)), bricks.NODES
        side = math.ceil(count ** (1 / 3))
        per_axis = (side, side, math.ceil(count / side ** 2))
        blocks = np.tile(bricks.FILL, (math.prod(per_axis), n, n, n, 1))
        blocks[:len(lay.ids)] = np.concatenate([vol.values, vol.valid[..., None]], axis=-1)
        # Bricks x fastest, each a NODES^3 block: texel (X, Y, Z) of the atlas, Z slowest.
        nodes = blocks.reshape(per_axis[2], per_axis[1], per_axis[0], n, n, n, 5).transpose(0, 3, 1, 4, 2, 5, 6)
        size = tuple(a * n for a in per_axis)
        tex = self.ctx.texture3d(size, 4, np.ascontiguousarray(nodes[..., :4], np.float32).tobytes(), dtype="f4")
        valid = self.ctx.texture3d(size, 1, np.ascontiguousarray(nodes[..., 4], np.float32).tobytes(), dtype="f4")
        lookup = self.ctx.texture3d(lay.dims, 1, (vol.lookup + 1).astype(np.uint32).tobytes(), dtype="u4")
        reads = np.zeros(((len(names) + 1) // 4096 + 1) * 4096, np.uint32)
        structural = set(vol.structural)
        reads[1:len(names) + 1] = [name not in structural for name in names]
        reads_tex = self.ctx.texture((4096, len(reads) // 4096), 1, reads.tobytes(), dtype="u4")
        return vao, vbo, tex, lookup, reads_tex, valid, lay, per_axis

    def load_characters(self, chars: list[Character]) -> None:
        """Upload the characters' ellipsoids (after `load`): each a box proxy of its bounds grown by
        ELLIPSOID_REACH of its largest radius."""
        from ..characters.occlusion import _PSI, _PSI_W

        prog = self.ellipsoid
        prog["psi_c2"].write(np.cos(_PSI).astype(np.float32) ** 2)
        prog["psi_s2"].write(np.sin(_PSI).astype(np.float32) ** 2)
        prog["psi_w"].write(_PSI_W.astype(np.float32))
        self._ellipsoids = []
        for ch in chars:
            if len(ch.table) > 256:
                raise ValueError(f"character table of {len(ch.table)} texels: the previewer reads at most 256")
            for e in ch.ellipsoids:
                big = float(e.radii.max())
                half = np.abs(e.rotation) @ e.radii + ELLIPSOID_REACH * big
                lo, hi = e.centre - half - self.centre, e.centre + half - self.centre
                vbo = self.ctx.buffer(box_corners(lo, hi)[_BOX.ravel()].astype(np.float32).tobytes())
                vao = self.ctx.vertex_array(prog, [(vbo, "3f", "in_pos")])
                self._ellipsoids.append((vao, vbo, e, big, ch))

    def _box(self, s: Splat):
        """A splat's GL objects: its box's 12 triangles (world, relative to the centre), nodes texture, and
        uniforms (the pixel's point -> grid coordinates, the object's rotation)."""
        f, m = s.field, np.asarray(s.transform, np.float64)
        world = box_corners(f.lo, f.hi) @ m[:3, :3].T + m[:3, 3] - self.centre
        tri = _BOX
        if np.linalg.det(m[:3, :3]) < 0:  # a mirrored object turns the winding: its back faces stay back
            tri = tri[:, ::-1]
        vbo = self.ctx.buffer(world[tri.ravel()].astype(np.float32).tobytes())
        vao = self.ctx.vertex_array(self.splat, [(vbo, "3f", "in_pos")])
        nx, ny, nz = f.dims
        tex = self.ctx.texture3d((nx, ny, nz), 4, np.ascontiguousarray(f.values, np.float32).tobytes(), dtype="f4")
        top = np.array(f.dims, np.float64) - 1
        # grid = ((M^-1 (p + centre)) - lo) / (hi - lo) * top, as one affine map of the G-buffer's point.
        inv = np.linalg.inv(m)
        scale = top / (f.hi - f.lo)
        g = np.eye(4)
        g[:3, :3] = scale[:, None] * inv[:3, :3]
        g[:3, 3] = scale * (inv[:3, :3] @ self.centre + inv[:3, 3] - f.lo)
        return vao, vbo, tex, g, field_mod.rotation(m[:3, :3]), s.own

    def render(self, view: np.ndarray, proj: np.ndarray) -> dict[str, np.ndarray]:
        """One frame from a glTF camera: images (H, W) row 0 on top: `ao` (composite), `field` (the
        field term), `baked`, `position` (world, (H, W, 3), NaN where nothing), `normal`, `id` (0: none)."""
        self.draw(view, proj)
        return self.read()

    def draw(self, view: np.ndarray, proj: np.ndarray, fields: bool = True, characters: bool = True,
             drawn: np.ndarray | None = None, volume: bool = True) -> None:
        """The passes of one frame into `result` (R composite AO, G field term, B baked, A coverage), on
        the GPU: without `fields` no field is splatted, without `characters` no ellipsoid, without `volume`
        no level volume; `drawn` (bool per object, default all) leaves the others out of the G-buffer, as a
        runtime leaves out culled objects."""
        import moderngl

        ctx = self.ctx
        mv = np.asarray(view, np.float64) @ _translate(self.centre)
        mvp = _mat(_flip_y(proj) @ mv)
        ctx.disable(moderngl.BLEND | moderngl.CULL_FACE)
        self.gbuffer.use()
        ctx.viewport = (0, 0, self.width, self.height)
        self.gbuffer.clear(depth=1.0)
        self.ids.write(np.zeros(self.width * self.height, np.uint32).tobytes())  # integer target: no glClear
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.depth_func = "<"
        if self.triangles:
            self.gprog["mvp"].write(mvp)
            for first, count, page, k in self.ranges:
                if drawn is not None and not drawn[k]:
                    continue
                self.gprog["lightmapped"].value = page is not None
                (self.blank if page is None else self.pages[page]).use(0)
                self._level.render(vertices=3 * count, first=3 * first)
        ctx.disable(moderngl.DEPTH_TEST)
        self.product_fbo.use()
        ctx.viewport = (0, 0, self.product.width, self.product.height)
        self.product_fbo.clear(0.0, 0.0, 0.0, 1.0)
        ctx.enable(moderngl.BLEND | moderngl.CULL_FACE)
        ctx.cull_face = "front"  # back faces only: each pixel of the box once, the camera inside it too
        ctx.blend_func = moderngl.DST_ALPHA, moderngl.SRC_ALPHA, moderngl.DST_ALPHA, moderngl.ZERO
        self.pos.use(0)
        self.ids.use(1)
        self.splat["mvp"].write(mvp)
        self.splat["scale"].value = self.scale
        for vao, _, tex, g, turn, own in self._boxes if fields else ():
            tex.use(2)
            self.splat["to_grid"].write(g.T.astype(np.float32).tobytes())
            self.splat["turn"].write(np.asarray(turn, np.float64).T.astype(np.float32).tobytes())
            self.splat["dims"].value = tuple(int(d) for d in tex.size)
            self.splat["own"].value = own
            vao.render()
        if self._volume is not None and volume:
            vao, _, tex, lookup, reads, valid, lay, per_axis = self._volume
            tex.use(2)
            lookup.use(3)
            reads.use(4)
            valid.use(5)
            prog = self.volume_prog
            prog["mvp"].write(mvp)
            prog["scale"].value = self.scale
            prog["origin"].value = tuple(float(v) for v in lay.lo - self.centre)
            prog["spacing"].value = lay.spacing
            prog["brick_dims"].value = tuple(int(d) for d in lay.dims)
            prog["per_axis"].value = per_axis
            vao.render()
        prog = self.ellipsoid
        if self._ellipsoids and characters:
            prog["mvp"].write(mvp)
            prog["scale_px"].value = self.scale
        for vao, _, e, big, ch in self._ellipsoids if characters else ():
            prog["centre"].value = tuple(float(v) for v in e.centre - self.centre)
            prog["rotation"].write(np.asarray(e.rotation, np.float64).T.astype(np.float32).tobytes())
            prog["radii"].value = tuple(float(r) for r in e.radii)
            prog["scale"].value = big
            quadric = (e.rotation * (e.radii / big) ** 2) @ e.rotation.T
            prog["quadric"].write(quadric.T.astype(np.float32).tobytes())
            prog["mapping"].value = 0 if ch.mapping == "unit_sphere" else 1
            prog["own"].value = ch.own
            prog["table_size"].value = len(ch.table)
            table = np.zeros((256, 2), np.float32)
            table[:len(ch.table)] = ch.table
            prog["table"].write(table.tobytes())
            vao.render()
        ctx.disable(moderngl.BLEND | moderngl.CULL_FACE)
        self.result_fbo.use()
        ctx.viewport = (0, 0, self.width, self.height)
        self.pos.use(0)
        self.normal.use(1)
        self.ids.use(2)
        self.product.use(3)
        self.compose["scale"].value = self.scale
        self.compose["depth_sigma"].value = DEPTH_SIGMA
        self.fullscreen.render(moderngl.TRIANGLES, vertices=3)

    def read(self) -> dict[str, np.ndarray]:
        """The last `draw`'s images, as `render` returns them."""
        res = np.frombuffer(self.result.read(), np.float32).reshape(self.height, self.width, 4)
        pos = np.frombuffer(self.pos.read(), np.float32).reshape(self.height, self.width, 4)
        nrm = np.frombuffer(self.normal.read(), np.float32).reshape(self.height, self.width, 4)
        ids = np.frombuffer(self.ids.read(), np.uint32).reshape(self.height, self.width)
        world = np.where((ids > 0)[..., None], pos[..., :3].astype(np.float64) + self.centre, np.nan)
        return {"ao": res[..., 0].copy(), "field": res[..., 1].copy(), "baked": res[..., 2].copy(),
                "position": world, "normal": nrm[..., :3].copy(), "id": ids.copy()}
