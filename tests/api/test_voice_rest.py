"""The REST API: a conversation held entirely over REST, commands, stop from every channel, status."""

from __future__ import annotations

import pytest
from voice_kit import (
    CERT_URL,
    CONTROLLER,
    OPERATOR,
    VIEWER,
    DictFetcher,
    alexa_body,
    auth,
    intent,
    make_cell,
    signed_post,
)

from cellctl.messages import FusedCommand, FusedId, GestureId, VoiceId


class RecordingLink:
    """A LocalCellLink that also records the order of every call across channels."""

    def __init__(self, inner) -> None:
        self.inner, self.calls = inner, []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def send_loop_command(self, command):
        self.calls.append(("loop", command.kind))
        self.inner.send_loop_command(command)

    def send_voice_input(self, voice):
        self.calls.append(("voice", voice.command.name))
        self.inner.send_voice_input(voice)

    def send_gesture_event(self, gesture):
        self.calls.append(("gesture", gesture.gesture.name))
        self.inner.send_gesture_event(gesture)


def test_a_conversation_entirely_over_rest():
    cell = make_cell()
    client, link = cell.client, cell.link
    created = client.post("/v1/conversations", json={"channel": "hmi"}, headers=auth(OPERATOR))
    assert created.status_code == 201
    cid = created.json()["conversation_id"]
    assert created.json()["stream_url"] == f"/v1/conversations/{cid}/stream"

    def say(text=None, **body):
        payload = {"text": text, **body} if text is not None else body
        response = client.post(f"/v1/conversations/{cid}/messages", json=payload, headers=auth(OPERATOR))
        assert response.status_code == 200, response.text
        return response.json()

    assert say("let's start the experiment")["voice_inputs"][0]["command"] == "EXPERIMENT_START"
    reply = say("put the special block in the box")
    assert reply["messages"] == ["OK, I'll put it in the box."]
    assert (link.voice_inputs[-1].command, link.voice_inputs[-1].area) == (VoiceId.PUT_OBJECT_IN_GIVEN_AREA, "box")
    assert say(intent="WaitTimeIntent", slots={"duration": "PT1M"})["voice_inputs"][0]["area"] == "60 seconds"

    # The robot asks; the next turn carries the question; the operator answers in the same conversation.
    prompt = client.post("/v1/prompts", json={"dialog": "MoveAway", "trajectory_id": 3},
                         headers=auth(CONTROLLER)).json()["prompt"]  # fmt: skip
    state = client.get(f"/v1/conversations/{cid}", headers=auth(VIEWER)).json()
    assert state["pending_prompt"]["id"] == prompt["id"] and state["turns"] == 3
    asked = say("what are you doing?")
    assert asked["messages"][-1] == "I need to pass, can you move?" and asked["pending_prompt"]["id"] == prompt["id"]
    answered = say("yes, I stepped back", in_reply_to=prompt["id"])
    assert answered["answered_prompt"]["state"] == "answered"
    assert answered["loop_commands"] == ["answer", "recheck"]
    assert link.voice_inputs[-1].prompt_id == prompt["id"]

    events = client.get(f"/v1/conversations/{cid}/events", headers=auth(VIEWER)).json()["events"]
    kinds = [e["type"] for e in events]
    for kind in ("conversation.created", "user.message", "bot.message", "prompt.created", "prompt.delivered",
                 "prompt.answered"):  # fmt: skip
        assert kind in kinds
    closed = client.delete(f"/v1/conversations/{cid}", headers=auth(OPERATOR)).json()
    assert closed["state"] == "closed"
    assert (
        client.post(f"/v1/conversations/{cid}/messages", json={"text": "hi"}, headers=auth(OPERATOR)).status_code == 409
    )


def test_message_errors():
    cell = make_cell()
    cid = cell.client.post("/v1/conversations", headers=auth(OPERATOR)).json()["conversation_id"]

    def post(body, conv=cid):
        return cell.client.post(f"/v1/conversations/{conv}/messages", json=body, headers=auth(OPERATOR))

    assert post({"text": "hi"}, conv="c-unknown").status_code == 404
    assert post({"intent": "FlyIntent"}).status_code == 422
    assert "unknown area" in post({"intent": "PlaceObjectIntent", "slots": {"area": "kitchen"}}).json()["detail"]
    assert post({"intent": "WaitTimeIntent", "slots": {"duration": "forever"}}).status_code == 422
    assert post({"text": "hi", "intent": "AMAZON.YesIntent"}).status_code == 422
    assert post({}).status_code == 422
    assert post({"text": "yes", "in_reply_to": "p-unknown"}).status_code == 404
    prompt = cell.client.post("/v1/prompts", json={"dialog": "MoveAway"}, headers=auth(CONTROLLER)).json()["prompt"]
    wrong = post({"text": "put it on the left", "in_reply_to": prompt["id"]})
    assert wrong.status_code == 422 and wrong.json()["expected"] == ["yes", "no"]
    assert not cell.link.voice_inputs
    unclear = post({"text": "the weather is nice"})
    assert unclear.status_code == 200 and unclear.json()["understood"] is False
    assert not cell.link.voice_inputs


def test_idempotent_message():
    cell = make_cell()
    cid = cell.client.post("/v1/conversations", headers=auth(OPERATOR)).json()["conversation_id"]
    body = {"text": "re-plan please", "idempotency_key": "k-1"}
    first = cell.client.post(f"/v1/conversations/{cid}/messages", json=body, headers=auth(OPERATOR))
    second = cell.client.post(f"/v1/conversations/{cid}/messages", json=body, headers=auth(OPERATOR))
    assert first.json() == second.json()
    assert len(cell.link.voice_inputs) == 1


def _stop_channels(pki):
    """(name, scope token, action) for every way to say stop; each action runs against a fresh cell."""

    def rest(cell):
        return cell.client.post("/v1/commands/stop", headers=auth(VIEWER))

    def text_command(cell):
        return cell.client.post("/v1/commands", json={"text": "Stop!"}, headers=auth(OPERATOR))

    def message(cell):
        cid = cell.client.post("/v1/conversations", headers=auth(OPERATOR)).json()["conversation_id"]
        return cell.client.post(f"/v1/conversations/{cid}/messages", json={"text": "stop and put it on the left"},
                                headers=auth(OPERATOR))  # fmt: skip

    def alexa_local(cell):
        return cell.client.post(
            "/alexa", json=alexa_body(intent("StopRobotIntent"), cell.clock), headers=auth(OPERATOR)
        )

    def alexa_builtin(cell):
        return cell.client.post("/alexa", json=alexa_body(intent("AMAZON.StopIntent"), cell.clock),
                                headers=auth(OPERATOR))  # fmt: skip

    def gesture(cell):
        return cell.client.post("/v1/gestures", json={"gesture": "STOP", "confidence": 0.95}, headers=auth(OPERATOR))

    return {"rest": rest, "text-command": text_command, "conversation": message, "alexa-local": alexa_local,
            "alexa-builtin": alexa_builtin, "gesture": gesture}  # fmt: skip


@pytest.mark.parametrize("channel", ["rest", "text-command", "conversation", "alexa-local", "alexa-builtin", "gesture",
                                     "alexa-production"])  # fmt: skip
def test_stop_from_any_channel_reaches_the_loop_first(pki, channel):
    from cellctl.cell_link import LocalCellLink

    link = RecordingLink(LocalCellLink())
    if channel == "alexa-production":
        cell = make_cell(mode="production", link=link, trust_roots=[pki.root],
                         cert_fetcher=DictFetcher({CERT_URL: pki.chain_pem(pki.leaf())}))  # fmt: skip
        response = signed_post(cell.client, pki, alexa_body(intent("StopRobotIntent"), cell.clock))
    else:
        cell = make_cell(link=link)
        response = _stop_channels(pki)[channel](cell)
    assert response.status_code == 200, response.text
    assert link.calls[0] == ("loop", "stop")
    (stop,) = [c for c in link.inner.loop_commands if c.kind == "stop"]
    entries = [e for e in cell.service.audit.recent() if e["action"] == "loop.stop"]
    assert len(entries) == 1 and entries[0]["identity"].startswith(("tok-", "amzn-"))


def test_pause_and_resume_commands():
    cell = make_cell()
    assert cell.client.post("/v1/commands/pause", json={"reason": "tea"}, headers=auth(VIEWER)).status_code == 200
    assert cell.client.post("/v1/commands/resume", headers=auth(VIEWER)).status_code == 403  # relaxing: operator only
    assert cell.client.post("/v1/commands/resume", headers=auth(OPERATOR)).status_code == 200
    assert [c.kind for c in cell.link.loop_commands] == ["pause", "resume"]
    assert cell.link.loop_commands[0].detail == "tea"
    assert cell.client.post("/v1/commands/stop").status_code == 401


def test_text_commands_answer_prompts_too():
    cell = make_cell()
    cell.client.post("/v1/prompts", json={"dialog": "MoveToUser"}, headers=auth(CONTROLLER))
    reply = cell.client.post("/v1/commands", json={"text": "yes please"}, headers=auth(OPERATOR)).json()
    assert reply["answered_prompt"]["answer"] == "yes"
    assert [c.kind for c in cell.link.loop_commands] == ["answer", "resume"]  # CAN_GO: resume after a re-check


def test_gesture_endpoint():
    cell = make_cell()
    response = cell.client.post("/v1/gestures", json={"gesture": "POINT_AT", "confidence": 0.8, "area": "left"},
                                headers=auth(OPERATOR))  # fmt: skip
    assert response.status_code == 200 and response.json()["loop_commands"] == []
    (event,) = cell.link.gesture_events
    assert (event.gesture, event.area, event.confidence) == (GestureId.POINT_AT, "left", 0.8)
    assert cell.client.post("/v1/gestures", json={"gesture": "WAVE"}, headers=auth(OPERATOR)).status_code == 422
    assert (
        cell.client.post("/v1/gestures", json={"gesture": "STOP", "confidence": 2}, headers=auth(OPERATOR)).status_code
        == 422
    )
    off = make_cell(voice={"gesture_endpoint": False})
    assert off.client.post("/v1/gestures", json={"gesture": "STOP"}, headers=auth(OPERATOR)).status_code == 404


def test_status_fused_and_health():
    cell = make_cell()
    cell.link.status_body = {"robot": {"mode": "RUNNING"}, "safety": {"alpha": 0.5, "reason": "separation"}, "loop": {}}
    cell.link.fused.append(
        FusedCommand(command=FusedId.PLACE_OBJECT_GIVEN_AREA, confidence=0.9, stamp_s=1.0, area="left")
    )
    status = cell.client.get("/v1/status", headers=auth(VIEWER)).json()
    assert status["cell"]["safety"]["alpha"] == 0.5 and status["voice_api"]["mode"] == "local"
    fused = cell.client.get("/v1/fused", params={"limit": 5}, headers=auth(VIEWER)).json()["fused"]
    assert fused[0]["command"] == "PLACE_OBJECT_GIVEN_AREA" and fused[0]["area"] == "left"
    cid = cell.client.post("/v1/conversations", headers=auth(OPERATOR)).json()["conversation_id"]
    said = cell.client.post(f"/v1/conversations/{cid}/messages", json={"text": "status"}, headers=auth(OPERATOR))
    assert said.json()["messages"] == ["The robot is running. Speed is at 50 percent. Limited by separation."]
    assert cell.client.get("/healthz").json()["ok"] is True

    def broken():
        raise RuntimeError("loop gone")

    cell.link.status = broken
    assert cell.client.get("/v1/status", headers=auth(VIEWER)).status_code == 503


def test_audit_endpoint_is_for_controllers():
    cell = make_cell()
    cell.client.post("/v1/commands/stop", headers=auth(VIEWER))
    assert cell.client.get("/v1/audit", headers=auth(OPERATOR)).status_code == 403
    entries = cell.client.get("/v1/audit", headers=auth(CONTROLLER)).json()["entries"]
    assert entries[-1]["action"] == "loop.stop"


class RefusingLink(RecordingLink):
    """A link whose channels refuse everything (as a closed channel does)."""

    def send_loop_command(self, command):
        raise ValueError("channel closed")

    def send_voice_input(self, voice):
        raise ValueError("channel closed")


def test_a_refusing_link_is_reported_never_hidden():
    from cellctl.cell_link import LocalCellLink

    link = RefusingLink(LocalCellLink())
    cell = make_cell(link=link)
    stop = cell.client.post("/v1/commands/stop", headers=auth(VIEWER))
    assert stop.status_code == 503 and "did not take the stop" in stop.json()["detail"]
    spoken = cell.client.post(
        "/alexa", json=alexa_body(intent("AMAZON.StopIntent"), cell.clock), headers=auth(OPERATOR)
    )
    assert (
        spoken.status_code == 200 and "could not reach the robot" in spoken.json()["response"]["outputSpeech"]["text"]
    )
    prompt = cell.client.post("/v1/prompts", json={"dialog": "MoveAway"}, headers=auth(CONTROLLER)).json()["prompt"]
    answer = cell.client.post(f"/v1/prompts/{prompt['id']}/answer", json={"answer": "yes"}, headers=auth(OPERATOR))
    assert answer.status_code == 503
    assert cell.service.manager.get_prompt(prompt["id"]).state.value == "created"  # still open: retry possible


def test_a_rejected_message_changes_nothing():
    cell = make_cell()
    cid = cell.client.post("/v1/conversations", headers=auth(OPERATOR)).json()["conversation_id"]
    prompt = cell.client.post("/v1/prompts", json={"dialog": "MoveAway"}, headers=auth(CONTROLLER)).json()["prompt"]
    before = cell.client.get(f"/v1/conversations/{cid}", headers=auth(VIEWER)).json()
    for body in ({"text": "put it on the left", "in_reply_to": prompt["id"]}, {"text": "yes", "in_reply_to": "p-x"},
                 {"intent": "PlaceObjectIntent", "slots": {"area": "moon"}}):  # fmt: skip
        response = cell.client.post(f"/v1/conversations/{cid}/messages", json=body, headers=auth(OPERATOR))
        assert 400 <= response.status_code < 500
    after = cell.client.get(f"/v1/conversations/{cid}", headers=auth(VIEWER)).json()
    assert (after["turns"], after["last_seq"]) == (before["turns"], before["last_seq"])
    assert not cell.link.voice_inputs and not cell.link.loop_commands
    assert cell.service.manager.get_prompt(prompt["id"]).state.value == "created"


def test_conversations_see_their_own_and_the_cells_events_only():
    cell = make_cell()
    a = cell.client.post("/v1/conversations", headers=auth(OPERATOR)).json()["conversation_id"]
    b = cell.client.post("/v1/conversations", headers=auth(OPERATOR)).json()["conversation_id"]
    cell.client.post(f"/v1/conversations/{a}/messages", json={"text": "re-plan"}, headers=auth(OPERATOR))
    cell.client.post("/v1/prompts", json={"dialog": "MoveAway"}, headers=auth(CONTROLLER))
    seen_by_b = cell.client.get(f"/v1/conversations/{b}/events", headers=auth(VIEWER)).json()["events"]
    assert {e["conversation_id"] for e in seen_by_b} <= {b, None}
    assert "prompt.created" in [e["type"] for e in seen_by_b]
    seen_by_all = cell.client.get("/v1/events", headers=auth(VIEWER)).json()["events"]
    assert {a, b, None} <= {e["conversation_id"] for e in seen_by_all}


def test_idle_conversations_close_and_the_oldest_is_evicted():
    cell = make_cell(voice={"conversation_idle_s": 60.0, "max_conversations": 2})
    ids = [cell.client.post("/v1/conversations", headers=auth(OPERATOR)).json()["conversation_id"] for _ in range(3)]
    states = {i: cell.client.get(f"/v1/conversations/{i}", headers=auth(VIEWER)).json()["state"] for i in ids}
    assert states == {ids[0]: "closed", ids[1]: "open", ids[2]: "open"}
    cell.clock.advance(61.0)
    cell.poll()
    closed = cell.client.get(f"/v1/conversations/{ids[2]}", headers=auth(VIEWER)).json()
    assert closed["state"] == "closed" and closed["close_reason"] == "idle"
