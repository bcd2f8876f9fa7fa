"""``cellctl experiment`` end to end on a short task: every output file, sound figures, honest tables."""

from __future__ import annotations

import csv
import json
import math

import pytest
import scipy.stats

from cellctl.cli import main as cellctl_main
from cellctl.experiment.report import FILES


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    out = tmp_path_factory.mktemp("experiment")
    code = cellctl_main(["experiment", "--participants", "2", "--parts", "1", "--missing", "0", "--seed", "3",
                         "--jobs", "2", "--out", str(out)])  # fmt: skip
    return code, out


def test_two_participants_produce_every_output_file(experiment):
    code, out = experiment
    assert code == 0
    for name in FILES:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert (out / "execution_time.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_runs_are_complete_and_their_figures_are_consistent(experiment):
    _code, out = experiment
    rows = list(csv.DictReader((out / "runs.csv").open()))
    assert sorted((int(r["participant"]), r["mode"]) for r in rows) == [
        (0, "baseline"), (0, "proposed"), (1, "baseline"), (1, "proposed")]
    for r in rows:
        assert r["completed"] == "True", r["error"]
        exec_s, down_s = float(r["exec_time_s"]), float(r["downtime_s"])
        assert 0 < exec_s < 600 and 0 <= down_s <= float(r["robot_motion_s"]) + 1e-6
        assert math.isclose(down_s, float(r["downtime_safety_s"]) + float(r["downtime_held_s"]), abs_tol=1e-6)
        assert int(r["utterances"]) >= 2  # at least "start" and where the part goes, through /alexa
        if r["mode"] == "baseline":
            assert int(r["warnings"]) == 0 and int(r["prompts"]) == int(r["clarifications"])
    orders = {(int(r["participant"]), int(r["order"])) for r in rows}
    assert orders == {(0, 0), (0, 1), (1, 0), (1, 1)}


def test_tables_match_scipy_on_the_same_data(experiment):
    _code, out = experiment
    rows = list(csv.DictReader((out / "runs.csv").open()))
    tables = (out / "tables.md").read_text()
    for key, title in (("exec_time_s", "Execution time"), ("downtime_s", "Robot downtime")):
        groups = [[float(r[key]) for r in rows if r["mode"] == m] for m in ("baseline", "proposed")]
        ref = scipy.stats.f_oneway(*groups)
        section = tables.split(f"### {title}")[1].split("###")[0]
        between = next(line for line in section.splitlines() if line.startswith("| Between Groups"))
        f_text = between.split("|")[5].strip()
        assert float(f_text) == pytest.approx(ref.statistic, rel=2e-3, abs=2e-3)


def test_report_and_metadata_record_the_assumptions_and_seeds(experiment):
    _code, out = experiment
    report = (out / "report.md").read_text()
    for text in ("195.92", "150.17", "69.92", "34.50", "17.065", "10.164", "human model's assumptions",
                 "Robot downtime**", "Where the proposed mode did not help"):
        assert text in report, text
    meta = json.loads((out / "experiment.json").read_text())
    assert meta["seed"] == 3 and meta["participants"] == 2 and meta["control_period_s"] == 0.01
    assert meta["config"]["task"]["sequence"] == ["base_plate"] and "comply_beta" in meta["distributions"]
    assert len(meta["runs"]) == 4 and meta["wall_s"] > 0
    params = list(csv.DictReader((out / "participants.csv").open()))
    assert [int(p["participant"]) for p in params] == [0, 1]


def test_bad_options_are_refused_with_a_message(tmp_path, capsys):
    assert cellctl_main(["experiment", "--parts", "99", "--out", str(tmp_path)]) == 2
    assert "--parts" in capsys.readouterr().err
    assert cellctl_main(["experiment", "--participants", "0", "--out", str(tmp_path)]) == 2
    assert "experiment.participants" in capsys.readouterr().err


def test_downtime_definition_tick_by_tick():
    from types import SimpleNamespace

    from cellctl.control.state_machine import LoopState
    from cellctl.experiment.cell import Metrics
    from cellctl.task.layer import Hold, Phase

    m = Metrics(alpha_down=0.1)
    motion = SimpleNamespace(started=True, pending=False)
    task = SimpleNamespace(phase=Phase.CARRY, motion=motion, hold=None)
    m.tick(1.0, task, LoopState.MOVING, 1.0, False)  # moving at full speed: busy, not down
    m.tick(1.0, task, LoopState.MOVING, 0.05, True)  # crawling for safety: down (safety)
    m.tick(1.0, task, LoopState.IDLE, 0.0, False)  # the motion just ended: neither
    task.hold = Hold.PAUSE
    m.tick(1.0, task, LoopState.PAUSED, 0.0, False)  # paused by the operator: down (held)
    task.hold, motion.pending = Hold.STOP, True
    m.tick(1.0, task, LoopState.IDLE, 0.0, False)  # stopped with the rest of the motion to do: down (held)
    task.hold, motion.pending = Hold.BLOCKED, False
    m.tick(1.0, task, LoopState.MOVING, 0.0, True)  # waiting for the way to clear, under SSM: down (safety)
    task.phase, task.hold = Phase.WAIT_AREA, None
    m.tick(1.0, task, LoopState.IDLE, 0.0, False)  # waiting for the operator's input: not down
    assert (m.downtime_s, m.downtime_safety_s, m.downtime_held_s) == (4.0, 2.0, 2.0)
    assert (m.moving_s, m.waiting_input_s, m.protective_stop_s) == (5.0, 1.0, 2.0)
