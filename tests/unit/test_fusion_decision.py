"""The rule from a window and class probabilities to a command, a question or nothing."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.fusion import dataset, grammar
from cellctl.fusion.decision import CLARIFY, COMMAND, NONE, DecisionRules, decide
from cellctl.fusion.time_manager import TimeManager, Window
from cellctl.messages import FusedId, GestureEvent, GestureId, VoiceId, VoiceInput

G, V, F = GestureId, VoiceId, FusedId
AREAS = DecisionRules(known_areas=("left", "center", "right"))


def window(gestures: list = (), voices: list = ()) -> Window:  # type: ignore[assignment]
    """A real closed window: (id, area) pairs stamped 0.1 s apart."""
    tm = TimeManager(window_s=2.0)
    t = 0.0
    for g, area in gestures:
        tm.add(GestureEvent(gesture=g, confidence=0.9, stamp_s=t, area=area))
        t += 0.1
    for v, area in voices:
        tm.add(VoiceInput(command=v, stamp_s=t, area=area))
        t += 0.1
    (w,) = tm.poll(10.0)
    return w


def vote(command: FusedId, p: float = 0.99) -> np.ndarray:
    probs = np.full(len(FusedId), (1.0 - p) / (len(FusedId) - 1))
    probs[int(command)] = p
    return probs


def test_a_defined_window_with_an_agreeing_classifier_is_a_command_with_its_inputs() -> None:
    w = window([(G.POINT_AT, "left")], [(V.PUT_OBJECT_IN_AREA_GESTURE, None)])
    d = decide(w, vote(F.PLACE_OBJECT_POINT_AT), AREAS)
    assert d.kind == COMMAND and d.command is not None
    assert d.command.command == F.PLACE_OBJECT_POINT_AT and d.command.area == "left"
    assert d.command.confidence == pytest.approx(0.99)
    assert d.command.gestures == w.gestures and d.command.voices == w.voices
    assert d.command.stamp_s == w.closed_s


def test_the_voice_area_wins_for_a_named_area_while_pointing() -> None:
    w = window([(G.POINT_AT, "left")], [(V.PUT_OBJECT_IN_GIVEN_AREA, "Right")])
    d = decide(w, vote(F.PLACE_OBJECT_GIVEN_AREA_POINT_AT), AREAS)
    assert d.kind == COMMAND and d.command.area == "right"  # type: ignore[union-attr]


def test_the_last_point_at_area_is_taken() -> None:
    pointing = [(G.POINT_AT, "left"), (G.POINT_AT, "center"), (G.POINT_AT, None)]
    w = window(pointing, [(V.PUT_OBJECT_IN_AREA_GESTURE, None)])
    d = decide(w, vote(F.PLACE_OBJECT_POINT_AT), AREAS)
    assert d.command is not None and d.command.area == "center"


def test_wait_time_carries_its_parsed_duration() -> None:
    d = decide(window([], [(V.WAIT_TIME, "30 seconds")]), vote(F.WAIT_TIME), AREAS)
    assert d.kind == COMMAND and d.command.wait_time_s == 30.0  # type: ignore[union-attr]


@pytest.mark.parametrize(("text", "fragment"), [("soon", "How long"), ("3 hours", "at most 3600")])
def test_an_unclear_or_too_long_wait_is_asked_back(text: str, fragment: str) -> None:
    d = decide(window([], [(V.WAIT_TIME, text)]), vote(F.WAIT_TIME), AREAS)
    assert d.kind == CLARIFY and d.command is None and fragment in d.text
    assert d.clarification.kind == "inform"  # type: ignore[union-attr]


def test_disagreement_or_low_confidence_asks_did_you_mean_the_grammar_command() -> None:
    w = window([], [(V.CAN_GO, None)])
    for probs in (vote(F.USER_MOVED), vote(F.CAN_GO, 0.5)):
        d = decide(w, probs, AREAS)
        assert d.kind == CLARIFY and d.command is None
        assert d.text == "Did you mean: I can go on?"
        assert d.clarification.kind == "confirm" and d.clarification.answer_voice == V.CAN_GO  # type: ignore[union-attr]


@pytest.mark.parametrize(
    ("gestures", "voices", "fragment"),
    [
        ([(G.POINT_AT, None)], [(V.PUT_OBJECT_IN_AREA_GESTURE, None)], "I could not see where you pointed"),
        ([], [(V.PUT_OBJECT_IN_GIVEN_AREA, None)], "Where should I place the object?"),
        ([], [(V.PUT_OBJECT_IN_GIVEN_AREA, "kitchen")], "I do not know the area kitchen"),
    ],
)
def test_a_missing_or_unknown_area_asks_for_the_area(gestures: list, voices: list, fragment: str) -> None:
    w = window(gestures, voices)
    expected = grammar.interpret(w.gesture_ids, w.voice_ids)
    d = decide(w, vote(expected), AREAS)  # type: ignore[arg-type]
    assert d.kind == CLARIFY and fragment in d.text
    assert "Did you mean the left, center or right area?" in d.text
    c = d.clarification
    assert c is not None and c.kind == "elicit" and c.answer_voice == V.PUT_OBJECT_IN_GIVEN_AREA


def test_without_known_areas_any_area_name_is_accepted() -> None:
    d = decide(window([], [(V.PUT_OBJECT_IN_GIVEN_AREA, "box")]), vote(F.PLACE_OBJECT_GIVEN_AREA))
    assert d.kind == COMMAND and d.command.area == "box"  # type: ignore[union-attr]


def test_an_undefined_window_with_one_reading_asks_did_you_mean_it() -> None:
    w = window([(G.POINT_AT, "left")], [(V.PUT_OBJECT_IN_AREA, None)])
    d = decide(w, vote(F.PLACE_OBJECT_POINT_AT), AREAS)  # even a classifier that "agrees" is not enough
    assert d.kind == CLARIFY and d.expected is None
    assert d.text == "Did you mean: place the object where you point (the left area)?"
    c = d.clarification
    assert c is not None and c.kind == "confirm" and c.candidate == F.PLACE_OBJECT_POINT_AT
    assert c.answer_voice == V.PUT_OBJECT_IN_AREA_GESTURE and c.context_gestures == w.gestures


def test_an_undefined_window_with_several_readings_lists_them() -> None:
    w = window([(G.PAUSE, None)], [(V.PUT_OBJECT_IN_GIVEN_AREA, "left")])
    d = decide(w, vote(F.PLACE_OBJECT_GIVEN_AREA), AREAS)
    assert d.kind == CLARIFY
    assert d.text == "Did you mean: place the object in the left area or pause? Please say it again."
    assert d.clarification.kind == "inform"  # type: ignore[union-attr]


def test_bad_probabilities_are_refused() -> None:
    w = window([], [(V.CAN_GO, None)])
    with pytest.raises(ValueError, match="probabilities"):
        decide(w, np.ones(3))
    with pytest.raises(ValueError, match="probabilities"):
        decide(w, np.full(len(FusedId), np.nan))


def _window_of_combo(combo: tuple[int, ...]) -> Window:
    gestures = [(GestureId(g), "left") for g in combo[:2] if g]
    voices = [(VoiceId(v), "30 seconds" if v == V.WAIT_TIME else "left") for v in combo[2:] if v]
    return window(gestures, voices)


def test_no_undefined_combination_becomes_a_command_whatever_the_classifier_says() -> None:
    undefined = [c for c in dataset.all_combinations() if not dataset.is_defined_combo(c)]
    assert len(undefined) == 1205
    motion = sorted(grammar.MOTION_COMMANDS)
    kinds: set[str] = set()
    for i, combo in enumerate(undefined):
        w = _window_of_combo(combo)
        # the classifier's vote does not matter: a confident motion command (each one in turn), the
        # trained answer (no command) and an unsure one
        for probs in (vote(motion[i % len(motion)]), vote(F.EMPTY_COMMAND), vote(FusedId(i % len(FusedId)), 0.3)):
            d = decide(w, probs, AREAS)
            assert d.kind in (CLARIFY, NONE) and d.command is None, (combo, int(np.argmax(probs)))
            kinds.add(d.kind)
    assert kinds == {CLARIFY}  # every undefined window has some reading to ask about
