"""The depth-peel backend: receivers along shared directions answered by orthographic renders (OpenGL).

Hill 2010 baked the game's AO with "a mini-renderer... essentially accumulating shadow maps, with depth
peeling to support falloff/cutoff" (after Everitt 2001, "Interactive Order-Independent Transparency", and
Hachisuka 2005, GPU Gems 2 ch. 38). For each direction w the occluders are rendered with an orthographic
projection looking along +w into linear depth d = x . w (R32F, with the triangle index beside it); each
further layer keeps, per pixel, the nearest surface strictly behind the previous layer (`discard` of
d <= previous). A receiver p takes the first layer at its pixel deeper than d(p) + bias: that surface is
the first one its ray along w meets, at t = layer - d(p). Peeling stops when every receiver of the tile
is resolved (its hit found, or the pixel has no further layer), and the depth range is clipped to
[min d(p), max d(p) + bias + limit] so layers behind every receiver or beyond the cutoff are never drawn.
Both faces count (no culling), as with Embree.

Bias (derived): a receiver's own surface, a plane through p tilted by theta from w, is sampled at the pixel
centre, up to h / sqrt 2 from p's projection (h the pixel side), where its depth differs from d(p) by up to
(h / sqrt 2) tan(theta). So bias = eps0 + (h / sqrt 2) tan(theta), eps0 = the ray backend's origin offset
(256 ULPs of the scene's largest coordinate, `rays.offset_step`) for float32 depths; a receiver with no
surface (a field node) takes eps0. Occluders nearer than the bias are missed: that, and coverage judged at
the pixel centre (wrong for rays passing within h / sqrt 2 of a silhouette), are the discretisation error,
O(h). Depth precision: depths are taken in the scene's frame (`rays.RayScene`: triangles rebased to their
bounding-box centre before float32 rounding), so a level 1e5 from the origin peels as one at the origin.
A window wider than the largest texture side is cut into tiles on one pixel grid, each rendered on its own:
the answers are those of one big render.
"""
from __future__ import annotations

import math
import threading
import weakref

import numpy as np

from .files import BakeError

#: Pixels of one render's side at most (tiles beyond it); GL_MAX_TEXTURE_SIZE caps it further.
MAX_SIDE = 4096
#: Pixel side by default when the cutoff D is finite: h = D / 16 (the issue's resolution rule).
PIXELS_PER_D = 16
#: Pixels across the receivers' extent by default when D is infinite.
DEFAULT_PIXELS = 1024
#: The clear value of a layer: no surface at this pixel.
_EMPTY = np.float32(3.0e38)
#: Triangle indices are stored as float32: exact below 2^24.
MAX_TRIANGLES = 1 << 24

_VERTEX = """
#version 430
in vec3 in_pos;
uniform vec3 axis_u, axis_v, axis_w;
uniform vec2 lo, extent, depth;
out float v_depth;
void main() {
    vec3 p = in_pos;
    v_depth = dot(p, axis_w);
    gl_Position = vec4(2.0 * (dot(p, axis_u) - lo.x) / extent.x - 1.0, 2.0 * (dot(p, axis_v) - lo.y) / extent.y - 1.0,
                       2.0 * (v_depth - depth.x) / (depth.y - depth.x) - 1.0, 1.0);
}
"""

_FRAGMENT = """
#version 430
in float v_depth;
uniform sampler2D previous;
uniform vec2 depth;
layout(location = 0) out float out_depth;
layout(location = 1) out float out_prim;
void main() {
    if (v_depth <= texelFetch(previous, ivec2(gl_FragCoord.xy), 0).r) discard;
    out_depth = v_depth;
    out_prim = float(gl_PrimitiveID);
    // The depth test orders fragments by the same value the next layer's discard compares.
    gl_FragDepth = clamp((v_depth - depth.x) / (depth.y - depth.x), 0.0, 1.0);
}
"""


def pixel_size(extent: float, limit: float, resolution: int | None) -> float:
    """The pixel side h (world units) for receivers spanning `extent`: extent / resolution when set, else
    D / PIXELS_PER_D for a finite cutoff D = `limit` (h <= D / 16), else extent / DEFAULT_PIXELS."""
    extent = max(float(extent), 1e-6)
    if resolution is not None:
        return extent / resolution
    if math.isfinite(limit) and limit > 0:
        return min(limit / PIXELS_PER_D, extent / 2)
    return extent / DEFAULT_PIXELS


def bias(h: float, eps0: float, normals: np.ndarray | None, w: np.ndarray) -> np.ndarray | float:
    """Depth bias per receiver along w: eps0 + (h / sqrt 2) tan(theta), theta between w and the receiver's
    unit normal (module docstring); eps0 alone without normals. tan is capped at 1e3 (a grazing direction,
    whose cosine weight is then below 1e-3)."""
    if normals is None:
        return eps0
    c = np.clip(np.abs(normals @ w), 1e-3, 1.0)
    return eps0 + h / math.sqrt(2.0) * np.sqrt(1.0 - c * c) / c


def frame(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Image axes (u, v) perpendicular to the unit direction w (float64), u x v = w."""
    a = np.array([1.0, 0.0, 0.0]) if abs(w[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(a, w)
    u /= np.linalg.norm(u)
    return u, np.cross(w, u)


_GL: dict = {}
#: One GL context per process (EGL contexts are current per thread): peel renders run one at a time.
_LOCK = threading.RLock()


def _context():
    """The process's peel context and its layer targets by size (made on first use, under _LOCK)."""
    if "ctx" not in _GL:
        from .preview import gl

        ctx = gl.context()
        _GL.update(ctx=ctx, program=ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT), targets={})
    return _GL["ctx"]


def _targets(width: int, height: int):
    """Two ping-pong layers (depth R32F, triangle R32F, depth buffer) and the first layer's floor (-inf):
    the last size's kept (a bake's renders mostly share one)."""
    ctx, targets = _GL["ctx"], _GL["targets"]
    if (width, height) not in targets:
        for old in targets.values():
            for obj in old:
                obj.release()
        targets.clear()
        made = []
        for _ in range(2):
            d, p = ctx.texture((width, height), 1, dtype="f4"), ctx.texture((width, height), 1, dtype="f4")
            rb = ctx.depth_renderbuffer((width, height))
            made += [d, p, rb, ctx.framebuffer([d, p], rb)]
        made.append(ctx.texture((width, height), 1, np.full(width * height, -_EMPTY, np.float32).tobytes(),
                                dtype="f4"))
        for tex in made[0], made[1], made[4], made[5], made[8]:
            tex.filter = (ctx.NEAREST, ctx.NEAREST)
        targets[(width, height)] = made
    made = targets[(width, height)]
    return [(made[0], made[1], made[3]), (made[4], made[5], made[7])], made[8]


class Engine:
    """Depth-peel answers for one scene's triangles (vertices (n, 3) float32, faces (m, 3) int32, the scene's
    frame), on the process's OpenGL 4.3 context (`bake.preview.gl.context`: a GPU's EGL device, else Mesa
    llvmpipe). `resolution`: pixels across the receivers' extent per direction (None: `pixel_size`);
    `max_side`: largest render side (tiles beyond). `layers` and `renders` count what was drawn."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, resolution: int | None = None,
                 max_side: int = MAX_SIDE):
        if len(faces) >= MAX_TRIANGLES:
            raise BakeError(f"peel backend: {len(faces)} triangles, at most {MAX_TRIANGLES - 1} "
                            f"(triangle indices are stored as float32)")
        self.resolution = resolution
        self.vertices = np.ascontiguousarray(vertices, np.float32)
        self.eps0 = _offset_step(float(np.abs(self.vertices).max(initial=0.0)))
        self.vao = None
        with _LOCK:
            ctx = _context()
            self.max_side = int(min(max_side, ctx.info["GL_MAX_TEXTURE_SIZE"]))
            if len(faces):
                with ctx:
                    vbo = ctx.buffer(self.vertices.tobytes())
                    ibo = ctx.buffer(np.ascontiguousarray(faces, np.int32).tobytes())
                    self.vao = ctx.vertex_array(_GL["program"], [(vbo, "3f", "in_pos")], index_buffer=ibo,
                                                index_element_size=4)
                weakref.finalize(self, _free, vbo, ibo, self.vao)
        self.layers = 0
        self.renders = 0

    def intersect_along(self, points: np.ndarray, dirs: np.ndarray, limit: float,
                        normals: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """First hit of each point (n, 3) along each shared direction (k, 3): (t (n, k) float32, triangle
        (n, k) int32; t = min(limit, MISS) and -1 where none is within `limit`). normals: the receivers' unit
        normals, for the bias; with them, directions below a receiver's horizon (n . w <= 0) are not
        resolved for it (a miss: its cosine weight is 0). None: points off any surface."""
        from .rays import MISS

        points = np.asarray(points, np.float64)
        n, k = len(points), len(dirs)
        t = np.full((n, k), min(float(limit), float(MISS)), np.float32)
        prim = np.full((n, k), -1, np.int32)
        if not n or self.vao is None:
            return t, prim
        eps0 = max(self.eps0, _offset_step(float(np.abs(points).max())))
        with _LOCK, _GL["ctx"]:
            for j, w in enumerate(np.asarray(dirs, np.float64)):
                w = w / np.linalg.norm(w)
                need = np.arange(n) if normals is None else np.flatnonzero(normals @ w > 0)
                if len(need):
                    t[need, j], prim[need, j] = self._direction(
                        points[need], w, limit, None if normals is None else normals[need], eps0)
        return t, prim

    def _direction(self, points: np.ndarray, w: np.ndarray, limit: float, normals: np.ndarray | None,
                   eps0: float) -> tuple[np.ndarray, np.ndarray]:
        """One direction: tiles of one pixel grid over the receivers' window, each peeled."""
        from .rays import MISS

        u, v = frame(w)
        a, b, d = points @ u, points @ v, points @ w
        extent = max(a.max() - a.min(), b.max() - b.min())
        h = pixel_size(extent, limit, self.resolution)
        bias_p = np.broadcast_to(bias(h, eps0, normals, w), (len(points),))
        # The pixel grid: origin half a pixel below the lowest receiver, so none sits on a pixel edge there.
        ix = np.floor((a - a.min()) / h + 0.5).astype(np.int64)
        iy = np.floor((b - b.min()) / h + 0.5).astype(np.int64)
        lo = np.array([a.min() - 0.5 * h, b.min() - 0.5 * h])
        side = self.max_side
        tiles = (ix // side) * (int(iy.max()) // side + 1) + iy // side
        # Depths are clipped to the scene's own range: a finite far plane keeps the depth test's precision.
        scene_d = self.vertices @ w.astype(np.float32)
        cap = min(float(limit), float(MISS))
        t = np.full(len(points), cap, np.float32)
        prim = np.full(len(points), -1, np.int32)
        order = np.argsort(tiles, kind="stable")
        for idx in np.split(order, np.flatnonzero(np.diff(tiles[order])) + 1):
            tx, ty = int(ix[idx[0]] // side), int(iy[idx[0]] // side)
            px, py = ix[idx] - tx * side, iy[idx] - ty * side
            origin = lo + np.array([tx * side, ty * side]) * h
            near = max(float(d[idx].min()) - eps0, float(scene_d.min()) - eps0)
            far = min(float(d[idx].max() + bias_p[idx].max()) + cap, float(scene_d.max()) + eps0)
            if far <= near:  # every surface is behind every receiver: nothing to peel
                continue
            t[idx], prim[idx] = self._peel(u, v, w, origin, h, (int(px.max()) + 1, int(py.max()) + 1),
                                           (near, far), px, py, d[idx], bias_p[idx], cap)
        return t, prim

    def _peel(self, u, v, w, origin, h, size, depth_range, px, py, depth, bias_p, cap):
        """Peel one tile until its receivers are resolved: (t, triangle) per receiver."""
        ctx, prog = _GL["ctx"], _GL["program"]
        width, height = size
        layers, floor = _targets(width, height)
        for name, value in (("axis_u", u), ("axis_v", v), ("axis_w", w)):
            prog[name].value = tuple(float(x) for x in value)
        prog["lo"].value = (float(origin[0]), float(origin[1]))
        prog["extent"].value = (float(width * h), float(height * h))
        prog["depth"].value = tuple(float(x) for x in depth_range)
        prog["previous"].value = 0
        t = np.full(len(px), cap, np.float32)
        prim = np.full(len(px), -1, np.int32)
        open_ = np.arange(len(px))
        previous = floor
        ctx.enable(ctx.DEPTH_TEST)
        ctx.disable(ctx.CULL_FACE)
        self.renders += 1
        drawn = 0
        while len(open_):
            dtex, ptex, fbo = layers[drawn % 2]
            fbo.use()
            fbo.viewport = (0, 0, width, height)
            fbo.clear(float(_EMPTY), 0.0, 0.0, 0.0, depth=1.0)
            previous.use(0)
            self.vao.render()
            drawn += 1
            layer = np.frombuffer(dtex.read(), np.float32).reshape(height, width)
            at = layer[py[open_], px[open_]]
            empty = at >= _EMPTY / 2
            found = (at > depth[open_] + bias_p[open_]) & ~empty
            if found.any():
                tri = np.frombuffer(ptex.read(), np.float32).reshape(height, width)
                hit = open_[found]
                dist = (at[found] - depth[hit]).astype(np.float32)
                within = dist < cap
                t[hit[within]] = dist[within]
                prim[hit[within]] = tri[py[hit[within]], px[hit[within]]].astype(np.int32)
            open_ = open_[~(found | empty)]
            previous = dtex
        self.layers += drawn
        return t, prim


def _free(*objects) -> None:
    """Release an engine's GL buffers (its context is the process's)."""
    if "ctx" in _GL:
        with _LOCK, _GL["ctx"]:
            for obj in objects:
                obj.release()


def _offset_step(magnitude: float) -> float:
    from .rays import offset_step

    return float(offset_step(np.array([magnitude]))[0])
