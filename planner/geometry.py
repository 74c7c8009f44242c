"""Batched closest-point queries between segments (capsule axes), points and the floor.

Capsule-capsule distance = segment-segment distance minus both radii (Ericson, Real-Time
Collision Detection, 5.1.9), vectorized over any number of pairs: from Python, one coal call
costs ~1.4 us while this costs ~0.2 us per pair. tests/test_geometry.py checks it against coal.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("...i,...i->...", a, b)


def closest_points_segments(p1: np.ndarray, q1: np.ndarray, p2: np.ndarray, q2: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray]:
    """Closest points c1 on [p1, q1] and c2 on [p2, q2]; all arrays (..., 3)."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e = _dot(d1, d1), _dot(d2, d2)
    b, c, f = _dot(d1, d2), _dot(d1, r), _dot(d2, r)
    a_safe, e_safe = np.maximum(a, _EPS), np.maximum(e, _EPS)
    denom = a * e - b * b
    s = np.where(denom > _EPS * np.maximum(a * e, _EPS),
                 np.clip((b * f - c * e) / np.where(denom > 0, denom, 1.0), 0.0, 1.0), 0.0)
    t = (b * s + f) / e_safe
    below, above = t < 0.0, t > 1.0
    s = np.where(below, np.clip(-c / a_safe, 0.0, 1.0), s)
    s = np.where(above, np.clip((b - c) / a_safe, 0.0, 1.0), s)
    t = np.clip(t, 0.0, 1.0)
    # Second segment degenerate (a point, e.g. a sphere's centre): project onto the first.
    point2 = e <= _EPS
    s = np.where(point2, np.clip(-c / a_safe, 0.0, 1.0), s)
    t = np.where(point2, 0.0, t)
    return p1 + d1 * s[..., None], p2 + d2 * t[..., None]


def closest_point_segment(p: np.ndarray, q: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Closest point to ``x`` on [p, q]; arrays (..., 3)."""
    d = q - p
    s = np.clip(_dot(x - p, d) / np.maximum(_dot(d, d), _EPS), 0.0, 1.0)
    return p + d * s[..., None]


def separation(ca: np.ndarray, cb: np.ndarray, fallback: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """Distance |cb - ca| and unit normal from a to b (``fallback`` where they coincide)."""
    diff = cb - ca
    dist = np.sqrt(_dot(diff, diff))
    ok = dist > 1e-9
    normal = diff / np.where(ok, dist, 1.0)[..., None]
    if fallback is None:
        fallback = np.broadcast_to(np.array([0.0, 0.0, 1.0]), normal.shape)
    normal = np.where(ok[..., None], normal, fallback)
    return dist, normal


def capsule_capsule(p1: np.ndarray, q1: np.ndarray, r1: np.ndarray, p2: np.ndarray,
                    q2: np.ndarray, r2: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Signed distance, witness points on both axes and the normal from capsule 1 to 2."""
    c1, c2 = closest_points_segments(p1, q1, p2, q2)
    # Where the axes intersect, separate along the common perpendicular.
    perp = np.cross(q1 - p1, q2 - p2)
    norm = np.linalg.norm(perp, axis=-1, keepdims=True)
    perp = np.where(norm > 1e-9, perp / np.maximum(norm, 1e-12), np.array([0.0, 0.0, 1.0]))
    dist, normal = separation(c1, c2, perp)
    return dist - r1 - r2, c1, c2, normal
