"""What an operator said, in one form for every channel, and what it means for the cell.

Alexa intents, Alexa Conversations API invocations, structured REST messages (``{intent, slots}``)
and free text (``{text}``) all become an :class:`Intent`; :func:`interpret` turns it into an
:class:`Interpretation`: the voice command for fusion (reference/fusion.md §3.3), a loop command,
a yes/no answer, or a reply the dialogue gives by itself. The text grammar follows the sample
utterances of ``interaction_model.json`` (a test keeps the two in step).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

from cellctl.messages import VoiceId

#: The areas every cell understands (fusion.md §3.3), plus the table areas of ``task.areas``.
BASE_AREAS: tuple[str, ...] = ("left", "right", "front", "back", "box", "center")
DEICTIC = ("here", "there")

AREA_SYNONYMS: dict[str, str] = {
    "left": "left", "left side": "left", "my left": "left", "the left": "left",
    "right": "right", "right side": "right", "my right": "right", "the right": "right",
    "front": "front", "in front": "front", "in front of me": "front", "the front": "front",
    "back": "back", "behind": "back", "rear": "back", "the back": "back",
    "box": "box", "bin": "box", "container": "box", "basket": "box", "the box": "box",
    "center": "center", "centre": "center", "middle": "center", "the middle": "center", "the center": "center",
    "here": "here", "there": "here", "over there": "here", "over here": "here", "this spot": "here",
}  # fmt: skip

PART_WORDS = ("special block", "block", "brick", "part", "piece", "object", "component", "bracket", "screw")

#: Custom intents of the skill (interaction_model.json) and the built-ins the webhook handles.
CUSTOM_INTENTS: tuple[str, ...] = (
    "StartExperimentIntent", "ObjectMovedIntent", "PlaceObjectIntent", "UserMovedIntent", "UserCantMoveIntent",
    "ReplanIntent", "WaitForCommandIntent", "CanGoIntent", "WaitTimeIntent", "StopRobotIntent",
    "PauseRobotIntent", "StatusIntent",
)  # fmt: skip
BUILTIN_INTENTS: tuple[str, ...] = (
    "AMAZON.YesIntent", "AMAZON.NoIntent", "AMAZON.StopIntent", "AMAZON.CancelIntent", "AMAZON.HelpIntent",
    "AMAZON.FallbackIntent", "AMAZON.NavigateHomeIntent", "AMAZON.PauseIntent", "AMAZON.ResumeIntent",
)  # fmt: skip
KNOWN_INTENTS = CUSTOM_INTENTS + BUILTIN_INTENTS

#: Intent -> voice command for fusion (PlaceObjectIntent depends on its area, see interpret()).
INTENT_VOICE: dict[str, VoiceId] = {
    "StartExperimentIntent": VoiceId.EXPERIMENT_START,
    "ObjectMovedIntent": VoiceId.MOVED_OBJECT,
    "UserMovedIntent": VoiceId.USER_MOVED,
    "UserCantMoveIntent": VoiceId.USER_CANT_MOVE,
    "ReplanIntent": VoiceId.REPLAN_TRAJECTORY,
    "WaitForCommandIntent": VoiceId.WAIT_FOR_COMMAND,
    "CanGoIntent": VoiceId.CAN_GO,
    "AMAZON.ResumeIntent": VoiceId.CAN_GO,
    "WaitTimeIntent": VoiceId.WAIT_TIME,
}

#: Voice commands that relax safety: they only ask the loop to re-check separation (DESIGN.md §5).
RELAXING_LOOP_KIND: dict[VoiceId, str] = {
    VoiceId.USER_MOVED: "recheck",
    VoiceId.MOVED_OBJECT: "recheck",
    VoiceId.CAN_GO: "resume",
}

#: Alexa Conversations APIs of the authors' skill (reference/alexa.md §3.3) -> our intents.
API_INTENTS: dict[str, str] = {
    "BeginExperiment_API": "StartExperimentIntent",
    "ObstacleDetected_ObjectMoved_API": "ObjectMovedIntent",
    "PutObjectHere_API": "PlaceObjectIntent",
    "ResumeMoving_API": "CanGoIntent",
    "WaitForCommand_API": "WaitForCommandIntent",
    "Wait_API": "WaitForCommandIntent",
    "MoveToUser_UserMovedBack_API": "UserMovedIntent",
    "RobotStoppedScaling_API": "UserMovedIntent",
    "WaitForTime_API": "WaitTimeIntent",
    "HelpSpecialBlock_API": "PlaceObjectIntent",
}

MAX_WAIT_S = 3600.0


@dataclass(frozen=True)
class Intent:
    """One operator turn: an intent name with string slots, and the text it came from if any."""

    name: str
    slots: dict[str, str] = field(default_factory=dict)
    text: str = ""


@dataclass(frozen=True)
class Interpretation:
    """What a turn means. At most one of ``voice``/``answer``/``reply`` drives the dialogue."""

    intent: str
    voice: VoiceId | None = None
    area: str | None = None  # the spoken area, or the duration text for WAIT_TIME
    part: str | None = None
    wait_s: float | None = None
    loop: str | None = None  # "stop" | "pause" | "resume" | "recheck"
    answer: str | None = None  # "yes" | "no"
    reply: str | None = None  # "launch" | "status" | "help" | "fallback" | "end"
    problem: str | None = None  # why a well-formed turn cannot be acted on
    text: str = ""


class IntentError(ValueError):
    """A structured intent is malformed (unknown name, unknown area, bad duration)."""


# ------------------------------------------------------------------------------- slot values
def normalize_area(value: str | None, areas: tuple[str, ...]) -> str | None:
    """A known area name, ``"here"`` for deictic words, or ``None`` when unknown/empty."""
    if not value:
        return None
    key = _clean(value)
    for prefix in ("on the ", "in the ", "at the ", "to the ", "on ", "in ", "at ", "to "):
        if key.startswith(prefix) and key not in AREA_SYNONYMS:
            key = key[len(prefix) :]
    if key in areas or key in BASE_AREAS:
        return key
    return AREA_SYNONYMS.get(key)


_NUMBER_WORDS = {
    "zero": 0, "a": 1, "an": 1, "one": 1, "two": 2, "three": 3, "four": 4, "five": 5, "six": 6, "seven": 7,
    "eight": 8, "nine": 9, "ten": 10, "eleven": 11, "twelve": 12, "thirteen": 13, "fourteen": 14, "fifteen": 15,
    "sixteen": 16, "seventeen": 17, "eighteen": 18, "nineteen": 19, "twenty": 20, "thirty": 30, "forty": 40,
    "fifty": 50, "sixty": 60, "seventy": 70, "eighty": 80, "ninety": 90, "half": 0.5, "couple": 2, "few": 3,
}  # fmt: skip
_UNIT_S = {
    "s": 1.0, "sec": 1.0, "secs": 1.0, "second": 1.0, "seconds": 1.0,
    "m": 60.0, "min": 60.0, "mins": 60.0, "minute": 60.0, "minutes": 60.0,
    "h": 3600.0, "hour": 3600.0, "hours": 3600.0,
}  # fmt: skip
_ISO_DURATION = re.compile(r"^PT(?:(\d+(?:\.\d+)?)H)?(?:(\d+(?:\.\d+)?)M)?(?:(\d+(?:\.\d+)?)S)?$", re.IGNORECASE)
_FILLERS = frozenset({"of", "and"})


def parse_duration_s(value: str | None) -> float | None:
    """Seconds from "PT30S" (AMAZON.DURATION), "30 seconds", "thirty seconds", "half a minute"."""
    if not value:
        return None
    text = value.strip()
    iso = _ISO_DURATION.match(text)
    if iso and any(iso.groups()):
        hours, minutes, seconds = (float(g) if g else 0.0 for g in iso.groups())
        return _valid_wait(hours * 3600.0 + minutes * 60.0 + seconds)
    words = _clean(text).replace("-", " ").split()
    for i, word in enumerate(words):
        if word in _UNIT_S:
            number = _number_before(words, i)
            if number is not None:
                return _valid_wait(number * _UNIT_S[word])
    return None


def _number_before(words: list[str], unit_index: int) -> float | None:
    """The number spoken just before a unit: "25", "twenty five", "a", "half a", "a couple of"."""
    tokens: list[str] = []
    j = unit_index - 1
    while j >= 0 and (words[j] in _NUMBER_WORDS or words[j] in _FILLERS or _is_decimal(words[j])):
        tokens.insert(0, words[j])
        j -= 1
    tokens = [t for t in tokens if t not in _FILLERS]
    if not tokens:
        return None
    decimals = [float(t) for t in tokens if _is_decimal(t)]
    if decimals:
        return decimals[-1]
    if "half" in tokens:
        return 0.5
    if "couple" in tokens or "few" in tokens:
        return float(_NUMBER_WORDS["couple" if "couple" in tokens else "few"])
    values = [_NUMBER_WORDS[t] for t in tokens if t not in ("a", "an")]
    return float(sum(values)) if values else 1.0


def _is_decimal(word: str) -> bool:
    return re.fullmatch(r"\d+(?:\.\d+)?", word) is not None


def duration_text(seconds: float) -> str:
    """The canonical duration string that travels in ``VoiceInput.area`` for WAIT_TIME."""
    return f"{seconds:g} seconds"


def _valid_wait(seconds: float) -> float | None:
    return seconds if math.isfinite(seconds) and 0.0 < seconds <= MAX_WAIT_S else None


def _clean(text: str) -> str:
    text = text.lower().replace("\u2019", "'")
    text = re.sub(r"[^a-z0-9'.\- ]+", " ", text)
    text = re.sub(r"(?<![0-9])\.|\.(?![0-9])", " ", text)
    return re.sub(r"\s+", " ", text).strip()


# ------------------------------------------------------------------------------- free text
_RULES: tuple[tuple[str, re.Pattern[str]], ...] = tuple(
    (name, re.compile(pattern))
    for name, pattern in (
        ("StopRobotIntent", r"\b(stop|halt|freeze|emergency)\b"),
        ("PauseRobotIntent", r"\b(pause|hold it)\b"),
        ("UserCantMoveIntent", r"\b(can't|cannot|can not|unable to|not able to) (move|step|get out)\b"),
        (
            "ObjectMovedIntent",
            r"\b(moved|removed|cleared|took away|taken away) (the |that |this )?(object|obstacle|thing|it)\b"
            r"|\b(obstacle|object) is (gone|removed|out of the way)\b",
        ),
        (
            "UserMovedIntent",
            r"\b(i moved|i have moved|i've moved|i stepped|i have stepped|i've stepped|i moved away|i moved back"
            r"|i'm out of the way|i am out of the way|i'm out of your way|i am out of your way|i made room"
            r"|i'm clear|i am clear)\b",
        ),
        ("ReplanIntent", r"\b(re plan|replan|re-plan|plan again|find another|another (way|path|route)|go around)\b"),
        ("WaitTimeIntent", r"\bwait\b.*\b(seconds?|secs?|minutes?|mins?|hours?)\b"),
        ("WaitForCommandIntent", r"\b(wait|hold on|stand by|standby)\b"),
        (
            "StartExperimentIntent",
            r"\b(start|begin|launch) (the )?(experiment|task|assembly|work)\b|\blet's (start|begin)\b",
        ),
        ("PlaceObjectIntent", r"\b(put|place|leave|drop|set|release)\b"),
        (
            "CanGoIntent",
            r"\b(you can go|you may go|go on|go ahead|carry on|continue|proceed|keep going|resume|move on"
            r"|you can move)\b",
        ),
        ("StatusIntent", r"\b(status|what are you doing|what's happening|what is happening|report)\b"),
        ("AMAZON.HelpIntent", r"\b(help|what can i say)\b"),
        (
            "AMAZON.YesIntent",
            r"^(yes|yeah|yep|sure|ok|okay|of course|affirmative|correct|please do|alright|all right)\b",
        ),
        ("AMAZON.NoIntent", r"^(no|nope|negative|not now|no thanks|don't|do not)\b"),
    )
)


def parse_text(text: str, areas: tuple[str, ...]) -> Intent:
    """Free text -> :class:`Intent` (``AMAZON.FallbackIntent`` when nothing matches)."""
    clean = _clean(text)
    for name, pattern in _RULES:
        if pattern.search(clean):
            return Intent(name, _text_slots(name, clean, areas), text)
    return Intent("AMAZON.FallbackIntent", {}, text)


def _text_slots(name: str, clean: str, areas: tuple[str, ...]) -> dict[str, str]:
    slots: dict[str, str] = {}
    if name == "PlaceObjectIntent":
        area = _find_area(clean, areas)
        if area:
            slots["area"] = normalize_area(area, areas) or area
        part = next((p for p in PART_WORDS if re.search(rf"\b{p}\b", clean)), None)
        if part:
            slots["part"] = part
    elif name == "WaitTimeIntent":
        slots["duration"] = clean.split("wait", 1)[1]
    return slots


def _find_area(clean: str, areas: tuple[str, ...]) -> str | None:
    words = sorted(set(AREA_SYNONYMS) | set(areas), key=len, reverse=True)
    for word in words:
        if re.search(rf"\b{re.escape(word)}\b", clean):
            return word
    return None


# ------------------------------------------------------------------------------- meaning
def interpret(intent: Intent, areas: tuple[str, ...], strict: bool = False) -> Interpretation:
    """The meaning of one turn. With ``strict`` (structured REST input) bad slots raise :class:`IntentError`."""
    name = intent.name
    if name not in KNOWN_INTENTS:
        if strict:
            raise IntentError(f"unknown intent {name!r} (known: {', '.join(KNOWN_INTENTS)})")
        return Interpretation(intent=name, reply="fallback", text=intent.text)
    simple = _SIMPLE.get(name)
    if simple is not None:
        return Interpretation(intent=name, text=intent.text, **simple)
    if name == "PlaceObjectIntent":
        return _place(intent, areas, strict)
    if name == "WaitTimeIntent":
        return _wait(intent, strict)
    voice = INTENT_VOICE[name]
    return Interpretation(intent=name, voice=voice, loop=RELAXING_LOOP_KIND.get(voice), text=intent.text)


_SIMPLE: dict[str, dict] = {
    "StopRobotIntent": {"loop": "stop"},
    "AMAZON.StopIntent": {"loop": "stop", "reply": "end"},
    "PauseRobotIntent": {"loop": "pause"},
    "AMAZON.PauseIntent": {"loop": "pause"},
    "AMAZON.YesIntent": {"answer": "yes"},
    "AMAZON.NoIntent": {"answer": "no"},
    "AMAZON.CancelIntent": {"reply": "end"},
    "AMAZON.NavigateHomeIntent": {"reply": "end"},
    "AMAZON.HelpIntent": {"reply": "help"},
    "AMAZON.FallbackIntent": {"reply": "fallback"},
    "StatusIntent": {"reply": "status"},
}


def _place(intent: Intent, areas: tuple[str, ...], strict: bool) -> Interpretation:
    raw = intent.slots.get("area")
    part = intent.slots.get("part") or None
    if not raw:
        return Interpretation(intent.name, voice=VoiceId.PUT_OBJECT_IN_AREA, part=part, text=intent.text)
    area = normalize_area(raw, areas)
    if area is None:
        problem = f"unknown area {raw!r} (known: {', '.join(_all_areas(areas))}, here, there)"
        if strict:
            raise IntentError(problem)
        return Interpretation(intent.name, problem=problem, part=part, text=intent.text)
    if area == "here":
        return Interpretation(intent.name, voice=VoiceId.PUT_OBJECT_IN_AREA_GESTURE, part=part, text=intent.text)
    return Interpretation(intent.name, voice=VoiceId.PUT_OBJECT_IN_GIVEN_AREA, area=area, part=part, text=intent.text)


def _wait(intent: Intent, strict: bool) -> Interpretation:
    slots = intent.slots
    raw = slots.get("duration") or " ".join(v for v in (slots.get("time"), slots.get("time_unit")) if v)
    seconds = parse_duration_s(raw)
    if seconds is None:
        problem = f"cannot read a duration of at most {MAX_WAIT_S:g} s from {raw!r}"
        if strict:
            raise IntentError(problem)
        return Interpretation(intent.name, problem=problem, text=intent.text)
    return Interpretation(
        intent.name, voice=VoiceId.WAIT_TIME, area=duration_text(seconds), wait_s=seconds, text=intent.text
    )


def _all_areas(areas: tuple[str, ...]) -> list[str]:
    return list(dict.fromkeys(BASE_AREAS + tuple(areas)))


def known_areas(task_areas: list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """The six base areas plus the cell's named table areas."""
    return tuple(_all_areas(tuple(a.lower() for a in task_areas)))
