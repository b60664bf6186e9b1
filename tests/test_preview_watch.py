"""`bake preview --watch` (`bake.preview.watch`): saving the level re-bakes only what changed and renders
again; the moved table's shadow moves in the new frame."""
from __future__ import annotations

import threading

import numpy as np
from click.testing import CliRunner

from bake import config, pipeline
from bake.preview import headless, watch
from bake.cli import main
from conftest import box, merge, write_level
from test_lightmaps import read_png16


def _objects(x: float) -> list[dict]:
    top = box((x - 0.6, 0.7, -0.4), (x + 0.6, 0.75, 0.4))
    legs = [box((x + dx - 0.03, 0.0, dz - 0.03), (x + dx + 0.03, 0.7, dz + 0.03)) for dx in (-0.55, 0.55)
            for dz in (-0.35, 0.35)]
    tv, tf = merge(top, *legs)
    gv, gf = box((-3, -0.1, -2), (3, 0.0, 2))
    return [{"name": "ground", "vertices": gv, "faces": gf, "tags": ["structural"]},
            {"name": "table_0", "vertices": tv, "faces": tf, "tags": ["field"]}]


def test_a_save_rebakes_what_changed_and_the_frame_follows(tmp_path):
    """The table moves 1.5 m in x in a save: one round trip; the ground's lightmap and vertex AO come from
    the cache (structural AO does not see props), the table is baked again; in the top view the floor
    where the table stood is brighter and where it stands now darker than before."""
    level = write_level(tmp_path / "lvl.glb", _objects(-0.8))
    out = tmp_path / "out"
    sets = ["--set", "vertex_ao.samples=16", "--set", "lightmap_ao.samples=16", "--set", "ao_fields.samples=16"]
    res = CliRunner().invoke(main, ["level", str(level), "-o", str(out), "-c", "pipeline.yaml", *sets])
    assert res.exit_code == 0, res.output
    cfg = config.with_overrides(config.load("pipeline.yaml", set(pipeline.STAGES)),
                                [s for s in sets if s != "--set"], set(pipeline.STAGES))
    preview = headless.Previewer(out, (96, 64), scale=1)
    views = [headless.hzb.look_at((0.0, 4.0, 0.01), (0.0, 0.0, 0.0))]
    shots = tmp_path / "shots"
    try:
        preview.load()
        preview.frames(views, shots)
        before = read_png16((shots / "view_0.png").read_bytes())
        trips = []

        def again() -> dict:
            preview.load()
            return preview.frames(views, shots)["totals"]

        # The save comes from another thread once the watch is ready, while it runs here (the GL context's
        # thread).
        saver = threading.Timer(0.2, lambda: write_level(tmp_path / "lvl.glb", _objects(0.7)))
        trips.extend(watch.watch(level, out, cfg, again, 1, 2, timeout=60, on_ready=saver.start))
        saver.join()
    finally:
        preview.close()
    assert len(trips) == 1 and "error" not in trips[0], trips
    trip = trips[0]
    print(f"round trip {trip['seconds']:.2f} s (bake {trip['bake_seconds']:.2f} s), baked {trip['baked']}")
    assert not any("ground" in names for names in trip["baked"].values())
    assert trip["baked"]["ao_fields"] == ["table_0"]
    after = read_png16((shots / "view_0.png").read_bytes())
    # Where the tables' centres fall on screen (the view's own projection), and the centroid of the darkness
    # (1 - AO) over the image before and after: it follows the table.
    m = preview.proj @ views[0]

    def column(x: float) -> float:
        clip = m @ np.array([x, 0.0, 0.0, 1.0])
        return (clip[0] / clip[3] + 1) / 2 * after.shape[1]

    def centroid(image: np.ndarray) -> float:
        dark = 1.0 - image
        return float((dark.sum(axis=0) * (np.arange(image.shape[1]) + 0.5)).sum() / dark.sum())

    assert abs(centroid(before) - column(-0.8)) < abs(centroid(before) - column(0.7))
    assert abs(centroid(after) - column(0.7)) < abs(centroid(after) - column(-0.8))
