"""The level AO volume (`bake.fields.volume`, `bake.fields.bricks`) against exact references: between a floor and an infinite slab and
beside an infinite wall (the planes' visibility moments in closed form), in a closed room (every ray
occluded), bricks dropped inside a solid block and far from structure; its storage round trip, its plan,
cache and outputs."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from bake.cli import main
from bake.fields import field as field_mod
from bake.scene import load_level
from bake.fields import bricks, volume as volume_stage
from conftest import box, merge, quad, write_level


def _bake(tmp_path, objects, **settings):
    """The level of `objects` (structural ones tagged so, plus one small rigid receiver far away so the stage
    runs), its volume task baked with `settings`: (result, volume, task)."""
    level = load_level(write_level(tmp_path / "lvl.glb", objects))
    s = volume_stage.Settings(**settings)
    (task,) = volume_stage.tasks(level, lambda o: s)
    result = volume_stage.bake(task, jobs=2)
    return result, bricks.Volume(result.layout, result.values, result.valid, s.distance, s.falloff), task


def _pebble(at):
    v, f = box(np.array(at) - 0.01, np.array(at) + 0.01)
    return {"name": "pebble", "vertices": v, "faces": f}


def plane_moments(h: np.ndarray, d: float) -> tuple[np.ndarray, np.ndarray]:
    """One infinite plane at distance h (n,) from the points, linear falloff w = 1 - t/D: (mean of w over the
    sphere, mean of w times direction along the unit normal toward the plane). With r = h/D < 1 and mu the
    cosine to that normal, t = h / mu: mean w = (1/2) int_r^1 (1 - r/mu) dmu = ((1 - r) + r ln r) / 2 and
    mean w mu = (1/2) int_r^1 (mu - r) dmu = (1 - r)^2 / 4 (0 beyond D)."""
    r = np.clip(np.asarray(h, float) / d, 1e-12, 1.0)
    return ((1 - r) + r * np.log(r)) / 2, (1 - r) ** 2 / 4


def _held_out(rng, lo, hi, n=300):
    return lo + rng.random((n, 3)) * (np.array(hi) - np.array(lo))


def _corner_se(vol: bricks.Volume, result, points: np.ndarray) -> np.ndarray:
    """Per point, the largest AO error bound (`Result.se`) of the 8 lattice nodes of its cell."""
    lay = vol.layout
    ids = np.unique(lay.nodes())  # Result.se is per distinct node, ascending
    nx, ny, _ = lay.node_dims
    i0 = np.minimum(np.floor((points - lay.lo) / lay.spacing).astype(np.int64), lay.node_dims - 2)
    corner = [i0 + [k & 1, (k >> 1) & 1, k >> 2] for k in range(8)]
    at = [np.searchsorted(ids, c[:, 0] + nx * (c[:, 1] + ny * c[:, 2])) for c in corner]
    return np.max([result.se[a] for a in at], axis=0)


def _check_against(vol: bricks.Volume, result, points: np.ndarray, expected: np.ndarray, curvature: float):
    """Sampled A at points against the exact A, per point: within 5 standard errors of its noisiest corner
    node (a trilinear read is a weighted mean of them, and each channel's standard error is at most the
    node's AO error bound), plus the trilinear error h^2/8 max |f''| over its cell (`curvature`, summed
    over the planes) and half-float rounding (2^-11 relative)."""
    got = bricks.sample(vol, points)
    bound = 5 * _corner_se(vol, result, points) + result.layout.spacing ** 2 / 8 * curvature + 2e-3
    err = np.abs(got - expected).max(axis=1)
    assert np.all(err <= bound), (err.max(), bound[np.argmax(err - bound)])
    return err


def test_between_a_floor_and_an_infinite_slab(tmp_path):
    """A floor (open plane, y = 0) and a slab (closed, its underside at y = 2) 8 m wide, D = 1.5: points at
    least D inside the edges, 0.75 <= y <= 1.25, read Vbar = 1 - m(y) - m(2 - y) and v = (m1(2 - y) - m1(y))
    along +y (`plane_moments`); nothing is stored more than D above the slab."""
    d = 1.5
    floor = quad((-4, 0, 4), (4, 0, 4), (4, 0, -4), (-4, 0, -4))
    slab_v, slab_f = box((-4, 2.0, -4), (4, 2.2, 4))
    result, vol, _ = _bake(tmp_path, [
        {"name": "floor", "vertices": floor[0], "faces": floor[1], "tags": ["structural"]},
        {"name": "slab", "vertices": slab_v, "faces": slab_f, "tags": ["structural"]}, _pebble((0, 1, 0))],
        distance=d, voxel_size=0.25, samples=1024)
    rng = np.random.default_rng(1)
    pts = _held_out(rng, (-2.4, 0.75, -2.4), (2.4, 1.25, 2.4))
    m_floor, m1_floor = plane_moments(pts[:, 1], d)
    m_slab, m1_slab = plane_moments(2.0 - pts[:, 1], d)
    expected = np.zeros((len(pts), 4))
    expected[:, 3] = 1 - m_floor - m_slab
    expected[:, 1] = math.sqrt(3) * (m1_floor - m1_slab)  # v = -mean(w dir): away from the nearer plane
    # |d2/dy2 of ((1 - r) + r ln r) / 2| = 1 / (2 r D^2) per plane (v's, 1 / (2 D^2) times sqrt(3), is
    # less), largest where a cell comes nearest a plane: r = (0.75 - 0.25) / D, for both planes.
    _check_against(vol, result, pts, expected, 2 / (2 * (0.5 / d) * d * d))
    top = vol.layout.lo[1] + (vol.layout.coords[:, 1] * bricks.BRICK) * vol.layout.spacing
    assert top.max() < 2.2 + d, "a brick starts more than D above the structure"
    far = np.array([[0.0, 2.2 + d + 0.3, 0.0], [6.5, 1.0, 0.0]])
    assert np.array_equal(bricks.sample(vol, far), np.tile(field_mod.IDENTITY, (2, 1)))


def test_beside_an_infinite_wall(tmp_path):
    """A closed wall 0.2 m thick (x in [0, 0.2]), 6 m high and wide, D = 1.5: points 0.55-1.2 m in front of it
    and at least D from its edges read Vbar = 1 - m(h), v = -m1(h) along +x; the AO of a receiver facing it
    from the volume equals the 2-band value of those moments."""
    d = 1.5
    wall_v, wall_f = box((0.0, 0.0, -3.0), (0.2, 6.0, 3.0))
    result, vol, _ = _bake(tmp_path, [{"name": "wall", "vertices": wall_v, "faces": wall_f, "tags": ["structural"]},
                                      _pebble((-1, 1, 0))], distance=d, voxel_size=0.25, samples=1024)
    rng = np.random.default_rng(2)
    pts = _held_out(rng, (-1.2, 2.0, -1.2), (-0.55, 4.0, 1.2))
    m, m1 = plane_moments(-pts[:, 0], d)
    expected = np.zeros((len(pts), 4))
    expected[:, 3] = 1 - m
    expected[:, 0] = -math.sqrt(3) * m1
    # A cell comes within 0.55 - 0.25 m of the wall: r = 0.3 / D.
    _check_against(vol, result, pts, expected, 1 / (2 * (0.3 / d) * d * d))
    facing = np.tile([1.0, 0.0, 0.0], (len(pts), 1))
    ao = field_mod.evaluate(bricks.sample(vol, pts), facing)
    assert np.allclose(ao, field_mod.evaluate(expected, facing), atol=0.05)


def test_a_closed_room_reads_zero_inside_and_no_brick_lies_in_a_solid(tmp_path):
    """A room of six closed wall slabs (inside 2 x 2 x 2 m) with binary occlusion and D = 5 > its diagonal:
    every ray from inside is occluded, so Vbar = 0 and AO = 0 whatever the normal, up to the RQMC mean of
    the directions (within the nodes' error bound). A solid 2 m cube beside it keeps none of the bricks
    wholly inside it, and reads the identity there."""
    t = 0.2
    walls = [box((-1 - t, -t, -1 - t), (1 + t, 0, 1 + t)), box((-1 - t, 2, -1 - t), (1 + t, 2 + t, 1 + t)),
             box((-1 - t, 0, -1 - t), (-1, 2, 1 + t)), box((1, 0, -1 - t), (1 + t, 2, 1 + t)),
             box((-1, 0, -1 - t), (1, 2, -1)), box((-1, 0, 1), (1, 2, 1 + t))]
    room_v, room_f = merge(*walls)
    cube_v, cube_f = box((6.0, 0.0, -1.0), (8.0, 2.0, 1.0))
    result, vol, _ = _bake(tmp_path, [
        {"name": "room", "vertices": room_v, "faces": room_f, "tags": ["structural"]},
        {"name": "block", "vertices": cube_v, "faces": cube_f, "tags": ["structural"]}, _pebble((4, 1, 0))],
        distance=5.0, falloff=0.0, voxel_size=0.25, samples=256, check_points=0)
    rng = np.random.default_rng(3)
    pts = _held_out(rng, (-0.95, 0.05, -0.95), (0.95, 1.95, 0.95))
    a = bricks.sample(vol, pts)
    assert np.all(a[:, 3] == 0.0)
    normals = rng.normal(size=(len(pts), 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    assert field_mod.evaluate(a, normals).max() <= 5 * float(result.se.max()) + 2e-3
    # The cube's inside: no stored brick lies wholly in it, and a point there reads the identity.
    lay = vol.layout
    lo = lay.lo + lay.coords * bricks.BRICK * lay.spacing
    hi = lo + bricks.BRICK * lay.spacing
    inside_cube = np.all((lo >= [6, 0, -1]) & (hi <= [8, 2, 1]), axis=1)
    assert not inside_cube.any() and result.candidates > len(lay.ids)
    assert np.array_equal(bricks.sample(vol, np.array([[7.0, 1.0, 0.0]])), field_mod.IDENTITY[None])


def test_storage_round_trip_and_sampling_continuity(tmp_path):
    """The atlas stores every brick's nodes (to_atlas / from_atlas invert each other, identity padding), and
    a point on a face shared by two stored bricks reads the same from either side (their copies agree)."""
    rng = np.random.default_rng(4)
    values = rng.random((7, bricks.NODES, bricks.NODES, bricks.NODES, 4)).astype(np.float32)
    atlas = bricks.to_atlas(values, field_mod.IDENTITY)
    assert atlas.shape == (3 * bricks.NODES, 3 * bricks.NODES ** 2, 4)
    assert np.array_equal(bricks.from_atlas(atlas, 7), values)
    assert np.array_equal(atlas[-bricks.NODES:, -bricks.NODES ** 2:], np.broadcast_to(field_mod.IDENTITY, (5, 25, 4)))
    # Two neighbouring bricks along x whose shared face nodes agree.
    values[1, :, :, 0] = values[0, :, :, -1]
    lay = bricks.Layout(np.zeros(3), 0.5, (2, 1, 1), np.array([0, 1]))
    vol = bricks.Volume(lay, values[:2], np.ones(values[:2].shape[:-1], bool), 1.0, 1.0)
    face = np.c_[np.full(50, 2.0), rng.random((50, 2)) * 2.0]
    below, above = bricks.sample(vol, face - [1e-9, 0, 0]), bricks.sample(vol, face + [1e-9, 0, 0])
    assert np.allclose(below, above, atol=1e-6)
    assert np.array_equal(bricks.sample(vol, np.array([[np.nan, 0, 0], [-1, 0, 0]])), np.tile(field_mod.IDENTITY, (2, 1)))


@pytest.fixture(scope="module")
def roofed(tmp_path_factory):
    """A floor and a roof on posts (structural), a crate (rigid) under the roof: baked with only the volume."""
    tmp = tmp_path_factory.mktemp("roofed")
    floor = quad((-5, 0, 5), (5, 0, 5), (5, 0, -5), (-5, 0, -5))
    roof = merge(box((-2, 3, -2), (2, 3.2, 2)), *[box((x - 0.1, 0, z - 0.1), (x + 0.1, 3, z + 0.1))
                                                   for x in (-1.9, 1.9) for z in (-1.9, 1.9)])
    crate = box((-0.3, 0, -0.3), (0.3, 0.6, 0.3))
    level = write_level(tmp / "lvl.glb", [
        {"name": "floor", "vertices": floor[0], "faces": floor[1], "tags": ["structural"]},
        {"name": "roof", "vertices": roof[0], "faces": roof[1], "tags": ["structural"]},
        {"name": "crate", "vertices": crate[0], "faces": crate[1]}])
    return level


def _run(*args):
    res = CliRunner().invoke(main, [str(a) for a in args])
    return res


def test_outputs_plan_and_cache(roofed, tmp_path):
    """The bake writes OUT/volume/level_volume.{exr,json} (listed in the manifest; the sidecar names the
    structural objects, which do not read it); re-baking after moving the crate re-bakes nothing; jobs 1
    and 2 write the same bytes; a level with no receiver leaves the stage out and says why."""
    sets = ["--set", "level_volume.samples=32", "--set", "level_volume.check_points=512",
            "--set", "level_volume.check_samples=256"]
    out1, out2 = tmp_path / "a", tmp_path / "b"
    for out, jobs in ((out1, 1), (out2, 2)):
        res = _run("level", roofed, "-o", out, "-c", "pipeline.yaml", "--only", "level_volume", "--jobs", jobs, *sets)
        assert res.exit_code == 0, res.output
    for name in ("level_volume.exr", "level_volume.json"):
        assert (out1 / "volume" / name).read_bytes() == (out2 / "volume" / name).read_bytes()
    meta = json.loads((out1 / "volume" / "level_volume.json").read_text())
    assert meta["structural"] == ["floor", "roof"] and meta["encoding"].startswith("sh2_visibility")
    manifest = json.loads((out1 / "manifest.json").read_text())
    assert {"volume/level_volume.exr", "volume/level_volume.json"} <= set(manifest["files"])
    vol = bricks.load(out1 / "volume" / "level_volume.json")
    under = bricks.sample(vol, np.array([[1.0, 1.5, 1.0]]))
    assert under[0, 3] < 0.9  # under the roof: occluded
    report = json.loads((out1 / "report.json").read_text())
    row = report["stages"]["level_volume"]["objects"][0]
    assert row["bricks"] == len(vol.layout.ids) and row["representation"]["points"] > 0
    assert row["memory_bytes"] == bricks.memory_bytes(vol.layout)
    held = row["held_out"]
    assert sum(held[f"{p}_points"] for p in volume_stage.PLACES) == row["representation"]["points"]
    assert held["covered_points"] > 0 and held["open_points"] > 0, held  # under the roof, and beside it
    # Moving the crate: the volume is cached.
    moved = tmp_path / "moved.glb"
    level = load_level(roofed)
    crate = next(o for o in level.objects if o.name == "crate")
    floor = next(o for o in level.objects if o.name == "floor")
    roof = next(o for o in level.objects if o.name == "roof")
    write_level(moved, [{"name": o.name, "vertices": o.vertices, "faces": o.faces, "tags": ["structural"]}
                        for o in (floor, roof)] + [{"name": "crate", "vertices": crate.vertices + [1.0, 0, 0],
                                                     "faces": crate.faces}])
    res = _run("plan", moved, "-o", out1, "-c", "pipeline.yaml", *sets)
    assert res.exit_code == 0, res.output
    assert "level_volume: 0 to bake, 1 unchanged (cached)" in res.output, res.output
    # No receivers: left out, with the reason.
    alone = write_level(tmp_path / "alone.glb", [{"name": "floor", "vertices": floor.vertices, "faces": floor.faces,
                                                  "tags": ["structural"]}])
    res = _run("plan", alone, "-o", tmp_path / "c", "-c", "pipeline.yaml")
    assert res.exit_code == 0 and "none tagged rigid, field, character" in res.output, res.output


def test_invalid_nodes_are_not_read():
    """A node inside geometry (invalid) holds whatever its fill gave it; a read drops its trilinear weight
    and renormalises the others (what a point beside a solid wall reads), and a cell with no valid corner
    reads the plain trilinear."""
    n = bricks.NODES
    values = np.tile(np.array([0.0, 0.0, 0.0, 0.5], np.float32), (1, n, n, n, 1))
    valid = np.ones((1, n, n, n), bool)
    values[0, 0, 0, 1] = [0.3, 0.3, 0.3, 0.0]  # node x = 1, y = 0, z = 0: garbage, and invalid
    valid[0, 0, 0, 1] = False
    lay = bricks.Layout(np.zeros(3), 1.0, (1, 1, 1), np.array([0]))
    vol = bricks.Volume(lay, values, valid, 1.0, 1.0)
    pts = np.array([[0.7, 0.2, 0.1], [0.99, 0.01, 0.01], [2.5, 2.5, 2.5]])
    np.testing.assert_allclose(bricks.sample(vol, pts), np.tile([0.0, 0.0, 0.0, 0.5], (3, 1)), atol=1e-12)
    values[0] = [0.0, 0.0, 0.0, 0.25]
    valid[:] = False
    np.testing.assert_allclose(bricks.sample(vol, pts)[:, 3], 0.25, atol=1e-12)


def test_node_budget_is_kept_and_per_object_overrides_are_refused(roofed, tmp_path):
    """max_nodes bounds the distinct nodes baked (the spacing widened, with a warning naming both); an
    object's extras.bake.level_volume is one error line (exit 2: the volume is one bake per level)."""
    level = load_level(roofed)
    s = volume_stage.Settings(samples=16, check_points=0, max_nodes=2000)
    (task,) = volume_stage.tasks(level, lambda o: s)
    r = volume_stage.bake(task, jobs=2)
    assert len(r.se) <= 2000 and r.layout.spacing > 0.5
    assert any("node spacing raised from 0.5" in w and "max_nodes 2000" in w for w in r.warnings)
    objs = [{"name": o.name, "vertices": o.vertices, "faces": o.faces, "tags": sorted(o.tags - {"rigid"})}
            for o in level.objects]
    objs[1]["settings"] = {"level_volume": {"samples": 64}}
    bad = write_level(tmp_path / "bad.glb", objs)
    res = _run("plan", bad, "-o", tmp_path / "o", "-c", "pipeline.yaml")
    assert res.exit_code == 2 and res.output.count("\n") == 1 and "one bake per level" in res.output, res.output
