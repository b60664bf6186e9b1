"""Build assets/monastery/monastery.glb: a level assembled from third-party meshes nobody here modelled.

pybullet_data (zlib licence, shipped in the pybullet sdist: `pip download pybullet --no-deps --no-binary
:all:`, then untar) gives the samurai monastery (one 125k-triangle OBJ: walls, roofs, posts, railings,
ornaments; no normals, every face's corners stored apart, T-junctions, interpenetrating parts), tagged
structural, and a few props set down in its courtyard: the duck (a smooth scanned mesh), the laikago
chassis and a kuka arm link (CAD meshes with creases), untagged (rigid) or tagged field. Deterministic:
the same pybullet_data gives the same bytes.

Usage: python assets/monastery/build.py PYBULLET_DATA_DIR [-o assets/monastery/monastery.glb]
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import trimesh

from bake.formats import gltf
from bake.scene import add_mesh

#: (name, OBJ under pybullet_data, uniform scale, translation, tags): the props on the courtyard's open
#: ground (x in [-10, 0], z in [-5, 5], found by casting down from above).
PROPS = [
    ("duck", "duck.obj", 0.6, (-5.0, 0.0, 0.5), ["field"]),
    ("chassis", "laikago/chassis.obj", 2.5, (-8.0, 0.25, 3.0), []),
    ("arm_link", "kuka_iiwa/meshes/link_3.obj", 3.0, (-2.5, 0.0, -3.0), []),
]


def _obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """An OBJ's vertices and faces as stored (no merging, no normals), its parts concatenated."""
    loaded = trimesh.load(path, force="scene", process=False, skip_materials=True)
    verts, faces, off = [], [], 0
    for mesh in loaded.geometry.values():
        verts.append(np.asarray(mesh.vertices, np.float64))
        faces.append(np.asarray(mesh.faces, np.int64) + off)
        off += len(mesh.vertices)
    return np.concatenate(verts), np.concatenate(faces)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("pybullet_data", type=Path)
    ap.add_argument("-o", "--out", type=Path, default=Path(__file__).with_name("monastery.glb"))
    args = ap.parse_args()
    w = gltf.Writer()
    v, f = _obj(args.pybullet_data / "samurai_monastry.obj")
    add_mesh(w, "monastery", v, f, extras={"bake": {"tags": ["structural"]}})
    for name, rel, scale, at, tags in PROPS:
        v, f = _obj(args.pybullet_data / rel)
        v = (v - [v[:, 0].mean(), v[:, 1].min(), v[:, 2].mean()]) * scale + at  # standing on the ground
        add_mesh(w, name, v, f, extras={"bake": {"tags": tags}})
    args.out.write_bytes(w.glb())
    print(f"wrote {args.out}: {args.out.stat().st_size:,} bytes")


if __name__ == "__main__":
    main()
