"""Batched closest-point queries between segments (capsule axes), points and the floor.

Capsule-capsule distance = segment-segment distance minus both radii (Ericson, Real-Time
Collision Detection, 5.1.9), compiled with numba: the scalar functions are called from the
collision kernels and, through the batched numpy-facing wrappers, from everything else. From
Python one coal call costs ~1.4 us; this costs well under 0.1 us per pair inside a kernel.
tests/test_geometry.py checks it against coal.
"""

from __future__ import annotations

import numpy as np

from .compiled import kernel

_EPS = 1e-12


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("...i,...i->...", a, b)


@kernel(fastmath=True, inline="always")
def _segment_params(p1x, p1y, p1z, q1x, q1y, q1z, p2x, p2y, p2z, q2x, q2y, q2z
                    ) -> tuple[float, float]:
    """Parameters (s, t) in [0, 1] of the closest points p1 + s (q1 - p1) and p2 + t (q2 - p2).

    Scalars in, scalars out, inlined: numba reference-counts the 3-vector views the callers
    used to pass, which cost more than the arithmetic (the cell's pair kernel: 88 -> 64 us per
    call, ``tools/bench_kernels.py``)."""
    d1x, d1y, d1z = q1x - p1x, q1y - p1y, q1z - p1z
    d2x, d2y, d2z = q2x - p2x, q2y - p2y, q2z - p2z
    rx, ry, rz = p1x - p2x, p1y - p2y, p1z - p2z
    a = d1x * d1x + d1y * d1y + d1z * d1z
    e = d2x * d2x + d2y * d2y + d2z * d2z
    b = d1x * d2x + d1y * d2y + d1z * d2z
    c = d1x * rx + d1y * ry + d1z * rz
    f = d2x * rx + d2y * ry + d2z * rz
    a_safe, e_safe = max(a, _EPS), max(e, _EPS)
    denom = a * e - b * b
    s = min(max((b * f - c * e) / denom, 0.0), 1.0) if denom > _EPS * max(a * e, _EPS) else 0.0
    t = (b * s + f) / e_safe
    if t < 0.0:
        s, t = min(max(-c / a_safe, 0.0), 1.0), 0.0
    elif t > 1.0:
        s, t = min(max((b - c) / a_safe, 0.0), 1.0), 1.0
    if e <= _EPS:  # second segment degenerate (a point, e.g. a sphere's centre)
        s, t = min(max(-c / a_safe, 0.0), 1.0), 0.0
    return s, t


@kernel(fastmath=True, inline="always")
def segment_closest(p1, q1, i1: int, p2, q2, i2: int, c1, c2, out: int) -> None:
    """Closest points on segment [p1[i1], q1[i1]] and segment [p2[i2], q2[i2]] (rows of (X, 3)
    arrays) into rows ``out`` of c1 and c2."""
    s, t = _segment_params(p1[i1, 0], p1[i1, 1], p1[i1, 2], q1[i1, 0], q1[i1, 1], q1[i1, 2],
                           p2[i2, 0], p2[i2, 1], p2[i2, 2], q2[i2, 0], q2[i2, 1], q2[i2, 2])
    for i in range(3):
        c1[out, i] = p1[i1, i] + (q1[i1, i] - p1[i1, i]) * s
        c2[out, i] = p2[i2, i] + (q2[i2, i] - p2[i2, i]) * t


@kernel(fastmath=True, inline="always")
def capsule_distance(p1, q1, i1: int, r1: float, p2, q2, i2: int, r2: float, c1, c2, normal,
                     out: int) -> float:
    """Signed distance of the capsule with axis row i1 of (p1, q1) and radius r1 and the one
    with axis row i2 of (p2, q2) and radius r2; witness points on both axes into rows ``out``
    of c1, c2 and the unit normal from capsule 1 to capsule 2 into row ``out`` of ``normal``."""
    s, t = _segment_params(p1[i1, 0], p1[i1, 1], p1[i1, 2], q1[i1, 0], q1[i1, 1], q1[i1, 2],
                           p2[i2, 0], p2[i2, 1], p2[i2, 2], q2[i2, 0], q2[i2, 1], q2[i2, 2])
    ax = p1[i1, 0] + (q1[i1, 0] - p1[i1, 0]) * s
    ay = p1[i1, 1] + (q1[i1, 1] - p1[i1, 1]) * s
    az = p1[i1, 2] + (q1[i1, 2] - p1[i1, 2]) * s
    bx = p2[i2, 0] + (q2[i2, 0] - p2[i2, 0]) * t
    by = p2[i2, 1] + (q2[i2, 1] - p2[i2, 1]) * t
    bz = p2[i2, 2] + (q2[i2, 2] - p2[i2, 2]) * t
    c1[out, 0], c1[out, 1], c1[out, 2] = ax, ay, az
    c2[out, 0], c2[out, 1], c2[out, 2] = bx, by, bz
    nx, ny, nz = bx - ax, by - ay, bz - az
    dist = np.sqrt(nx * nx + ny * ny + nz * nz)
    if dist > 1e-9:
        norm = dist
    else:  # the axes intersect: separate along their common perpendicular
        ux, uy, uz = q1[i1, 0] - p1[i1, 0], q1[i1, 1] - p1[i1, 1], q1[i1, 2] - p1[i1, 2]
        vx, vy, vz = q2[i2, 0] - p2[i2, 0], q2[i2, 1] - p2[i2, 1], q2[i2, 2] - p2[i2, 2]
        nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
        norm = np.sqrt(nx * nx + ny * ny + nz * nz)
        if norm <= 1e-9:
            nx, ny, nz, norm = 0.0, 0.0, 1.0, 1.0
    normal[out, 0], normal[out, 1], normal[out, 2] = nx / norm, ny / norm, nz / norm
    return dist - r1 - r2


@kernel("(f8[:, ::1], f8[:, ::1], f8[::1]) * 2 + (f8[::1], f8[:, ::1], f8[:, ::1], f8[:, ::1])")
def _capsule_capsule_batch(p1, q1, r1, p2, q2, r2, d, c1, c2, normal) -> None:
    for k in range(d.shape[0]):
        d[k] = capsule_distance(p1, q1, k, r1[k], p2, q2, k, r2[k], c1, c2, normal, k)


@kernel("(f8[:, ::1],) * 6")
def _closest_batch(p1, q1, p2, q2, c1, c2) -> None:
    for k in range(c1.shape[0]):
        segment_closest(p1, q1, k, p2, q2, k, c1, c2, k)


def _kernel_input(a, shape: tuple) -> np.ndarray:
    """``a`` broadcast to ``shape`` as the kernels' signatures have it: C order, float64 and
    writable (``broadcast_to`` gives a read-only view, which numba would compile again for)."""
    return np.require(np.broadcast_to(a, shape), dtype=float, requirements=("C", "W"))


def _flat_points(shape: tuple, *arrays: np.ndarray) -> list[np.ndarray]:
    return [_kernel_input(a, shape + (3,)).reshape(-1, 3) for a in arrays]


def closest_points_segments(p1: np.ndarray, q1: np.ndarray, p2: np.ndarray, q2: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray]:
    """Closest points c1 on [p1, q1] and c2 on [p2, q2]; all arrays (..., 3)."""
    shape = np.broadcast_shapes(p1.shape, q1.shape, p2.shape, q2.shape)[:-1]
    flat = _flat_points(shape, p1, q1, p2, q2)
    c1, c2 = np.empty_like(flat[0]), np.empty_like(flat[0])
    _closest_batch(*flat, c1, c2)
    return c1.reshape(shape + (3,)), c2.reshape(shape + (3,))


def closest_point_segment(p: np.ndarray, q: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Closest point to ``x`` on [p, q]; arrays (..., 3)."""
    d = q - p
    s = np.clip(_dot(x - p, d) / np.maximum(_dot(d, d), _EPS), 0.0, 1.0)
    return p + d * s[..., None]


def capsule_capsule(p1: np.ndarray, q1: np.ndarray, r1: np.ndarray, p2: np.ndarray,
                    q2: np.ndarray, r2: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Signed distance, witness points on both axes and the normal from capsule 1 to 2.

    Points (..., 3) and radii (...) broadcast against each other."""
    shape = np.broadcast_shapes(p1.shape[:-1], q1.shape[:-1], p2.shape[:-1], q2.shape[:-1],
                                np.shape(r1), np.shape(r2))
    a0, a1, b0, b1 = _flat_points(shape, p1, q1, p2, q2)
    ra, rb = _kernel_input(r1, shape).ravel(), _kernel_input(r2, shape).ravel()
    d = np.empty(len(ra))
    c1, c2, normal = np.empty_like(a0), np.empty_like(a0), np.empty_like(a0)
    _capsule_capsule_batch(a0, a1, ra, b0, b1, rb, d, c1, c2, normal)
    return (d.reshape(shape), c1.reshape(shape + (3,)), c2.reshape(shape + (3,)),
            normal.reshape(shape + (3,)))


@kernel("(f8[:, :, ::1],) * 3 + (f8[::1],) * 2 + (f8[:, ::1],) * 3 + (f8[::1],) * 2"
        " + (i8[::1], i8[::1], b1[::1], f8, f8, f8[:, ::1], i8[::1], i8[::1])"
        " + (f8[:, ::1],) * 3 + (i8[::1], f8[::1], i8[::1], i8[::1], i8[::1])")
def capsule_pairs(w0, w1, mid, bound, rad, s0, s1, smid, sbound, srad, ia, ib, skip,
                  exact_below: float, threshold: float, d, act_m, act_k, pa, pb, normal,
                  cap_link, link_radius, group_a, group_b, row_group) -> int:
    """Distances of a table of capsule pairs at M configurations, behind a two-level broad phase.

    w0, w1, mid (M, E, 3): axis ends and midpoints of the E moving capsules at every
    configuration; bound, rad (E,): bounding-sphere and capsule radii; s0, s1, smid, sbound,
    srad: the same for S static capsules (no configuration axis). Pair k is capsule ia[k]
    against capsule ib[k] (ib >= E: static capsule ib - E); skip[k] marks pairs that do not
    exist (distance +inf).

    Broad phase: capsules are grouped into links (``cap_link`` (E,): the link of each capsule,
    -1 for an empty slot; ``link_radius`` (L,): the radius around the mean of its capsules'
    midpoints that holds them all). Every pair belongs to link pair ``row_group[k]``, which is
    link ``group_a[g]`` against link ``group_b[g]`` (< 0: static capsule -1 - group_b[g]). Where
    two links' spheres are at least ``exact_below`` apart, every pair of theirs gets that gap
    (a lower bound); else where the two capsules' spheres are, their gap; else the exact
    distance. Entries closer than ``threshold`` are listed in act_m / act_k with witness points
    pa, pb and the normal from a to b. Outputs are preallocated (d: (M, K); the lists: M*K
    rows); returns the number of listed entries.
    """
    M, E, K = w0.shape[0], w0.shape[1], ia.shape[0]
    L, G = link_radius.shape[0], group_a.shape[0]
    centre = np.zeros((L, 3))
    count = np.zeros(L)
    for e in range(E):
        if cap_link[e] >= 0:
            count[cap_link[e]] += 1.0
    group_gap = np.empty(G)
    f0, f1 = w0.reshape(M * E, 3), w1.reshape(M * E, 3)  # capsule rows for capsule_distance
    n = 0
    for m in range(M):
        centre[:] = 0.0
        for e in range(E):
            link = cap_link[e]
            if link >= 0:
                centre[link, 0] += mid[m, e, 0]
                centre[link, 1] += mid[m, e, 1]
                centre[link, 2] += mid[m, e, 2]
        for link in range(L):
            if count[link] > 0:
                centre[link, 0] /= count[link]
                centre[link, 1] /= count[link]
                centre[link, 2] /= count[link]
        for g in range(G):
            a, b = group_a[g], group_b[g]
            if b >= 0:
                dx, dy, dz = centre[a, 0] - centre[b, 0], centre[a, 1] - centre[b, 1], centre[a, 2] - centre[b, 2]
                group_gap[g] = np.sqrt(dx * dx + dy * dy + dz * dz) - link_radius[a] - link_radius[b]
            else:
                j = -1 - b
                dx, dy, dz = centre[a, 0] - smid[j, 0], centre[a, 1] - smid[j, 1], centre[a, 2] - smid[j, 2]
                group_gap[g] = np.sqrt(dx * dx + dy * dy + dz * dz) - link_radius[a] - sbound[j]
        for k in range(K):
            if skip[k]:
                d[m, k] = np.inf
                continue
            coarse = group_gap[row_group[k]]
            if coarse >= exact_below:
                d[m, k] = coarse
                continue
            a, b = ia[k], ib[k]
            # Broad phase on scalars (no array views: they cost more than the test itself).
            if b < E:
                dx, dy, dz = mid[m, a, 0] - mid[m, b, 0], mid[m, a, 1] - mid[m, b, 1], mid[m, a, 2] - mid[m, b, 2]
                gap = np.sqrt(dx * dx + dy * dy + dz * dz) - bound[a] - bound[b]
            else:
                j = b - E
                dx, dy, dz = mid[m, a, 0] - smid[j, 0], mid[m, a, 1] - smid[j, 1], mid[m, a, 2] - smid[j, 2]
                gap = np.sqrt(dx * dx + dy * dy + dz * dz) - bound[a] - sbound[j]
            if gap >= exact_below:
                d[m, k] = gap
                continue
            if b < E:
                dist = capsule_distance(f0, f1, m * E + a, rad[a], f0, f1, m * E + b, rad[b],
                                        pa, pb, normal, n)
            else:
                dist = capsule_distance(f0, f1, m * E + a, rad[a], s0, s1, j, srad[j],
                                        pa, pb, normal, n)
            d[m, k] = dist
            if dist < threshold:
                act_m[n], act_k[n] = m, k
                n += 1
    return n


@kernel("(f8[:, :, :, ::1], f8[:, :, :, ::1], i8[::1], f8[:, ::1], f8[:, ::1], i8, f8, f8[:, :, :, ::1],"
        " i8[:, ::1], f8[:, ::1])")
def floor_and_static(w0: np.ndarray, w1: np.ndarray, moving: np.ndarray, radius_or_inf: np.ndarray,
                     d: np.ndarray, first: int, threshold: float, d_all: np.ndarray, active: np.ndarray,
                     low: np.ndarray) -> int:
    """The first columns of the environment distances (``CellCollision``), in one pass over
    configurations m, arms n and moving capsules c: d_all[m, n, c, 0] = the floor distance of
    capsule ``moving[c]`` (its lower axis end's height minus its radius; ``radius_or_inf`` is
    -inf where an arm does not fill the slot: +inf), d_all[m, n, c, 1:1 + S] = d_static[m, n,
    c] (the columns of the pair distances ``d`` (M, K) from ``first`` on, arm-, capsule-,
    static-major); the floor entries closer than ``threshold`` as (m, n, c) rows of ``active``,
    with their lower axis ends in ``low``. Returns how many. (No fastmath: the infinities are
    meant.)"""
    M, N, Cm = d_all.shape[0], d_all.shape[1], d_all.shape[2]
    S = (d.shape[1] - first) // (N * Cm)
    e = 0
    for i in range(M):
        for a in range(N):
            for c in range(Cm):
                k = moving[c]
                z0, z1 = w0[i, a, k, 2], w1[i, a, k, 2]
                floor = min(z0, z1) - radius_or_inf[a, c]
                d_all[i, a, c, 0] = floor
                row = first + (a * Cm + c) * S
                for s in range(S):
                    d_all[i, a, c, 1 + s] = d[i, row + s]
                if floor < threshold:
                    active[e, 0], active[e, 1], active[e, 2] = i, a, c
                    for x in range(3):
                        low[e, x] = w0[i, a, k, x] if z0 <= z1 else w1[i, a, k, x]
                    e += 1
    return e
