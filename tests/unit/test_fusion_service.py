"""FusionService with the shipped model: inputs in, fused commands and prompts out (virtual time)."""

from __future__ import annotations

import dataclasses
import math
import queue
import subprocess
import sys
import threading
import time
from typing import Any

import pytest

from cellctl.config import CellConfig, FusionConfig
from cellctl.fusion import dataset, grammar
from cellctl.fusion.decision import Decision
from cellctl.fusion.model import FusionClassifier
from cellctl.fusion.service import FusionService, queue_source
from cellctl.messages import FusedCommand, FusedId, GestureEvent, GestureId, VoiceId, VoiceInput

G, V, F = GestureId, VoiceId, FusedId
AREAS = ("left", "center", "right")
CONFIG = FusionConfig()  # 2 s window, 0.1 s grace
CLOSE = CONFIG.window_s + CONFIG.grace_s


@pytest.fixture(scope="module")
def classifier() -> FusionClassifier:
    return FusionClassifier.load()


class Cell:
    """A FusionService with recording callbacks."""

    def __init__(self, classifier: FusionClassifier, config: FusionConfig = CONFIG, **kwargs: Any) -> None:
        self.fused: list[FusedCommand] = []
        self.prompts: list[dict[str, Any]] = []
        self.decisions: list[Decision] = []
        self.service = FusionService(
            classifier, config, on_fused=self.fused.append, on_prompt=self.prompts.append,
            on_decision=self.decisions.append, known_areas=AREAS, **kwargs,
        )  # fmt: skip

    def send(self, *items: GestureEvent | VoiceInput, now: float | None = None) -> list:
        for item in items:
            self.service.submit(item)
        return self.service.step(max(i.stamp_s for i in items) if now is None else now)

    def questions(self) -> list[dict[str, Any]]:
        return [p for p in self.prompts if p["type"] == "prompt"]


def point(t: float, area: str | None = "left", g: GestureId = G.POINT_AT) -> GestureEvent:
    return GestureEvent(gesture=g, confidence=0.93, stamp_s=t, area=area, pointing_uncertainty_rad=0.1)


def say(v: VoiceId, t: float, area: str | None = None, source: str = "alexa") -> VoiceInput:
    return VoiceInput(command=v, stamp_s=t, area=area, text="...", source=source)


def test_place_it_there_with_a_point_at_becomes_place_object_point_at_with_its_area(
    classifier: FusionClassifier,
) -> None:
    cell = Cell(classifier)
    gesture = point(100.0, "left")
    voice = say(V.PUT_OBJECT_IN_AREA_GESTURE, 100.6)
    cell.send(gesture)
    cell.send(voice)
    assert cell.service.step(100.0 + CLOSE - 1e-6) == [] and cell.fused == []  # not yet decided
    (decision,) = cell.service.step(100.0 + CLOSE)
    (command,) = cell.fused
    assert command.command == F.PLACE_OBJECT_POINT_AT and command.area == "left"
    assert command.gestures == (gesture,) and command.voices == (voice,)
    assert command.confidence >= CONFIG.confidence_threshold and command.stamp_s == 100.0 + CLOSE
    assert decision.command is command and cell.prompts == []
    assert cell.service.history[-1] is decision


ROW_INPUTS: dict[FusedId, tuple[list[GestureEvent], list[VoiceInput]]] = {
    F.PLACE_OBJECT_GIVEN_AREA: ([], [say(V.PUT_OBJECT_IN_GIVEN_AREA, 0.4, "right")]),
    F.PLACE_OBJECT_GIVEN_AREA_POINT_AT: ([point(0.0, "left")], [say(V.PUT_OBJECT_IN_GIVEN_AREA, 0.4, "center")]),
    F.PLACE_OBJECT_POINT_AT: ([point(0.0, "right")], [say(V.PUT_OBJECT_IN_AREA_GESTURE, 0.4)]),
    F.POINT_AT: ([point(0.0, "center")], []),
    F.STOP: ([point(0.0, None, G.STOP)], []),
    F.PAUSE: ([point(0.0, None, G.PAUSE)], []),
    F.WAIT_TIME: ([], [say(V.WAIT_TIME, 0.0, "30 seconds")]),
}
AREA_OF = {F.PLACE_OBJECT_GIVEN_AREA: "right", F.PLACE_OBJECT_GIVEN_AREA_POINT_AT: "center",
           F.PLACE_OBJECT_POINT_AT: "right", F.POINT_AT: "center"}  # fmt: skip


@pytest.mark.parametrize("command", [c for c in FusedId if c != F.EMPTY_COMMAND])
def test_every_grammar_row_becomes_its_command_end_to_end(classifier: FusionClassifier, command: FusedId) -> None:
    g, v = grammar.ROW_OF[command]
    gestures, voices = ROW_INPUTS.get(command, ([], [say(v, 0.0)]))
    t0 = 50.0
    cell = Cell(classifier)
    items = [dataclasses.replace(i, stamp_s=t0 + i.stamp_s) for i in (*gestures, *voices)]
    # repeated inputs mean the same: send everything twice, 0.5 s later
    items += [dataclasses.replace(i, stamp_s=i.stamp_s + 0.5) for i in items]
    for item in sorted(items, key=lambda i: i.stamp_s):
        cell.send(item)
    cell.service.step(min(i.stamp_s for i in items) + CLOSE)
    assert [c.command for c in cell.fused] == [command] and cell.prompts == []
    assert cell.fused[0].area == AREA_OF.get(command)
    assert cell.fused[0].wait_time_s == (30.0 if command == F.WAIT_TIME else None)


def test_stop_and_pause_take_the_fast_path_and_are_not_sent_twice(classifier: FusionClassifier) -> None:
    cell = Cell(classifier)
    decisions = cell.send(point(10.0, None, G.STOP))
    assert [c.command for c in cell.fused] == [F.STOP] and cell.fused[0].stamp_s == 10.0
    assert decisions[0].command is cell.fused[0]
    cell.service.step(10.0 + CLOSE)  # the window closes as STOP: logged, not sent again
    assert len(cell.fused) == 1 and cell.service.history[-1].command.command == F.STOP  # type: ignore[union-attr]
    assert cell.service.stats["fast_path_not_repeated"] == 1


def test_a_stop_inside_a_place_request_stops_at_once_and_the_request_is_asked_back(
    classifier: FusionClassifier,
) -> None:
    cell = Cell(classifier)
    cell.send(say(V.PUT_OBJECT_IN_GIVEN_AREA, 20.0, "left"))
    cell.send(point(20.5, None, G.STOP))
    assert [c.command for c in cell.fused] == [F.STOP]
    cell.service.step(20.0 + CLOSE)
    assert [c.command for c in cell.fused] == [F.STOP]  # never the place command
    (question,) = cell.questions()
    assert question["text"] == "Did you mean: place the object in the left area or stop? Please say it again."


def test_fast_path_can_be_switched_off(classifier: FusionClassifier) -> None:
    cell = Cell(classifier, dataclasses.replace(CONFIG, fast_stop=False))
    cell.send(point(10.0, None, G.PAUSE))
    assert cell.fused == []
    cell.service.step(10.0 + CLOSE)
    assert [c.command for c in cell.fused] == [F.PAUSE]


def _combo_inputs(combo: tuple[int, ...], t0: float) -> list[GestureEvent | VoiceInput]:
    items: list[GestureEvent | VoiceInput] = []
    t = t0
    for g in combo[:2]:
        if g:
            items.append(point(t, "left", GestureId(g)))
            t += 0.2
    for v in combo[2:]:
        if v:
            items.append(say(VoiceId(v), t, "30 seconds" if v == V.WAIT_TIME else "left"))
            t += 0.2
    return items


def test_no_undefined_combination_ever_becomes_a_motion_command(classifier: FusionClassifier) -> None:
    from cellctl.voice_api.prompts import parse_robot_event  # the voice API's robot-event schema

    cell = Cell(classifier)
    undefined = [c for c in dataset.all_combinations() if not dataset.is_defined_combo(c)]
    t = 1000.0
    for combo in undefined:
        for item in _combo_inputs(combo, t):
            cell.service.submit(item)
        cell.service.step(t + 1.0)
        cell.service.step(t + CLOSE)
        t += 5.0
    # only the safety fast path sends anything: a STOP or PAUSE gesture decided alone, at once
    assert {c.command for c in cell.fused} <= {F.STOP, F.PAUSE}
    assert all(len(c.gestures) == 1 and c.voices == () for c in cell.fused)
    windows = [d for d in cell.decisions if d.window.index >= 0]
    assert len(windows) == len(undefined)
    assert {d.kind for d in windows} == {"clarify"} and all(d.command is None for d in windows)
    assert len(cell.questions()) == len(undefined)
    for prompt in cell.prompts:  # every prompt and cancel is valid for the voice API
        parse_robot_event(prompt, default_expires_s=20.0, areas=AREAS)


def test_a_confirmed_clarification_is_fused_with_the_gesture_that_caused_it(classifier: FusionClassifier) -> None:
    cell = Cell(classifier)
    cell.send(point(5.0, "right"), say(V.PUT_OBJECT_IN_AREA, 5.5))  # "put it in the area": which one?
    cell.service.step(5.0 + CLOSE)
    (question,) = cell.questions()
    assert question == {
        "type": "prompt",
        "kind": "confirm",
        "text": "Did you mean: place the object where you point (the right area)?",
        "expires_s": CONFIG.clarify_expires_s,
        "correlation_id": "fusion:1",
        "expected": ["yes", "no"],
        "answers": {"yes": "PUT_OBJECT_IN_AREA_GESTURE", "no": None},
    }
    assert cell.fused == []
    # the voice API turns "yes" into the answer's voice command
    decisions = cell.send(say(V.PUT_OBJECT_IN_AREA_GESTURE, 9.0, source="prompt-answer"))
    (command,) = cell.fused
    assert command.command == F.PLACE_OBJECT_POINT_AT and command.area == "right"
    assert decisions[0].command is command and cell.service.stats["answers_fused"] == 1
    cell.service.step(30.0)
    assert len(cell.fused) == 1  # the answer opened no window of its own


def test_an_elicited_area_completes_the_command(classifier: FusionClassifier) -> None:
    cell = Cell(classifier)
    cell.send(say(V.PUT_OBJECT_IN_GIVEN_AREA, 5.0, "kitchen"))
    cell.service.step(5.0 + CLOSE)
    (question,) = cell.questions()
    assert question["kind"] == "elicit" and question["expected"] == list(AREAS)
    assert question["text"] == "I do not know the area kitchen. Did you mean the left, center or right area?"
    assert question["answers"] == {"*": "PUT_OBJECT_IN_GIVEN_AREA"}
    cell.send(say(V.PUT_OBJECT_IN_GIVEN_AREA, 8.0, "left", source="prompt-answer"))
    (command,) = cell.fused
    assert command.command == F.PLACE_OBJECT_GIVEN_AREA and command.area == "left"


def test_an_answer_after_the_question_expired_is_an_ordinary_input(classifier: FusionClassifier) -> None:
    cell = Cell(classifier)
    cell.send(point(5.0, "right"), say(V.PUT_OBJECT_IN_AREA, 5.5))
    cell.service.step(5.0 + CLOSE)
    late = 5.0 + CLOSE + CONFIG.clarify_expires_s + 1.0
    cell.service.step(late)
    cell.send(say(V.PUT_OBJECT_IN_AREA_GESTURE, late, source="prompt-answer"))
    assert cell.fused == []  # not fused with the old gesture
    cell.service.step(late + CLOSE)
    assert cell.fused == [] and cell.questions()[-1]["kind"] == "elicit"  # "there" alone: where?


def test_a_new_question_or_a_command_withdraws_the_open_question(classifier: FusionClassifier) -> None:
    cell = Cell(classifier)
    cell.send(point(5.0, "right"), say(V.PUT_OBJECT_IN_AREA, 5.5))
    cell.service.step(5.0 + CLOSE)
    cell.send(say(V.CAN_GO, 10.0))
    cell.service.step(10.0 + CLOSE)
    assert [c.command for c in cell.fused] == [F.CAN_GO]
    assert cell.prompts[-1] == {"type": "cancel", "correlation_id": "fusion:1"}


def test_wait_time_travels_in_seconds(classifier: FusionClassifier) -> None:
    cell = Cell(classifier)
    cell.send(say(V.WAIT_TIME, 1.0, "a minute and a half"))
    cell.service.step(1.0 + CLOSE)
    assert [(c.command, c.wait_time_s) for c in cell.fused] == [(F.WAIT_TIME, 90.0)]


@pytest.mark.parametrize(
    "bad",
    [
        "hello",
        {"gesture": 2},
        VoiceInput(command=VoiceId.CAN_GO, stamp_s=math.nan),
        VoiceInput(command=VoiceId.CAN_GO, stamp_s=0.0),  # 100 s old: stale
        VoiceInput(command=VoiceId.CAN_GO, stamp_s=150.0),  # 50 s in the future
        GestureEvent(gesture=9, confidence=1.0, stamp_s=100.0),  # type: ignore[arg-type]
    ],
)
def test_bad_inputs_are_rejected_and_the_service_keeps_serving(classifier: FusionClassifier, bad: object) -> None:
    cell = Cell(classifier)
    cell.service.submit(bad)  # type: ignore[arg-type]
    assert cell.service.step(100.0) == []
    assert cell.service.stats["rejected"] == 1 and not cell.service.time_manager.is_open
    cell.send(say(V.CAN_GO, 100.0))
    cell.service.step(100.0 + CLOSE)
    assert [c.command for c in cell.fused] == [F.CAN_GO]


def test_a_failing_callback_does_not_stop_the_service(classifier: FusionClassifier) -> None:
    def broken(_command: FusedCommand) -> None:
        raise RuntimeError("consumer bug")

    service = FusionService(classifier, CONFIG, on_fused=broken)
    for t in (0.0, 10.0):
        service.submit(say(V.CAN_GO, t))
        service.step(t + CLOSE)
    assert service.stats["callback_errors"] == 2 and service.stats["decision_command"] == 2


def test_a_full_queue_drops_the_oldest_input(classifier: FusionClassifier) -> None:
    cell = Cell(classifier, dataclasses.replace(CONFIG, queue_slots=4))
    for i in range(6):
        cell.service.submit(say(V.CAN_GO if i < 5 else V.USER_MOVED, 1.0 + 0.01 * i))
    cell.service.step(1.0 + CLOSE)
    assert cell.service.stats["dropped_queue_full"] == 2 and cell.service.stats["inputs"] == 4


def test_sources_are_polled_without_blocking(classifier: FusionClassifier) -> None:
    cell = Cell(classifier)
    q: queue.Queue = queue.Queue()
    cell.service.add_source(queue_source(q))
    q.put(point(3.0, "center"))
    q.put(say(V.PUT_OBJECT_IN_AREA_GESTURE, 3.2))
    cell.service.step(3.5)
    cell.service.step(3.0 + CLOSE)
    assert [(c.command, c.area) for c in cell.fused] == [(F.PLACE_OBJECT_POINT_AT, "center")]


def test_flush_decides_the_open_window(classifier: FusionClassifier) -> None:
    cell = Cell(classifier)
    cell.send(say(V.REPLAN_TRAJECTORY, 1.0))
    cell.service.flush(1.5)
    assert [c.command for c in cell.fused] == [F.REPLAN_TRAJECTORY]


def test_inputs_from_other_threads_are_fused_by_the_background_thread(classifier: FusionClassifier) -> None:
    got = threading.Event()
    fused: list[FusedCommand] = []

    def on_fused(command: FusedCommand) -> None:
        fused.append(command)
        got.set()

    service = FusionService(classifier, dataclasses.replace(CONFIG, window_s=0.2, grace_s=0.05), on_fused=on_fused)
    service.start(period_s=0.005)
    try:
        now = time.monotonic()
        threads = [
            threading.Thread(target=service.submit, args=(point(now, "left"),)),
            threading.Thread(target=service.submit, args=(say(V.PUT_OBJECT_IN_AREA_GESTURE, now + 0.05),)),
        ]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        assert got.wait(timeout=20.0), "no fused command within 20 s"
    finally:
        service.stop()
    assert [(c.command, c.area) for c in fused] == [(F.PLACE_OBJECT_POINT_AT, "left")]
    with pytest.raises(RuntimeError):
        service.start()
        service.start()
    service.stop()


def test_from_config_uses_the_cell_areas_and_the_shipped_model() -> None:
    service = FusionService.from_config(CellConfig())
    assert service.rules.known_areas == ("left", "center", "right")
    assert service.time_manager.window_s == 2.0 and service.time_manager.slots_per_channel == 2


def test_the_service_imports_neither_torch_nor_the_web_stack() -> None:
    code = (
        "import sys, cellctl.fusion.service, cellctl.fusion.decision, cellctl.fusion.grammar;"
        "bad = [m for m in ('torch', 'fastapi', 'uvicorn', 'starlette') if m in sys.modules];"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
