"""Conservative texel rasterization and sampling of a texel's footprint on the surface.

Every texel a UV triangle touches with nonzero area is a receiver. Its footprint is the texel square
clipped against each UV triangle touching it (Sutherland-Hodgman, as lightmapper.h does; docs/references.md,
"Ray baking"): a union of convex polygons, kept as fan sub-triangles. A sample (u1, u2) in [0, 1)^2 picks a
sub-triangle by area with u1 (the remainder of u1 rescaled, so stratification survives) and a uniform point
in it, then maps it through the face's barycentrics to the world point and interpolated normal there.
The clipping is a compiled loop over (triangle, texel) pairs, in blocks; the rest is vectorised.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..raytrace import rays
from ..compiled import compiled
from ..scene import SceneObject
from .charts import Layout

#: A UV triangle or clipped fragment with less area than this (texels squared) covers nothing.
MIN_AREA = 1e-9
#: (triangle, texel) candidate pairs clipped per block (memory: about 1 kB each).
_BLOCK = 1 << 16


@dataclass
class Footprint:
    """The receivers (covered texels) of one layout and the sub-triangles of their footprints.

    texels: (T,) covered texel ids (y * width + x), ascending; area: (T,) covered area in texels^2 (<= 1);
    chart: (T,) the chart covering most of each texel; first: (T + 1,) each texel's sub-triangles are
    first[t]:first[t + 1]. Per sub-triangle: face (S,), corners (S, 3, 2) UV, cdf (S,) the cumulative share
    of its texel's area up to and including it, and search = its texel's index + cdf (ascending, for
`sample`). zero_area_faces: faces with no UV area, or none given by xatlas (left out).
    """

    texels: np.ndarray
    area: np.ndarray
    chart: np.ndarray
    first: np.ndarray
    face: np.ndarray
    corners: np.ndarray
    cdf: np.ndarray
    search: np.ndarray
    zero_area_faces: int


def _cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (a[..., 0] - o[..., 0]) * (b[..., 1] - o[..., 1]) - (a[..., 1] - o[..., 1]) * (b[..., 0] - o[..., 0])


def _fragments(tri: np.ndarray, face_ids: np.ndarray, width: int, height: int):
    """The fan sub-triangles of every texel of each UV triangle's bounding box (clamped to the rectangle)
    clipped against it (`_clip_cells`, compiled), in blocks of about _BLOCK cells.

    tri: (m, 3, 2) counter-clockwise UV triangles. Yields (texel ids, face ids, sub-triangles (S, 3, 2), areas).
    """
    lo = np.clip(np.floor(tri.min(axis=1)).astype(np.int64), 0, [width - 1, height - 1])
    hi = np.clip(np.ceil(tri.max(axis=1)).astype(np.int64) - 1, lo, [width - 1, height - 1])
    nx, ny = hi[:, 0] - lo[:, 0] + 1, hi[:, 1] - lo[:, 1] + 1
    ends = np.cumsum(nx * ny)
    start = 0
    while start < len(tri):  # whole triangles per block; one huge triangle (a floor quad) is a block alone
        before = ends[start - 1] if start else 0
        stop = max(start + 1, int(np.searchsorted(ends, before + _BLOCK, side="right")))
        cells = int(ends[stop - 1] - before)
        # A triangle cuts a square to at most 7 corners: 5 fan triangles.
        texel = np.empty(5 * cells, np.int64)
        face = np.empty(5 * cells, np.int64)
        corners = np.empty((5 * cells, 3, 2))
        area = np.empty(5 * cells)
        n = _clip_cells(np.ascontiguousarray(tri[start:stop]), lo[start:stop], nx[start:stop], ny[start:stop],
                        width, MIN_AREA, texel, face, corners, area)
        yield texel[:n], face_ids[start:stop][face[:n]], corners[:n], area[:n]
        start = stop


@compiled
def _clip_cells(tri, lo, nx, ny, width, min_area, texel, face, corners, area):  # pragma: no cover
    """Per triangle and texel of its box: the texel square clipped to the triangle's three half-planes
    (Sutherland-Hodgman, one half-plane at a time), fanned from its first corner; sub-triangles over min_area
    are written out. Returns how many."""
    n = 0
    poly = np.empty((8, 2))
    nxt = np.empty((8, 2))
    for f in range(len(tri)):
        for cell in range(nx[f] * ny[f]):
            x, y = lo[f, 0] + cell % nx[f], lo[f, 1] + cell // nx[f]
            poly[0, 0], poly[0, 1], poly[1, 0], poly[1, 1] = x, y, x + 1, y
            poly[2, 0], poly[2, 1], poly[3, 0], poly[3, 1] = x + 1, y + 1, x, y + 1
            count = 4
            for e in range(3):
                ax, ay = tri[f, e, 0], tri[f, e, 1]
                bx, by = tri[f, (e + 1) % 3, 0], tri[f, (e + 1) % 3, 1]
                k = 0
                for i in range(count):
                    j = i + 1 if i + 1 < count else 0
                    sc = (bx - ax) * (poly[i, 1] - ay) - (by - ay) * (poly[i, 0] - ax)
                    sn = (bx - ax) * (poly[j, 1] - ay) - (by - ay) * (poly[j, 0] - ax)
                    if sc >= 0:
                        nxt[k, 0], nxt[k, 1] = poly[i, 0], poly[i, 1]
                        k += 1
                    if (sc >= 0) != (sn >= 0):
                        t = sc / (sc - sn)
                        nxt[k, 0] = poly[i, 0] + t * (poly[j, 0] - poly[i, 0])
                        nxt[k, 1] = poly[i, 1] + t * (poly[j, 1] - poly[i, 1])
                        k += 1
                count = min(k, 7)
                for i in range(count):
                    poly[i, 0], poly[i, 1] = nxt[i, 0], nxt[i, 1]
                if count == 0:
                    break
            for j in range(1, count - 1):
                a = ((poly[j, 0] - poly[0, 0]) * (poly[j + 1, 1] - poly[0, 1]) -
                     (poly[j, 1] - poly[0, 1]) * (poly[j + 1, 0] - poly[0, 0])) / 2
                if a > min_area:
                    texel[n], face[n], area[n] = y * width + x, f, a
                    corners[n, 0, 0], corners[n, 0, 1] = poly[0, 0], poly[0, 1]
                    corners[n, 1, 0], corners[n, 1, 1] = poly[j, 0], poly[j, 1]
                    corners[n, 2, 0], corners[n, 2, 1] = poly[j + 1, 0], poly[j + 1, 1]
                    n += 1
    return n


def rasterize(lay: Layout, hidden: np.ndarray | None = None) -> Footprint:
    """The covered texels of `lay` and their footprints (conservative: any nonzero overlap counts).
    hidden: per face of `lay`, faces left out of every footprint (`rays.covered_faces`); their texels are
    filled like padding."""
    tri = lay.uv[lay.faces]
    signed = _cross(tri[:, 0], tri[:, 1], tri[:, 2]) / 2
    usable = (np.abs(signed) > MIN_AREA) & (lay.chart >= 0)
    faces = np.flatnonzero(usable & (True if hidden is None else ~hidden))
    tri = tri[faces]
    tri[signed[faces] < 0] = tri[signed[faces] < 0][:, ::-1]  # counter-clockwise, so "inside" is "left"
    texel, face, corners, area = [], [], [], []
    for tex, fid, sub, a in _fragments(tri, faces, lay.width, lay.height):
        texel.append(tex)
        face.append(fid)
        corners.append(sub)
        area.append(a)
    texel = np.concatenate(texel) if texel else np.zeros(0, np.int64)
    face = np.concatenate(face) if face else np.zeros(0, np.int64)
    corners = np.concatenate(corners) if corners else np.zeros((0, 3, 2))
    area = np.concatenate(area) if area else np.zeros(0)
    order = np.lexsort((face, texel))
    texel, face, corners, area = texel[order], face[order], corners[order], area[order]
    texels, first = np.unique(texel, return_index=True)
    first = np.append(first, len(texel))
    total = np.add.reduceat(area, first[:-1]) if len(texels) else np.zeros(0)
    owner = np.repeat(np.arange(len(texels)), np.diff(first))
    cum = np.cumsum(area)
    before = np.concatenate([[0.0], cum])[first[:-1]]
    cdf = (cum - before[owner]) / total[owner]
    cdf[first[1:] - 1] = 1.0
    # The chart of a texel: the chart with the most area in it (xatlas's padding keeps charts apart, so
    # normally the only one).
    span = int(lay.chart.max(initial=0)) + 1
    pairs, inverse = np.unique(owner * span + lay.chart[face], return_inverse=True)
    pair_area = np.bincount(inverse.ravel(), weights=area, minlength=len(pairs))
    pair_owner, pair_chart = np.divmod(pairs, span)
    best = np.lexsort((-pair_area, pair_owner))
    best = best[np.r_[True, pair_owner[best[1:]] != pair_owner[best[:-1]]]] if len(best) else best
    return Footprint(texels, np.minimum(total, 1.0), pair_chart[best], first, face, corners, cdf, owner + cdf,
                     int(np.count_nonzero(~usable)))


@dataclass
class Patches:
    """The footprint sub-triangles on the surface, in a ray scene's float32 frame. Per sub-triangle (S):
    its first world corner, lifted off the surface, and two edge vectors (S, 3, 3); the interpolated vertex
    normals at its corners (S, 3, 3); `flat`, whether those are all equal (then `normal` (S, 3) is the
    normal everywhere on it). The lift, so that rays leave the surface, is along the face's front normal
    (the direction of the sum of its vertex normals), 256 ULPs of the patch's largest coordinate
    (`rays.offset_origins`).
    Position and normal are linear in barycentrics, so a point of a sub-triangle maps straight to the
    surface without going back through UV."""

    corners: np.ndarray
    normals: np.ndarray
    flat: np.ndarray
    normal: np.ndarray


def patches(fp: Footprint, obj: SceneObject, lay: Layout, centre: np.ndarray) -> Patches:
    """`fp`'s sub-triangles on `obj`'s surface, relative to `centre` (world, float64) as float32; in blocks
    of _PATCH_BLOCK sub-triangles (the float64 world corners of all at once: 300 MB for the monastery)."""
    parts = [_patches(fp.face[i:i + _PATCH_BLOCK], fp.corners[i:i + _PATCH_BLOCK], obj, lay, centre)
             for i in range(0, len(fp.face), _PATCH_BLOCK)] or [_patches(fp.face, fp.corners, obj, lay, centre)]
    return Patches(*(np.concatenate(arrays) for arrays in zip(*parts)))


#: Sub-triangles per block of `patches`.
_PATCH_BLOCK = 1 << 16


def _patches(face: np.ndarray, sub: np.ndarray, obj: SceneObject, lay: Layout, centre: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The `Patches` fields of sub-triangles `sub` (S, 3, 2) UV of faces `face` (S,): their corners'
    barycentrics in the face mapped to world points and normals (`_on_surface`, compiled), then lifted."""
    world = np.empty((len(face), 3, 3))
    front = np.empty((len(face), 3))
    normals = np.empty((len(face), 3, 3), np.float32)
    flat = np.empty(len(face), bool)
    reach = np.empty(len(face))
    _on_surface(np.ascontiguousarray(sub, np.float64), np.ascontiguousarray(face, np.int64), lay.faces, lay.vmap,
                lay.uv, obj.vertices, obj.normals, np.asarray(centre, np.float64), world, front, normals, flat, reach)
    corners = np.empty((len(face), 3, 3), np.float32)
    _lift(world, front, rays.offset_step(reach), corners)
    return corners, normals, flat, normals[:, 0].copy()


@compiled
def _lift(world, front, step, corners):  # pragma: no cover
    """Per sub-triangle: its first corner lifted along the front by `step`, and its two edge vectors, float32."""
    for s in range(len(world)):
        for d in range(3):
            corners[s, 0, d] = world[s, 0, d] + front[s, d] * np.float64(step[s])
            corners[s, 1, d] = world[s, 1, d] - world[s, 0, d]
            corners[s, 2, d] = world[s, 2, d] - world[s, 0, d]


@compiled
def _on_surface(sub, face, lay_faces, vmap, uv, vertices, vertex_normals, centre, world, front, normals, flat,
                reach):  # pragma: no cover
    """Per sub-triangle (of layout face `face`): barycentrics of its UV corners in its face's UV triangle
    (Cramer's rule, clipped to the face and renormalised), the world corners (relative to `centre`) and unit
    interpolated normals there, the face's front (the direction of the sum of its vertex normals), whether
    the three normals are equal, and the largest |coordinate| of its corners (`reach`, for the lift)."""
    bary, n = np.empty(3), np.empty(3)
    tri = np.empty((3, 2))
    verts = np.empty((3, 3))
    vnormals = np.empty((3, 3))
    for s in range(len(sub)):
        for c in range(3):  # the face's corners, gathered here rather than as (S, 3, 3) numpy arrays
            lv = lay_faces[face[s], c]
            v = vmap[lv]
            tri[c, 0], tri[c, 1] = uv[lv, 0], uv[lv, 1]
            for d in range(3):
                verts[c, d] = vertices[v, d] - centre[d]
                vnormals[c, d] = vertex_normals[v, d]
        e1x, e1y = tri[1, 0] - tri[0, 0], tri[1, 1] - tri[0, 1]
        e2x, e2y = tri[2, 0] - tri[0, 0], tri[2, 1] - tri[0, 1]
        det = e1x * e2y - e1y * e2x  # nonzero: rasterize left out faces without area
        for c in range(3):
            dx, dy = sub[s, c, 0] - tri[0, 0], sub[s, c, 1] - tri[0, 1]
            b1 = min(max((dx * e2y - dy * e2x) / det, 0.0), 1.0)
            b2 = min(max((e1x * dy - e1y * dx) / det, 0.0), 1.0)
            b0 = min(max(1.0 - (dx * e2y - dy * e2x) / det - (e1x * dy - e1y * dx) / det, 0.0), 1.0)
            total = b0 + b1 + b2
            bary[0], bary[1], bary[2] = b0 / total, b1 / total, b2 / total
            length = 0.0
            for d in range(3):
                world[s, c, d] = bary[0] * verts[0, d] + bary[1] * verts[1, d] + bary[2] * verts[2, d]
                n[d] = bary[0] * vnormals[0, d] + bary[1] * vnormals[1, d] + bary[2] * vnormals[2, d]
                length += n[d] * n[d]
            length = max(np.sqrt(length), 1e-300)
            for d in range(3):
                normals[s, c, d] = n[d] / length
        length = 0.0
        for d in range(3):
            front[s, d] = vnormals[0, d] + vnormals[1, d] + vnormals[2, d]
            length += front[s, d] * front[s, d]
        length = max(np.sqrt(length), 1e-300)
        for d in range(3):
            front[s, d] /= length
        big = 0.0
        for c in range(3):
            for d in range(3):
                big = max(big, abs(world[s, c, d]))
        reach[s] = big
        flat[s] = True
        for c in range(1, 3):
            for d in range(3):
                if normals[s, c, d] != normals[s, 0, d]:
                    flat[s] = False


def texel_rays(fp: Footprint, pt: Patches, chunk: np.ndarray, net: np.ndarray, shifts: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """Rays of receivers `chunk` (indices into fp.texels): float32 origins just off the surface (the
    patches' frame) and unit world directions, (k R m, 3) each, receiver-major, then replicate, then net
    point. Net points (m, 4), or per replicate (R, m, 4), shifted per receiver (shifts (k, R or 1, 4):
    `sampling.pass_samples`), modulo 1: dimensions 2-3 pick the footprint point (u1 the sub-triangle by
    area and, rescaled, with u2 a uniform point in it), 0-1 the direction, cosine-distributed about the
    interpolated normal there (`sampling._local_directions`' map and angle sums). One compiled loop."""
    net = net if net.ndim == 3 else net[None]
    k, reps, m = len(chunk), max(shifts.shape[1], len(net)), net.shape[1]
    c0, s0 = np.cos(2 * np.pi * net[..., 1]).astype(np.float32), np.sin(2 * np.pi * net[..., 1]).astype(np.float32)
    origins = np.empty((k * reps * m, 3), np.float32)
    dirs = np.empty((k * reps * m, 3), np.float32)
    # numba's loop takes both as per replicate: one net or one shift repeated.
    net = np.ascontiguousarray(np.broadcast_to(net, (reps,) + net.shape[1:]), np.float64)
    shifts = np.ascontiguousarray(np.broadcast_to(shifts, (k, reps, 4)), np.float64)
    c0, s0 = np.broadcast_to(c0, (reps, m)).copy(), np.broadcast_to(s0, (reps, m)).copy()
    _texel_rays(fp.search, fp.first, fp.cdf, pt.corners, pt.normals, pt.normal, pt.flat,
                np.ascontiguousarray(chunk, np.int64), net, shifts, c0, s0,
                np.cos(2 * np.pi * shifts[:, :, 1]).astype(np.float32),
                np.sin(2 * np.pi * shifts[:, :, 1]).astype(np.float32), origins, dirs)
    return origins, dirs


@compiled
def _texel_rays(search, first, cdf, corners, normals_at, normal, flat, chunk, net, shifts, c0, s0, c1, s1,
                origins, dirs):  # pragma: no cover
    nrm = np.empty(3, np.float32)
    k, reps, m = len(chunk), shifts.shape[1], net.shape[1]
    for i in range(k):
        r = chunk[i]
        lo_s, hi_s = first[r], first[r + 1] - 1
        for q in range(reps):
            for j in range(m):
                out = (i * reps + q) * m + j
                u1 = net[q, j, 2] + shifts[i, q, 2]
                u1 -= np.floor(u1)
                u2 = net[q, j, 3] + shifts[i, q, 3]
                u2 -= np.floor(u2)
                # The first sub-triangle whose cumulative share passes u1 (search = texel + cdf, ascending).
                key = r + u1
                a_, b_ = lo_s, hi_s
                while a_ < b_:
                    mid = (a_ + b_) // 2
                    if search[mid] <= key:
                        a_ = mid + 1
                    else:
                        b_ = mid
                s = a_
                lo = cdf[s - 1] if s > lo_s else 0.0
                share = cdf[s] - lo
                t = (u1 - lo) / share if share > 0 else 0.0
                rr = np.float32(np.sqrt(min(max(t, 0.0), 1.0)))
                a, b = rr * (np.float32(1.0) - np.float32(u2)), rr * np.float32(u2)
                for d in range(3):
                    origins[out, d] = corners[s, 0, d] + a * corners[s, 1, d] + b * corners[s, 2, d]
                if flat[s]:
                    for d in range(3):
                        nrm[d] = normal[s, d]
                else:
                    length = np.float32(0.0)
                    for d in range(3):
                        nrm[d] = normals_at[s, 0, d] + a * (normals_at[s, 1, d] - normals_at[s, 0, d]) + \
                            b * (normals_at[s, 2, d] - normals_at[s, 0, d])
                        length += nrm[d] * nrm[d]
                    length = max(np.float32(np.sqrt(length)), np.float32(1e-30))
                    for d in range(3):
                        nrm[d] /= length
                # Cosine hemisphere about +z (r = sqrt(u), z = sqrt(1 - u)), phi = 2 pi (net + shift).
                u = np.float32(net[q, j, 0]) + np.float32(shifts[i, q, 0])
                if u >= 1.0:
                    u -= np.float32(1.0)
                rho = np.float32(np.sqrt(u))
                lx = rho * (c0[q, j] * c1[i, q] - s0[q, j] * s1[i, q])
                ly = rho * (s0[q, j] * c1[i, q] + c0[q, j] * s1[i, q])
                lz = np.float32(np.sqrt(max(np.float32(1.0) - u, np.float32(0.0))))
                # Into the normal's frame: Duff et al. 2017's branch-free basis (`sampling.tangent_frames`).
                x, y, z = nrm[0], nrm[1], nrm[2]
                sign = np.float32(1.0) if z >= 0 else np.float32(-1.0)
                e = np.float32(-1.0) / (sign + z)
                f = x * y * e
                dirs[out, 0] = lx * (np.float32(1.0) + sign * x * x * e) + ly * f + lz * x
                dirs[out, 1] = lx * sign * f + ly * (sign + y * y * e) + lz * y
                dirs[out, 2] = -lx * sign * x - ly * y + lz * z


def footprint_boxes(fp: Footprint, pt: Patches) -> tuple[np.ndarray, np.ndarray]:
    """Per covered texel: the min and max corners (T, 3) of its footprint's sub-triangles on the surface
    (lifted, in the patches' frame), float64."""
    lo = np.empty((len(fp.texels), 3))
    hi = np.empty((len(fp.texels), 3))
    _boxes(fp.first, pt.corners, lo, hi)
    return lo, hi


@compiled
def _boxes(first, corners, lo, hi):  # pragma: no cover
    for t in range(len(first) - 1):
        for d in range(3):
            lo[t, d], hi[t, d] = np.inf, -np.inf
        for s in range(first[t], first[t + 1]):
            for d in range(3):
                c = np.float64(corners[s, 0, d])
                for v in (c, c + corners[s, 1, d], c + corners[s, 2, d]):
                    lo[t, d] = min(lo[t, d], v)
                    hi[t, d] = max(hi[t, d], v)

