"""Least-squares vertex baking against the exact answer: the L2 projection of the exact AO onto the mesh's
linear elements, computed here independently (the P1 mass matrix in closed form, the right-hand side by
fine quadrature of the analytic form factors), which the baked values must approach as points grow."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy import sparse
from scipy.sparse import linalg

from bake.ao import analytic, sampling
from bake.vertex_ao import fit as vertex_fit
from bake.ao.surface import Points
from conftest import bake_objects, grid


def _ground_with_hole(n=12, half=3.0, hole=0.5):
    """A flat n x n-quad ground over [-half, half]^2 without the quads inside [-hole, hole]^2."""
    v, f, nrm = grid(n, -half, half, -half, half)
    centre = v[f].mean(axis=1)
    keep = ~((np.abs(centre[:, 0]) < hole) & (np.abs(centre[:, 1]) < hole))
    return v, f[keep], nrm


def _box_ao(p, a=0.5, h=1.0):
    """Exact unbounded binary AO at ground points (z = 0, normal +z) outside the footprint of the box
    [-a, a]^2 x [0, h]: 1 minus the form factors of the walls each point faces (a convex box's visible
    faces do not overlap in projection), each by `analytic.perpendicular_rectangle` in a rotated frame."""
    x, y = p[:, 0], p[:, 1]
    f = np.zeros(len(p))
    for u, w in ((x, y), (y, x)):  # walls facing -y/+y, then -x/+x (swap the axes)
        for sign in (1.0, -1.0):  # the wall at w = -a seen from w < -a, and its mirror
            facing = sign * w < -a
            f[facing] += analytic.perpendicular_rectangle(u[facing], sign * w[facing], -a, a, -a, h)
    return 1.0 - f


def _sphere_ao(p, centre, r):
    to_c = centre - p
    d = np.linalg.norm(to_c, axis=1)
    return 1.0 - analytic.sphere(d, r, np.arccos(np.clip(to_c[:, 2] / d, -1, 1)))


def l2_projection(v, f, exact, k=24):
    """M^-1 b: M the P1 mass matrix (per triangle (A / 12) [[2, 1, 1], [1, 2, 1], [1, 1, 2]]), b_i the
    integral of phi_i * exact, by the k x k midpoint rule over each triangle's subdivision."""
    n = len(v)
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    block = np.array([[2, 1, 1], [1, 2, 1], [1, 1, 2]]) / 12.0
    rows = np.repeat(f, 3, axis=1).ravel()
    cols = np.tile(f, (1, 3)).ravel()
    mass = sparse.csr_matrix(((area[:, None, None] * block).ravel(), (rows, cols)), shape=(n, n))
    # The midpoint rule over the k^2 sub-triangles of each triangle (equal weights), a fixed quadrature:
    # the fit under test samples with scrambled Sobol points instead.
    bary = sampling.triangle_grid(k)
    x = np.einsum("qc,mcd->mqd", bary, tri)
    fx = exact(x.reshape(-1, 3)).reshape(len(f), -1)
    b = np.zeros(n)
    np.add.at(b, f.ravel(), (np.einsum("mq,qc->mc", fx, bary) * (area / len(bary))[:, None]).ravel())
    used = np.unique(f)  # vertices in no face (the hole's) have no mass
    out = np.full(n, np.nan)
    out[used] = linalg.spsolve(mass[used][:, used].tocsc(), b[used])
    return out


SCENES = {
    "box_on_plane": lambda: ([{"name": "box", "vertices": trimesh.creation.box(bounds=[[-0.5, -0.5, 0], [0.5, 0.5, 1]]).vertices,
                                "faces": trimesh.creation.box(bounds=[[-0.5, -0.5, 0], [0.5, 0.5, 1]]).faces,
                                "tags": ["structural"]}], _box_ao, _box_ao),
    "sphere_over_plane": lambda: _sphere_scene(),
}


def _sphere_scene():
    s = trimesh.creation.icosphere(4)
    centre = np.array([0.0, 0.0, 1.5])
    tri = s.vertices[s.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    r_in = float(np.min(np.abs(np.einsum("ij,ij->i", n, tri[:, 0])) / np.linalg.norm(n, axis=1)))
    # The icosphere holds the ball of its inscribed radius and lies in the unit ball: its AO lies between.
    return ([{"name": "sphere", "vertices": s.vertices + centre, "faces": s.faces, "tags": ["structural"]}],
            lambda p: _sphere_ao(p, centre, 1.0), lambda p: _sphere_ao(p, centre, r_in))


@pytest.mark.parametrize("scene", list(SCENES))
def test_least_squares_values_converge_to_the_l2_projection_of_the_exact_ao(tmp_path, scene):
    """Ground vertices, baked by least squares with 1, 4 and 16 points per vertex (64 rays each): the error
    against the projection falls, and at 16 every vertex lies within its SE band (Bonferroni over the
    vertices, t with 15 degrees of freedom, plus the tessellation interval's projection for the sphere),
    with the pooled error in SE units near 1 (the SE is honest)."""
    occluders, lo, hi = SCENES[scene]()
    v, f, nrm = _ground_with_hole() if scene == "box_on_plane" else grid(12, -3.0, 3.0, -3.0, 3.0)
    ground = {"name": "ground", "vertices": v, "faces": f, "normals": nrm, "tags": ["structural"]}
    used = np.unique(f)
    p_lo, p_hi = l2_projection(v, f, lo)[used], l2_projection(v, f, hi)[used]
    band = np.abs(p_hi - p_lo)
    errors = []
    for ppv in (1, 4, 16):
        baked = bake_objects(tmp_path / str(ppv), [ground] + occluders, samples=64 * ppv, points_per_vertex=ppv,
                             regularization=1e-6)["ground"]
        ao, se = baked.ao[used].astype(np.float64), baked.se[used].astype(np.float64)
        err = np.maximum(np.abs(ao - (p_lo + p_hi) / 2) - band / 2, 0.0)
        errors.append(float(np.sqrt(np.mean(err ** 2))))
    from scipy import stats
    q = stats.t.ppf(1 - 0.001 / (2 * len(used)), 15)
    z = err / np.maximum(se, 1e-12)
    print(f"{scene}: RMS error against the projection {errors} at 1, 4, 16 points per vertex; pooled z "
          f"{np.sqrt(np.mean(z ** 2)):.2f}, worst {z.max():.2f} (bound {q:.2f})")
    assert errors[0] > errors[1] > errors[2]
    assert np.all(err <= q * se + 1e-6) and np.sqrt(np.mean(z ** 2)) < 1.5


def test_fit_reproduces_linear_signals_and_fills_vertices_without_data():
    """A linear signal is fitted exactly (it is in the space); a vertex whose faces have no valid point takes
    its neighbours' mean (the regulariser), and a part with no valid point at all the points' mean."""
    v, f, _ = grid(4, 0.0, 1.0, 0.0, 1.0)
    far_v = v + [5.0, 0.0, 0.0]
    verts, faces = np.concatenate([v, far_v]), np.concatenate([f, f + len(v)])
    rng = np.random.default_rng(0)
    face = rng.integers(0, len(f), 4000)  # points only on the first part
    bary = rng.dirichlet([1, 1, 1], 4000)
    pos = np.einsum("pc,pcd->pd", bary, verts[faces[face]])
    pts = Points(face, bary, pos, np.tile([0, 0, 1.0], (4000, 1)), np.full(4000, 1 / 4000))
    signal = 0.2 + 0.5 * pos[:, 0] + 0.1 * pos[:, 1]
    valid = ~((pos[:, 0] > 0.5) & (pos[:, 1] > 0.5))  # the top-right quarter has no valid point
    fitted = vertex_fit.fit(verts, faces, pts, signal[:, None], valid, 1e-6)[:, 0]
    exact = 0.2 + 0.5 * v[:, 0] + 0.1 * v[:, 1]
    determined = ~((v[:, 0] > 0.5) & (v[:, 1] > 0.5))
    np.testing.assert_allclose(fitted[:len(v)][determined], exact[determined], atol=1e-4)
    # Undetermined vertices take the mean of their neighbours (harmonic: the regulariser alone holds them).
    lap = vertex_fit.graph_laplacian(faces, len(verts))
    neighbours_mean = -(lap - sparse.diags(lap.diagonal())) @ fitted / lap.diagonal()
    undetermined = np.flatnonzero(~determined)
    np.testing.assert_allclose(fitted[undetermined], neighbours_mean[undetermined], atol=2e-4)  # the ridge: 1e-3 of lambda here
    assert exact.min() <= fitted[undetermined].min() and fitted[undetermined].max() <= exact.max()
    np.testing.assert_allclose(fitted[len(v):], np.average(signal[valid]), atol=1e-6)
