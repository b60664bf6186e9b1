"""Denoising a baked lightmap rectangle: an edge-avoiding a-trous filter within each chart, guided by the
texels' own standard errors.

A texel's AO is the mean of its rays, so at a few tens of rays neighbouring texels differ by their noise
(SE ~0.02 at 64): on a flat floor that reads as mottling, which RMS figures barely show but a viewer does.
The filter is the a-trous wavelet transform with edge-stopping weights (Dammertz, Sewtz, Hanika, Lensch,
"Edge-Avoiding A-Trous Wavelet Transform for fast Global Illumination Filtering", HPG 2010), its range
weight scaled by the variance of the two values as SVGF does (Schied et al., "Spatiotemporal
Variance-Guided Filtering", HPG 2017): per pass, a 5 x 5 B3-spline kernel with holes of 2^pass texels,
each tap weighted by exp(-(v_p - v_q)^2 / (2 SIGMA^2 (se_p^2 + se_q^2))), so values apart by their noise
mix and a contact's step, many SEs tall, does not; the variances are carried through each pass. Taps
only read valid texels of the texel's own chart reached along a straight run of them: no chart bleeds
into another, no padding is read, and no tap jumps the texels under a wall. Each texel is then
held within BAND SE of its baked value, which leaves exact texels (SE 0) exact. The texels inside
geometry are filled from the result and the padding dilated afterwards (the stage). A compiled
loop per band of rows; each texel is computed alone, so the bytes do not depend on the thread count.
"""
from __future__ import annotations

import numpy as np

from ..compiled import compiled
from ..raytrace import rays

#: Passes of the a-trous filter (taps 1, 2, 4 texels apart: a reach of 2 + 4 + 8 texels).
PASSES = 3
#: Range of the edge-stopping weight, in standard errors of the difference of two texels.
SIGMA = 1.0
#: Standard errors a texel's denoised value may move from its baked one.
BAND = 3.0
#: The B3-spline kernel's weights per axis.
_KERNEL = np.array([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0


@compiled
def _pass(value, var, chart, step, kernel, sigma2, out_value, out_var, y0, y1):  # pragma: no cover
    """One a-trous pass over rows y0:y1 of (h, w) arrays: texels with chart >= 0 are filtered from the taps
    of their own chart reached along a straight run of its texels, the others copied."""
    h, w = value.shape
    for y in range(y0, y1):
        for x in range(w):
            c = chart[y, x]
            if c < 0:
                out_value[y, x] = value[y, x]
                out_var[y, x] = var[y, x]
                continue
            vp, sp = value[y, x], var[y, x]
            total = 0.0
            acc = 0.0
            acc_var = 0.0
            for j in range(5):
                yy = y + (j - 2) * step
                if yy < 0 or yy >= h:
                    continue
                for i in range(5):
                    xx = x + (i - 2) * step
                    if xx < 0 or xx >= w or chart[yy, xx] != c:
                        continue
                    # Only along a straight run of the chart's valid texels: never across the texels
                    # under a wall standing on the floor.
                    dy, dx = (j - 2) * step, (i - 2) * step
                    n = max(abs(dx), abs(dy))
                    blocked = False
                    for t in range(1, n):
                        if chart[y + (2 * dy * t + n) // (2 * n), x + (2 * dx * t + n) // (2 * n)] != c:
                            blocked = True
                            break
                    if blocked:
                        continue
                    d = value[yy, xx] - vp
                    spread = sp + var[yy, xx]
                    if spread > 0.0:
                        weight = kernel[j] * kernel[i] * np.exp(-d * d / (2.0 * sigma2 * spread))
                    elif d == 0.0:
                        weight = kernel[j] * kernel[i]
                    else:
                        continue
                    total += weight
                    acc += weight * value[yy, xx]
                    acc_var += weight * weight * var[yy, xx]
            out_value[y, x] = acc / total
            out_var[y, x] = acc_var / (total * total)


def denoise(value: np.ndarray, se: np.ndarray, chart: np.ndarray, jobs: int = 1) -> np.ndarray:
    """The filtered AO (module docstring) of texel values (h, w) with their SE (h, w); chart (h, w) is each
    valid texel's chart (-1: not filtered, never read). Filtered values are held within BAND SE of their
    own; the others are returned as they were. Bands of rows on `jobs` threads (each texel is computed
    alone: the result does not depend on it)."""
    v = np.array(value, np.float64)  # a copy: the passes write into it and into out_v in turn
    var = np.asarray(se, np.float64) ** 2
    chart = np.ascontiguousarray(chart, np.int64)
    out_v, out_var = np.empty_like(v), np.empty_like(var)
    bands = np.linspace(0, len(v), max(1, jobs) * 4 + 1).astype(np.int64)
    for k in range(PASSES):
        rays.parallel_map(lambda b: _pass(v, var, chart, 1 << k, _KERNEL, SIGMA * SIGMA, out_v, out_var,
                                          bands[b], bands[b + 1]), range(len(bands) - 1), jobs)
        v, out_v = out_v, v
        var, out_var = out_var, var
    band = BAND * np.asarray(se, np.float64)
    return np.where(chart >= 0, np.clip(v, value - band, value + band), value)
