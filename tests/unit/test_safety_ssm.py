"""The SSM bound (paper eq. 2) with the worked values of reference/safety.md §3, and its edges."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellctl.config import SsmConfig
from cellctl.safety.ssm import INSIDE, SsmParams, protective_distance, speed_bound

D_PRIME = np.array([0.1, 0.5, 1.0, 1.5])
WORKED = [  # a_brake, t_react, v_human, v_lim at D' = 0.1, 0.5, 1.0, 1.5 (safety.md §3)
    (2.5, 0.10, 0.0, [0.5000, 1.3508, 2.0000, 2.5000]),
    (2.5, 0.10, 1.6, [-0.0829, 0.4133, 0.9109, 1.3316]),
    (2.5, 0.15, 1.6, [-0.1860, 0.3055, 0.8000, 1.2188]),
    (5.0, 0.10, 1.6, [-0.1481, 0.6946, 1.4791, 2.1202]),
    (5.0, 0.15, 1.6, [-0.3196, 0.5000, 1.2725, 1.9071]),
    (5.0, 0.15, 2.0, [-0.3915, 0.3423, 1.0661, 1.6730]),
]


def naive(d, vh, a, t):
    """The paper's printed form, for comparison."""
    return math.sqrt(vh**2 + (a * t) ** 2 + 2 * a * d) - a * t - vh


@pytest.mark.parametrize(("a", "t", "vh", "expected"), WORKED)
def test_worked_values(a, t, vh, expected):
    np.testing.assert_allclose(speed_bound(D_PRIME, vh, a, t), expected, atol=5e-5)
    for d, v in zip(D_PRIME, speed_bound(D_PRIME, vh, a, t), strict=True):
        assert math.isclose(v, naive(d, vh, a, t), abs_tol=1e-12)


@pytest.mark.parametrize(("a", "t", "vh", "expected"), WORKED)
def test_threshold_is_v_human_times_t_react(a, t, vh, expected):
    assert speed_bound(vh * t, vh, a, t) == 0.0  # exact zero at D' = v_h·t_r
    assert speed_bound(vh * t + 1e-9, vh, a, t) > 0.0
    assert speed_bound(vh * t - 1e-9, vh, a, t) < 0.0 or vh * t == 0.0


def test_edge_vectors():
    assert abs(speed_bound(0.16, 1.6, 2.5, 0.10)) < 1e-12  # exact boundary (0.16 vs 1.6·0.1 in floats)
    assert speed_bound(0.0, 0.0, 2.5, 0.10) == 0.0
    assert math.isclose(speed_bound(0.0, 1.6, 2.5, 0.10), -0.2306, abs_tol=5e-5)  # inside: protective stop
    assert speed_bound(-0.05, 0.0, 2.5, 0.10) == INSIDE  # radicand < 0 below D' = -0.0125
    assert speed_bound(-0.0124, 0.0, 2.5, 0.10) != INSIDE
    assert speed_bound(-0.60, 1.6, 2.5, 0.10) == INSIDE  # radicand < 0 below D' = -0.5245
    assert speed_bound(-0.52, 1.6, 2.5, 0.10) != INSIDE


def test_never_nan():
    d = np.array([np.nan, -np.inf, -10.0, -0.0125, 0.0, np.inf])
    out = speed_bound(d, 0.0, 2.5, 0.1)
    assert not np.isnan(out).any()
    assert out[0] == INSIDE and out[1] == INSIDE and out[2] == INSIDE
    assert out[-1] == math.inf
    assert speed_bound(0.0, 0.0, 2.5, 0.0) == 0.0  # 0/0 in the rationalized form: pure braking, D' = 0
    assert INSIDE <= 0.0 and not INSIDE >= -1e300  # the sentinel fails every "v <= bound" check safely


def test_vectorized_shapes_and_scalars():
    assert isinstance(speed_bound(0.5, 1.6, 2.5, 0.1), float)
    out = speed_bound(np.zeros((3, 4)), np.full((3, 4), 1.6), 2.5, 0.1)
    assert out.shape == (3, 4)
    pd = protective_distance(np.array([0.0, 1.0]), 1.6, 2.5, 0.1, 0.1, 0.05, 0.01)
    assert pd.shape == (2,)


def test_pure_braking_limit():
    for d in (0.01, 0.3, 2.0):
        assert math.isclose(speed_bound(d, 0.0, 3.0, 0.0), math.sqrt(2 * 3.0 * d), rel_tol=1e-12)


def test_protective_distance_is_the_inverse_of_the_bound():
    c, zd, zr = 0.1, 0.05, 0.01
    for a, t, vh, _ in WORKED:
        for d_prime in (0.3, 0.7, 1.5):
            v = speed_bound(d_prime, vh, a, t)
            assert math.isclose(protective_distance(v, vh, a, t, c, zd, zr), d_prime + c + zd + zr, abs_tol=1e-12)
    # Standstill: S_p = v_h·t_r + C + Z_d + Z_r; a receding robot counts as standing still.
    assert math.isclose(protective_distance(0.0, 1.6, 2.5, 0.1, c, zd, zr), 0.16 + 0.16, abs_tol=1e-12)
    assert protective_distance(-1.0, 1.6, 2.5, 0.1, c, zd, zr) == protective_distance(0.0, 1.6, 2.5, 0.1, c, zd, zr)


def test_zero_margin_substitution():
    """Substituting v = v_lim back into the safety condition leaves zero margin (safety.md §2.3)."""
    for a, t, vh, _ in WORKED:
        for d in D_PRIME:
            v = speed_bound(d, vh, a, t)
            if v >= 0:
                assert abs(d - (v * t + v * v / (2 * a) + vh * (t + v / a))) < 1e-12


positive = st.floats(0.05, 10.0)
times = st.floats(0.0, 0.5)
speeds = st.floats(0.0, 3.0)
dists = st.floats(-0.3, 3.0)


@settings(max_examples=300, deadline=None)
@given(dists, dists, speeds, positive, times)
def test_bound_is_monotone_in_separation(d1, d2, vh, a, t):
    lo, hi = sorted((d1, d2))
    assert speed_bound(lo, vh, a, t) <= speed_bound(hi, vh, a, t)


@settings(max_examples=300, deadline=None)
@given(dists, speeds, speeds, positive, positive, times, times)
def test_bound_monotone_in_parameters(d, vh1, vh2, a1, a2, t1, t2):
    """For D' >= 0 (outside the margins). Below, every value is a stop (negative or INSIDE) and the
    radicand can turn negative for *smaller* v_h, so the ordering carries no meaning there."""
    d = abs(d)
    vl, vu = sorted((vh1, vh2))
    al, au = sorted((a1, a2))
    tl, tu = sorted((t1, t2))
    assert speed_bound(d, vu, 2.0, 0.1) <= speed_bound(d, vl, 2.0, 0.1) + 1e-12  # decreases with v_human
    assert speed_bound(d, 1.6, 2.0, tu) <= speed_bound(d, 1.6, 2.0, tl) + 1e-12  # decreases with t_react
    if d >= 1.6 * 0.1:  # increases with a_brake where the bound is >= 0 (below, a larger a is more negative)
        assert speed_bound(d, 1.6, al, 0.1) <= speed_bound(d, 1.6, au, 0.1) + 1e-12


def test_params_from_config_and_validation():
    cfg = SsmConfig()
    params = SsmParams.from_config(cfg)
    assert params.t_react_s == cfg.t_react_s and params.t_ctrl_s == cfg.t_ctrl_s  # separately named
    assert math.isclose(params.margin_m, cfg.c_intrusion_m + cfg.z_human_m + cfg.z_robot_m)
    assert math.isclose(params.min_protective_distance_m, params.margin_m + cfg.v_human_m_s * cfg.t_react_s)
    assert params.bound(params.min_protective_distance_m) == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="a_brake"):
        SsmParams(a_brake_m_s2=0.0)
    with pytest.raises(ValueError, match="t_react_s"):
        SsmParams(t_react_s=float("nan"))
