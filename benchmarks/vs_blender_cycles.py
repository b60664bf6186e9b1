"""Blender's half of `benchmarks/vs_blender.py`: Cycles AO bakes of a level conviction-bake baked.

Runs inside Blender's Python (`bpy` as a module, or `blender -b --python`), never in the project's: it
imports only bpy, numpy and the standard library. It imports OUR baked level.glb (so the lightmap UVs are
ours), then bakes Cycles' AO pass (binary occlusion within the world's AO distance, cosine weighted: our
quantity at falloff 0) on the CPU, once per (samples, seed), and writes what it baked beside a JSON
summary with the time of each `bpy.ops.object.bake` call (the only thing timed) and of the import.

- `lightmap`: into float images of each page's size, through an active Image Texture node in every
  material `...@lightmap_page_<k>`, on the TEXCOORD_1 UV map, margin 0; `page_<k>_s<N>_seed<S>.npy` is
  page k as float32 (H, W) in OUR row order (row 0 = v 0 of glTF, i.e. Blender's rows flipped), -1 where
  Blender baked nothing (no texel centre inside a triangle).
- `vertex`: into a point-domain float color attribute (`bake.target = 'VERTEX_COLORS'`);
  `vertex_s<N>_seed<S>.npy` is (V, 7) float64 over all meshes' vertices: glTF-space position (3),
  normal (3), baked AO.

Usage: python benchmarks/vs_blender_cycles.py {lightmap,vertex} LEVEL_GLB OUT_DIR --samples 16 64
       --seeds 1 2 [--distance 2] [--threads 2] [--pages '{"0": [1024, 1024]}']
"""
from __future__ import annotations

import argparse
import json
import re
import time
from pathlib import Path

import bpy
import numpy as np

#: Material name suffix our level.glb gives the lightmapped primitives of page k.
PAGE_MATERIAL = re.compile(r"@lightmap_page_(\d+)$")
#: Value an image pixel keeps where the bake writes nothing (AO lies in [0, 1]).
UNBAKED = -1.0


def setup_scene(glb: Path, distance: float, threads: int) -> tuple[list[bpy.types.Object], float]:
    """Empty scene, our level imported, Cycles on the CPU with fixed threads and no adaptive sampling;
    (mesh objects, import seconds)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    t0 = time.perf_counter()
    bpy.ops.import_scene.gltf(filepath=str(glb))
    seconds = time.perf_counter() - t0
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.render.threads_mode = "FIXED"
    scene.render.threads = threads
    scene.cycles.use_adaptive_sampling = False
    scene.cycles.use_denoising = False
    if scene.world is None:
        scene.world = bpy.data.worlds.new("World")
    # The AO pass reads its reach from the world's AO distance.
    scene.world.light_settings.distance = distance
    objects = [o for o in scene.objects if o.type == "MESH"]
    return objects, seconds


def lightmap_uv(mesh: bpy.types.Mesh) -> str:
    """The importer's name for TEXCOORD_1 (its second UV map), where our lightmap UVs are; a mesh with one
    UV map has TEXCOORD_0 only, which our writer makes the same accessor as TEXCOORD_1 when the input
    had no UVs of its own."""
    names = [uv.name for uv in mesh.uv_layers]
    if not names:
        raise SystemExit(f"{mesh.name}: no UV map: the importer dropped the lightmap UVs")
    return names[1] if len(names) > 1 else names[0]


def select_only(objects: list[bpy.types.Object]) -> None:
    """Select exactly `objects`, the first active: bake works on the selection."""
    for o in bpy.context.scene.objects:
        o.select_set(False)
    for o in objects:
        o.select_set(True)
    bpy.context.view_layer.objects.active = objects[0]


def timed_bake(samples: int, seed: int, target: str, margin: int = 0) -> float:
    """One AO bake of the selection into its active targets, `margin` texels of it written around each
    island (extended: Blender's own dilation; 0 none, so what the bake did not reach shows); its wall
    seconds."""
    scene = bpy.context.scene
    scene.cycles.samples = samples
    scene.cycles.seed = seed
    scene.render.bake.target = target
    scene.render.bake.margin = margin
    scene.render.bake.margin_type = "EXTEND"
    # Keep the pixels preset to UNBAKED, so what the bake did not reach (with its margin) shows.
    scene.render.bake.use_clear = False
    t0 = time.perf_counter()
    bpy.ops.object.bake(type="AO", target=target, margin=margin, margin_type="EXTEND", use_clear=False)
    return time.perf_counter() - t0


def lightmap_images(objects: list[bpy.types.Object], pages: dict[int, tuple[int, int]]) -> tuple[
        dict[int, bpy.types.Image], list[bpy.types.Object]]:
    """A float image per page, the active Image Texture node of every page material; the lightmapped
    objects with their lightmap UV map active (for bake and for render)."""
    images = {k: bpy.data.images.new(f"bake_page_{k}", w, h, alpha=False, float_buffer=True)
              for k, (w, h) in pages.items()}
    baked = []
    for o in objects:
        slots = [s.material for s in o.material_slots if s.material and PAGE_MATERIAL.search(s.material.name)]
        if not slots:
            continue
        for mat in slots:
            k = int(PAGE_MATERIAL.search(mat.name).group(1))
            node = next((n for n in mat.node_tree.nodes if n.name == "vs_blender_bake"), None)
            if node is None:
                node = mat.node_tree.nodes.new("ShaderNodeTexImage")
                node.name = "vs_blender_bake"
            node.image = images[k]
            mat.node_tree.nodes.active = node
        uv = o.data.uv_layers[lightmap_uv(o.data)]
        o.data.uv_layers.active = uv
        uv.active_render = True
        baked.append(o)
    return images, baked


def read_page(image: bpy.types.Image) -> np.ndarray:
    """Image red channel as float32 (H, W), rows flipped to ours: Blender's row 0 is v = 0 at the bottom
    of UV space, which the importer's v -> 1 - v makes glTF's v = 1, our last row."""
    w, h = image.size
    px = np.empty(w * h * 4, np.float32)
    image.pixels.foreach_get(px)
    return px.reshape(h, w, 4)[::-1, :, 0].copy()


def bake_lightmaps(objects, args, out: Path) -> list[dict]:
    """Every (samples, seed) lightmap bake of the level's pages; per bake its seconds."""
    pages = {int(k): tuple(v) for k, v in json.loads(args.pages).items()}
    images, baked = lightmap_images(objects, pages)
    select_only(baked)
    runs = []
    for samples in args.samples:
        for seed in args.seeds:
            for image in images.values():
                w, h = image.size
                image.pixels.foreach_set(np.full(w * h * 4, UNBAKED, np.float32))
            seconds = timed_bake(samples, seed, "IMAGE_TEXTURES", args.margin)
            for k, image in images.items():
                np.save(out / f"page_{k}_s{samples}_seed{seed}.npy", read_page(image))
            runs.append({"samples": samples, "seed": seed, "seconds": seconds})
            print(f"blender lightmap samples={samples} seed={seed}: {seconds:.2f} s", flush=True)
    return runs


def vertex_table(objects: list[bpy.types.Object], name: str) -> np.ndarray:
    """(V, 7) per vertex of every mesh: glTF-space world position and normal, the attribute's red value.
    The importer turns glTF's Y-up into Z-up, (x, y, z) -> (x, -z, y); this undoes it. Each vertex takes the
    normal of its first corner (the importer keeps vertices whose glTF normals differ apart)."""
    rows = []
    for o in objects:
        mesh = o.data
        n = len(mesh.vertices)
        co = np.empty(n * 3)
        mesh.vertices.foreach_get("co", co)
        m = np.array(o.matrix_world)
        co = co.reshape(n, 3) @ m[:3, :3].T + m[:3, 3]
        corner_vertex = np.empty(len(mesh.loops), np.int64)
        mesh.loops.foreach_get("vertex_index", corner_vertex)
        corner_normal = np.empty(len(mesh.loops) * 3)
        mesh.corner_normals.foreach_get("vector", corner_normal)
        normal = np.zeros((n, 3))
        first = np.unique(corner_vertex[::-1], return_index=True)
        normal[first[0]] = corner_normal.reshape(-1, 3)[::-1][first[1]]
        normal = normal @ np.linalg.inv(m[:3, :3])  # normals transform by the inverse transpose
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        color = np.empty(n * 4, np.float32)
        mesh.color_attributes[name].data.foreach_get("color", color)
        ao = color.reshape(n, 4)[:, 0]
        to_gltf = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
        rows.append(np.column_stack([co @ to_gltf.T, normal @ to_gltf.T, ao]))
    return np.concatenate(rows)


def bake_vertices(objects, args, out: Path) -> list[dict]:
    """Every (samples, seed) bake into a point-domain color attribute per mesh; per bake its seconds."""
    name = "vs_blender_ao"
    for o in objects:
        attrs = o.data.color_attributes
        attr = attrs.get(name) or attrs.new(name, "FLOAT_COLOR", "POINT")
        attrs.active_color = attr
    select_only(objects)
    runs = []
    for samples in args.samples:
        for seed in args.seeds:
            for o in objects:
                data = o.data.color_attributes[name].data
                data.foreach_set("color", np.full(len(data) * 4, UNBAKED, np.float32))
            seconds = timed_bake(samples, seed, "VERTEX_COLORS")
            np.save(out / f"vertex_s{samples}_seed{seed}.npy", vertex_table(objects, name))
            runs.append({"samples": samples, "seed": seed, "seconds": seconds})
            print(f"blender vertex samples={samples} seed={seed}: {seconds:.2f} s", flush=True)
    return runs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=("lightmap", "vertex"))
    ap.add_argument("level", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--samples", type=int, nargs="+", required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--distance", type=float, default=2.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--pages", default="{}", help='lightmap: JSON {page: [width, height]}')
    ap.add_argument("--margin", type=int, default=0, help="lightmap: texels written around each island")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    objects, import_seconds = setup_scene(args.level.resolve(), args.distance, args.threads)
    bake = bake_lightmaps if args.mode == "lightmap" else bake_vertices
    runs = bake(objects, args, args.out)
    summary = {"blender": bpy.app.version_string, "mode": args.mode, "import_seconds": import_seconds,
               "threads": args.threads, "distance": args.distance, "objects": len(objects), "runs": runs}
    (args.out / "blender.json").write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
