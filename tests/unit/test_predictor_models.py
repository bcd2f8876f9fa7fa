"""The predicted person (stationary, constant velocity with bounded speed and a hold) and the trigger rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cellctl.config import parse_config
from cellctl.predictor.humans import HumanModelParams, VelocityEstimator, forecast_human
from cellctl.predictor.trigger import TriggerRule
from cellctl.safety import HumanRules, HumanState, check_human


def _person(x=1.5, v=(-0.5, 0.0, 0.0), stamp=3.0):
    vel = np.array([v, v])
    return HumanState.capsules({"torso": ([x, 0.0, 0.1], [x, 0.0, 0.6], 0.2), "hand": ([x - 0.3, 0.1, 0.3],
                                [x - 0.3, 0.1, 0.3], 0.07)}, stamp, velocity_m_s=vel)


def test_stationary_model_holds_the_last_capsules_with_zero_velocity():
    hf = forecast_human(_person(), HumanModelParams("stationary"))
    state, until = hf.at(0.0)
    later, _ = hf.at(12.3)
    assert state is later and until == math.inf and not hf.moving
    assert np.array_equal(state.a_m, _person().a_m) and not state.velocity_m_s.any()
    assert state.stamp_s == 0.0 and check_human(state, 0.0, HumanRules()) is None


def test_constant_velocity_extrapolates_at_the_sample_rate_then_holds():
    params = HumanModelParams("constant_velocity", horizon_s=0.5, max_speed_m_s=1.6, rate_hz=50.0)
    hf = forecast_human(_person(v=(-0.5, 0.0, 0.0)), params)
    s0, u0 = hf.at(0.0)
    s1, u1 = hf.at(0.019)
    s2, u2 = hf.at(0.021)
    assert s0 is s1 and u0 == pytest.approx(0.02) and s2 is not s1 and u2 == pytest.approx(0.04)
    assert s2.a_m[0, 0] == pytest.approx(1.5 - 0.5 * 0.02)
    assert s2.velocity_m_s[0] == pytest.approx([-0.5, 0.0, 0.0])
    held, until = hf.at(0.7)
    assert until == math.inf and held is hf.at(5.0)[0] and hf.hold_from_s == pytest.approx(0.5)
    assert held.a_m[0, 0] == pytest.approx(1.5 - 0.5 * 0.5) and not held.velocity_m_s.any()


def test_constant_velocity_bounds_the_speed_and_stays_in_the_tracked_space():
    params = HumanModelParams("constant_velocity", horizon_s=2.0, max_speed_m_s=1.0, rate_hz=10.0,
                              workspace_max_m=(2.0, 3.0, 2.5))
    hf = forecast_human(_person(x=1.5, v=(3.0, 4.0, 0.0)), params)  # 5 m/s measured
    state, _ = hf.at(0.1)
    assert np.linalg.norm(state.velocity_m_s[0]) == pytest.approx(1.0)
    far, _ = hf.at(10.0)
    assert far.a_m[:, 0].max() <= 2.0 and check_human(far, 0.0, HumanRules(workspace_max_m=(2.0, 3.0, 2.5))) is None


def test_constant_velocity_without_a_velocity_is_stationary_and_an_estimate_can_be_given():
    still = HumanState.capsules({"torso": ([1.5, 0.0, 0.1], [1.5, 0.0, 0.6], 0.2)}, 0.0)
    params = HumanModelParams("constant_velocity")
    assert not forecast_human(still, params).moving
    assert not forecast_human(still, params, velocity_m_s=np.array([[0.03, 0.0, 0.0]])).moving  # noise: standing
    est = VelocityEstimator()
    rng = np.random.default_rng(1)
    for k in range(21):  # walking at -1 m/s, sampled at 20 Hz with 2 cm noise
        x = 1.5 - 0.05 * k + rng.normal(0.0, 0.02)
        moved = HumanState.capsules({"torso": ([x, 0.0, 0.1], [x, 0.0, 0.6], 0.2)}, 0.05 * k)
        v = est.update(moved)
        assert (v is None) == (k == 0)
    assert v[0] == pytest.approx([-1.0, 0.0, 0.0], abs=0.25)
    assert est.update(HumanState.capsules({"head": ([1.0, 0.0, 0.7], [1.0, 0.0, 0.8], 0.1)}, 1.1)) is None  # restart
    hf = forecast_human(moved, params, velocity_m_s=v)
    assert hf.moving and hf.at(0.5)[0].a_m[0, 0] < 1.4
    with pytest.raises(ValueError, match="shape"):
        forecast_human(moved, params, velocity_m_s=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="unknown model"):
        HumanModelParams("kalman")


def test_params_come_from_the_config():
    config = parse_config({"predictor": {"human_model": "constant_velocity", "cv_horizon_s": 0.7}})
    p = HumanModelParams.from_config(config)
    assert p.name == "constant_velocity" and p.horizon_s == 0.7 and p.rate_hz == config.predictor.human_rate_hz


def test_trigger_needs_both_the_relative_and_the_absolute_loss():
    rule = TriggerRule(relative=0.2, min_loss_s=1.0)
    assert rule.loss_threshold_s(10.0) == pytest.approx(2.0)  # relative dominates on a long path
    assert rule.loss_threshold_s(2.0) == pytest.approx(1.0)  # absolute on a short one
    assert not rule.fires(t_virt_s=5.0, delay_s=1.9, t_rem_s=10.0)
    assert rule.fires(t_virt_s=5.0, delay_s=2.01, t_rem_s=10.0)  # projected: certain already
    elapsed = TriggerRule(relative=0.2, min_loss_s=1.0, check="elapsed")
    assert not elapsed.fires(t_virt_s=5.0, delay_s=2.01, t_rem_s=10.0)
    assert elapsed.fires(t_virt_s=12.01, delay_s=2.01, t_rem_s=10.0)
    with pytest.raises(ValueError, match="check"):
        TriggerRule(check="sometimes")


@pytest.mark.parametrize("check", ["projected", "elapsed"])
def test_steps_to_fire_counts_to_the_first_step_past_the_threshold(check):
    rule = TriggerRule(relative=0.2, min_loss_s=1.0, check=check)
    dt, t_rem = 0.002, 3.0
    n = rule.steps_to_fire(0.5, 0.1, t_rem, dt, alpha=0.0)
    threshold = rule.loss_threshold_s(t_rem)
    x0 = 0.1 if check == "projected" else 0.5 - t_rem
    assert x0 + n * dt > threshold and not x0 + (n - 1) * dt > threshold
    assert rule.fires(0.5 + (n + 1) * dt, 0.1 + (n + 1) * dt, t_rem)
    if check == "projected":
        assert rule.steps_to_fire(0.5, 0.1, t_rem, dt, alpha=1.0) > 1 << 40  # never at full speed
    assert rule.lead_ok(3.0) and not TriggerRule(max_lead_s=2.0).lead_ok(3.0) and rule.is_late(0.5)
