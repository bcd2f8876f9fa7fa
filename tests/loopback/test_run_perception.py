"""The perception process's wiring (fusion → loop mailbox, web, supervisor), in process on real channels."""

from __future__ import annotations

import threading
import time

import pytest

from cellctl.channels import Channel
from cellctl.config import CellConfig
from cellctl.messages import FusedCommand, FusedId, GestureEvent, GestureId, LoopCommand, VoiceId, VoiceInput
from cellctl.perception_process import (
    LOOP_KIND_OF,
    Perception,
    PerceptionChannels,
    PerceptionSpec,
    describe_fused,
    loop_commands_for,
)
from cellctl.run import describe_notice


def test_fused_commands_never_relax_the_loop_by_themselves():
    """Only stop, pause and recheck: resume/goto/path would act on a window closed seconds after the words."""
    assert set(LOOP_KIND_OF.values()) <= {"stop", "pause", "recheck"}
    for fused_id in FusedId:
        for command in loop_commands_for(FusedCommand(fused_id, 0.99, 1.0), 2.0):
            assert isinstance(command, LoopCommand) and command.source == "fusion" and command.stamp_s == 2.0
    assert [c.kind for c in loop_commands_for(FusedCommand(FusedId.STOP, 1.0, 0.0), 0.0)] == ["stop"]
    assert [c.kind for c in loop_commands_for(FusedCommand(FusedId.WAIT_FOR_COMMAND, 1.0, 0.0), 0.0)] == ["pause"]
    assert [c.kind for c in loop_commands_for(FusedCommand(FusedId.CAN_GO, 1.0, 0.0), 0.0)] == ["recheck"]
    assert loop_commands_for(FusedCommand(FusedId.PLACE_OBJECT_GIVEN_AREA, 1.0, 0.0, area="left"), 0.0) == []


@pytest.fixture
def perception():
    """The process's object (the shipped fusion model, torch) on real shared-memory channels."""
    channels = PerceptionChannels(
        fusion_in=Channel.create("fusion-in", slots=16, slot_bytes=4096, writers="many"),
        mailbox=Channel.create("mailbox", slots=16, slot_bytes=8192, writers="many"),
        fused=Channel.create("fused", slots=16, slot_bytes=16384, writers="many"),
        robot_events=Channel.create("robot-events", slots=16, slot_bytes=16384, writers="many"),
        notices=Channel.create("notices", slots=16, slot_bytes=8192, writers="many"),
    )
    yield Perception(PerceptionSpec(CellConfig(), channels, parent_pid=0))
    for name in ("fusion_in", "mailbox", "fused", "robot_events", "notices"):
        getattr(channels, name).unlink()


def _drain(perception: Perception) -> None:
    for name in ("mailbox", "fused", "robot_events", "notices"):
        getattr(perception.ch, name).poll()


def test_a_voice_input_becomes_a_fused_command_for_web_loop_and_supervisor(perception):
    _drain(perception)
    now = time.monotonic()
    perception.ch.fusion_in.put(VoiceInput(VoiceId.WAIT_FOR_COMMAND, now, text="wait for my command", source="rest"))
    perception.fusion.step(now + 0.05)  # the input opens the window
    assert perception.ch.fused.poll() == []
    perception.fusion.step(now + CellConfig().fusion.window_s + 0.5)  # the window has closed
    fused = perception.ch.fused.poll()
    assert [f.command for f in fused] == [FusedId.WAIT_FOR_COMMAND]
    assert [v.command for v in fused[0].voices] == [VoiceId.WAIT_FOR_COMMAND]
    assert [(c.kind, c.source) for c in perception.ch.mailbox.poll()] == [("pause", "fusion")]
    notice = perception.ch.notices.poll()[-1]
    assert notice["kind"] == "fused" and notice["loop"] == ["pause"]
    line = describe_notice(notice)
    assert line.startswith("FUSED: WAIT_FOR_COMMAND") and "voice WAIT_FOR_COMMAND" in line and "→ loop pause" in line


def test_a_point_at_with_place_it_there_carries_the_area(perception):
    _drain(perception)
    now = time.monotonic()
    perception.ch.fusion_in.put(VoiceInput(VoiceId.PUT_OBJECT_IN_AREA_GESTURE, now, text="put it there"))
    perception.ch.fusion_in.put(GestureEvent(GestureId.POINT_AT, 0.97, now + 0.3, area="left"))
    perception.fusion.step(now + 0.4)
    perception.fusion.step(now + CellConfig().fusion.window_s + 0.5)
    fused = perception.ch.fused.poll()
    assert [(f.command, f.area) for f in fused] == [(FusedId.PLACE_OBJECT_POINT_AT, "left")]
    assert perception.ch.mailbox.poll() == []  # the task layer's command: nothing the loop does by itself
    assert "→ no loop command" in describe_notice(perception.ch.notices.poll()[-1])
    assert "gesture POINT_AT@left" in describe_fused(fused[0])


def test_a_stop_gesture_reaches_the_loop_before_the_window_closes(perception):
    _drain(perception)
    now = time.monotonic()
    perception.ch.fusion_in.put(GestureEvent(GestureId.STOP, 0.99, now))
    perception.fusion.step(now + 0.01)
    assert [c.kind for c in perception.ch.mailbox.poll()] == ["stop"]
    perception.fusion.step(now + CellConfig().fusion.window_s + 0.5)  # the window closes: not sent twice
    assert perception.ch.mailbox.poll() == []


def test_an_undefined_combination_becomes_a_question_not_a_motion(perception):
    _drain(perception)
    now = time.monotonic()
    perception.ch.fusion_in.put(VoiceInput(VoiceId.PUT_OBJECT_IN_AREA_GESTURE, now, text="put it there"))
    perception.fusion.step(now + 0.05)
    perception.fusion.step(now + CellConfig().fusion.window_s + 0.5)  # no point-at came: where?
    assert perception.ch.fused.poll() == [] and perception.ch.mailbox.poll() == []
    prompts = [e for e in perception.ch.robot_events.poll() if e.get("type") == "prompt"]
    assert prompts and prompts[-1]["text"]
    assert describe_notice(perception.ch.notices.poll()[-1]).startswith("fusion asks: ")


def test_bad_input_on_the_channel_is_rejected_and_fusion_keeps_serving(perception):
    _drain(perception)
    now = time.monotonic()
    perception.ch.fusion_in.put({"not": "an input"})
    perception.ch.fusion_in.put(VoiceInput(VoiceId.CAN_GO, now - 3600.0))  # stale
    rejected = perception.fusion.stats["rejected"]
    perception.step()
    assert perception.fusion.stats["rejected"] == rejected + 2 and perception.step_errors == 0
    perception.ch.fusion_in.put(GestureEvent(GestureId.STOP, 0.99, time.monotonic()))
    perception.step()
    assert [c.kind for c in perception.ch.mailbox.poll()] == ["stop"]


def test_a_bad_landmark_source_fails_the_start_with_its_reason(perception):
    spec = PerceptionSpec(CellConfig(), perception.ch, parent_pid=0, gesture_source="webcam-please")
    with pytest.raises(ValueError, match=r"unknown landmark source 'webcam-please': use camera\[:N\], file:PATH.npz"):
        Perception(spec).start_gestures(threading.Event())
