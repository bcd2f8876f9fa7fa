"""Segment and capsule distances against brute-force sampling, incl. parallel and degenerate cases."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cellctl.safety.geometry import capsule_pairs, closest_points_segments

N_SAMPLES = 2001


def point_segment(points: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """Exact distance of each point to the segment q0→q1 (projection, clamped)."""
    d = q1 - q0
    den = float(d @ d)
    t = np.zeros(len(points)) if den == 0.0 else np.clip((points - q0) @ d / den, 0.0, 1.0)
    return np.linalg.norm(points - (q0 + t[:, None] * d), axis=1)


def brute_force(p0, p1, q0, q1) -> float:
    """Sample the first segment densely; the distance to the second is exact for each sample."""
    u = np.linspace(0.0, 1.0, N_SAMPLES)
    return float(point_segment(p0 + u[:, None] * (p1 - p0), q0, q1).min())


def check_pair(p0, p1, q0, q1):
    dist, lam, mu, c_p, c_q = closest_points_segments(p0, p1, q0, q1)
    assert 0.0 <= lam <= 1.0 and 0.0 <= mu <= 1.0
    np.testing.assert_allclose(c_p, p0 + lam * (p1 - p0), atol=1e-12)
    np.testing.assert_allclose(c_q, q0 + mu * (q1 - q0), atol=1e-12)
    assert abs(np.linalg.norm(c_q - c_p) - dist) < 1e-12
    reference = brute_force(p0, p1, q0, q1)
    # The sampled minimum is an upper bound, within one sample spacing (times |p1 − p0|) of the truth.
    assert dist <= reference + 1e-12
    assert dist >= reference - np.linalg.norm(p1 - p0) / (N_SAMPLES - 1) - 1e-12
    # and the exact point-segment distance at our own closest point agrees
    assert abs(point_segment(c_p[None], q0, q1)[0] - dist) < 1e-9
    return dist


def test_random_segments_against_brute_force():
    rng = np.random.default_rng(10)
    for _ in range(200):
        check_pair(*rng.normal(size=(4, 3)))


def test_parallel_and_collinear_segments():
    rng = np.random.default_rng(11)
    for _ in range(100):
        p0, p1, q0 = rng.normal(size=(3, 3))
        q1 = q0 + (p1 - p0) * rng.uniform(-2.0, 2.0)  # parallel or anti-parallel
        check_pair(p0, p1, q0, q1)
    # Exact values: overlapping parallel segments 0.3 apart, and disjoint collinear ones.
    d, *_ = closest_points_segments([0, 0, 0], [1, 0, 0], [0.2, 0.3, 0], [2.0, 0.3, 0])
    assert abs(d - 0.3) < 1e-15
    d, *_ = closest_points_segments([0, 0, 0], [1, 0, 0], [3.0, 0, 0], [1.5, 0, 0])
    assert abs(d - 0.5) < 1e-15
    d, *_ = closest_points_segments([0, 0, 0], [1, 0, 0], [0.5, 0, 0], [0.7, 0, 0])  # contained
    assert d == 0.0


def test_nearly_parallel_segments():
    rng = np.random.default_rng(12)
    for eps in (1e-3, 1e-6, 1e-9, 1e-12):
        for _ in range(20):
            p0, p1, q0 = rng.normal(size=(3, 3))
            q1 = q0 + (p1 - p0) + eps * rng.normal(size=3)
            check_pair(p0, p1, q0, q1)


def test_degenerate_segments():
    rng = np.random.default_rng(13)
    for _ in range(50):
        p0, p1, q0 = rng.normal(size=(3, 3))
        check_pair(p0, p1, q0, q0.copy())  # keypoint vs segment
        check_pair(p0, p0.copy(), q0, p1)  # segment vs keypoint
        d, *_ = closest_points_segments(p0, p0, q0, q0)  # two points
        assert abs(d - np.linalg.norm(q0 - p0)) < 1e-12
    d, lam, mu, *_ = closest_points_segments([0, 0, 0], [0, 0, 1], [1, 0, 0.5], [1, 0, 0.5])
    assert abs(d - 1.0) < 1e-15 and abs(lam - 0.5) < 1e-15 and mu == 0.0


coord = st.floats(-2.0, 2.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(arrays(np.float64, (4, 3), elements=coord))
def test_property_distance_is_the_minimum(points):
    check_pair(*points)


def test_vectorized_over_leading_dims():
    rng = np.random.default_rng(14)
    p0, p1 = rng.normal(size=(2, 5, 1, 3))
    q0, q1 = rng.normal(size=(2, 1, 7, 3))
    dist, lam, mu, c_p, c_q = closest_points_segments(p0, p1, q0, q1)
    assert dist.shape == (5, 7) and c_p.shape == (5, 7, 3)
    for i in range(5):
        for j in range(7):
            d_ij, *_ = closest_points_segments(p0[i, 0], p1[i, 0], q0[0, j], q1[0, j])
            assert abs(dist[i, j] - d_ij) < 1e-12


def test_capsule_pairs_matches_segment_routine_and_radii():
    rng = np.random.default_rng(15)
    a, b = rng.normal(size=(2, 8, 3))
    ha = rng.normal(size=(10, 3))
    hb = ha.copy()
    hb[:6] += rng.normal(size=(6, 3))  # 6 capsules, 4 keypoints
    hb[6] = ha[6] + (b[0] - a[0])  # one parallel to robot capsule 0
    r_robot = rng.uniform(0.05, 0.1, 8)
    r_human = rng.uniform(0.0, 0.2, 10)
    geo = capsule_pairs(a, b, r_robot, ha, hb, r_human)
    dist, lam, mu, c_p, c_q = closest_points_segments(a[:, None], b[:, None], ha[None], hb[None])
    np.testing.assert_allclose(geo.distance_m, dist, atol=1e-12)
    np.testing.assert_allclose(geo.c_robot_m, c_p, atol=1e-12)
    np.testing.assert_allclose(geo.c_human_m, c_q, atol=1e-12)
    np.testing.assert_allclose(geo.lam, lam, atol=1e-9)
    gap = dist - r_robot[:, None] - r_human[None, :]
    np.testing.assert_allclose(geo.separation_m, np.maximum(gap, 0.0), atol=1e-12)
    np.testing.assert_array_equal(geo.contact, gap <= 0.0)
    normals = (c_q - c_p) / dist[..., None]
    np.testing.assert_allclose(geo.normal, normals, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(geo.normal, axis=-1), 1.0, atol=1e-12)


def test_capsule_contact_and_coincident_points():
    a = np.array([[0.0, 0.0, 0.0]])
    b = np.array([[1.0, 0.0, 0.0]])
    ha = np.array([[0.5, 0.0, 0.0], [0.5, 0.15, 0.0], [0.5, 0.5, 0.0]])
    geo = capsule_pairs(a, b, [0.1], ha, ha.copy(), [0.0, 0.1, 0.1])
    assert geo.contact.tolist() == [[True, True, False]]  # on the axis; overlapping radii; apart
    assert geo.separation_m[0, 0] == 0.0 and geo.separation_m[0, 1] == 0.0
    assert abs(geo.separation_m[0, 2] - 0.3) < 1e-12
    np.testing.assert_array_equal(geo.normal[0, 0], [0.0, 0.0, 0.0])  # undefined: zero, and contact is set
    np.testing.assert_allclose(geo.normal[0, 2], [0.0, 1.0, 0.0])


@pytest.mark.parametrize("n_h", [1, 3, 10])
def test_capsule_pairs_shapes(n_h):
    rng = np.random.default_rng(n_h)
    geo = capsule_pairs(*rng.normal(size=(2, 9, 3)), np.full(9, 0.1), *rng.normal(size=(2, n_h, 3)), np.ones(n_h))
    assert geo.separation_m.shape == (9, n_h) and geo.normal.shape == (9, n_h, 3)
