"""planner.geometry (batched segment/capsule distances) against coal and brute force."""

from __future__ import annotations

import coal
import numpy as np
import pytest

from planner.geometry import capsule_capsule, closest_point_segment, closest_points_segments

REQ = coal.DistanceRequest()


def _capsule(p: np.ndarray, q: np.ndarray, radius: float):
    """coal shape + placement of the capsule swept by ``radius`` around segment p-q."""
    axis = q - p
    length = float(np.linalg.norm(axis))
    if length == 0.0:
        return coal.Sphere(float(radius)), coal.Transform3s(np.eye(3), p.astype(float))
    z = axis / length
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    rot = np.column_stack([x, np.cross(z, x), z])
    return coal.Capsule(float(radius), length), coal.Transform3s(rot, ((p + q) / 2).astype(float))


def coal_distance(p1, q1, r1, p2, q2, r2):
    """Signed distance, nearest points (on the surfaces) and normal (1 -> 2) from coal."""
    g1, t1 = _capsule(p1, q1, r1)
    g2, t2 = _capsule(p2, q2, r2)
    res = coal.DistanceResult()
    d = coal.distance(g1, t1, g2, t2, REQ, res)
    return (d, np.array(res.getNearestPoint1()), np.array(res.getNearestPoint2()),
            np.array(res.normal))


def brute_force_segment_distance(p1, q1, p2, q2, n: int = 20001) -> float:
    """Dense samples on segment 1, each projected exactly (clamped) onto segment 2: an upper
    bound on the true distance that is at most |q1 - p1| / (2 (n - 1)) too large."""
    a = p1 + np.outer(np.linspace(0.0, 1.0, n), q1 - p1)
    d2 = q2 - p2
    t = np.clip((a - p2) @ d2 / max(d2 @ d2, 1e-300), 0.0, 1.0)
    b = p2 + np.outer(t, d2)
    return float(np.min(np.linalg.norm(a - b, axis=-1)))


def _check_on_segment(c, p, q, tol=1e-12):
    """c lies on [p, q]: c = p + s (q - p) with s in [0, 1]."""
    d = q - p
    L2 = d @ d
    if L2 == 0:
        np.testing.assert_allclose(c, p, atol=tol)
        return 0.0
    s = (c - p) @ d / L2
    assert -tol <= s <= 1 + tol
    np.testing.assert_allclose(c, p + s * d, atol=1e-10)
    return s


def _check_optimality(c1, c2, p1, q1, p2, q2):
    """KKT conditions of min |c1 - c2| over the two segments (independent of the algorithm)."""
    diff = c1 - c2
    for c, p, q, sign in ((c1, p1, q1, 1.0), (c2, p2, q2, -1.0)):
        d = q - p
        if d @ d == 0:
            continue
        s = _check_on_segment(c, p, q)
        g = sign * diff @ d  # derivative of 1/2 |c1 - c2|^2 along the segment parameter
        if 1e-9 < s < 1 - 1e-9:
            assert abs(g) < 1e-9 * max(1.0, np.linalg.norm(diff))
        elif s <= 1e-9:
            assert g >= -1e-9
        else:
            assert g <= 1e-9


def _random_pair(rng, scale=0.5):
    p1, q1, p2, q2 = rng.normal(scale=scale, size=(4, 3))
    r1, r2 = rng.uniform(0.01, 0.25, 2)
    return p1, q1, r1, p2, q2, r2


def test_random_pairs_match_coal(rng):
    separated = overlapping = 0
    for _ in range(600):
        p1, q1, r1, p2, q2, r2 = _random_pair(rng)
        d, c1, c2, n = capsule_capsule(p1, q1, r1, p2, q2, r2)
        dc, w1, w2, nc = coal_distance(p1, q1, r1, p2, q2, r2)
        assert abs(d - dc) < 1e-9
        np.testing.assert_allclose(np.linalg.norm(n), 1.0, atol=1e-12)
        _check_optimality(c1, c2, p1, q1, p2, q2)
        if dc > 1e-6:
            separated += 1
            # Witness points on the surfaces and the normal agree with coal's.
            np.testing.assert_allclose(c1 + r1 * n, w1, atol=1e-8)
            np.testing.assert_allclose(c2 - r2 * n, w2, atol=1e-8)
            np.testing.assert_allclose(n, nc, atol=1e-8)
            np.testing.assert_allclose(n, (c2 - c1) / np.linalg.norm(c2 - c1), atol=1e-12)
        elif dc < -1e-6:
            overlapping += 1
            assert d < 0
    assert separated > 100 and overlapping > 100


def test_separated_and_overlapping_near_contact(rng):
    # Pairs placed at a chosen gap: sign must be right on both sides of contact.
    for _ in range(300):
        p1, q1, r1, p2, q2, r2 = _random_pair(rng)
        c1, c2 = closest_points_segments(p1, q1, p2, q2)
        gap = np.linalg.norm(c2 - c1)
        if gap < 1e-6:
            continue
        # scale the radii so that the capsules are +-1 mm from touching
        target = rng.choice([-1e-3, 1e-3])
        k = (gap - target) / (r1 + r2)
        d, *_ = capsule_capsule(p1, q1, r1 * k, p2, q2, r2 * k)
        dc, *_ = coal_distance(p1, q1, r1 * k, p2, q2, r2 * k)
        assert d == pytest.approx(target, abs=1e-9)
        assert np.sign(d) == np.sign(dc)
        assert abs(d - dc) < 1e-9


@pytest.mark.parametrize("flip", [1.0, -1.0])
def test_parallel_segments(rng, flip):
    for _ in range(100):
        p1 = rng.normal(size=3)
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        L1, L2 = rng.uniform(0.05, 0.6, 2)
        q1 = p1 + L1 * u
        offset = rng.normal(size=3)
        offset -= (offset @ u) * u  # perpendicular offset
        offset *= rng.uniform(0.0, 0.5) / np.linalg.norm(offset)
        along = rng.uniform(-0.8, 0.8)  # overlapping along the axis or not
        p2 = p1 + offset + along * u
        q2 = p2 + flip * L2 * u
        r1, r2 = rng.uniform(0.01, 0.2, 2)
        d, c1, c2, n = capsule_capsule(p1, q1, r1, p2, q2, r2)
        dc, *_ = coal_distance(p1, q1, r1, p2, q2, r2)
        assert abs(d - dc) < 1e-9
        _check_optimality(c1, c2, p1, q1, p2, q2)
        brute = brute_force_segment_distance(p1, q1, p2, q2)
        assert np.linalg.norm(c2 - c1) <= brute + 1e-12
        assert np.linalg.norm(c2 - c1) == pytest.approx(brute, abs=1e-4)
        np.testing.assert_allclose(np.linalg.norm(n), 1.0, atol=1e-12)


def test_collinear_segments(rng):
    u = np.array([0.3, -0.4, 0.5]) / np.linalg.norm([0.3, -0.4, 0.5])
    p1, q1 = np.zeros(3), u
    for start, end, expected in ((1.5, 2.0, 0.5), (0.2, 0.7, 0.0), (-1.0, -0.25, 0.25), (2.0, 1.2, 0.2)):
        c1, c2 = closest_points_segments(p1, q1, start * u, end * u)
        assert np.linalg.norm(c2 - c1) == pytest.approx(expected, abs=1e-12)
        d, *_ = capsule_capsule(p1, q1, 0.1, start * u, end * u, 0.05)
        dc, *_ = coal_distance(p1, q1, 0.1, start * u, end * u, 0.05)
        assert d == pytest.approx(expected - 0.15, abs=1e-12)
        assert abs(d - dc) < 1e-9


def test_intersecting_segments(rng):
    for _ in range(100):
        x = rng.normal(size=3)
        u, v = rng.normal(size=(2, 3))
        s, t = rng.uniform(0.1, 0.9, 2)
        L1, L2 = rng.uniform(0.1, 0.8, 2)
        p1 = x - s * L1 * u / np.linalg.norm(u)
        q1 = p1 + L1 * u / np.linalg.norm(u)
        p2 = x - t * L2 * v / np.linalg.norm(v)
        q2 = p2 + L2 * v / np.linalg.norm(v)
        r1, r2 = rng.uniform(0.01, 0.2, 2)
        d, c1, c2, n = capsule_capsule(p1, q1, r1, p2, q2, r2)
        dc, *_ = coal_distance(p1, q1, r1, p2, q2, r2)
        np.testing.assert_allclose(c1, x, atol=1e-9)
        np.testing.assert_allclose(c2, x, atol=1e-9)
        assert d == pytest.approx(-(r1 + r2), abs=1e-9)
        assert dc < 0 and abs(d - dc) < 1e-8
        # The normal falls back to the common perpendicular: unit and orthogonal to both axes.
        assert np.linalg.norm(n) == pytest.approx(1.0, abs=1e-12)
        assert abs(n @ (q1 - p1)) < 1e-9 and abs(n @ (q2 - p2)) < 1e-9


@pytest.mark.parametrize("which", ["second", "first", "both"])
def test_point_segments_are_spheres(rng, which):
    separated = 0
    for _ in range(300):
        p1, q1, r1, p2, q2, r2 = _random_pair(rng)
        if which in ("second", "both"):
            q2 = p2.copy()
        if which in ("first", "both"):
            q1 = p1.copy()
        d, c1, c2, n = capsule_capsule(p1, q1, r1, p2, q2, r2)
        dc, w1, w2, nc = coal_distance(p1, q1, r1, p2, q2, r2)
        assert abs(d - dc) < 1e-9
        if which == "second":
            np.testing.assert_allclose(c2, p2, atol=0)
            np.testing.assert_allclose(c1, closest_point_segment(p1, q1, p2), atol=1e-12)
        if which == "first":
            np.testing.assert_allclose(c1, p1, atol=0)
            np.testing.assert_allclose(c2, closest_point_segment(p2, q2, p1), atol=1e-12)
        if which == "both":
            assert d == pytest.approx(np.linalg.norm(p2 - p1) - r1 - r2, abs=1e-12)
        _check_optimality(c1, c2, p1, q1, p2, q2)
        if dc > 1e-6:
            separated += 1
            np.testing.assert_allclose(n, nc, atol=1e-8)
            np.testing.assert_allclose(c1 + r1 * n, w1, atol=1e-8)
            np.testing.assert_allclose(c2 - r2 * n, w2, atol=1e-8)
    assert separated > 50


def test_closest_points_segments_against_brute_force(rng):
    for _ in range(200):
        p1, q1, p2, q2 = rng.normal(scale=0.5, size=(4, 3))
        c1, c2 = closest_points_segments(p1, q1, p2, q2)
        _check_optimality(c1, c2, p1, q1, p2, q2)
        ours = np.linalg.norm(c2 - c1)
        brute = brute_force_segment_distance(p1, q1, p2, q2)
        assert ours <= brute + 1e-12
        assert ours == pytest.approx(brute, abs=1e-4)
        # coal with (almost) zero radii is the segment distance itself
        dc, *_ = coal_distance(p1, q1, 1e-3, p2, q2, 1e-3)
        assert ours == pytest.approx(dc + 2e-3, abs=1e-9)


def test_batched_equals_one_at_a_time(rng):
    # Broadcasting as the collision code uses it: (M, K, 3) against (K, 3) and radii (K,).
    p1, q1 = rng.normal(size=(2, 4, 5, 3))
    p2, q2 = rng.normal(size=(2, 5, 3))
    q2[1] = p2[1]  # one sphere
    q1[2, 3] = p1[2, 3]  # one degenerate first segment
    r1, r2 = rng.uniform(0.01, 0.2, (2, 5))
    d, c1, c2, n = capsule_capsule(p1, q1, r1, p2, q2, r2)
    assert d.shape == (4, 5) and c1.shape == c2.shape == n.shape == (4, 5, 3)
    for m in range(4):
        for k in range(5):
            ds, c1s, c2s, ns = capsule_capsule(p1[m, k], q1[m, k], r1[k], p2[k], q2[k], r2[k])
            assert d[m, k] == pytest.approx(ds, abs=1e-15)
            np.testing.assert_allclose(c1[m, k], c1s, atol=1e-15)
            np.testing.assert_allclose(c2[m, k], c2s, atol=1e-15)
            np.testing.assert_allclose(n[m, k], ns, atol=1e-15)


@pytest.mark.parametrize("angle", [1e-9, 1e-7, 1e-5, 1e-3])
def test_nearly_parallel_segments(rng, angle):
    # Where a e - b^2 is tiny but not zero, the clamped solution must still be the minimum.
    # Below an angle of ~1e-6 rad the code treats the pair as parallel (denominator threshold
    # 1e-12 a e) and may pick a witness pair up to |L| * angle <= 1e-6 m from optimal.
    tol = 1e-6 if angle < 1e-6 else 1e-9
    for _ in range(100):
        p1 = rng.normal(size=3)
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        w = rng.normal(size=3)
        w -= (w @ u) * u
        w /= np.linalg.norm(w)
        v = np.cos(angle) * u + np.sin(angle) * w
        L1, L2 = rng.uniform(0.05, 0.6, 2)
        q1 = p1 + L1 * u
        p2 = p1 + rng.uniform(-0.5, 0.5) * u + rng.normal(scale=0.2, size=3)
        q2 = p2 + rng.choice([-1.0, 1.0]) * L2 * v
        c1, c2 = closest_points_segments(p1, q1, p2, q2)
        _check_on_segment(c1, p1, q1)
        _check_on_segment(c2, p2, q2)
        brute = brute_force_segment_distance(p1, q1, p2, q2)
        ours = np.linalg.norm(c2 - c1)
        assert ours <= brute + tol
        assert ours == pytest.approx(brute, abs=1e-4)
        d, *_ = capsule_capsule(p1, q1, 0.05, p2, q2, 0.07)
        dc, *_ = coal_distance(p1, q1, 0.05, p2, q2, 0.07)
        assert abs(d - dc) < tol


def test_very_short_segments_behave_like_spheres(rng):
    for _ in range(200):
        p1, q1, r1, p2, q2, r2 = _random_pair(rng)
        q2 = p2 + rng.normal(size=3) * 1e-9
        d, c1, c2, n = capsule_capsule(p1, q1, r1, p2, q2, r2)
        dc, *_ = coal_distance(p1, q1, r1, p2, p2.copy(), r2)
        assert abs(d - dc) < 1e-8
        assert np.all(np.isfinite(n)) and np.linalg.norm(n) == pytest.approx(1.0)
