"""The compiled forecast loop gives the Python straightforward forecast's numbers (same kernel, same policy)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cellctl.config import parse_config
from cellctl.loop import model_from_config
from cellctl.planning.path import JointPath
from cellctl.predictor import Forecaster, HumanModelParams, forecast_human
from cellctl.predictor import compiled as C
from cellctl.predictor.scenario import load_scenario
from cellctl.safety import HumanState, SafetyScaler

SCENARIOS = Path(__file__).resolve().parents[2] / "cellctl" / "predictor" / "scenarios"
FAR_0 = (-0.5, -1.2, 1.9, -2.2708, -1.5708, 0.0)
FAR_1 = (0.9, -1.5, 1.6, -1.8, -1.5708, 0.0)
SWEEP_A = (2.5416, -1.2, 1.9, -2.2708, -1.5708, 0.0)
SWEEP_B = (3.7416, -1.2, 1.9, -2.2708, -1.5708, 0.0)
WAYPOINTS = np.array((FAR_0, FAR_1, FAR_0, SWEEP_B, SWEEP_A))


def _body(x, y, v=(0.0, 0.0, 0.0)):
    parts = {"torso": ([x, y, 0.1], [x - 0.07, y, 0.62], 0.2), "head": ([x - 0.02, y, 0.73], [x - 0.02, y, 0.82], 0.12),
             "right_forearm": ([x - 0.18, y - 0.15, 0.35], [x - 0.43, y, 0.15], 0.07)}
    return HumanState.capsules(parts, 0.0, velocity_m_s=np.tile(np.asarray(v, dtype=float), (3, 1)))


def _same(ref, got):
    assert got.extra.get("engine") == "compiled" and "engine" not in ref.extra
    assert got.status == ref.status
    assert got.steps_evaluated == ref.steps_evaluated == ref.steps
    assert got.t_virt_s == pytest.approx(ref.t_virt_s, abs=1e-9)
    assert got.s_final == pytest.approx(ref.s_final, abs=1e-9)
    assert got.delay_s == pytest.approx(ref.delay_s, abs=1e-9)
    assert got.min_alpha == pytest.approx(ref.min_alpha, abs=1e-9)
    assert got.min_separation_m == pytest.approx(ref.min_separation_m, abs=1e-9)
    if ref.fired_at_s is None:
        assert got.fired_at_s is None
    else:
        assert got.fired_at_s == pytest.approx(ref.fired_at_s, abs=1e-9)
    if ref.slowdown is None:
        assert got.slowdown is None
    else:
        a, b = ref.slowdown, got.slowdown
        assert (b.t_virt_s, b.s, b.alpha) == pytest.approx((a.t_virt_s, a.s, a.alpha), abs=1e-9)
        assert (b.robot_part, b.human_part) == (a.robot_part, a.human_part)
        assert b.human is a.human or np.array_equal(b.human.a_m, a.human.a_m)


def _both(config, path, human, s0=0.0, qd0=None, run_to_end=False):
    model = model_from_config(config)
    fc = Forecaster(model, config)
    hf = forecast_human(human, HumanModelParams.from_config(config))
    table = fc.table(path)
    qd0 = np.zeros(6) if qd0 is None else qd0
    ref = fc.run(table, s0, qd0, hf, engine="python", cutoff=False, coarse=False, run_to_end=run_to_end)
    got = fc.run(table, s0, qd0, hf, engine="compiled", run_to_end=run_to_end)
    return ref, got


@pytest.fixture(scope="module")
def path():
    return JointPath.from_waypoints(WAYPOINTS, model_from_config(parse_config({})).limits)


def test_the_path_is_evaluated_as_joint_path_at(path):
    starts, segs, durations = C.path_arrays(path)
    q, dq = np.empty(6), np.empty(6)
    grid = np.concatenate((np.linspace(-0.1, path.duration_s + 0.1, 2001), path.waypoint_s,
                           np.random.default_rng(1).uniform(0.0, path.duration_s, 500)))
    for s in grid:
        C.path_at(s, starts, segs, durations, q, dq)
        ref = path.at(s)
        np.testing.assert_allclose(q, ref.q_rad, rtol=0, atol=1e-12)
        np.testing.assert_allclose(dq, ref.dq_ds, rtol=0, atol=1e-12)


@pytest.mark.parametrize(("model_name", "person", "run_to_end"), [
    ("stationary", _body(1.18, 0.45), False),  # in the way of the sweep: the rule fires
    ("stationary", _body(1.18, 0.45), True),
    ("stationary", _body(2.9, 2.5), True),  # clear: no slowdown
    ("constant_velocity", _body(2.6, 1.35, v=(-0.84, -0.54, 0.0)), True),  # walking in
    ("stationary", _body(0.75, -0.3), True),  # at the base: protective stop, latch
])
def test_same_numbers_as_the_python_straightforward_forecast(path, model_name, person, run_to_end):
    config = parse_config({"predictor": {"human_model": model_name, "horizon_s": 12.0, "cv_horizon_s": 1.6}})
    ref, got = _both(config, path, person, run_to_end=run_to_end)
    _same(ref, got)


def test_same_numbers_from_mid_path_and_other_settings(path):
    config = parse_config({"predictor": {"human_model": "stationary", "t_sim_s": 0.01, "check": "elapsed",
                                         "horizon_s": 6.0, "max_lead_s": 0.5}})
    s0 = 0.4 * path.duration_s
    ref, got = _both(config, path, _body(1.18, 0.45), s0=s0, qd0=path.at(s0).dq_ds * 0.7, run_to_end=True)
    _same(ref, got)


@pytest.mark.parametrize("name", ["blocked_sweep.toml", "clear_sweep.toml", "walk_in.toml"])
def test_same_numbers_on_the_shipped_scenarios(name):
    from cellctl.predictor.scenario import merge_config

    scenario = load_scenario(SCENARIOS / name)
    config = parse_config(merge_config({}, scenario.config))
    path = JointPath.from_waypoints(scenario.waypoints_rad, model_from_config(config).limits)
    s0 = min(max(scenario.s, 0.0), path.duration_s)
    qd0 = scenario.qd_rad_s if scenario.qd_rad_s is not None else (np.zeros(6) if s0 <= 0.0 else path.at(s0).dq_ds)
    for run_to_end in (False, True):
        ref, got = _both(config, path, scenario.person.state_at(0.0), s0=s0, qd0=qd0, run_to_end=run_to_end)
        _same(ref, got)


def test_the_python_pass_where_the_compiled_loop_does_not_apply(path, monkeypatch):
    config = parse_config({"predictor": {"human_model": "stationary", "horizon_s": 3.0}})
    model = model_from_config(config)
    fc = Forecaster(model, config)
    hf = forecast_human(_body(1.18, 0.45), HumanModelParams.from_config(config))
    table = fc.table(path)
    assert fc.engine == "compiled"
    assert fc.run(table, 0.0, np.zeros(6), hf).extra.get("engine") == "compiled"
    assert "engine" not in fc.run(table, 0.0, np.zeros(6), hf, record=True).extra  # a timeline: Python
    fc.scaler = SafetyScaler(model, fc.params, fc.scaler.rules, engine="numpy")
    assert "engine" not in fc.run(table, 0.0, np.zeros(6), hf).extra  # no compiled kernel to share
    with pytest.raises(ValueError, match="predictor.engine"):
        fc.run(table, 0.0, np.zeros(6), hf, engine="fortran")


def test_the_loop_shares_the_scalers_compiled_kernel_without_a_new_signature(path):
    """The loop calls kernels.evaluate with the scaler's own argument types: one specialization, one engine."""
    from cellctl.safety import kernels

    config = parse_config({"predictor": {"human_model": "stationary", "horizon_s": 2.0}})
    fc = Forecaster(model_from_config(config), config)
    hf = forecast_human(_body(1.18, 0.45), HumanModelParams.from_config(config))
    assert fc.run(fc.table(path), 0.0, np.zeros(6), hf).extra.get("engine") == "compiled"
    assert len(kernels.evaluate.signatures) == 1
    assert len(C.forecast_loop.signatures) == 1


def test_the_allocation_free_kernel_is_evaluate_step_for_step():
    """kernels.evaluate_fk_into (the loop's per-step call) writes exactly what kernels.evaluate(use_fk=True) does."""
    from cellctl.safety import kernels as K

    config = parse_config({})
    scaler = SafetyScaler.from_config(model_from_config(config), config)
    model = scaler._k_model
    n_r = (model.shape[0] - K.M_CAPS) // K.N_CAP_COLS
    body, a_local, b_local = np.empty(n_r, dtype=np.int64), np.empty((n_r, 3)), np.empty((n_r, 3))
    radius, inv_len_sq = np.empty(n_r), np.empty(n_r)
    K.unpack_model(model, body, a_local, b_local, radius, inv_len_sq)
    rng = np.random.default_rng(7)
    no_caps = np.zeros((0, K.N_CAPS_COLS))
    kinds = set()
    for trial in range(400):
        n_h = int(rng.integers(0, 4))
        a_h = rng.uniform([-1.5, -1.5, 0.0], [1.5, 1.5, 1.5], (n_h, 3))
        human = K.human_table(a_h, a_h + rng.normal(0.0, 0.2, (n_h, 3)), rng.uniform(0.05, 0.25, n_h),
                              rng.normal(0.0, 0.5, (n_h, 3)) if trial % 2 else None)
        x = np.concatenate((rng.uniform(-3.0, 3.0, 6), rng.normal(0.0, 0.5, 6), rng.normal(0.0, 1.0, 6)))
        if trial % 50 == 3:
            x[int(rng.integers(0, 18))] = np.nan
        latched, has_v = bool(trial % 3 == 0), bool(trial % 2)
        ref, got = np.zeros(K.N_OUT), np.full(K.N_OUT, -7.0)
        ref[:] = got
        K.evaluate(True, x, model, no_caps, human, has_v, latched, ref)
        work = [np.empty((n_r, 3)) for _ in range(4)] + [np.empty(n_r * n_h) for _ in range(5)]
        K.evaluate_fk_into(x, model, body, a_local, b_local, radius, inv_len_sq, *work[:4], human, has_v, latched,
                           *work[4:], got)
        np.testing.assert_array_equal(got, ref)
        kinds.add(int(ref[K.O_KIND]))
    assert {K.KIND_SSM, K.KIND_VELOCITY, K.KIND_PROTECTIVE_STOP, K.KIND_SOLVER_ERROR} <= kinds


def test_the_moving_forecast_tables_are_its_states():
    from cellctl.safety import HumanRules
    from cellctl.safety import kernels as K

    config = parse_config({"predictor": {"human_model": "constant_velocity", "cv_horizon_s": 1.6}})
    rules = HumanRules.from_config(config.human)
    hf = forecast_human(_body(2.6, 1.35, v=(-0.84, -0.54, 0.0)), HumanModelParams.from_config(config))
    tables, has_v, period, last = C.human_tables(hf, rules, 0.0)
    assert hf.moving and tables.shape == (last + 2, 3, K.N_HUMAN_COLS) and has_v.all()
    for i in range(last + 1):
        state = hf.at((i + 0.5) * period)[0]
        np.testing.assert_array_equal(tables[i], K.human_table(state.a_m, state.b_m, state.radius_m,
                                                               state.velocity_m_s))
    held = hf.at(hf.hold_from_s + 1.0)[0]
    np.testing.assert_array_equal(tables[-1], K.human_table(held.a_m, held.b_m, held.radius_m, held.velocity_m_s))
    narrow = parse_config({"human": {"workspace_max_m": [2.0, 2.0, 2.5]}})  # the person starts outside it
    assert C.human_tables(hf, HumanRules.from_config(narrow.human), 0.0) is None  # → the Python pass
