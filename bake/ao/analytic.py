"""Exact form factors (docs/references.md, "Analytic AO references"): the ground truth bake stages are tested against.

F = cosine-weighted occlusion / pi, so a receiver's unbounded binary AO from that occluder alone is 1 - F.
All functions are vectorised over numpy arrays and work in any consistent length unit.
"""
from __future__ import annotations

import numpy as np


def sphere(d: np.ndarray, r: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Form factor of a sphere of radius r whose centre is at distance d (> r) from the receiver.

    theta: angle (radians) between the receiver normal and the direction to the centre.
    Above the horizon (cos^2 theta > sin^2 s, sin s = r/d): F = sin^2 s * cos theta (Quilez).
    Crossing it: Snyder 1996 / Lagarde & de Rousiers 2014 ("Moving Frostbite to PBR", 4.7.2).
    """
    d, r, theta = np.broadcast_arrays(np.asarray(d, float), np.asarray(r, float), np.asarray(theta, float))
    s2 = np.clip((r / d) ** 2, 0.0, 1.0)
    c, s = np.cos(theta), np.sin(theta)
    above = c * c > s2
    out = np.where(above, s2 * np.maximum(c, 0.0), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.sqrt(np.maximum(1.0 / s2 - 1.0, 0.0))
        y = np.clip(-x * c / np.where(s == 0, 1.0, s), -1.0, 1.0)
        sq = np.sqrt(1.0 - y * y)
        cross = ((c * np.arccos(y) - x * s * sq) * s2 + np.arctan2(s * sq, x)) / np.pi
    return np.where(above, out, np.maximum(np.nan_to_num(cross), 0.0))


def parallel_corner(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Parallel rectangle a x b at height c, the receiver's normal through one corner (Howell B-3).

    Odd in a and in b, so signed extents give the inclusion-exclusion sums of `parallel_rectangle`.
    """
    A, B = np.asarray(a, float) / c, np.asarray(b, float) / c
    sa, sb = np.sqrt(1.0 + A * A), np.sqrt(1.0 + B * B)
    return (A / sa * np.arctan(B / sa) + B / sb * np.arctan(A / sb)) / (2.0 * np.pi)


def parallel_rectangle(x: np.ndarray, y: np.ndarray, x0: float, x1: float, y0: float, y1: float,
                       c: float) -> np.ndarray:
    """Form factor at receivers (x, y) (normal +z) of the rectangle [x0, x1] x [y0, y1] at height c above them.

    The sum of four signed corner rectangles (a table top over the floor).
    """
    g = parallel_corner
    return g(x1 - x, y1 - y, c) - g(x0 - x, y1 - y, c) - g(x1 - x, y0 - y, c) + g(x0 - x, y0 - y, c)


def perpendicular_corner(w: np.ndarray, h: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Wall rectangle in the plane y = dist spanning x in [0, w], z in [0, h]; receiver at 0 with normal +z
    (Howell B-4). Odd in w, so walls not starting at the receiver are differences."""
    X, Y = np.asarray(w, float) / dist, np.asarray(h, float) / dist
    sy = np.sqrt(1.0 + Y * Y)
    return (np.arctan(X) - np.arctan(X / sy) / sy) / (2.0 * np.pi)


def perpendicular_rectangle(x: np.ndarray, y: np.ndarray, x0: float, x1: float, wall_y: float,
                            h: float) -> np.ndarray:
    """Form factor at floor receivers (x, y), y < wall_y, normal +z, of the wall x in [x0, x1], z in [0, h]
    standing in the plane y = wall_y."""
    dist = wall_y - np.asarray(y, float)
    return perpendicular_corner(x1 - x, h, dist) - perpendicular_corner(x0 - x, h, dist)
