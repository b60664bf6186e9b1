"""The previewer's AO composite (`bake.preview.composite`) on llvmpipe: the field term at every pixel equals
`bake.fields.ao` at that pixel's read-back point and normal, under a table, from a camera inside the
field's box, and with the field's own object left undarkened."""
from __future__ import annotations

import math

import numpy as np
import pytest
from click.testing import CliRunner

from bake.visibility import hzb
from bake.fields import field as field_mod
from bake.preview import composite
from bake.gpu import gl
from bake.cli import main
from conftest import box, merge, write_level


@pytest.fixture(scope="module")
def baked_table(tmp_path_factory):
    """A 4 x 4 m floor (structural) and a table (field: top 0.75 m up on four legs), baked."""
    tmp = tmp_path_factory.mktemp("table")
    top = box((-0.6, 0.7, -0.4), (0.6, 0.75, 0.4))
    legs = [box((x - 0.03, 0.0, z - 0.03), (x + 0.03, 0.7, z + 0.03)) for x in (-0.55, 0.55) for z in (-0.35, 0.35)]
    table_v, table_f = merge(top, *legs)
    floor_v, floor_f = box((-2, -0.1, -2), (2, 0.0, 2))
    level = write_level(tmp / "lvl.glb", [
        {"name": "ground", "vertices": floor_v, "faces": floor_f, "tags": ["structural"]},
        {"name": "table_0", "vertices": table_v, "faces": table_f, "tags": ["field"]}])
    out = tmp / "out"
    res = CliRunner().invoke(main, ["level", str(level), "-o", str(out), "-c", "pipeline.yaml", "--only", "ao_fields",
                                    "--set", "ao_fields.samples=64"])
    assert res.exit_code == 0, res.output
    return out


@pytest.fixture(scope="module")
def ctx():
    context = gl.context()
    yield context
    context.release()


def _reference(img: dict, splats: list) -> tuple[np.ndarray, np.ndarray]:
    """`bake.fields.ao` (fixed product) at the frame's points and normals, each field's own object left out."""
    ok = img["id"] > 0
    pts, nrm, ids = img["position"][ok], img["normal"][ok].astype(np.float64), img["id"][ok]
    values = []
    for s in splats:
        v = field_mod.sample(s.field, pts, s.transform)
        v[ids == s.own] = field_mod.IDENTITY
        values.append(v)
    return ok, field_mod.evaluate(field_mod.compose(np.stack(values), "fixed"), nrm)


@pytest.mark.parametrize("eye, target", [((1.6, 1.2, 1.9), (0.0, 0.2, 0.0)),   # outside, looking under the table
                                         ((0.3, 0.45, 0.2), (-1.5, 0.0, -1.0))])  # inside the field's box
def test_field_term_equals_the_reference_at_the_pixels(ctx, baked_table, eye, target):
    """Full resolution: RMS of (previewer - bake.fields.ao) over covered pixels <= 0.01 (the issue's bound;
    float32 against float64 trilinear gives about 1e-7), the floor under the table darker than open floor by
    what the field predicts, and the table's own pixels undarkened (own-object mask)."""
    parts, splats, pages = composite.level_scene(baked_table)
    assert len(splats) == 1
    w, h = 160, 120
    comp = composite.Compositor(ctx, w, h, scale=1)
    comp.load(parts, splats, pages)
    img = comp.render(hzb.look_at(eye, target), hzb.perspective(math.radians(70), w / h, 0.05))
    ok, ref = _reference(img, splats)
    got = img["field"][ok]
    assert ok.sum() > 0.3 * w * h
    assert math.sqrt(np.mean((got - ref) ** 2)) <= 0.01 and np.abs(got - ref).max() < 1e-4
    assert ref.min() < 0.9  # the field darkens something in view: the comparison is not of identities
    table = img["id"][ok] == splats[0].own
    assert table.any()
    np.testing.assert_array_equal(got[table], 1.0)
    np.testing.assert_allclose(img["ao"][ok], got * img["baked"][ok], rtol=1e-6)


def test_quarter_resolution_error_is_measured_against_full(ctx, baked_table):
    """Quarter resolution (half each way) and the edge-aware upsample: away from id edges the field term
    is within the field's own variation over 2 pixels of the full-resolution one; the RMS over all pixels is
    printed (the note's figure). Odd buffer sizes keep every pixel."""
    parts, splats, pages = composite.level_scene(baked_table)
    view = hzb.look_at((1.6, 1.2, 1.9), (0.0, 0.2, 0.0))
    frames = {}
    for scale in (1, 2):
        comp = composite.Compositor(ctx, 161, 121, scale=scale)
        comp.load(parts, splats, pages)
        frames[scale] = comp.render(view, hzb.perspective(math.radians(70), 161 / 121, 0.05))
    full, quarter = frames[1]["field"], frames[2]["field"]
    ids = frames[1]["id"]
    ok = ids > 0
    h, w = ids.shape
    pad_ids = np.pad(ids.astype(np.int64), 2, constant_values=-1)  # the border counts as another object
    pad_full = np.pad(full, 2, mode="edge")
    interior, variation = ok.copy(), np.zeros_like(full)
    for dy in range(5):  # pixels whose 5 x 5 neighbourhood is one object, and the field's spread there
        for dx in range(5):
            interior &= pad_ids[dy:dy + h, dx:dx + w] == ids
            variation = np.maximum(variation, np.abs(pad_full[dy:dy + h, dx:dx + w] - full))
    assert interior[-3:].any() and interior[:, -3:].any()  # the odd last row and column are compared too
    d = np.abs(quarter - full)
    print(f"quarter resolution: RMS {math.sqrt(np.mean(d[ok] ** 2)):.4f}, interior RMS "
          f"{math.sqrt(np.mean(d[interior] ** 2)):.4f}, max {d[ok].max():.3f}")
    assert np.all(d[interior] <= variation[interior] + 1e-4)
    with pytest.raises(ValueError):
        composite.Compositor(ctx, 0, 5)


def test_headless_cli_writes_screenshots_and_stats(baked_table, tmp_path):
    """`bake preview OUT --headless --camera ... --screenshot DIR --stats FILE --report`: one PNG per camera
    whose pixels are the composite (darker under the table than on open floor), the statistics file,
    report.html with the views and the field as pictures; without
    --headless (no window front end yet) and on a non-baked folder: one error line, exit 2."""
    shots, stats = tmp_path / "shots", tmp_path / "stats.json"
    res = CliRunner().invoke(main, ["preview", str(baked_table), "--headless", "--camera", "0,3,0.01,0,0,0",
                                    "--camera", "1.6,1.2,1.9,0,0.2,0", "--size", "96x64", "--full-res",
                                    "--screenshot", str(shots), "--stats", str(stats), "--report"])
    assert res.exit_code == 0, res.output
    import base64
    import re
    page = (baked_table / "report.html").read_text()
    captions = re.findall(r"<figcaption>(.*?)</figcaption>", page)
    assert captions[:2] == ["view 0: composite AO", "view 1: composite AO"]
    field = captions.index("field table_0: nodes at its base, upward normal")
    field_png = base64.b64decode(re.findall(r"base64,([^']+)'", page)[field])
    assert field_png.startswith(b"\x89PNG")
    import json
    from test_lightmaps import read_png16
    data = json.loads(stats.read_text())
    assert data["totals"]["views"] == 2 and sorted(p.name for p in shots.iterdir()) == ["view_0.png", "view_1.png"]
    side = read_png16((shots / "view_1.png").read_bytes())  # the table and the floor under it
    assert side.shape == (64, 96) and side.min() < 0.9 and side.max() == 1.0
    res = CliRunner().invoke(main, ["preview", str(baked_table)])
    assert res.exit_code == 2 and res.output.count("\n") == 1 and "--headless" in res.output
    res = CliRunner().invoke(main, ["preview", str(tmp_path), "--headless"])
    assert res.exit_code == 2 and "not a baked directory" in res.output


@pytest.mark.parametrize("mapping", ["cone", "unit_sphere"])
def test_character_ellipsoids_equal_the_reference_at_the_pixels(ctx, tmp_path, mapping):
    """An unskinned character (one ellipsoid: a 0.4 x 1.8 x 0.3 box) standing on a floor: the previewer's
    field term equals `bake.fields.evaluate` of `bake.characters.field_values` (the stage's mapping) at the
    read-back points within the splat's reach, RMS <= 0.01 (float32 closed-form eigenvalues against
    numpy's eigh: about 0.002), the character's own pixels undarkened, and the floor at its feet darkened."""
    from bake.characters import occlusion
    body_v, body_f = box((-0.2, 0.0, -0.15), (0.2, 1.8, 0.15))
    floor_v, floor_f = box((-3, -0.1, -3), (3, 0.0, 3))
    level = write_level(tmp_path / "lvl.glb", [
        {"name": "ground", "vertices": floor_v, "faces": floor_f, "tags": ["structural"]},
        {"name": "hero", "vertices": body_v, "faces": body_f, "tags": ["character"]}])
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["level", str(level), "-o", str(out), "-c", "pipeline.yaml", "--only",
                                    "character_ao", "--set", f"character_ao.mapping={mapping}"])
    assert res.exit_code == 0, res.output
    parts, splats, pages = composite.level_scene(out)
    ids = {p.obj.name: k + 1 for k, p in enumerate(parts)}
    chars = composite.characters(out, ids)
    assert [len(c.ellipsoids) for c in chars] == [1] and chars[0].mapping == mapping
    w, h = 160, 120
    comp = composite.Compositor(ctx, w, h, scale=1)
    comp.load(parts, splats, pages)
    comp.load_characters(chars)
    img = comp.render(hzb.look_at((1.8, 1.6, 2.2), (0.0, 0.4, 0.0)), hzb.perspective(math.radians(70), w / h, 0.05))
    ok = img["id"] > 0
    pts, nrm, pid = img["position"][ok], img["normal"][ok].astype(np.float64), img["id"][ok]
    e, ch = chars[0].ellipsoids[0], chars[0]
    values = occlusion.field_values(e, ch.table, pts, mapping)
    half = np.abs(e.rotation) @ e.radii + composite.ELLIPSOID_REACH * e.radii.max()
    values[np.any(np.abs(pts - e.centre) > half, axis=1) | (pid == ch.own)] = field_mod.IDENTITY
    ref = field_mod.evaluate(values, nrm)
    got = img["field"][ok]
    assert math.sqrt(np.mean((got - ref) ** 2)) <= 0.01
    assert ref.min() < 0.8 and np.all(got[pid == ch.own] == 1.0) and (pid == ch.own).any()


@pytest.fixture(scope="module")
def baked_arcade(tmp_path_factory):
    """A floor and a roof on four posts (structural), a table (field) and a crate (rigid) under the roof:
    the fields and the level volume baked."""
    tmp = tmp_path_factory.mktemp("arcade")
    floor_v, floor_f = box((-5, -0.1, -5), (5, 0.0, 5))
    roof_v, roof_f = merge(box((-2, 2.5, -2), (2, 2.7, 2)), *[box((x - 0.1, 0, z - 0.1), (x + 0.1, 2.5, z + 0.1))
                                                             for x in (-1.9, 1.9) for z in (-1.9, 1.9)])
    top = box((-0.6, 0.7, -0.4), (0.6, 0.75, 0.4))
    legs = [box((x - 0.03, 0.0, z - 0.03), (x + 0.03, 0.7, z + 0.03)) for x in (-0.55, 0.55) for z in (-0.35, 0.35)]
    table_v, table_f = merge(top, *legs)
    crate_v, crate_f = box((0.9, 0.0, 0.6), (1.5, 0.6, 1.2))
    # A solid block whose face stands between two lattice nodes (0.25 m apart from x = -5), and a box
    # against it: the box's top beside the block reads cells with a node inside the block (invalid).
    block_v, block_f = box((2.6, 0.0, -1.0), (3.6, 1.5, 1.0))
    pressed_v, pressed_f = box((2.0, 0.0, -0.3), (2.6, 0.6, 0.3))
    level = write_level(tmp / "lvl.glb", [
        {"name": "ground", "vertices": floor_v, "faces": floor_f, "tags": ["structural"]},
        {"name": "roof", "vertices": roof_v, "faces": roof_f, "tags": ["structural"]},
        {"name": "block", "vertices": block_v, "faces": block_f, "tags": ["structural"]},
        {"name": "table_0", "vertices": table_v, "faces": table_f, "tags": ["field"]},
        {"name": "crate", "vertices": crate_v, "faces": crate_f, "tags": ["no_field"]},
        {"name": "pressed", "vertices": pressed_v, "faces": pressed_f, "tags": ["no_field"]}])
    out = tmp / "out"
    res = CliRunner().invoke(main, ["level", str(level), "-o", str(out), "-c", "pipeline.yaml", "--only", "ao_fields",
                                    "--only", "level_volume", "--set", "ao_fields.samples=64",
                                    "--set", "level_volume.samples=64", "--set", "level_volume.voxel_size=0.25",
                                    "--set", "level_volume.distance=2"])
    assert res.exit_code == 0, res.output
    return out


def test_level_volume_composes_with_a_field_by_the_product_rule(ctx, baked_arcade):
    """Props under the roof read the level volume B times the table's field A by the product rule written
    out (fixed: rgb = B.a A.rgb + A.a B.rgb, a = A.a B.a), at the previewer's pixels within RMS 0.01; the
    structural objects do not read the volume (their baked AO holds it); the crate under the roof darkens."""
    from bake.fields import bricks
    parts, splats, pages = composite.level_scene(baked_arcade)
    vol = composite.level_volume(baked_arcade)
    assert vol is not None and set(vol.structural) == {"ground", "roof", "block"} and len(splats) == 1
    w, h = 160, 120
    comp = composite.Compositor(ctx, w, h, scale=1)
    comp.load(parts, splats, pages, vol)
    img = comp.render(hzb.look_at((3.5, 1.4, 3.2), (0.0, 0.4, 0.0)), hzb.perspective(math.radians(70), w / h, 0.05))
    ok = img["id"] > 0
    pts, nrm, ids = img["position"][ok], img["normal"][ok].astype(np.float64), img["id"][ok]
    names = np.array([""] + [p.obj.name for p in parts])[ids]
    a = field_mod.sample(splats[0].field, pts, splats[0].transform)
    a[ids == splats[0].own] = field_mod.IDENTITY
    b = bricks.sample(vol, pts)
    b[np.isin(names, vol.structural)] = field_mod.IDENTITY
    product = np.c_[b[:, 3:] * a[:, :3] + a[:, 3:] * b[:, :3], a[:, 3] * b[:, 3]]
    ref = field_mod.evaluate(product, nrm)
    got = img["field"][ok]
    assert math.sqrt(np.mean((got - ref) ** 2)) <= 0.01, math.sqrt(np.mean((got - ref) ** 2))
    crate = names == "crate"
    assert crate.any() and got[crate].mean() < 0.9 and np.abs(got[crate] - ref[crate]).max() < 0.01
    assert (names == "roof").any() and np.all(got[names == "roof"] == 1.0)
    comp.draw(hzb.look_at((3.5, 1.4, 3.2), (0.0, 0.4, 0.0)), hzb.perspective(math.radians(70), w / h, 0.05),
              volume=False)
    off = comp.read()["field"][ok]
    assert np.abs(off - field_mod.evaluate(a, nrm)).max() < 1e-3  # without the volume: the table's field alone
    assert off[crate].mean() > got[crate].mean() + 0.05


def test_level_volume_drops_nodes_inside_geometry_on_the_gpu(ctx, baked_arcade):
    """The box pressed against the solid block: its top beside the block lies in cells with a node inside
    the block (invalid). The previewer drops that node's weight as `bricks.sample` does (within 0.01), and
    it matters there: the plain trilinear of the same nodes differs by more than 0.05."""
    from bake.fields import bricks
    parts, splats, pages = composite.level_scene(baked_arcade)
    vol = composite.level_volume(baked_arcade)
    w, h = 160, 120
    comp = composite.Compositor(ctx, w, h, scale=1)
    comp.load(parts, [], pages, vol)
    img = comp.render(hzb.look_at((1.4, 2.0, 1.2), (2.5, 0.6, 0.0)), hzb.perspective(math.radians(60), w / h, 0.05))
    names = np.array([""] + [p.obj.name for p in parts])[img["id"]]
    lay = vol.layout
    pts = img["position"][names == "pressed"]
    nrm = img["normal"][names == "pressed"].astype(np.float64)
    g = (pts - lay.lo) / lay.spacing
    beside = np.floor(g[:, 0]) * lay.spacing + lay.lo[0] > 2.49  # cells reaching x = 2.75, inside the block
    assert beside.sum() > 20
    pts, nrm, got = pts[beside], nrm[beside], img["field"][names == "pressed"][beside]
    ref = field_mod.evaluate(bricks.sample(vol, pts), nrm)
    assert np.abs(got - ref).max() < 0.01
    everywhere_valid = bricks.Volume(lay, vol.values, np.ones_like(vol.valid), vol.distance, vol.falloff)
    assert np.abs(field_mod.evaluate(bricks.sample(everywhere_valid, pts), nrm) - ref).max() > 0.05
