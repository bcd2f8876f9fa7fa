"""The interaction model shipped in the package, the text grammar that mirrors it, slot values."""

from __future__ import annotations

import json
import re
from importlib import resources

import pytest

from cellctl.messages import VoiceId
from cellctl.voice_api.intents import (
    BASE_AREAS,
    BUILTIN_INTENTS,
    CUSTOM_INTENTS,
    Intent,
    IntentError,
    interpret,
    known_areas,
    normalize_area,
    parse_duration_s,
    parse_text,
)

AREAS = known_areas(["left", "center", "right"])
SLOT_SAMPLES = {"area": "left", "part": "block", "duration": "thirty seconds"}


def _model() -> dict:
    text = resources.files("cellctl.voice_api").joinpath("interaction_model.json").read_text()
    return json.loads(text)["interactionModel"]["languageModel"]


def test_interaction_model_structure():
    model = _model()
    name = model["invocationName"]
    assert name == name.lower() and len(name.split()) >= 2 and "alexa" not in name
    intents = {i["name"]: i for i in model["intents"]}
    assert len(intents) == len(model["intents"])
    assert set(intents) == set(CUSTOM_INTENTS) | set(BUILTIN_INTENTS)
    types = {t["name"] for t in model["types"]}
    seen: dict[str, str] = {}
    for intent in model["intents"]:
        declared = {s["name"]: s["type"] for s in intent.get("slots", [])}
        for slot_type in declared.values():
            assert slot_type.startswith("AMAZON.") or slot_type in types
        for sample in intent["samples"]:
            assert set(re.findall(r"\{(\w+)\}", sample)) <= set(declared), (intent["name"], sample)
            assert not re.search(r"[0-9]|[^a-z' {}]", sample), f"Alexa samples are lower-case words: {sample!r}"
            assert sample not in seen, f"{sample!r} is in {seen.get(sample)} and {intent['name']}"
            seen[sample] = intent["name"]
        if intent["name"] in CUSTOM_INTENTS:
            assert len(intent["samples"]) >= 3
    area_values = {v["name"]["value"] for t in model["types"] if t["name"] == "AreaType" for v in t["values"]}
    assert set(BASE_AREAS) <= area_values


@pytest.mark.parametrize(
    ("intent_name", "sample"),
    [(i["name"], s) for i in _model()["intents"] for s in i["samples"]],
)
def test_every_sample_utterance_parses_to_its_intent(intent_name, sample):
    text = re.sub(r"\{(\w+)\}", lambda m: SLOT_SAMPLES[m.group(1)], sample)
    parsed = parse_text(text, AREAS)
    assert parsed.name == intent_name, (text, parsed)
    if "{area}" in sample:
        assert parsed.slots["area"] == "left"
    if "{duration}" in sample:
        assert parse_duration_s(parsed.slots["duration"]) == 30.0


@pytest.mark.parametrize(
    ("text", "voice", "area"),
    [
        ("Put it on the LEFT, please.", VoiceId.PUT_OBJECT_IN_GIVEN_AREA, "left"),
        ("place the bracket in the middle", VoiceId.PUT_OBJECT_IN_GIVEN_AREA, "center"),
        ("put it over there", VoiceId.PUT_OBJECT_IN_AREA_GESTURE, None),
        ("put it down", VoiceId.PUT_OBJECT_IN_AREA, None),
        ("wait twenty five seconds", VoiceId.WAIT_TIME, "25 seconds"),
        ("wait half a minute", VoiceId.WAIT_TIME, "30 seconds"),
        ("please wait 1.5 minutes", VoiceId.WAIT_TIME, "90 seconds"),
        ("I can't move right now", VoiceId.USER_CANT_MOVE, None),
        ("I’m out of the way", VoiceId.USER_MOVED, None),
        ("ok you can go", VoiceId.CAN_GO, None),
        ("find another path", VoiceId.REPLAN_TRAJECTORY, None),
    ],
)
def test_text_meanings(text, voice, area):
    meaning = interpret(parse_text(text, AREAS), AREAS)
    assert (meaning.voice, meaning.area) == (voice, area)


def test_relaxing_commands_ask_for_a_recheck_and_cautious_ones_act_at_once():
    assert interpret(parse_text("I moved", AREAS), AREAS).loop == "recheck"
    assert interpret(parse_text("go ahead", AREAS), AREAS).loop == "resume"
    assert interpret(parse_text("halt!", AREAS), AREAS).loop == "stop"
    assert interpret(parse_text("pause the task", AREAS), AREAS).loop == "pause"
    assert interpret(parse_text("put it on the left", AREAS), AREAS).loop is None


@pytest.mark.parametrize(
    ("value", "seconds"),
    [("PT30S", 30.0), ("PT1M30S", 90.0), ("PT2H", None), ("PT1H", 3600.0), ("10 s", 10.0), ("a minute", 60.0),
     ("forever", None), ("", None), ("zero seconds", None), ("PT", None), ("-5 seconds", 5.0)],
)  # fmt: skip
def test_durations(value, seconds):
    assert parse_duration_s(value) == seconds


def test_areas():
    assert normalize_area("on the left side", AREAS) == "left"
    assert normalize_area("left side", AREAS) == "left"
    assert normalize_area("the box", AREAS) == "box"
    assert normalize_area("Centre", AREAS) == "center"
    assert normalize_area("there", AREAS) == "here"
    assert normalize_area("kitchen", AREAS) is None
    assert "shelf" in known_areas(["shelf"]) and normalize_area("shelf", known_areas(["shelf"])) == "shelf"


def test_strict_structured_intents():
    with pytest.raises(IntentError, match="unknown intent"):
        interpret(Intent("LaunchMissilesIntent"), AREAS, strict=True)
    with pytest.raises(IntentError, match="unknown area"):
        interpret(Intent("PlaceObjectIntent", {"area": "roof"}), AREAS, strict=True)
    assert interpret(Intent("LaunchMissilesIntent"), AREAS).reply == "fallback"
    assert interpret(Intent("PlaceObjectIntent", {"area": "roof"}), AREAS).problem
