"""Analytic AO of receivers under ellipsoids, from the unit-sphere table (`table`).

Two mappings of an ellipsoid to the table's unit sphere:
- "unit_sphere" (the talk's): move the receiver into the ellipsoid's unit-sphere space,
  q = diag(1/r) R^T (p - c), its normal by the inverse transpose, n' ~ diag(r) R^T n, and read the table
  at x = 1/|q|^2 with cos theta = n'.(-q/|q|). Exact for spheres; it gets the solid angle and the
  direction wrong for elongated ellipsoids (an affine map does not preserve solid angles).
- "cone": the receiver's exact tangent cone to the ellipsoid, from the dual quadric
  Q* = e e^T - R diag(r^2) R^T (e = p - c; a plane through p with normal nu touches the ellipsoid where
  nu^T B nu = (nu.e)^2). Its one positive eigenvalue's eigenvector is the cone's axis, and the other two
  give the tangents of its half-angles, tan^2 = -lambda_k / lambda_max. The cone's solid angle Omega is
  integrated over its elliptic cross-section (Gauss-Legendre, with a substitution that follows both narrow
  and wide cones), and the table is read for the cap of the same solid angle,
  cos(alpha) = 1 - Omega / (2 pi), along the cone's axis. Exact for spheres; the solid angle is exact for
  every ellipsoid, and a flat disc (a zero radius) is well defined (B only needs r^2 >= 0).
Inside an ellipsoid a receiver is fully occluded (O = 1). Several ellipsoids combine multiplicatively on
visibility: V = prod (1 - O_i) (Hill 2010).
"""
from __future__ import annotations

import math

import numpy as np

from . import table as table_mod
from .ellipsoids import Ellipsoid

MAPPINGS = ("unit_sphere", "cone")
#: Gauss-Legendre nodes per quarter of the cone's cross-section.
QUADRATURE = 48
_GL_U, _GL_W = np.polynomial.legendre.leggauss(QUADRATURE)
_PSI = (_GL_U + 1.0) * (math.pi / 4.0)  # nodes on [0, pi/2]
_PSI_W = _GL_W * (math.pi / 4.0)
SQRT3 = math.sqrt(3.0)


def _unit_sphere(e: Ellipsoid, points: np.ndarray, normals: np.ndarray):
    q = (points - e.centre) @ e.rotation / e.radii
    d2 = np.einsum("ij,ij->i", q, q)
    n = (normals @ e.rotation) * e.radii
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    d = np.sqrt(np.maximum(d2, 1e-300))
    s_local = -q / d[:, None]
    s_world = unit_rows((s_local * e.radii) @ e.rotation.T)  # the world direction cos theta is linear in
    return 1.0 / np.maximum(d2, 1.0), np.einsum("ij,ij->i", n, s_local), d2 < 1.0, s_world


def unit_rows(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-300)


def cone(e: Ellipsoid, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(solid angle Omega (n,), unit axis toward the ellipsoid (n, 3), inside (n,)) of the tangent cones
    from world points (n, 3) to ellipsoid `e`; inside points get Omega = 4 pi."""
    rel = np.asarray(points, np.float64) - e.centre
    scale = max(float(e.radii.max()), 1e-300)  # work in units of the largest radius: no overflow at 1e4
    rel_s = rel / scale
    b = (e.rotation * (e.radii / scale) ** 2) @ e.rotation.T
    dual = rel_s[:, :, None] * rel_s[:, None, :] - b
    lam, vec = np.linalg.eigh(dual)
    top = lam[:, 2]
    # On the surface the top eigenvalue is 0 (the cone opens to a half-space, Omega = 2 pi): only a clearly
    # negative one (beyond rounding of |e|^2) means inside.
    tol = 1e-12 * (1.0 + np.einsum("ij,ij->i", rel_s, rel_s))
    inside = top < -tol
    safe = np.where(inside, 1.0, np.maximum(top, tol))
    t_wide = np.clip(-lam[:, 0] / safe, 0.0, None)
    t_narrow = np.clip(-lam[:, 1] / safe, 0.0, None)
    axis = vec[:, :, 2]
    axis = axis * np.where(np.einsum("ij,ij->i", axis, rel) > 0, -1.0, 1.0)[:, None]
    omega = np.where(inside, 4.0 * math.pi, _cone_solid_angle(t_wide, t_narrow))
    return omega, axis, inside


def _cone_solid_angle(t_wide: np.ndarray, t_narrow: np.ndarray) -> np.ndarray:
    """Solid angle of elliptic cones with tan^2 of their half-angles t_wide >= t_narrow >= 0:
    4 * integral over a quarter of (1 - cos theta(phi)) dphi, tan^2 theta(phi) = tw tn / (tn cos^2 + tw sin^2).
    phi = atan(rho tan psi) with rho = sqrt(tn (1 + tw) / (tw (1 + tn))): for a narrow cone (1 - cos theta
    ~ tan^2 / 2) the integrand is then constant in psi; for a wide one rho -> 1 (phi itself), where the
    integrand is smooth in phi."""
    tw, tn = t_wide[:, None], t_narrow[:, None]
    rho = np.sqrt(np.where(tw > 0, tn * (1.0 + tw) / np.where(tw > 0, tw * (1.0 + tn), 1.0), 1.0))
    c2, s2 = np.cos(_PSI) ** 2, np.sin(_PSI) ** 2
    jac = rho / (c2 + rho ** 2 * s2)
    # cos^2 phi and sin^2 phi of phi = atan(rho tan psi)
    den = c2 + rho ** 2 * s2
    cphi2, sphi2 = c2 / den, rho ** 2 * s2 / den
    tan2 = tw * tn / np.maximum(tn * cphi2 + tw * sphi2, 1e-300)
    one_minus_cos = tan2 / (1.0 + tan2 + np.sqrt(1.0 + tan2))  # 1 - 1/sqrt(1 + t), without cancellation
    return 4.0 * (one_minus_cos * jac) @ _PSI_W


def _mapped(e: Ellipsoid, points: np.ndarray, normals: np.ndarray, mapping: str):
    """(x, cos theta, inside, world direction s) of receivers for one ellipsoid under a mapping."""
    if mapping == "unit_sphere":
        return _unit_sphere(e, points, normals)
    if mapping != "cone":
        raise ValueError(f"mapping must be one of {MAPPINGS}, got {mapping!r}")
    omega, axis, inside = cone(e, points)
    cos_a = np.clip(1.0 - omega / (2.0 * math.pi), -1.0, 1.0)
    return np.clip(1.0 - cos_a ** 2, 0.0, 1.0), np.einsum("ij,ij->i", normals, axis), inside, axis


def occlusion(e: Ellipsoid, tab: np.ndarray, points: np.ndarray, normals: np.ndarray,
              mapping: str = "cone") -> np.ndarray:
    """O (n,) in [0, 1] of receivers (world points, unit normals (n, 3)) by one ellipsoid. A receiver with
    a NaN or infinite point or normal is not occluded (O = 0), so no NaN reaches a frame."""
    points, normals = np.asarray(points, np.float64), np.asarray(normals, np.float64)
    ok = np.isfinite(points).all(axis=1) & np.isfinite(normals).all(axis=1)
    out = np.zeros(len(points))
    x, cos_t, inside, _ = _mapped(e, points[ok], normals[ok], mapping)
    out[ok] = np.where(inside, 1.0, table_mod.occlusion(tab, x, cos_t))
    return out


def ao(ellipsoids: list[Ellipsoid], tab: np.ndarray, points: np.ndarray, normals: np.ndarray,
       mapping: str = "cone", skip: np.ndarray | None = None) -> np.ndarray:
    """AO (n,) = prod over ellipsoids of (1 - O_i). skip (n, len(ellipsoids)) bool: ellipsoids left out per
    receiver (self occlusion: its own part, and any ellipsoid it lies inside, see `self_ao`)."""
    out = np.ones(len(points))
    for k, e in enumerate(ellipsoids):
        o = occlusion(e, tab, points, normals, mapping)
        out *= 1.0 - (np.where(skip[:, k], 0.0, o) if skip is not None else o)
    return out


def self_ao(ellipsoids: list[Ellipsoid], tab: np.ndarray, points: np.ndarray, normals: np.ndarray,
            joints: np.ndarray, mapping: str = "cone") -> np.ndarray:
    """AO of a character's own surface (vertices with their dominant joints (n,)) by its other ellipsoids.
    A receiver's own part's ellipsoid is left out, and so is any it lies inside: around a joint the parts'
    ellipsoids overlap, and a vertex there is not buried in its neighbour."""
    skip = np.stack([(joints == e.joint) | e.inside(points) for e in ellipsoids], axis=1) if ellipsoids else None
    return ao(ellipsoids, tab, points, normals, mapping, skip)


def field_values(e: Ellipsoid, tab: np.ndarray, points: np.ndarray, mapping: str = "cone") -> np.ndarray:
    """The ellipsoid's occlusion at world points in the AO-field encoding (n, 4) (`bake.fields`):
    A = (-(sqrt(3)/2) b s, 1 - a), so that fields.evaluate(A, n) = 1 - clamp(a + b n.s) and characters
    compose with fields by the same blend. Inside points read A = (0, 0, 0, 0), NaN or infinite ones the
    identity. With "unit_sphere", s is
    the world direction that cos theta is proportional to (exact for spheres)."""
    points = np.asarray(points, np.float64)
    ok = np.isfinite(points).all(axis=1)
    out = np.tile([0.0, 0.0, 0.0, 1.0], (len(points), 1))  # NaN or infinite points: nothing occludes
    x, _, inside, s = _mapped(e, points[ok], np.tile([0.0, 0.0, 1.0], (int(ok.sum()), 1)), mapping)
    a, b = table_mod.lookup(tab, x)
    vals = np.concatenate([-(SQRT3 / 2.0) * b[:, None] * s, (1.0 - a)[:, None]], axis=1)
    vals[inside] = 0.0
    out[ok] = vals
    return out
