"""The command grammar of reference/fusion.md §3.1: which gesture/voice pair means which fused command.

A window's content is reduced to the *distinct* non-empty ids per channel (a repeated input means
the same as one). It is **defined** when each channel holds at most one distinct id and the pair
is a row of the table; anything else is undefined and never becomes a command by itself (see
:mod:`cellctl.fusion.decision`). No torch here: the task layer may import this module.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from types import MappingProxyType

from cellctl.messages import FusedId, GestureId, VoiceId

G, V, F = GestureId, VoiceId, FusedId

# (gesture, voice) -> fused command: the 15 rows of reference/fusion.md §3.1, in table order.
GRAMMAR: Mapping[tuple[GestureId, VoiceId], FusedId] = MappingProxyType(
    {
        (G.NO_GESTURE, V.NULL): F.EMPTY_COMMAND,
        (G.NO_GESTURE, V.PUT_OBJECT_IN_GIVEN_AREA): F.PLACE_OBJECT_GIVEN_AREA,
        (G.POINT_AT, V.PUT_OBJECT_IN_GIVEN_AREA): F.PLACE_OBJECT_GIVEN_AREA_POINT_AT,
        (G.POINT_AT, V.PUT_OBJECT_IN_AREA_GESTURE): F.PLACE_OBJECT_POINT_AT,
        (G.POINT_AT, V.NULL): F.POINT_AT,
        (G.STOP, V.NULL): F.STOP,
        (G.PAUSE, V.NULL): F.PAUSE,
        (G.NO_GESTURE, V.EXPERIMENT_START): F.START_EXPERIMENT,
        (G.NO_GESTURE, V.MOVED_OBJECT): F.OBJECT_MOVED,
        (G.NO_GESTURE, V.USER_MOVED): F.USER_MOVED,
        (G.NO_GESTURE, V.USER_CANT_MOVE): F.USER_CANT_MOVE,
        (G.NO_GESTURE, V.REPLAN_TRAJECTORY): F.REPLAN_TRAJECTORY,
        (G.NO_GESTURE, V.WAIT_FOR_COMMAND): F.WAIT_FOR_COMMAND,
        (G.NO_GESTURE, V.CAN_GO): F.CAN_GO,
        (G.NO_GESTURE, V.WAIT_TIME): F.WAIT_TIME,
    }
)

# fused command -> its (gesture, voice) row; each command has exactly one row
ROW_OF: Mapping[FusedId, tuple[GestureId, VoiceId]] = MappingProxyType({c: gv for gv, c in GRAMMAR.items()})

# Commands that make the robot no faster and start no motion: empty, point-at alone (the
# experiment nodes ignore it), stop, pause, wait for a command. Every other command can start,
# resume or redirect motion (WAIT_TIME resumes after the wait, USER_CANT_MOVE leads to a re-plan).
NON_MOTION_COMMANDS: frozenset[FusedId] = frozenset(
    {F.EMPTY_COMMAND, F.POINT_AT, F.STOP, F.PAUSE, F.WAIT_FOR_COMMAND}
)
MOTION_COMMANDS: frozenset[FusedId] = frozenset(set(FusedId) - NON_MOTION_COMMANDS)

# Commands that need a target area, and where it comes from.
AREA_FROM_VOICE: frozenset[FusedId] = frozenset({F.PLACE_OBJECT_GIVEN_AREA, F.PLACE_OBJECT_GIVEN_AREA_POINT_AT})
AREA_FROM_POINT_AT: frozenset[FusedId] = frozenset({F.PLACE_OBJECT_POINT_AT})

# How a command reads in a clarification question ("Did you mean: <phrase>?"); see phrase().
PHRASES: Mapping[FusedId, str] = MappingProxyType(
    {
        F.EMPTY_COMMAND: "nothing",
        F.PLACE_OBJECT_GIVEN_AREA: "place the object in {the_area}",
        F.PLACE_OBJECT_GIVEN_AREA_POINT_AT: "place the object in {the_area}",
        F.PLACE_OBJECT_POINT_AT: "place the object where you point{at_area}",
        F.POINT_AT: "point at an area",
        F.STOP: "stop",
        F.PAUSE: "pause",
        F.START_EXPERIMENT: "start the task",
        F.OBJECT_MOVED: "you moved the object",
        F.USER_MOVED: "you moved away",
        F.USER_CANT_MOVE: "you cannot move",
        F.REPLAN_TRAJECTORY: "find another way",
        F.WAIT_FOR_COMMAND: "wait for your command",
        F.CAN_GO: "I can go on",
        F.WAIT_TIME: "wait {duration}",
    }
)


def distinct_nonzero(ids: Iterable[int]) -> tuple[int, ...]:
    """The distinct non-zero ids in order of first appearance (0 = empty)."""
    seen: list[int] = []
    for i in ids:
        i = int(i)
        if i != 0 and i not in seen:
            seen.append(i)
    return tuple(seen)


def interpret(gesture_ids: Iterable[int], voice_ids: Iterable[int]) -> FusedId | None:
    """The fused command the grammar gives a window's inputs, or ``None`` if it is undefined.

    Repeats and empty ids (0) are ignored; two different ids on one channel are undefined.
    """
    gestures, voices = distinct_nonzero(gesture_ids), distinct_nonzero(voice_ids)
    if len(gestures) > 1 or len(voices) > 1:
        return None
    g = GestureId(gestures[0]) if gestures else GestureId.NO_GESTURE
    v = VoiceId(voices[0]) if voices else VoiceId.NULL
    return GRAMMAR.get((g, v))


def is_defined(gesture_ids: Iterable[int], voice_ids: Iterable[int]) -> bool:
    return interpret(gesture_ids, voice_ids) is not None


def candidates(gesture_ids: Iterable[int], voice_ids: Iterable[int]) -> tuple[FusedId, ...]:
    """Defined commands an undefined window may have meant, most specific first.

    Every table row whose gesture and voice are each either absent or one of the window's inputs
    (dropping inputs), plus two readings of place requests that lack their other half: voice 3
    (PUT_OBJECT_IN_AREA, never in the table) is "there" with a point-at and a named area still
    to be given without one; voice 5 ("there") without a point-at offers row 3, whose missing
    pointing target is then asked for. EMPTY_COMMAND and a bare POINT_AT do nothing and are never
    offered. Rows that use both channels come first.
    """
    gestures = set(distinct_nonzero(gesture_ids)) | {0}
    voices = set(distinct_nonzero(voice_ids))
    pointing = GestureId.POINT_AT in gestures
    if VoiceId.PUT_OBJECT_IN_AREA in voices:
        voices.discard(VoiceId.PUT_OBJECT_IN_AREA)
        voices.add(VoiceId.PUT_OBJECT_IN_AREA_GESTURE if pointing else VoiceId.PUT_OBJECT_IN_GIVEN_AREA)
    if VoiceId.PUT_OBJECT_IN_AREA_GESTURE in voices and not pointing:
        gestures.add(GestureId.POINT_AT)
    voices.add(0)
    found: list[tuple[int, int, FusedId]] = []
    for (g, v), command in GRAMMAR.items():
        if g in gestures and v in voices and command not in (FusedId.EMPTY_COMMAND, FusedId.POINT_AT):
            if g == GestureId.POINT_AT and not pointing and v != VoiceId.PUT_OBJECT_IN_AREA_GESTURE:
                continue  # the point-at was only assumed for "there"
            both = int(g != 0) + int(v != 0)
            found.append((-both, list(GRAMMAR).index((g, v)), command))
    return tuple(command for *_k, command in sorted(found))


def phrase(command: FusedId, area: str | None = None, duration: str | None = None) -> str:
    """``command`` as words for a question, e.g. "place the object in the left area"."""
    text = PHRASES[command]
    return text.format(
        the_area=f"the {area} area" if area else "an area you name",
        at_area=f" (the {area} area)" if area else "",
        duration=duration or "for a while",
    )
