"""UV seams: where one surface edge lies on two chart edges, both sides must read the same AO.

A seam is an edge of the mesh (its two ends equal in position and normal, so the surface is smooth across
it; a crease between faces of different normals is not a seam) whose two faces have different UVs there.
Along each seam, points two per texel of edge length are read with bilinear filtering on both sides; the
difference is the seam's discontinuity. It is reduced by least squares over the texels those reads touch
(ands/seamoptimizer): minimise sum over points (A(p) - B(p))^2 + sum over texels lambda_i (x_i - x0_i)^2,
where covered texels hold to their baked value with weight `HOLD` and padding texels, which only feed
the filter, with `HOLD_PADDING`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse import linalg

from ..geometry import ranks
from ..tasks import unique_vertices
from ..scene import SceneObject
from .charts import Layout

#: Edge ends closer than this in UV (texels) are the same point: no seam.
SAME_UV = 1e-6
#: Weight holding a baked texel to its value (against weight 1 per seam point).
HOLD = 0.1
#: Weight holding a padding texel to its dilated value.
HOLD_PADDING = 1e-3


@dataclass
class Seams:
    """The seams of one layout as a sparse operator: (difference per seam point) = rows @ image.ravel()."""

    edges: int
    rows: sparse.csr_matrix


def _taps(points: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear taps of UV points (k, 2) (texel centres at i + 0.5): texel ids (k, 4) and weights (k, 4)."""
    x = points - 0.5
    i0 = np.floor(x).astype(np.int64)
    f = x - i0
    ids, ws = [], []
    for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
        cx = np.clip(i0[:, 0] + dx, 0, width - 1)
        cy = np.clip(i0[:, 1] + dy, 0, height - 1)
        ids.append(cy * width + cx)
        ws.append(np.where(dx, f[:, 0], 1 - f[:, 0]) * np.where(dy, f[:, 1], 1 - f[:, 1]))
    return np.stack(ids, 1), np.stack(ws, 1)


def find(obj: SceneObject, lay: Layout, hidden: np.ndarray | None = None) -> Seams:
    """The seams of `obj` under `lay`, sampled two points per texel of edge length. hidden: per face,
    faces nobody sees (`rays.covered_faces`), whose edges are no seam: a wall's base is not blended with
    its bottom on the floor."""
    _, canon = unique_vertices(obj)
    usable = np.flatnonzero((lay.chart >= 0) & (True if hidden is None else ~hidden))
    lv = np.concatenate([lay.faces[usable][:, [a, b]] for a, b in ((0, 1), (1, 2), (2, 0))])
    cv = canon[lay.vmap[lv]]
    flip = cv[:, 0] > cv[:, 1]
    lv[flip], cv[flip] = lv[flip][:, ::-1], cv[flip][:, ::-1]
    _, inverse, counts = np.unique(cv[:, 0] * np.int64(len(canon)) + cv[:, 1], return_inverse=True,
                                   return_counts=True)
    order = np.argsort(inverse, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    pair = starts[counts == 2]
    a, b = lv[order[pair]], lv[order[pair + 1]]
    seam = np.abs(lay.uv[a] - lay.uv[b]).max(axis=(1, 2)) > SAME_UV
    a, b = a[seam], b[seam]
    empty = sparse.csr_matrix((0, lay.width * lay.height))
    if not len(a):
        return Seams(0, empty)
    ua, ub = lay.uv[a], lay.uv[b]
    length = np.maximum(np.linalg.norm(ua[:, 1] - ua[:, 0], axis=1), np.linalg.norm(ub[:, 1] - ub[:, 0], axis=1))
    n = np.maximum(2, np.ceil(2 * length).astype(np.int64))
    edge = np.repeat(np.arange(len(a)), n)
    t = (ranks(n) + 0.5) / n[edge]
    pa = ua[edge, 0] + t[:, None] * (ua[edge, 1] - ua[edge, 0])
    pb = ub[edge, 0] + t[:, None] * (ub[edge, 1] - ub[edge, 0])
    ia, wa = _taps(pa, lay.width, lay.height)
    ib, wb = _taps(pb, lay.width, lay.height)
    k = len(t)
    rows = np.repeat(np.arange(k), 8)
    cols = np.concatenate([ia, ib], axis=1).ravel()
    vals = np.concatenate([wa, -wb], axis=1).ravel()
    return Seams(len(a), sparse.csr_matrix((vals, (rows, cols)), shape=(k, lay.width * lay.height)))


def discontinuity(seams: Seams, image: np.ndarray) -> dict:
    """Seam statistics of `image` (h, w): edges, points, mean, p95 and max |A - B| over seam points."""
    d = np.abs(seams.rows @ image.ravel()) if seams.rows.shape[0] else np.zeros(0)
    return {"edges": seams.edges, "points": int(len(d)), "mean": float(d.mean()) if len(d) else 0.0,
            "p95": float(np.percentile(d, 95)) if len(d) else 0.0, "max": float(d.max()) if len(d) else 0.0}


def reduce(seams: Seams, image: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """`image` (h, w) with the texels the seams read moved to the least-squares optimum (module docstring);
    covered (h, w) marks baked texels. Other texels are unchanged."""
    if not seams.rows.shape[0]:
        return image
    x0 = image.ravel().astype(np.float64)
    used = np.unique(seams.rows.indices)
    r = seams.rows[:, used]
    hold = np.where(covered.ravel()[used], HOLD, HOLD_PADDING)
    system = (r.T @ r + sparse.diags(hold)).tocsc()
    out = x0.copy()
    out[used] = linalg.spsolve(system, hold * x0[used])
    return out.reshape(image.shape)
