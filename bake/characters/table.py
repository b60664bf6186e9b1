"""The unit sphere's occlusion as a 1D table of two zonal-harmonic terms (Hill 2010: "second order zonal
harmonics, 1D texture, unit sphere on Z").

Texel i of N holds, at x = sin^2(alpha) = 1/d^2 = i / (N - 1) (d: distance from the centre in radii),
a(x) in R and b(x) in G, so that a receiver with unit normal n, s the unit direction to the centre, is
occluded by O ~ clamp(a + b n.s, 0, 1). Two variants:
- "zh": the 2-band zonal-harmonics projection of the cap (docs/references.md, "Zonal harmonics and the field encoding"):
  a = (1 - cos alpha) / 2, b = sin^2(alpha) / 2;
- "fit": (a, b) fitted per x by least squares to the exact form factor F(theta) (docs/references.md, "Analytic AO references", the sphere:
  above the horizon and crossing it) over normals uniform on the sphere (weight sin theta), with the clamp
  in the model (scipy.optimize.least_squares from the "zh" start).
Both are exact at the ends: x = 0 (infinitely far) gives 0, 0; x = 1 (touching) gives F = (1 + cos theta)/2.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..ao import analytic
from ..files import memo_array, sha256_bytes

VARIANTS = ("zh", "fit")
#: Normals (angles theta to the centre direction) the fit and the error figures integrate over.
THETAS = 181


def texel_x(n: int) -> np.ndarray:
    """x = sin^2(alpha) of each of n texels: i / (n - 1)."""
    return np.arange(n) / (n - 1)


def zh(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 2-band ZH terms (a, b) of a unit sphere at x = 1/d^2."""
    x = np.asarray(x, np.float64)
    return (1.0 - np.sqrt(np.clip(1.0 - x, 0.0, 1.0))) / 2.0, x / 2.0


def exact(x: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """The exact form factor of a unit sphere at x = 1/d^2 (x = 0: 0), normal at angle theta to it; at x = 1
    (touching, where `analytic.sphere`'s d > r does not hold) its limit (1 + cos theta) / 2."""
    x, theta = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(theta, np.float64))
    out = np.zeros(x.shape)
    far = (x > 0) & (x < 1)
    out[far] = analytic.sphere(1.0 / np.sqrt(x[far]), 1.0, theta[far])
    touching = x >= 1
    out[touching] = (1.0 + np.cos(theta[touching])) / 2.0
    return out


def fit(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(a, b) per x minimising the sin-weighted squared error of clamp(a + b cos theta, 0, 1) against the
    exact form factor over theta in [0, pi]."""
    from scipy import optimize  # 0.3 s to import: only a table fit pays it

    theta = np.linspace(0.0, np.pi, THETAS)
    w = np.sqrt(np.sin(theta) + 1e-3)  # uniform normals; a little weight at the poles keeps them defined
    a0, b0 = zh(x)
    a, b = a0.copy(), b0.copy()
    for i, xi in enumerate(x):
        if xi == 0:
            continue
        target = exact(np.full_like(theta, xi), theta)

        def residual(p, target=target):
            return w * (np.clip(p[0] + p[1] * np.cos(theta), 0.0, 1.0) - target)

        a[i], b[i] = optimize.least_squares(residual, [a0[i], b0[i]], method="lm", xtol=1e-14, ftol=1e-14).x
    return a, b


def build(n: int, variant: str) -> np.ndarray:
    """The table (n, 2) float64: columns a and b at texel_x(n)."""
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    x = texel_x(n)
    if variant == "zh":
        return np.stack(zh(x), axis=1)
    # 255 least-squares fits take 1-2 s, on every bake with characters: memoized on disk, named by this
    # module's source and scipy's version (what the fit depends on).
    import scipy

    source = sha256_bytes(Path(__file__).read_bytes())[:16]
    return memo_array(("characters", f"fit-{source}-scipy-{scipy.__version__}", f"n{n}.npy"),
                      lambda: np.stack(fit(x), axis=1), (n, 2))


def lookup(table: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(a, b) at x in [0, 1] (clamped), linear between texels (what a GPU's linear filter does on texel
    centres (i + 0.5) / N). NaN reads x = 0 (nothing)."""
    n = len(table)
    g = np.clip(np.nan_to_num(np.asarray(x, np.float64), nan=0.0), 0.0, 1.0) * (n - 1)
    i = np.minimum(np.floor(g).astype(np.int64), n - 2)
    t = g - i
    lo, hi = table[i], table[i + 1]
    ab = lo + t[..., None] * (hi - lo)
    return ab[..., 0], ab[..., 1]


def occlusion(table: np.ndarray, x: np.ndarray, cos_theta: np.ndarray) -> np.ndarray:
    """O = clamp(a + b cos theta, 0, 1) from the table at x = 1/d^2."""
    a, b = lookup(table, x)
    return np.clip(a + b * cos_theta, 0.0, 1.0)


def errors(table: np.ndarray, d: np.ndarray | None = None, thetas: int = THETAS) -> dict:
    """Max and RMS (sin-weighted over normals) of the table's occlusion against the exact form factor over
    distances d (radii; default 400 log-spaced in [1.001, 100]) and angles theta in [0, pi]."""
    d = np.geomspace(1.001, 100.0, 400) if d is None else np.asarray(d, np.float64)
    theta = np.linspace(0.0, np.pi, thetas)
    D, T = np.meshgrid(d, theta, indexing="ij")
    err = occlusion(table, 1.0 / D ** 2, np.cos(T)) - exact(1.0 / D ** 2, T)
    w = np.broadcast_to(np.sin(theta) + 1e-3, err.shape)
    return {"max": float(np.abs(err).max()), "rms": float(np.sqrt(np.sum(w * err ** 2) / np.sum(w)))}
