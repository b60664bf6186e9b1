"""Sample directions: cosine-weighted hemispheres from Owen-scrambled Sobol points, randomized per receiver.

Randomized quasi-Monte Carlo (RQMC) with replicates: a pass's R replicates are consecutive m-point
blocks of one Owen-scrambled Sobol sequence (`Sequence`), shifted on the unit square by one
per-receiver Cranley-Patterson rotation drawn from a hash of (seed, object, receiver). Each block is an
unbiased estimate on its own and the R blocks together an R m-point net; the spread of the block means
gives a conservative standard error of their average (the blocks stratify each other); the plain sample
variance would overstate the error of a QMC estimate more (docs/references.md, "Ray baking": QMC beats random at equal
count). The inside probes keep one net with a shift per receiver and replicate. The shift depends only on the receiver's
identity, never on threads or chunking, so results are identical whatever the job count.
"""
from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass

import numpy as np

from ..files import memo_array

#: Replicates per pass by default (`estimator.RaySettings.replicates`): 8 gives the standard error estimate
#: 7 degrees of freedom (about 27% spread); with blocks of one sequence (`Sequence`) the replicate count
#: no longer changes the noise, only how steady and how conservative the error estimate is
#: (`benchmarks/replicates_noise.py`).
REPLICATES = 8
#: Point sets a stage can sample with (`Sequence.random`): scrambled Sobol (RQMC) or plain random.
SAMPLERS = ("sobol", "random")

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def object_key(seed: int, name: str) -> np.uint64:
    """64-bit key of (seed, object name): the root of every random number of that object's receivers."""
    digest = hashlib.blake2b(f"{int(seed)}\0{name}".encode(), digest_size=8).digest()
    return np.uint64(int.from_bytes(digest, "little"))


def _mix(x: np.ndarray) -> np.ndarray:
    """SplitMix64 finalizer (Steele, Lea & Flood 2014), vectorised over uint64 arrays."""
    x = (x ^ (x >> np.uint64(30))) * _M1
    x = (x ^ (x >> np.uint64(27))) * _M2
    return x ^ (x >> np.uint64(31))


def receiver_shifts(key: np.uint64, receivers: np.ndarray, replicates: np.ndarray, dims: int = 2) -> np.ndarray:
    """Uniform shifts in [0, 1)^dims, shape (len(receivers), len(replicates), dims), from receiver identity
    only. The first two components do not depend on `dims`."""
    r = receivers.astype(np.uint64)[:, None, None]
    k = replicates.astype(np.uint64)[None, :, None]
    c = np.arange(dims, dtype=np.uint64)[None, None, :]
    # Components 0 and 1 keep the stream of the original 2D form (2k + c + 1); further ones get their own.
    stream = np.where(c < 2, k * np.uint64(2) + c + np.uint64(1), (k << np.uint64(32)) + c + np.uint64(1 << 31))
    with np.errstate(over="ignore"):
        x = _mix(_mix(key ^ (r * _GOLDEN)) ^ (stream * _GOLDEN))
    return (x >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


def sobol_net(m: int, seed: int, dims: int = 2) -> np.ndarray:
    """The first m points (m rounded up to a power of two) of an Owen-scrambled Sobol sequence, (m, dims)."""
    m2 = 1 << max(0, int(np.ceil(np.log2(max(m, 1)))))
    return _sobol(m2, seed, dims)


@functools.lru_cache(maxsize=64)
def _sobol(m: int, seed: int, dims: int) -> np.ndarray:
    """scipy's scrambled Sobol points, memoized on disk (`files.memo_array`, named by scipy's and numpy's
    versions: scipy's generator and numpy's random stream for the scramble define them): importing
    scipy.stats costs 0.4-1.8 s per process, more than a small bake's rays."""
    import scipy  # the package alone: 0.03 s

    def compute() -> np.ndarray:
        from scipy.stats import qmc

        return qmc.Sobol(d=dims, scramble=True, seed=np.random.default_rng(seed)).random(m)

    return memo_array(("sobol", f"scipy-{scipy.__version__}-numpy-{np.__version__}", f"m{m}-s{seed}-d{dims}.npy"),
                      compute, (m, dims))


@dataclass(frozen=True)
class Sequence:
    """The samples of an estimator's passes: one Owen-scrambled Sobol sequence (`seed`, `dims`) of which
    replicate r takes the points [r m, (r + 1) m), each block a net of its own, and one shift per receiver
    for all of them (`pass_samples`). The union of a pass's R blocks is then an R m-point net, stratified
    as a whole (Blender's Cycles draws one such sequence per pixel), where R independently shifted copies of
    one m-point net are not: the market's lightmaps at 64 rays have noise 0.016 so, 0.024 with 8 shifted
    copies of an 8-point net (`benchmarks/replicates_noise.py`). The blocks' means are not independent:
    they stratify each other, so their spread overstates the error of their mean (1.5x there), never
    understates it in practice: the reported standard error is conservative."""

    m: int
    seed: int
    dims: int = 2
    #: Plain Monte Carlo instead (`bake study`'s baseline): independent uniform points from numpy's
    #: PCG64 seeded by `seed`; shifted per receiver they stay independent uniform points.
    random: bool = False

    def blocks(self, replicate_ids: np.ndarray) -> np.ndarray:
        """The blocks of replicates `replicate_ids` (R, m, dims)."""
        count = (int(replicate_ids.max()) + 1) * self.m
        if self.random:
            seq = np.random.default_rng([self.seed, self.dims]).random((count, self.dims))
        else:
            seq = sobol_net(count, self.seed, self.dims)
        return seq[np.asarray(replicate_ids)[:, None] * self.m + np.arange(self.m)]


def pass_samples(net: np.ndarray | Sequence, key: np.uint64, receivers: np.ndarray, replicate_ids: np.ndarray,
                 dims: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """(net points, shifts) of receivers for replicates: from a `Sequence`, its blocks (R, m, dims) and one
    shift per receiver (k, 1, dims); from a net (m, dims), that net and a shift per receiver and replicate
    (k, R, dims), independent replicates (the inside probes' one replicate)."""
    if isinstance(net, Sequence):
        return net.blocks(replicate_ids), receiver_shifts(key, receivers, np.zeros(1, np.int64), dims)
    return net, receiver_shifts(key, receivers, replicate_ids, dims)


def tangent_frames(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal tangents (t, b) for unit normals (n, 3), continuous except at n.z = -1.

    Duff et al., "Building an Orthonormal Basis, Revisited" (JCGT 2017), branch-free form.
    """
    x, y, z = normals[:, 0], normals[:, 1], normals[:, 2]
    sign = np.where(z >= 0, 1.0, -1.0).astype(normals.dtype)  # float32 normals stay float32
    a = -1.0 / (sign + z)
    b = x * y * a
    t = np.stack([1.0 + sign * x * x * a, sign * b, -sign * x], axis=1)
    bt = np.stack([b, sign + y * y * a, -y], axis=1)
    return t, bt


def _local_directions(net: np.ndarray, shifts: np.ndarray, sphere: bool) -> np.ndarray:
    """Unit directions (n, R, m, 3) float32 from net points (m, >= 2), or per replicate (R, m, >= 2),
    shifted by shifts (n, R or 1, >= 2) (`pass_samples`): u = frac(net + shift), phi = 2 pi u2. Cosine hemisphere about +z: r = sqrt(u1),
    z = sqrt(1 - u1) (density cos(theta)/pi); uniform sphere: z = 1 - 2 u1, r = 2 sqrt(u1 (1 - u1))
    (density 1/(4 pi), Archimedes' hat-box map). The shift of u2 is a rotation by 2 pi s2 about z, so
    phi's cosine and sine come from angle sums of the net's and the shift's (a few float32 multiplies per
    ray instead of trigonometry per ray)."""
    net = net if net.ndim == 3 else net[None]
    n, reps, m = shifts.shape[0], max(shifts.shape[1], len(net)), net.shape[1]
    u = net[None, :, :, 0].astype(np.float32) + shifts[:, :, None, 0].astype(np.float32)
    u -= u >= 1.0
    c0, s0 = np.cos(2 * np.pi * net[..., 1]).astype(np.float32), np.sin(2 * np.pi * net[..., 1]).astype(np.float32)
    c1 = np.cos(2 * np.pi * shifts[:, :, 1:2]).astype(np.float32)
    s1 = np.sin(2 * np.pi * shifts[:, :, 1:2]).astype(np.float32)
    local = np.empty((n, reps, m, 3), np.float32)  # written in place: no stacked temporaries
    if sphere:
        r = np.float32(2.0) * np.sqrt(np.maximum(u * (np.float32(1.0) - u), np.float32(0.0)))
        np.subtract(np.float32(1.0), np.float32(2.0) * u, out=local[..., 2])
    else:
        r = np.sqrt(u)
        np.sqrt(np.maximum(np.float32(1.0) - u, np.float32(0.0)), out=local[..., 2])
    np.multiply(r, c0 * c1 - s0 * s1, out=local[..., 0])
    np.multiply(r, s0 * c1 + c0 * s1, out=local[..., 1])
    return local


def hemisphere_directions(normals: np.ndarray, net: np.ndarray, shifts: np.ndarray) -> np.ndarray:
    """World directions, float32 (n * R * m, 3), cosine-distributed about each unit normal (n, 3).

    net, shifts: `pass_samples` (`_local_directions`); normals (n, 3) per receiver (per ray:
    `lightmaps.raster.texel_rays`). Ordering: receiver-major, then replicate, then net point.
    """
    local = _local_directions(net, shifts, sphere=False)
    n, reps, m = local.shape[:3]
    t, b = tangent_frames(normals)
    frame = np.stack([t, b, normals], axis=1).astype(np.float32)
    return np.matmul(local.reshape(n, reps * m, 3), frame).reshape(-1, 3)


def sphere_directions(net: np.ndarray, shifts: np.ndarray) -> np.ndarray:
    """World directions, float32 (n * R * m, 3), uniform over the whole sphere, for n receivers
    (`pass_samples`, `_local_directions`). Same ordering as `hemisphere_directions`."""
    return _local_directions(net, shifts, sphere=True).reshape(-1, 3)


def triangle_grid(k: int) -> np.ndarray:
    """Barycentric coordinates (k^2, 3) of the centroids of a triangle's k x k subdivision: k^2 points, each
    standing for an equal share of its area."""
    out = []
    for i in range(k):
        for j in range(k - i):
            out.append([(i + 1 / 3) / k, (j + 1 / 3) / k])
            if i + j < k - 1:
                out.append([(i + 2 / 3) / k, (j + 2 / 3) / k])
    uv = np.array(out)
    return np.c_[1.0 - uv.sum(axis=1), uv]

