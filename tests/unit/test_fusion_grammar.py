"""The command grammar (reference/fusion.md §3.1), its readings of undefined windows, and durations."""

from __future__ import annotations

import pytest

from cellctl.fusion import grammar
from cellctl.fusion.duration import parse_duration_s
from cellctl.messages import FusedId, GestureId, VoiceId

G, V, F = GestureId, VoiceId, FusedId

# The table, written out independently of cellctl.fusion.grammar (id, gesture id, voice id).
TABLE = [
    (0, 0, 0), (1, 0, 4), (2, 2, 4), (3, 2, 5), (4, 2, 0), (5, 3, 0), (6, 1, 0), (7, 0, 1),
    (8, 0, 2), (9, 0, 6), (10, 0, 7), (11, 0, 8), (12, 0, 9), (13, 0, 10), (14, 0, 11),
]  # fmt: skip


@pytest.mark.parametrize(("command", "g", "v"), TABLE)
def test_every_table_row_is_in_the_grammar(command: int, g: int, v: int) -> None:
    assert grammar.GRAMMAR[(GestureId(g), VoiceId(v))] == FusedId(command)
    assert grammar.interpret([g], [v]) == FusedId(command)
    assert grammar.ROW_OF[FusedId(command)] == (g, v)


def test_the_grammar_has_exactly_the_fifteen_rows_one_per_command() -> None:
    assert len(grammar.GRAMMAR) == 15
    assert sorted(grammar.GRAMMAR.values()) == list(FusedId)


def test_repeats_and_empty_ids_do_not_change_the_meaning() -> None:
    assert grammar.interpret([2, 2, 0, 2], [5, 5]) == F.PLACE_OBJECT_POINT_AT
    assert grammar.interpret([0], [0, 0]) == F.EMPTY_COMMAND


@pytest.mark.parametrize(
    ("gestures", "voices"),
    [
        ([2, 3], []),  # two gestures
        ([], [4, 10]),  # two utterances
        ([0], [3]),  # PUT_OBJECT_IN_AREA: never in the table
        ([0], [5]),  # "there" without pointing
        ([1], [4]),  # pause + place
        ([3], [10]),  # stop + you can go
        ([2], [10]),  # point + you can go
    ],
)
def test_combinations_outside_the_table_are_undefined(gestures: list[int], voices: list[int]) -> None:
    assert grammar.interpret(gestures, voices) is None
    assert not grammar.is_defined(gestures, voices)


def test_motion_and_non_motion_commands_partition_the_commands() -> None:
    assert grammar.MOTION_COMMANDS | grammar.NON_MOTION_COMMANDS == set(FusedId)
    assert not grammar.MOTION_COMMANDS & grammar.NON_MOTION_COMMANDS
    assert {F.STOP, F.PAUSE, F.EMPTY_COMMAND, F.POINT_AT, F.WAIT_FOR_COMMAND} == grammar.NON_MOTION_COMMANDS
    assert F.CAN_GO in grammar.MOTION_COMMANDS and F.PLACE_OBJECT_POINT_AT in grammar.MOTION_COMMANDS


@pytest.mark.parametrize(
    ("gestures", "voices", "expected"),
    [
        ([2], [3], (F.PLACE_OBJECT_POINT_AT,)),  # "put it in the area" + pointing: there
        ([], [3], (F.PLACE_OBJECT_GIVEN_AREA,)),  # no pointing: an area still to be named
        ([], [5], (F.PLACE_OBJECT_POINT_AT,)),  # "there" without a point-at: ask where
        ([2], [10], (F.CAN_GO,)),  # a bare point-at is never offered
        ([1], [4], (F.PLACE_OBJECT_GIVEN_AREA, F.PAUSE)),
        ([2], [4, 10], (F.PLACE_OBJECT_GIVEN_AREA_POINT_AT, F.PLACE_OBJECT_GIVEN_AREA, F.CAN_GO)),
        ([1, 3], [], (F.STOP, F.PAUSE)),
    ],
)
def test_candidates_read_undefined_windows_by_dropping_inputs(
    gestures: list[int], voices: list[int], expected: tuple[FusedId, ...]
) -> None:
    assert grammar.candidates(gestures, voices) == expected


def test_candidates_are_always_defined_rows_built_from_the_inputs() -> None:
    for g1 in range(4):
        for v1 in range(12):
            for v2 in range(12):
                for command in grammar.candidates([g1], [v1, v2]):
                    g, v = grammar.ROW_OF[command]
                    assert command not in (F.EMPTY_COMMAND, F.POINT_AT)
                    assert g in (0, g1) or (g == G.POINT_AT and V.PUT_OBJECT_IN_AREA_GESTURE in (v1, v2))
                    assert v in (0, v1, v2) or V.PUT_OBJECT_IN_AREA in (v1, v2)


def test_phrases_fill_areas_and_durations() -> None:
    assert grammar.phrase(F.PLACE_OBJECT_GIVEN_AREA, area="left") == "place the object in the left area"
    assert grammar.phrase(F.PLACE_OBJECT_GIVEN_AREA) == "place the object in an area you name"
    assert grammar.phrase(F.PLACE_OBJECT_POINT_AT, area="box") == "place the object where you point (the box area)"
    assert grammar.phrase(F.WAIT_TIME, duration="30 seconds") == "wait 30 seconds"


@pytest.mark.parametrize(
    ("text", "seconds"),
    [
        ("30 seconds", 30.0), ("30s", 30.0), ("wait 30 seconds", 30.0), ("thirty seconds", 30.0),
        ("twenty-five seconds", 25.0), ("a minute", 60.0), ("a minute and a half", 90.0),
        ("one and a half minutes", 90.0), ("half an hour", 1800.0), ("1 minute 30 seconds", 90.0),
        ("one minute and thirty seconds", 90.0), ("PT30S", 30.0), ("PT1M30S", 90.0), ("pt2m", 120.0),
        ("90", 90.0), ("2min", 120.0), ("1.5 minutes", 90.0), ("a couple of minutes", 120.0), ("10 ms", 0.01),
    ],
)  # fmt: skip
def test_durations_parse_to_seconds(text: str, seconds: float) -> None:
    assert parse_duration_s(text) == pytest.approx(seconds)


@pytest.mark.parametrize(
    "text",
    [None, "", "banana", "a few seconds", "0 seconds", "-5 seconds", "minutes", "5 5 seconds", "PT", "seconds 30"],
)
def test_unclear_durations_give_none(text: str | None) -> None:
    assert parse_duration_s(text) is None
