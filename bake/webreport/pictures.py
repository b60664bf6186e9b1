"""The report's pictures: views of the baked level (the previewer's composite AO off screen when OpenGL is
there, else the baked AO ray cast by Embree), each lightmap page with its charts' outlines, and per stage
its objects' representation error against rays and against seconds (matplotlib)."""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ..files import BakeError
from ..formats import images
from ..preview import composite, headless
from ..raytrace import rays
from ..visibility import hzb, views as views_mod


def _png_gray(values: np.ndarray) -> bytes:
    v = np.clip(np.nan_to_num(values, nan=1.0), 0.0, 1.0)
    return images.png_rgb_bytes(np.repeat((v * 255).round().astype(np.uint8)[..., None], 3, axis=2))


#: Seeded views drawn per view shown: the report keeps those that show the most (`_telling`).
CANDIDATES = 3


def _telling(frames: list[tuple[np.ndarray, np.ndarray]], count: int) -> list[int]:
    """Of (AO (H, W), covered (H, W)) frames, the `count` that show the most: covered share times the AO's
    spread over the covered pixels (a wall filling the view, or the sky, shows little), in view order."""
    score = [c.mean() * (float(np.std(a[c])) if c.any() else 0.0) for a, c in frames]
    return sorted(np.argsort(score, kind="stable")[::-1][:count].tolist())


def gl_views(out: Path, count: int, seed: int, size: tuple[int, int]) -> list[tuple[str, bytes]]:
    """The previewer's composite AO from the `count` most telling of CANDIDATES x `count` seeded eye-height
    views (EGL; BakeError without it)."""
    preview = headless.Previewer(out, size)
    try:
        preview.load()
        frames = []
        for view in headless.cameras(preview.objects, CANDIDATES * count, seed, []):
            frame = preview.comp.render(view, preview.proj)
            frames.append((frame["ao"], frame["id"] > 0))
    finally:
        preview.close()
    return [(f"view {k}: composite AO (previewer)", _png_gray(frames[k][0])) for k in _telling(frames, count)]


def baked_ao(parts: list, scene: rays.RayScene, pages: dict[int, np.ndarray], view: np.ndarray,
             size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(baked AO (H, W), covered (H, W)) of a level's parts (`composite.level_scene`, merged into `scene` in
    order) from a glTF camera, one Embree ray per pixel centre: each primitive's lightmap page read
    bilinearly at its interpolated lightmap UV, the vertices' `_AO` interpolated elsewhere."""
    w, h = size
    proj = hzb.perspective(views_mod.FOV, w / h, views_mod.NEAR)
    org, dirs, _ = hzb.pixel_rays(view, proj, w, h)
    t, prim = scene.engine.intersect(scene.to_local(org), dirs.astype(np.float32), rays.MISS)
    hit = np.flatnonzero(prim >= 0)
    ao = np.ones(w * h)
    starts = np.cumsum([0] + [len(p.obj.faces) for p in parts])
    owner = np.searchsorted(starts, prim[hit], side="right") - 1
    points = org[hit] + dirs[hit] * t[hit, None].astype(np.float64)
    for k in np.unique(owner):
        part, sel = parts[k], np.flatnonzero(owner == k)
        local = prim[hit[sel]] - starts[k]
        tri = part.obj.vertices[part.obj.faces[local]]
        e1, e2, d = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], points[sel] - tri[:, 0]
        d11, d12, d22 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
        d1, d2 = (d * e1).sum(1), (d * e2).sum(1)
        den = np.where(np.abs(d11 * d22 - d12 ** 2) > 0, d11 * d22 - d12 ** 2, 1.0)
        b1, b2 = (d22 * d1 - d12 * d2) / den, (d11 * d2 - d12 * d1) / den
        bary = np.clip(np.stack([1 - b1 - b2, b1, b2], 1), 0.0, 1.0)
        corners = part.obj.faces[local]
        value = (part.ao[corners] * bary).sum(1)
        for first, n, page in part.maps:
            on = (local >= first) & (local < first + n)
            if on.any():
                image = pages[page]
                uv = np.einsum("pc,pcd->pd", bary[on], part.uv[corners[on]])
                value[on] = images.bilinear(image, uv * [image.shape[1], image.shape[0]])
        ao[hit[sel]] = value
    covered = np.zeros(w * h, bool)
    covered[hit] = True
    return ao.reshape(h, w), covered.reshape(h, w)


def embree_views(out: Path, count: int, seed: int, size: tuple[int, int]) -> list[tuple[str, bytes]]:
    """The baked AO (lightmaps and vertex AO, no fields) from the `count` most telling of CANDIDATES x
    `count` seeded views, ray cast by Embree."""
    parts, _, pages = composite.level_scene(out)
    scene = rays.build_scene((p.obj.vertices, p.obj.faces, p.obj.normals) for p in parts)
    cams = headless.cameras([p.obj for p in parts], CANDIDATES * count, seed, [])
    frames = [baked_ao(parts, scene, pages, v, size) for v in cams]
    return [(f"view {k}: baked AO (Embree ray cast: no OpenGL here)", _png_gray(frames[k][0]))
            for k in _telling(frames, count)]


def level_views(out: Path, count: int = 3, seed: int = 0, size: tuple[int, int] = (640, 360)
                ) -> tuple[list[tuple[str, bytes]], str]:
    """(the views, how they were made: "opengl" or "embree")."""
    try:
        return gl_views(out, count, seed, size), "opengl"
    except BakeError:  # no EGL here (one line said why): the ray-cast picture instead
        return embree_views(out, count, seed, size), "embree"


def page_pictures(out: Path, most: int = 1024) -> list[tuple[str, bytes]]:
    """Each lightmap page (gray) with its charts' outlines in red: UV edges that only one triangle uses."""
    parts, _, pages = composite.level_scene(out)
    edges: dict[int, list[np.ndarray]] = {k: [] for k in pages}
    for part in parts:
        for first, n, page in part.maps:
            faces = part.obj.faces[first:first + n]
            uv = part.uv[faces]  # (n, 3, 2)
            seg = np.stack([uv[:, [0, 1]], uv[:, [1, 2]], uv[:, [2, 0]]], 1).reshape(-1, 2, 2)
            key = np.round(seg * 1e6).astype(np.int64).reshape(-1, 4)
            a, b = key[:, :2], key[:, 2:]
            swap = (a[:, 0] > b[:, 0]) | ((a[:, 0] == b[:, 0]) & (a[:, 1] > b[:, 1]))
            key = np.where(swap[:, None], key[:, [2, 3, 0, 1]], key)  # an edge's two ends in one order
            _, inverse, uses = np.unique(key, axis=0, return_inverse=True, return_counts=True)
            edges[page].append(seg[uses[inverse.ravel()] == 1])
    try:
        from PIL import Image, ImageDraw  # with matplotlib (the `report` extra)
    except ImportError:
        return [(f"lightmap page {k} ({im.shape[1]}x{im.shape[0]})", _png_gray(im)) for k, im in sorted(pages.items())]
    out_pics = []
    for k, image in sorted(pages.items()):
        h, w = image.shape
        step = max(1, -(-max(h, w) // most))
        v = (np.clip(image[::step, ::step], 0, 1) * 255).round().astype(np.uint8)
        pic = Image.fromarray(np.repeat(v[..., None], 3, axis=2))
        draw = ImageDraw.Draw(pic)
        scale = np.array([w, h]) / step
        for seg in np.concatenate(edges[k]) if edges[k] else []:
            a, b = seg * scale
            draw.line([tuple(a), tuple(b)], fill=(230, 40, 30), width=1)
        buf = io.BytesIO()
        pic.save(buf, format="PNG")
        out_pics.append((f"lightmap page {k} ({w}x{h}), chart outlines in red", buf.getvalue()))
    return out_pics


def stage_plots(report: dict, bounds: dict[str, float] | None = None) -> list[tuple[str, bytes]]:
    """Per stage that measures its representation: each object's held-out RMS against its rays and its
    seconds (a dot per object; cached ones hollow), with the stage's max_error from `bounds` (by stage)."""
    try:
        import matplotlib
    except ImportError:  # the `report` extra: no plots without it
        return []
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = []
    for name, st in report["stages"].items():
        rows = [o for o in st.get("objects", []) if "representation" in o]
        if st.get("status") != "ran" or not rows:
            continue
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
        rms = [o["representation"]["rms"] for o in rows]
        cached = np.array([o.get("cached", False) for o in rows])
        for ax, key, label in ((axes[0], "rays", "rays"), (axes[1], "seconds", "seconds")):
            x = np.array([max(o.get(key, 0), 1e-6) for o in rows], float)
            ax.scatter(x[~cached], np.array(rms)[~cached], s=14, label="baked")
            if cached.any():
                ax.scatter(x[cached], np.array(rms)[cached], s=14, facecolors="none", edgecolors="C0", label="cached")
            bound = (bounds or {}).get(name)
            if bound is not None:
                ax.axhline(bound, color="C3", lw=1, label=f"max_error {bound:g}")
            ax.set(xscale="log", xlabel=label, ylabel="held-out RMS error", ylim=(0, None))
            ax.grid(True, alpha=0.3)
        axes[0].legend(fontsize=8)
        fig.suptitle(f"{name}: error against rays and seconds, per object")
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=90)
        plt.close(fig)
        out.append((f"{name}: error against rays and seconds", buf.getvalue()))
    return out
