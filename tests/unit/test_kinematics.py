"""The UR10e model against an independent numpy DH implementation and finite differences."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cellctl.kinematics import build_ur10e, default_limits
from cellctl.kinematics.capsules import DEFAULT_LINK_CAPSULES, ToolCapsule

# The published table, typed in again here on purpose (reference/ur10e.md §2.1).
A_M = [0.0, -0.6127, -0.57155, 0.0, 0.0, 0.0]
D_M = [0.1807, 0.0, 0.0, 0.17415, 0.11985, 0.11655]
ALPHA = [math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0]
SHOULDER_OFFSET_M = 0.1762
ELBOW_OFFSET_M = 0.0393


def dh_frames(qs: np.ndarray) -> np.ndarray:
    """Standard DH: T_i = Rz(q_i)·Tz(d_i)·Tx(a_i)·Rx(alpha_i); returns (N, 7, 4, 4), frame 0 = base."""
    qs = np.atleast_2d(qs)
    n = qs.shape[0]
    frames = np.zeros((n, 7, 4, 4))
    frames[:, 0] = np.eye(4)
    for i in range(6):
        c, s = np.cos(qs[:, i]), np.sin(qs[:, i])
        ca, sa = math.cos(ALPHA[i]), math.sin(ALPHA[i])
        t = np.zeros((n, 4, 4))
        t[:, 0, 0], t[:, 0, 1], t[:, 0, 2], t[:, 0, 3] = c, -s * ca, s * sa, A_M[i] * c
        t[:, 1, 0], t[:, 1, 1], t[:, 1, 2], t[:, 1, 3] = s, c * ca, -c * sa, A_M[i] * s
        t[:, 2, 1], t[:, 2, 2], t[:, 2, 3] = sa, ca, D_M[i]
        t[:, 3, 3] = 1.0
        frames[:, i + 1] = frames[:, i] @ t
    return frames


@pytest.fixture(scope="module")
def model():
    return build_ur10e()


@pytest.fixture(scope="module")
def kin(model):
    return model.workspace()


def random_qs(n: int, seed: int) -> np.ndarray:
    lim = default_limits()
    return np.random.default_rng(seed).uniform(lim.q_min_rad, lim.q_max_rad, size=(n, 6))


def test_flange_at_zero_is_the_check_value(kin):
    flange = kin.frames(np.zeros(6))[6, :3, 3]
    np.testing.assert_allclose(flange, [-1.18425, -0.29070, 0.06085], atol=1e-12)
    np.testing.assert_allclose(dh_frames(np.zeros(6))[0, 6, :3, 3], [-1.18425, -0.29070, 0.06085], atol=1e-12)


def test_fk_matches_independent_dh_at_1000_configurations(kin):
    qs = random_qs(1000, seed=1)
    reference = dh_frames(qs)
    ours = np.stack([kin.frames(q) for q in qs])
    assert np.abs(ours[:, :, :3, 3] - reference[:, :, :3, 3]).max() < 1e-9  # positions, m
    assert np.abs(ours[:, :, :3, :3] - reference[:, :, :3, :3]).max() < 1e-9  # rotations
    np.testing.assert_allclose(kin.frames_batch(qs[:50]), ours[:50], atol=1e-15)


def test_tcp_with_tool_offset_and_batch():
    offset = (0.01, -0.02, 0.2)
    model = build_ur10e(tool_offset_xyz_m=offset, tool_offset_rpy_rad=(0.0, 0.0, math.pi / 2))
    kin = model.workspace()
    qs = random_qs(100, seed=2)
    frames = dh_frames(qs)
    rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    for q, f in zip(qs, frames, strict=True):
        tcp = kin.tcp_pose(q)
        np.testing.assert_allclose(tcp[:3, 3], f[6, :3, 3] + f[6, :3, :3] @ offset, atol=1e-9)
        np.testing.assert_allclose(tcp[:3, :3], f[6, :3, :3] @ rz, atol=1e-9)
    np.testing.assert_allclose(kin.tcp_pose_batch(qs[:5]), [kin.tcp_pose(q) for q in qs[:5]], atol=1e-15)


def _rotation_rate(r_plus: np.ndarray, r_minus: np.ndarray, r: np.ndarray, h: float) -> np.ndarray:
    skew = (r_plus - r_minus) @ r.T / (2 * h)
    return np.array([skew[2, 1], skew[0, 2], skew[1, 0]])


@pytest.mark.parametrize("frame", ["tcp", "dh3", "dh6"])
def test_frame_jacobian_matches_finite_differences(kin, frame):
    h = 1e-6
    for q in random_qs(20, seed=3):
        jac = kin.frame_jacobian(q, frame)
        fd = np.zeros((6, 6))
        for j in range(6):
            e = np.zeros(6)
            e[j] = h
            if frame == "tcp":
                tp, tm, t0 = kin.tcp_pose(q + e), kin.tcp_pose(q - e), kin.tcp_pose(q)
            else:
                k = int(frame[2:])
                tp, tm, t0 = kin.frames(q + e)[k], kin.frames(q - e)[k], kin.frames(q)[k]
            fd[:3, j] = (tp[:3, 3] - tm[:3, 3]) / (2 * h)
            fd[3:, j] = _rotation_rate(tp[:3, :3], tm[:3, :3], t0[:3, :3], h)
        np.testing.assert_allclose(jac, fd, atol=1e-7)
    batch = kin.frame_jacobian_batch(random_qs(3, seed=4), "tcp")
    assert batch.shape == (3, 6, 6)


def test_capsules_sit_on_the_physical_axes(model, kin):
    """End points per ur10e.md §5, from the independent DH frames (O_i + k·z_i)."""
    assert model.capsule_names == tuple(c.name for c in DEFAULT_LINK_CAPSULES) + ("tool",)
    for q in random_qs(50, seed=5):
        frames = dh_frames(q)[0]
        caps = kin.capsule_state(q)
        for i, spec in enumerate(DEFAULT_LINK_CAPSULES):
            for end, got in ((spec.end_a, caps.a_m[i]), (spec.end_b, caps.b_m[i])):
                k, offset = end
                expected = frames[k, :3, 3] + offset * frames[k, :3, 2]
                np.testing.assert_allclose(got, expected, atol=1e-9)
        z6, o6 = frames[6, :3, 2], frames[6, :3, 3]
        np.testing.assert_allclose(caps.a_m[-1], o6, atol=1e-9)
        np.testing.assert_allclose(caps.b_m[-1], o6 + 0.15 * z6, atol=1e-9)
    upper = DEFAULT_LINK_CAPSULES[2]
    assert upper.end_a == (1, SHOULDER_OFFSET_M) and upper.end_b == (2, SHOULDER_OFFSET_M)
    assert DEFAULT_LINK_CAPSULES[4].end_a == (2, ELBOW_OFFSET_M)
    np.testing.assert_allclose(kin.capsule_state(np.zeros(6)).radius_m[:8], [0.09, 0.09, 0.085, 0.075, 0.08, 0.07,
                                                                              0.07, 0.075])


def test_tool_capsule_is_configurable():
    no_tool = build_ur10e(tool_capsule=None)
    assert len(no_tool.capsules) == 8 and "tool" not in no_tool.capsule_names
    long_tool = build_ur10e(tool_capsule=ToolCapsule(length_m=0.3, radius_m=0.1, start_m=0.05))
    caps = long_tool.workspace().capsule_state(np.zeros(6))
    assert caps.radius_m[-1] == 0.1
    assert math.isclose(float(np.linalg.norm(caps.b_m[-1] - caps.a_m[-1])), 0.3, abs_tol=1e-12)


def _points(kin, q: np.ndarray, lam: np.ndarray) -> np.ndarray:
    caps = kin.capsule_state(q)
    return caps.a_m + lam[:, None] * (caps.b_m - caps.a_m)


def test_capsule_point_jacobians_match_finite_differences(kin):
    """point_jacobian at any λ on each capsule (rigid-link interpolation is exact) vs FD of FK."""
    h = 1e-6
    rng = np.random.default_rng(6)
    for q in random_qs(20, seed=7):
        caps = kin.capsule_state(q)
        n = caps.a_m.shape[0]
        lam = rng.uniform(0, 1, n)
        p = caps.a_m + lam[:, None] * (caps.b_m - caps.a_m)
        jac = caps.point_jacobian(np.arange(n), p)
        fd = np.zeros((n, 3, 6))
        for j in range(6):
            e = np.zeros(6)
            e[j] = h
            fd[:, :, j] = (_points(kin, q + e, lam) - _points(kin, q - e, lam)) / (2 * h)
        np.testing.assert_allclose(jac, fd, atol=1e-7)
        np.testing.assert_allclose(caps.jac_a, caps.point_jacobian(np.arange(n), caps.a_m), atol=1e-12)
        np.testing.assert_allclose(caps.jac_b, caps.point_jacobian(np.arange(n), caps.b_m), atol=1e-12)
        # Interpolating the end-point Jacobians is exact on a rigid link.
        np.testing.assert_allclose(jac, (1 - lam)[:, None, None] * caps.jac_a + lam[:, None, None] * caps.jac_b,
                                   atol=1e-12)
        normal = rng.normal(size=(n, 3))
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        np.testing.assert_allclose(caps.directional_jacobian(np.arange(n), p, normal),
                                   np.einsum("ki,kij->kj", normal, jac), atol=1e-12)


def test_base_column_has_zero_jacobian_and_joint_masks(kin):
    caps = kin.capsule_state(random_qs(1, seed=8)[0])
    assert np.abs(caps.jac_a[0]).max() == 0.0 and np.abs(caps.jac_b[0]).max() == 0.0
    # The upper arm (body 2) does not move with joints 3..6.
    assert np.abs(caps.jv[2][:, 2:]).max() == 0.0 and np.abs(caps.jw[2][:, 2:]).max() == 0.0


def test_capsule_state_arrays_are_not_overwritten_by_the_next_call(kin):
    first = kin.capsule_state(np.zeros(6))
    a_copy = first.a_m.copy()
    kin.capsule_state(np.full(6, 0.7))
    np.testing.assert_array_equal(first.a_m, a_copy)


def test_limits_are_the_documented_defaults(model):
    lim = model.limits
    np.testing.assert_allclose(lim.qd_max_rad_s, [2.094, 2.094, 3.142, 3.142, 3.142, 3.142])
    np.testing.assert_allclose(lim.q_max_rad, [2 * math.pi, 2 * math.pi, math.pi] + [2 * math.pi] * 3)
    np.testing.assert_allclose(lim.qdd_max_rad_s2, np.full(6, 5.0))
    np.testing.assert_allclose(lim.q_min_rad, -lim.q_max_rad)
