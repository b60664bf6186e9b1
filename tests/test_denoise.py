"""Denoising baked lightmaps (`bake.lightmaps.denoise`): the chart-bound, SE-guided a-trous filter, held
within the texels' noise, against exact AO and fields of known noise."""
from __future__ import annotations

import numpy as np
import trimesh

from bake.ao import analytic
from bake.lightmaps import denoise
from conftest import bake_lightmaps, footprint_means, grid, read_lightmapped


def _ground_under_sphere(tmp_path, **settings):
    """Ground texels (z = 0, 3 texels per unit) under a unit sphere at height 2: (their values, the exact
    footprint means of 1 - F, their SE), the sphere's tessellation bounding F as in test_lightmaps."""
    centre = np.array([0.0, 0.0, 2.0])
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    v, f, n = grid(12, -5.0, 5.0, -5.0, 5.0)
    plan, rep = bake_lightmaps(tmp_path, [
        {"name": "ground", "vertices": v, "faces": f, "normals": n, "tags": ["structural"]},
        {"name": "sphere", "vertices": np.asarray(sphere.vertices) + centre, "faces": np.asarray(sphere.faces),
         "tags": ["structural"]}], texels_per_unit=3, **settings)
    lm = read_lightmapped(tmp_path / "out", plan, "ground")

    def exact(p):
        to_c = centre - p
        d = np.linalg.norm(to_c, axis=1)
        return 1.0 - analytic.sphere(d, 1.0, np.arccos(to_c[:, 2] / d))

    mean = footprint_means(lm, exact)[0]
    ok = np.isfinite(mean)
    return lm.value[ok], mean[ok], lm.se[ok], rep


def test_denoising_brings_noisy_texels_nearer_the_exact_ao_within_their_noise(tmp_path):
    """At 16 rays per texel, the denoised texels are nearer the exact footprint means than the raw ones:
    RMS at most 3/4 of it (0.60 measured: the texels whose 16 rays all agree have SE 0 and cannot move,
    and the icosphere's facets, which both bakes share, stay against the exact sphere's AO). No texel
    moves more than BAND of its SE from its baked value. The same bake without denoising is the raw one:
    the rays, seeds and texels are the same."""
    raw, exact, se, _ = _ground_under_sphere(tmp_path / "raw", samples=16, denoise=False)
    smooth, exact2, _, rep = _ground_under_sphere(tmp_path / "denoised", samples=16, denoise=True)
    np.testing.assert_array_equal(exact, exact2)
    before, after = np.sqrt(np.mean((raw - exact) ** 2)), np.sqrt(np.mean((smooth - exact) ** 2))
    print(f"RMS against the exact AO: raw {before:.4f}, denoised {after:.4f} (mean SE {se.mean():.4f})")
    assert after <= 0.75 * before
    half = 2.0 ** -11  # half-float rounding of the page
    assert np.all(np.abs(smooth - raw) <= denoise.BAND * se + 2 * half)
    assert "denoise" in rep["stages"]["lightmap_ao"]["objects"][0]["phase_seconds"]


def test_charts_never_read_each_other_and_a_step_many_errors_tall_stays():
    """Two charts side by side, at 0.50 and 0.53 with SE 0.05 (apart by less than their noise, so only the
    chart ids keep them apart): each stays its value; read as one chart they would mix. Exact texels (SE
    0) stay exact. A noisy field with a step 20 SE tall (a contact's edge) in one chart: the filter lowers
    the noise away from the step (RMS against the truth at most half the raw's, the kernel averaging tens
    of texels) and keeps the step (the columns beside it unbiased; a blurred step is 2-3 SE off there). A tap does not jump a gap of invalid texels inside its chart (a wall on a floor):
    a strip beyond a 2-texel gap at another value leaves the texels before the gap as they were."""
    chart = np.full((32, 64), -1)
    chart[4:28, 4:30] = 0
    chart[4:28, 30:60] = 1
    value = np.where(chart == 0, 0.50, np.where(chart == 1, 0.53, 0.0))
    se = np.full(value.shape, 0.05)
    np.testing.assert_allclose(denoise.denoise(value, se, chart), value, rtol=0, atol=1e-12)
    mixed = denoise.denoise(value, se, np.where(chart >= 0, 0, -1))
    assert np.abs(mixed - value)[chart >= 0].max() > 1e-3  # the test can see a chart read across
    np.testing.assert_array_equal(denoise.denoise(value, np.zeros(value.shape), chart), value)
    gap = np.where(chart >= 0, 0, -1)
    gap[:, 30:32] = -1  # invalid texels of the same chart between the two strips
    np.testing.assert_allclose(denoise.denoise(value, se, gap)[4:28, 4:30], 0.50, rtol=0, atol=1e-12)
    rng = np.random.default_rng(4)
    h, w, sd = 48, 96, 0.02
    truth = np.where(np.arange(w)[None, :] < 48, 0.3, 0.7) + 0.001 * np.arange(h)[:, None]
    noisy = truth + rng.normal(0.0, sd, (h, w))
    one = np.zeros((h, w), np.int64)
    out = denoise.denoise(noisy, np.full((h, w), sd), one)
    far = np.abs(np.arange(w) - 47.5)[None, :].repeat(h, 0) > 2
    assert np.sqrt(np.mean((out - truth)[far] ** 2)) <= 0.5 * np.sqrt(np.mean((noisy - truth)[far] ** 2))
    # Kept, not blurred: each column within 4 texels of the step is unbiased, its mean over the h rows
    # within 4 of the raw noise's SE of a column mean (sd / sqrt(h); filtered noise is smaller). Blurring
    # biases those columns by up to the 3 SE the band allows (a box blur, clamped alike: 0.04-0.06).
    near = np.abs(np.arange(w) - 47.5) < 4
    assert np.all(np.abs((out - truth).mean(axis=0)[near]) <= 4 * sd / np.sqrt(h))
