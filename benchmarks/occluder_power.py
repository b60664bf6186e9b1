"""What an occluder mesh is worth, measured independently of the occluders stage and of `bake.visibility.hzb`: from
seeded eye-height cameras (its own placement, its own pinhole rays, straight embreex renders), an object
is culled when its box lies behind the occluder depth over its whole screen rectangle (the most any HZB
can cull); power = objects the occluders cull / objects the occluder sources (the structural objects'
visual mesh) cull as their own occluder; a false cull is a culled object with a pixel in the visual ID
buffer of the whole level.

Power is given over all objects and over those at least 1 m across (bounds diagonal): with `--parts`
every quad of a mesh stored face by face is an object, and the culls of those tiny ones by tiny
occluders (a quad behind a baluster) weigh as much as a building's.

Rows: a baked OUT's occluders.glb (`--out`, repeatable), the structural parts whose bounds diagonal is at
least 8 m untouched, and those parts simplified to a quarter by plain QEM (fast-simplification), all of
the level LEVEL's structural objects.

Usage: python benchmarks/occluder_power.py [LEVEL] [--out OUT]... [--cameras 24] [--size 320 180]
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import fast_simplification
import numpy as np
from embreex import rtcore_scene as rtcs
from embreex.mesh_construction import TriangleMesh
from scipy import sparse
from scipy.sparse import csgraph

from bake import config, registry
from bake.formats import gltf
from bake.scene import load_level

FOV = math.radians(60.0)
NEAR = 0.05
EYE = 1.7


class Scene:
    def __init__(self, vertices, faces):
        self.centre = (vertices.min(0) + vertices.max(0)) / 2
        self.scene = rtcs.EmbreeScene()
        TriangleMesh(self.scene, (vertices - self.centre).astype(np.float32), faces.astype(np.int32))

    def cast(self, origins, dirs):
        out = self.scene.run((origins - self.centre).astype(np.float32), dirs.astype(np.float32),
                             query="INTERSECT", output=1)
        return np.where(out["primID"] >= 0, out["tfar"], np.inf), out["primID"]


def cameras(visual: Scene, lo, hi, count, rng):
    """(eye, forward, right, up) at eye height over the lowest surface, away from the level's edges."""
    out = []
    while len(out) < count:
        x, z = rng.uniform(lo[0] * 0.8 + hi[0] * 0.2, lo[0] * 0.2 + hi[0] * 0.8), \
            rng.uniform(lo[2] * 0.8 + hi[2] * 0.2, lo[2] * 0.2 + hi[2] * 0.8)
        t, _ = visual.cast(np.array([[x, hi[1] + 1, z]]), np.array([[0.0, -1.0, 0.0]]))
        if not np.isfinite(t[0]) or hi[1] + 1 - t[0] > lo[1] + 0.3:
            continue  # on a roof or off the level
        eye = np.array([x, lo[1] + EYE, z])
        yaw, pitch = rng.uniform(0, 2 * math.pi), math.radians(rng.uniform(-10, 10))
        fwd = np.array([math.cos(pitch) * math.sin(yaw), math.sin(pitch), math.cos(pitch) * math.cos(yaw)])
        right = np.cross(fwd, [0.0, 1.0, 0.0])
        right /= np.linalg.norm(right)
        out.append((eye, fwd, right, np.cross(right, fwd)))
    return out


def view_depth(scene: Scene, cam, w, h):
    """(view depth (h, w) along the forward axis, +inf where nothing is hit; primID (h, w))."""
    eye, fwd, right, up = cam
    ty = math.tan(FOV / 2)
    tx = ty * w / h
    u = ((np.arange(w) + 0.5) / w * 2 - 1) * tx
    v = (1 - (np.arange(h) + 0.5) / h * 2) * ty
    U, V = np.meshgrid(u, v)
    d = fwd + U.ravel()[:, None] * right + V.ravel()[:, None] * up
    cos = 1 / np.linalg.norm(d, axis=1)
    d *= cos[:, None]
    t, prim = scene.cast(np.repeat(eye[None], len(d), 0) + d * (NEAR / cos)[:, None], d)
    return ((t + NEAR / cos) * cos).reshape(h, w), prim.reshape(h, w)


def culled(depth, cam, boxes, w, h, margin=0.0):
    """Per box (n, 2, 3): behind the depth buffer, by more than `margin` (the occluders' conservative
    tolerance, as the runtime test takes it), over its whole screen rectangle (boxes crossing the near
    plane, or off screen, are not culled)."""
    eye, fwd, right, up = cam
    ty = math.tan(FOV / 2)
    tx = ty * w / h
    corners = np.stack([np.stack([boxes[:, i >> 2 & 1, 0], boxes[:, i >> 1 & 1, 1], boxes[:, i & 1, 2]], 1)
                        for i in range(8)], 1) - eye
    z = corners @ fwd
    out = np.zeros(len(boxes), bool)
    ok = (z > NEAR).all(axis=1)
    px = (corners @ right) / np.where(z > 0, z, 1) / tx
    py = (corners @ up) / np.where(z > 0, z, 1) / ty
    x0 = np.floor((px.min(1) + 1) / 2 * w).astype(int)
    x1 = np.floor((px.max(1) + 1) / 2 * w).astype(int)
    y0 = np.floor((1 - py.max(1)) / 2 * h).astype(int)
    y1 = np.floor((1 - py.min(1)) / 2 * h).astype(int)
    for k in np.flatnonzero(ok & (x1 >= 0) & (x0 < w) & (y1 >= 0) & (y0 < h)):
        rect = depth[max(y0[k], 0):min(y1[k], h - 1) + 1, max(x0[k], 0):min(x1[k], w - 1) + 1]
        out[k] = z[k].min() > rect.max() + margin
    return out


def evaluate(occ_v, occ_f, visual: Scene, face_owner, boxes, cams, w, h, visual_culls, margin, big):
    """(culls, culls of the `big` boxes, false culls) of an occluder mesh over the cameras."""
    occ = Scene(occ_v, occ_f) if len(occ_f) else None
    n_culled, n_big, false = 0, 0, 0
    for cam, own in zip(cams, visual_culls):
        _, prim = view_depth(visual, cam, w, h)
        seen = np.zeros(len(boxes), bool)
        seen[np.unique(face_owner[prim[prim >= 0]])] = True
        if occ is None:
            continue
        depth, _ = view_depth(occ, cam, w, h)
        c = culled(depth, cam, boxes, w, h, margin)
        n_culled += int(c.sum())
        n_big += int((c & big).sum())
        false += int((c & seen).sum())
    return n_culled, n_big, false


def parts(v, f):
    graph = sparse.coo_matrix((np.ones(3 * len(f)), (np.repeat(np.arange(len(f)), 3), len(f) + f.ravel())),
                              shape=(len(f) + len(v),) * 2)
    return csgraph.connected_components(graph, directed=False)[1][:len(f)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("level", type=Path, nargs="?", default=Path("assets/market/market.glb"))
    ap.add_argument("--out", type=Path, action="append", default=[])
    ap.add_argument("--cameras", type=int, default=24)
    ap.add_argument("--size", type=int, nargs=2, default=[320, 180])
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--margin", type=float, default=0.05, help="depth margin of the cull test, every row "
                    "(the occluders' conservative_tolerance)")
    ap.add_argument("--parts", action="store_true", help="cull the connected parts of the level (one big OBJ), "
                    "every part structural, instead of its objects")
    args = ap.parse_args()
    cfg = config.load(Path("pipeline.yaml"), set(registry.STAGES))
    if args.parts:
        cfg = config.Config({"structural": ["*"]}, {})
    level = load_level(args.level, cfg.tags)
    objs = level.objects
    offsets = np.cumsum([0] + [len(o.vertices) for o in objs[:-1]])
    vis_v = np.concatenate([o.vertices for o in objs])
    vis_f = np.concatenate([o.faces + off for o, off in zip(objs, offsets)])
    face_owner = np.repeat(np.arange(len(objs)), [len(o.faces) for o in objs])
    boxes = np.stack([[o.vertices.min(0), o.vertices.max(0)] for o in objs])
    if args.parts:
        face_owner = parts(vis_v, vis_f)
        boxes = np.stack([[vis_v[vis_f[face_owner == p].ravel()].min(0), vis_v[vis_f[face_owner == p].ravel()].max(0)]
                          for p in range(face_owner.max() + 1)])
    visual = Scene(vis_v, vis_f)
    w, h = args.size
    cams = cameras(visual, vis_v.min(0), vis_v.max(0), args.cameras, np.random.default_rng(args.seed))
    structural = [o for o in objs if "structural" in o.tags]
    s_off = np.cumsum([0] + [len(o.vertices) for o in structural[:-1]])
    sv = np.concatenate([o.vertices for o in structural])
    sf = np.concatenate([o.faces + off for o, off in zip(structural, s_off)])
    # The reference: the occluder sources (the structural objects) as their own occluder.
    sources = Scene(sv, sf)
    # Objects at least a metre across: what a level's objects are, where the parts of one OBJ are not.
    big_box = np.linalg.norm(boxes[:, 1] - boxes[:, 0], axis=1) >= 1.0
    visual_culls, vc, vc_big, everything = [], 0, 0, 0
    for cam in cams:
        c = culled(view_depth(sources, cam, w, h)[0], cam, boxes, w, h)
        visual_culls.append(c)
        vc += int(c.sum())
        vc_big += int((c & big_box).sum())
        everything += int(culled(view_depth(visual, cam, w, h)[0], cam, boxes, w, h).sum())
    rows = []
    for out in args.out:
        doc = gltf.read(out / "occluders" / "occluders.glb")
        prim = doc.json["meshes"][0]["primitives"][0]
        ov = gltf.accessor(doc, prim["attributes"]["POSITION"]).astype(np.float64)
        of = gltf.accessor(doc, prim["indices"]).astype(np.int64).reshape(-1, 3)
        of = of[(of[:, 0] != of[:, 1]) | (of[:, 1] != of[:, 2])]  # chunk padding
        rows.append((f"occluders stage ({out})", ov, of))
    rows.append(("all structural objects, untouched", sv, sf))
    label = parts(sv, sf)
    big = np.zeros(len(sf), bool)
    for p in np.unique(label):
        pts = sv[sf[label == p].ravel()]
        big[label == p] = np.linalg.norm(np.ptp(pts, axis=0)) >= 8.0
    rows.append(("structural parts with diagonal >= 8 m, untouched", sv, sf[big]))
    qv, qf = fast_simplification.simplify(sv, sf[big], target_reduction=0.75)
    rows.append(("those parts, plain QEM to 1/4", np.asarray(qv, np.float64), np.asarray(qf, np.int64)))
    print(f"{args.level}: {len(objs)} objects, {len(sf):,} structural triangles, {len(cams)} cameras {w}x{h}; "
          f"{vc} culls with the structural objects as their own occluder (power 1), {everything} with the whole "
          f"visual mesh (props too)")
    print(f"{'occluder mesh':<58} {'triangles':>10} {'fewer':>7} {'power':>6} {'>= 1 m':>6} {'false culls':>11}")
    for name, ov, of in rows:
        n, n_big, false = evaluate(ov, of, visual, face_owner, boxes, cams, w, h, visual_culls, args.margin, big_box)
        print(f"{name:<58} {len(of):>10,} {len(sf) / max(len(of), 1):>6.1f}x {n / max(vc, 1):>6.2f} "
              f"{n_big / max(vc_big, 1):>6.2f} {false:>11}")


if __name__ == "__main__":
    main()
