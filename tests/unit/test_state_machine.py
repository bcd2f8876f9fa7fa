"""The loop's state machine: the transition table, and the loop driving it from commands."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from cellctl.config import CellConfig
from cellctl.control.state_machine import ALLOWED, IllegalTransition, LoopState, StateMachine
from cellctl.messages import LoopCommand
from cellctl.testing.double import DoubleBackend
from cellctl.testing.scenes import NobodySource, make_loop

S = LoopState
EXPECTED = {
    (S.IDLE, S.MOVING), (S.IDLE, S.FAULT),
    (S.MOVING, S.PAUSED), (S.MOVING, S.STOPPING), (S.MOVING, S.IDLE), (S.MOVING, S.FAULT),
    (S.PAUSED, S.MOVING), (S.PAUSED, S.STOPPING), (S.PAUSED, S.FAULT),
    (S.STOPPING, S.IDLE), (S.STOPPING, S.FAULT),
    (S.FAULT, S.IDLE), (S.FAULT, S.MOVING),
}  # fmt: skip
Q0 = np.array([0.0, -1.2, 1.2, -1.57, -1.57, 0.0])
FAR = tuple(Q0 + [1.0, 0, 0, 0, 0, 0])


@pytest.mark.parametrize(("source", "target"), list(itertools.product(S, S)))
def test_every_pair_of_states_is_allowed_or_refused_as_tabled(source, target):
    sm = StateMachine(source)
    if source == target:
        assert sm.to(target, "self") is False and sm.transitions == 0
    elif (source, target) in EXPECTED:
        assert sm.to(target, "ok") is True
        assert (sm.state, sm.reason, sm.transitions) == (target, "ok", 1)
    else:
        with pytest.raises(IllegalTransition, match=f"{source.name.lower()} → {target.name.lower()}"):
            sm.to(target, "bad")
        assert sm.state == source


def test_the_table_is_the_documented_one():
    assert {(a, b) for a, targets in ALLOWED.items() for b in targets} == EXPECTED


def _loop(**backend_options):
    backend = DoubleBackend(q0_rad=Q0, **backend_options)
    return make_loop(CellConfig(), backend, NobodySource()), backend


def _cmd(kind: str, **kw) -> LoopCommand:
    return LoopCommand(kind, 0.0, source="test", **kw)


def _states(loop) -> list[tuple[str, str]]:
    return [(e.data.get("previous"), e.state) for e in loop.events if e.kind == "state"]


def test_goto_moves_and_ends_idle_at_the_pose():
    loop, backend = _loop()
    loop.submit(_cmd("goto", pose_name="home"))
    loop.run(max_ticks=5000, until=lambda lp: lp.ticks > 3 and lp.loop_state == S.IDLE)
    assert _states(loop) == [("idle", "moving"), ("moving", "idle")]
    home = CellConfig().loop.poses_rad["home"]
    np.testing.assert_allclose(backend.q, home, atol=CellConfig().loop.path_end_tolerance_rad)


def test_pause_stops_at_once_and_resume_continues_the_same_path():
    loop, backend = _loop()
    loop.submit(_cmd("path", waypoints_rad=(FAR,), trajectory_id=3))
    loop.run(max_ticks=150)
    assert loop.loop_state == S.MOVING and loop.alpha > 0
    s_before = loop.tracker.s
    loop.submit(_cmd("pause"))
    loop.run(max_ticks=1)
    assert loop.loop_state == S.PAUSED
    assert loop.alpha == 0.0 and np.all(loop.qd_cmd == 0.0)  # in the tick that read the command
    loop.run(max_ticks=200)
    assert loop.loop_state == S.PAUSED and np.abs(backend.qd).max() < 1e-9  # held, never resumes alone
    assert loop.tracker.s == pytest.approx(s_before, abs=0.01)
    loop.submit(_cmd("resume"))
    loop.run(max_ticks=3000, until=lambda lp: lp.loop_state == S.IDLE)
    assert _states(loop) == [("idle", "moving"), ("moving", "paused"), ("paused", "moving"), ("moving", "idle")]
    np.testing.assert_allclose(backend.q, FAR, atol=0.002)


def test_stop_drops_the_path_and_comes_to_rest():
    loop, backend = _loop()
    loop.submit(_cmd("path", waypoints_rad=(FAR,)))
    loop.run(max_ticks=150)
    loop.submit(_cmd("stop"))
    loop.run(max_ticks=1)
    assert loop.loop_state == S.STOPPING and loop.tracker is None and np.all(loop.qd_cmd == 0.0)
    assert loop.accel_cmd == CellConfig().loop.brake_accel_rad_s2
    loop.run(max_ticks=500, until=lambda lp: lp.loop_state == S.IDLE)
    assert loop.loop_state == S.IDLE and np.abs(backend.qd).max() < CellConfig().loop.rest_speed_rad_s
    loop.submit(_cmd("resume"))  # nothing to resume
    loop.run(max_ticks=50)
    assert loop.loop_state == S.IDLE


def test_a_robot_fault_needs_an_unlock_and_a_resume():
    loop, backend = _loop()
    loop.submit(_cmd("path", waypoints_rad=(FAR,), trajectory_id=9))
    loop.run(max_ticks=150)
    backend.inject("protective_stop")
    loop.run(max_ticks=2)
    assert loop.loop_state == S.FAULT
    assert "protective stop" in [e for e in loop.events if e.kind == "state"][-1].text
    loop.submit(_cmd("goto", pose_name="home"))
    loop.run(max_ticks=2)
    assert any(e.kind == "rejected" and "while fault" in e.text for e in loop.events)
    backend.unlock_protective_stop()
    loop.run(max_ticks=300)
    assert loop.loop_state == S.FAULT  # the robot can move again, but the loop waits for a resume
    loop.submit(_cmd("resume"))
    loop.run(max_ticks=3000, until=lambda lp: lp.loop_state == S.IDLE)
    assert _states(loop)[-2:] == [("fault", "moving"), ("moving", "idle")]
    np.testing.assert_allclose(backend.q, FAR, atol=0.002)


def test_a_fault_while_stopping_resumes_to_idle():
    loop, backend = _loop()
    loop.submit(_cmd("path", waypoints_rad=(FAR,)))
    loop.run(max_ticks=150)
    loop.submit(_cmd("stop"))
    loop.run(max_ticks=1)
    backend.inject("protective_stop")
    loop.run(max_ticks=2)
    assert loop.loop_state == S.FAULT
    backend.unlock_protective_stop()
    loop.submit(_cmd("resume"))
    loop.run(max_ticks=2)
    assert loop.loop_state == S.IDLE


def test_unknown_and_malformed_commands_are_rejected_and_the_loop_goes_on():
    loop, _ = _loop()
    loop.submit(_cmd("dance"))
    loop.submit("not a command")
    loop.submit(_cmd("goto", pose_name="nowhere"))
    loop.submit(_cmd("path", waypoints_rad=((1.0, 2.0),)))
    loop.submit(_cmd("path", waypoints_rad=((0.0, 0.0, 9.0, 0.0, 0.0, 0.0),)))
    loop.run(max_ticks=10)
    texts = [e.text for e in loop.events if e.kind == "rejected"]
    assert len(texts) == 5
    assert "unknown command 'dance'" in texts[0]
    assert "unknown pose 'nowhere' (known: home, zero)" in texts[2]
    assert "waypoint 0 must be 6 finite joint positions" in texts[3]
    assert "outside the joint limits" in texts[4]
    assert loop.loop_state == S.IDLE
