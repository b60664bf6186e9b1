"""lightmap_ao against exact form factors, texel by texel, through the real pipeline (xatlas, Embree, EXR, glTF)."""
from __future__ import annotations

import json
import shutil
import struct
import zlib

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from bake.ao import analytic, estimator, sampling
from bake.raytrace import rays
from bake.formats import gltf, images
from bake import pipeline
from bake.formats.gltf_validator import validate
from bake.lightmaps import charts, stage as lightmap_ao
from conftest import assert_within_error, bake_lightmaps, footprint_means, grid, quad, read_lightmapped

#: Half-float rounding of an EXR value in [0, 1]: at most half a unit in the last place at 1, 2^-11 / 2.
HALF = 2.0 ** -12
#: Share of a texel's value range the k x k grid mean of its footprint may miss at k = 24: the grid cells the
#: footprint's edge cuts are at most 4k of k^2, each off by less than the texel's range (4/24 < 0.2). An
#: estimate, not a bound (a texel's range is itself sampled), so the check also takes twice the change of
#: the grid mean from k = 12 to k = 24 where that is larger.
GRID = 0.2

NO_LIGHTMAP = {"lightmap_ao": {"receivers": []}}


def read_png16(data: bytes) -> np.ndarray:
    """Values in [0, 1] (h, w) of a 16-bit grayscale, filter-0 PNG as `png16_bytes` writes it."""
    pos, idat, size = 8, b"", None
    while pos < len(data):
        n, kind = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + n]
        if kind == b"IHDR":
            size = struct.unpack(">II", body[:8])
        elif kind == b"IDAT":
            idat += body
        pos += 12 + n
    w, h = size
    rows = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, 2 * w + 1)
    if rows[:, 0].any():
        raise ValueError("PNG rows use a filter other than 0")
    return rows[:, 1:].copy().view(">u2").astype(np.float64) / 65535.0


def _sphere(centre, r=1.0, subdivisions=4):
    s = trimesh.creation.icosphere(subdivisions, radius=r)
    return {"name": "sphere", "vertices": s.vertices + centre, "faces": s.faces, "tags": ["structural"],
            "settings": NO_LIGHTMAP}


def _inscribed_radius(obj) -> float:
    v = obj["vertices"] - obj["vertices"].mean(axis=0)
    a, b, c = (v[obj["faces"][:, k]] for k in range(3))
    n = np.cross(b - a, c - a)
    return float(np.min(np.abs(np.einsum("ij,ij->i", n, a)) / np.linalg.norm(n, axis=1)))


def _check_against(lm, exact_lo, exact_hi, what):
    """Every valid texel's value within its error of the footprint mean of the exact AO, whose interval
    widens by the grid quadrature's share of the texel's range and the half-float rounding."""
    mean_lo, min_lo, max_lo = footprint_means(lm, exact_lo)
    mean_hi, min_hi, max_hi = footprint_means(lm, exact_hi)
    coarse_lo, coarse_hi = footprint_means(lm, exact_lo, k=12)[0], footprint_means(lm, exact_hi, k=12)[0]
    valid = ~np.isnan(mean_lo) & ~(lm.flags.ravel()[lm.result.texels] & lightmap_ao.INVALID).astype(bool)
    valid &= ~np.isnan(coarse_lo)
    slack = np.maximum(GRID * np.maximum(max_lo - min_lo, max_hi - min_hi),
                       2 * np.maximum(np.abs(mean_lo - coarse_lo), np.abs(mean_hi - coarse_hi))) + HALF
    lo, hi = mean_lo[valid] - slack[valid], mean_hi[valid] + slack[valid]
    rmse = assert_within_error(lm.value[valid], lm.se[valid], lm.samples[valid], lo, hi, what)
    assert valid.sum() > 0.9 * len(valid)
    return rmse


@pytest.mark.parametrize("height,offset", [(2.0, 0.0), (0.5, 0.0), (2.0, 1e5)],
                         ids=["above_horizon", "horizon_crossing", "far_from_origin"])
def test_sphere_over_plane(tmp_path, height, offset):
    """Ground texels under a unit sphere at `height` (the foundation's scene, as a lightmap): each texel is
    the mean AO over its footprint. Tessellation bounds as in tests/test_vertex_ao.py: 1 - F(r) <= AO <=
    1 - F(r_in). Also 1e5 units from the origin, where float32 keeps 8 mm."""
    shift = np.array([offset, 0.0, 0.0])
    centre = np.array([0.0, 0.0, height]) + shift
    sphere = _sphere(centre)
    r_in = _inscribed_radius(sphere)
    v, f, n = grid(12, -5.0, 5.0, -5.0, 5.0)
    plan, rep = bake_lightmaps(tmp_path, [{"name": "ground", "vertices": v + shift, "faces": f, "normals": n,
                                           "tags": ["structural"]}, sphere], samples=256, texels_per_unit=3)
    lm = read_lightmapped(tmp_path / "out", plan, "ground")

    def ao(radius):
        def fn(p):
            # Points inside the sphere are no part of a texel's value (their rays are left out): NaN.
            to_c = centre - p
            d = np.linalg.norm(to_c, axis=1)
            out = np.full(len(p), np.nan)
            outside = d > 1.0
            out[outside] = 1.0 - analytic.sphere(d[outside], radius, np.arccos(to_c[outside, 2] / d[outside]))
            return out
        return fn

    # Texels under the sunk sphere lie inside it: the inside test marks them; the rest, the free part of
    # those straddling its rim included, are checked.
    rmse = _check_against(lm, ao(1.0), ao(r_in), f"lightmap sphere h={height}")
    row = rep["stages"]["lightmap_ao"]["objects"][0]
    print(f"RMSE {rmse:.5f}, mean SE {row['mean_se']:.5f}, texels {row['texels']}")
    assert row["name"] == "ground" and row["texels"] == len(lm.x)
    if height < 1:
        assert row["invalid_found"] > 0 and row["invalid_unresolved"] == 0


@pytest.mark.parametrize("tessellated", [False, True], ids=["quad", "grid"])
def test_table_top(tmp_path, tessellated):
    """Floor texels under and around a one-sided table top [-1, 1] x [-0.5, 0.5] at height 1 (four corner
    rectangles, Howell B-3); the top itself is lightmapped too, and unoccluded from above. As two triangles,
    and as a grid whose interior edges are all shared: its underside is open either way, not inside."""
    v, f, n = grid(8, -3.0, 3.0, -3.0, 3.0)
    if tessellated:
        top_v, top_f, _ = grid(6, -1.0, 1.0, -0.5, 0.5, z=1.0)
    else:
        top_v, top_f = quad((-1, -0.5, 1), (1, -0.5, 1), (1, 0.5, 1), (-1, 0.5, 1))
    plan, _ = bake_lightmaps(tmp_path, [
        {"name": "floor", "vertices": v, "faces": f, "normals": n, "tags": ["structural"]},
        {"name": "top", "vertices": top_v, "faces": top_f, "tags": ["structural"]}], samples=256, texels_per_unit=6)
    floor = read_lightmapped(tmp_path / "out", plan, "floor")

    def exact(p):
        return 1.0 - analytic.parallel_rectangle(p[:, 0], p[:, 1], -1.0, 1.0, -0.5, 0.5, 1.0)

    _check_against(floor, exact, exact, "lightmap table top")
    top = read_lightmapped(tmp_path / "out", plan, "top")
    np.testing.assert_array_equal(top.value, 1.0)  # nothing above it: every ray escapes, exactly
    assert floor.value.min() < 0.66  # the darkening under the top is there: exact 0.639 at the centre


def _box(lo, hi, name="box", **kw):
    b = trimesh.creation.box(bounds=[lo, hi])
    v = np.asarray(b.vertices)[np.asarray(b.faces)].reshape(-1, 3)
    return {"name": name, "vertices": v, "faces": np.arange(len(v)).reshape(-1, 3),
            "normals": np.repeat(np.asarray(b.face_normals), 3, axis=0), "tags": ["structural"], **kw}


def test_box_through_plane_marks_and_fills_inside_texels(tmp_path):
    """A closed box [-1, 1]^2 x [-1, 1] pierces the ground plane z = 0: ground texels inside it see only
    the box's back faces and are invalid; those wholly outside are valid. Invalid texels are filled from
    their chart's valid neighbours: none stays black, none reads outside the range of valid values."""
    v, f, n = grid(6, -4.0, 4.0, -4.0, 4.0)
    plan, rep = bake_lightmaps(tmp_path, [{"name": "ground", "vertices": v, "faces": f, "normals": n,
                                           "tags": ["structural"]},
                                          _box((-1, -1, -1), (1, 1, 1), settings=NO_LIGHTMAP)],
                               samples=64, texels_per_unit=4, distance=2.0)
    lm = read_lightmapped(tmp_path / "out", plan, "ground")
    flags = lm.flags.ravel()[lm.result.texels]
    invalid = (flags & lightmap_ao.INVALID).astype(bool)
    # The footprint's nearest and farthest points from the box's axis, in the max norm (inside: below 1).
    _, nearest, farthest = footprint_means(lm, lambda p: np.abs(p[:, :2]).max(axis=1), k=8)
    assert invalid[farthest < 0.999].all(), "a texel wholly inside the box is valid"
    assert not invalid[nearest > 1.001].any(), "a texel wholly outside the box is invalid"
    valid_values = lm.value[~invalid]
    assert np.all(lm.value[invalid] >= valid_values.min() - HALF)
    assert np.all(lm.value[invalid] <= valid_values.max() + HALF)
    assert np.all(np.isfinite(lm.page)) and lm.value.min() > 0.2
    row = rep["stages"]["lightmap_ao"]["objects"][0]
    assert row["invalid_found"] == invalid.sum() == row["invalid_filled"] > 0
    assert row["invalid_unresolved"] == 0
    print(f"invalid texels found {row['invalid_found']}, filled {row['invalid_filled']}")


def _bilinear_taps(uv):
    """Texels (x, y) (n, 4, 2) a bilinear read at page texel coordinates uv (n, 2) touches."""
    base = np.floor(uv - 0.5).astype(np.int64)
    return np.stack([base + d for d in ((0, 0), (1, 0), (0, 1), (1, 1))], axis=1)


def test_every_texel_a_chart_edge_reads_is_baked_or_dilated(tmp_path):
    """Bilinear reads anywhere on the surface, chart edges included, and the 2x2 box of the first mip,
    touch only texels that were baked or dilated from baked ones: no black chart edge. Checked at points
    along every triangle edge and at every corner, on a mesh xatlas cuts into many charts."""
    mesh = trimesh.creation.icosphere(2, radius=1.0)
    v, f, n = grid(4, -3.0, 3.0, -3.0, 3.0, z=-1.5)
    plan, rep = bake_lightmaps(tmp_path, [
        {"name": "ball", "vertices": mesh.vertices, "faces": mesh.faces, "tags": ["structural"]},
        {"name": "ground", "vertices": v, "faces": f, "normals": n, "tags": ["structural"]}],
        samples=16, texels_per_unit=5, padding=2)
    lm = read_lightmapped(tmp_path / "out", plan, "ball")
    x0, y0, w, h = lm.rect
    t = np.linspace(0.0, 1.0, 9)
    pts = np.concatenate([lm.uv[:, a] + t[:, None, None] * (lm.uv[:, b] - lm.uv[:, a])[None]
                          for a, b in ((0, 1), (1, 2), (2, 0))]).reshape(-1, 2)
    page_taps = _bilinear_taps(pts).reshape(-1, 2)
    taps = page_taps - [x0, y0]
    assert (taps >= 0).all() and (taps < [w, h]).all()
    assert np.all(lm.flags[taps[:, 1], taps[:, 0]] > 0), "a bilinear tap reads an unbaked texel"
    # The first mip's 2 x 2 blocks are aligned to the page, not to the rectangle.
    mip = (page_taps // 2)[:, None, :] * 2 + np.array([[0, 0], [1, 0], [0, 1], [1, 1]])[None]
    mip = mip.reshape(-1, 2) - [x0, y0]
    inside = (mip >= 0).all(axis=1) & (mip < [w, h]).all(axis=1)
    assert np.all(lm.flags[mip[inside, 1], mip[inside, 0]] > 0), "a first-mip texel averages an unbaked one"
    row = rep["stages"]["lightmap_ao"]["objects"][0]
    assert row["charts"] > 1 and row["padding_texels"] > 0
    assert np.all(np.isfinite(lm.page))


def test_seams_measured_and_reduced(tmp_path):
    """A smooth sphere (one normal per vertex) that xatlas must cut: the seam discontinuity is measured
    along every seam before and after least squares, and drops."""
    mesh = trimesh.creation.icosphere(3, radius=1.0)
    v, f, n = grid(4, -3.0, 3.0, -3.0, 3.0, z=-1.2)
    _, rep = bake_lightmaps(tmp_path, [
        {"name": "ball", "vertices": mesh.vertices, "faces": mesh.faces, "tags": ["structural"]},
        {"name": "ground", "vertices": v, "faces": f, "normals": n, "tags": ["structural"]}],
        samples=64, texels_per_unit=8)
    row = next(o for o in rep["stages"]["lightmap_ao"]["objects"] if o["name"] == "ball")
    before, after = row["seams_before"], row["seams_after"]
    print(f"seams: {before['edges']} edges, {before['points']} points; |A - B| mean {before['mean']:.4f} -> "
          f"{after['mean']:.4f}, p95 {before['p95']:.4f} -> {after['p95']:.4f}, max {before['max']:.4f} -> "
          f"{after['max']:.4f}")
    assert before["edges"] > 0 and before["mean"] > 0
    assert after["mean"] < 0.5 * before["mean"] and after["max"] < before["max"]


def _baked_files(out):
    """Every file of a baked directory but the two reports (which hold timings), path -> bytes."""
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in out.rglob("*")
            if p.is_file() and p.name not in ("report.json", "report.html")}


def test_outputs_exr_png_gltf(tmp_path):
    """Pages are half-float Y EXRs with ZIP and the bake's settings and input hash in the header; the
    glTF's occlusionTexture (texCoord 1) is a 16-bit PNG of the same page; the Khronos validator reports
    no errors; the manifest lists the pages; a second bake is all cached and byte-identical."""
    v, f, n = grid(6, -3.0, 3.0, -3.0, 3.0)
    top_v, top_f = quad((-1, -0.5, 1), (1, -0.5, 1), (1, 0.5, 1), (-1, 0.5, 1))
    objects = [{"name": "floor", "vertices": v, "faces": f, "normals": n, "tags": ["structural"]},
               {"name": "top", "vertices": top_v, "faces": top_f, "tags": ["structural"]}]
    plan, rep = bake_lightmaps(tmp_path, objects, samples=16, texels_per_unit=4)
    out = tmp_path / "out"
    lm = read_lightmapped(out, plan, "floor")
    channels, header = images.read_exr(out / "lightmaps" / "page_0.exr")
    assert list(channels) == ["Y"] and channels["Y"].dtype == np.float16
    assert str(header["compression"]).endswith("ZIP_COMPRESSION")
    assert header["bake_input_sha256"] == plan.level.input_hash
    assert json.loads(header["bake_settings"])["texels_per_unit"] == 4.0
    report = validate(out / "level.glb")["issues"]
    assert report["numErrors"] == 0, report["messages"]
    # The rebuilt primitives' old vertex data is pruned: no accessor or bufferView is left unused.
    unused = [m["pointer"] for m in report["messages"] if m["code"] == "UNUSED_OBJECT"]
    assert not [p for p in unused if p.startswith(("/accessors", "/bufferViews"))], unused
    from bake.formats import gltf
    doc = gltf.read(out / "level.glb")
    mats = [m for m in doc.json["materials"] if "occlusionTexture" in m]
    assert mats and all(m["occlusionTexture"]["texCoord"] == 1 for m in mats)
    image = doc.json["images"][doc.json["textures"][mats[0]["occlusionTexture"]["index"]]["source"]]
    view = doc.json["bufferViews"][image["bufferView"]]
    png = read_png16(doc.buffers[0][view["byteOffset"]:view["byteOffset"] + view["byteLength"]])
    np.testing.assert_allclose(png, lm.page, atol=0.5 / 65535 + HALF)  # PNG quantizes float32, EXR rounds to half
    manifest = json.loads((out / "manifest.json").read_text())
    assert "lightmaps/page_0.exr" in manifest["files"]
    assert manifest["stages"]["lightmap_ao"]["pages"][0]["file"] == "lightmaps/page_0.exr"
    before = _baked_files(out)
    _, again = bake_lightmaps(tmp_path, objects, jobs=2, samples=16, texels_per_unit=4)
    assert again["stages"]["lightmap_ao"]["totals"]["cached"] == 2
    assert _baked_files(out) == before


def test_thread_count_does_not_change_bytes(tmp_path, monkeypatch):
    """Byte-identical outputs with 1 and 2 threads, with blocks small enough that every task is "big" (all
    threads) and split into many blocks, so the threads really share the work."""
    from bake.ao import estimator
    from bake import tasks
    monkeypatch.setattr(tasks, "BIG_TASK_RAYS", 1)
    monkeypatch.setattr(estimator, "BLOCK_RAYS", 4096)
    v, f, n = grid(6, -3.0, 3.0, -3.0, 3.0)
    objects = [{"name": "floor", "vertices": v, "faces": f, "normals": n, "tags": ["structural"]},
               _box((-1, -1, 0), (1, 1, 1))]
    files = []
    out = tmp_path / "out"
    for jobs in (1, 2):
        shutil.rmtree(out, ignore_errors=True)
        bake_lightmaps(tmp_path, objects, jobs=jobs, samples=32, texels_per_unit=4)
        files.append(_baked_files(out))
    assert files[0] == files[1]


def test_a_changed_object_rebakes_alone(tmp_path):
    """Moving the table top changes the floor's occluders (both re-bake); adding a far-off wall tag
    changes nothing for an object whose occluders are unchanged: rectangles are per object."""
    v, f, n = grid(6, -3.0, 3.0, -3.0, 3.0)
    top_v, top_f = quad((-1, -0.5, 1), (1, -0.5, 1), (1, 0.5, 1), (-1, 0.5, 1))
    floor = {"name": "floor", "vertices": v, "faces": f, "normals": n, "tags": ["structural"]}
    top = {"name": "top", "vertices": top_v, "faces": top_f, "tags": ["rigid"],
           "settings": {"lightmap_ao": {"receivers": ["rigid"]}}}
    bake_lightmaps(tmp_path, [floor, top], samples=16)
    _, rep = bake_lightmaps(tmp_path, [floor, {**top, "vertices": top_v + [0, 0, 0.5]}], samples=16)
    rows = {o["name"]: o["cached"] for o in rep["stages"]["lightmap_ao"]["objects"]}
    assert rows == {"floor": True, "top": False}  # the rigid top is self-occluded only; the floor never saw it


def test_editing_a_structure_rebakes_only_those_within_reach(tmp_path):
    """With D = 2, a box 10 units from the others occludes none of them: moving it re-bakes it alone;
    moving a box next to the floor re-bakes the floor and that box, not the far one."""
    v, f, n = grid(4, -3.0, 3.0, -3.0, 3.0)
    floor = {"name": "floor", "vertices": v, "faces": f, "normals": n, "tags": ["structural"]}
    near, far = _box((-1, -1, 0), (1, 1, 1), name="near"), _box((13, -1, 0), (15, 1, 1), name="far")

    def bake(objs):
        _, rep = bake_lightmaps(tmp_path, objs, samples=16, distance=2.0)
        return {o["name"]: o["cached"] for o in rep["stages"]["lightmap_ao"]["objects"]}

    bake([floor, near, far])
    moved_far = {**far, "vertices": far["vertices"] + [0, 1, 0]}
    assert bake([floor, near, moved_far]) == {"floor": True, "near": True, "far": False}
    moved_near = {**near, "vertices": near["vertices"] + [0.5, 0, 0]}
    assert bake([floor, moved_near, moved_far]) == {"floor": False, "near": False, "far": True}


def _soup() -> np.ndarray:
    """3000 disjoint tiny triangles (3000, 3, 3) about the unit cube, seeded."""
    rng = np.random.default_rng(3)
    return rng.uniform(-1, 1, (3000, 3))[:, None, :] + rng.normal(0, 0.01, (3000, 3, 3))


def test_thousands_of_tiny_triangles(tmp_path):
    """A soup of 3000 disjoint tiny triangles (xatlas makes a chart of each): every face is rasterized,
    the bake stays finite and valid."""
    tri = _soup()
    plan, rep = bake_lightmaps(tmp_path, [{"name": "soup", "vertices": tri.reshape(-1, 3),
                                           "faces": np.arange(9000).reshape(-1, 3), "tags": ["structural"]}],
                               samples=16, texels_per_unit=200, max_resolution=1024, page_size=1024)
    row = rep["stages"]["lightmap_ao"]["objects"][0]
    lm = read_lightmapped(tmp_path / "out", plan, "soup")
    print(f"{row['charts']} charts, {row['texels']} texels, {row['width']}x{row['height']}")
    assert row["charts"] > 1000 and np.all(np.isfinite(lm.page))
    assert validate(tmp_path / "out" / "level.glb")["issues"]["numErrors"] == 0


def test_charts_that_fit_no_rectangle_are_split_over_pieces_and_pages(tmp_path):
    """3000 disjoint tiny triangles at 200 texels per unit cannot fit one 128-texel rectangle (each chart
    keeps its padding): the object is split over pieces of 128 x 128 at the density asked (no warning, no
    flag), the pieces land on several pages, level.glb has a primitive per page on that
    page's material and passes the validator, and every triangle reads through its glTF UVs, on its page,
    the texel its own rectangle baked (placement exact to half-float rounding)."""
    from bake.formats.images import read_exr
    tri = _soup()
    plan, rep = bake_lightmaps(tmp_path, [{"name": "soup", "vertices": tri.reshape(-1, 3),
                                           "faces": np.arange(9000).reshape(-1, 3), "tags": ["structural"]}],
                               samples=16, texels_per_unit=200, max_resolution=128, page_size=128)
    row = rep["stages"]["lightmap_ao"]["objects"][0]
    pieces = row["height"] // 128
    assert row["width"] <= 128 and pieces >= 2 and row["texels_per_unit"] == 200  # the density asked, kept
    assert not rep["warnings"] and not rep["flags"]
    out = tmp_path / "out"
    pages = sorted(out.glob("lightmaps/page_*.exr"), key=lambda p: int(p.stem[5:]))
    assert len(pages) >= 2
    images_ = [read_exr(p)[0]["Y"].astype(np.float64) for p in pages]
    assert all(max(im.shape) <= 128 for im in images_)
    task = next(t for sp in plan.stages if sp.name == lightmap_ao.NAME for t in sp.tasks)
    res = lightmap_ao.load_result(task, pipeline.cache_path(out, lightmap_ao.NAME, task.key).read_bytes())
    lay = res.layout
    assert lay.pieces == pieces
    doc = gltf.read(out / "level.glb")
    node = next(n for n in doc.json["nodes"] if n.get("name") == "soup")
    prims = doc.json["meshes"][node["mesh"]]["primitives"]
    assert len(prims) >= 2 and validate(out / "level.glb")["issues"]["numErrors"] == 0
    read, own = [], []
    for prim in prims:
        tex = doc.json["materials"][prim["material"]]["occlusionTexture"]
        page = int(doc.json["images"][doc.json["textures"][tex["index"]]["source"]]["name"].rsplit("_", 1)[1])
        image = images_[page]
        uv = gltf.accessor(doc, prim["attributes"][f"TEXCOORD_{tex['texCoord']}"]).astype(np.float64)
        idx = gltf.accessor(doc, prim["indices"]).astype(np.int64).reshape(-1, 3)
        c = uv[idx].mean(axis=1) * image.shape[::-1]
        read.append(image[c[:, 1].astype(int), c[:, 0].astype(int)])
        pos = gltf.accessor(doc, prim["attributes"]["POSITION"]).astype(np.float64)[idx].mean(axis=1)
        own.append(pos)
    # The same triangles in the object's own rectangle, matched by their centroids.
    lc = lay.uv[lay.faces].mean(axis=1)
    world = tri.reshape(-1, 3)[lay.vmap[lay.faces]].mean(axis=1)
    gap, match = cKDTree(world).query(np.concatenate(own))
    assert gap.max() < 1e-6  # float32 positions
    expect = res.image[lc[match, 1].astype(int), lc[match, 0].astype(int)]
    # A centroid on a texel's edge (charts at whole-texel positions) may round either way in float32 UVs.
    edge = np.abs(lc[match] - np.round(lc[match])).min(axis=1) < 1e-3
    assert edge.mean() < 0.2
    np.testing.assert_allclose(np.concatenate(read)[~edge], expect[~edge], atol=HALF)


def test_zero_area_uv_triangles_are_counted_and_harmless(tmp_path):
    """A sliver that passes import (relative area 5e-5, exact in float32) but has under 1e-9 texels^2 of UV
    area covers no texel: it is counted, left out of rasterization, and nothing reads NaN."""
    v, f, n = grid(4, 0.0, 2.0, 0.0, 2.0)
    sliver = np.array([[0.01, 0.01, 0.3], [0.011, 0.01, 0.3], [0.0105, 0.0100001, 0.3]])
    verts = np.concatenate([v, sliver])
    faces = np.concatenate([f, [[len(v), len(v) + 1, len(v) + 2]]])
    normals = np.concatenate([n, np.tile([0.0, 0.0, 1.0], (3, 1))])
    plan, rep = bake_lightmaps(tmp_path, [{"name": "plate", "vertices": verts, "faces": faces,
                                           "normals": normals, "tags": ["structural"]}], samples=16,
                               texels_per_unit=1)
    row = rep["stages"]["lightmap_ao"]["objects"][0]
    assert rep["warnings"] == [] and row["zero_area_uv_faces"] == 1
    lm = read_lightmapped(tmp_path / "out", plan, "plate")
    assert np.all(np.isfinite(lm.page)) and np.all(np.isfinite(lm.value))


def test_huge_mesh_is_clamped_to_max_resolution_with_a_warning(tmp_path):
    """A 100 x 1 strip (aspect 100:1) at 16 texels per unit is one chart 1600 texels long: with
    max_resolution 256 no piece holds it, so its density is lowered, a warning names it, the report flags
    it, and its pieces fit."""
    v, f = quad((0, 0, 0), (100, 0, 0), (100, 1, 0), (0, 1, 0))
    plan, rep = bake_lightmaps(tmp_path, [{"name": "strip", "vertices": v, "faces": f, "tags": ["structural"]}],
                               samples=16, texels_per_unit=16, max_resolution=256, page_size=256)
    row = rep["stages"]["lightmap_ao"]["objects"][0]
    assert row["width"] <= 256 and row["texels_per_unit"] < 16
    assert any(w.startswith("strip: a chart of its lightmap at 16 texels/unit") for w in rep["warnings"])
    assert any(f.startswith("lightmap_ao: strip: lightmap density") for f in rep["flags"])
    lm = read_lightmapped(tmp_path / "out", plan, "strip")
    np.testing.assert_array_equal(lm.value, 1.0)


def test_existing_uvs_are_kept_when_asked(tmp_path):
    """use_existing_uvs: the output TEXCOORD_1 is the input's (warped, u = x^2) UV1 up to a similarity
    (xatlas scales and repacks the island); without it, xatlas's own charts are not. An object without a
    UV1 falls back to generated charts with a warning naming it."""
    v, f, n = grid(8, 0.0, 2.0, 0.0, 1.0)
    uv1 = np.stack([(v[:, 0] / 2) ** 2, v[:, 1] / 2], axis=1)
    plate = {"name": "plate", "vertices": v, "faces": f, "normals": n, "tags": ["structural"],
             "attributes": {"TEXCOORD_0": v[:, :2], "TEXCOORD_1": uv1}}
    bare_v, bare_f = quad((0, 2, 0), (1, 2, 0), (1, 3, 0), (0, 3, 0))
    bare = {"name": "bare", "vertices": bare_v, "faces": bare_f, "tags": ["structural"]}

    def residual(use):
        plan, rep = bake_lightmaps(tmp_path / str(use), [plate, bare], samples=16, texels_per_unit=8,
                                   use_existing_uvs=use)
        lm = read_lightmapped(tmp_path / str(use) / "out", plan, "plate")
        src = uv1[f].reshape(-1, 2)  # the layout keeps face order, so corners match the input's
        a = np.concatenate([src, np.ones((len(src), 1))], axis=1)
        fit = np.linalg.lstsq(a, lm.uv.reshape(-1, 2), rcond=None)
        return np.abs(a @ fit[0] - lm.uv.reshape(-1, 2)).max(), rep

    kept, rep = residual(True)
    generated, _ = residual(False)
    from bake.formats import gltf
    doc = gltf.read(tmp_path / "False" / "out" / "level.glb")
    prim = doc.json["meshes"][next(nd for nd in doc.json["nodes"] if nd["name"] == "plate")["mesh"]]["primitives"][0]
    # Not claimed by use_existing_uvs, the input's own TEXCOORD_1 stays; the lightmap takes TEXCOORD_2.
    assert doc.json["materials"][prim["material"]]["occlusionTexture"]["texCoord"] == 2
    pos = gltf.accessor(doc, prim["attributes"]["POSITION"])
    by_position = {tuple(p): u for p, u in zip(np.asarray(v, np.float32), uv1.astype(np.float32))}
    np.testing.assert_array_equal(gltf.accessor(doc, prim["attributes"]["TEXCOORD_1"]),
                                  [by_position[tuple(p)] for p in pos])
    assert validate(tmp_path / "False" / "out" / "level.glb")["issues"]["numErrors"] == 0
    print(f"affine residual from the input UV1 (texels): kept {kept:.2e}, generated {generated:.2f}")
    assert kept < 1e-3 < 0.5 < generated
    assert any(w.startswith("bare: use_existing_uvs: no usable TEXCOORD_1") for w in rep["warnings"])


@pytest.mark.parametrize("setting,message", [
    ({"padding": 0}, "'padding' must be in [1, 64]"),
    ({"page_size": 8}, "'page_size' must be a power of two in [16, 16384]"),
    ({"page_size": 1000}, "'page_size' must be a power of two in [16, 16384]"),
    ({"max_resolution": 4096, "page_size": 1024}, "'max_resolution' must be in"),
    ({"texels_per_unit": 0}, "'texels_per_unit' must be a finite number > 0"),
])
def test_bad_settings_are_one_clear_error(tmp_path, setting, message):
    from bake.files import BakeError
    v, f = quad((0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0))
    with pytest.raises(BakeError, match=r"stages\.lightmap_ao: " + message.replace("[", r"\[").replace("(", r"\(")):
        bake_lightmaps(tmp_path, [{"name": "q", "vertices": v, "faces": f, "tags": ["structural"]}], **setting)


def test_fewer_pages_removes_stale_pages(tmp_path):
    """Three objects that need two 64-texel pages, then one: page_1.exr goes away."""
    faces = quad((0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0))[1]
    objs = [{"name": f"q{i}", "vertices": quad((i * 5, 0, 0), (i * 5 + 4, 0, 0), (i * 5 + 4, 4, 0),
                                               (i * 5, 4, 0))[0], "faces": faces, "tags": ["structural"]}
            for i in range(3)]
    bake_lightmaps(tmp_path, objs, samples=16, texels_per_unit=12, page_size=64, max_resolution=64)
    assert (tmp_path / "out" / "lightmaps" / "page_1.exr").exists()
    bake_lightmaps(tmp_path, objs[:1], samples=16, texels_per_unit=12, page_size=64, max_resolution=64)
    assert sorted(p.name for p in (tmp_path / "out" / "lightmaps").iterdir()) == ["page_0.exr"]


def test_per_vertex_ao_is_kept_on_lightmapped_objects(tmp_path):
    """An object baked by both stages keeps its `_AO`: every rebuilt vertex carries the vertex_ao value of
    the input vertex at its position and normal; the file still validates."""
    from bake import config
    from bake.formats import gltf
    from bake.vertex_ao import stage as vertex_ao
    from bake.scene import load_level
    from conftest import write_level
    v, f, n = grid(6, -3.0, 3.0, -3.0, 3.0)
    top_v, top_f = quad((-1, -0.5, 1), (1, -0.5, 1), (1, 0.5, 1), (-1, 0.5, 1))
    path = write_level(tmp_path / "level.glb", [
        {"name": "floor", "vertices": v, "faces": f, "normals": n, "tags": ["structural"]},
        {"name": "top", "vertices": top_v, "faces": top_f, "tags": ["structural"]}])
    cfg = config.Config(stages={"vertex_ao": {"samples": 16}, "lightmap_ao": {"samples": 16}})
    plan = pipeline.make_plan(load_level(path, cfg.tags), cfg, tmp_path / "out")
    pipeline.run(plan)
    task = next(t for t in plan.stages[0].tasks if t.name == "floor")
    res = vertex_ao.load_result(task, pipeline.cache_path(plan.out, "vertex_ao", task.key).read_bytes())
    doc = gltf.read(tmp_path / "out" / "level.glb")
    node = next(nd for nd in doc.json["nodes"] if nd["name"] == "floor")
    prim = doc.json["meshes"][node["mesh"]]["primitives"][0]
    assert {"_AO", "TEXCOORD_1", "POSITION", "NORMAL"} <= set(prim["attributes"])
    pos = gltf.accessor(doc, prim["attributes"]["POSITION"]).astype(np.float64)
    ao = gltf.accessor(doc, prim["attributes"]["_AO"])
    index = {tuple(p): a for p, a in zip(np.asarray(v, np.float32).astype(np.float64), res.ao)}
    np.testing.assert_array_equal(ao, [index[tuple(p)] for p in pos])
    assert validate(tmp_path / "out" / "level.glb")["issues"]["numErrors"] == 0


def test_fallback_from_existing_uvs_keeps_the_input_uv1(tmp_path):
    """use_existing_uvs on an object whose second primitive lacks TEXCOORD_1: charts are generated (with
    the warning), so the first primitive's own TEXCOORD_1 is not the lightmap's: it stays, and the
    lightmap takes TEXCOORD_2."""
    from bake import config
    from bake.formats import gltf
    from bake.scene import add_mesh, load_level
    w = gltf.Writer()
    v, f = quad((0, 0, 0), (2, 0, 0), (2, 2, 0), (0, 2, 0))
    uv = np.array([[0.1, 0.1], [0.2, 0.1], [0.2, 0.2], [0.1, 0.2]], np.float32)
    attrs = {"TEXCOORD_0": w.add_accessor(uv), "TEXCOORD_1": w.add_accessor(uv)}
    add_mesh(w, "two", v, f, None, {"bake": {"tags": ["structural"]}}, None, attrs)
    second = {"POSITION": w.add_accessor((v + [3, 0, 0]).astype(np.float32), minmax=True),
              "TEXCOORD_0": w.add_accessor(uv)}
    w.json["meshes"][0]["primitives"].append(
        {"attributes": second, "indices": w.add_accessor(f.astype(np.uint32).ravel(),
                                                         target=gltf.ELEMENT_ARRAY_BUFFER)})
    (tmp_path / "level.glb").write_bytes(w.glb())
    cfg = config.Config(stages={"vertex_ao": {"receivers": []},
                                "lightmap_ao": {"samples": 16, "use_existing_uvs": True}})
    plan = pipeline.make_plan(load_level(tmp_path / "level.glb", cfg.tags), cfg, tmp_path / "out")
    rep = pipeline.run(plan)
    assert any(m.startswith("two: use_existing_uvs: no usable TEXCOORD_1") for m in rep["warnings"])
    doc = gltf.read(tmp_path / "out" / "level.glb")
    first = doc.json["meshes"][0]["primitives"][0]
    assert doc.json["materials"][first["material"]]["occlusionTexture"]["texCoord"] == 2
    np.testing.assert_array_equal(np.unique(gltf.accessor(doc, first["attributes"]["TEXCOORD_1"]), axis=0),
                                  np.unique(uv, axis=0))
    assert validate(tmp_path / "out" / "level.glb")["issues"]["numErrors"] == 0


@pytest.mark.parametrize("target", ["target_error", "target_rms_error"])
def test_adaptive_passes_reach_the_target_and_stay_exact(tmp_path, target):
    """target_error: passes go on until a texel's SE is at most the target (its rule-of-three bound when its
    replicates all agree) or another pass would pass max_samples (some texels get more than others); target_rms_error: passes go to all the floor's texels
    until the RMS of their SEs is at most the target (no texel's samples depend on its own values). Either
    way the values agree with the exact table-top AO within their (smaller) errors."""
    v, f, n = grid(8, -3.0, 3.0, -3.0, 3.0)
    top_v, top_f = quad((-1, -0.5, 1), (1, -0.5, 1), (1, 0.5, 1), (-1, 0.5, 1))
    plan, rep = bake_lightmaps(tmp_path, [
        {"name": "floor", "vertices": v, "faces": f, "normals": n, "tags": ["structural"]},
        {"name": "top", "vertices": top_v, "faces": top_f, "tags": ["structural"]}],
        samples=64, max_samples=512, texels_per_unit=4, **{target: 0.006})
    floor = read_lightmapped(tmp_path / "out", plan, "floor")
    valid = ~(floor.flags.ravel()[floor.result.texels] & lightmap_ao.INVALID).astype(bool)
    se, samples = floor.se[valid], floor.samples[valid]
    if target == "target_error":
        done = (se <= 0.006) | (samples + 64 > 512)
        # Texels whose replicates all agree (SE 0) go on until the rule of three, 3 / N, is under the target.
        assert done.all() and np.all((samples[se == 0] >= 3 / 0.006) | (samples[se == 0] + 64 > 512))
        assert samples.min() < samples.max()
    else:
        assert np.sqrt(np.mean(se ** 2)) <= 0.006 or samples.min() + 64 > 512
        assert samples.min() > 64 and len(np.unique(samples)) == 1  # open shells: no ray starts inside

    def exact(p):
        return 1.0 - analytic.parallel_rectangle(p[:, 0], p[:, 1], -1.0, 1.0, -0.5, 0.5, 1.0)

    _check_against(floor, exact, exact, f"lightmap table top, {target}")


def test_exr_bytes_leave_nothing_in_the_temp_folder(tmp_path, monkeypatch):
    """The EXR encoder's temp file (OpenEXR writes only to paths) is gone from the temp folder while it is
    written (Linux) and after; the bytes equal a second encoding's."""
    import tempfile

    from bake.formats import images

    monkeypatch.setenv("TMPDIR", str(tmp_path))
    monkeypatch.setattr(tempfile, "tempdir", None)  # re-read TMPDIR
    seen = []
    real = images.OpenEXR.File

    class Spy:
        def __init__(self, *args):
            self.file = real(*args)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return self.file.__exit__(*exc)

        def write(self, path):
            seen.append(sorted(p.name for p in tmp_path.iterdir()))
            self.file.write(path)

    monkeypatch.setattr(images.OpenEXR, "File", Spy)
    values = np.random.default_rng(0).random((9, 7))
    a = images.exr_bytes({"Y": values}, {"k": "v"})
    monkeypatch.setattr(images.OpenEXR, "File", real)
    assert a == images.exr_bytes({"Y": values}, {"k": "v"}) and a[:4] == b"\x76\x2f\x31\x01"
    assert seen == [[]] and not list(tmp_path.iterdir())
    channels, header = images.read_exr(_write(tmp_path / "x.exr", a))
    np.testing.assert_array_equal(channels["Y"], values.astype(np.float16))


def _write(path, data: bytes):
    path.write_bytes(data)
    return path


@pytest.mark.skipif(not charts._TASKS.is_dir(), reason="thread states are read from Linux's /proc")
def test_an_atlas_is_destroyed_once_its_workers_sleep_and_they_end_with_it():
    """xatlas joins its worker threads when an atlas is destroyed, and its notify can miss a worker not yet
    asleep (charts._settle): the workers an atlas starts are found, are asleep (state S) once settled after
    generate, and are gone after the atlas; 200 atlases made from 2 threads at once all end the same."""
    import xatlas
    from concurrent.futures import ThreadPoolExecutor
    from types import SimpleNamespace
    box = trimesh.creation.box((1.0, 2.0, 0.5))
    before = charts._threads()
    atlas = xatlas.Atlas()
    workers = charts._threads() - before
    atlas.add_mesh(np.asarray(box.vertices, np.float32), np.asarray(box.faces, np.uint32))
    atlas.generate()
    charts._settle(workers)
    states = {(charts._TASKS / t / "stat").read_text().rsplit(")", 1)[1].split()[0] for t in workers}
    assert workers and states == {"S"}
    del atlas
    assert not workers & charts._threads()
    obj = SimpleNamespace(vertices=np.asarray(box.vertices, float), faces=np.asarray(box.faces, np.int64),
                          normals=np.asarray(box.vertex_normals, float))
    with ThreadPoolExecutor(2) as pool:
        sizes = list(pool.map(lambda _: charts._xatlas(obj, 8.0, 1, None)[4:], range(200)))
    assert len(set(sizes)) == 1 and min(sizes[0]) > 0  # the same atlas every time


def _open_shell(lo, hi, name="shell", **kw):
    """A box's walls and top without its bottom: an open shell, as real levels store a wall piece."""
    b = trimesh.creation.box(bounds=[lo, hi])
    keep = np.asarray(b.face_normals)[:, 2] > -0.5
    v = np.asarray(b.vertices)[np.asarray(b.faces)[keep]].reshape(-1, 3)
    return {"name": name, "vertices": v, "faces": np.arange(len(v)).reshape(-1, 3),
            "normals": np.repeat(np.asarray(b.face_normals)[keep], 3, axis=0), "tags": ["structural"], **kw}


def _traced_outside(objects, lo, hi, reach, distance):
    """fn(world points) for `footprint_means`: AO traced (256 rays, normal +z) at ground points outside the
    box [lo, hi] in x, y and within `reach` of it; NaN under it; 0 farther (not read)."""
    scene = rays.build_scene([(o["vertices"], o["faces"], o["normals"]) for o in objects])

    def fn(p):
        out = np.zeros(len(p))
        under = np.all((p[:, :2] > lo[:2]) & (p[:, :2] < hi[:2]), axis=1)
        ring = ~under & np.all((p[:, :2] > lo[:2] - reach) & (p[:, :2] < hi[:2] + reach), axis=1)
        est = estimator.estimate(scene, p[ring], np.tile([0.0, 0.0, 1.0], (int(ring.sum()), 1)),
                                 sampling.object_key(3, "traced"), estimator.RaySettings(samples=256, distance=distance))
        out[ring], out[under] = est.ao, np.nan
        return out
    return fn


def test_texels_partly_under_an_open_shell_read_their_open_part(tmp_path):
    """An open shell (no bottom) stands on the ground, off the texel grid: the ground texels partly under
    it read the mean AO of their open part (traced on a 12 x 12 grid of their footprint, the points under
    the shell left out) within 4 of their SE plus GRID of the AO's range over the open part (the grid's
    and the baker's 16 points' share of that range); before, they read the whole footprint's mean, the
    part under the shell 0 (off by 0.24 RMS here). A candidate wholly under it is invalid and filled."""
    lo, hi = np.array([-0.43, -0.38, 0.0]), np.array([0.52, 0.47, 1.0])
    v, f, n = grid(8, -2.0, 2.0, -2.0, 2.0)
    ground = {"name": "ground", "vertices": v, "faces": f, "normals": n, "tags": ["structural"]}
    shell = _open_shell(lo, hi, settings=NO_LIGHTMAP)
    plan, rep = bake_lightmaps(tmp_path, [ground, shell], samples=256, texels_per_unit=4, distance=1.0)
    lm = read_lightmapped(tmp_path / "out", plan, "ground")
    share = footprint_means(lm, lambda p: np.all((p[:, :2] > lo[:2]) & (p[:, :2] < hi[:2]), axis=1)
                            .astype(float), k=12)[0]
    straddling = (share > 0.05) & (share < 0.95)
    mean, low, high = footprint_means(lm, _traced_outside([ground, shell], lo, hi, 0.4, 1.0), k=12)
    diff = lm.value - mean
    bound = 4 * lm.se + GRID * (high - low)
    assert straddling.sum() >= 8
    assert np.all(np.abs(diff[straddling]) <= bound[straddling]), f"off by {np.abs(diff[straddling]).max():.3f}"
    whole = mean * (1 - share)  # what the whole footprint's mean reads
    far = straddling & (share > 0.3)
    assert far.any() and np.all(np.abs(whole - mean)[far] > bound[far]), "the test could not tell the two apart"
    invalid = (lm.flags.ravel()[lm.result.texels] & lightmap_ao.INVALID).astype(bool)
    assert invalid.any() and np.all(share[invalid] > 0.5), "a texel mostly in the open is invalid"
    row = rep["stages"]["lightmap_ao"]["objects"][0]
    assert row["straddling_texels"] >= straddling.sum()
    print(f"straddling {straddling.sum()}: off by {np.sqrt(np.mean(diff[straddling] ** 2)):.4f} RMS, "
          f"the whole footprint by {np.sqrt(np.mean((whole - mean)[straddling] ** 2)):.4f}")


def test_a_one_sided_roof_is_not_taken_for_a_piece_on_the_ground(tmp_path):
    """Under a one-sided roof (a quad facing up, 0.5 m above the ground), upward rays meet its back, but
    a ground point there sees out sideways: no texel is taken as under a piece, none is invalid."""
    v, f, n = grid(8, -2.0, 2.0, -2.0, 2.0)
    rv, rf = quad((-0.6, -0.6, 0.5), (0.6, -0.6, 0.5), (0.6, 0.6, 0.5), (-0.6, 0.6, 0.5))
    roof = {"name": "roof", "vertices": rv, "faces": rf, "normals": np.tile([0.0, 0.0, 1.0], (4, 1)),
            "tags": ["structural"], "settings": NO_LIGHTMAP}
    plan, rep = bake_lightmaps(tmp_path, [{"name": "ground", "vertices": v, "faces": f, "normals": n,
                                           "tags": ["structural"]}, roof], samples=64, texels_per_unit=4,
                               distance=1.0)
    row = rep["stages"]["lightmap_ao"]["objects"][0]
    assert row["straddling_texels"] == 0 and row["invalid_found"] == 0
