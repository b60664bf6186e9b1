"""GPU hierarchical-Z culling (Hill 2010's runtime): occluders rendered to linear depth, the farthest-depth
pyramid built by compute shaders, every box tested in one compute dispatch, and the visual scene's object
ids for validation. Conventions and rules are `bake.visibility.hzb`'s (row 0 on top, depth = -z_view, +inf where
nothing is drawn, odd levels replicate their last row and column), so on the same depth buffer its
decisions are `bake.visibility.hzb.test_aabbs`'s, box for box (the tests check it).

Geometry is drawn relative to a centre (float32 positions far from the origin keep their precision); the
matrices are formed in float64 and rounded once."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import hzb
from ..gpu import shaders

#: Compute work-group sides (2D: 16 x 16; the box test: 64 boxes).
_TILE, _GROUP = 16, 64


@dataclass
class Timings:
    """GPU milliseconds of the last frame's passes (time-elapsed queries): occluder depth, pyramid, box
    tests (`boxes` of them), the id buffer."""

    depth: float = 0.0
    pyramid: float = 0.0
    tests: float = 0.0
    boxes: int = 0
    ids: float = 0.0

    def culling(self) -> dict[str, float]:
        """The culling passes' milliseconds by name (depth, pyramid, tests)."""
        return {"depth": self.depth, "pyramid": self.pyramid, "tests": self.tests}


def _flip_y(proj: np.ndarray) -> np.ndarray:
    """`proj` with clip y negated: framebuffer row 0 (GL's bottom) holds the image's top row."""
    out = np.array(proj, np.float64)
    out[1] = -out[1]
    return out


def _translate(centre: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = centre
    return m


def _mat(m: np.ndarray) -> bytes:
    """A row-major float64 4x4 as the float32 column-major bytes GLSL's mat4 reads."""
    return np.asarray(m, np.float64).T.astype(np.float32).tobytes()


def level_shapes(height: int, width: int) -> list[tuple[int, int]]:
    """(h, w) of each pyramid level down to 1 x 1, halving with ceil (`bake.visibility.hzb.build_pyramid`)."""
    shapes = [(height, width)]
    while shapes[-1] != (1, 1):
        h, w = shapes[-1]
        shapes.append(((h + 1) // 2, (w + 1) // 2))
    return shapes


class Mesh:
    """Triangles (world vertices (n, 3) float64, faces (m, 3)) uploaded relative to their bounds' centre,
    with a uint32 id per vertex (`ids`, default 0) for the id pass."""

    def __init__(self, ctx, vertices: np.ndarray, faces: np.ndarray, ids: np.ndarray | None = None):
        vertices = np.asarray(vertices, np.float64).reshape(-1, 3)
        self.centre = (vertices.min(axis=0) + vertices.max(axis=0)) / 2 if len(vertices) else np.zeros(3)
        self.triangles = len(faces)
        ids = np.zeros(len(vertices), np.uint32) if ids is None else np.asarray(ids, np.uint32)
        self.vbo = ctx.buffer((vertices - self.centre).astype(np.float32).tobytes() or b"\0" * 12)
        self.ids = ctx.buffer(ids.tobytes() or b"\0" * 4)
        self.ibo = ctx.buffer(np.asarray(faces, np.uint32).tobytes() or b"\0" * 12)
        self.arrays: dict = {}  # vertex arrays by program, made on first draw

    def release(self) -> None:
        for obj in (*self.arrays.values(), self.vbo, self.ids, self.ibo):
            obj.release()
        self.arrays.clear()


def objects_mesh(ctx, objects: list) -> Mesh:
    """Scene objects (world vertices, faces) as one `Mesh`, object k's vertices with id k + 1."""
    offsets = np.cumsum([0] + [len(o.vertices) for o in objects])
    return Mesh(ctx, np.concatenate([o.vertices for o in objects] or [np.zeros((0, 3))]),
                np.concatenate([o.faces + off for o, off in zip(objects, offsets)] or [np.zeros((0, 3), np.int64)]),
                np.repeat(np.arange(1, len(objects) + 1), np.diff(offsets)))


def seen(ids: np.ndarray, count: int) -> np.ndarray:
    """Which of `count` objects have a pixel in an id image (id k + 1 is object k, 0 none), bool (count,)."""
    shown = np.unique(ids)
    out = np.zeros(count, bool)
    out[shown[shown > 0].astype(np.int64) - 1] = True
    return out


class Culler:
    """The GPU HZB for one buffer size (width x height pixels, any size >= 1 x 1): `depth` renders
    occluders, `pyramid` builds the levels, `test` the boxes; `ids` renders a visual scene's object ids."""

    def __init__(self, ctx, width: int, height: int):
        if width < 1 or height < 1:
            raise ValueError(f"buffer size must be at least 1 x 1, got {width} x {height}")
        self.ctx, self.width, self.height = ctx, width, height
        self.shapes = level_shapes(height, width)
        self.offsets = np.cumsum([0] + [h * w for h, w in self.shapes])
        self.depth_tex = ctx.texture((width, height), 1, dtype="f4")
        self.id_tex = ctx.texture((width, height), 1, dtype="u4")
        self.zbuf = ctx.depth_renderbuffer((width, height))
        self.depth_fbo = ctx.framebuffer([self.depth_tex], self.zbuf)
        self.id_fbo = ctx.framebuffer([self.id_tex], self.zbuf)
        self.depth_prog = ctx.program(vertex_shader=shaders.DEPTH_VS, fragment_shader=shaders.DEPTH_FS)
        self.id_prog = ctx.program(vertex_shader=shaders.DEPTH_VS, fragment_shader=shaders.ID_FS)
        self.clear_depth = ctx.program(vertex_shader=shaders.CLEAR_VS, fragment_shader=shaders.CLEAR_DEPTH_FS)
        self.clear_id = ctx.program(vertex_shader=shaders.CLEAR_VS, fragment_shader=shaders.CLEAR_ID_FS)
        self.empty = ctx.vertex_array(self.clear_depth, [])
        self.empty_id = ctx.vertex_array(self.clear_id, [])
        self.copy = ctx.compute_shader(shaders.COPY_CS)
        self.reduce = ctx.compute_shader(shaders.REDUCE_CS)
        self.tester = ctx.compute_shader(shaders.TEST_CS)
        self.flat = ctx.buffer(reserve=int(self.offsets[-1]) * 4)
        table = np.array([[o, w, h, 0] for o, (h, w) in zip(self.offsets[:-1], self.shapes)], np.int32)
        self.levels = ctx.buffer(table.tobytes())
        self.timings = Timings()

    def _draw(self, prog, mesh: Mesh, view: np.ndarray, proj: np.ndarray) -> None:
        if not mesh.triangles:
            return
        mv = np.asarray(view, np.float64) @ _translate(mesh.centre)
        if "mv" in prog:  # the id pass has no use for depth: its compiler drops the uniform
            prog["mv"].write(_mat(mv))
        prog["mvp"].write(_mat(_flip_y(proj) @ mv))
        if prog.glo not in mesh.arrays:  # kept on the mesh: they go with it
            attrs = [(mesh.vbo, "3f", "in_pos")] + ([(mesh.ids, "u", "in_id")] if "in_id" in prog else [])
            mesh.arrays[prog.glo] = self.ctx.vertex_array(prog, attrs, index_buffer=mesh.ibo, index_element_size=4)
        mesh.arrays[prog.glo].render()

    def _pass(self, fbo, clear, prog, mesh: Mesh, view: np.ndarray, proj: np.ndarray) -> float:
        """Clear `fbo` by drawing (far depth, the clear value), then draw `mesh` with a LESS depth test, no
        face culling (both faces occlude, as with Embree). GPU milliseconds."""
        import moderngl

        ctx = self.ctx
        fbo.use()
        ctx.viewport = (0, 0, self.width, self.height)
        ctx.disable(moderngl.CULL_FACE | moderngl.BLEND)
        ctx.enable(moderngl.DEPTH_TEST)
        query = ctx.query(time=True)
        with query:
            ctx.depth_func = "1"  # always: the clear pass writes depth 1 everywhere
            clear.render(mode=moderngl.TRIANGLES, vertices=3)
            ctx.depth_func = "<"
            self._draw(prog, mesh, view, proj)
        return query.elapsed / 1e6

    def depth(self, occluders: Mesh, view: np.ndarray, proj: np.ndarray) -> None:
        """Render the occluders' linear view depth (+inf where none) for a glTF camera (view, proj:
        `bake.visibility.hzb.perspective`; its near plane clips)."""
        self.timings.depth = self._pass(self.depth_fbo, self.empty, self.depth_prog, occluders, view, proj)

    def ids(self, visual: Mesh, view: np.ndarray, proj: np.ndarray) -> np.ndarray:
        """The id (per-vertex `Mesh.ids`, 0 where nothing is drawn) seen at each pixel, (H, W) uint32."""
        self.timings.ids = self._pass(self.id_fbo, self.empty_id, self.id_prog, visual, view, proj)
        return np.frombuffer(self.id_tex.read(), np.uint32).reshape(self.height, self.width).copy()

    def read_depth(self) -> np.ndarray:
        """The depth target (H, W) float32, row 0 on top."""
        return np.frombuffer(self.depth_tex.read(), np.float32).reshape(self.height, self.width).copy()

    def upload_depth(self, depth: np.ndarray) -> None:
        """Replace the depth target by a given buffer (H, W) (a reference's, to compare decisions)."""
        depth = np.ascontiguousarray(depth, np.float32)
        if depth.shape != (self.height, self.width):
            raise ValueError(f"depth must be {self.height} x {self.width}, got {depth.shape}")
        self.depth_tex.write(depth.tobytes())

    def pyramid(self) -> None:
        """Build the farthest-depth pyramid of the depth target (one dispatch per level)."""
        import moderngl

        query = self.ctx.query(time=True)
        with query:
            self.depth_tex.bind_to_image(0, read=True, write=False)
            self.flat.bind_to_storage_buffer(1)
            self.copy["size"].value = (self.width, self.height)
            self.copy.run(math.ceil(self.width / _TILE), math.ceil(self.height / _TILE))
            for k in range(1, len(self.shapes)):
                self.ctx.memory_barrier(moderngl.SHADER_STORAGE_BARRIER_BIT)
                (sh, sw), (dh, dw) = self.shapes[k - 1], self.shapes[k]
                self.reduce["src_offset"].value = int(self.offsets[k - 1])
                self.reduce["src_size"].value = (sw, sh)
                self.reduce["dst_offset"].value = int(self.offsets[k])
                self.reduce["dst_size"].value = (dw, dh)
                self.reduce.run(math.ceil(dw / _TILE), math.ceil(dh / _TILE))
            # The tests read it as storage, `read_pyramid` through glGetBufferSubData.
            self.ctx.memory_barrier(moderngl.SHADER_STORAGE_BARRIER_BIT | moderngl.BUFFER_UPDATE_BARRIER_BIT)
        self.timings.pyramid = query.elapsed / 1e6

    def read_pyramid(self) -> list[np.ndarray]:
        """The levels as arrays, finest first (`bake.visibility.hzb.build_pyramid`'s layout)."""
        flat = np.frombuffer(self.flat.read(), np.float32)
        return [flat[o:o + h * w].reshape(h, w).copy() for o, (h, w) in zip(self.offsets, self.shapes)]

    def test(self, view: np.ndarray, proj: np.ndarray, aabbs: np.ndarray, near: float, texels: int = 4,
             margin: float = 0.0) -> np.ndarray:
        """Visible mask (N,) of world AABBs (N, 2, 3) against the pyramid: `bake.visibility.hzb.test_aabbs` in one
        dispatch (NaN bounds are visible; the caller warns)."""
        import moderngl

        if texels < 2:
            raise ValueError(f"texels must be >= 2, got {texels}")
        aabbs = np.ascontiguousarray(np.asarray(aabbs, np.float64).reshape(-1, 6))
        n = len(aabbs)
        self.timings.boxes = n
        if not n:
            self.timings.tests = 0.0
            return np.zeros(0, bool)
        view = np.asarray(view, np.float64)
        m = np.asarray(proj, np.float64) @ view
        boxes = self.ctx.buffer(aabbs.tobytes())
        out = self.ctx.buffer(reserve=4 * n)
        cs = self.tester
        for name, value in (("count", n), ("levels", len(self.shapes)), ("width", self.width),
                            ("height", self.height), ("texels", int(texels)), ("near", float(near)),
                            ("margin", float(np.float32(margin))), ("rounding", hzb.ROUNDING),
                            ("slack", hzb.PIXEL_SLACK), ("grow", 1.0 + 1e-5)):
            cs[name].value = value
        for name, row in (("vz", view[2]), ("mx", m[0]), ("my", m[1])):
            cs[name].write(np.ascontiguousarray(row, np.float64).tobytes())
        boxes.bind_to_storage_buffer(0)
        self.flat.bind_to_storage_buffer(1)
        self.levels.bind_to_storage_buffer(2)
        out.bind_to_storage_buffer(3)
        query = self.ctx.query(time=True)
        with query:
            cs.run(math.ceil(n / _GROUP))
            self.ctx.memory_barrier(moderngl.BUFFER_UPDATE_BARRIER_BIT)
        visible = np.frombuffer(out.read(), np.uint32) != 0
        self.timings.tests = query.elapsed / 1e6
        boxes.release()
        out.release()
        return visible

    def judge(self, occluders: Mesh, view: np.ndarray, proj: np.ndarray, aabbs: np.ndarray, near: float,
              margin: float) -> tuple[np.ndarray, np.ndarray]:
        """`depth`, `pyramid` and `test` of the boxes: (the GPU's visible mask, `bake.visibility.hzb.test_aabbs`' on the
        GPU's own depth buffer), which must be equal."""
        self.depth(occluders, view, proj)
        self.pyramid()
        visible = self.test(view, proj, aabbs, near, margin=margin)
        reference = hzb.test_aabbs(hzb.build_pyramid(self.read_depth()), view, proj, aabbs, near, margin=margin)
        return visible, reference

    def release(self) -> None:
        for obj in (self.depth_fbo, self.id_fbo, self.depth_tex, self.id_tex, self.zbuf, self.flat, self.levels,
                    self.depth_prog, self.id_prog, self.clear_depth, self.clear_id, self.copy, self.reduce,
                    self.tester):
            obj.release()
