"""Snapshots in, one warning per trajectory out; bad input is counted and skipped; the process around it."""

from __future__ import annotations

import time

import numpy as np
import pytest

from cellctl.channels import Channel
from cellctl.config import parse_config
from cellctl.loop import model_from_config
from cellctl.messages import LoopSnapshot, PredictorWarning
from cellctl.planning.path import JointPath
from cellctl.predictor.process import PredictorProcess, run_predictor_process
from cellctl.predictor.service import PredictorService
from cellctl.predictor.warning import WarningParams, nearest_area, warning_text
from cellctl.safety import HumanState

SWEEP_A = (2.5416, -1.2, 1.9, -2.2708, -1.5708, 0.0)
SWEEP_B = (3.7416, -1.2, 1.9, -2.2708, -1.5708, 0.0)
CONFIG = parse_config({"predictor": {"recheck_rate_hz": 2.0, "horizon_s": 6.0}})
MODEL = model_from_config(CONFIG)
WAYPOINTS = (SWEEP_A, SWEEP_B, SWEEP_A)
S_END = JointPath.from_waypoints(np.array(WAYPOINTS), MODEL.limits).duration_s


def _blocking(stamp):
    return HumanState.capsules({"torso": ([1.18, 0.35, 0.1], [1.18, 0.35, 0.62], 0.2),
                                "right_forearm": ([1.02, 0.22, 0.35], [0.80, 0.35, 0.15], 0.07)}, stamp)


def _clear(stamp):
    return HumanState.capsules({"torso": ([2.9, 2.5, 0.1], [2.9, 2.5, 0.62], 0.2)}, stamp)


def _snap(stamp, tid=1, s=0.0, human=None, waypoints=WAYPOINTS, s_end=S_END, state="moving"):
    return LoopSnapshot(stamp, stamp, state, tid, waypoints, s, s_end, SWEEP_A, (0.0,) * 6, 1.0,
                        _blocking(stamp) if human is None else human)


def test_one_warning_per_trajectory_and_a_new_trajectory_rearms():
    service = PredictorService(CONFIG, MODEL)
    first = service.on_snapshot(_snap(10.0))
    assert isinstance(first, PredictorWarning) and first.trajectory_id == 1 and first.stamp_s == 10.0
    assert first.robot_part and first.human_part and first.text.endswith("?")
    for k in range(1, 6):  # the same trajectory: never again, not even re-forecast
        assert service.on_snapshot(_snap(10.0 + k, s=0.001 * k)) is None
    assert service.stats.forecasts == 1 and service.stats.warnings == 1
    again = service.on_snapshot(_snap(20.0, tid=2))
    assert again is not None and again.trajectory_id == 2 and service.stats.trajectories == 2


def test_rechecks_at_the_configured_rate_from_the_current_state():
    service = PredictorService(CONFIG, MODEL)
    for k in range(20):  # 20 Hz snapshots for 1 s, nobody in the way
        assert service.on_snapshot(_snap(5.0 + 0.05 * k, s=0.05 * k, human=_clear(5.0 + 0.05 * k))) is None
    assert service.stats.forecasts == 2  # t = 5.0 and 5.5
    assert service.last_result.s0 == pytest.approx(0.5) and service.last_result.status == "completed"


def test_idle_or_empty_cells_and_bad_input_are_skipped_not_fatal():
    service = PredictorService(CONFIG, MODEL)
    assert service.on_snapshot("garbage") is None
    assert service.on_snapshot(_snap(1.0, state="paused")) is None
    assert service.on_snapshot(_snap(1.0, tid=None)) is None
    nobody = HumanState(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), 2.0)
    assert service.on_snapshot(_snap(2.0, tid=3, human=nobody)) is None
    nan = HumanState.capsules({"torso": ([np.nan, 0.0, 0.0], [1.0, 0.0, 1.0], 0.2)}, 3.0)
    assert service.on_snapshot(_snap(3.0, tid=4, human=nan)) is None
    assert service.on_snapshot(_snap(4.0, tid=5, s_end=S_END + 0.5)) is None  # not the loop's path: not forecast
    assert service.on_snapshot(_snap(5.0, tid=6, waypoints=((9.0,) * 6, SWEEP_B))) is None  # does not plan
    assert service.on_snapshot(_snap(6.0, tid=7, s="nonsense")) is None
    stats = service.stats
    assert stats.bad_snapshots == 2 and stats.unusable_paths == 2 and stats.no_human == 2 and stats.warnings == 0
    assert service.on_snapshot(_snap(7.0, tid=8)) is not None  # and it still serves


def test_warning_content_helpers():
    params = WarningParams.from_config(CONFIG)
    assert nearest_area(np.array([0.62, 0.40, 0.3]), params) == "left"
    assert nearest_area(np.array([2.5, 2.5, 0.0]), params) is None
    text = warning_text("step_back", "left", 3.2, 2.4, at_least=True)
    assert "in about 3 seconds" in text and "at least 2 seconds" in text and "step back from the left area" in text
    assert "wait until I have passed" in warning_text("wait", None, 0.2, 1.0, at_least=False)


def test_the_process_answers_snapshots_with_warnings_through_the_channels():
    snapshots = Channel.create("test-pred-snap", slots=8, slot_bytes=65536)
    warnings = Channel.create("test-pred-warn", slots=8, slot_bytes=16384, writers="many")
    extra = Channel.create("test-pred-events", slots=8, slot_bytes=16384, writers="many")
    proc = PredictorProcess(CONFIG, snapshots, [warnings, extra])
    try:
        proc.start()
        snapshots.put(_snap(100.0, tid=9))
        deadline = time.monotonic() + 60.0
        got = []
        while not got and time.monotonic() < deadline:
            got = warnings.poll()
            time.sleep(0.05)
        assert got and got[0].trajectory_id == 9
        assert extra.poll()[0].trajectory_id == 9
        assert proc.is_alive()
    finally:
        code = proc.stop()
        snapshots.unlink()
        warnings.unlink()
        extra.unlink()
    assert code == 0


def test_run_predictor_process_in_this_process_stops_on_the_event():
    import threading

    snapshots = Channel.create("test-pred-snap2", slots=8, slot_bytes=65536)
    warnings = Channel.create("test-pred-warn2", slots=8, slot_bytes=16384)
    stop = threading.Event()
    thread = threading.Thread(target=run_predictor_process, args=(CONFIG, snapshots, warnings, stop),
                              kwargs={"adjust_priority": False})
    try:
        thread.start()
        snapshots.put("not a snapshot")
        snapshots.put(_snap(50.0, tid=11))
        deadline = time.monotonic() + 30.0
        got = []
        while not got and time.monotonic() < deadline:
            got = warnings.poll()
            time.sleep(0.02)
        assert got and got[0].trajectory_id == 11
    finally:
        stop.set()
        thread.join(10.0)
        snapshots.unlink()
        warnings.unlink()
    assert not thread.is_alive()
