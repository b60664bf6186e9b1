"""The previewer's window (`bake.preview.window`) through moderngl-window's headless backend on llvmpipe: the
picture is the composite of what the GPU HZB kept, the toggles change what they name, frozen culling keeps
the frozen view's decisions, the overlays draw, and the fly camera moves as its keys say."""
from __future__ import annotations

import math

import numpy as np
import pytest
from click.testing import CliRunner

from bake.visibility import hzb, views
from bake.preview import window as window_mod
from bake.preview.headless import Previewer
from bake.cli import main
from test_validate import bake_objects

W, H = 160, 96
#: In front of the building: the box behind it (object 3) is hidden; the crate (a field) in view.
FRONT = ((1.5, 1.5, 6.0), (1.0, 0.4, -3.0))
#: Inside the building (the box "behind" it stands inside it): the box is seen.
INSIDE = ((0.0, 1.5, -2.4), (0.0, 0.25, -4.5))


@pytest.fixture(scope="module")
def baked(tmp_path_factory):
    return bake_objects(tmp_path_factory.mktemp("window"))[1]


@pytest.fixture(scope="module")
def session(baked):
    import moderngl_window as mglw

    win = mglw.get_local_window_cls("headless")(size=(W, H), gl_version=(4, 3), backend="egl")
    mglw.activate_context(window=win)
    preview = Previewer(baked, (W, H), 2, ctx=win.ctx)
    preview.load()
    s = window_mod.Session(preview, window_mod.FlyCamera.from_view(hzb.look_at(*FRONT), 1.0))
    yield s, win
    preview.close()
    win.destroy()


def _show(s, win, toggles: dict | None = None, camera=FRONT) -> np.ndarray:
    """One frame with the given toggles (the rest on, timings off, culling live) as (H, W, 3) uint8, top row
    first."""
    s.toggles.update({k: k in ("baked", "fields", "characters") for k in s.toggles})
    s.toggles.update(toggles or {})
    s.frozen = None
    s.camera = window_mod.FlyCamera.from_view(hzb.look_at(*camera), 1.0)
    s.frame(win.fbo)
    return np.frombuffer(win.fbo.read(components=3), np.uint8).reshape(H, W, 3)[::-1]


def test_picture_is_the_composite_of_the_objects_culling_kept(session):
    """The window's gray equals the compositor's AO at every pixel (to 8-bit rounding), the box behind the
    building is culled (as `bake.visibility.hzb.test_aabbs` decides on the same depth) and not drawn."""
    s, win = session
    rgb = _show(s, win)
    frame = s.preview.comp.read()
    expected = np.where(frame["id"] > 0, frame["ao"], 1.0)
    assert np.abs(rgb[..., 0] / 255.0 - expected).max() <= 0.5 / 255 + 1e-6
    assert (rgb[..., 0] == rgb[..., 2]).all()  # gray: no overlay
    p = s.preview
    visible, reference = p.cull.judge(p.occ_mesh, s.camera.view(), p.proj, p.bounds, views.NEAR, p.margin)
    np.testing.assert_array_equal(s.visible, reference)
    names = [o.name for o in p.objects]
    hidden = names.index("box_behind")
    assert not s.visible[hidden] and s.visible.sum() == len(names) - 1
    assert (hidden + 1) not in frame["id"]
    assert expected[frame["id"] > 0].min() < 0.9  # the crate's field darkens the ground in view


def _gray(frame: dict, channel: str) -> np.ndarray:
    return np.where(frame["id"] > 0, frame[channel], 1.0)


def test_toggles_change_what_they_name(session):
    """Fields off: the picture is the baked AO (lightmaps and vertex AO) alone; baked off: the field term
    alone; each differs from the composite where the other term darkens (to 8-bit rounding otherwise)."""
    s, win = session
    both = _show(s, win)[..., 0] / 255.0
    frame = s.preview.comp.read()
    baked, field = _gray(frame, "baked"), _gray(frame, "field")
    assert baked.min() < 0.9 and field.min() < 0.9  # both terms darken something in view
    no_fields = _show(s, win, {"fields": False})[..., 0] / 255.0
    assert np.abs(no_fields - baked).max() <= 0.5 / 255 + 1e-6
    no_baked = _show(s, win, {"baked": False})[..., 0] / 255.0
    assert np.abs(no_baked - field).max() <= 0.5 / 255 + 1e-6
    assert np.abs(no_fields - both).max() > 0.05 and np.abs(no_baked - both).max() > 0.05
    assert s.key("2") == "fields" and not s.toggles["fields"] and s.key("z") is None


def test_frozen_culling_keeps_the_frozen_views_decisions(session):
    """Frozen in front of the building, moved inside it: the box there stays culled and undrawn; unfrozen
    there, it is drawn."""
    s, win = session
    names = [o.name for o in s.preview.objects]
    hidden = names.index("box_behind")
    _show(s, win)
    s.key("f")
    assert s.frozen is not None
    s.camera = window_mod.FlyCamera.from_view(hzb.look_at(*INSIDE), 1.0)
    s.frame(win.fbo)
    assert not s.visible[hidden] and (hidden + 1) not in s.preview.comp.read()["id"]
    assert "FROZEN" in s.caption()
    s.key("f")
    assert s.frozen is None
    s.frame(win.fbo)
    assert s.visible[hidden] and (hidden + 1) in s.preview.comp.read()["id"]


def test_overlays_draw_occluders_and_culled_boxes(session):
    """Occluders on: pixels tinted blue; culled boxes on (the box behind the building culled): red edges;
    the timings text changes the top-left corner."""
    s, win = session
    plain = _show(s, win).astype(int)
    occ = _show(s, win, {"occluders": True}).astype(int)
    building = s.preview.comp.read()["id"] == 1 + [o.name for o in s.preview.objects].index("building")
    tinted = (occ[..., 2] - occ[..., 0]) > 20
    assert building.sum() > 200 and tinted[building].mean() > 0.95
    culled = _show(s, win, {"culled": True}).astype(int)
    red = (culled[..., 0] - culled[..., 1]) > 100
    assert red.sum() > 10 and not ((plain[..., 0] - plain[..., 1]) > 100).any()
    text = _show(s, win, {"timings": True}).astype(int)
    assert (text[:24, :W // 2] != plain[:24, :W // 2]).any() and "culled 1/4" in s.caption()


def test_fly_camera():
    """from_view inverts look_at; W moves `speed` per second ahead, diagonals at the same speed, Q/E along
    world y; a drag right turns right; pitch stops short of straight up."""
    eye, target = np.array([1.0, 2.0, 3.0]), np.array([4.0, 1.0, -2.0])
    cam = window_mod.FlyCamera.from_view(hzb.look_at(eye, target), 2.0)
    np.testing.assert_allclose(cam.view(), hzb.look_at(eye, target), atol=1e-12)
    ahead = (target - eye) / np.linalg.norm(target - eye)
    np.testing.assert_allclose(cam.moved({"w"}, 0.5).eye, eye + ahead, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(cam.moved({"w", "d"}, 1.0).eye - eye), 2.0, atol=1e-12)
    np.testing.assert_allclose(cam.moved({"e"}, 1.0).eye, eye + [0, 2, 0], atol=1e-12)
    assert np.dot(cam.turned(50, 0).forward() - cam.forward(), cam.right()) > 0
    assert cam.turned(0, -1e6).pitch == pytest.approx(math.radians(89.4))


def test_cli_window(baked, monkeypatch):
    """`bake preview OUT --window headless --frames 2` shows two frames and prints the last one's figures;
    with no display, the default window is one error line, exit 2."""
    res = CliRunner().invoke(main, ["preview", str(baked), "--window", "headless", "--frames", "2", "--size", "96x64"])
    assert res.exit_code == 0, res.output
    assert "culled" in res.output and "frame" in res.output
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    res = CliRunner().invoke(main, ["preview", str(baked), "--frames", "1"])
    assert res.exit_code == 2
    assert res.output.count("\n") == 1 and "--headless" in res.output, res.output


def test_characters_toggle_removes_the_ellipsoids_darkening(tmp_path):
    """A character (one ellipsoid) on a floor, only character_ao baked: with characters on, the floor at
    its feet is darker than 0.9 and the picture equals the compositor's field term; key 3 turns them off
    and every drawn pixel reads 1 (no other AO was baked)."""
    import moderngl_window as mglw

    from conftest import box, write_level

    body_v, body_f = box((-0.2, 0.0, -0.15), (0.2, 1.8, 0.15))
    floor_v, floor_f = box((-3, -0.1, -3), (3, 0.0, 3))
    level = write_level(tmp_path / "lvl.glb", [
        {"name": "ground", "vertices": floor_v, "faces": floor_f, "tags": ["structural"]},
        {"name": "hero", "vertices": body_v, "faces": body_f, "tags": ["character"]}])
    res = CliRunner().invoke(main, ["level", str(level), "-o", str(tmp_path / "out"), "-c", "pipeline.yaml",
                                    "--only", "character_ao"])
    assert res.exit_code == 0, res.output
    win = mglw.get_local_window_cls("headless")(size=(W, H), gl_version=(4, 3), backend="egl")
    mglw.activate_context(window=win)
    preview = Previewer(tmp_path / "out", (W, H), 2, ctx=win.ctx)
    try:
        preview.load()
        camera = ((1.8, 1.6, 2.2), (0.0, 0.4, 0.0))
        s = window_mod.Session(preview, window_mod.FlyCamera.from_view(hzb.look_at(*camera), 1.0))
        on = _show(s, win, camera=camera)[..., 0] / 255.0
        frame = preview.comp.read()
        assert np.abs(on - _gray(frame, "field")).max() <= 0.5 / 255 + 1e-6
        assert on[frame["id"] > 0].min() < 0.9
        s.toggles.update({k: k in ("baked", "fields", "characters") for k in s.toggles})
        assert s.key("3") == "characters" and not s.toggles["characters"]
        s.frame(win.fbo)
        off = np.frombuffer(win.fbo.read(components=3), np.uint8).reshape(H, W, 3)[::-1][..., 0]
        assert (off[preview.comp.read()["id"] > 0] == 255).all()
    finally:
        preview.close()
        win.destroy()
