"""Whole conversations through POST /alexa, in local mode (bearer token) and production mode (signatures)."""

from __future__ import annotations

import pytest
from voice_kit import (
    CERT_URL,
    CONTROLLER,
    OPERATOR,
    DictFetcher,
    alexa_body,
    api_invoked,
    auth,
    intent,
    launch,
    make_cell,
    session_ended,
    signed_post,
    speech_of,
)
from voice_kit import warning as _warning

from cellctl.messages import VoiceId


class Session:
    """One Alexa session against the webhook, in either mode; carries sessionAttributes like Alexa does."""

    def __init__(self, mode: str, pki=None, session_id: str = "amzn1.echo-api.session.s1") -> None:
        kwargs = {}
        if mode == "production":
            kwargs = {"trust_roots": [pki.root], "cert_fetcher": DictFetcher({CERT_URL: pki.chain_pem(pki.leaf())})}
        self.cell = make_cell(mode=mode, **kwargs)
        self.mode, self.pki, self.session_id = mode, pki, session_id
        self.attributes: dict = {}
        self.new = True

    def send(self, request: dict, *, session_id: str | None = "") -> dict:
        sid = self.session_id if session_id == "" else session_id
        body = alexa_body(request, self.cell.clock, session_id=sid, attributes=self.attributes, new=self.new)
        self.new = False
        if self.mode == "production":
            response = signed_post(self.cell.client, self.pki, body)
        else:
            response = self.cell.client.post("/alexa", json=body, headers=auth(OPERATOR))
        assert response.status_code == 200, response.text
        out = response.json()
        self.attributes = out.get("sessionAttributes", self.attributes)
        return out


@pytest.fixture(params=["local", "production"])
def session(request, pki) -> Session:
    return Session(request.param, pki)


def test_a_full_conversation(session: Session):
    link = session.cell.link
    hello = session.send(launch())
    assert "ready" in speech_of(hello) and hello["response"]["shouldEndSession"] is False

    place = session.send({"type": "IntentRequest", "intent": {"name": "PlaceObjectIntent", "slots": {"area": {
        "name": "area", "value": "left side", "resolutions": {"resolutionsPerAuthority": [{
            "authority": "amzn1.er-authority.echo-sdk.x.AreaType", "status": {"code": "ER_SUCCESS_MATCH"},
            "values": [{"value": {"name": "left", "id": "LEFT"}}]}]}}}}})  # fmt: skip
    assert speech_of(place) == "OK, I'll put it on the left."
    assert place["response"]["shouldEndSession"] is True
    assert (link.voice_inputs[-1].command, link.voice_inputs[-1].area) == (VoiceId.PUT_OBJECT_IN_GIVEN_AREA, "left")

    session.send(intent("PlaceObjectIntent", {"area": "there"}))
    assert link.voice_inputs[-1].command == VoiceId.PUT_OBJECT_IN_AREA_GESTURE
    session.send(intent("WaitTimeIntent", {"duration": "PT30S"}))
    assert (link.voice_inputs[-1].command, link.voice_inputs[-1].area) == (VoiceId.WAIT_TIME, "30 seconds")
    session.send(intent("ReplanIntent"))
    assert link.voice_inputs[-1].command == VoiceId.REPLAN_TRAJECTORY
    assert all(v.source == "alexa" for v in link.voice_inputs)

    # The robot speaks first: a predictor warning becomes a prompt; the next request in the session delivers it.
    link.push_robot_event(_warning())
    session.cell.poll()
    ask = session.send(launch())
    assert speech_of(ask) == "I need to pass, can you move?"
    assert ask["response"]["shouldEndSession"] is False
    assert ask["response"]["reprompt"]["outputSpeech"]["text"]
    prompt_id = ask["sessionAttributes"]["pending_prompt_id"]
    prompt = session.cell.service.manager.get_prompt(prompt_id)
    assert prompt.state.value == "delivered" and prompt.delivered_via == ["alexa"]

    yes = session.send(intent("AMAZON.YesIntent"))
    assert "check the distance" in speech_of(yes)
    assert prompt.state.value == "answered" and prompt.answer == "yes"
    answer = link.voice_inputs[-1]
    assert (answer.command, answer.prompt_id, answer.source) == (VoiceId.USER_MOVED, prompt_id, "prompt-answer")
    # "I moved" never moves the robot by itself: the loop is asked to re-check separation.
    assert [c.kind for c in link.loop_commands][-2:] == ["answer", "recheck"]
    assert link.loop_commands[-1].trajectory_id == 17

    stop = session.send(intent("AMAZON.StopIntent"))
    assert link.loop_commands[-1].kind == "stop"
    assert stop["response"]["shouldEndSession"] is True
    assert session.send(session_ended())["response"] == {}
    (conv,) = session.cell.service.manager.list_conversations()
    assert not conv.is_open


def test_no_answers_the_prompt_and_keeps_the_robot_cautious(session: Session):
    session.cell.link.push_robot_event(_warning())
    session.cell.poll()
    session.send(launch())
    session.send(intent("AMAZON.NoIntent"))
    link = session.cell.link
    assert link.voice_inputs[-1].command == VoiceId.USER_CANT_MOVE
    assert [c.kind for c in link.loop_commands] == ["answer"]  # no recheck, no resume


def test_saying_the_command_answers_the_open_question(session: Session):
    session.cell.link.push_robot_event(_warning())
    session.cell.poll()
    session.send(launch())
    reply = session.send(intent("UserCantMoveIntent"))
    assert "keep my distance" in speech_of(reply)
    (prompt,) = session.cell.service.manager.list_prompts()
    assert prompt.answer == "no"
    assert len(session.cell.link.voice_inputs) == 1  # the answer, not a second command


def test_an_unrelated_turn_keeps_asking(session: Session):
    session.cell.link.push_robot_event(_warning())
    session.cell.poll()
    session.send(launch())
    reply = session.send(intent("AMAZON.HelpIntent"))
    assert "I still need an answer: I need to pass, can you move?" in speech_of(reply)
    assert reply["response"]["shouldEndSession"] is False


def test_native_confirm_intent_status_answers_the_prompt(session: Session):
    session.cell.link.push_robot_event({"type": "prompt", "dialog": "Replan", "trajectory_id": 4})
    session.cell.poll()
    session.send(launch())
    session.send(intent("ReplanIntent", confirmation="DENIED"))
    (prompt,) = session.cell.service.manager.list_prompts()
    assert prompt.answer == "no"
    assert session.cell.link.voice_inputs[-1].command == VoiceId.WAIT_FOR_COMMAND


def test_yes_without_a_question(session: Session):
    reply = session.send(intent("AMAZON.YesIntent"))
    assert speech_of(reply) == "There is no question waiting for an answer."
    assert not session.cell.link.voice_inputs and not session.cell.link.loop_commands


def test_exceeded_reprompts_expires_the_prompt(session: Session):
    session.cell.link.push_robot_event(_warning())
    session.cell.poll()
    session.send(launch())
    session.send(session_ended("EXCEEDED_MAX_REPROMPTS"))
    (prompt,) = session.cell.service.manager.list_prompts()
    assert prompt.state.value == "expired"
    assert not session.cell.link.loop_commands  # silence is never "yes"


def test_alexa_conversations_api_calls(session: Session):
    out = session.send(api_invoked("PutObjectHere_API", {"area": "left"}), session_id=None)  # virtual-alexa: no session
    assert out["response"]["apiResponse"] == {} and out["response"]["shouldEndSession"] is True
    link = session.cell.link
    assert (link.voice_inputs[-1].command, link.voice_inputs[-1].area) == (VoiceId.PUT_OBJECT_IN_GIVEN_AREA, "left")
    session.send(api_invoked("WaitForTime_API", {"time": 2, "time_unit": "minutes"}), session_id=None)
    assert link.voice_inputs[-1].area == "120 seconds"
    session.send(api_invoked("BeginExperiment_API"), session_id=None)
    assert link.voice_inputs[-1].command == VoiceId.EXPERIMENT_START

    link.push_robot_event({"type": "prompt", "dialog": "RobotStoppedScaling"})
    session.cell.poll()
    out = session.send(api_invoked("MoveToUser_UserMovedBack_API"), session_id=None)
    (prompt,) = session.cell.service.manager.list_prompts()
    assert prompt.state.value == "answered" and prompt.answer == "yes"
    assert link.loop_commands[-1].kind == "recheck"


def test_unknown_api_is_a_clean_400(session: Session):
    body = alexa_body(api_invoked("NoSuch_API"), session.cell.clock)
    headers = auth(OPERATOR)
    if session.mode == "production":
        response = signed_post(session.cell.client, session.pki, body)
    else:
        response = session.cell.client.post("/alexa", json=body, headers=headers)
    assert response.status_code == 400
    assert "NoSuch_API" in response.json()["detail"] or session.mode == "production"


def test_can_fulfill_has_no_side_effects(session: Session):
    out = session.send({"type": "CanFulfillIntentRequest", "intent": {"name": "StopRobotIntent", "slots": {}}})
    assert out["response"]["canFulfillIntent"]["canFulfill"] == "YES"
    out = session.send({"type": "CanFulfillIntentRequest", "intent": {"name": "PlaceObjectIntent",
                        "slots": {"area": {"name": "area", "value": "kitchen"}}}})  # fmt: skip
    assert out["response"]["canFulfillIntent"]["canFulfill"] == "MAYBE"
    assert out["response"]["canFulfillIntent"]["slots"]["area"]["canUnderstand"] == "NO"
    cell = session.cell
    assert not cell.link.voice_inputs and not cell.link.loop_commands
    assert cell.service.manager.list_conversations() == [] and cell.service.audit.recent() == []


def test_two_sessions_are_two_conversations(pki):
    first, second = Session("local"), Session("local", session_id="amzn1.echo-api.session.s2")
    second.cell = first.cell
    first.send(launch())
    second.send(launch())
    assert len(first.cell.service.manager.list_conversations()) == 2


def test_prompt_for_one_conversation_is_only_asked_there():
    s1 = Session("local")
    s2 = Session("local", session_id="amzn1.echo-api.session.s2")
    s2.cell = s1.cell
    s1.send(launch())
    s2.send(launch())
    conv1 = s1.attributes["conversation_id"]
    response = s1.cell.client.post("/v1/prompts", json={"dialog": "MoveToUser", "conversation_id": conv1},
                                   headers=auth(CONTROLLER))  # fmt: skip
    assert response.status_code == 201
    assert "bring the part" not in speech_of(s2.send(intent("AMAZON.HelpIntent")))
    assert "bring the part" in speech_of(s1.send(intent("AMAZON.HelpIntent")))


def test_inform_prompts_are_announced_once():
    s = Session("local")
    s.cell.link.push_robot_event({"type": "say", "text": "Experiment finished, thank you."})
    s.cell.poll()
    assert "Experiment finished" in speech_of(s.send(launch()))
    assert "Experiment finished" not in speech_of(s.send(intent("AMAZON.HelpIntent")))
    (prompt,) = s.cell.service.manager.list_prompts()
    assert prompt.state.value == "delivered"
