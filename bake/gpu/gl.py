"""OpenGL 4.3 contexts for the previewer: headless through EGL (Mesa llvmpipe on CI; a real GPU's EGL device
when the machine has one), never a window."""
from __future__ import annotations

import os

from ..extras import require
from ..files import BakeError

#: Compute shaders and SSBOs: core in OpenGL 4.3.
REQUIRE = 430
#: EGL devices tried when none is named.
_DEVICES = 8


def context(device: int | None = None, what: str = "preview"):
    """A standalone moderngl context (EGL, OpenGL >= 4.3). device: the EGL device index to use (also
    GLCONTEXT_DEVICE_INDEX); None picks the first hardware device, else the first that works (llvmpipe).
    Raises BakeError naming `what` needs it, with the reason, when none can be created (no libEGL, no GL 4.3,
    no moderngl: the `gpu` extra)."""
    require("moderngl", f"the {what}")
    import moderngl

    if device is None and "GLCONTEXT_DEVICE_INDEX" in os.environ:
        device = int(os.environ["GLCONTEXT_DEVICE_INDEX"])
    fallback, error = None, None
    for index in [device] if device is not None else range(_DEVICES):
        try:
            ctx = moderngl.create_context(standalone=True, backend="egl", require=REQUIRE, device_index=index)
        except Exception as e:  # glcontext raises plain Exceptions for a missing device or version
            error = e
            continue
        if "llvmpipe" not in renderer(ctx).lower() or device is not None:
            if fallback is not None:
                fallback.release()
            return ctx
        if fallback is None:
            fallback = ctx
        else:
            ctx.release()
    if fallback is not None:
        return fallback
    raise BakeError(f"{what}: no OpenGL {REQUIRE // 100}.{REQUIRE % 100 // 10} context through EGL "
                    f"(install libegl1 libgl1-mesa-dri): {error}")


def renderer(ctx) -> str:
    """The GL_RENDERER string (`llvmpipe (LLVM ...)` on Mesa's software rasterizer)."""
    return ctx.info["GL_RENDERER"]
