"""The node grid of an AO field, in its object's own frame, and the z-major slice atlas it is stored as.

A field's box is the object's bounding box in object space grown so that every face of the box lies at
least D (world units) from the object: along object axis i by D * |row i of L^-1| (L the object's world
linear part), the world distance between the planes x_i = c and x_i = c + g being g / |row i of L^-1|.
So no ray from a boundary node can hit the object within D: visibility there is exactly 1, and the field
fades to the identity with no visible box edge (docs/stages.md, "ao_fields"). Nodes sit
on the box's corners and edges: node i of n along an axis is at lo + i (hi - lo) / (n - 1); a GPU samples
them with texture coordinate (i + 0.5) / n.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Grid:
    """Nodes over the box [lo, hi] of object space; dims = nodes along x, y, z (each >= 2)."""

    lo: np.ndarray
    hi: np.ndarray
    dims: tuple[int, int, int]

    @property
    def count(self) -> int:
        return int(np.prod(self.dims))

    def nodes(self) -> np.ndarray:
        """Object-space positions (count, 3) in storage order: x fastest, then y, then z."""
        axes = [np.linspace(self.lo[i], self.hi[i], self.dims[i]) for i in range(3)]
        z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
        return np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)

    def corners(self) -> np.ndarray:
        """The box's 8 corners (8, 3), object space."""
        return np.array([[(self.lo, self.hi)[(k >> a) & 1][a] for a in range(3)] for k in range(8)])

    def boundary(self) -> np.ndarray:
        """Whether each node (count,) lies on the box's surface."""
        idx = np.indices(self.dims[::-1]).reshape(3, -1)[::-1]  # rows: x, y, z index of each node
        top = np.array(self.dims)[:, None] - 1
        return ((idx == 0) | (idx == top)).any(axis=0)

    def edges(self) -> np.ndarray:
        """Pairs of node ids (e, 2) joined along one axis: the 6-neighbourhood, for filling inside nodes."""
        ids = np.arange(self.count).reshape(self.dims[::-1])
        pairs = []
        for axis in range(3):
            a = np.moveaxis(ids, axis, 0)
            pairs.append(np.stack([a[:-1].ravel(), a[1:].ravel()], axis=1))
        return np.concatenate(pairs)

    def spacing(self, linear: np.ndarray) -> np.ndarray:
        """World length of one cell edge along each object axis (3,)."""
        return (self.hi - self.lo) / (np.array(self.dims) - 1) * np.linalg.norm(linear, axis=0)


def make_grid(local: np.ndarray, linear: np.ndarray, distance: float, voxel_size: float | None,
              resolution: int | None, max_resolution: int) -> tuple[Grid, float]:
    """The grid of an object with object-space vertices `local` (n, 3) and world linear part `linear`:
    its box grown by `distance` (world), nodes at most `voxel_size` (world) apart, or `resolution` nodes
    along the box's longest world side; at most `max_resolution` nodes per axis. Returns the grid and the
    world voxel size used (bigger than asked when clamped)."""
    grow = distance * np.linalg.norm(np.linalg.inv(linear), axis=1)
    lo, hi = local.min(axis=0) - grow, local.max(axis=0) + grow
    extent = (hi - lo) * np.linalg.norm(linear, axis=0)  # world length of the box's sides
    voxel = voxel_size if voxel_size is not None else extent.max() / (resolution - 1)

    def cells(e: float) -> int:  # a side of 32.0000005 voxels (float32 input) is 32, not 33
        return math.ceil(e / voxel * (1.0 - 1e-6))

    if cells(extent.max()) + 1 > max_resolution:
        voxel = extent.max() / (max_resolution - 1)
    dims = tuple(int(max(2, min(max_resolution, cells(e) + 1))) for e in extent)
    return Grid(lo, hi, dims), float(voxel)


def atlas_shape(dims: tuple[int, int, int]) -> tuple[int, int]:
    """(columns, rows) of slice tiles: about square, columns = ceil(sqrt(nz))."""
    columns = math.ceil(math.sqrt(dims[2]))
    return columns, math.ceil(dims[2] / columns)


def to_atlas(values: np.ndarray, dims: tuple[int, int, int], fill: np.ndarray) -> np.ndarray:
    """Node values (count, c) in storage order -> a 2D atlas (rows * ny, columns * nx, c), z-major: slice z
    is the tile at column z % columns, row z // columns (row 0 at the top); in a tile, column = x node and
    row = y node. Tiles past the last slice hold `fill` (c,)."""
    nx, ny, nz = dims
    columns, rows = atlas_shape(dims)
    c = values.shape[1]
    slices = np.concatenate([values.reshape(nz, ny, nx, c),
                             np.broadcast_to(fill, (columns * rows - nz, ny, nx, c))])
    return slices.reshape(rows, columns, ny, nx, c).transpose(0, 2, 1, 3, 4).reshape(rows * ny, columns * nx, c)


def from_atlas(image: np.ndarray, dims: tuple[int, int, int]) -> np.ndarray:
    """The inverse of `to_atlas`: node values (nz, ny, nx, c)."""
    nx, ny, nz = dims
    columns, rows = atlas_shape(dims)
    c = image.shape[2]
    tiles = image.reshape(rows, ny, columns, nx, c).transpose(0, 2, 1, 3, 4).reshape(rows * columns, ny, nx, c)
    return tiles[:nz]
