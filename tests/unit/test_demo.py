"""``cellctl demo``'s scene: the robot's route, the director's script, the operator's answers, and the
whole story in virtual time (the loop's own tick on the in-process simulator, the predictor with its
default settings), so that the demo's promise — a warning seconds ahead — is checked without processes."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from cellctl.config import CellConfig, ConfigError
from cellctl.demo import DemoActor, DemoDirector, DemoTiming, OperatorToolError, demo_route
from cellctl.loop import model_from_config
from cellctl.messages import LoopEvent
from cellctl.planning.replan import Occupancy, Replanner, ReplanSettings
from cellctl.safety.geometry import capsule_pairs
from sim_backend.operator import Body, DemoStage, LiveOperator, OperatorSource, body_capsules

CONFIG = CellConfig()
MODEL = model_from_config(CONFIG)
ROUTE = demo_route(CONFIG, MODEL)
STAGE = DemoStage.for_area(CONFIG.task.areas[ROUTE.area])


def _occupancy(pose) -> Occupancy:
    a, b = body_capsules(pose, Body())
    return Occupancy(a, b, Body().radii_m())


def test_route_is_reachable_above_the_table_and_clear_of_the_operator_once_they_stepped_back():
    limits = MODEL.limits
    legs = [np.array([ROUTE.park_rad, *ROUTE.fetch_rad]), np.array([ROUTE.fetch_rad[-1], *ROUTE.return_rad])]
    for leg in legs:
        assert ((leg >= limits.q_min_rad) & (leg <= limits.q_max_rad)).all()
    kin = MODEL.workspace()
    tool_down = [kin.tcp_pose(np.array(q))[:3, 2] for q in ROUTE.fetch_rad]
    np.testing.assert_allclose(tool_down, [[0.0, 0.0, -1.0]] * len(tool_down), atol=2e-3)  # picks and puts down
    area_tcp = kin.tcp_pose(np.array(ROUTE.fetch_rad[-1]))[:3, 3]
    np.testing.assert_allclose(area_tcp[:2], CONFIG.task.areas[ROUTE.area][:2], atol=1e-3)
    # every link but the base column and shoulder above the table plane, and the person clear by 0.5 m,
    # all along each straight joint segment (the planner's straight lines), sampled every 0.02 rad
    checker = Replanner(MODEL, ReplanSettings(clearance_m=0.5))
    for pose in (STAGE.stepped_back(), STAGE.leaving(), STAGE.at_shelf()):
        for leg in legs:
            for q0, q1 in zip(leg, leg[1:], strict=False):
                clear, least = checker.segment_clear(q0, q1, _occupancy(pose))
                assert clear, f"segment {q0.round(2)} -> {q1.round(2)}: {least:.2f} m from the person at {pose}"
    # no self-collision: the wrist and the tool stay away from the base column, shoulder and upper arm
    names = MODEL.capsule_names
    hand, body = [names.index(n) for n in ("wrist1", "wrist2", "wrist3", "tool")], [0, 1, 2]
    for leg in legs:
        for q0, q1 in zip(leg, leg[1:], strict=False):
            for w in np.linspace(0.0, 1.0, 25):
                c = kin.capsule_state(q0 + w * (q1 - q0))
                pairs = capsule_pairs(c.a_m[hand], c.b_m[hand], c.radius_m[hand], c.a_m[body], c.b_m[body],
                                      c.radius_m[body])  # fmt: skip
                assert pairs.separation_m.min() > 0.1
    fetch_s, return_s = ROUTE.nominal_s(limits)
    assert fetch_s > 6.0 and return_s > 1.5  # the fetch lasts several seconds: room for a warning that matters


def test_route_names_what_the_config_lacks():
    with pytest.raises(ConfigError, match="task.areas.nowhere"):
        demo_route(CONFIG, MODEL, area="nowhere")


# ---------------------------------------------------------------------------------- the director
class FakeLoop:
    def __init__(self) -> None:
        self.sent = []

    def send(self, command) -> bool:
        self.sent.append(command)
        return True


class FakeConnection:
    """The director's end of the pipe to the operator process."""

    def __init__(self) -> None:
        self.cues, self.replies = [], []

    def send(self, message) -> None:
        self.cues.append(message)

    def poll(self) -> bool:
        return bool(self.replies)

    def recv(self):
        return self.replies.pop(0)


def _state(state: str, previous: str, trajectory_id: int, t: float = 0.0) -> LoopEvent:
    return LoopEvent("state", t, state, f"trajectory {trajectory_id}", {"previous": previous,
                                                                        "trajectory_id": trajectory_id})


def test_director_cues_the_operator_sends_the_legs_and_sends_them_away_when_the_robot_is_held():
    now = [100.0]
    loop, actor, said = FakeLoop(), FakeConnection(), []
    timing = DemoTiming(settle_s=0.5, hold_s=1.5, walk_back_s=0.4)
    director = DemoDirector(loop, ROUTE, actor, timing, say=said.append, limits=MODEL.limits, clock=lambda: now[0])
    idle = {"state": "idle", "alpha": 0.0}
    director.step(idle)
    assert actor.cues == [("station", "comply")] and director.phase == "walking"
    actor.replies.append(("eta", "station", 103.0))
    now[0] = 103.2
    director.step(idle)
    assert not loop.sent  # still settling at the area
    now[0] = 103.6
    director.step(idle)
    director.step(idle)  # the phase changes, then the leg goes out
    assert [c.kind for c in loop.sent] == ["path"] and loop.sent[0].waypoints_rad == ROUTE.fetch_rad
    director.on_event(_state("moving", "idle", 7, t=50.0))
    director.on_event(LoopEvent("warning", 50.1, "moving", "I need to pass", {"trajectory_id": 7,
                                                                             "slowdown_in_s": 5.5}))  # fmt: skip
    actor.replies += [("heard", "p-1", 7, 103.8, "I need to pass"), ("answered", "p-1", 7, "yes", 105.0, ""),
                      ("stepping_back", 7)]  # fmt: skip
    director.step({"state": "moving", "alpha": 1.0})
    first = director.passes[0]
    assert first.fetch_trajectory == 7 and first.warning["slowdown_in_s"] == 5.5
    assert first.answer == "yes" and first.stepped_back and first.answered_s - first.heard_s == pytest.approx(1.2)
    director.on_event(_state("idle", "moving", 7, t=57.2))
    now[0] = 110.0
    director.step(idle)
    assert loop.sent[-1].waypoints_rad == ROUTE.return_rad
    director.on_event(_state("moving", "idle", 8, t=57.3))
    now[0] = 110.5
    director.step({"state": "moving", "alpha": 1.0})  # the robot has left the area: the operator walks back
    assert actor.cues[-1] == ("station", "stay")
    actor.replies.append(("eta", "station", 113.0))
    director.on_event(_state("idle", "moving", 8, t=59.7))
    now[0] = 113.6
    director.step(idle)
    director.step(idle)
    assert loop.sent[-1].waypoints_rad == ROUTE.fetch_rad and director.current.number == 2
    director.on_event(_state("moving", "idle", 9, t=60.0))
    for t in (115.0, 116.0, 116.4):  # held (α < 0.1) for 1.4 s: not yet
        now[0] = t
        director.step({"state": "moving", "alpha": 0.05 if t > 115.0 else 0.5})
    assert actor.cues[-1] == ("station", "stay")
    now[0] = 117.6
    director.step({"state": "moving", "alpha": 0.02})
    assert actor.cues[-1] == ("leave",) and director.current.left_after_hold_s == pytest.approx(1.6)
    assert any("walks away" in line for line in said)
    lines = director.summary_lines()
    assert lines[0].startswith("  pass 1 (trajectory 7): warned 0.10 s after setting off, slowdown predicted in 5.5 s")


def test_director_without_an_operator_fetches_and_returns_in_turn():
    loop = FakeLoop()
    director = DemoDirector(loop, ROUTE, None, DemoTiming(), say=lambda _t: None, clock=lambda: 0.0)
    director.step({"state": "idle", "alpha": 0.0})
    director.on_event(_state("moving", "idle", 1))
    director.on_event(_state("idle", "moving", 1))
    director.step({"state": "idle", "alpha": 0.0})
    assert [c.waypoints_rad for c in loop.sent] == [ROUTE.fetch_rad, ROUTE.return_rad]
    director.on_event(_state("moving", "idle", 2))
    director.on_event(LoopEvent("state", 0.0, "stopping", "stop from rest", {"previous": "moving"}))
    director.on_event(LoopEvent("state", 0.0, "idle", "stopped", {"previous": "stopping"}))
    director.step({"state": "idle", "alpha": 0.0})
    assert len(loop.sent) == 2 and not director.enabled  # stopped from outside: the demo sends no more motions
    assert len(director.passes) == 1 and director.phase == "return"  # the stopped leg does not count as done


def test_director_stops_directing_when_the_run_disables_it():
    loop = FakeLoop()
    director = DemoDirector(loop, ROUTE, FakeConnection(), DemoTiming(), say=lambda _t: None, clock=lambda: 0.0)
    director.enabled = False  # the supervisor is stopping the robot
    director.step({"state": "idle", "alpha": 0.0})
    assert not loop.sent and not director.actor.cues


# ---------------------------------------------------------------------------------- the operator
class FakeTool:
    def __init__(self, fail: bool = False) -> None:
        self.answers, self.fail = [], fail

    def answer(self, prompt_id, answer, utterance=""):
        if self.fail:
            raise OperatorToolError("POST /v1/prompts/p-1/answer: HTTP 409 already answered")
        self.answers.append((prompt_id, answer, utterance))
        return {}


def _drain(actor: DemoActor) -> list[tuple]:
    out = []
    while not actor.outbox.empty():
        out.append(actor.outbox.get_nowait())
    return out


def test_actor_answers_after_its_reaction_time_and_steps_back_only_when_it_complies():
    clock = [10.0]
    tool = FakeTool()
    actor = DemoActor(STAGE, tool, reaction_s=0.0, clock=lambda: clock[0])
    actor.cue(("station", "comply"), 10.0)
    eta = _drain(actor)[0]
    assert eta[:2] == ("eta", "station") and eta[2] > 13.0
    clock[0] = 15.0
    prompt = {"id": "p-1", "trajectory_id": 4, "text": "I need to pass ...", "source": "predictor"}
    actor.hear(prompt, threading.Event())
    actor.hear(prompt, threading.Event())  # the same prompt twice (a repeated poll): one answer
    assert tool.answers == [("p-1", "yes", "Yes, I'm stepping back.")]
    assert [m[0] for m in _drain(actor)] == ["heard", "answered", "stepping_back"]
    assert actor.operator.goal() == STAGE.stepped_back()
    actor.cue(("station", "stay"), 20.0)
    actor.hear({"id": "p-2", "trajectory_id": 6, "text": "...", "source": "predictor"}, threading.Event())
    assert tool.answers[-1][:2] == ("p-2", "no") and actor.operator.goal() == STAGE.working(actor.operator.body)
    failing = DemoActor(STAGE, FakeTool(fail=True), reaction_s=0.0)
    failing.hear({"id": "p-3", "trajectory_id": 1, "source": "predictor"}, threading.Event())
    answered = [m for m in _drain(failing) if m[0] == "answered"][0]
    assert "HTTP 409" in answered[-1]  # reported, not raised


# ---------------------------------------------------------------------------------- the story
def test_the_story_in_virtual_time_warns_seconds_ahead_then_the_operator_steps_back_or_stays():
    """Pass 1: warned as the robot sets off; the operator steps back 1.2 s later; the robot never slows.
    Pass 2: the same warning; the operator stays; the robot slows seconds after the warning, is held,
    and finishes once the operator has walked away. Predictor defaults throughout."""
    from cellctl.predictor.validate import VirtualCell

    operator = LiveOperator(STAGE.working())
    cell = VirtualCell(CONFIG, ROUTE.park_rad, OperatorSource(operator))
    try:
        cell.step()
        t0 = cell.loop.now_s
        scene = lambda: cell.loop.now_s - t0  # noqa: E731
        dt = cell.period_s
        cell.run_until(lambda c: scene() > 0.5, 2.0)
        nominal_s = ROUTE.nominal_s(MODEL.limits)[0]

        def fetch(react_s: float | None, hold_s: float = 1.5):
            cell.submit_path(ROUTE.fetch_rad)
            cell.run_until(lambda c: c.loop.tracker is not None, 1.0)
            tid = cell.loop.tracker.trajectory_id
            warned_s = stepped = held_since = None
            while cell.loop.tracker is not None and scene() < 60.0:
                cell.step()
                if warned_s is None and cell.run.warnings and cell.run.warnings[-1][1].trajectory_id == tid:
                    warned_s = cell.run.warnings[-1][0]
                if react_s is not None and warned_s is not None and not stepped and \
                        cell.loop.now_s >= warned_s + react_s:  # fmt: skip
                    operator.go(scene(), STAGE.stepped_back(), STAGE.step_back_s)
                    stepped = True
                if react_s is None and not stepped:
                    held_since = (held_since or cell.loop.now_s) if cell.loop.alpha < 0.1 else None
                    if held_since is not None and cell.loop.now_s - held_since >= hold_s:
                        operator.walk(scene(), STAGE.leaving(), STAGE.walk_speed_m_s)
                        stepped = True
            warnings = [w for _t, w in cell.run.warnings if w.trajectory_id == tid]
            ticks = cell.run.trajectory_ticks(tid)
            return tid, warnings, warned_s, ticks, len(ticks) * dt

        tid1, warnings, warned_s, ticks, took_s = fetch(react_s=1.2)
        assert len(warnings) == 1 and warnings[0].near_area == ROUTE.area
        assert warnings[0].slowdown_in_s >= 3.0 and not warnings[0].extra.get("late")
        assert warned_s - ticks[0].t_s < 0.2  # at the first forecast, as the robot sets off
        assert min(r.alpha for r in ticks) >= 0.9  # the operator stepped back in time: no slowdown
        assert took_s < nominal_s + 0.2

        operator.walk(scene(), STAGE.working(), STAGE.walk_speed_m_s)  # back to work for pass 2
        cell.submit_path(ROUTE.return_rad)
        cell.run_until(lambda c: scene() > operator.keyframes[-1].t_s + 0.5 and c.loop.tracker is None, 15.0)

        tid2, warnings, warned_s, ticks, took_s = fetch(react_s=None)
        assert tid2 != tid1 and len(warnings) == 1  # a new trajectory re-arms the warning
        slowed_s = cell.run.first_slowdown_s(tid2, 0.9)
        assert slowed_s is not None and slowed_s - warned_s >= 3.0  # the lead: seconds, not tenths
        assert warnings[0].slowdown_in_s >= 3.0
        assert min(r.alpha for r in ticks) < 0.1  # held at a safe distance ...
        assert cell.loop.tracker is None and nominal_s + 2.0 < took_s < nominal_s + 15.0  # ... then done
        assert math.isfinite(took_s)
    finally:
        cell.close()


def test_demo_tokens_come_from_the_environment_or_one_is_made_for_the_run(monkeypatch, tmp_path):
    from cellctl.demo import _demo_tokens

    monkeypatch.delenv("CELLCTL_TOKENS", raising=False)
    monkeypatch.delenv("CELLCTL_TOKEN_FILE", raising=False)
    tokens, printed = _demo_tokens(CONFIG)
    assert printed is not None and tokens == {printed: {"viewer", "operator"}}
    monkeypatch.setenv("CELLCTL_TOKENS", "tok-for-the-hmi-0123456789=viewer")
    tokens, printed = _demo_tokens(CONFIG)
    assert printed is None and tokens == {"tok-for-the-hmi-0123456789": {"viewer"}}
    monkeypatch.setenv("CELLCTL_TOKENS", "short=viewer")
    with pytest.raises(ConfigError, match="voice.tokens.*at least 16 characters"):
        _demo_tokens(CONFIG)
    monkeypatch.delenv("CELLCTL_TOKENS")
    monkeypatch.setenv("CELLCTL_TOKEN_FILE", str(tmp_path / "missing"))
    with pytest.raises(ConfigError, match="cannot read token file"):
        _demo_tokens(CONFIG)
