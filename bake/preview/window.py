"""`bake preview OUT` without --headless: the artist's window (moderngl-window) on a baked directory.

Each frame runs what the game's runtime would: the occluders to depth, the GPU HZB pyramid, every object's
bounds tested (`culling.Culler`), and only the visible objects drawn into the AO composite
(`composite.Compositor`). A fly camera moves through the level; keys (`KEYS`) toggle the composite's
components, freeze culling at the current view (fly away and see what that view drew), and overlay the
occluders and the culled objects' boxes (x-ray, no depth test); frame timings are written on screen.
`Session` is the window's state and its frame, independent of the window system, so the suite drives it
through moderngl-window's headless backend.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..visibility import hzb, views
from ..extras import require
from ..files import BakeError
from . import shaders
from .composite import box_corners
from ..visibility.culling import _mat, _translate
from .headless import Previewer, cameras

#: Key -> toggle. 1-4: the composite's components; F: freeze culling; O: occluders; C: culled boxes;
#: X: the boxes of shadow casters culled for the light; T: the timings text.
KEYS = {"1": "baked", "2": "fields", "3": "characters", "4": "volume", "f": "freeze", "o": "occluders", "c": "culled",
        "x": "casters", "t": "timings"}
#: Held key -> movement in the camera's axes (right, up, back); up and down along world +y.
MOVES = {"w": (0, 0, -1), "s": (0, 0, 1), "a": (-1, 0, 0), "d": (1, 0, 0), "q": (0, -1, 0), "e": (0, 1, 0)}
#: Radians of turn per pixel of mouse drag.
TURN = 0.004
#: Overlay colours (RGBA, blended): occluder triangles, culled objects' box edges, culled casters' box edges.
OCCLUDER_COLOUR, CULLED_COLOUR, CASTER_COLOUR = (0.2, 0.5, 1.0, 0.25), (1.0, 0.15, 0.1, 1.0), (1.0, 0.8, 0.1, 1.0)
#: The 12 edges of a box over its corners k (`composite.box_corners`).
_EDGES = np.array([[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7], [0, 4], [1, 5], [2, 6], [3, 7]])


@dataclass
class FlyCamera:
    """A camera at `eye` (world) turned by `yaw` about +y (radians, 0 looks down -z) and `pitch` (radians,
    up positive, within +-89.4 degrees); `speed` in world units per second."""

    eye: np.ndarray
    yaw: float
    pitch: float
    speed: float

    @classmethod
    def from_view(cls, view: np.ndarray, speed: float) -> "FlyCamera":
        """The camera of a view matrix (world -> view, looking down its -z)."""
        world = np.linalg.inv(np.asarray(view, np.float64))
        ahead = -world[:3, 2]
        return cls(world[:3, 3].copy(), math.atan2(-ahead[0], -ahead[2]), math.asin(np.clip(ahead[1], -1, 1)),
                   speed).turned(0.0, 0.0)

    def forward(self) -> np.ndarray:
        cp = math.cos(self.pitch)
        return np.array([-math.sin(self.yaw) * cp, math.sin(self.pitch), -math.cos(self.yaw) * cp])

    def right(self) -> np.ndarray:
        return np.array([math.cos(self.yaw), 0.0, -math.sin(self.yaw)])

    def view(self) -> np.ndarray:
        return hzb.look_at(self.eye, self.eye + self.forward())

    def moved(self, held: set[str], seconds: float) -> "FlyCamera":
        """The camera after `seconds` of the held movement keys (`MOVES`), diagonals at the same speed."""
        step = np.zeros(3)
        for k in held & MOVES.keys():
            x, y, back = MOVES[k]
            step += x * self.right() + y * np.array([0.0, 1.0, 0.0]) - back * self.forward()
        norm = np.linalg.norm(step)
        eye = self.eye + (step / norm * self.speed * seconds if norm > 0 else 0.0)
        return FlyCamera(eye, self.yaw, self.pitch, self.speed)

    def turned(self, dx: float, dy: float) -> "FlyCamera":
        """The camera after a mouse drag of (dx, dy) pixels (right and down turn right and down)."""
        limit = math.radians(89.4)
        return FlyCamera(self.eye, self.yaw - dx * TURN, float(np.clip(self.pitch - dy * TURN, -limit, limit)),
                         self.speed)


@dataclass
class Stats:
    """One frame: objects culled of `objects`, GPU ms of the culling passes, wall ms of the composite
    (`composite.Compositor.draw`, to the GPU's finish) and of the whole frame."""

    culled: int = 0
    objects: int = 0
    casters_culled: int | None = None
    gpu_ms: dict = field(default_factory=dict)
    composite_ms: float = 0.0
    frame_ms: float = 0.0

    def summary(self) -> str:
        gpu = " ".join(f"{k} {v:.2f}" for k, v in self.gpu_ms.items())
        return (f"frame {self.frame_ms:.1f} ms  composite {self.composite_ms:.1f} ms  hzb gpu ms {gpu or '-'}  "
                f"culled {self.culled}/{self.objects}"
                + (f"  casters culled {self.casters_culled}/{self.objects}" if self.casters_culled is not None else ""))


class Session:
    """A loaded `Previewer` in a window's framebuffer: the camera, the toggles, the frozen culling view."""

    def __init__(self, preview: Previewer, camera: FlyCamera, text: bool = True):
        self.preview, self.camera = preview, camera
        self.toggles = {"baked": True, "fields": True, "characters": True, "volume": True, "freeze": False, "occluders": False,
                        "culled": False, "casters": False, "timings": text}
        self.frozen: np.ndarray | None = None
        self.visible = np.ones(len(preview.objects), bool)
        self.casters = np.ones(len(preview.objects), bool)
        self.stats = Stats(objects=len(preview.objects))
        ctx = preview.ctx
        self.display = ctx.program(vertex_shader=shaders.COMPOSE_VS, fragment_shader=shaders.DISPLAY_FS)
        self.fullscreen = ctx.vertex_array(self.display, [])
        self.overlay = ctx.program(vertex_shader=shaders.OVERLAY_VS, fragment_shader=shaders.OVERLAY_FS)
        occ = preview.occ_mesh
        self.occluders = None if occ is None else ctx.vertex_array(self.overlay, [(occ.vbo, "3f", "in_pos")],
                                                                    index_buffer=occ.ibo, index_element_size=4)
        corners = box_corners(preview.bounds[:, 0], preview.bounds[:, 1])  # (objects, 8, 3)
        self.boxes = ctx.buffer((corners[:, _EDGES.ravel()] - preview.comp.centre).astype(np.float32).tobytes()
                                or b"\0" * 12)
        self.box_array = ctx.vertex_array(self.overlay, [(self.boxes, "3f", "in_pos")])
        self.writer = None
        if text:
            from moderngl_window.text.bitmapped import TextWriter2D

            self.writer = TextWriter2D()

    def key(self, name: str) -> str | None:
        """Flip the toggle of key `name` (`KEYS`); returns the toggle's name, None for another key.
        Freezing keeps the current view's culling until it is unfrozen."""
        toggle = KEYS.get(name.lower())
        if toggle is not None:
            self.toggles[toggle] = not self.toggles[toggle]
            if toggle == "freeze":
                self.frozen = self.camera.view() if self.toggles["freeze"] else None
        return toggle

    def frame(self, fbo) -> Stats:
        """Cull, composite and display one frame of the camera into `fbo` (the window's framebuffer, the
        previewer's size)."""
        import moderngl

        start = time.perf_counter()
        p, t = self.preview, self.toggles
        view = self.camera.view()
        if p.cull is not None:
            at = self.frozen if self.frozen is not None else view
            p.cull.depth(p.occ_mesh, at, p.proj)
            p.cull.pyramid()
            self.visible = p.cull.test(at, p.proj, p.bounds, views.NEAR, margin=p.margin)
            self.stats.gpu_ms = p.cull.timings.culling()
            if p.light is not None:
                self.casters = p.casters(at)
                self.stats.casters_culled = int((~self.casters).sum())
        self.stats.culled = int((~self.visible).sum())
        composed = time.perf_counter()
        p.comp.draw(view, p.proj, t["fields"], t["characters"], self.visible, t["volume"])
        p.ctx.finish()
        self.stats.composite_ms = (time.perf_counter() - composed) * 1e3
        ctx = p.ctx
        fbo.use()
        ctx.viewport = (0, 0, p.w, p.h)
        ctx.disable(moderngl.DEPTH_TEST | moderngl.CULL_FACE | moderngl.BLEND)
        p.comp.result.use(0)
        self.display["channel"].value = 0 if t["baked"] else 1
        self.fullscreen.render(moderngl.TRIANGLES, vertices=3)
        ctx.enable(moderngl.BLEND)
        ctx.blend_func = moderngl.SRC_ALPHA, moderngl.ONE_MINUS_SRC_ALPHA
        proj = np.asarray(p.proj, np.float64)
        if t["occluders"] and self.occluders is not None:
            self.overlay["mvp"].write(_mat(proj @ view @ _translate(p.occ_mesh.centre)))
            self.overlay["colour"].value = OCCLUDER_COLOUR
            self.occluders.render(moderngl.TRIANGLES)
        if t["culled"]:
            self.overlay["mvp"].write(_mat(proj @ view @ _translate(p.comp.centre)))
            self.overlay["colour"].value = CULLED_COLOUR
            for k in np.flatnonzero(~self.visible):
                self.box_array.render(moderngl.LINES, vertices=24, first=24 * int(k))
        if t["casters"]:
            self.overlay["mvp"].write(_mat(proj @ view @ _translate(p.comp.centre)))
            self.overlay["colour"].value = CASTER_COLOUR
            for k in np.flatnonzero(~self.casters):
                self.box_array.render(moderngl.LINES, vertices=24, first=24 * int(k))
        self.stats.frame_ms = (time.perf_counter() - start) * 1e3
        if self.writer is not None and t["timings"]:
            self.writer.text = self.caption()
            size = min(16.0, 1.8 * (p.w - 16) / len(self.writer.text))  # the line fits the width
            self.writer.draw((8, p.h - 6 - size), size=size)
        ctx.disable(moderngl.BLEND)
        return self.stats

    def caption(self) -> str:
        """The timings line: frame and composite wall ms, culling GPU ms, objects culled, toggles off."""
        off = [k for k in ("baked", "fields", "characters", "volume") if not self.toggles[k]]
        return (self.stats.summary() + ("  FROZEN" if self.frozen is not None else "")
                + (f"  off: {' '.join(off)}" if off else ""))


def open_window(out: Path, size: tuple[int, int] = (1280, 720), scale: int = 2, backend: str | None = None,
                frames: int | None = None, seed: int = 0,
                camera: tuple[np.ndarray, np.ndarray] | None = None, light=None) -> Stats:
    """Open a window on OUT (moderngl-window's `backend`: pyglet by default, glfw, sdl2, headless...) and
    run frames until it closes (Esc) or `frames` have been shown. Returns the last frame's statistics.
    A window system that cannot open (no display) is one BakeError line."""
    require("moderngl_window", "bake preview's window")
    import moderngl_window as mglw

    try:
        cls = mglw.get_local_window_cls(backend)
        window = cls(title=f"bake preview {out}", size=size, resizable=False, gl_version=(4, 3), vsync=True,
                     **({"backend": "egl"} if backend == "headless" else {}))
    except Exception as e:  # window systems raise their own types (no display, no GL 4.3)
        raise BakeError(f"preview: cannot open a {backend or 'pyglet'} window ({type(e).__name__}: "
                        f"{str(e).splitlines()[0] if str(e) else ''}); use --headless") from None
    mglw.activate_context(window=window)
    preview = Previewer(out, window.buffer_size, scale, ctx=window.ctx, light=light)
    try:
        preview.load()
        view = hzb.look_at(*camera) if camera is not None else cameras(preview.objects, 1, seed, [])[0]
        extent = float(np.linalg.norm(preview.bounds[:, 1].max(axis=0) - preview.bounds[:, 0].min(axis=0)))
        session = Session(preview, FlyCamera.from_view(view, max(extent / 30.0, 1.0)))
        keys = window.keys
        # The window system's key -> our key name, for every key KEYS and MOVES use.
        names = {getattr(keys, f"NUMBER_{c}" if c.isdigit() else c.upper()): c for c in KEYS.keys() | MOVES.keys()}

        def on_key(key, action, modifiers) -> None:
            if action == keys.ACTION_PRESS:
                if key == keys.ESCAPE:
                    window.close()
                elif key in names:
                    session.key(names[key])

        def on_drag(x, y, dx, dy) -> None:
            session.camera = session.camera.turned(dx, dy)

        window.key_event_func = on_key
        window.mouse_drag_event_func = on_drag
        shown, last = 0, time.perf_counter()
        while not window.is_closing and (frames is None or shown < frames):
            now = time.perf_counter()
            held = {c for k, c in names.items() if c in MOVES and window.is_key_pressed(k)}
            session.camera = session.camera.moved(held, now - last)
            last = now
            window.use()
            stats = session.frame(window.fbo)
            window.swap_buffers()
            shown += 1
        return stats
    finally:
        preview.close()
        window.destroy()
