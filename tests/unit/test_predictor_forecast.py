"""One pass of Algorithm 2: the exact skips change nothing, the rule fires where it must, and it ends."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.config import parse_config
from cellctl.loop import model_from_config
from cellctl.planning.path import JointPath
from cellctl.predictor import Forecaster, HumanModelParams, forecast_human
from cellctl.safety import HumanState

SWEEP_A = (2.5416, -1.2, 1.9, -2.2708, -1.5708, 0.0)
SWEEP_B = (3.7416, -1.2, 1.9, -2.2708, -1.5708, 0.0)


def _person(x, y, v=(0.0, 0.0, 0.0)):
    vel = np.array([v, v])
    return HumanState.capsules({"torso": ([x, y, 0.1], [x, y, 0.62], 0.2), "head": ([x, y, 0.73], [x, y, 0.82], 0.12)},
                               0.0, velocity_m_s=vel)


@pytest.fixture(scope="module")
def cell():
    config = parse_config({"predictor": {"horizon_s": 12.0}})
    model = model_from_config(config)
    path = JointPath.from_waypoints(np.array([SWEEP_A, SWEEP_B, SWEEP_A]), model.limits)
    return config, model, path


def _forecast(config, model, path, human, certify=None, **kwargs):
    fc = Forecaster(model, config)
    if certify is not None:
        fc.certify = certify
    hf = forecast_human(human, HumanModelParams.from_config(config))
    kwargs.setdefault("engine", "python")  # these tests are of the Python pass (the reference and its skips)
    return fc.run(fc.table(path), kwargs.pop("s0", 0.0), kwargs.pop("qd0", np.zeros(6)), hf, **kwargs)


@pytest.mark.parametrize(("x", "y"), [(2.9, 2.5), (1.5, 0.6), (1.9, 0.0)])
def test_the_exact_skips_give_the_straightforward_forecast(cell, x, y):
    config, model, path = cell
    fast = _forecast(config, model, path, _person(x, y), run_to_end=True, coarse=False)
    slow = _forecast(config, model, path, _person(x, y), run_to_end=True, coarse=False, cutoff=False)
    assert slow.steps_skipped == 0 and slow.steps_free == 0
    assert fast.status == slow.status == "completed"
    assert abs(fast.t_virt_s - slow.t_virt_s) <= 1.5e-3  # within one 2 ms step
    assert fast.min_alpha == pytest.approx(slow.min_alpha, abs=1e-9)
    assert fast.steps_evaluated < slow.steps_evaluated  # and it did skip
    if x > 2.5:
        assert fast.steps_evaluated <= 2 and fast.t_virt_s == pytest.approx(path.duration_s, abs=2e-3)


@pytest.mark.parametrize("certify", [True, False])
def test_batch_certificates_give_the_straightforward_forecast(cell, certify):
    config, model, path = cell
    person = _person(1.5, 0.0)
    fast = _forecast(config, model, path, person, certify=certify, run_to_end=True, coarse=False, record=True)
    slow = _forecast(config, model, path, person, run_to_end=True, coarse=False, cutoff=False)
    assert (fast.certificates > 0) == certify and (fast.steps_certified > 0) == certify
    assert fast.status == slow.status and abs(fast.t_virt_s - slow.t_virt_s) <= 1.5e-3
    assert fast.fired_at_s == pytest.approx(slow.fired_at_s, abs=2.5e-3)
    assert fast.min_alpha == pytest.approx(slow.min_alpha, abs=1e-9)


def test_the_exact_skips_hold_for_a_walking_person_too(cell):
    _config, model, path = cell
    config = parse_config({"predictor": {"human_model": "constant_velocity", "cv_horizon_s": 1.2}})
    walker = _person(2.5, 0.6, v=(-0.9, 0.0, 0.0))
    fast = _forecast(config, model, path, walker, run_to_end=True, coarse=False)
    slow = _forecast(config, model, path, walker, run_to_end=True, coarse=False, cutoff=False)
    assert fast.status == slow.status == "completed" and fast.human_model == "constant_velocity"
    assert abs(fast.t_virt_s - slow.t_virt_s) <= 1.5e-3 and fast.min_alpha == pytest.approx(slow.min_alpha, abs=1e-9)
    assert slow.t_virt_s > 1.2 * path.duration_s  # the walker does slow the robot
    assert fast.scaler_calls < 0.8 * slow.scaler_calls


def test_a_person_beside_the_path_slows_but_gives_no_warning(cell):
    config, model, path = cell
    r = _forecast(config, model, path, _person(1.9, 0.0))
    assert r.status == "completed" and r.fired_at_s is None
    assert r.min_alpha < 0.8 and 0.0 < r.t_virt_s - r.t_rem_s < r.threshold_s
    assert r.slowdown is not None and r.slowdown.robot_part and r.slowdown.human_part in ("torso", "head")


@pytest.mark.parametrize("check", ["projected", "elapsed"])
def test_a_stuck_alpha_zero_terminates_at_the_threshold(cell, check):
    config, model, path = cell
    config = parse_config({"predictor": {"check": check, "horizon_s": 600.0, "min_loss_s": 3.0}})
    contact = HumanState.capsules({"torso": ([0.74, -0.3, 0.0], [0.74, -0.3, 0.6], 0.2)}, 0.0)  # on the tool
    r = _forecast(config, model, path, contact)
    assert r.status == "warn" and r.min_alpha == 0.0 and r.s_final == 0.0
    threshold = r.threshold_s
    assert threshold == pytest.approx(3.0)
    expected = threshold if check == "projected" else r.t_rem_s + threshold
    assert r.fired_at_s == pytest.approx(expected, abs=2.5e-3)
    assert r.steps_evaluated <= 3 and r.steps_skipped > 1000  # held at the fixed point, not stepped


def test_a_pass_ends_at_the_horizon(cell):
    _config, model, path = cell
    config = parse_config({"predictor": {"horizon_s": 0.5, "min_loss_s": 100.0}})
    contact = HumanState.capsules({"torso": ([0.74, -0.3, 0.0], [0.74, -0.3, 0.6], 0.2)}, 0.0)
    r = _forecast(config, model, path, contact)
    assert r.status == "horizon" and r.t_virt_s == pytest.approx(0.5, abs=2.5e-3) and r.fired_at_s is None


def test_the_forecast_starts_from_the_real_state(cell):
    config, model, path = cell
    s0 = 1.5
    r = _forecast(config, model, path, _person(2.9, 2.5), s0=s0, qd0=path.at(s0).dq_ds)
    assert r.t_rem_s == pytest.approx(path.duration_s - s0)
    assert r.t_virt_s == pytest.approx(r.t_rem_s, abs=2.5e-3) and r.status == "completed"


def test_insensitive_to_the_virtual_step_between_2_and_20_ms(cell):
    _config, model, path = cell
    results = {}
    for step in (0.002, 0.01, 0.02):
        config = parse_config({"predictor": {"t_sim_s": step, "min_loss_s": 100.0}})
        results[step] = _forecast(config, model, path, _person(1.5, 0.6), run_to_end=True)
    base = results[0.002].t_virt_s
    assert base > path.duration_s * 1.2  # a real slowdown
    for step, r in results.items():
        assert r.t_virt_s == pytest.approx(base, rel=0.03), step


def test_coarse_steps_keep_the_verdict_and_the_timing(cell):
    _config, model, path = cell
    config = parse_config({"predictor": {"horizon_s": 8.0}})
    blocked = HumanState.capsules({"torso": ([1.18, 0.35, 0.1], [1.18, 0.35, 0.62], 0.2),
                                   "forearm": ([1.02, 0.22, 0.35], [0.80, 0.35, 0.15], 0.07)}, 0.0)
    fine = _forecast(config, model, path, blocked, coarse=False, record=True)
    coarse = _forecast(config, model, path, blocked, record=True)
    assert fine.status == coarse.status == "warn"
    assert any(p.kind == "coarse" for p in coarse.timeline)
    assert coarse.fired_at_s == pytest.approx(fine.fired_at_s, rel=0.05)
    assert coarse.slowdown.t_virt_s == pytest.approx(fine.slowdown.t_virt_s, abs=2.5e-3)
    assert coarse.scaler_calls < 0.5 * fine.scaler_calls
