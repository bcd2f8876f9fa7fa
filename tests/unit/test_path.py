"""Joint paths: waypoints, limits, derivatives, remaining time and projection."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from cellctl.kinematics import default_limits
from cellctl.planning import JointPath

LIMITS = default_limits()
WAYPOINTS = np.array([
    [0.0, -1.57, 1.57, -1.57, -1.57, 0.0],
    [0.8, -1.2, 1.2, -1.57, -1.57, 0.3],
    [0.8, -1.2, 1.2, -1.57, -1.57, 0.3],  # repeated: merged
    [-0.5, -1.8, 1.9, -1.2, -1.57, 0.0],
    [-0.5, -1.8, 1.9, -1.2, -1.0, 1.0],
])


@pytest.fixture(scope="module")
def path():
    return JointPath.from_waypoints(WAYPOINTS, LIMITS, qdd_nominal=1.4)


def grid(path, n=4001):
    return np.linspace(0.0, path.duration_s, n)


def test_hits_every_waypoint_at_rest(path):
    assert len(path.waypoints_rad) == 4 and len(path.waypoint_s) == 4
    assert path.waypoint_s[0] == 0.0 and path.waypoint_s[-1] == path.duration_s
    for s, wp in zip(path.waypoint_s, path.waypoints_rad, strict=True):
        point = path.at(s)
        np.testing.assert_allclose(point.q_rad, wp, atol=1e-12)
        np.testing.assert_allclose(point.dq_ds, 0.0, atol=1e-9)
    np.testing.assert_allclose(path.at(0.0).q_rad, WAYPOINTS[0], atol=1e-12)
    np.testing.assert_allclose(path.at(path.duration_s).q_rad, WAYPOINTS[-1], atol=1e-12)
    np.testing.assert_allclose(path.at(path.duration_s + 5).q_rad, WAYPOINTS[-1], atol=1e-12)  # clamped
    np.testing.assert_allclose(path.at(-1.0).q_rad, WAYPOINTS[0], atol=1e-12)
    # and in between it is moving
    assert np.abs(path.at(0.5 * (path.waypoint_s[0] + path.waypoint_s[1])).dq_ds).max() > 0.1


def test_segments_are_straight_lines(path):
    for s in grid(path, 400):
        q = path.at(s).q_rad
        dists = []
        for a, b in zip(path.waypoints_rad[:-1], path.waypoints_rad[1:], strict=True):
            u = np.clip(np.dot(q - a, b - a) / np.dot(b - a, b - a), 0, 1)
            dists.append(np.linalg.norm(q - (a + u * (b - a))))
        assert min(dists) < 1e-9


def test_limits_are_respected(path):
    q, dq = path.sample(grid(path))
    ddq = np.array([path.at(s).d2q_ds2 for s in grid(path)])
    assert (np.abs(dq) <= LIMITS.qd_max_rad_s + 1e-9).all()
    assert (np.abs(ddq) <= 1.4 + 1e-9).all()
    ds = grid(path)[1] - grid(path)[0]
    jerk = np.diff(ddq, axis=0) / ds
    assert (np.abs(jerk) <= LIMITS.qddd_max_rad_s3 + 1e-6).all()
    assert (q >= LIMITS.q_min_rad).all() and (q <= LIMITS.q_max_rad).all()


def test_velocity_scaled_path():
    slow = JointPath.from_waypoints(WAYPOINTS[:2], LIMITS, qd_scale=0.1)
    _, dq = slow.sample(grid(slow, 2001))
    assert (np.abs(dq) <= 0.1 * LIMITS.qd_max_rad_s + 1e-9).all()
    assert np.abs(dq).max() > 0.09 * LIMITS.qd_max_rad_s.min()  # the limit is reached (long move)
    fast = JointPath.from_waypoints(WAYPOINTS[:2], LIMITS)
    assert fast.duration_s < slow.duration_s


def test_derivatives_match_finite_differences(path):
    h = 1e-5
    for s in np.linspace(0.01, path.duration_s - 0.01, 97):
        p = path.at(s)
        assert p.s_dot_nom == 1.0 and p.s == s
        np.testing.assert_allclose(p.dq_ds, (path.at(s + h).q_rad - path.at(s - h).q_rad) / (2 * h), atol=1e-6)
        np.testing.assert_allclose(p.d2q_ds2, (path.at(s + h).dq_ds - path.at(s - h).dq_ds) / (2 * h), atol=2e-3)


def test_remaining_and_ids(path):
    assert path.remaining_s(0.0) == path.duration_s
    assert path.remaining_s(path.duration_s) == 0.0
    assert abs(path.remaining_s(1.0) - (path.duration_s - 1.0)) < 1e-12
    assert path.remaining_s(-3.0) == path.duration_s and path.remaining_s(1e9) == 0.0
    other = JointPath.from_waypoints(WAYPOINTS, LIMITS, qdd_nominal=1.4)
    assert other.trajectory_id != path.trajectory_id
    assert other.duration_s == path.duration_s


def test_nearest_s_recovers_s(path):
    rng = np.random.default_rng(50)
    for s in rng.uniform(0, path.duration_s, 40):
        q = path.at(s).q_rad
        assert abs(path.at(path.nearest_s(q)).q_rad - q).max() < 1e-9
        assert abs(path.nearest_s(q, s_hint=s + 0.05) - s) < 1e-6
    # An off-path configuration projects onto the closest point of the line.
    q_off = path.at(0.7).q_rad + np.array([0.0, 0.0, 0.0, 0.01, 0.0, 0.0])
    s_near = path.nearest_s(q_off, s_hint=0.7)
    assert np.linalg.norm(path.at(s_near).q_rad - q_off) <= 0.01 + 1e-9


def test_nearest_s_with_hint_follows_the_right_pass():
    there_and_back = JointPath.from_waypoints([WAYPOINTS[0], WAYPOINTS[1], WAYPOINTS[0]], LIMITS)
    half = there_and_back.duration_s / 2
    q = there_and_back.at(0.3 * half).q_rad  # also reached at 1.7·half on the way back
    assert abs(there_and_back.nearest_s(q, s_hint=0.3 * half) - 0.3 * half) < 1e-6
    assert abs(there_and_back.nearest_s(q, s_hint=1.7 * half) - 1.7 * half) < 1e-6


def test_single_waypoint_and_bad_input():
    still = JointPath.from_waypoints([WAYPOINTS[0]], LIMITS)
    assert still.duration_s == 0.0 and still.remaining_s(0.0) == 0.0
    np.testing.assert_array_equal(still.at(1.0).dq_ds, np.zeros(6))
    assert still.nearest_s(WAYPOINTS[1]) == 0.0
    with pytest.raises(ValueError, match="shape"):
        JointPath.from_waypoints(np.zeros((3, 5)), LIMITS)
    with pytest.raises(ValueError, match="NaN"):
        JointPath.from_waypoints([[0, 0, np.nan, 0, 0, 0]], LIMITS)
    with pytest.raises(ValueError, match=r"waypoints_rad\[1\]\[2\]"):
        JointPath.from_waypoints([np.zeros(6), [0, 0, 4.0, 0, 0, 0]], LIMITS)
    with pytest.raises(ValueError, match="qd_scale"):
        JointPath.from_waypoints(WAYPOINTS, LIMITS, qd_scale=0.0)
    with pytest.raises(ValueError, match="qdd_nominal"):
        JointPath.from_waypoints(WAYPOINTS, LIMITS, qdd_nominal=50.0)


def test_sample_is_vectorized(path):
    s = np.array([0.0, 0.5, 1.0])
    q, dq = path.sample(s)
    assert q.shape == (3, 6) and dq.shape == (3, 6)
    np.testing.assert_allclose(q[1], path.at(0.5).q_rad)
    np.testing.assert_allclose(dq[2], path.at(1.0).dq_ds)


# ------------------------------------------------------------------------------ any pair of waypoints plans
def check_straight_move(path: JointPath, q0: np.ndarray, q1: np.ndarray, v_max, a_max, n: int = 301) -> None:
    """Endpoints at rest, a straight line in joint space, monotone progress, joint limits respected."""
    assert len(path.waypoints_rad) == 2 and 0.0 < path.duration_s < 60.0
    np.testing.assert_array_equal(path.at(0.0).q_rad, q0)
    np.testing.assert_array_equal(path.at(path.duration_s).q_rad, q1)
    np.testing.assert_array_equal(path.at(path.duration_s).dq_ds, np.zeros(6))
    delta = q1 - q0
    s = np.linspace(0.0, path.duration_s, n)
    q, dq = path.sample(s)
    u = (q - q0) @ delta / (delta @ delta)
    scale = max(1.0, float(np.abs(delta).max()))
    assert np.abs(q - (q0 + u[:, None] * delta)).max() <= 1e-12 * scale  # on the line
    assert (np.diff(u) >= -1e-12).all() and abs(u[0]) < 1e-15 and abs(u[-1] - 1.0) < 1e-12  # monotone, 0 → 1
    still = delta == 0.0
    assert (q[:, still] == q0[still]).all() and (dq[:, still] == 0.0).all()  # still joints stay exactly still
    assert (np.abs(dq) <= np.asarray(v_max) + 1e-9).all()
    ddq = np.array([path.at(x).d2q_ds2 for x in s])
    assert (np.abs(ddq) <= np.asarray(a_max) + 1e-9).all()


def test_single_wrist_move_of_a_tenth_of_a_radian_plans():
    """The loop engineer's case: wrist 2 alone from −1.57 to −1.47 rad at the default limits failed in ruckig
    (the distance is the boundary 2a³/j² = 0.1 rad where the acceleration limit is reached exactly)."""
    q0 = np.array([0.0, -1.2, 1.2, -1.57, -1.57, 0.0])
    q1 = q0.copy()
    q1[4] = -1.47
    for kwargs in ({}, {"qdd_nominal": 1.4}, {"qd_scale": 0.5}):
        path = JointPath.from_waypoints([q0, q1], LIMITS, **kwargs)
        a_max = kwargs.get("qdd_nominal", LIMITS.qdd_max_rad_s2)
        check_straight_move(path, q0, q1, LIMITS.qd_max_rad_s * kwargs.get("qd_scale", 1.0), a_max)
    boundary = 2 * 5.0**3 / 50.0**2
    assert boundary == pytest.approx(0.1)
    assert JointPath.from_waypoints([q0, q1], LIMITS).duration_s == pytest.approx(0.4, rel=1e-5)  # 4·a/j


_BOUNDARIES = (0.1, 2 * 1.4**3 / 50.0**2, 2 * 0.7**3 / 50.0**2)  # 2a³/j² for a = 5, 1.4, 0.7 and j = 50


@st.composite
def waypoint_pairs(draw):
    """Two distinct waypoints within the limits: random, single-joint, tiny, and at ruckig's boundary distances."""
    lo, hi = LIMITS.q_min_rad, LIMITS.q_max_rad
    q0 = np.array([draw(st.floats(float(lo[j]) + 0.5, float(hi[j]) - 0.5)) for j in range(6)])
    kind = draw(st.sampled_from(["random", "single", "few", "tiny", "boundary"]))
    delta = np.zeros(6)
    if kind == "random":
        delta = np.array([draw(st.floats(-2.0, 2.0)) for _ in range(6)])
    else:
        joints = [draw(st.integers(0, 5))] if kind != "few" else draw(st.lists(st.integers(0, 5), min_size=1,
                                                                                max_size=3, unique=True))
        for j in joints:
            if kind == "tiny":
                size = 10.0 ** draw(st.floats(-11.0, -3.0))
            elif kind == "boundary":
                size = draw(st.sampled_from(_BOUNDARIES)) * (1.0 + draw(st.integers(-4, 4)) * 2.0**-52)
            else:
                size = draw(st.floats(1e-6, 0.5))
            delta[j] = size * draw(st.sampled_from([-1.0, 1.0]))
    q1 = np.clip(q0 + delta, lo, hi)
    if kind == "boundary":  # make the lead joint's distance land on the boundary in floating point too
        j = int(np.argmax(np.abs(delta)))
        q1[j] = q0[j] + delta[j]
    assume(np.abs(q1 - q0).max() > 1e-12)
    return q0, q1, draw(st.sampled_from([None, 1.4, 0.7])), draw(st.sampled_from([1.0, 0.5, 0.1]))


@settings(max_examples=300, deadline=None)
@given(waypoint_pairs())
def test_property_any_pair_of_distinct_waypoints_plans_a_straight_move(case):
    q0, q1, qdd_nominal, qd_scale = case
    path = JointPath.from_waypoints([q0, q1], LIMITS, qd_scale=qd_scale, qdd_nominal=qdd_nominal)
    a_max = LIMITS.qdd_max_rad_s2 if qdd_nominal is None else np.full(6, qdd_nominal)
    check_straight_move(path, q0, q1, LIMITS.qd_max_rad_s * qd_scale, a_max, n=101)
