"""Farm bakes against threads: a generated level of K tiles of the market, baked with --jobs N and on a
Dask LocalCluster of N worker processes; wall times, tasks, and the farm's scheduling overhead per task.

The tiled level repeats the market's scene K times along x (60 m apart; node names suffixed `_tK`): its
props are instances of the market's meshes (baked once per shape, as in a real level), its structural
objects each a task of their own with its own occluder set. Overhead per task = (farm wall x workers -
the tasks' own seconds) / tasks: what scheduling, pickling, scattering and the client's decoding add.
Outputs are compared byte for byte (all files but the reports).
Usage: PYTHONPATH=. python benchmarks/farm_scaling.py [--tiles 10] [--workers 2] [--samples 64] [--work DIR]
"""
from __future__ import annotations

import argparse
import copy
import json
import struct
import tempfile
import time
from pathlib import Path

from bake import config, farm as farm_mod, pipeline, registry
from bake.files import sha256_file
from bake.scene import load_level

MARKET = Path(__file__).resolve().parent.parent / "assets" / "market" / "market.glb"


def tiled_glb(source: Path, tiles: int, spacing: float = 60.0) -> bytes:
    """The GLB's default scene repeated `tiles` times along x, sharing its meshes and buffers."""
    data = source.read_bytes()
    length = struct.unpack_from("<I", data, 12)[0]
    js = json.loads(data[20:20 + length])
    rest = data[20 + length:]
    nodes, skins = js["nodes"], js.get("skins", [])
    roots = js["scenes"][js.get("scene", 0)]["nodes"]
    out_nodes, new_roots, out_skins = [], [], []

    def copy_tree(i: int, suffix: str, index: dict) -> int:
        node = copy.deepcopy(nodes[i])
        if "name" in node:
            node["name"] = f"{node['name']}{suffix}"
        children = [copy_tree(c, suffix, index) for c in node.get("children", [])]
        if children:
            node["children"] = children
        out_nodes.append(node)
        index[i] = len(out_nodes) - 1
        return index[i]

    for k in range(tiles):
        index: dict[int, int] = {}
        kids = [copy_tree(r, f"_t{k}", index) for r in roots]
        out_nodes.append({"name": f"tile_{k}", "translation": [k * spacing, 0.0, 0.0], "children": kids})
        new_roots.append(len(out_nodes) - 1)
        # Each tile's characters get their own skins, joints pointing at the tile's copies of the bones.
        first_skin = len(out_skins)
        for skin in skins:
            copied = {**skin, "joints": [index[j] for j in skin["joints"]]}
            if "skeleton" in skin:
                copied["skeleton"] = index[skin["skeleton"]]
            out_skins.append(copied)
        for old, new in index.items():
            if "skin" in nodes[old]:
                out_nodes[new]["skin"] = first_skin + nodes[old]["skin"]
    js["nodes"] = out_nodes
    js["scenes"] = [{"nodes": new_roots}]
    js["scene"] = 0
    if skins:
        js["skins"] = out_skins
    body = json.dumps(js, separators=(",", ":")).encode()
    body += b" " * (-len(body) % 4)
    total = 12 + 8 + len(body) + len(rest)
    return struct.pack("<III", 0x46546C67, 2, total) + struct.pack("<II", len(body), 0x4E4F534A) + body + rest


def _hashes(out: Path) -> dict:
    return {p.relative_to(out).as_posix(): sha256_file(p) for p in sorted(out.rglob("*")) if p.is_file()
            and p.name not in ("report.json", "report.html")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiles", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--samples", type=int, default=64)
    ap.add_argument("--work", type=Path, default=None)
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp())
    work.mkdir(parents=True, exist_ok=True)
    level = work / f"market_x{args.tiles}.glb"
    level.write_bytes(tiled_glb(MARKET, args.tiles))
    cfg = config.load(MARKET.parent.parent.parent / "pipeline.yaml", set(registry.STAGES))
    for stage in ("vertex_ao", "lightmap_ao", "ao_fields"):
        cfg.stages.setdefault(stage, {})["samples"] = args.samples

    def plan(out: Path):
        return pipeline.make_plan(load_level(level, cfg.tags), cfg, out)

    p = plan(work / "threads")
    tasks = {sp.name: len(sp.tasks) for sp in p.stages}
    print(f"{level.name}: {sum(tasks.values())} tasks ({', '.join(f'{k} {v}' for k, v in tasks.items())}), "
          f"{args.samples} samples")
    start = time.perf_counter()
    rep_t = pipeline.run(p, args.workers)
    wall_t = time.perf_counter() - start
    farm = farm_mod.connect(f"local:{args.workers}")
    try:
        start = time.perf_counter()
        rep_f = pipeline.run(plan(work / "farm"), args.workers, farm=farm)
        wall_f = time.perf_counter() - start
    finally:
        farm.close()
    own = sum(o["seconds"] for st in rep_f["stages"].values() for o in st.get("objects", []) if not o.get("cached"))
    baked = sum(st["totals"].get("baked", 0) for st in rep_f["stages"].values() if "totals" in st)
    print(f"--jobs {args.workers}: {wall_t:.1f} s; local:{args.workers}: {wall_f:.1f} s (ratio {wall_f / wall_t:.2f})")
    print(f"farm: {baked} tasks, their own seconds {own:.1f}; overhead per task "
          f"{(wall_f * args.workers - own) / max(baked, 1):.3f} s")
    for name in rep_t["stages"]:
        a, b = rep_t["stages"][name], rep_f["stages"][name]
        if "totals" in a:
            print(f"  {name:<13} threads {a['totals']['seconds']:7.2f} s, farm {b['totals']['seconds']:7.2f} s (summed over tasks)")
    same = _hashes(work / "threads") == _hashes(work / "farm")
    print(f"outputs byte-identical: {same}")


if __name__ == "__main__":
    main()
