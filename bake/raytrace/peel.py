"""The depth-peel backend: receivers along shared directions answered by orthographic renders (OpenGL).

Hill 2010 baked the game's AO with "a mini-renderer... essentially accumulating shadow maps, with depth
peeling to support falloff/cutoff" (after Everitt 2001, "Interactive Order-Independent Transparency", and
Hachisuka 2005, GPU Gems 2 ch. 38). For each direction w the occluders are rendered with an orthographic
projection looking along +w into linear depth d = x . w (R32F, with the triangle index beside it); each
further layer keeps, per pixel, the nearest surface strictly behind the previous layer (`discard` of
d <= previous). A receiver p takes the first layer at its pixel that lies ahead of it (below): that
surface is the first one its ray along w meets. Peeling stops when every receiver of the tile is resolved
(its hit found, or the pixel has no further layer), and the depth range is clipped to [min d(p) - bias,
max d(p) + bias + limit] so layers behind every receiver or beyond the cutoff are never drawn.
Both faces count (no culling), as with Embree.

Depths (derived): a layer's depth is sampled at the pixel centre, up to delta = h / sqrt 2 from p's
projection (h the pixel side), so a surface tilted by phi from w reads up to delta tan(phi) off its depth on
p's ray. So each layer is judged on the plane of the triangle seen at that pixel (its index is in the
layer): the distance along p's own ray to that plane, exact for it. p is the ray backend's origin, offset
off its surface along the normal (`rays.offset_origins`), so its own surface lies behind it (distance
<= -eps0, eps0 the offset: 256 ULPs of the scene's largest coordinate, `rays.offset_step`) and needs no
slope bias. A surface through p (a column's base vertex on the floor: distance 0 to float rounding)
occludes the directions entering its front (below the floor), not those leaving it, and only where p's
own ray lies inside that triangle (exactly, not at the pixel centre: a box's corner receiver lies just
off the neighbouring face). Embree differs there: from an origin on another surface it reports t = 0
hits in every direction crossing it, leaving ones included (Cycles too), so at contact receivers the
ray backend is darker than the peel (`benchmarks/peel_vs_embree.py` counts those pairs apart). A surface
ahead (distance > eps0 / 16) occludes whichever face is seen. (A slope-scaled bias, eps0 + delta tan(theta), hid every
nearby occluder in the concave corners of a level: the market's vertex AO differed from Embree's by 0.09
on average at 256 pixels; the bias is kept only to place the near clip plane, with 64 delta of margin.)
Coverage is judged at the pixel centre: a ray passing within delta of a silhouette may take the wrong
answer, the discretisation error, O(h). Depth precision: depths are taken in the scene's frame (`rays.RayScene`: triangles rebased to their
bounding-box centre before float32 rounding), so a level 1e5 from the origin peels as one at the origin.
A window wider than the largest texture side is cut into tiles on one pixel grid, each rendered on its own:
the answers are those of one big render.
"""
from __future__ import annotations

import contextlib
import math
import threading
import weakref

import numpy as np

from ..compiled import compiled
from ..files import BakeError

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


def pixel_size(extent: float, distance: float, resolution: int | None, eps0: float = 0.0) -> float:
    """The pixel side h (world units) of a scene whose largest side is `extent`: extent / resolution when
    set, else D / PIXELS_PER_D for a finite cutoff D = `distance` (h <= D / 16), else extent /
    DEFAULT_PIXELS; at least 64 eps0 (float32 depths). One h for every direction and receiver, so a
    receiver's answer does not depend on which other receivers share the call."""
    extent = max(float(extent), 1e-6)
    if resolution is not None:
        h = extent / resolution
    elif math.isfinite(distance) and distance > 0:
        h = distance / PIXELS_PER_D
    else:
        h = extent / DEFAULT_PIXELS
    return max(h, 64.0 * eps0)


def bias(h: float, eps0: float, normals: np.ndarray | None, w: np.ndarray) -> np.ndarray | float:
    """Slope margin per receiver along w: eps0 + (h / sqrt 2) tan(theta), theta between w and the
    receiver's unit normal: how far its own surface's depth at a pixel centre can be from its own (module
    docstring); it only places the near clip plane. eps0 alone without normals. tan is capped at 1e3 (a
    grazing direction, whose cosine weight is then below 1e-3)."""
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
#: GL objects of collected engines, released by the next peel call (`_free`; list append and pop are atomic,
#: so a finalizer never waits on a lock its own thread may hold).
_GARBAGE: list = []
#: One GL context per process (EGL contexts are current per thread): peel renders run one at a time.
_LOCK = threading.RLock()


def _context():
    """The process's peel context and its program (made on first use, under _LOCK; every GL call then runs
    inside `_current`). Making it leaves it current on this thread, as EGL does for every new context."""
    if "ctx" not in _GL:
        from ..gpu import gl

        ctx = gl.context(what="peel backend")
        with ctx:
            _GL.update(ctx=ctx, program=ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT),
                       max_side=int(ctx.info["GL_MAX_TEXTURE_SIZE"]), targets=None, renderer=gl.renderer(ctx))
    return _GL["ctx"]


def _targets(width: int, height: int):
    """The layer's framebuffer (depth R32F, triangle R32F, depth buffer) and the last layer's depths (R32F,
    written from the readback before each pass), at least (width, height): grown to powers of two and kept,
    renders use their lower-left corner (a viewport), so directions of other window sizes reuse them."""
    ctx, made = _GL["ctx"], _GL["targets"]
    have = made[0].size if made else (0, 0)
    if width > have[0] or height > have[1]:
        for obj in made or ():
            obj.release()
        size = tuple(max(h, 1 << max(0, math.ceil(math.log2(n)))) for h, n in zip(have, (width, height)))
        d, p, last = (ctx.texture(size, 1, dtype="f4") for _ in range(3))
        rb = ctx.depth_renderbuffer(size)
        made = [d, p, last, rb, ctx.framebuffer([d, p], rb)]
        for tex in d, p, last:
            tex.filter = (ctx.NEAREST, ctx.NEAREST)
        _GL["targets"] = made
    return made[4], made[2]


class Engine:
    """Depth-peel answers for one scene's triangles (vertices (n, 3) float32, faces (m, 3) int32, the scene's
    frame), on the process's OpenGL 4.3 context (`bake.gpu.gl.context`: a GPU's EGL device, else Mesa
    llvmpipe). `resolution`: pixels across the scene's largest side, or `distance` D for h = D / 16
    (`pixel_size`); `max_side`: largest render side (tiles beyond); `front`: per triangle its front
    direction (`rays.RayScene.front`; None: its winding's)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, resolution: int | None = None,
                 max_side: int = MAX_SIDE, front: np.ndarray | None = None, distance: float = math.inf):
        if len(faces) >= MAX_TRIANGLES:
            raise BakeError(f"peel backend: {len(faces)} triangles, at most {MAX_TRIANGLES - 1} "
                            f"(triangle indices are stored as float32)")
        self.vertices = np.ascontiguousarray(vertices, np.float32)
        self.faces = np.ascontiguousarray(faces, np.int32)
        # No rows: judge fronts by the winding (`_resolve`).
        self.front = np.zeros((0, 3)) if front is None else np.ascontiguousarray(front, np.float64)
        self.neighbours = edge_neighbours(self.vertices, self.faces)
        self.eps0 = _offset_step(float(np.abs(self.vertices).max(initial=0.0)))
        span = np.ptp(self.vertices, axis=0).max() if len(self.vertices) else 0.0
        self.h = pixel_size(float(span), distance, resolution, self.eps0)
        self.vao = None
        with _LOCK:
            _context()
            self.max_side = int(min(max_side, _GL["max_side"]))
            if len(faces):
                with _current() as ctx:
                    vbo = ctx.buffer(self.vertices.tobytes())
                    ibo = ctx.buffer(self.faces.tobytes())
                    self.vao = ctx.vertex_array(_GL["program"], [(vbo, "3f", "in_pos")], index_buffer=ibo,
                                                index_element_size=4)
                weakref.finalize(self, _free, vbo, ibo, self.vao)

    def intersect_along(self, points: np.ndarray, dirs: np.ndarray, limit: float,
                        normals: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """First hit of each point (n, 3) along each shared direction (k, 3): (t (n, k) float32, triangle
        (n, k) int32; t = min(limit, MISS) and -1 where none is within `limit`). normals: the receivers' unit
        normals, for the near plane's slope margin; with them, directions below a receiver's horizon (n . w <= 0) are not
        resolved for it (a miss: its cosine weight is 0). None: points off any surface."""
        from .rays import MISS

        points = np.asarray(points, np.float64)
        n, k = len(points), len(dirs)
        t = np.full((n, k), min(float(limit), float(MISS)), np.float32)
        prim = np.full((n, k), -1, np.int32)
        if not n or self.vao is None:
            return t, prim
        eps0 = max(self.eps0, _offset_step(float(np.abs(points).max())))
        with _current():
            for j, w in enumerate(np.asarray(dirs, np.float64)):
                w = w / np.linalg.norm(w)
                need = np.arange(n) if normals is None else np.flatnonzero(normals @ w > 0)
                if len(need):
                    t[need, j], prim[need, j] = self._direction(
                        points[need], w, limit, None if normals is None else normals[need], eps0)
        return t, prim

    def _direction(self, points: np.ndarray, w: np.ndarray, limit: float, normals: np.ndarray | None,
                   eps0: float) -> tuple[np.ndarray, np.ndarray]:
        """One direction: tiles of one pixel grid over the receivers' window (each with a one-pixel border,
        so every receiver's 2 x 2 block of pixel centres is in its tile), each peeled."""
        from .rays import MISS

        u, v = frame(w)
        a, b, d = points @ u, points @ v, points @ w
        h = self.h
        bias_p = np.broadcast_to(bias(h, eps0, normals, w), (len(points),))
        # The pixel grid: origin half a pixel below the lowest receiver; fx, fy in pixels.
        lo = np.array([a.min() - 0.5 * h, b.min() - 0.5 * h])
        fx, fy = (a - lo[0]) / h, (b - lo[1]) / h
        ix, iy = np.floor(fx).astype(np.int64), np.floor(fy).astype(np.int64)
        side = self.max_side - 2
        tiles = (ix // side) * (int(iy.max()) // side + 1) + iy // side
        # Depths are clipped to the scene's own range: a finite far plane keeps the depth test's precision.
        scene_d = self.vertices @ w.astype(np.float32)
        cap = min(float(limit), float(MISS))
        t = np.full(len(points), cap, np.float32)
        prim = np.full(len(points), -1, np.int32)
        order = np.argsort(tiles, kind="stable")
        for idx in np.split(order, np.flatnonzero(np.diff(tiles[order])) + 1):
            gx, gy = int(ix[idx[0]] // side) * side - 1, int(iy[idx[0]] // side) * side - 1
            tfx, tfy = fx[idx] - gx, fy[idx] - gy
            size = (int(np.floor(tfx).max()) + 2, int(np.floor(tfy).max()) + 2)
            # A surface through a receiver, tilted up to 89 degrees from w, lies within 64 delta of its depth.
            near = max(float((d[idx] - bias_p[idx]).min()) - eps0 - 64 * h, float(scene_d.min()) - eps0)
            far = min(float(d[idx].max() + bias_p[idx].max()) + cap, float(scene_d.max()) + eps0)
            if far <= near:  # every surface is behind every receiver: nothing to peel
                continue
            t[idx], prim[idx] = self._peel((u, v, w), lo + np.array([gx, gy]) * h, h, size, (near, far),
                                           tfx, tfy, points[idx], d[idx], eps0, cap)
        return t, prim

    def _peel(self, axes, origin, h, size, depth_range, fx, fy, points, depth, eps0, cap):
        """Peel one tile until its receivers are resolved: (t, triangle) per receiver.

        Each layer holds, per pixel, the triangle seen there; a receiver's ray is tested exactly against
        the triangles of the four pixel centres around it and their edge neighbours (`_resolve`), keeping
        the nearest hit over the layers. So coverage is wrong only where the triangle the ray meets is
        neither seen at those centres nor next to one that is (triangles much smaller than a pixel, features
        thinner than one), not wherever a ray passes within a pixel of an edge; and the receiver's own and
        adjacent faces, on whose silhouette a vertex receiver always lies, are judged exactly. An edge
        neighbour may lie anywhere along the ray (a wall next to a floor), so a receiver is resolved only
        once the layer at its four pixels lies beyond its nearest hit so far (less a pixel: the pixel
        centres' depths are not the ray's), or once those pixels have no further layer."""
        prog = _GL["program"]
        width, height = size
        fbo, previous = _targets(width, height)
        for name, value in zip(("axis_u", "axis_v", "axis_w"), axes):
            prog[name].value = tuple(float(x) for x in value)
        prog["lo"].value = (float(origin[0]), float(origin[1]))
        prog["extent"].value = (float(width * h), float(height * h))
        prog["depth"].value = tuple(float(x) for x in depth_range)
        prog["previous"].value = 0
        x0 = np.clip(np.floor(fx - 0.5).astype(np.int64), 0, width - 1)
        y0 = np.clip(np.floor(fy - 0.5).astype(np.int64), 0, height - 1)
        block_x = np.stack([x0, np.minimum(x0 + 1, width - 1)] * 2, axis=1)
        block_y = np.repeat(np.stack([y0, np.minimum(y0 + 1, height - 1)], axis=1), 2, axis=1)
        # Which of the four is the receiver's own pixel.
        own_k = (2 * np.clip(np.floor(fy).astype(np.int64) - y0, 0, 1)
                 + np.clip(np.floor(fx).astype(np.int64) - x0, 0, 1))
        best_d = np.full(len(fx), np.inf)
        best_p = np.full(len(fx), -1, np.int64)
        open_ = np.arange(len(fx))
        view = (0, 0, width, height)
        # The discard reads the last layer from our own readback, not from the texture just rendered: the
        # peel's one invariant (`_layer`) then rests on no render-to-texture ordering of the driver.
        last = np.full((height, width), -np.inf, np.float32)
        while len(open_):
            layer, tri = self._layer(fbo, previous, last, view)
            last = layer
            bx, by = block_x[open_], block_y[open_]
            at = layer[by, bx]
            empty = at >= _EMPTY / 2
            seen = np.where(empty, -1, np.where(empty, 0.0, tri[by, bx]).astype(np.int64))  # cleared: 3e38
            # The seen triangles and their edge neighbours: on a tessellated surface whose triangles are
            # about a pixel, the one the ray passes through is seldom seen at a pixel centre, but it is next
            # to one that is.
            ring = np.where(seen[:, :, None] >= 0, self.neighbours[np.maximum(seen, 0)], -1)
            cand = np.ascontiguousarray(np.concatenate([seen, ring.reshape(len(seen), -1)], axis=1))
            dist = np.empty(len(open_))
            hit = np.empty(len(open_), np.int64)
            _resolve(cand, own_k[open_], np.ascontiguousarray(points[open_]), axes[0], axes[1], axes[2],
                     self.vertices, self.faces, self.front, eps0 / 16, h, dist, hit)
            nearer = (hit >= 0) & (dist < best_d[open_])
            best_d[open_[nearer]], best_p[open_[nearer]] = dist[nearer], hit[nearer]
            beyond = at.min(axis=1) - depth[open_] > best_d[open_] - h
            open_ = open_[~(beyond | empty.all(axis=1))]
        within = best_d < cap
        return (np.where(within, best_d, cap).astype(np.float32),
                np.where(within, best_p, -1).astype(np.int32))

    def _layer(self, fbo, previous, last: np.ndarray, view: tuple) -> tuple[np.ndarray, np.ndarray]:
        """The next layer behind `last` (H, W): its depths and triangles (H, W) float32 each. Each layer lies
        strictly behind the last wherever it covers a pixel (the discard), so the peel ends; a pass that
        breaks it (a driver's fault, a NaN depth) is an error, not a loop without end."""
        width, height = view[2], view[3]
        previous.write(last.tobytes(), viewport=view)
        fbo.use()
        fbo.viewport = view
        fbo.clear(float(_EMPTY), 0.0, 0.0, 0.0, depth=1.0, viewport=view)
        previous.use(0)
        self.vao.render()
        layer = np.frombuffer(fbo.read(view, 1, attachment=0, dtype="f4"), np.float32).reshape(height, width)
        tri = np.frombuffer(fbo.read(view, 1, attachment=1, dtype="f4"), np.float32).reshape(height, width)
        stuck = np.count_nonzero(~(layer >= _EMPTY / 2) & ~(layer > last))  # NaN counts as stuck
        if stuck:
            raise BakeError(f"peel backend: a layer of a {width} x {height} tile does not lie behind the last at "
                            f"{stuck} pixels: this OpenGL driver ({_GL['renderer']}) does not peel; use backend: ray")
        return layer, tri


@compiled
def _resolve(cand, own_k, points, u, v, w, vertices, faces, front, tol, h, dist, best):  # pragma: no cover
    """Per receiver (row of cand: triangle indices, -1 none), its ray along w from `points` against each
    candidate: it counts where the ray passes inside the triangle (exact, in the image plane of u, v) and
    the plane lies ahead (distance > tol), or through the point (|distance| <= tol) with the ray entering
    the triangle's front (`front`, per triangle, or the winding's where it has no rows). The nearest that
    counts is the hit (dist, best = the triangle); with none, a candidate seen at the receiver's own pixel
    (column own_k) whose plane lies a pixel h or more ahead counts (the ray's own triangle smaller than a
    pixel). best = -1: no hit."""
    n, k = cand.shape
    for r in range(n):
        px, py, pz = points[r, 0], points[r, 1], points[r, 2]
        qu = px * u[0] + py * u[1] + pz * u[2]
        qv = px * v[0] + py * v[1] + pz * v[2]
        best[r] = -1
        dist[r] = np.inf
        fallback = np.inf
        fallback_tri = -1
        for j in range(k):
            tri = cand[r, j]
            if tri < 0:
                continue
            a = vertices[faces[tri, 0]]
            b = vertices[faces[tri, 1]]
            c = vertices[faces[tri, 2]]
            e1 = (np.float64(b[0]) - a[0], np.float64(b[1]) - a[1], np.float64(b[2]) - a[2])
            e2 = (np.float64(c[0]) - a[0], np.float64(c[1]) - a[1], np.float64(c[2]) - a[2])
            nx = e1[1] * e2[2] - e1[2] * e2[1]
            ny = e1[2] * e2[0] - e1[0] * e2[2]
            nz = e1[0] * e2[1] - e1[1] * e2[0]
            cos = nx * w[0] + ny * w[1] + nz * w[2]
            if cos == 0.0:
                continue
            d = ((a[0] - px) * nx + (a[1] - py) * ny + (a[2] - pz) * nz) / cos
            if j == own_k[r] and d > h and d < fallback:
                fallback, fallback_tri = d, tri
            if d <= -tol or d >= dist[r]:
                continue
            if front.shape[0]:
                fw = front[tri, 0] * w[0] + front[tri, 1] * w[1] + front[tri, 2] * w[2]
            else:
                fw = cos
            if d <= tol and fw >= 0.0:
                continue
            au = a[0] * u[0] + a[1] * u[1] + a[2] * u[2]
            av = a[0] * v[0] + a[1] * v[1] + a[2] * v[2]
            bu = b[0] * u[0] + b[1] * u[1] + b[2] * u[2]
            bv = b[0] * v[0] + b[1] * v[1] + b[2] * v[2]
            cu = c[0] * u[0] + c[1] * u[1] + c[2] * u[2]
            cv = c[0] * v[0] + c[1] * v[1] + c[2] * v[2]
            s0 = (bu - au) * (qv - av) - (bv - av) * (qu - au)
            s1 = (cu - bu) * (qv - bv) - (cv - bv) * (qu - bu)
            s2 = (au - cu) * (qv - cv) - (av - cv) * (qu - cu)
            if s0 == 0.0 and s1 == 0.0 and s2 == 0.0:
                continue
            if (s0 >= 0.0 and s1 >= 0.0 and s2 >= 0.0) or (s0 <= 0.0 and s1 <= 0.0 and s2 <= 0.0):
                dist[r] = max(d, 0.0)
                best[r] = tri
        if best[r] < 0 and fallback_tri >= 0:
            dist[r] = fallback
            best[r] = fallback_tri


def edge_neighbours(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per face (m, 3) and edge k (corners k, k + 1): another face sharing that edge's two positions (-1 at a
    border; at an edge of more than two faces, the next one in face order, cyclically)."""
    from ..geometry import positions

    m = len(faces)
    corner = positions(vertices)[faces] if m else np.zeros((0, 3), np.int64)
    a, b = corner, np.roll(corner, -1, axis=1)
    key = (np.minimum(a, b) * np.int64(max(len(vertices), 1)) + np.maximum(a, b)).ravel()
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    start = np.r_[True, sorted_key[1:] != sorted_key[:-1]] if len(key) else np.zeros(0, bool)
    group = np.cumsum(start) - 1
    first = np.flatnonzero(start)
    size = np.diff(np.r_[first, len(key)])
    # Each edge use's next use in its group, cyclically: for the usual two, the other face.
    pos = np.arange(len(key)) - first[group]
    nxt = first[group] + (pos + 1) % size[group]
    out = np.full(len(key), -1, np.int64)
    shared = size[group] > 1
    out[order[shared]] = order[nxt[shared]] // 3
    return out.reshape(m, 3)


def _free(*objects) -> None:
    """Queue a collected engine's GL buffers for release at the next peel call (`_current`): a finalizer
    runs at any allocation, on any thread, and must not make the context current there (it would also
    leave it current where another context was)."""
    for obj in objects:
        _GARBAGE.append(obj)


@contextlib.contextmanager
def _current():
    """The peel context current on this thread, under _LOCK, with the queued garbage released and the state
    every pass relies on set (depth test less-than, no blending, no face culling, filled polygons): code
    that draws without making its own context current may have changed it."""
    import moderngl

    with _LOCK, _GL["ctx"] as ctx:
        while _GARBAGE:
            _GARBAGE.pop().release()
        ctx.enable_only(moderngl.DEPTH_TEST)
        ctx.depth_func = "<"
        ctx.wireframe = False
        ctx.polygon_offset = 0.0, 0.0
        yield ctx


def _offset_step(magnitude: float) -> float:
    from .rays import offset_step

    return float(offset_step(np.array([magnitude]))[0])
