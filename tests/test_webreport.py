"""The web report (bake.webreport): `bake level` writes report.html with views, lightmap pages with chart
outlines, plots and a three.js 3D view; Debian's chromium (headless, driven by playwright) loads the
market's report from a file URL with no console error, a canvas that is not blank, and, from a given camera,
the baked AO the previewer draws from it (lightmaps and vertex AO, no fields)."""
from __future__ import annotations

import base64
import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from bake.cli import main
from bake.visibility import hzb, views

MARKET = Path(__file__).resolve().parents[1] / "assets" / "market" / "market.glb"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
#: The page's picture size for the comparison.
W, H = 320, 180
#: Pixels whose 3 x 3 neighbourhood in the previewer shows one object and whose AO varies there by less
#: than this are compared: edges and AO steps move by a pixel between two rasterizers.
FLAT = 0.04
#: The comparison's bounds: 8-bit rounding (0.002), swiftshader's and Mesa's bilinear weights (8-bit
#: sub-texel precision: up to 1/256 of a texel-to-texel step), the page's PNG page (8 bits per texel
#: in the browser) against the previewer's EXR page: each well under 0.01 on a flat pixel.
RMS_BOUND, COVER_BOUND = 0.01, 0.98


def _chromium():
    if CHROMIUM is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed (.ci/run installs Debian's chromium)")
        pytest.skip("chromium is not installed (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    return sync_playwright, CHROMIUM


@pytest.fixture(scope="module")
def market_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("webreport") / "market"
    res = CliRunner().invoke(main, ["level", str(MARKET), "-o", str(out), "-c", "pipeline.yaml", "--jobs", "2",
                                    "--set", "vertex_ao.samples=16", "--set", "lightmap_ao.samples=16",
                                    "--set", "ao_fields.samples=16", "--set", "level_volume.samples=16"])
    assert res.exit_code == 0, res.output
    assert "report.html:" in res.output and "3D view left out" not in res.output, res.output
    return out


def _camera(out: Path) -> tuple[np.ndarray, np.ndarray]:
    """A seeded eye-height view of the level as (eye, target)."""
    from bake.scene import load_level
    from bake import tasks

    objs = load_level(out / "level.glb").objects
    verts = np.concatenate([o.vertices for o in objs])
    view = views.cameras(tasks.occluder_scene(objs), verts.min(axis=0), verts.max(axis=0), 1, 3)[0]
    cam = np.linalg.inv(view)
    return cam[:3, 3], cam[:3, 3] - cam[:3, 2]


def test_the_report_holds_what_was_baked(market_report):
    html = (market_report / "report.html").read_text()
    for text in ("this run:", "the level", "3D view", "chart outlines", "error against rays and seconds",
                 "report/three.js", "report/data.js", "row-crate_00"):
        assert text in html, text
    assert (market_report / "report" / "three.js").stat().st_size > 1e6


def test_no_report_pictures_writes_tables_only(tmp_path):
    from conftest import write_level, box

    v, f = box((0, 0, 0), (1, 1, 1))
    level = write_level(tmp_path / "l.glb", [{"name": "crate", "vertices": v, "faces": f}])
    res = CliRunner().invoke(main, ["level", str(level), "-o", str(tmp_path / "out"), "--no-report-pictures",
                                    "--set", "vertex_ao.samples=8"])
    assert res.exit_code == 0 and "report.html:" not in res.output, res.output
    html = (tmp_path / "out" / "report.html").read_text()
    assert "<table>" in html and "3D view" not in html and not (tmp_path / "out" / "report").exists()


def test_the_market_report_in_a_real_browser(market_report, tmp_path):
    sync_playwright, chromium = _chromium()
    from bake.preview import headless

    eye, target = _camera(market_report)
    hash_ = f"#camera={','.join(f'{x:.6f}' for x in (*eye, *target))}&size={W}x{H}&mode=ao"
    errors = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=["--use-angle=swiftshader",
                                                                    "--enable-unsafe-swiftshader", "--no-sandbox"])
        try:
            page = browser.new_page(viewport={"width": 1200, "height": 900})
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto((market_report / "report.html").as_uri() + hash_)
            page.wait_for_function("window.__bakeReady === true", timeout=120_000)
            assert "WebGL" in page.inner_text("#view3d-status")
            page.screenshot(path=str(tmp_path / "page_top.png"))  # the flags, the views, the 3D view
            canvas = page.locator("#view3d canvas")
            grab = "document.querySelector('#view3d canvas').toDataURL('image/png').split(',')[1]"
            shot_ao = base64.b64decode(page.evaluate(grab))  # the canvas's own pixels, unscaled
            page.click("#view3d-ao")
            shot_plain = base64.b64decode(page.evaluate(grab))
            page.click("#view3d-ao")
            box = canvas.bounding_box()
            page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] * 0.8)
            picked = page.inner_text("#view3d-info")
            page.screenshot(path=str(tmp_path / "page.png"))
        finally:
            browser.close()
    assert not errors, errors
    assert "click an object" not in picked and "stage" in picked  # a row was shown
    (tmp_path / "ao_on.png").write_bytes(shot_ao)
    (tmp_path / "ao_off.png").write_bytes(shot_plain)
    from PIL import Image
    import io

    ao = np.asarray(Image.open(io.BytesIO(shot_ao)).convert("RGB"), float) / 255.0
    plain = np.asarray(Image.open(io.BytesIO(shot_plain)).convert("RGB"), float) / 255.0
    assert ao.shape == (H, W, 3)
    page_covered = ao.max(axis=2) > 0  # the page clears to black; AO 0 is never reached on a face
    assert 0.3 < page_covered.mean() and np.std(ao[page_covered, 0]) > 0.02  # not blank, not flat
    assert np.abs(ao - plain).max() > 0.2  # AO off changes the picture

    preview = headless.Previewer(market_report, (W, H))
    try:
        preview.load()
        view = hzb.look_at(eye, target)
        preview.comp.draw(view, preview.proj, fields=False, characters=False, volume=False)
        frame = preview.comp.read()
    finally:
        preview.close()
    ids, baked = frame["id"], frame["baked"]
    covered = ids > 0
    assert (covered == page_covered).mean() >= COVER_BOUND
    pad = np.pad(ids, 1, mode="edge")
    same = np.all([pad[1 + dy:1 + dy + H, 1 + dx:1 + dx + W] == ids for dy in (-1, 0, 1) for dx in (-1, 0, 1)], axis=0)
    bp = np.pad(baked, 1, mode="edge")
    spread = np.max([np.abs(bp[1 + dy:1 + dy + H, 1 + dx:1 + dx + W] - baked)
                     for dy in (-1, 0, 1) for dx in (-1, 0, 1)], axis=0)
    flat = covered & page_covered & same & (spread < FLAT)
    assert flat.mean() > 0.3
    diff = ao[..., 0][flat] - baked[flat]
    rms = math.sqrt(float(np.mean(diff ** 2)))
    print(f"page vs previewer from one camera: rms {rms:.4f} over {flat.sum()} flat pixels; "
          f"coverage agreement {(covered == page_covered).mean():.4f}")
    assert rms <= RMS_BOUND
