"""Every recorded Alexa request body (tests/api/fixtures/alexa, copied from shared/fixtures) through POST /alexa."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from voice_kit import FIXTURES, OPERATOR, SKILL_ID, FakeClock, alexa_body, auth, make_cell

from cellctl.voice_api.envelope import parse_timestamp

REQUESTS = sorted((FIXTURES / "requests").rglob("*.json"))
#: Not valid requests (fixtures README): placeholders, unknown or retired types, skill events.
REJECTED = {
    "playback_controller_play_command.json": "version",
    "unknown_type_request.json": "unsupported request type",
    "intent_request_on.json": "unsupported request type",
    "AlexaSkillEvent.SkillDisabled.json": "unsupported request type",
    "GameEngine.InputHandlerEvent.json": "unsupported request type",
}
JSON = {"Content-Type": "application/json;charset=UTF-8"}


def _clock_for(doc: dict) -> FakeClock:
    try:
        return FakeClock(parse_timestamp(doc["request"]["timestamp"]))
    except Exception:
        return FakeClock()


def test_the_fixture_set_is_complete():
    assert len(REQUESTS) == 38
    names = {p.name for p in REQUESTS}
    assert set(REJECTED) <= names


@pytest.fixture(scope="module")
def shared_cell():
    return make_cell()


@pytest.mark.parametrize("path", REQUESTS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_recorded_request(path: Path, shared_cell):
    raw = path.read_bytes()
    doc = json.loads(raw)
    cell = shared_cell
    cell.forget(_clock_for(doc)())  # the fixtures share request ids: each file is a fresh replay window
    conversations_before = len(cell.service.manager.list_conversations())
    response = cell.client.post("/alexa", content=raw, headers={**auth(OPERATOR), **JSON})
    if path.name in REJECTED:
        assert response.status_code == 400, response.text
        assert REJECTED[path.name] in response.json()["detail"]
        assert not cell.link.voice_inputs and not cell.link.loop_commands
        return
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["version"] == "1.0"
    kind = doc["request"]["type"]
    if kind in ("LaunchRequest", "IntentRequest"):
        speech = body["response"]["outputSpeech"]
        assert speech["type"] == "PlainText" and speech["text"]
        assert isinstance(body["response"]["shouldEndSession"], bool)
        assert "conversation_id" in body["sessionAttributes"]
    elif kind == "CanFulfillIntentRequest":
        assert body["response"]["canFulfillIntent"]["canFulfill"] == "NO"  # MyNameIsIntent is not ours
        assert len(cell.service.manager.list_conversations()) == conversations_before
    else:  # SessionEnded, AudioPlayer, PlaybackController, Display, Connections, System: acknowledged
        assert body["response"] == {}
    # None of these third-party intents is one of the cell's: nothing reaches fusion or the loop.
    assert not cell.link.voice_inputs and not cell.link.loop_commands


def test_launch_fixture_greets_and_keeps_the_session_open():
    raw = (FIXTURES / "requests/jovo/LaunchRequest.json").read_bytes()
    cell = make_cell(clock=_clock_for(json.loads(raw)))
    body = cell.client.post("/alexa", content=raw, headers={**auth(OPERATOR), **JSON}).json()
    assert body["response"]["shouldEndSession"] is False
    assert body["response"]["reprompt"]["outputSpeech"]["text"]


def test_unknown_fixture_intent_gets_a_fallback_reply_not_an_error():
    raw = (FIXTURES / "requests/alexa-app/intent_request_airport_info.json").read_bytes()
    cell = make_cell(clock=_clock_for(json.loads(raw)))
    body = cell.client.post("/alexa", content=raw, headers={**auth(OPERATOR), **JSON}).json()
    assert "didn't understand" in body["response"]["outputSpeech"]["text"]
    assert body["response"]["shouldEndSession"] is False


def test_configured_skill_id_is_checked_in_local_mode_too():
    raw = (FIXTURES / "requests/jovo/IntentRequest1.json").read_bytes()
    cell = make_cell(clock=_clock_for(json.loads(raw)), voice={"skill_id": SKILL_ID})
    response = cell.client.post("/alexa", content=raw, headers={**auth(OPERATOR), **JSON})
    assert response.status_code == 400
    assert "skill id" in response.json()["detail"]


@pytest.mark.parametrize("drop", ["session", "context", "locale", "attributes", "user", "all-optional"])
def test_own_envelopes_with_optional_fields_missing(drop: str):
    cell = make_cell()
    body = alexa_body({"type": "IntentRequest", "intent": {"name": "PlaceObjectIntent",
                       "slots": {"area": {"name": "area", "value": "in the box"}}}}, cell.clock)  # fmt: skip
    if drop in ("session", "all-optional"):
        body.pop("session")
    if drop in ("context", "all-optional"):
        body.pop("context")
    if drop in ("locale", "all-optional"):
        body["request"].pop("locale")
    if drop == "attributes":
        body["session"].pop("attributes")
    if drop == "user":
        body["session"]["user"] = {"userId": None}
        body["context"]["System"].pop("user")
    response = cell.client.post("/alexa", json=body, headers=auth(OPERATOR))
    assert response.status_code == 200, response.text
    (voice,) = cell.link.voice_inputs
    assert voice.command.name == "PUT_OBJECT_IN_GIVEN_AREA" and voice.area == "box"


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda b: b.pop("version"), "version"),
        (lambda b: b.update(version="2.0"), "version"),
        (lambda b: b.pop("request"), "request must be an object"),
        (lambda b: b["request"].pop("requestId"), "requestId"),
        (lambda b: b["request"].update(requestId=7), "requestId"),
        (lambda b: b["request"].pop("timestamp"), "timestamp is missing"),
        (lambda b: b["request"].update(timestamp="yesterday"), "ISO-8601"),
        (lambda b: b["request"].update(type=None), "request.type"),
        (lambda b: b["request"].update(intent={"name": 3}), "intent.name"),
        (lambda b: b["request"].update(intent={"name": "X", "slots": []}), "slots must be an object"),
    ],
)
def test_malformed_envelopes_are_400_with_the_reason(mutate, reason):
    cell = make_cell()
    body = alexa_body({"type": "IntentRequest", "intent": {"name": "UserMovedIntent", "slots": {}}}, cell.clock)
    mutate(body)
    response = cell.client.post("/alexa", json=body, headers=auth(OPERATOR))
    assert response.status_code == 400
    assert reason in response.json()["detail"]
    assert not cell.link.voice_inputs and not cell.link.loop_commands


@pytest.mark.parametrize("raw", [b"{", b"[1, 2]", b"\xff\xfe", b'"just a string"', b"null"])
def test_non_json_or_non_object_bodies_are_400(raw: bytes):
    cell = make_cell()
    response = cell.client.post("/alexa", content=raw, headers={**auth(OPERATOR), **JSON})
    assert response.status_code == 400
    assert response.json()["detail"]


def test_epoch_millisecond_timestamps_are_accepted():
    cell = make_cell()
    body = alexa_body({"type": "LaunchRequest"}, cell.clock)
    body["request"]["timestamp"] = int(cell.clock() * 1000)
    assert cell.client.post("/alexa", json=body, headers=auth(OPERATOR)).status_code == 200
