"""The forecast against the loop's own tick (ControlLoop + the in-process simulator, virtual time).

The loop runs exactly as in ``cellctl run`` (cellctl.loop.ControlLoop with the real SafetyScaler,
``create_backend("sim")``); the predictor service is fed from the loop's snapshot channel after
every tick and answers through its warning channel (:class:`cellctl.predictor.validate.VirtualCell`).
"""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.config import parse_config
from cellctl.planning.path import JointPath
from cellctl.predictor import Forecaster, HumanModelParams, forecast_human
from cellctl.predictor.scenario import PersonSource, ScriptedPerson
from cellctl.predictor.validate import VirtualCell

SWEEP_A = (2.5416, -1.2, 1.9, -2.2708, -1.5708, 0.0)
SWEEP_B = (3.7416, -1.2, 1.9, -2.2708, -1.5708, 0.0)
# far side first (the arm points away from the table for ~3 s), then the swing over to the left area
FAR_0 = (-0.5, -1.2, 1.9, -2.2708, -1.5708, 0.0)
FAR_1 = (0.9, -1.5, 1.6, -1.8, -1.5708, 0.0)
FAR_2 = (-0.2, -1.2, 1.9, -2.2708, -1.5708, 0.0)


def _standing(x, y, velocity=(0.0, 0.0, 0.0), move_s=0.0, reach=None):
    names, r = ["torso", "head"], [0.2, 0.12]
    a, b = [[x, y, 0.1], [x - 0.02, y, 0.73]], [[x - 0.07, y, 0.62], [x - 0.02, y, 0.82]]
    if reach is not None:  # a forearm from in front of the chest to the hand
        names.append("right_forearm")
        a.append([x - 0.18, y - 0.15, 0.35])
        b.append(list(reach))
        r.append(0.07)
    v = np.tile(np.asarray(velocity, dtype=float), (len(names), 1))
    return ScriptedPerson(tuple(names), np.array(a), np.array(b), np.array(r), v, move_s)


def _forecast_from_start(config, cell: VirtualCell, waypoints, person):
    path = JointPath.from_waypoints(np.array(waypoints), cell.model.limits)
    fc = Forecaster(cell.model, config)
    hf = forecast_human(person.state_at(0.0), HumanModelParams.from_config(config))
    return fc.run(fc.table(path), 0.0, np.zeros(6), hf, run_to_end=True)


@pytest.mark.parametrize("case", ["stationary", "constant_velocity"])
def test_the_forecast_duration_matches_the_loop_within_2_percent(case):
    if case == "stationary":
        person = _standing(1.5, 0.6)
        config = parse_config({"predictor": {"min_loss_s": 100.0, "human_model": "stationary"}})
    else:  # walks in at 0.9 m/s for 1.2 s, then stands: exactly what the model with a 1.2 s horizon predicts
        person = _standing(2.5, 0.6, velocity=(-0.9, 0.0, 0.0), move_s=1.2)
        config = parse_config({"predictor": {"min_loss_s": 100.0, "human_model": "constant_velocity",
                                             "cv_horizon_s": 1.2}})
    cell = VirtualCell(config, SWEEP_A, PersonSource(person, config.predictor.human_rate_hz), predictor=False)
    try:
        cell.submit_path([SWEEP_B, SWEEP_A], trajectory_id=5)
        assert cell.run_until(lambda c: c.trajectory_done(5), 20.0)
        actual = cell.run.duration_s(5, cell.period_s)
        forecast = _forecast_from_start(config, cell, [SWEEP_A, SWEEP_B, SWEEP_A], person)
    finally:
        cell.close()
    nominal = forecast.t_rem_s
    assert forecast.status == "completed" and forecast.fired_at_s is None
    assert actual > 1.2 * nominal  # the person really slows the robot
    assert forecast.t_virt_s == pytest.approx(actual, rel=0.02)


def _run_with_predictor(person, config, targets, trajectory_id, max_s):
    cell = VirtualCell(config, targets[0], PersonSource(person, config.predictor.human_rate_hz))
    cell.submit_path(targets[1:], trajectory_id=trajectory_id)
    cell.run_until(lambda c: c.trajectory_done(trajectory_id), max_s)
    return cell


def test_no_warning_when_the_person_stays_clear():
    config = parse_config({"predictor": {"recheck_rate_hz": 4.0}})
    cell = _run_with_predictor(_standing(2.9, 2.5), config, [SWEEP_A, SWEEP_B, SWEEP_A], 8, 6.0)
    try:
        assert cell.trajectory_done(8)
        assert cell.run.warnings == [] and cell.service.stats.warnings == 0
        assert cell.service.stats.forecasts >= 5  # it kept re-checking from the current state
    finally:
        cell.close()


def test_one_early_warning_when_the_person_stands_in_the_path_and_again_after_a_blocked_replan():
    config = parse_config({})
    person = _standing(1.18, 0.45, reach=(0.75, 0.45, 0.15))
    cell = _run_with_predictor(person, config, [FAR_0, FAR_1, FAR_2, SWEEP_B], 21, 5.0)
    try:
        start = cell.run.start_s(21)
        slowdown = cell.run.first_slowdown_s(21, config.predictor.slowdown_alpha)
        assert slowdown is not None and slowdown - start > 2.0  # the loop slows down late in the path ...
        assert len(cell.run.warnings) == 1
        t_warn, warning = cell.run.warnings[0]
        assert warning.trajectory_id == 21
        assert slowdown - t_warn >= config.predictor.min_lead_s  # ... and was warned early enough to matter
        assert warning.slowdown_in_s == pytest.approx(slowdown - warning.stamp_s, abs=0.1)  # and when, correctly
        assert warning.near_area == "left" and warning.suggested_action == "step_back"
        assert warning.robot_part and warning.human_part in ("torso", "head", "right_forearm")
        assert "step back from the left area" in warning.text and not warning.extra["late"]
        assert warning.seconds_lost >= warning.extra["threshold_s"] and warning.min_alpha < 0.5
        forecasts = cell.service.stats.forecasts
        cell.run_until(lambda c: False, 1.0)  # the person stays: snapshots keep coming, no second warning
        assert len(cell.run.warnings) == 1 and cell.service.stats.forecasts == forecasts
        assert cell.service.stats.snapshots > 100
        # re-plan: a new trajectory (new id), also blocked: warned again
        cell.submit_path([FAR_1, SWEEP_B], trajectory_id=22)
        cell.run_until(lambda c: len(c.run.warnings) > 1, 3.0)
        assert [w.trajectory_id for _, w in cell.run.warnings] == [21, 22]
    finally:
        cell.close()
