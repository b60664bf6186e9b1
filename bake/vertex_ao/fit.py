"""Least-squares vertex values (Kavan, Bargteil & Sloan, "Least Squares Vertex Baking", EGSR 2011;
docs/references.md, "Least-squares vertex baking"): the per-vertex values whose linear interpolation best fits
a signal sampled over the surface.

Minimise sum_s w_s (sum_i phi_i(x_s) v_i - y_s)^2 + lambda v^T L v over sample points x_s with area weights
w_s (the Monte Carlo form of the integral of (f~ - f)^2 over the surface: as the points grow, the solution
tends to the L2 projection M v = b of the signal, M the P1 mass matrix). L is the graph Laplacian of the
mesh's edges (the paper's smoothness regulariser), lambda = `regularization` times the mean vertex mass
A / (2 n), so a vertex the points do not determine (no visible point in its faces) takes its neighbours'
mean; a tiny ridge toward the points' mean settles a part with no visible point at all.
"""
from __future__ import annotations

import warnings

import numpy as np
from scipy import sparse
from scipy.sparse import linalg

from ..geometry import face_areas
from ..ao.surface import Points

#: The ridge toward the points' mean, relative to lambda's scale: only a part with no data feels it.
RIDGE = 1e-9


def graph_laplacian(faces: np.ndarray, n: int) -> sparse.csr_matrix:
    """The graph Laplacian (n, n) of the mesh's edges (each undirected edge once, weight 1)."""
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    e = np.unique(e[e[:, 0] != e[:, 1]], axis=0)
    adj = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    adj = (adj + adj.T).tocsr()
    return (sparse.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj).tocsr()


def fit(vertices: np.ndarray, faces: np.ndarray, points: Points, values: np.ndarray, valid: np.ndarray,
        regularization: float) -> np.ndarray:
    """Vertex values (n, k) fitting `values` (P, k) at the valid `points` (P,) over the mesh (vertices (n, 3),
    faces (m, 3)); every column is solved with one factorisation, each with its own points' mean as the
    ridge's target (the fit is linear: a column of zeros gives exactly zeros)."""
    n = len(vertices)
    values = np.asarray(values, np.float64).reshape(len(points.face), -1)
    k = values.shape[1]
    if n == 0:
        return np.zeros((0, k))
    w = np.where(valid, points.weight, 0.0)
    rows = np.repeat(np.arange(len(points.face)), 3)
    basis = sparse.csr_matrix((points.bary.ravel(), (rows, faces[points.face].ravel())), shape=(len(points.face), n))
    weighted = basis.T.multiply(w[None, :]).tocsr()
    scale = max(float(face_areas(vertices, faces).sum()) / (2.0 * n), 1e-300)
    prior = np.average(values[valid], axis=0, weights=w[valid]) if w.sum() > 0 else np.zeros(k)
    system = weighted @ basis + regularization * scale * graph_laplacian(faces, n) + \
        RIDGE * scale * sparse.identity(n, format="csr")
    rhs = weighted @ values + RIDGE * scale * prior
    with warnings.catch_warnings():
        # A system this regularised is never singular; SuperLU's warnings would only reach the user as noise.
        warnings.simplefilter("ignore", sparse.SparseEfficiencyWarning)
        solved = linalg.splu(system.tocsc(), permc_spec="COLAMD").solve(rhs)  # 17x less fill than MMD here
    return np.asarray(solved).reshape(n, k)
