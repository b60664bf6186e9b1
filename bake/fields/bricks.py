"""The level AO volume at run time: its sparse brick layout, storage, loading and sampling (the reference the
previewer must match).

Nodes sit on a world-aligned lattice, node (i, j, k) at lo + spacing (i, j, k). The lattice is cut into
bricks of BRICK cells a side; only some bricks are stored (`bake.fields.volume`: within D of structure and
not wholly inside it). A stored brick holds its NODES^3 nodes, the ones on its faces repeated in the
neighbouring brick (as Unity's Adaptive Probe Volumes and Godot's probe bricks do), so a point is sampled
trilinearly inside one brick. A point in no stored brick reads the identity (0, 0, 0, 1): nothing
structural lies within D of it (its value there is exactly the identity), or every node of its brick is
inside geometry (it is inside a wall, or in a gap thinner than the spacing within one).
Values are the fields' encoding (`bake.fields.field`): A = (sqrt(3) v, Vbar), rgb in the world frame.
A node inside geometry is invalid (it holds its outside neighbours' mean, for readers that ignore
validity): the trilinear weights of a cell's invalid corners are dropped and the others renormalised
(Unity's probe validity), so a point beside a wall is not read through it; a cell with no valid corner
reads the plain trilinear.
"""
from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..formats import images
from . import field as field_mod

#: Cells along each side of a brick.
BRICK = 4
#: Nodes along each side of a stored brick (its faces included).
NODES = BRICK + 1


@dataclass(frozen=True)
class Layout:
    """Which bricks a volume stores: the world position of node (0, 0, 0), the node spacing (world units),
    the brick grid's dims (x, y, z) and the stored bricks' linear ids (ascending, x fastest)."""

    lo: np.ndarray
    spacing: float
    dims: tuple[int, int, int]
    ids: np.ndarray

    @property
    def coords(self) -> np.ndarray:
        """Brick grid coordinates (b, 3) of the stored bricks."""
        nx, ny, _ = self.dims
        return np.stack([self.ids % nx, self.ids // nx % ny, self.ids // (nx * ny)], axis=1)

    @property
    def node_dims(self) -> np.ndarray:
        """Nodes of the whole lattice along x, y, z."""
        return np.array(self.dims) * BRICK + 1

    def nodes(self) -> np.ndarray:
        """Lattice node ids (b, NODES^3) of each stored brick's nodes, in storage order (x fastest, then y, z)."""
        k, j, i = np.meshgrid(*[np.arange(NODES)] * 3, indexing="ij")
        local = np.stack([i.ravel(), j.ravel(), k.ravel()], axis=1)
        ijk = self.coords[:, None, :] * BRICK + local[None]
        nx, ny, _ = self.node_dims
        return ijk[..., 0] + nx * (ijk[..., 1] + ny * ijk[..., 2])

    def positions(self, node_ids: np.ndarray) -> np.ndarray:
        """World positions (n, 3) of lattice nodes."""
        nx, ny, _ = self.node_dims
        ijk = np.stack([node_ids % nx, node_ids // nx % ny, node_ids // (nx * ny)], axis=1)
        return self.lo + self.spacing * ijk


@dataclass
class Volume:
    """A level volume: its layout, values (b, NODES, NODES, NODES, 4) float32 per stored brick ([z, y, x]),
    which nodes are valid (outside geometry; same shape but the last axis), the D and p it was baked
    with, and the objects whose own baked AO already holds the structural occlusion (the structural
    ones), which do not read it."""

    layout: Layout
    values: np.ndarray
    valid: np.ndarray
    distance: float
    falloff: float
    structural: tuple[str, ...] = ()

    @functools.cached_property
    def lookup(self) -> np.ndarray:
        """Per brick of the grid (dense, x fastest): the stored brick's index, or -1."""
        table = np.full(math.prod(self.layout.dims), -1, np.int64)
        table[self.layout.ids] = np.arange(len(self.layout.ids))
        return table


def sample(volume: Volume, points: np.ndarray) -> np.ndarray:
    """A (n, 4) at world points (n, 3): trilinear over the valid nodes of the stored brick holding each
    point (module docstring), the identity outside every stored brick (and for NaN)."""
    lay = volume.layout
    dims = np.array(lay.dims)
    with np.errstate(invalid="ignore", over="ignore"):
        g = (np.asarray(points, np.float64) - lay.lo) / lay.spacing
        inside = np.all((g >= 0) & (g <= dims * BRICK), axis=1)
    g = np.where(inside[:, None], g, 0.0)
    brick = np.minimum(np.floor(g / BRICK).astype(np.int64), dims - 1)
    index = volume.lookup[brick[:, 0] + dims[0] * (brick[:, 1] + dims[1] * brick[:, 2])]
    stored = inside & (index >= 0)
    local = g - brick * BRICK
    i0 = np.minimum(np.floor(local).astype(np.int64), BRICK - 1)
    frac = local - i0
    b = np.where(stored, index, 0)
    total, out = np.zeros((len(b), 1)), np.zeros((len(b), 4))
    for k, i in enumerate(field_mod.corners(i0)):
        bits = np.array([k & 1, (k >> 1) & 1, k >> 2])
        weights = np.prod(np.where(bits, frac, 1.0 - frac), axis=1, keepdims=True)
        w = weights * volume.valid[b, i[:, 2], i[:, 1], i[:, 0]][:, None]
        total += w
        out += w * volume.values[b, i[:, 2], i[:, 1], i[:, 0]]
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(total > 0, out / total, 0.0)
    none_valid = (total[:, 0] == 0) & stored
    if none_valid.any():
        out[none_valid] = field_mod.trilinear(lambda i: volume.values[b[none_valid], i[:, 2], i[:, 1], i[:, 0]],
                                              i0[none_valid], frac[none_valid])
    out[~stored] = field_mod.IDENTITY
    return out


def atlas_shape(count: int) -> tuple[int, int]:
    """(columns, rows) of brick tiles in the atlas: about square, columns = ceil(sqrt(bricks))."""
    columns = max(1, math.ceil(math.sqrt(count)))
    return columns, max(1, math.ceil(count / columns))


def to_atlas(values: np.ndarray, fill: np.ndarray) -> np.ndarray:
    """Brick values (b, NODES, NODES, NODES, c) -> a 2D atlas (rows * NODES, columns * NODES^2, c): brick k
    is the tile at column k % columns, row k // columns (row 0 at the top); in a tile, slice z is the
    NODES-wide strip z from the left, in it column = x node and row = y node. Tiles past the last brick hold
    `fill` (c,)."""
    b, c = len(values), values.shape[-1]
    columns, rows = atlas_shape(b)
    pad = np.broadcast_to(fill, (columns * rows - b, NODES, NODES, NODES, c))
    tiles = np.concatenate([values, pad])  # (k, z, y, x, c)
    tiles = tiles.transpose(0, 2, 1, 3, 4).reshape(rows, columns, NODES, NODES * NODES, c)  # (k, y, z*x)
    return tiles.transpose(0, 2, 1, 3, 4).reshape(rows * NODES, columns * NODES * NODES, c)


def from_atlas(image: np.ndarray, count: int) -> np.ndarray:
    """The inverse of `to_atlas`: brick values (count, NODES, NODES, NODES, c)."""
    columns, rows = atlas_shape(count)
    c = image.shape[-1]
    tiles = image.reshape(rows, NODES, columns, NODES * NODES, c).transpose(0, 2, 1, 3, 4)
    tiles = tiles.reshape(rows * columns, NODES, NODES, NODES, c).transpose(0, 2, 1, 3, 4)
    return tiles[:count]


def memory_bytes(layout: Layout) -> int:
    """What a runtime keeps of a volume: the bricks as half RGBA and the brick grid as 32-bit indices."""
    return len(layout.ids) * NODES ** 3 * 8 + math.prod(layout.dims) * 4


#: What a tile past the last brick holds: the identity, valid.
FILL = np.array([0.0, 0.0, 0.0, 1.0, 1.0], np.float32)


def atlas_channels(values: np.ndarray, valid: np.ndarray) -> dict[str, np.ndarray]:
    """The EXR channels of a volume's atlas: R, G, B, A (the encoding) and V (1 valid, 0 inside geometry)."""
    atlas = to_atlas(np.concatenate([values, valid[..., None].astype(np.float32)], axis=-1), FILL)
    return {c: atlas[..., i] for i, c in enumerate("RGBAV")}


def load(path: Path) -> Volume:
    """A volume from its JSON sidecar (`OUT/volume/level_volume.json`) and the EXR atlas it names."""
    path = Path(path)
    meta = json.loads(path.read_text())
    channels, _ = images.read_exr(path.parent / meta["texture"])
    image = np.concatenate([images.rgba(channels), channels["V"][..., None].astype(np.float32)], axis=-1)
    ids = np.array(meta["bricks"], np.int64)
    layout = Layout(np.array(meta["origin"], np.float64), float(meta["spacing"]), tuple(meta["brick_dims"]), ids)
    nodes = from_atlas(image, len(ids))
    return Volume(layout, nodes[..., :4], nodes[..., 4] > 0.5, float(meta["distance"]),
                  float(meta["falloff"]), tuple(meta["structural"]))
