"""The RQMC AO estimator every ray stage shares: ray settings, occlusion weights, adaptive passes, back-face
probes, and hemisphere AO at points (`estimate`: vertices, field checks, character checks).

AO(x) = 1 - (1/pi) * integral over the hemisphere of w(t(x, w)) (n.w) dw, with w(t) = (1 - t/D)^p for
t < D, else 0 (p = 0: binary within D) (docs/ARCHITECTURE.md, "The AO quantity"). Each pass casts
`replicates` (8) m-point blocks of one scrambled Sobol sequence per receiver (`bake.ao.sampling.Sequence`); a
receiver's estimate is 1 - the mean of its replicate means, and its standard error the spread of those
means (conservative: the blocks stratify each other). A stage supplies the rays of a block of
receivers for given replicates (`RaysFor`): fixed origins for vertices, points spread over a texel's
footprint for lightmaps.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import inside as inside_mod, sampling
from ..raytrace import rays

#: Rays per receiver beyond which more samples buy nothing a bake needs (and cost gigabytes of directions).
MAX_SAMPLES = 1 << 16
#: Probe rays per receiver for the inside-geometry test (one Sobol net, its own rotation stream).
INSIDE_RAYS = 16
INSIDE_SALT = np.uint64(0x5EED_1A51DE)


def probe_net(dims: int = 2) -> np.ndarray:
    """The inside-geometry probe's net (INSIDE_RAYS points, `dims`). It, and the probe's rotations (keyed by
    INSIDE_SALT and the receiver alone), do not depend on the `seed` setting: whether a receiver is inside
    geometry is the geometry's, and a re-bake with another seed must not flip it (a vertex at a wall's foot
    read AO 0 with one seed and 0.5 with another, `benchmarks/vs_blender.py`)."""
    return sampling.sobol_net(INSIDE_RAYS, 1, dims)
#: Rays per block handed to one thread: large enough for Embree's batching, small enough for memory.
BLOCK_RAYS = 1 << 18

#: (receiver indices (k,), replicate ids (R,)) -> float32 ray origins (scene frame) and unit directions,
#: (k * R * m, 3) each, receiver-major, then replicate, then net point.
RaysFor = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class Moments:
    """What a stage averages per ray: `values` (w (k,) occlusion weights, dirs (k, 3)) -> (k, channels),
    and the error its adaptive passes drive down, `error` (per-channel standard errors (k, channels)) -> (k,)."""

    channels: int
    values: Callable[[np.ndarray, np.ndarray], np.ndarray]
    error: Callable[[np.ndarray], np.ndarray]


#: The AO stages' moment: the occlusion weight alone.
WEIGHT = Moments(1, lambda w, dirs: w[:, None], lambda se: se[:, 0])


@dataclass(frozen=True)
class RaySettings:
    """Parameters every ray-baked AO stage has (pipeline.yaml `stages.<stage>`, or per object in extras)."""

    #: Rays per receiver per pass; rounded up to `replicates` x a power of two.
    samples: int = 256
    #: Cutoff distance D in world units (> 0, or inf): hits farther than D do not occlude.
    distance: float = math.inf
    #: Falloff exponent p >= 0 of w(t) = (1 - t/D)^p; 0 is binary occlusion within D.
    falloff: float = 0.0
    #: Adaptive, per receiver: add passes to every receiver whose standard error is above this (None: off).
    target_error: float | None = None
    #: Adaptive, per object: add passes to all the object's receivers until the RMS of their standard
    #: errors is at most this (None: off). No receiver's samples then depend on its own values, so it has
    #: none of the bias of `target_error`, whose receivers that look less noisy than they are stop early.
    target_rms_error: float | None = None
    #: Adaptive mode's cap on rays per receiver.
    max_samples: int = 1024
    #: Seed of the Sobol scramble and of every per-receiver rotation.
    seed: int = 0
    #: Independent replicates per pass (their spread is the standard error): more give a steadier error
    #: estimate per receiver, fewer a lower noise for the same rays (larger Sobol nets).
    replicates: int = sampling.REPLICATES
    #: A receiver whose 16 probe rays (unbounded, whatever D) hit back faces more often than this fraction
    #: is inside geometry; what a stage then does is its own (None: no test).
    inside_threshold: float | None = 0.5
    #: Who answers the AO rays: "ray" (Embree, independent rays per receiver), "peel" (`bake.raytrace.peel`: K
    #: directions shared by every receiver, each one orthographic depth-peeled render; `run_along`), or
    #: "ray-shared" (Embree on the peel's directions: the two then differ by the peel's discretisation only).
    backend: str = "ray"
    #: Peel: pixels across the scene's largest side (None: h = D / 16, or 1024 pixels when D is infinite).
    peel_resolution: int | None = None
    #: "sobol" (Owen-scrambled Sobol blocks, RQMC) or "random" (plain Monte Carlo points; for `bake study`).
    sampler: str = "sobol"

    def __post_init__(self):
        if not 1 <= self.samples <= MAX_SAMPLES or not 1 <= self.max_samples <= MAX_SAMPLES:
            raise ValueError(f"'samples' and 'max_samples' must be in [1, {MAX_SAMPLES}]")
        if not self.distance >= 0:
            raise ValueError(f"'distance' must be >= 0 or inf, got {self.distance}")
        if not 0 <= self.falloff < math.inf:
            raise ValueError(f"'falloff' must be a finite number >= 0, got {self.falloff}")
        if self.inside_threshold is not None and not 0 < self.inside_threshold <= 1:
            raise ValueError(f"'inside_threshold' must be in (0, 1] or null, got {self.inside_threshold}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 1 << 63:
            raise ValueError(f"'seed' must be an integer in [0, 2^63), got {self.seed!r}")
        if not 2 <= self.replicates <= 64:
            raise ValueError(f"'replicates' must be in [2, 64], got {self.replicates}")
        for name in ("target_error", "target_rms_error"):
            if getattr(self, name) is not None and not getattr(self, name) > 0:
                raise ValueError(f"'{name}' must be > 0 or null, got {getattr(self, name)}")
        if self.backend not in rays.AO_BACKENDS:
            raise ValueError(f"'backend' must be one of {', '.join(rays.AO_BACKENDS)}, got {self.backend!r}")
        if self.sampler not in sampling.SAMPLERS:
            raise ValueError(f"'sampler' must be one of {', '.join(sampling.SAMPLERS)}, got {self.sampler!r}")
        if self.peel_resolution is not None and not 4 <= self.peel_resolution <= 1 << 16:
            raise ValueError(f"'peel_resolution' must be in [4, 65536] or null, got {self.peel_resolution}")

    @property
    def net_size(self) -> int:
        """Points per replicate: samples / replicates, rounded up to a power of two."""
        return 1 << max(0, math.ceil(math.log2(max(1, math.ceil(self.samples / self.replicates)))))

    def sequence(self, dims: int = 2) -> sampling.Sequence:
        """The samples of this stage's passes (`sampling.Sequence`, with this `sampler`)."""
        return sampling.Sequence(self.net_size, self.seed, dims, self.sampler == "random")


def _falloff(t: np.ndarray, settings: RaySettings) -> np.ndarray:
    """w(t) of first-hit distances t, capped where nothing was hit (`rays.first_hit`)."""
    d, p = settings.distance, settings.falloff
    if p == 0 or math.isinf(d):
        return t < min(d, float(rays.MISS))
    t = t.astype(np.float64)
    return np.where(t < d, np.power(np.clip(1.0 - t / d, 0.0, 1.0), p), 0.0)


def weights(scene: rays.RayScene, origins: np.ndarray, dirs: np.ndarray, settings: RaySettings) -> np.ndarray:
    """Occlusion weight w(t) in [0, 1] per ray: OCCLUDED queries (bool) when binary, distances otherwise."""
    if settings.falloff == 0 or math.isinf(settings.distance):
        return rays.occluded(scene, origins, dirs, settings.distance)
    return _falloff(rays.first_hit(scene, origins, dirs, settings.distance), settings)


def weights_outside(scene: rays.RayScene, origins: np.ndarray, dirs: np.ndarray,
                    settings: RaySettings) -> tuple[np.ndarray, np.ndarray]:
    """(w(t) per ray, whether the ray's origin is outside geometry): a ray whose first hit is a closed back
    face started inside (`rays.hits`), and says nothing about the AO of the surface outside. The rays are
    unbounded: inside a building wider than D, the back face is farther than D."""
    t, back = rays.hits(scene, origins, dirs, math.inf)
    return _falloff(t, settings), ~back


def standard_error(s1: np.ndarray, s2: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Standard error of the mean of r replicate means, from their sum s1 and sum of squares s2."""
    return np.sqrt(np.maximum(s2 - s1 * s1 / r, 0.0) / (r * (r - 1)))


def _blocks(idx: np.ndarray, rays_each: int) -> list[np.ndarray]:
    return np.array_split(idx, max(1, math.ceil(len(idx) * rays_each / BLOCK_RAYS)))


def back_fraction(scene: rays.RayScene, probe_rays: RaysFor, idx: np.ndarray, jobs: int,
                  progress: Callable[[int], None] | None, threshold: float | None = None
                  ) -> tuple[np.ndarray, int]:
    """Fraction of receivers `idx`'s probe rays (one replicate of INSIDE_RAYS from `probe_rays`) whose first
    hit, at any distance, is a back face (lightmapper.h, Unity's backFaceTolerance), and the rays cast.

    threshold: only which side of it each fraction lies on is wanted. Half the rays are cast first; a
    receiver with b back faces among them ends between b/16 and (b + 8)/16, so one whose bounds both lie
    on one side is decided (nearly every receiver outside geometry: b = 0 <= 0.5 after 8) and reads b/16;
    only the others cast the other half. The side is then exactly the 16-ray test's."""
    half = INSIDE_RAYS // 2

    def cast(org: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        back = rays.back_hits(scene, org.reshape(-1, 3), dirs.reshape(-1, 3), math.inf)
        if progress:
            progress(len(back))
        return back.reshape(org.shape[:2]).sum(axis=1)

    def probe(chunk: np.ndarray) -> tuple[np.ndarray, int]:
        org, dirs = probe_rays(chunk, np.zeros(1, np.int64))
        org, dirs = org.reshape(len(chunk), INSIDE_RAYS, 3), dirs.reshape(len(chunk), INSIDE_RAYS, 3)
        if threshold is None:
            return cast(org, dirs) / INSIDE_RAYS, org.shape[0] * INSIDE_RAYS
        back = cast(org[:, :half], dirs[:, :half])
        open_ = ((back + INSIDE_RAYS - half) / INSIDE_RAYS > threshold) & (back / INSIDE_RAYS <= threshold)
        back[open_] += cast(org[open_, half:], dirs[open_, half:])
        return back / INSIDE_RAYS, (len(chunk) + int(open_.sum())) * half

    if not len(idx):
        return np.zeros(0), 0
    parts = rays.parallel_map(probe, _blocks(idx, INSIDE_RAYS), jobs)
    return np.concatenate([f for f, _ in parts]), sum(c for _, c in parts)


@dataclass
class Passes:
    """Accumulated replicate means per receiver: sums and sums of squares (n, channels) and counts of the
    replicates that count, passes run (replicate ids follow them), rays that counted; and all rays cast."""

    s1: np.ndarray
    s2: np.ndarray
    reps: np.ndarray
    passes: np.ndarray
    used: np.ndarray
    rays: int = 0
    #: With `run_passes(keep_replicates=True)`: per receiver and replicate slot r, the sum over its passes
    #: of replicate r's means (n, replicates, channels); divided by the passes, R estimates of the
    #: receiver's mean whose spread bounds the error of their mean as the receivers' own SE does (for
    #: errors of quantities linear in the receivers' means).
    by_replicate: np.ndarray | None = None

    def add(self, active: np.ndarray, means: np.ndarray, counted: np.ndarray, cast: int) -> None:
        """One pass over receivers `active`: their replicate means (k, R, channels) and the rays that
        counted in each replicate (k, R; a replicate with none does not count), and the rays cast."""
        good = (counted > 0)[..., None]
        self.used[active] += counted.sum(axis=1).astype(np.int64)
        self.s1[active] += (means * good).sum(axis=1)
        self.s2[active] += (np.square(means) * good).sum(axis=1)
        self.reps[active] += good[..., 0].sum(axis=1).astype(np.int64)
        if self.by_replicate is not None:
            self.by_replicate[active] += means
        self.passes[active] += 1
        self.rays += cast

    def means(self) -> np.ndarray:
        """Mean of each channel over the replicates that count (n, channels); 0 where none did."""
        return np.where(self.reps[:, None] > 0, self.s1 / np.maximum(self.reps, 1)[:, None], 0.0)

    def errors(self) -> np.ndarray:
        """Standard error of each channel's mean (n, channels). One without passes has SE 0; one with a
        single replicate that counts has no spread to measure: SE 1."""
        r = self.reps[:, None]
        return np.where(r >= 2, standard_error(self.s1, self.s2, np.maximum(r, 2)), np.where(r == 1, 1.0, 0.0))

    def finish(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(AO in [0, 1], standard error, samples: the rays that counted) per receiver, from channel 0 (the
        occlusion weight). One without passes reads AO 0, SE 0."""
        ao = np.where(self.reps > 0, np.clip(1.0 - self.means()[:, 0], 0.0, 1.0), 0.0)
        return ao, self.errors()[:, 0], self.used


def run_passes(scene: rays.RayScene, n: int, rays_for: RaysFor, active: np.ndarray, settings: RaySettings,
               jobs: int = 1, progress: Callable[[int], None] | None = None,
               outside_only: bool | np.ndarray = False, moments: Moments = WEIGHT,
               keep_replicates: bool = False) -> Passes:
    """RQMC passes over receivers `active` of n: one pass, or adaptive passes (`target_error`,
    `target_rms_error`, on `moments.error`) while another pass fits `max_samples`. Blocks of receivers run
    on `jobs` threads; a receiver's rays depend only on its identity, so results do not depend on the
    blocking. Each replicate keeps the mean of `moments.values` over its rays.

    outside_only (True, or per receiver of n): rays starting inside geometry (`weights_outside`) are left
    out, each replicate's mean taken over the rest (a ratio estimator), and a replicate with none left does
    not count. For receivers whose own points straddle geometry: a lightmap texel half under a wall reads
    the AO of its other half. Their rays need unbounded intersect queries (the back face of a solid wider
    than D is farther than D); the others' take bounded occlusion queries, two to three times faster.
    keep_replicates: also keep each replicate slot's means (`Passes.by_replicate`; not with outside_only,
    whose replicates may not count).
    """
    m = settings.net_size
    reps = settings.replicates
    per_pass = reps * m
    c = moments.channels
    outside = np.broadcast_to(np.asarray(outside_only, bool), (n,))
    receivers = active
    acc = Passes(np.zeros((n, c)), np.zeros((n, c)), np.zeros(n, np.int64), np.zeros(n, np.int64),
                 np.zeros(n, np.int64), by_replicate=np.zeros((n, reps, c)) if keep_replicates else None)
    while len(active):
        first = acc.passes[active[0]] * reps
        replicate_ids = np.arange(first, first + reps)

        def run(chunk: np.ndarray) -> np.ndarray:
            org, dirs = rays_for(chunk, replicate_ids)
            if outside[chunk[0]]:  # a block is all straddling receivers or none (below)
                w, ok = weights_outside(scene, org, dirs, settings)
            else:
                w, ok = weights(scene, org, dirs, settings), None
            if progress:
                progress(len(w))
            vals = moments.values(w, dirs).reshape(len(chunk), reps, m, c)
            if ok is None:
                return np.concatenate([vals.mean(axis=2), np.full((len(chunk), reps, 1), m)], axis=2)
            ok = ok.reshape(vals.shape[:3])
            count = ok.sum(axis=2)
            sums = np.where(ok[..., None], vals, 0).sum(axis=2)
            return np.concatenate([sums / np.maximum(count, 1)[..., None], count[..., None]], axis=2)

        # Straddling receivers in blocks of their own: no block masks its rays into two queries (a mixed
        # block's masking cost 17% of the pass on the monastery's lightmap).
        parts = [np.flatnonzero(~outside[active]), np.flatnonzero(outside[active])]
        blocks = [b for p in parts for b in _blocks(active[p], per_pass) if len(b)]
        out = np.empty((len(active), reps, c + 1))
        out[np.concatenate(parts)] = np.concatenate(rays.parallel_map(run, blocks, jobs))
        acc.add(active, out[..., :c], out[..., c], len(active) * per_pass)
        active = _needing_more(acc, receivers, settings, moments, per_pass)
    return acc


def _needing_more(acc: Passes, receivers: np.ndarray, settings: RaySettings, moments: Moments,
                  per_pass: int) -> np.ndarray:
    """Of `receivers` (those the passes started with), the ones another pass is for: above `target_error`,
    or all of them while the RMS of their standard errors is above `target_rms_error`; and under the
    `max_samples` cap. None without a target."""
    if settings.target_error is None and settings.target_rms_error is None:
        return receivers[:0]
    r = acc.reps[receivers, None]
    se = moments.error(np.where(r >= 2, standard_error(acc.s1[receivers], acc.s2[receivers], np.maximum(r, 2)),
                                np.inf))
    more = np.zeros(len(receivers), bool)
    if settings.target_error is not None:
        # A receiver whose replicates all agree (no ray hit, or all did) has no spread to measure, not no
        # error: an occluded fraction p escapes N rays with probability (1 - p)^N, so its error is bounded
        # by the rule of three, 3 / N at 95%. Without this bound such receivers stopped after the first
        # pass at any target (`bake study`: achieved RMS error 0.019 for a target of 0.005).
        floor = 3.0 / np.maximum(acc.used[receivers], 1)
        more |= np.where(se == 0, floor, se) > settings.target_error
    if settings.target_rms_error is not None:
        counted = se[np.isfinite(se)]  # a receiver with no replicate outside geometry has no error to count
        if len(counted) and np.sqrt(np.mean(np.square(counted))) > settings.target_rms_error:
            more[:] = True
    return receivers[more & ((acc.passes[receivers] + 1) * per_pass <= settings.max_samples)]


def shared_directions(settings: RaySettings, key: np.uint64, replicate_ids: np.ndarray) -> np.ndarray:
    """The directions every receiver shares in one pass (`run_along`): per replicate its block of the
    stage's sequence (`RaySettings.sequence`) mapped uniformly onto the sphere, one rotation per object
    (`key`), (R, m, 3) float32. The ray backend answers them as well, so two backends compare direction
    by direction."""
    net = settings.sequence().blocks(replicate_ids)
    shift = sampling.receiver_shifts(key, np.zeros(1, np.int64), np.zeros(1, np.int64))
    return sampling.sphere_directions(net, shift).reshape(len(replicate_ids), -1, 3)


def run_along(scene: rays.RayScene, n: int, origins: np.ndarray, normals: np.ndarray | None, active: np.ndarray,
              settings: RaySettings, key: np.uint64, jobs: int = 1, progress: Callable[[int], None] | None = None,
              outside_only: bool | np.ndarray = False, moments: Moments = WEIGHT,
              keep_replicates: bool = False) -> Passes:
    """`run_passes` with directions shared by every receiver (`shared_directions`), answered by
    `settings.backend` through `rays.hits_along`: the depth-peel baker's estimator (Hill 2010's
    accumulated shadow maps), and the ray backend on the same directions to compare with it.

    origins (n, 3): the receivers' ray origins (scene frame, off their surface); normals (n, 3) world unit
    normals for hemisphere AO, each direction weighted by max(0, n . w) (uniform sphere directions: a
    replicate's mean is sum(c w) / sum(c), a ratio estimator), or None for the whole sphere (fields:
    `moments` of every direction). outside_only: as in `run_passes` (rays whose first hit is a closed back
    face left out; unbounded queries). A ray-equivalent is one receiver-direction pair above its horizon.
    """
    reps, m, c = settings.replicates, settings.net_size, moments.channels
    outside = np.broadcast_to(np.asarray(outside_only, bool), (n,))
    receivers = active
    acc = Passes(np.zeros((n, c)), np.zeros((n, c)), np.zeros(n, np.int64), np.zeros(n, np.int64),
                 np.zeros(n, np.int64), by_replicate=np.zeros((n, reps, c)) if keep_replicates else None)
    limit = math.inf if outside.any() else settings.distance
    blocks = 1 if settings.backend == "peel" else max(1, jobs)  # one GL context: peel renders in turn
    while len(active):
        first = acc.passes[active[0]] * reps
        dirs = shared_directions(settings, key, np.arange(first, first + reps))
        means = np.zeros((len(active), reps, c))
        counted = np.zeros((len(active), reps))
        for r in range(reps):
            def answer(chunk: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
                nrm = None if normals is None else normals[active[chunk]]
                return rays.hits_along(scene, origins[active[chunk]], dirs[r], limit, nrm, settings.backend,
                                       settings.peel_resolution, settings.distance)

            chunks = np.array_split(np.arange(len(active)), blocks)
            parts = rays.parallel_map(answer, chunks, blocks)
            t = np.concatenate([p[0] for p in parts])
            back = np.concatenate([p[1] for p in parts]) & outside[active][:, None]
            w = _falloff(t, settings).astype(np.float64)
            weight = (~back).astype(np.float64)
            if normals is not None:
                weight *= np.maximum(normals[active] @ dirs[r].T.astype(np.float64), 0.0)
            vals = moments.values(w.ravel(), np.tile(dirs[r], (len(active), 1))).reshape(len(active), m, c)
            total = weight.sum(axis=1)
            means[:, r] = (vals * weight[..., None]).sum(axis=1) / np.maximum(total, 1e-300)[:, None]
            counted[:, r] = np.count_nonzero(weight > 0, axis=1)
            if progress:
                progress(int(counted[:, r].sum()))
        acc.add(active, means, counted, int(counted.sum()))
        active = _needing_more(acc, receivers, settings, moments, reps * m)
    return acc


@dataclass
class Estimate:
    """AO per receiver: value in [0, 1], its standard error, the rays it took; which receivers are still
    buried (AO 0, SE 0, no AO rays) and which were moved out of burial and baked at the new spot."""

    ao: np.ndarray
    se: np.ndarray
    samples: np.ndarray
    rays: int
    inside: np.ndarray
    moved: np.ndarray
    #: With `estimate(replicates=True)`: AO per receiver from each replicate slot (n, replicates), their
    #: mean is `ao` before clamping (0 for a receiver inside geometry, which casts no rays; 1 when D = 0).
    replicates: np.ndarray | None = None



def run(scene: rays.RayScene, n: int, active: np.ndarray, settings: RaySettings, key: np.uint64, jobs: int,
        progress: Callable[[int], None] | None, rays_for: RaysFor,
        receivers: Callable[[], tuple[np.ndarray, np.ndarray | None]], outside_only: bool | np.ndarray = False,
        moments: Moments = WEIGHT, keep_replicates: bool = False) -> Passes:
    """The passes over receivers `active` of n through `settings.backend`: the one place a backend is chosen.
    "ray": the independent rays of `rays_for` (`run_passes`); the shared-direction backends: each receiver
    one point, receivers() -> (origins (n, 3) scene frame, off the surface; world unit normals (n, 3), or None
    for the whole sphere) (`run_along`). outside_only, moments, keep_replicates: as there."""
    if settings.backend == "ray":
        return run_passes(scene, n, rays_for, active, settings, jobs, progress, outside_only, moments,
                          keep_replicates)
    origins, normals = receivers()
    return run_along(scene, n, origins, normals, active, settings, key, jobs, progress, outside_only, moments,
                     keep_replicates)

def block_rays(origins: np.ndarray, normals: np.ndarray, net: np.ndarray | sampling.Sequence, key: np.uint64,
               chunk: np.ndarray, replicate_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rays of receivers `chunk` for replicates `replicate_ids`: float32 origins and directions (k, 3).

    origins: offset ray origins of all receivers (scene frame); normals: their unit normals (world).
    Receiver-major, then replicate, then net point: the layout `estimate` reduces.
    """
    points, shifts = sampling.pass_samples(net, key, chunk, replicate_ids)
    dirs = sampling.hemisphere_directions(normals[chunk], points, shifts)
    return np.repeat(origins[chunk], len(dirs) // max(len(chunk), 1), axis=0), dirs


#: Seed of the directions `under_pieces` casts (fixed: the test is of the geometry, not of the noise).
UNDER_SEED = 0x5E7D


def under_pieces(scene: rays.RayScene, points: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, int]:
    """`rays.under_piece` of surface points (world (n, 3), unit normals (n, 3)) on fixed cosine directions:
    (per point, rays cast)."""
    if not len(points):
        return np.zeros(0, bool), 0
    origins = rays.offset_origins(scene.to_local(points), normals)
    org, dirs = block_rays(origins, np.asarray(normals, np.float64), sampling.sobol_net(rays.UNDER_RAYS, UNDER_SEED),
                           sampling.object_key(UNDER_SEED, "under"), np.arange(len(points)), np.zeros(1, np.int64))
    return rays.under_piece(scene, org, dirs)


def estimate(scene: rays.RayScene, points: np.ndarray, normals: np.ndarray, key: np.uint64,
             settings: RaySettings, jobs: int = 1, progress: Callable[[int], None] | None = None,
             toward: tuple[np.ndarray, np.ndarray] | None = None, replicates: bool = False) -> Estimate:
    """AO at receivers (points (n, 3) world, unit normals (n, 3)) against `scene`.

    `key` (`sampling.object_key`) and the receiver's index select its random rotations, so a receiver's
    value depends on its identity and the settings only. Adaptive passes follow `target_error`.
    Buried receivers (`inside_threshold`) are moved along the surface toward `toward` = (points (n, 3)
    inside a face of theirs, that face's unit normals (n, 3)) in steps of a quarter, to the first spot
    whose back fraction is at most half the threshold, and baked there with that normal (Godot's
    "unocclude" and Bakery push samples out the same way); those still buried cast no AO rays.
    replicates: also return each replicate slot's AO (`Estimate.replicates`).
    """
    n = len(points)
    inside, moved = np.zeros(n, bool), np.zeros(n, bool)
    if n == 0 or settings.distance == 0:
        return Estimate(np.ones(n), np.zeros(n), np.zeros(n, np.int64), 0, inside, moved,
                        np.ones((n, settings.replicates)) if replicates else None)
    origins = rays.offset_origins(scene.to_local(points), normals)
    normals = np.array(normals, np.float64)
    probe_points = probe_net()

    def probe(org: np.ndarray, nrm: np.ndarray) -> RaysFor:
        return lambda chunk, reps: block_rays(org, nrm, probe_points, INSIDE_SALT, chunk, reps)

    probe_rays = 0
    if settings.inside_threshold is not None:
        # Only receivers within a closed piece's box can be inside (`bake.ao.inside`); the rest read 0.
        maybe = np.flatnonzero(inside_mod.maybe_inside(scene, origins, origins))
        fraction, probe_rays = back_fraction(scene, probe(origins, normals), maybe, jobs, progress,
                                             settings.inside_threshold)
        inside[maybe] = fraction > settings.inside_threshold
        for step in (0.25, 0.5, 0.75, 1.0) if toward is not None else ():
            idx = np.flatnonzero(inside)
            if not len(idx):
                break
            spot, spot_n = points[idx] + step * (toward[0][idx] - points[idx]), toward[1][idx]
            trial, trial_n = origins.copy(), normals.copy()
            trial[idx], trial_n[idx] = rays.offset_origins(scene.to_local(spot), spot_n), spot_n
            fraction, cast = back_fraction(scene, probe(trial, trial_n), idx, jobs, progress,
                                           settings.inside_threshold / 2)
            free = idx[fraction <= settings.inside_threshold / 2]
            probe_rays += cast
            origins[free], normals[free], inside[free], moved[free] = trial[free], trial_n[free], False, True
    net = settings.sequence()
    acc = run(scene, n, np.flatnonzero(~inside), settings, key, jobs, progress,
              lambda chunk, reps: block_rays(origins, normals, net, key, chunk, reps), lambda: (origins, normals),
              keep_replicates=replicates)
    # Buried receivers cast no AO rays: they read as fully occluded until the caller fills them.
    ao, se, samples = acc.finish()
    slots = None
    if replicates:
        slots = np.where(acc.passes[:, None] > 0,
                         1.0 - acc.by_replicate[..., 0] / np.maximum(acc.passes, 1)[:, None], 0.0)
    return Estimate(ao, se, samples, acc.rays + probe_rays, inside, moved, slots)
