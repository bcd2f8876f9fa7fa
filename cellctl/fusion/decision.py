"""From a closed window and the classifier's probabilities to a command, a question, or nothing.

The rule for what the grammar does not define (reference/fusion.md §2.3 and R9):

1. **Grammar check first.** The window's distinct ids per channel are looked up in the table of
   §3.1. An *undefined* window (two different ids on one channel, or a pair that is no row) never
   becomes a command, whatever the network says. The operator is asked instead, with the rows
   that can be read from the window (:func:`cellctl.fusion.grammar.candidates`): one reading →
   "Did you mean: <it>?" (yes/no); several → "Did you mean: <a> or <b>? Please say it again.";
   none → "no command" (logged only; with the current table every real window has a reading).
2. **The classifier must agree.** A defined window becomes its command only if the network's
   arg-max is that same command with a probability of at least ``confidence_threshold``
   (0.8, reference §10); otherwise the operator is asked "Did you mean: <the grammar's command>?".
   The network is trained to give EMPTY_COMMAND for undefined windows too, so either alone would
   refuse them; both must say yes for a command to go out.
3. **Arguments.** A command that needs an area or a duration gets it from the window's inputs
   (voice area for rows 1–2, the last point-at area that hit an area for row 3, the parsed
   duration for WAIT_TIME). A missing or unknown area asks "Where should I place the object? Did
   you mean the left, center or right area?"; an unreadable or too long duration asks again.

So only a defined window with an agreeing, confident classifier and complete arguments moves
anything; every other path ends in a question or in nothing. Questions use the voice API's prompt
kinds (``confirm``, ``elicit``, ``inform``); see :class:`Clarification`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cellctl.fusion import grammar
from cellctl.fusion.duration import parse_duration_s
from cellctl.fusion.time_manager import Window
from cellctl.messages import FusedCommand, FusedId, GestureEvent, GestureId, VoiceId, VoiceInput

COMMAND, CLARIFY, NONE = "command", "clarify", "none"


@dataclass(frozen=True)
class DecisionRules:
    confidence_threshold: float = 0.8
    known_areas: tuple[str, ...] | None = None  # None: any area name is accepted
    max_wait_s: float = 3600.0


@dataclass(frozen=True)
class Clarification:
    """A question for the operator, in the voice API's prompt kinds.

    ``confirm``: a yes/no question about one ``candidate``; a "yes" comes back as a VoiceInput
    with ``answer_voice`` and is fused with the ``context`` inputs. ``elicit``: the candidate lacks
    an area; the spoken area comes back as PUT_OBJECT_IN_GIVEN_AREA. ``inform``: several readings
    (or a duration to repeat); the operator says the command again.
    """

    kind: str  # "confirm" | "elicit" | "inform"
    text: str
    candidate: FusedId | None = None
    answer_voice: VoiceId | None = None
    context_gestures: tuple[GestureEvent, ...] = ()
    context_voices: tuple[VoiceInput, ...] = ()


@dataclass(frozen=True)
class Decision:
    """What one window came to. ``command`` is set for COMMAND, ``clarification`` for CLARIFY."""

    kind: str  # COMMAND | CLARIFY | NONE
    window: Window
    predicted: FusedId  # the classifier's arg-max
    confidence: float  # its probability
    expected: FusedId | None  # the grammar's command; None = undefined
    command: FusedCommand | None = None
    candidates: tuple[FusedId, ...] = ()
    clarification: Clarification | None = None
    reason: str = ""

    @property
    def text(self) -> str:
        return self.clarification.text if self.clarification else ""


def voice_area(window: Window) -> str | None:
    """The area named by the last PUT_OBJECT_IN_GIVEN_AREA utterance of the window."""
    for voice in reversed(window.voices):
        if voice.command == VoiceId.PUT_OBJECT_IN_GIVEN_AREA and voice.area and voice.area.strip():
            return voice.area.strip().lower()
    return None


def point_at_area(window: Window) -> str | None:
    """The area of the last point-at gesture of the window whose ray hit one."""
    for gesture in reversed(window.gestures):
        if gesture.gesture == GestureId.POINT_AT and gesture.area:
            return gesture.area.strip().lower()
    return None


def wait_text(window: Window) -> str | None:
    for voice in reversed(window.voices):
        if voice.command == VoiceId.WAIT_TIME:
            return voice.area or voice.text or None
    return None


def decide(window: Window, probs: np.ndarray, rules: DecisionRules = DecisionRules()) -> Decision:  # noqa: B008
    """Apply the module's rule to one closed window."""
    probs = np.asarray(probs, dtype=float)
    if probs.shape != (len(FusedId),) or not np.all(np.isfinite(probs)):
        raise ValueError(f"expected {len(FusedId)} finite class probabilities, got shape {probs.shape}")
    predicted = FusedId(int(np.argmax(probs)))
    confidence = float(probs[predicted])
    expected = grammar.interpret(window.gesture_ids, window.voice_ids)
    base = {"window": window, "predicted": predicted, "confidence": confidence, "expected": expected}
    inputs = describe_inputs(window)
    if expected is None:
        options = grammar.candidates(window.gesture_ids, window.voice_ids)
        reason = f"undefined combination {inputs}"
        if not options:
            return Decision(NONE, reason=reason, **base)
        return Decision(CLARIFY, candidates=options, clarification=_ask(options, window, rules), reason=reason, **base)
    if expected == FusedId.EMPTY_COMMAND:
        return Decision(NONE, reason=f"empty window {inputs}", **base)
    if predicted != expected or confidence < rules.confidence_threshold:
        if predicted != expected:
            reason = f"classifier gave {predicted.name} ({confidence:.2f}), grammar gives {expected.name} for {inputs}"
        else:
            reason = f"{expected.name} at confidence {confidence:.2f} < {rules.confidence_threshold:.2f}"
        ask = _ask((expected,), window, rules)
        return Decision(CLARIFY, candidates=(expected,), clarification=ask, reason=reason, **base)
    area, wait_s, problem = _arguments(expected, window, rules)
    if problem is not None:
        reason = f"{expected.name}: {problem.text}"
        return Decision(CLARIFY, candidates=(expected,), clarification=problem, reason=reason, **base)
    command = FusedCommand(
        command=expected,
        confidence=confidence,
        stamp_s=window.closed_s,
        area=area,
        wait_time_s=wait_s,
        gestures=window.gestures,
        voices=window.voices,
    )
    return Decision(COMMAND, command=command, reason=f"{expected.name} from {inputs}", **base)


def describe_inputs(window: Window) -> str:
    g = ",".join(GestureId(i).name for i in grammar.distinct_nonzero(window.gesture_ids)) or "-"
    v = ",".join(VoiceId(i).name for i in grammar.distinct_nonzero(window.voice_ids)) or "-"
    return f"gestures=[{g}] voices=[{v}]"


def _context(command: FusedId, window: Window) -> tuple[tuple[GestureEvent, ...], tuple[VoiceInput, ...]]:
    """The window's inputs that make up ``command``'s table row (to fuse with an answer)."""
    g, v = grammar.ROW_OF[command]
    gestures = tuple(e for e in window.gestures if g != 0 and e.gesture == g)
    voices = tuple(e for e in window.voices if v != 0 and e.command == v)
    return gestures, voices


def _arguments(
    command: FusedId, window: Window, rules: DecisionRules
) -> tuple[str | None, float | None, Clarification | None]:
    """(area, wait_time_s, question): the question to ask instead when an argument is bad."""
    if command in grammar.AREA_FROM_VOICE or command in grammar.AREA_FROM_POINT_AT:
        from_voice = command in grammar.AREA_FROM_VOICE
        area = voice_area(window) if from_voice else point_at_area(window)
        lead = "Where should I place the object?" if from_voice else "I could not see where you pointed."
        text = _area_question(area, rules, lead)
        if text is None:
            return area, None, None
        gestures, _voices = _context(command, window)
        # the spoken area comes back as PUT_OBJECT_IN_GIVEN_AREA: with the pointing gesture kept
        # that is row 2, without it row 1; both take the area from the answer
        ask = Clarification("elicit", text, command, VoiceId.PUT_OBJECT_IN_GIVEN_AREA, gestures, ())
        return None, None, ask
    if command == FusedId.POINT_AT:
        return point_at_area(window), None, None
    if command == FusedId.WAIT_TIME:
        text = wait_text(window)
        wait_s = parse_duration_s(text)
        if wait_s is None:
            return None, None, Clarification("inform", "How long should I wait? Say for example: wait 30 seconds.")
        if wait_s > rules.max_wait_s:
            limit = f"I can wait at most {rules.max_wait_s:g} seconds; please say a shorter time."
            return None, None, Clarification("inform", f"Did you mean wait {text}? {limit}")
        return None, wait_s, None
    return None, None, None


def _area_question(area: str | None, rules: DecisionRules, missing: str) -> str | None:
    """``None`` if ``area`` is usable, else the question to ask."""
    known = rules.known_areas
    offer = f" Did you mean the {_or(known)} area?" if known else " Please name the area."
    if area is None:
        return missing + offer
    if known is not None and area not in known:
        return f"I do not know the area {area}." + offer
    return None


def _ask(options: tuple[FusedId, ...], window: Window, rules: DecisionRules) -> Clarification:
    """The question for the readings ``options`` of a window (most specific first)."""
    if len(options) == 1:
        (option,) = options
        _area, _wait, problem = _arguments(option, window, rules)
        if problem is not None:
            return problem
        gestures, voices = _context(option, window)
        _g, v = grammar.ROW_OF[option]
        text = f"Did you mean: {_phrase(option, window)}?"
        return Clarification("confirm", text, option, VoiceId(v), gestures, voices)
    phrases = tuple(dict.fromkeys(_phrase(o, window) for o in options[:3]))
    return Clarification("inform", f"Did you mean: {_or(phrases)}? Please say it again.")


def _phrase(option: FusedId, window: Window) -> str:
    area = None
    if option in grammar.AREA_FROM_VOICE:
        area = voice_area(window)
    elif option in grammar.AREA_FROM_POINT_AT:
        area = point_at_area(window)
    return grammar.phrase(option, area=area, duration=wait_text(window))


def _or(items: tuple[str, ...]) -> str:
    if len(items) <= 1:
        return "".join(items)
    return ", ".join(items[:-1]) + " or " + items[-1]
