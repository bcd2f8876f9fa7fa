"""The velocity-scaling layer: policy branches, the invariants (hypothesis), closed form vs PIQP."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from cellctl.config import CellConfig, parse_config
from cellctl.kinematics import build_ur10e, default_limits
from cellctl.safety import (
    LIMITED_BY,
    HumanRules,
    HumanState,
    SafetyScaler,
    SsmParams,
    check_human,
    closest_points_segments,
    speed_bound,
)

PARAMS = SsmParams()  # v_h 1.6, t_r 0.15, a 2.5, C 0.1, Z_d 0.05, Z_r 0.01: d_min = 0.40 m
RULES = HumanRules()
Q_HOME = np.array([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])
NOW = 1.0


@pytest.fixture(scope="module")
def model():
    return build_ur10e()


@pytest.fixture()
def scaler(model):
    return SafetyScaler(model, PARAMS, RULES)


def keypoint(p, radius=0.1, stamp=NOW, velocity=None) -> HumanState:
    return HumanState.from_keypoints([p], radius, stamp, velocity_m_s=velocity, names=("hand",))


def far_person(stamp=NOW) -> HumanState:
    return HumanState.capsules({"torso": ((2.8, 0.0, 0.0), (2.8, 0.0, 1.5), 0.2)}, stamp)


Q0 = np.zeros(6)  # arm stretched out along −x
D_BASE = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # base rotation: the tool tip leads
HAND_RADIUS = 0.05


def ahead_of_tool(model, sep_m: float, behind: bool = False) -> HumanState:
    """A hand at separation ``sep_m`` from the tool tip, on the tip's velocity line (q = 0, base rotation)."""
    caps = model.workspace().capsule_state(Q0)
    tool = model.capsule_names.index("tool")
    v = caps.point_jacobian(np.array([tool]), caps.b_m[tool][None])[0] @ D_BASE
    u = v / np.linalg.norm(v) * (-1.0 if behind else 1.0)
    return keypoint(caps.b_m[tool] + (sep_m + caps.radius_m[tool] + HAND_RADIUS) * u, radius=HAND_RADIUS)


# ------------------------------------------------------------------------------ basic branches
def test_far_human_full_speed(scaler):
    d = np.array([0.3, 0.2, 0.0, 0.0, 0.0, 0.0])
    res = scaler.scale(Q_HOME, d, d, far_person(), NOW)
    assert res.alpha == 1.0 and res.limited_by == "none" and res.feasible and not res.accel_overridden
    assert res.min_separation_m > 1.5 and res.robot_part and res.human_part == "torso"


def test_acceleration_limits_from_rest(scaler, model):
    d = np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0])
    res = scaler.scale(Q_HOME, np.zeros(6), d, far_person(), NOW)
    expected = model.limits.qdd_max_rad_s2[0] * PARAMS.t_ctrl_s / 0.5
    assert res.limited_by == "acceleration" and math.isclose(res.alpha, expected, rel_tol=1e-12)


def test_velocity_limits(scaler, model):
    d = np.array([4.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    res = scaler.scale(Q_HOME, d * model.limits.qd_max_rad_s[0] / 4.0, d, far_person(), NOW)
    assert res.limited_by == "velocity" and math.isclose(res.alpha, model.limits.qd_max_rad_s[0] / 4.0)


def test_ssm_limits_and_reports_the_binding_pair(scaler, model):
    human = ahead_of_tool(model, 0.7)
    rows = scaler.pair_rows(Q0, D_BASE, human)
    res = scaler.scale(Q0, D_BASE * 0.28, D_BASE, human, NOW)  # already near the SSM speed
    approaching = rows.approach_m_s[:, 0] > 0
    ratio = np.full(approaching.shape, np.inf)
    ratio[approaching] = rows.v_lim_m_s[approaching, 0] / rows.approach_m_s[approaching, 0]
    i = int(np.argmin(ratio))
    assert model.capsule_names[i] == "tool"
    assert res.limited_by == "ssm" and res.feasible and not res.accel_overridden
    assert res.robot_part == "tool" and res.human_part == "hand"
    assert math.isclose(res.alpha, ratio[i], rel_tol=1e-9)
    assert math.isclose(res.v_approach_m_s, res.v_lim_m_s, rel_tol=1e-9)
    assert math.isclose(res.min_separation_m, 0.7, abs_tol=1e-9)


def test_infeasible_ssm_wins_over_acceleration(scaler, model):
    """A sudden bound drop at full speed: the SSM row wins, decelerating faster than the accel cap."""
    human = ahead_of_tool(model, 0.7)
    res = scaler.scale(Q0, D_BASE, D_BASE, human, NOW)  # moving at α = 1 when the person appears
    rows = scaler.pair_rows(Q0, D_BASE, human)
    tool = model.capsule_names.index("tool")
    assert not res.feasible and res.accel_overridden and res.limited_by == "ssm" and "SSM wins" in res.reason
    assert math.isclose(res.alpha, rows.v_lim_m_s[tool, 0] / rows.approach_m_s[tool, 0], rel_tol=1e-9)
    assert res.alpha < 1.0 - 2 * model.limits.qdd_max_rad_s2[0] * PARAMS.t_ctrl_s  # faster than the cap allows
    assert res.v_approach_m_s <= res.v_lim_m_s + 1e-12


def test_protective_stop_latches_with_hysteresis(scaler, model):
    res = scaler.scale(Q0, np.zeros(6), D_BASE, ahead_of_tool(model, 0.30), NOW)  # below d_min = 0.40 m
    assert res.alpha == 0.0 and res.protective_stop and res.limited_by == "protective_stop"
    assert "negative bound" in res.reason and scaler.latched and res.robot_part == "tool"
    # v_lim(0.41 m) > 0 but below the resume margin 0.05 m/s: still stopped
    assert 0.0 < PARAMS.bound(0.41) < PARAMS.resume_margin_m_s
    res = scaler.scale(Q0, np.zeros(6), D_BASE, ahead_of_tool(model, 0.41), NOW)
    assert res.alpha == 0.0 and res.protective_stop and "latched" in res.reason
    res = scaler.scale(Q0, np.zeros(6), D_BASE, ahead_of_tool(model, 0.60), NOW)  # every pair clear: released
    assert not res.protective_stop and res.alpha > 0.0 and not scaler.latched
    scaler.scale(Q0, np.zeros(6), D_BASE, ahead_of_tool(model, 0.1), NOW)
    assert scaler.latched
    scaler.reset()
    assert not scaler.latched


def test_receding_pair_inside_margins_is_not_a_stop(scaler, model):
    human = ahead_of_tool(model, 0.30)
    rows = scaler.pair_rows(Q0, -D_BASE, human)
    tool = model.capsule_names.index("tool")
    assert rows.approach_m_s[tool, 0] < 0 and rows.v_lim_m_s[tool, 0] < 0  # receding, inside the margins
    res = scaler.scale(Q0, -D_BASE, -D_BASE, human, NOW)
    assert not res.protective_stop and res.feasible
    assert res.alpha >= rows.v_lim_m_s[tool, 0] / rows.approach_m_s[tool, 0]  # recedes fast enough


def test_contact_and_base_column_count(scaler):
    d = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.5])  # only the wrist moves
    res = scaler.scale(Q_HOME, np.zeros(6), d, keypoint([0.25, 0.0, 0.1], radius=0.1), NOW)  # at the base
    assert res.alpha == 0.0 and res.protective_stop and res.robot_part in ("base_column", "shoulder")
    scaler.reset()
    res = scaler.scale(Q_HOME, np.zeros(6), d, keypoint([0.0, 0.0, 0.05], radius=0.05), NOW)  # in the base
    assert res.alpha == 0.0 and "contact" in res.reason


def test_inside_sentinel_stops(model):
    params = dataclasses.replace(PARAMS, c_intrusion_m=1.0, v_human_m_s=0.0, t_react_s=0.0)  # radicand < 0
    scaler = SafetyScaler(model, params, RULES)
    res = scaler.scale(Q_HOME, np.zeros(6), np.full(6, 0.1), keypoint([1.0, 0.5, 0.5]), NOW)
    assert res.alpha == 0.0 and res.protective_stop and "inside" in res.reason


@pytest.mark.parametrize(
    ("q", "qd", "d"),
    [
        (np.full(6, np.nan), np.zeros(6), np.ones(6)),
        (Q_HOME, np.array([0, 0, np.inf, 0, 0, 0.0]), np.ones(6)),
        (Q_HOME, np.zeros(6), np.array([0, 0, np.nan, 0, 0, 0.0])),
        (Q_HOME[:5], np.zeros(6), np.ones(6)),
        (Q_HOME, np.zeros(5), np.ones(6)),
    ],
)
def test_nan_and_malformed_inputs_stop(scaler, q, qd, d):
    res = scaler.scale(q, qd, d, far_person(), NOW)
    assert res.alpha == 0.0 and res.limited_by == "solver_error" and not res.feasible


def test_nan_capsule_state_stops(scaler, model):
    caps = model.workspace().capsule_state(Q_HOME)
    bad = dataclasses.replace(caps, a_m=np.where(np.arange(3) == 1, np.nan, caps.a_m))
    res = scaler.scale_capsules(bad, np.zeros(6), np.ones(6), far_person(), NOW)
    assert res.alpha == 0.0 and res.limited_by == "solver_error"
    assert scaler.scale(Q_HOME, np.zeros(6), np.ones(6), far_person(), math.nan).limited_by == "solver_error"


def test_empty_human_state_uses_joint_rows_only(scaler):
    nobody = HumanState(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), NOW)
    d = np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0])
    res = scaler.scale(Q_HOME, d, d, nobody, NOW)
    assert res.alpha == 1.0 and res.min_separation_m == math.inf and res.robot_part == ""


def test_measured_human_speed_only_tightens(scaler, model):
    d = np.array([0.0, 0.0, -1.0, 0.0, 0.0, 0.0])
    caps = model.workspace().capsule_state(Q_HOME)
    tool = model.capsule_names.index("tool")
    v = caps.point_jacobian(np.array([tool]), caps.b_m[tool][None])[0] @ d
    u = v / np.linalg.norm(v)
    p = caps.b_m[tool] + 0.9 * u
    base = scaler.scale(Q_HOME, d * 0.3, d, keypoint(p, 0.05), NOW)
    towards = scaler.scale(Q_HOME, d * 0.3, d, keypoint(p, 0.05, velocity=[-2.5 * u]), NOW)
    away = scaler.scale(Q_HOME, d * 0.3, d, keypoint(p, 0.05, velocity=[2.5 * u]), NOW)
    assert towards.alpha < base.alpha
    assert math.isclose(away.alpha, base.alpha, rel_tol=1e-12)  # a receding person never relaxes the floor


def test_from_config_and_unknown_solver(model):
    cfg = parse_config({"ssm": {"solver": "piqp", "t_react_s": 0.1}, "human": {"max_age_s": 0.05}})
    scaler = SafetyScaler.from_config(model, cfg)
    assert scaler.solver == "piqp" and scaler.params.t_react_s == 0.1 and scaler.rules.max_age_s == 0.05
    assert SafetyScaler.from_config(model, CellConfig()).solver == "closed_form"
    with pytest.raises(ValueError, match="solver"):
        SafetyScaler(model, PARAMS, RULES, solver="cvxgen")


def test_approach_rows_equal_directional_jacobian(scaler, model):
    rng = np.random.default_rng(30)
    kin = model.workspace()
    for _ in range(10):
        q = rng.uniform(-3, 3, 6)
        d = rng.normal(size=6)
        human = HumanState.capsules({"arm": (rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3), 0.05),
                                     "head": (rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3), 0.1)}, NOW)
        rows = scaler.pair_rows(q, d, human)
        caps = kin.capsule_state(q)
        for h in range(2):
            idx = np.arange(caps.a_m.shape[0])
            expected = caps.directional_jacobian(idx, rows.c_robot_m[:, h], rows.normal[:, h]) @ d
            np.testing.assert_allclose(rows.approach_m_s[:, h], expected, atol=1e-12)


# ------------------------------------------------------------------------------ invalid human
@pytest.mark.parametrize(
    "human",
    [
        None,
        keypoint([1.0, 0.0, 0.5], stamp=NOW - 0.5),  # stale
        keypoint([1.0, np.nan, 0.5]),
        keypoint([9.0, 0.0, 0.5]),  # out of the workspace
        HumanState(np.zeros((2, 3)), np.zeros((2, 3)), np.zeros(3), NOW),  # bad shapes
    ],
)
def test_invalid_human_means_alpha_zero(scaler, human):
    d = np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0])
    res = scaler.scale(Q_HOME, d, d, human, NOW)
    assert res.alpha == 0.0 and res.limited_by == "human_invalid" and "human invalid" in res.reason


# ------------------------------------------------------------------------------ properties
joint = st.floats(-3.0, 3.0, allow_nan=False)
qvec = st.lists(joint, min_size=6, max_size=6).map(np.array)
dvec = st.lists(st.floats(-1.5, 1.5, allow_nan=False), min_size=6, max_size=6).map(np.array)
point = st.lists(st.floats(-1.4, 1.4, allow_nan=False), min_size=3, max_size=3).map(np.array)
person = st.lists(st.tuples(point, point, st.floats(0.0, 0.25)), min_size=1, max_size=4)


def make_human(parts, stamp=NOW) -> HumanState:
    return HumanState(np.array([p[0] for p in parts]), np.array([p[1] for p in parts]),
                      np.array([p[2] for p in parts]), stamp)


def independent_rows(model, q, d_cmd, human):
    """Per-pair (approach speed at d_cmd, bound), from FK finite differences and closest points only."""
    kin = model.workspace()
    h = 1e-6
    caps, caps_p, caps_m = kin.capsule_state(q), kin.capsule_state(q + h * d_cmd), kin.capsule_state(q - h * d_cmd)
    dist, lam, _, c_p, c_q = closest_points_segments(caps.a_m[:, None], caps.b_m[:, None], human.a_m[None],
                                                     human.b_m[None])
    sep = np.maximum(dist - caps.radius_m[:, None] - human.radius_m[None, :], 0.0)
    n = (c_q - c_p) / np.maximum(dist, 1e-12)[..., None]

    def points(c):
        return c.a_m[:, None] + lam[..., None] * (c.b_m - c.a_m)[:, None]

    velocity = (points(caps_p) - points(caps_m)) / (2 * h)
    approach = np.einsum("rhk,rhk->rh", n, velocity)
    bound = speed_bound(sep - PARAMS.margin_m, PARAMS.v_human_m_s, PARAMS.a_brake_m_s2, PARAMS.t_react_s)
    return approach, bound, sep, dist - caps.radius_m[:, None] - human.radius_m[None, :]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(qvec, dvec, st.floats(0.0, 1.0), person)
def test_property_alpha_in_range_and_never_faster_than_the_bound(model, q, d, ratio, parts):
    scaler = SafetyScaler(model, PARAMS, RULES)
    human = make_human(parts)
    res = scaler.scale(q, d * ratio, d, human, NOW)
    assert 0.0 <= res.alpha <= 1.0 and not math.isnan(res.alpha)
    assert res.limited_by in LIMITED_BY
    if res.alpha == 0.0:
        return
    approach, bound, _, _ = independent_rows(model, q, res.alpha * d, human)
    approaching = approach >= 0.0
    # No robot point approaches a human point faster than its bound (feasible or not: SSM wins) ...
    assert (approach[approaching] <= bound[approaching] + 1e-6).all()
    # ... and when feasible every row holds, receding ones included.
    if res.feasible:
        assert (approach <= bound + 1e-6).all()
        assert (np.abs(res.alpha * d) <= model.limits.qd_max_rad_s + 1e-9).all()
        assert (np.abs(res.alpha * d - d * ratio) <= model.limits.qdd_max_rad_s2 * PARAMS.t_ctrl_s + 1e-9).all()


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(qvec, dvec, st.integers(0, 8), st.floats(0.0, 1.0), st.floats(0.0, 0.399), st.floats(0.0, 0.15), point)
def test_property_alpha_zero_inside_the_minimum_protective_distance(model, q, d, cap, lam, sep, radius, direction):
    """A human point closer than C + Z_d + Z_r + v_h·t_r to an approaching or still robot part ⇒ α = 0."""
    assume(np.linalg.norm(direction) > 1e-3)
    caps = model.workspace().capsule_state(q)
    p = caps.a_m[cap] + lam * (caps.b_m[cap] - caps.a_m[cap])
    n = direction / np.linalg.norm(direction)
    human = keypoint(p + n * (caps.radius_m[cap] + radius + sep), radius=radius)
    assume(check_human(human, NOW, RULES) is None)  # an invalid human gives α = 0 too, tested below
    scaler = SafetyScaler(model, PARAMS, RULES)
    rows = scaler.pair_rows(q, d, human)
    sep_true = rows.separation_m[:, 0]
    close = sep_true < PARAMS.min_protective_distance_m
    assume(close.any())
    # Make some close pair approaching or tangential: flip the path direction if all of them recede.
    if (rows.approach_m_s[close, 0] < -1e-9).all():
        d = -d
    res = scaler.scale(q, np.zeros(6), d, human, NOW)
    assert res.alpha == 0.0 and res.protective_stop


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(qvec, dvec, person, st.floats(0.01, 0.5))
def test_property_bound_never_increases_as_separation_shrinks(model, q, d, parts, step):
    human = make_human(parts)
    scaler = SafetyScaler(model, PARAMS, RULES)
    rows = scaler.pair_rows(q, d, human)
    r, h = np.unravel_index(np.argmin(rows.separation_m), rows.separation_m.shape)
    assume(not rows.contact[r, h])
    n = rows.normal[r, h]
    shift = min(step, float(rows.separation_m[r, h]))
    closer = HumanState(human.a_m - shift * n, human.b_m - shift * n, human.radius_m, NOW)
    rows2 = scaler.pair_rows(q, d, closer)
    assert rows2.separation_m[r, h] <= rows.separation_m[r, h] + 1e-9
    assert rows2.v_lim_m_s[r, h] <= rows.v_lim_m_s[r, h] + 1e-12


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(qvec, dvec, person, st.sampled_from(["stale", "nan", "outside", "none", "future"]))
def test_property_invalid_human_means_alpha_zero(model, q, d, parts, fault):
    human = make_human(parts)
    if fault == "stale":
        human = make_human(parts, stamp=NOW - RULES.max_age_s - 1e-3)
    elif fault == "future":
        human = make_human(parts, stamp=NOW + RULES.max_age_s + 1e-3)
    elif fault == "nan":
        human = HumanState(np.where(np.arange(3) == 2, np.nan, human.a_m), human.b_m, human.radius_m, NOW)
    elif fault == "outside":
        human = HumanState(human.a_m + np.array([10.0, 0.0, 0.0]), human.b_m, human.radius_m, NOW)
    else:
        human = None
    res = SafetyScaler(model, PARAMS, RULES).scale(q, d, d, human, NOW)
    assert res.alpha == 0.0 and res.limited_by == "human_invalid"


def test_closed_form_and_piqp_scalers_agree(model):
    rng = np.random.default_rng(40)
    cf = SafetyScaler(model, PARAMS, RULES, "closed_form")
    qp = SafetyScaler(model, PARAMS, RULES, "piqp")
    kinds = set()
    for _ in range(300):
        q = rng.uniform(-3, 3, 6)
        d = rng.normal(size=6)
        qd = d * rng.uniform(0, 1)
        parts = [(rng.uniform(-1.5, 1.5, 3), rng.uniform(-1.5, 1.5, 3), rng.uniform(0, 0.2)) for _ in range(3)]
        human = make_human(parts)
        a, b = cf.scale(q, qd, d, human, NOW), qp.scale(q, qd, d, human, NOW)
        cf.reset()
        qp.reset()
        assert a.feasible == b.feasible and a.limited_by == b.limited_by
        assert abs(a.alpha - b.alpha) < 1e-6
        kinds.add(a.limited_by)
    assert {"ssm", "acceleration", "protective_stop"} <= kinds


def test_fast_result_constructor_is_a_real_scaling_result(scaler):
    from cellctl.safety.scaling import _SCALING_FIELDS, ScalingResult

    assert tuple(f.name for f in dataclasses.fields(ScalingResult)) == _SCALING_FIELDS
    res = scaler.scale(Q_HOME, np.zeros(6), np.zeros(6), far_person(), NOW)
    assert isinstance(res, ScalingResult) and res == ScalingResult(**dataclasses.asdict(res))
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.alpha = 0.5


def test_limits_of_the_model_are_used(model):
    lim = dataclasses.replace(default_limits(), qdd_max_rad_s2=np.full(6, 1.0))
    slow = build_ur10e(limits=lim)
    res = SafetyScaler(slow, PARAMS, RULES).scale(Q_HOME, np.zeros(6), np.array([1.0, 0, 0, 0, 0, 0]),
                                                   far_person(), NOW)
    assert math.isclose(res.alpha, 1.0 * PARAMS.t_ctrl_s, rel_tol=1e-12)
