"""The tick: fail-safe human data, a stop on any exception, re-checks before speeding up,
path tracking, the mailbox and the predictor hook."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.backend import BackendError
from cellctl.channels import Channel
from cellctl.config import CellConfig, ConfigError, parse_config
from cellctl.control.state_machine import LoopState
from cellctl.control.tracking import bounded
from cellctl.loop import check_poses
from cellctl.messages import LoopCommand, LoopSnapshot, PredictorWarning
from cellctl.safety.human import HumanState
from cellctl.telemetry import TelemetryReader
from cellctl.testing.double import DoubleBackend
from cellctl.testing.scenes import NobodySource, make_loop

Q0 = np.array([0.0, -1.2, 1.2, -1.57, -1.57, 0.0])
FAR = tuple(Q0 + [1.0, 0, 0, 0, 0, 0])


class Switchable:
    """A human source whose next answer the test chooses."""

    name = "switchable"

    def __init__(self) -> None:
        self.mode = "nobody"
        self.updates = 0
        self.frozen = None

    def poll(self, now_s):
        self.updates += 1
        far = ([3.0, 0.0, 0.0], [3.0, 0.0, 1.0], 0.2)
        if self.mode == "missing":
            return None
        if self.mode == "stale":
            return HumanState.capsules({"torso": far}, now_s - 0.5)
        if self.mode == "nan":
            return HumanState.capsules({"torso": ([np.nan, 0.0, 0.0], [3.0, 0.0, 1.0], 0.2)}, now_s)
        if self.mode == "frozen":  # the tracker stopped publishing: the last sample ages
            return self.frozen
        self.frozen = HumanState.capsules({"torso": far}, now_s)
        return self.frozen


def _moving_loop(source=None, **kwargs):
    backend = DoubleBackend(q0_rad=Q0)
    loop = make_loop(CellConfig(), backend, source or Switchable(), **kwargs)
    loop.submit(LoopCommand("path", 0.0, waypoints_rad=(FAR,), trajectory_id=1))
    loop.run(max_ticks=200)
    assert loop.loop_state == LoopState.MOVING and loop.alpha > 0.5
    return loop, backend


@pytest.mark.parametrize("mode", ["missing", "stale", "nan"])
def test_bad_human_data_stops_the_path_within_one_tick(mode):
    loop, _ = _moving_loop()
    loop.human_source.mode = mode
    loop.tick()
    assert loop.alpha == 0.0 and np.all(loop.qd_cmd == 0.0)
    assert loop.limited_by in ("human_data", "human_invalid")
    assert loop.human_reason.startswith({"missing": "missing", "stale": "stale", "nan": "non-finite"}[mode])
    row = loop.telemetry.row
    assert row[loop.telemetry.layout.index["human_valid"]] == 0.0
    assert loop.accel_cmd == CellConfig().loop.brake_accel_rad_s2 or loop.scaling.accel_overridden


def test_a_tracker_that_stops_publishing_counts_as_stale_after_max_age():
    loop, _ = _moving_loop()
    loop.human_source.mode = "frozen"
    max_age_ticks = round(CellConfig().human.max_age_s / 0.002)
    alphas = []
    for _ in range(max_age_ticks + 2):
        loop.tick()
        alphas.append(loop.alpha)
    assert min(alphas[: max_age_ticks - 1]) > 0.0  # still fresh enough
    assert alphas[-1] == 0.0 and loop.human_reason.startswith("stale")


def test_an_exception_in_the_tick_sends_a_stop_before_it_propagates():
    loop, backend = _moving_loop()

    def broken(*args, **kwargs):
        raise RuntimeError("scaler bug")

    loop.scaler.scale = broken
    stops = backend.stop_calls
    with pytest.raises(RuntimeError, match="scaler bug"):
        loop.tick()
    assert backend.stop_calls == stops + 1
    assert np.all(backend._target == 0.0)


def test_a_lost_link_sends_a_stop_and_raises_backend_error():
    loop, backend = _moving_loop()
    backend.inject("link_drop")
    with pytest.raises(BackendError, match="link lost"):
        loop.tick()
    assert backend.stop_calls == 1


def test_a_non_finite_command_is_never_sent():
    loop, backend = _moving_loop()
    loop.tracker.command = _nan_command  # a path bug: NaN joint velocities
    sent = len(backend.sent)
    with pytest.raises(FloatingPointError):
        loop.tick()
    assert len(backend.sent) == sent and backend.stop_calls == 1


def _nan_command(q):
    from cellctl.control.tracking import TrackingCommand

    nan = np.full(6, np.nan)
    return TrackingCommand(nan, nan, np.zeros(6), np.asarray(q), 1.0)


def test_resume_waits_for_a_fresh_human_sample_before_speeding_up():
    loop, _ = _moving_loop()
    loop.submit(LoopCommand("pause", 0.0))
    loop.run(max_ticks=50)
    loop.human_source.mode = "frozen"  # the sample in hand is older than the resume
    loop.submit(LoopCommand("resume", 0.0))
    loop.run(max_ticks=5)
    assert loop.loop_state == LoopState.MOVING
    assert loop.alpha == 0.0 and loop.limited_by == "recheck"
    loop.human_source.mode = "nobody"  # a new sample arrives
    loop.run(max_ticks=20)
    assert loop.alpha > 0.0 and loop._gate_since is None


def test_recheck_never_lets_alpha_rise_until_a_new_sample():
    loop, _ = _moving_loop()
    loop.human_source.mode = "frozen"
    loop.submit(LoopCommand("recheck", 0.0, detail="I moved"))
    alphas = []
    for _ in range(10):
        loop.tick()
        alphas.append(loop.alpha)
    assert all(b <= a + 1e-12 for a, b in zip(alphas, alphas[1:], strict=False))
    assert any(e.kind == "command" and "recheck" in e.text for e in loop.events)


def test_the_correction_is_bounded_and_keeps_its_direction():
    v = np.array([1.0, -2.0, 0.5, 0.0, 0.0, 0.0])
    out = bounded(v, 0.2)
    assert np.abs(out).max() == pytest.approx(0.2)
    np.testing.assert_allclose(out / np.linalg.norm(out), v / np.linalg.norm(v))
    np.testing.assert_array_equal(bounded(v * 0.01, 0.2), v * 0.01)


def test_tracking_pulls_a_disturbed_arm_back_to_the_path():
    loop, backend = _moving_loop(Switchable())
    backend.q = backend.q + np.array([0.0, 0.05, 0.0, 0.0, 0.0, 0.0])  # someone pushed the arm
    loop.tick()
    correction = loop.tracker.command(backend.q).correction_rad_s
    assert correction[1] == pytest.approx(-CellConfig().loop.max_correction_rad_s)
    loop.run(max_ticks=4000, until=lambda lp: lp.loop_state == LoopState.IDLE)
    np.testing.assert_allclose(backend.q, FAR, atol=0.002)


def test_commands_arrive_through_the_mailbox_and_drops_are_counted():
    mailbox = Channel.create("mb", slots=4, slot_bytes=4096, writers="many")
    try:
        backend = DoubleBackend(q0_rad=Q0)
        loop = make_loop(CellConfig(), backend, NobodySource(), mailbox=mailbox)
        for _ in range(6):
            mailbox.put(LoopCommand("recheck", 0.0))
        mailbox.put(LoopCommand("goto", 0.0, pose_name="home"))  # 7 puts into 4 slots: 3 dropped
        loop.run(max_ticks=3)
        assert loop.loop_state == LoopState.MOVING
        latest = TelemetryReader(loop.telemetry.handle).latest()
        assert latest["mailbox_dropped"] == 3 and latest["commands"] == 4
    finally:
        mailbox.unlink()


def test_snapshots_are_published_at_their_rate_and_warnings_reach_telemetry():
    snapshots = Channel.create("snap", slots=64, slot_bytes=65536)
    warnings = Channel.create("warn", slots=8, slot_bytes=8192, writers="many")
    try:
        config = parse_config({"loop": {"snapshot_rate_hz": 50.0}})
        backend = DoubleBackend(q0_rad=Q0)
        loop = make_loop(config, backend, NobodySource(), snapshots=snapshots, warnings=warnings)
        loop.submit(LoopCommand("path", 0.0, waypoints_rad=(FAR,), trajectory_id=12))
        loop.run(max_ticks=100)  # 0.2 s at 50 Hz: 10 snapshots
        got = snapshots.poll()
        assert len(got) == 10 and all(isinstance(s, LoopSnapshot) for s in got)
        last = got[-1]
        assert last.trajectory_id == 12 and last.state == "moving"
        assert last.waypoints_rad[-1] == pytest.approx(FAR) and len(last.q_rad) == 6
        assert 0.0 < last.s < last.s_end and last.human is not None
        warnings.put(PredictorWarning(12, 2.0, 5.0, 3.0, 1.2, 0.8, 0.1, "tool", "torso", "left", 0.3, "static",
                                      "ask to move", "I will have to slow down near you"))
        loop.run(max_ticks=2)
        latest = TelemetryReader(loop.telemetry.handle).latest()
        assert latest["warnings"] == 1 and latest["last_warning_seconds_lost"] == 3.0
        assert any(e.kind == "warning" and e.data["trajectory_id"] == 12 for e in loop.events)
    finally:
        snapshots.unlink()
        warnings.unlink()


def test_named_poses_are_validated():
    with pytest.raises(ConfigError, match=r"loop.poses_rad.bad: expected 6 finite"):
        check_poses(parse_config({"loop": {"poses_rad": {"bad": [0.0, 1.0]}}}))


def test_the_clock_follows_the_backend():
    virtual = make_loop(CellConfig(), DoubleBackend(q0_rad=Q0), NobodySource())
    paced = make_loop(CellConfig(), DoubleBackend(q0_rad=Q0, paced=True), NobodySource())
    assert (virtual.clock, paced.clock) == ("robot", "monotonic")
    with pytest.raises(ValueError, match="clock must be"):
        make_loop(CellConfig(), DoubleBackend(), NobodySource(), clock="sundial")
