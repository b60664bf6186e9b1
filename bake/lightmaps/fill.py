"""Texel filling: invalid texels from their chart's valid neighbours, dilation into the padding, gutters.

Order matters (docs/references.md, "Ray baking": padding covers bilinear taps and mips, filled before any
filtering): invalid texels first (inside their chart only, so no chart bleeds into another), then rings of
dilation around the charts (what bilinear taps at a chart's edge read), then every other texel of the page
from its nearest filled texel (what mips average in).
"""
from __future__ import annotations

import numpy as np

from ..tasks import fill_from_neighbours


def chart_edges(texels: np.ndarray, chart: np.ndarray, width: int) -> np.ndarray:
    """4-neighbour pairs (e, 2) of covered texels (ids y * width + x, ascending) in the same chart, as
    indices into `texels`."""
    edges = []
    for step, ok in ((1, texels % width != width - 1), (width, np.ones(len(texels), bool))):
        j = np.searchsorted(texels, texels + step)
        j = np.minimum(j, len(texels) - 1)
        pair = ok & (texels[j] == texels + step)
        pair &= chart[np.where(pair, j, 0)] == chart
        edges.append(np.stack([np.flatnonzero(pair), j[pair]], 1))
    return np.concatenate(edges)


def fill_invalid(values: np.ndarray, valid: np.ndarray, texels: np.ndarray, chart: np.ndarray,
                 width: int) -> tuple[np.ndarray, np.ndarray]:
    """Invalid texels (rows of values (T, k)) take the mean of their chart's valid 4-neighbours, ring by
    ring. A chart with no valid texel takes the mean of the object's valid texels (or 1, unoccluded, when
    the object has none). Returns the values and which texels were left without a chart neighbour."""
    filled, reached = fill_from_neighbours(values, valid, chart_edges(texels, chart, width))
    if not reached.all():
        fallback = values[valid].mean(axis=0) if valid.any() else np.ones(values.shape[1])
        filled[~reached] = fallback
    return filled, ~reached


#: The 8-neighbourhood of a pixel, itself left out.
_RING = np.ones((3, 3))
_RING[1, 1] = 0.0


def _neighbour_mean(image: np.ndarray, known: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel, the mean of its known 8-neighbours (h, w) and how many there are."""
    from scipy import ndimage  # 0.2-0.3 s to import: a bake without lightmaps never pays it

    total = ndimage.correlate(np.where(known, image, 0.0), _RING, mode="constant")
    count = ndimage.correlate(known.astype(np.float64), _RING, mode="constant")
    return total / np.maximum(count, 1.0), count


def dilate(image: np.ndarray, known: np.ndarray, rings: int) -> tuple[np.ndarray, np.ndarray]:
    """`rings` rings of dilation: each unknown pixel next to a known one takes their mean. Returns the image
    and the known mask after it."""
    image, known = image.astype(np.float64), known.copy()
    for _ in range(rings):
        mean, count = _neighbour_mean(image, known)
        grow = ~known & (count > 0)
        if not grow.any():
            break
        image[grow] = mean[grow]
        known |= grow
    return image, known


def fill_nearest(image: np.ndarray, known: np.ndarray, empty: float = 1.0) -> np.ndarray:
    """Every unknown pixel takes its nearest known pixel's value (Euclidean, ties to the lower index);
    an image with none known reads `empty`."""
    from scipy import ndimage

    if not known.any():
        return np.full(image.shape, empty)
    _, (iy, ix) = ndimage.distance_transform_edt(~known, return_indices=True)
    return image[iy, ix]
