"""AO fields at run time: load, sample, evaluate and compose (the reference the previewer must match).

Encoding (docs/stages.md, "ao_fields"; docs/references.md, "Zonal harmonics and the field encoding"): with Vbar the mean
visibility over the sphere and v the mean of visibility times direction, the linear SH reconstruction is
V(w) ~ Vbar + 3 v.w and the cosine-weighted AO of a receiver with unit normal n is Vbar + 2 v.n. A field
stores A = (rgb = sqrt(3) v, a = Vbar), so AO = a + (2 / sqrt(3)) rgb.n, and the identity (nothing
occludes) is (0, 0, 0, 1). rgb is stored in the object's frame: a field moves and turns with its object.

Two fields compose as 2-band SH products of visibilities (never occlusions): P.rgb = B.a A.rgb + A.a B.rgb
and P.a = A.B (the exact truncated product, "dot") or A.a B.a (the fixed-function blend, "fixed").
"""
from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..formats import images
from . import grid as grid_mod

SQRT3 = math.sqrt(3.0)
#: A of a point nothing occludes.
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0], np.float32)
#: The encoding's name in the JSON sidecar.
ENCODING = "sh2_visibility: rgb = sqrt(3) * mean(V w) (object frame), a = mean(V)"
PRODUCTS = ("dot", "fixed")


@dataclass
class Field:
    """One object's field: values (nz, ny, nx, 4) float32 A at the nodes of the object-space box
    [lo, hi] (`grid`); transform (4, 4): object -> world at bake time; D and p it was baked with."""

    name: str
    values: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    transform: np.ndarray
    distance: float
    falloff: float

    @property
    def dims(self) -> tuple[int, int, int]:
        nz, ny, nx, _ = self.values.shape
        return nx, ny, nz


def encode(vbar: np.ndarray, v: np.ndarray) -> np.ndarray:
    """A (n, 4) float32 from mean visibility (n,) and mean visibility times direction (n, 3)."""
    return np.concatenate([SQRT3 * np.asarray(v), np.asarray(vbar)[:, None]], axis=1).astype(np.float32)


def rotation(linear: np.ndarray) -> np.ndarray:
    """The orthogonal factor of a linear part (polar decomposition): how directions turn with the object.
    A scaled object's visibility directions are carried by its rotation alone."""
    u, _, vt = np.linalg.svd(np.asarray(linear, np.float64))
    return u @ vt


def load(path: Path) -> Field:
    """A field from its JSON sidecar (`OUT/fields/<object>.json`) and the EXR atlas it names."""
    path = Path(path)
    meta = json.loads(path.read_text())
    image = images.rgba(images.read_exr(path.parent / meta["texture"])[0])
    dims = tuple(meta["dims"])
    return Field(meta["object"], grid_mod.from_atlas(image, dims), np.array(meta["bounds_object"][0]),
                 np.array(meta["bounds_object"][1]), np.array(meta["transform"]), float(meta["distance"]),
                 float(meta["falloff"]))


def _cell(field: Field, points: np.ndarray, transform: np.ndarray | None):
    """Per world point (n, 3): whether it is inside the box, its cell's lower node index (n, 3) and the
    fractions (n, 3) within the cell, in the frame of `transform` (object -> world; None: as baked)."""
    m = field.transform if transform is None else np.asarray(transform, np.float64)
    top = np.array(field.dims) - 1
    with np.errstate(invalid="ignore", over="ignore"):  # NaN and inf points are outside
        local = (np.asarray(points, np.float64) - m[:3, 3]) @ np.linalg.inv(m[:3, :3]).T
        g = (local - field.lo) / (field.hi - field.lo) * top
        inside = np.all((g >= 0) & (g <= top), axis=1)
    g = np.where(inside[:, None], g, 0.0)
    i0 = np.minimum(np.floor(g).astype(np.int64), top - 1)
    return inside, i0, g - i0


def corners(i0: np.ndarray):
    """The 8 node indices (n, 3) of each cell, x fastest: corner k has offset ((k & 1), (k >> 1) & 1, k >> 2)."""
    for k in range(8):
        yield i0 + np.array([k & 1, (k >> 1) & 1, k >> 2])


def trilinear(read: Callable[[np.ndarray], np.ndarray], i0: np.ndarray, frac: np.ndarray) -> np.ndarray:
    """Trilinear values (n, c) float64 in cells with lower node i0 (n, 3) (x, y, z) at fractions frac (n, 3);
    read(i) gives the values (n, c) of nodes i (n, 3). The lerps a + t (b - a), along x, then y, then z,
    return equal corners exactly."""
    c = [read(i).astype(np.float64) for i in corners(i0)]
    for axis in range(3):
        t = frac[:, axis:axis + 1]
        c = [a + t * (b - a) for a, b in zip(c[0::2], c[1::2])]
    return c[0]


def sample(field: Field, points: np.ndarray, transform: np.ndarray | None = None) -> np.ndarray:
    """A (n, 4) at world points (n, 3): trilinear over the nodes, rgb turned into the world frame.

    transform: the object's current object -> world matrix (4, 4); None: where it was baked. Points
    outside the box (or NaN) read the identity, as do points on its boundary, whose nodes hold it: the
    lerps a + t (b - a), along x, then y, then z, return equal corners exactly.
    """
    m = field.transform if transform is None else np.asarray(transform, np.float64)
    inside, i0, frac = _cell(field, points, m)
    out = trilinear(lambda i: field.values[i[:, 2], i[:, 1], i[:, 0]], i0, frac)
    out[~inside] = IDENTITY
    out[:, :3] = out[:, :3] @ rotation(m[:3, :3]).T
    return out


def evaluate(values: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """AO (n,) in [0, 1] of receivers with unit world normals (n, 3) from A (n, 4): a + (2/sqrt(3)) rgb.n."""
    values = np.asarray(values, np.float64)
    return np.clip(values[:, 3] + (2.0 / SQRT3) * np.einsum("ij,ij->i", values[:, :3], normals), 0.0, 1.0)


def compose(values: np.ndarray, product: str = "dot") -> np.ndarray:
    """The product of k fields' A at the same receivers, values (k, n, 4) -> (n, 4), in an order-independent
    form: P.rgb = sum_i rgb_i prod_{j != i} a_j, and P.a = prod_i a_i, plus, for "dot", the pair terms
    sum_{i < j} (rgb_i . rgb_j) prod_{l != i, j} a_l. For k = 2 these are exactly the talk's blend (the
    exact 2-band product). For more it is a truncation to second order in rgb: chaining the blend adds
    third-order terms that depend on the order, and the exact 2-band projection of the product has
    symmetric third-order (and, for a, fourth-order) terms; both are left out. With "fixed" it is exactly
    what chaining the fixed-function blend gives, in any order. The fields are put in a canonical order per
    receiver first, so even rounding is the same whatever order they come in. k = 0 gives the identity."""
    if product not in PRODUCTS:
        raise ValueError(f"product must be one of {PRODUCTS}, got {product!r}")
    values = np.asarray(values, np.float64)
    k, n = values.shape[:2]
    if k == 0:
        return np.tile(IDENTITY.astype(np.float64), (n, 1))
    order = np.lexsort(values.transpose(2, 0, 1)[::-1], axis=0)  # by r, then g, b, a, per receiver
    values = np.take_along_axis(values, order[..., None], axis=0)
    a, rgb = values[..., 3], values[..., :3]
    out = np.zeros((n, 4))
    out[:, 3] = np.prod(a, axis=0)
    for i in range(k):
        out[:, :3] += rgb[i] * np.prod(np.delete(a, i, axis=0), axis=0)[:, None]
    if product == "dot":
        for i, j in itertools.combinations(range(k), 2):
            out[:, 3] += np.einsum("ij,ij->i", rgb[i], rgb[j]) * np.prod(np.delete(a, [i, j], axis=0), axis=0)
    return out


def ao(fields: list[Field], points: np.ndarray, normals: np.ndarray, transforms: list | None = None,
       product: str = "dot") -> np.ndarray:
    """AO (n,) at world receivers (points, unit normals (n, 3)) under several fields composed."""
    transforms = transforms or [None] * len(fields)
    return evaluate(compose(np.stack([sample(f, points, t) for f, t in zip(fields, transforms)])
                            if fields else np.zeros((0, len(points), 4)), product), normals)
