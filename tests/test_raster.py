"""Conservative rasterization and footprint sampling (`bake.lightmaps.raster`) on layouts built in the test."""
from __future__ import annotations

import numpy as np

from bake.raytrace import rays
from bake.lightmaps import charts, raster
from bake.scene import SceneObject


def _flat_layout(uv: np.ndarray, size: int = 32):
    """Triangles whose world positions are their UVs (z = 0), so a world point reads back its UV."""
    faces = np.arange(len(uv)).reshape(-1, 3)
    lay = charts.Layout(np.arange(len(uv)), faces, uv, np.zeros(len(faces), np.int64), size, size, 1.0)
    obj = SceneObject("flat", 0, 0, np.c_[uv, np.zeros(len(uv))], np.tile([0.0, 0.0, 1.0], (len(uv), 1)),
                      faces, [], frozenset())
    return lay, obj


def _area(t: np.ndarray) -> np.ndarray:
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    return np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) / 2


def test_footprints_cover_each_triangle_exactly_and_every_touched_texel():
    """Random triangles, big and thin, either winding: the sub-triangles of each face add up to its UV area
    (the clipping loses nothing beyond fragments under MIN_AREA); a texel's footprint is at most the texel;
    and every texel whose centre lies inside a triangle is covered (conservative, so a superset)."""
    rng = np.random.default_rng(1)
    uv = np.concatenate([rng.uniform(0, 30, (300, 2)), rng.uniform(0, 30, (3, 2)) * [1, 1e-3] + [0, 10]])
    uv = uv[: len(uv) // 3 * 3]
    lay, _ = _flat_layout(uv)
    fp = raster.rasterize(lay)
    tri = uv[lay.faces]
    per_face = np.bincount(fp.face, weights=_area(fp.corners), minlength=len(tri))
    n_small = np.count_nonzero(_area(tri) <= raster.MIN_AREA)
    lost = np.abs(per_face - _area(tri))
    assert lost.max() < 1e-6 and n_small == fp.zero_area_faces
    assert np.all(fp.area <= 1 + 1e-12) and np.all(np.diff(fp.texels) > 0)
    xs = np.arange(32) + 0.5
    cx, cy = np.meshgrid(xs, xs, indexing="ij")
    centres = np.c_[cx.ravel(), cy.ravel()]
    for t in tri[:50]:
        m = np.array([t[1] - t[0], t[2] - t[0]]).T
        b = np.linalg.solve(m, (centres - t[0]).T).T
        inside = (b > 1e-9).all(axis=1) & (b.sum(axis=1) < 1 - 1e-9)
        ids = (np.floor(centres[inside, 1]) * 32 + np.floor(centres[inside, 0])).astype(np.int64)
        assert np.isin(ids, fp.texels).all()


def test_samples_stay_in_their_texel_and_spread_evenly():
    """Footprint samples of each texel land inside it and on the surface (world = UV here), and cover a
    fully covered texel uniformly: each quarter of it gets a quarter of the points, within 4 binomial SD;
    their directions are cosine-distributed about the normal."""
    uv = np.array([[0.0, 0.0], [8.0, 0.0], [0.0, 8.0], [8.0, 0.0], [8.0, 8.0], [0.0, 8.0]])
    lay, obj = _flat_layout(uv, size=8)
    fp = raster.rasterize(lay)
    pt = raster.patches(fp, obj, lay, np.zeros(3))
    k = 4096
    rec = np.repeat(np.arange(len(fp.texels)), k)
    net = np.random.default_rng(2).random((k, 4))  # one replicate, no shift: net dimensions 2-3 place points
    pos, dirs = raster.texel_rays(fp, pt, np.arange(len(fp.texels)), net, np.zeros((len(fp.texels), 1, 4)))
    texel = fp.texels[rec]
    tx, ty = texel % 8, texel // 8
    eps = 1e-4  # the origins sit a few ULPs off the surface, and float32
    assert np.all((pos[:, 0] >= tx - eps) & (pos[:, 0] <= tx + 1 + eps))
    assert np.all((pos[:, 1] >= ty - eps) & (pos[:, 1] <= ty + 1 + eps))
    # Lifted off the surface along the front normal by the patch's ULP step (at most that of 8 units).
    assert np.all((pos[:, 2] > 0) & (pos[:, 2] <= rays.offset_step(np.float32(8.0))))
    # Directions: unit, about the normal +z, cosine-distributed: E[cos theta] = 2/3 within 4 SD (Var = 1/18;
    # every texel shares the k net points, so k independent ones).
    assert np.allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-5) and np.all(dirs[:, 2] >= 0)
    assert abs(dirs[:, 2].mean() - 2 / 3) < 4 * np.sqrt(1 / 18 / k)
    quarter = (pos[:, 0] - tx >= 0.5).astype(int) * 2 + (pos[:, 1] - ty >= 0.5)
    counts = np.stack([np.bincount(quarter[rec == r], minlength=4) for r in range(len(fp.texels))])
    assert np.all(np.abs(counts - k / 4) < 4 * np.sqrt(k * 0.25 * 0.75))
