"""occluders: welding and cleaning, the conservativeness check and its fix on a wall with a door, chunks,
the output files."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import trimesh

from bake import config, pipeline, tasks
from bake.formats import gltf
from bake.visibility import hzb
from bake.raytrace import rays
from bake.formats.gltf_validator import validate
from bake.occluders import chunks, select, simplify, weld
from bake.scene import load_level, vertex_normals
from conftest import box, grid, merge, write_level


def door_wall():
    """A 0.4 m thick wall, 8 x 3 m, with a 1 x 2.2 m door: three boxes in one mesh."""
    return merge(box((-4, 0, -0.2), (-0.5, 3, 0.2)), box((-0.5, 2.2, -0.2), (0.5, 3, 0.2)),
                 box((0.5, 0, -0.2), (4, 3, 0.2)))


def test_weld_merges_within_tolerance_and_drops_degenerate_duplicate_and_buried_faces():
    """Copies 1e-4 apart merge (1e-3 tolerance), 1e-2 apart do not; a triangle collapsed by the weld and a
    repeated triangle (other winding) go, and the weld says how far a vertex moved (1e-4; a chain of
    copies 8e-4 apart moves its last one 2.4e-3, beyond the tolerance); a box buried inside another box
    goes, the outer box stays."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1e-4, 0, 0], [0.01, 0, 0]], float)
    f = np.array([[0, 1, 2], [3, 1, 2], [0, 2, 1], [0, 3, 2], [4, 1, 2]])
    wv, wf, moved = weld.weld(v, f, 1e-3)
    assert len(wv) == 4 and len(wf) == 2  # [0,1,2] once, [4,1,2] kept; [0,3,2] collapsed
    assert moved == 1e-4
    chain = np.array([[0, 0, 0], [8e-4, 0, 0], [1.6e-3, 0, 0], [2.4e-3, 0, 0], [0, 1, 0], [1, 1, 0]])
    assert weld.weld(chain, np.array([[0, 5, 4], [3, 5, 4]]), 1e-3)[2] == 2.4e-3
    outer, inner = box((-1, -1, -1), (1, 1, 1)), box((-0.3, -0.3, -0.3), (0.3, 0.3, 0.3))
    mv, mf = merge(outer, inner)
    scene = rays.build_scene([(mv, mf, vertex_normals(mv, mf))])
    hidden = weld.buried(mv, mf, scene)
    assert not hidden[:12].any() and hidden[12:].all()


def test_conservativeness_check_finds_the_doorway_and_the_fix_removes_it(tmp_path):
    """An occluder that closes the doorway (the wall's outline as one slab, what a careless simplification
    makes of it) stands about half the doorway's width in front of the visual surface there: the check
    measures it. The stage's own simplification ends within the tolerance, and through the door, from three
    cameras, a crate behind the wall that the visual render shows is never culled by its occluders. (Points
    inside the closed wall, such as a mid-surface the simplifier may leave there, hide nothing and count 0.)"""
    v, f = door_wall()
    scene = rays.build_scene([(v, f, vertex_normals(v, f))])
    # The slab's front face over the doorway (z = 0.2, normal +z), where the visual surface is the jambs.
    pts = np.array([[x, y, 0.2] for x in (-0.2, 0.0, 0.2) for y in (0.5, 1.0, 1.5)])
    worst = simplify.front_distance(scene, pts, np.tile([0.0, 0.0, 1.0], (len(pts), 1)), 1.0).max()
    assert worst > 0.3
    inner = simplify.front_distance(scene, np.array([[-2.0, 1.5, 0.0]]), np.array([[0.0, 0.0, 1.0]]), 1.0)
    assert inner[0] == 0.0
    cv, cf = box((-0.3, 0.0, -3.3), (0.3, 0.6, -2.7))
    gv, gf = box((-10, -0.1, -10), (10, 0.0, 10))
    objs = [{"name": "wall", "vertices": v, "faces": f, "tags": ["structural"]},
            {"name": "ground", "vertices": gv, "faces": gf, "tags": ["structural"]},
            {"name": "crate", "vertices": cv, "faces": cf}]
    level = write_level(tmp_path / "door.glb", objs)
    off = {"receivers": []}
    cfg = config.Config(stages={"vertex_ao": off, "lightmap_ao": off, "ao_fields": off, "character_ao": off,
                                "occluders": {"conservative_tolerance": 0.05}})
    rep = pipeline.run(pipeline.make_plan(load_level(level, cfg.tags), cfg, tmp_path / "out"))
    st = rep["stages"]["occluders"]["objects"][0]
    assert st["worst_violation"] <= 0.05
    print(f"door wall: a slab over the doorway stands {worst:.3f} m in front; the stage's worst "
          f"{st['worst_violation']:.4f} m (tolerance 0.05), {st['triangles_after']} of {st['triangles_before']} triangles")
    doc = gltf.read(tmp_path / "out" / "occluders" / "occluders.glb")
    prim = doc.json["meshes"][0]["primitives"][0]
    ov = gltf.accessor(doc, prim["attributes"]["POSITION"]).astype(np.float64)
    of = gltf.accessor(doc, prim["indices"]).astype(np.int64).reshape(-1, 3)
    crate_box = np.array([[cv.min(axis=0), cv.max(axis=0)]])
    w, h = 128, 64
    proj = hzb.perspective(math.radians(60), w / h, 0.05)
    visual = tasks.occluder_scene(load_level(level).objects)
    for x in (-0.3, 0.0, 0.3):
        view = hzb.look_at([x, 1.0, 4.0], [0.0, 0.3, -3.0])
        _, ids = hzb.render(visual, view, proj, w, h, 0.05)
        crate_faces = np.arange(len(f) + len(gf), len(f) + len(gf) + len(cf))
        assert np.isin(ids, crate_faces).any(), "the crate is visible through the door"
        occ = rays.build_scene([(ov, of, vertex_normals(ov, of))])
        depth, _ = hzb.render(occ, view, proj, w, h, 0.05)
        assert hzb.test_aabbs(hzb.build_pyramid(depth), view, proj, crate_box, 0.05, margin=0.05)[0]


def test_triangles_the_simplifier_left_as_they_were_skip_the_surface_samples():
    """A triangle of the input, in any turn of its corners, is recognised as left as it was (reversed
    winding or other corners are not): after a weld that moved nothing, its samples would measure the
    visual surface itself. On the door wall the exact simplification leaves every triangle as it was:
    checked at every sample (a weld move of a quarter of the tolerance or more), the check's false alarm
    on some of them keeps their parts whole (tries 0); after a weld that moved 1e-4 none is sampled, every
    part passes at its first try, and the triangles are the same ones."""
    faces = np.array([[0, 1, 2], [2, 3, 0], [4, 5, 6]])
    simple = np.array([[1, 2, 0], [0, 3, 2], [4, 5, 6], [0, 2, 3]])
    np.testing.assert_array_equal(simplify._kept_as_they_were(simple, faces), [True, False, True, True])
    v, f = door_wall()
    scene = rays.build_scene([(v, f, vertex_normals(v, f))])
    part = weld.parts(f, len(v))
    runs = {moved: simplify.simplify(v, f, part, scene, 0.05, welded=moved) for moved in (1e-4, 0.0125, np.inf)}
    assert (runs[np.inf].tries == 0).any() and np.array_equal(runs[0.0125].tries, runs[np.inf].tries)
    assert (runs[1e-4].tries == 1).all() and runs[1e-4].violation.max() == 0.0
    same = [np.sort(np.sort(r.faces, axis=1), axis=0) for r in (runs[1e-4], runs[np.inf])]
    np.testing.assert_array_equal(*[np.unique(x, axis=0) for x in same])


def test_chunks_are_k_triangles_compact_and_padded():
    """Chunk k is triangles [Kk, K(k+1)); the last is padded with degenerate triangles; bounds hold their
    triangles; Morton order makes the chunks far more compact than the input order (under a tenth of
    the bounds volume on a sphere shell)."""
    m = trimesh.creation.icosphere(subdivisions=4)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    rng = np.random.default_rng(0)
    f = f[rng.permutation(len(f))[:5000]]
    padded, bounds, pad = chunks.chunk(v, f, 128)
    assert len(padded) % 128 == 0 and pad == len(padded) - len(f) == (-5000) % 128
    assert (padded[-pad:, 0] == padded[-pad:, 1]).all() and (padded[-pad:, 1] == padded[-pad:, 2]).all()
    assert sorted(map(tuple, np.sort(padded[:len(f)], axis=1))) == sorted(map(tuple, np.sort(f, axis=1)))
    for c, b in enumerate(bounds):
        pts = v[padded[c * 128:(c + 1) * 128].ravel()]
        assert (pts >= b[0] - 1e-12).all() and (pts <= b[1] + 1e-12).all()
    vol = np.prod(bounds[:, 1] - bounds[:, 0], axis=1).sum()
    naive = sum(np.prod(np.ptp(v[f[i:i + 128].ravel()], axis=0)) for i in range(0, len(f), 128))
    assert vol < 0.1 * naive  # measured 0.07


def test_occluder_files(tmp_path):
    """occluders.glb passes the Khronos validator; occluders.json has K, the chunk count and bounds, the
    sources, the triangle counts and the measured worst violation with its tolerance; no_occluder keeps an
    object out and occluder brings one in (every piece kept, `select: false`: the files are the subject)."""
    v, f = door_wall()
    bv, bf = box((5, 0, 0), (6, 1, 1))
    pv, pf = box((-6, 0, 0), (-5, 1, 1))
    level = write_level(tmp_path / "l.glb", [
        {"name": "wall", "vertices": v, "faces": f, "tags": ["structural"]},
        {"name": "hidden_wall", "vertices": bv, "faces": bf, "tags": ["structural", "no_occluder"]},
        {"name": "statue", "vertices": pv, "faces": pf, "tags": ["occluder"]}])
    off = {"receivers": []}
    cfg = config.Config(stages={"vertex_ao": off, "lightmap_ao": off, "ao_fields": off, "character_ao": off,
                                "occluders": {"chunk_triangles": 16, "select": False}})
    pipeline.run(pipeline.make_plan(load_level(level, cfg.tags), cfg, tmp_path / "out"))
    meta = json.loads((tmp_path / "out" / "occluders" / "occluders.json").read_text())
    assert meta["sources"] == ["wall", "statue"] and meta["chunk_triangles"] == 16
    assert meta["chunks"] == len(meta["chunk_bounds"]) and meta["worst_violation"] <= meta["conservative_tolerance"]
    assert validate(tmp_path / "out" / "occluders" / "occluders.glb")["issues"]["numErrors"] == 0
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert "occluders/occluders.glb" in manifest["files"]


def test_weld_tolerance_too_large_for_a_tiny_level_is_clamped_with_a_warning(tmp_path):
    """A door wall a thousandth of the size (8 mm across) with the default 1 mm weld tolerance: welded
    within 1e-3 of its extent instead, with a warning, and still baked (every piece kept: alone, the wall
    hides nothing from the sample views, `test_a_level_with_nothing_worth_occluding_gets_an_empty_set`)."""
    v, f = door_wall()
    level = write_level(tmp_path / "t.glb", [{"name": "wall", "vertices": v * 1e-3, "faces": f,
                                              "tags": ["structural"]}])
    off = {"receivers": []}
    cfg = config.Config(stages={"vertex_ao": off, "lightmap_ao": off, "ao_fields": off, "character_ao": off,
                                "occluders": {"select": False}})
    rep = pipeline.run(pipeline.make_plan(load_level(level, cfg.tags), cfg, tmp_path / "out"))
    assert any("weld_tolerance 0.001 is large" in w for w in rep["warnings"])
    assert rep["stages"]["occluders"]["objects"][0]["triangles_after"] > 0


def _occluders(tmp_path, objects, **settings):
    tmp_path.mkdir(parents=True, exist_ok=True)
    level = write_level(tmp_path / "level.glb", objects)
    off = {"receivers": []}
    cfg = config.Config(stages={"vertex_ao": off, "lightmap_ao": off, "ao_fields": off, "character_ao": off,
                                "occluders": settings})
    rep = pipeline.run(pipeline.make_plan(load_level(level, cfg.tags), cfg, tmp_path / "out"))
    return rep["stages"]["occluders"]["objects"][0], rep


def test_a_level_with_nothing_worth_occluding_gets_an_empty_set(tmp_path):
    """A single huge ground plane hides nothing from eye height (it is the last surface along every ray):
    the stage writes an empty occluder set, occluders.json saying why and no occluders.glb, warns, and
    `bake validate` says visibility was not checked."""
    from bake import validate as validate_mod

    gv, gf, gn = grid(8, -500.0, 500.0, -500.0, 500.0)
    gv = gv[:, [0, 2, 1]]  # the ground in xz, y up
    row, rep = _occluders(tmp_path, [{"name": "ground", "vertices": gv, "faces": gf[:, [0, 2, 1]],
                                      "tags": ["structural"]}])
    assert row["triangles_after"] == 0 and row["views"] > 0 and row["pieces_selected"] == 0
    meta = json.loads((tmp_path / "out" / "occluders" / "occluders.json").read_text())
    assert meta["chunks"] == 0 and "hides anything" in meta["empty"]
    assert not (tmp_path / "out" / "occluders" / "occluders.glb").exists()
    assert any("occluder set is empty" in w for w in rep["warnings"])
    report = validate_mod.validate(tmp_path / "out", 8, 0)
    assert report.errors == 0 and any(m["code"] == "NO_OCCLUDERS" for m in report.messages)


def _pieces(*meshes):
    """Vertices, faces and the piece of each face of meshes merged (a piece per mesh), and their ray scene."""
    v, f = merge(*meshes)
    piece = np.repeat(np.arange(len(meshes)), [len(m[1]) for m in meshes])
    return v, f, piece, rays.build_scene([(v, f, vertex_normals(v, f))])


def test_critical_pixels_value_what_lets_the_hzb_see_farther():
    """From 12 m in front (one view, 16-pixel tiles): a wall before a far building is critical (without it
    the tiles it fills see the building, farther); a 0.3 m ornament on the wall's face is not (behind it
    is the wall, no farther than its tile's farthest depth); the building, the last surface, is not."""
    wall, ornament = box((-6, 0, -0.1), (6, 4, 0.1)), box((-0.15, 1.85, 0.1), (0.15, 2.15, 0.4))
    building = box((-15, 0, -30), (15, 12, -20))
    v, f, piece, scene = _pieces(wall, ornament, building)
    view = hzb.look_at((0.0, 2.0, 12.0), (0.0, 2.0, 0.0))
    critical, seen = select.critical_pixels(scene, piece, [view], 16)
    # Every pixel of a 16 x 16 tile that shows only the wall is critical: the building behind is farther.
    w, h = select.SIZE
    tiles = (seen.first[0].reshape(h, w)[:h // 16 * 16, :w // 16 * 16] == 0).reshape(h // 16, 16, w // 16, 16)
    walled = int(tiles.all(axis=(1, 3)).sum()) * 256
    assert walled > 0 and critical[0] >= walled and critical[1] == 0 and critical[2] == 0
    assert (seen.first[0] == 1).sum() >= 4  # the ornament is seen, just not critical


def test_filling_adds_what_opens_a_hole_onto_a_surface():
    """Nothing kept: the fill adds the wall (its pixels would see the building behind it, a surface between
    the tile's depth and the sky) and not the building (nothing lies behind it); kept, nothing is added."""
    wall, building = box((-6, 0, -0.1), (6, 4, 0.1)), box((-15, 0, -30), (15, 12, -20))
    v, f, piece, scene = _pieces(wall, building)
    views = [hzb.look_at((x, 2.0, 12.0), (0.0, 2.0, 0.0)) for x in (-3.0, 0.0, 3.0)]
    _, seen = select.critical_pixels(scene, piece, views, 16)
    cost = np.bincount(piece)
    none = np.zeros(2, bool)
    assert select.fill_holes(scene, v, f, piece, none, cost, 1.0, views, seen).tolist() == [True, False]
    wall_only = np.array([True, False])
    assert select.fill_holes(scene, v, f, piece, wall_only, cost, 1.0, views, seen).tolist() == [True, False]


def test_the_best_per_triangle_come_first():
    """A piece hiding 100 pixels with 2 triangles ranks above one hiding 1,000 with 200; the share counts
    pixels; a piece hiding nothing is never kept."""
    critical, triangles = np.array([1000, 100, 0, 20]), np.array([200, 2, 2, 2])
    assert select.best_per_triangle(critical, triangles, 1.0).tolist() == [True, True, False, True]
    assert select.best_per_triangle(critical, triangles, 0.1).tolist() == [False, True, False, True]


def test_choosing_keeps_what_hides_and_drops_the_rest(tmp_path):
    """On a ground: a thin two-sided wall (hides the ground behind it) is kept; a box wholly inside a bigger
    box is dropped (never the first surface); the ground itself is dropped. The whole scene 1e5 from the
    origin chooses the same."""
    gv, gf, _ = grid(10, -20.0, 20.0, -20.0, 20.0)
    ground = {"name": "ground", "vertices": gv[:, [0, 2, 1]], "faces": gf[:, [0, 2, 1]], "tags": ["structural"]}
    wv, wf = box((-6, 0, 4.95), (6, 3, 5.05))
    ov, of = box((6, 0, -6), (10, 3, -2))
    iv, i_f = box((7, 1, -5), (9, 2, -3))
    objs = [ground, {"name": "wall", "vertices": wv, "faces": wf, "tags": ["structural"]},
            {"name": "outer", "vertices": ov, "faces": of, "tags": ["structural"]},
            {"name": "inner", "vertices": iv, "faces": i_f, "tags": ["structural"]}]
    rows = []
    for shift in (0.0, 1e5):
        moved = [{**o, "vertices": o["vertices"] + [shift, 0.0, shift]} for o in objs]
        row, _ = _occluders(tmp_path / str(shift), moved)
        rows.append(row)
        assert row["pieces"] == 4 and row["pieces_selected"] == 2  # the wall and the outer box
        assert 0 < row["triangles_after"] <= 24 and row["worst_violation"] <= row["tolerance"]
    assert rows[0]["triangles_after"] == rows[1]["triangles_after"]


MONASTERY = Path(__file__).resolve().parents[1] / "assets" / "monastery" / "monastery.glb"


def test_a_level_nobody_here_modelled_gets_safe_occluders(tmp_path):
    """The samurai monastery from pybullet_data (assets/monastery/build.py: one 125k-triangle OBJ without
    normals, T-junctions, interpenetrating parts, open shells) with three third-party props: with
    `select_share: 0.8` the occluders stage keeps under a twentieth of the triangles, proven within the
    tolerance, and `bake validate` finds no false cull and at least 0.9 of the culls of the sources
    themselves (16 cameras here; 64 and the independent benchmark in docs/measurements.md)."""
    from bake import validate as validate_mod

    off = {"receivers": []}
    cfg = config.load(Path(__file__).resolve().parents[1] / "pipeline.yaml", set(pipeline.STAGES))
    cfg = config.Config(cfg.tags, {"vertex_ao": off, "lightmap_ao": off, "ao_fields": off, "character_ao": off,
                                   "occluders": {"select_share": 0.8}})
    rep = pipeline.run(pipeline.make_plan(load_level(MONASTERY, cfg.tags), cfg, tmp_path), 2)
    row = rep["stages"]["occluders"]["objects"][0]
    assert row["triangles_before"] > 120_000 and row["triangles_after"] * 20 < row["triangles_before"]
    assert row["worst_violation"] <= row["tolerance"] and row["pieces_selected"] < row["pieces"]
    report = validate_mod.validate(tmp_path, 16, 0)
    print(f"monastery: {row['triangles_before']} -> {row['triangles_after']} triangles in {row['seconds']:.1f} s; "
          f"validate {report.figures}")
    assert report.errors == 0 and report.figures["false_culls"] == 0 and report.figures["power"] >= 0.9


def test_occluders_are_byte_identical_whatever_the_thread_count(tmp_path):
    """The proof and the buried probe run in blocks on every thread: the occluder files do not depend on it."""
    v, f = door_wall()
    gv, gf, _ = grid(12, -10.0, 10.0, -10.0, 10.0)
    cv, cf = box((-0.3, 0.0, -3.3), (0.3, 0.6, -2.7))
    objs = [{"name": "wall", "vertices": v, "faces": f, "tags": ["structural"]},
            {"name": "ground", "vertices": gv[:, [0, 2, 1]], "faces": gf[:, [0, 2, 1]], "tags": ["structural"]},
            {"name": "crate", "vertices": cv, "faces": cf}]
    level = write_level(tmp_path / "level.glb", objs)
    off = {"receivers": []}
    cfg = config.Config(stages={"vertex_ao": off, "lightmap_ao": off, "ao_fields": off, "character_ao": off,
                                "occluders": {"simplify": "bounded"}})
    for jobs in (1, 2):
        pipeline.run(pipeline.make_plan(load_level(level, cfg.tags), cfg, tmp_path / str(jobs)), jobs)
    for name in ("occluders.glb", "occluders.json"):
        assert (tmp_path / "1" / "occluders" / name).read_bytes() == (tmp_path / "2" / "occluders" / name).read_bytes()


def test_inner_boxes_lie_inside_their_solids_and_cover_their_silhouettes():
    """A 48-sided column (radius 0.3, 3 tall) gets a box inside it (every corner within the radius) covering
    at least MIN_COVER of its bounds seen along each axis; an L-shaped solid's box stays in the L (no corner
    in the notch); a block split by a slot 0.12 wide that no lattice point falls in grows a box across the
    slot, which the proof refuses from a view through the slot (surface samples miss it); a bounds with no
    solid in it gets none."""
    from bake.occluders import proxies

    column = trimesh.creation.cylinder(radius=0.3, height=3.0, sections=48)
    column.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [1, 0, 0]))
    column.apply_translation([2.0, 1.5, 0.0])
    lv, lf = merge(box((-2, 0, -1), (0, 1, 1)), box((-2, 1, -1), (-1, 3, 1)))  # an L in x-y, notch at x > -1, y > 1
    slotted = merge(box((-1, 0, 4), (0.1, 2, 6)), box((0.22, 0, 4), (1, 2, 6)))  # lattice x: ..., 0, 0.286, ...
    v, f = merge((np.asarray(column.vertices), np.asarray(column.faces)), (lv, lf), slotted)
    scene = rays.build_scene([(v, f, vertex_normals(v, f))])
    bounds = np.array([[[1.7, 0.0, -0.3], [2.3, 3.0, 0.3]], [[-2, 0, -1], [0, 3, 1]], [[-1, 0, 4], [1, 2, 6]],
                       [[5, 0, 5], [6, 1, 6]]])
    through = [hzb.look_at(np.array([0.16, 1.0, 12.0]), np.array([0.16, 1.0, 0.0]))]
    boxes, ok = proxies.inner_boxes(scene, bounds, 0.05)
    assert ok[0] and ok[2] and not ok[3]  # the samples alone miss the slot
    boxes, ok = proxies.inner_boxes(scene, bounds, 0.05, 1, through)
    assert ok[0] and not ok[2] and not ok[3]
    assert boxes[2, 0, 0] < 0.1 and boxes[2, 1, 0] > 0.22  # it did grow across the slot
    corners = np.stack(np.meshgrid(*boxes[0].T, indexing="ij"), -1).reshape(-1, 3)
    assert (np.hypot(corners[:, 0] - 2.0, corners[:, 2]) <= 0.3 + 1e-9).all()
    size = boxes[0, 1] - boxes[0, 0]
    assert size[0] * size[2] >= proxies.MIN_COVER * 0.36 and size[1] >= proxies.MIN_COVER * 3.0
    lo, hi = boxes[1]
    assert not (hi[0] > -1 + 1e-9 and hi[1] > 1 + 1e-9)  # not reaching into the notch


def test_closed_detail_occludes_as_its_inner_box(tmp_path):
    """A balustrade of 40 columns (48 sides each) before a ground: the columns are offered their inner boxes
    (all but those a sample view refuses: one whose near plane cuts into a column sees the box from inside),
    the occluders cost 12 triangles a column instead of 96+, and `bake validate` finds no false cull."""
    from bake import validate as validate_mod

    gv, gf, _ = grid(10, -20.0, 20.0, -20.0, 20.0)
    objs = [{"name": "ground", "vertices": gv[:, [0, 2, 1]], "faces": gf[:, [0, 2, 1]], "tags": ["structural"]}]
    parts = []
    for k in range(40):
        c = trimesh.creation.cylinder(radius=0.2, height=2.0, sections=48)
        c.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [1, 0, 0]))
        c.apply_translation([-10 + 0.5 * k, 1.0, 0.0])
        parts.append((np.asarray(c.vertices), np.asarray(c.faces)))
    cv, cf = merge(*parts)
    objs.append({"name": "balustrade", "vertices": cv, "faces": cf, "tags": ["structural"]})
    crates = [box((x, 0, -3), (x + 0.5, 0.5, -2.5)) for x in np.linspace(-9, 9, 10)]
    objs += [{"name": f"crate_{k}", "vertices": bv, "faces": bf} for k, (bv, bf) in enumerate(crates)]
    row, _ = _occluders(tmp_path, objs)
    assert row["proxies_offered"] >= 36 and row["proxies"] > 0 and row["worst_violation"] <= row["tolerance"]
    report = validate_mod.validate(tmp_path / "out", 16, 0)
    assert report.errors == 0 and report.figures["false_culls"] == 0
    plain, _ = _occluders(tmp_path / "plain", objs, proxies=False)
    assert plain["proxies"] == 0 and 2 * row["triangles_after"] < plain["triangles_after"]
