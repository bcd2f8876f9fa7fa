"""The simulated participant: parameters, per-part plans, behaviour, and its voice and gesture channels."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from cellctl.cell_link import LocalCellLink
from cellctl.config import CellConfig
from cellctl.messages import GestureId, VoiceId
from cellctl.task.scenario import BinInventory, Scenario
from sim_backend.participant import (
    TURN_GAP_S,
    AlexaChannel,
    CellView,
    Distributions,
    GestureChannel,
    Participant,
    ParticipantParams,
    plan_steps,
)

CONFIG = CellConfig()
SCENARIO = Scenario.from_config(CONFIG)
BINS = {k: tuple(v) for k, v in CONFIG.task.bins.items()}
AREAS = {k: tuple(v) for k, v in CONFIG.task.areas.items()}


def test_parameters_are_reproducible_and_inside_their_distributions():
    d = Distributions()
    a = ParticipantParams.draw(3, 42, 3)
    assert a == ParticipantParams.draw(3, 42, 3)
    assert a != ParticipantParams.draw(4, 42, 3) and a != ParticipantParams.draw(3, 43, 3)
    for i in range(30):
        p = ParticipantParams.draw(i, 0, 3)
        assert d.walk_speed_m_s[0] <= p.walk_speed_m_s <= d.walk_speed_m_s[1]
        assert d.glance_interval_s[0] <= p.glance_interval_s <= d.glance_interval_s[1]
        assert 0.0 < p.comply_probability < 1.0 and math.isclose(sum(p.area_weights), 1.0)
    row = a.as_row()
    assert row["participant"] == 3 and isinstance(row["area_weights"], str)


def test_plans_depend_on_seed_participant_and_part_only():
    p = ParticipantParams.draw(1, 5, 3)
    plans = plan_steps(p, 8, SCENARIO.areas, BINS, 5, 0.5)
    assert plans == plan_steps(p, 8, SCENARIO.areas, BINS, 5, 0.5)
    assert plans[:3] == plan_steps(p, 3, SCENARIO.areas, BINS, 5, 0.5)  # part i does not depend on the length
    assert all(pl.area in SCENARIO.areas for pl in plans)
    assert not any(pl.missing for pl in plan_steps(p, 8, SCENARIO.areas, BINS, 5, 0.0))


class FakeVoice:
    """Records what the person says; ``inbox`` holds prompt events for them to hear."""

    def __init__(self, clock) -> None:
        self.clock = clock
        self.sent: list[tuple[float, str, dict]] = []
        self.inbox: list[dict] = []
        self.errors = 0

    def say(self, intent: str, slots=None) -> str:
        self.sent.append((self.clock(), intent, dict(slots or {})))
        return "OK."

    def heard(self) -> list[dict]:
        out, self.inbox = self.inbox, []
        return out

    def intents(self) -> list[str]:
        return [i for _t, i, _s in self.sent]


class World:
    """A participant at a scripted cell: the test sets the task status and steps the clock."""

    def __init__(self, **params) -> None:
        base = ParticipantParams.draw(0, 0, 3)
        fields = dict(forget_probability=0.0, point_probability=0.0, shelf_probability=0.0, intrude_probability=0.0,
                      stop_gesture_probability=0.0, status_question_probability=0.0, glance_interval_s=1.0)
        self.params = dataclasses.replace(base, **{**fields, **params})
        self.plans = plan_steps(self.params, 2, SCENARIO.areas, BINS, 0, 0.0)
        self.now = 100.0
        self.voice = FakeVoice(lambda: self.now)
        self.inventory = BinInventory.full(SCENARIO)
        steps = SCENARIO.steps[:2]
        self.person = Participant(self.params, self.plans, t0_s=self.now, areas=AREAS, bins=BINS,
                                  parts=[s.part for s in steps], part_bins=[s.bin for s in steps],
                                  inventory=self.inventory, voice=self.voice, gestures=None, seed=0, mode="baseline")
        self.task = {"phase": "waiting_start", "step": 0, "hold": None, "trajectory_id": None, "waiting_for": "start"}
        self.loop_state, self.alpha, self.separation = "idle", 1.0, math.inf

    def run(self, seconds: float, dt: float = 0.05) -> None:
        for _ in range(int(round(seconds / dt))):
            self.now += dt
            view = CellView(self.now, dict(self.task), self.loop_state, self.alpha, self.separation, None,
                            {k: list(v) for k, v in self.inventory.on_table.items()})
            self.person.step(view)

    def x(self) -> float:
        return self.person.script.pose_at(self.now - self.person.t0_s).x_m


def test_the_person_walks_to_the_table_starts_and_says_where_the_first_part_goes():
    w = World()
    w.run(12.0)
    assert w.voice.intents()[:2] == ["StartExperimentIntent", "PlaceObjectIntent"]
    assert w.voice.sent[1][2] == {"area": w.plans[0].area}
    assert w.voice.sent[1][0] - w.voice.sent[0][0] >= TURN_GAP_S - 1e-9  # one command per fusion window
    assert abs(w.x() - 1.2) < 0.05  # at the table


def test_a_prompt_to_move_is_answered_and_the_person_steps_back_until_the_robot_has_passed():
    w = World(comply_probability=1.0, glance_interval_s=1e6)
    w.run(12.0)
    w.task.update(phase="carry", trajectory_id=7, waiting_for=None)
    w.loop_state = "moving"
    x_work = w.x()
    w.voice.inbox.append({"type": "prompt.created", "data": {"prompt": {
        "id": "p-1", "kind": "confirm", "dialog": "MoveAway", "text": "I need to pass, can you move?",
        "trajectory_id": 7, "expected": ["yes", "no"]}}})  # fmt: skip
    w.run(0.5)
    assert "AMAZON.YesIntent" not in w.voice.intents()  # the gist of the prompt and the reaction first
    w.run(6.0)
    assert "AMAZON.YesIntent" in w.voice.intents()
    assert w.x() > x_work + 0.4  # stepped back
    w.run(3.0)
    assert w.x() > x_work + 0.4  # still back: the robot is still carrying
    w.task.update(phase="to_bin", step=1, trajectory_id=8)
    w.loop_state = "moving"
    w.run(5.0)
    assert abs(w.x() - x_work) < 0.05  # back at work


def test_a_person_who_does_not_comply_says_they_cannot_move():
    w = World(comply_probability=0.0, glance_interval_s=1e6)
    w.run(12.0)
    w.voice.inbox.append({"type": "prompt.created", "data": {"prompt": {
        "id": "p-1", "kind": "confirm", "dialog": "MoveAway", "text": "Can you move?", "trajectory_id": 7}}})
    w.run(5.0)
    assert w.voice.intents()[-1] == "UserCantMoveIntent"


def test_without_prompts_a_glance_notices_the_held_robot():
    w = World(glance_interval_s=2.0)
    w.run(12.0)
    x_work = w.x()
    w.task.update(phase="carry", trajectory_id=7, waiting_for=None)
    w.loop_state, w.alpha, w.separation = "moving", 0.0, 0.4
    w.run(30.0)
    assert w.person.counters["made_room"] >= 1 and w.x() > x_work + 0.4
    assert "AMAZON.YesIntent" not in w.voice.intents()  # nobody asked


def test_a_forgotten_area_is_given_when_the_robot_is_seen_waiting():
    w = World(glance_interval_s=2.0)
    w.run(12.0)
    n = len(w.voice.sent)
    w.task.update(phase="wait_area", waiting_for="area", step=0)
    w.person.said_destination.discard(0)
    w.run(20.0)
    assert w.voice.sent[n:] and w.voice.sent[n][1] == "PlaceObjectIntent"


def test_the_part_is_picked_up_once_it_lies_on_the_table_and_the_robot_left():
    w = World()
    w.run(12.0)
    part = SCENARIO.steps[0].part
    w.inventory.placed(part, "right", w.now)
    w.task.update(phase="retreat", step=0)
    w.run(5.0)
    assert w.inventory.on_table["right"] == [part]  # the robot is still there
    w.task.update(phase="to_bin", step=1)
    w.run(5.0)
    assert w.inventory.on_table["right"] == []
    assert w.voice.sent[-1][1:] == ("PlaceObjectIntent", {"area": w.plans[1].area})  # where the next one goes


def test_a_missing_part_prompt_sends_the_person_to_refill_the_bin():
    w = World(comply_probability=1.0, glance_interval_s=1e6)
    w.run(12.0)
    step = SCENARIO.steps[0]
    w.inventory.stock[(step.bin, step.part)] = 0
    w.task.update(phase="missing", waiting_for="refill", step=0)
    w.voice.inbox.append({"type": "prompt.created", "data": {"prompt": {
        "id": "p-2", "kind": "confirm", "dialog": "Custom", "text": "The base plate is not in bin a.",
        "correlation_id": "task:missing:0", "expected": ["yes", "no"]}}})  # fmt: skip
    w.run(40.0)
    assert w.inventory.count(step.bin, step.part) == 1
    assert w.voice.intents()[-2:] == ["AMAZON.YesIntent", "CanGoIntent"] or "CanGoIntent" in w.voice.intents()


def test_alexa_channel_goes_through_the_webhook_and_hears_prompts():
    from fastapi.testclient import TestClient

    from cellctl.voice_api.app import create_app

    clock = {"t": 1_767_225_600.0}
    link = LocalCellLink()
    token = "participant-test-token-000001"
    app = create_app(CONFIG, link, tokens={token: {"operator"}}, clock=lambda: clock["t"], monotonic=lambda: 5.0,
                     start_poller=False, environ={})  # fmt: skip
    with TestClient(app, base_url="http://127.0.0.1") as client:
        voice = AlexaChannel(client, token, lambda: clock["t"], manager=app.state.voice.manager)
        reply = voice.say("PlaceObjectIntent", {"area": "left"})
        assert "left" in reply and voice.errors == 0
        (vi,) = link.voice_inputs
        assert vi.command == VoiceId.PUT_OBJECT_IN_GIVEN_AREA and vi.area == "left" and vi.stamp_s == 5.0
        assert voice.heard() == []
        link.push_robot_event({"type": "prompt", "dialog": "MoveAway", "correlation_id": "trajectory:3"})
        app.state.voice.poll_once()
        heard = voice.heard()
        assert [e["type"] for e in heard] == ["prompt.created"] and heard[0]["data"]["prompt"]["dialog"] == "MoveAway"
        voice.say("AMAZON.YesIntent")
        assert link.voice_inputs[-1].command == VoiceId.USER_MOVED
        assert [e["type"] for e in voice.heard()][-1] == "prompt.answered"


def test_gesture_channel_plays_a_clip_through_the_recogniser():
    from cellctl.gestures.recognizer import GestureRecognizer
    from cellctl.gestures.synthetic import Scene

    events = []
    channel = GestureChannel(GestureRecognizer.from_config(CONFIG), Scene.from_config(CONFIG), events.append, seed=1)
    hold0, hold1 = channel.perform(GestureId.STOP, 50.0, (1.25, 0.0))
    assert 50.0 < hold0 < hold1 and channel.busy
    n = len(channel._frames)
    channel.step(50.0 - 0.01)
    assert not events and len(channel._frames) == n  # frames are played as their time comes
    channel.step(hold1 + 5.0)
    assert not channel.busy
    assert GestureId.STOP in [e.gesture for e in events]
    assert all(50.0 <= e.stamp_s <= hold1 + 5.0 for e in events)


@pytest.mark.parametrize("mode", ["baseline", "proposed"])
def test_reaction_streams_are_per_mode_but_reproducible(mode):
    a, b = World(), World()
    a.person = Participant(a.params, a.plans, t0_s=a.now, areas=AREAS, bins=BINS, parts=["base_plate"],
                           part_bins=["bin_a"], inventory=a.inventory, voice=a.voice, mode=mode)
    b.person = Participant(b.params, b.plans, t0_s=b.now, areas=AREAS, bins=BINS, parts=["base_plate"],
                           part_bins=["bin_a"], inventory=b.inventory, voice=b.voice, mode=mode)
    assert [a.person._reaction_s() for _ in range(5)] == [b.person._reaction_s() for _ in range(5)]
    assert np.isfinite(a.person._glance_gap())
