"""``cellctl predict``: scenario files (scripted, recorded, scene), the printed timeline and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cellctl.cli import main as cellctl_main
from cellctl.predictor.scenario import PersonSource, ScenarioError, load_scenario, parse_scenario

SCENARIOS = Path(__file__).resolve().parents[2] / "cellctl" / "predictor" / "scenarios"
WAYPOINTS = [[2.5416, -1.2, 1.9, -2.2708, -1.5708, 0.0], [3.7416, -1.2, 1.9, -2.2708, -1.5708, 0.0]]


def test_predict_prints_the_timeline_and_the_warning(capsys):
    code = cellctl_main(["predict", str(SCENARIOS / "blocked_sweep.toml"), "--horizon", "4", "--every", "0.5"])
    out = capsys.readouterr().out
    assert code == 0
    assert "T_virt[s]" in out and "verdict: WARN" in out and 'warning: "I need to pass' in out
    assert "until the rule fires" in out


def test_predict_json_for_a_clear_scenario(capsys):
    assert cellctl_main(["predict", str(SCENARIOS / "clear_sweep.toml"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["fired"] is False and out["warning"] is None
    assert out["result"]["status"] == "completed" and out["timeline"][0]["t_virt_s"] == 0.0
    assert abs(out["result"]["t_virt_s"] - out["path"]["duration_s"]) < 0.005


def test_predict_with_the_actual_run(capsys):
    assert cellctl_main(["predict", str(SCENARIOS / "walk_in.toml"), "--actual", "--every", "0"]) == 0
    out = capsys.readouterr().out
    assert "actual run (loop + in-process simulator" in out and "constant_velocity, moving" in out


@pytest.mark.parametrize(("raw", "key"), [
    ({}, "path.waypoints_rad"),
    ({"path": {"waypoints_rad": [[0.0] * 6]}, "person": {"scene": "demo"}}, "at least two"),
    ({"path": {"waypoints_rad": WAYPOINTS}}, "person: missing"),
    ({"path": {"waypoints_rad": WAYPOINTS}, "person": {"parts": [{"a_m": [1, 2]}]}}, "person.parts[0].a_m"),
    ({"path": {"waypoints_rad": WAYPOINTS}, "person": {"scene": "demo", "parts": []}}, "exactly one"),
    ({"path": {"waypoints_rad": WAYPOINTS}, "person": {"scene": "nowhere"}}, "unknown scene"),
    ({"path": {"waypoints_rad": WAYPOINTS, "speed": 2}, "person": {"scene": "demo"}}, "path.speed"),
    ({"path": {"waypoints_rad": WAYPOINTS}, "person": {"samples": [{"t_s": 1.0, "parts": [{"a_m": [1, 0, 0]}]},
                                                                   {"t_s": 0.5, "parts": [{"a_m": [1, 0, 0]}]}]}},
     "increase"),
])
def test_malformed_scenarios_name_the_key(raw, key):
    with pytest.raises(ScenarioError, match=key.replace("[", r"\[").replace("]", r"\]")):
        parse_scenario(raw)


def test_bad_files_exit_2_with_a_message(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("path = [")
    assert cellctl_main(["predict", str(bad)]) == 2
    assert "not valid TOML" in capsys.readouterr().err
    assert cellctl_main(["predict", str(tmp_path / "missing.json")]) == 2
    outside = tmp_path / "outside.json"
    outside.write_text(json.dumps({"path": {"waypoints_rad": [[0.0] * 6, [9.0] + [0.0] * 5]},
                                   "person": {"parts": [{"a_m": [2.0, 2.0, 0.0]}]}}))
    assert cellctl_main(["predict", str(outside)]) == 2
    assert "joint limits" in capsys.readouterr().err
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({"path": {"waypoints_rad": WAYPOINTS}, "person": {"scene": "demo"},
                                 "config": {"predictor": {"t_sim_s": -1}}}))
    assert cellctl_main(["predict", str(wrong)]) == 2
    assert "predictor.t_sim_s" in capsys.readouterr().err


def test_recorded_and_scene_people_replay_in_the_loops_clock():
    rec = parse_scenario({"path": {"waypoints_rad": WAYPOINTS}, "person": {"at_s": 0.5, "samples": [
        {"t_s": 0.0, "parts": [{"name": "torso", "a_m": [2.0, 0.0, 0.0], "b_m": [2.0, 0.0, 1.0]}]},
        {"t_s": 1.0, "parts": [{"name": "torso", "a_m": [1.0, 0.0, 0.0], "b_m": [1.0, 0.0, 1.0]}]}]}})
    state = rec.person.state_at(0.0)
    assert state.a_m[0, 0] == 2.0 and state.velocity_m_s[0] == pytest.approx([-1.0, 0.0, 0.0])
    assert rec.person.state_at(0.6).a_m[0, 0] == 1.0
    source = PersonSource(rec.person, rate_hz=10.0)
    first = source.poll(100.0)
    assert source.poll(100.05) is first and source.poll(100.1) is not first and first.stamp_s == 100.0
    scene = load_scenario(SCENARIOS / "blocked_sweep.toml")
    assert scene.person.kind == "scripted" and np.asarray(scene.waypoints_rad).shape == (3, 6)
    demo = parse_scenario({"path": {"waypoints_rad": WAYPOINTS}, "person": {"scene": "demo", "at_s": 9.0}})
    assert demo.person.state_at(0.0).n_parts == 6
