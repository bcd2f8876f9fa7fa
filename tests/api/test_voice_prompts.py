"""Robot-initiated prompts: life cycle, polling, expiry, single-use answers, idempotency, robot events."""

from __future__ import annotations

import pytest
from voice_kit import CONTROLLER, OPERATOR, VIEWER, auth, make_cell
from voice_kit import warning as _warning

from cellctl.messages import VoiceId


def _create(cell, **body):
    response = cell.client.post("/v1/prompts", json=body or {"dialog": "MoveAway"}, headers=auth(CONTROLLER))
    assert response.status_code == 201, response.text
    return response.json()["prompt"]


def _get(cell, prompt_id):
    return cell.client.get(f"/v1/prompts/{prompt_id}", headers=auth(VIEWER)).json()


def _answer(cell, prompt_id, answer="yes", **extra):
    return cell.client.post(f"/v1/prompts/{prompt_id}/answer", json={"answer": answer, **extra},
                            headers=auth(OPERATOR))  # fmt: skip


def _events(cell, after=0, path="/v1/events"):
    return cell.client.get(path, params={"after": after}, headers=auth(VIEWER)).json()


def test_life_cycle_over_polling():
    cell = make_cell()
    prompt = _create(cell, dialog="Replan", trajectory_id=9)
    assert prompt["state"] == "created" and prompt["text"] == "I can't reach the part, shall I re-plan?"
    polled = _events(cell)
    assert [e["type"] for e in polled["events"]][-1] == "prompt.created"
    assert _get(cell, prompt["id"])["state"] == "delivered"
    assert _get(cell, prompt["id"])["delivered_via"] == ["poll"]

    response = _answer(cell, prompt["id"], "Yes", source="ui")
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["answered_prompt"]["state"] == "answered" and body["answered_prompt"]["answer"] == "yes"
    assert body["voice_inputs"][0]["command"] == "REPLAN_TRAJECTORY"
    (voice,) = cell.link.voice_inputs
    assert (voice.command, voice.prompt_id) == (VoiceId.REPLAN_TRAJECTORY, prompt["id"])
    assert [c.kind for c in cell.link.loop_commands] == ["answer"]  # re-planning relaxes nothing

    types = [e["type"] for e in _events(cell, polled["cursor"])["events"]]
    assert types[:2] == ["prompt.delivered", "command.sent"] and "prompt.answered" in types


def test_second_answer_is_409_and_changes_nothing():
    cell = make_cell()
    prompt = _create(cell)
    assert _answer(cell, prompt["id"], "yes").status_code == 200
    again = _answer(cell, prompt["id"], "no")
    assert again.status_code == 409
    assert again.json()["prompt"]["answer"] == "yes"
    assert len(cell.link.voice_inputs) == 1
    assert _answer(cell, prompt["id"], "yes").status_code == 409  # the same answer without a key: still single use


def test_idempotent_answer():
    cell = make_cell()
    prompt = _create(cell)
    first = _answer(cell, prompt["id"], "yes", idempotency_key="hmi-1")
    replay = _answer(cell, prompt["id"], "yes", idempotency_key="hmi-1")
    assert first.status_code == replay.status_code == 200
    assert replay.json() == first.json() and replay.headers["Idempotent-Replayed"] == "true"
    assert len(cell.link.voice_inputs) == 1
    clash = _answer(cell, prompt["id"], "no", idempotency_key="hmi-1")
    assert clash.status_code == 422 and "different request body" in clash.json()["detail"]


def test_unknown_and_invalid_answers():
    cell = make_cell()
    assert _answer(cell, "p-doesnotexist").status_code == 404
    prompt = _create(cell)
    bad = _answer(cell, prompt["id"], "maybe")
    assert bad.status_code == 422 and bad.json()["expected"] == ["yes", "no"]
    assert _get(cell, prompt["id"])["state"] == "created"
    assert cell.client.get("/v1/prompts/p-nope", headers=auth(VIEWER)).status_code == 404


def test_expiry():
    cell = make_cell()
    prompt = _create(cell, dialog="MoveAway", expires_s=5)
    cell.clock.advance(4.9)
    cell.poll()
    assert _get(cell, prompt["id"])["state"] == "created"
    cell.clock.advance(0.2)
    cell.poll()
    state = _get(cell, prompt["id"])
    assert state["state"] == "expired" and state["end_reason"] == "no answer in time"
    late = _answer(cell, prompt["id"])
    assert late.status_code == 409 and "expired" in late.json()["detail"]
    assert not cell.link.voice_inputs and not cell.link.loop_commands
    assert "prompt.expired" in [e["type"] for e in _events(cell)["events"]]


def test_expired_is_seen_even_before_the_sweep():
    cell = make_cell()
    prompt = _create(cell, dialog="MoveAway", expires_s=1)
    cell.clock.advance(2.0)
    assert _answer(cell, prompt["id"]).status_code == 409


def test_default_expiry_is_the_configured_one():
    cell = make_cell(voice={"prompt_expiry_s": 7.0})
    prompt = _create(cell)
    assert prompt["expires_at"] - prompt["created_at"] == pytest.approx(7.0)


def test_one_question_at_a_time_the_rest_queue():
    cell = make_cell()
    first = _create(cell, dialog="MoveAway")
    second = _create(cell, dialog="Replan")
    info = _create(cell, kind="inform", text="Part three of five.")
    assert (second["state"], info["state"]) == ("queued", "created")
    assert _answer(cell, second["id"]).status_code == 409  # not asked yet
    assert _answer(cell, first["id"], "no").status_code == 200
    assert _get(cell, second["id"])["state"] == "created"
    assert _answer(cell, info["id"], "yes").status_code == 409  # announcements take no answer


def test_cancel():
    cell = make_cell()
    prompt = _create(cell)
    assert cell.client.post(f"/v1/prompts/{prompt['id']}/cancel", headers=auth(OPERATOR)).status_code == 403
    response = cell.client.post(f"/v1/prompts/{prompt['id']}/cancel", json={"reason": "person left"},
                                headers=auth(CONTROLLER))  # fmt: skip
    assert response.status_code == 200 and response.json()["state"] == "cancelled"
    assert _answer(cell, prompt["id"]).status_code == 409
    assert cell.client.post(f"/v1/prompts/{prompt['id']}/cancel", headers=auth(CONTROLLER)).status_code == 409
    assert cell.client.post("/v1/prompts/p-x/cancel", headers=auth(CONTROLLER)).status_code == 404


def test_scopes_of_the_prompt_endpoints():
    cell = make_cell()
    assert cell.client.post("/v1/prompts", json={"dialog": "MoveAway"}, headers=auth(OPERATOR)).status_code == 403
    prompt = _create(cell)
    denied = cell.client.post(f"/v1/prompts/{prompt['id']}/answer", json={"answer": "yes"}, headers=auth(CONTROLLER))
    assert denied.status_code == 403
    viewer = cell.client.post(f"/v1/prompts/{prompt['id']}/answer", json={"answer": "yes"}, headers=auth(VIEWER))
    assert viewer.status_code == 403
    assert _get(cell, prompt["id"])["state"] == "created"


def test_elicit_prompt_answer_carries_the_area():
    cell = make_cell()
    prompt = _create(cell, text="Where shall I put the block?", kind="elicit", expected=["left", "box"])
    assert _answer(cell, prompt["id"], "right").status_code == 422
    assert _answer(cell, prompt["id"], "box").status_code == 200
    (voice,) = cell.link.voice_inputs
    assert (voice.command, voice.area) == (VoiceId.PUT_OBJECT_IN_GIVEN_AREA, "box")


def test_list_prompts_by_state():
    cell = make_cell()
    a, b = _create(cell, dialog="MoveAway", correlation_id="x"), _create(cell, kind="inform", text="hello")
    _answer(cell, a["id"])
    listed = cell.client.get("/v1/prompts", params={"state": "answered"}, headers=auth(VIEWER)).json()["prompts"]
    assert [p["id"] for p in listed] == [a["id"]]
    open_ = cell.client.get("/v1/prompts", params={"state": "open"}, headers=auth(VIEWER)).json()["prompts"]
    assert [p["id"] for p in open_] == [b["id"]]
    assert cell.client.get("/v1/prompts", params={"state": "bogus"}, headers=auth(VIEWER)).status_code == 422


# ------------------------------------------------------------------ robot events (CellLink.poll_robot_events)
def test_predictor_warning_becomes_one_prompt_per_trajectory():
    cell = make_cell()
    cell.link.push_robot_event(_warning(17, text="I need to pass on your left, can you move?"))
    cell.link.push_robot_event(_warning(17))
    cell.poll()
    cell.link.push_robot_event(_warning(17))
    cell.poll()
    (prompt,) = cell.service.manager.list_prompts()
    spec = prompt.spec
    assert (spec.text, spec.dialog, spec.correlation_id, spec.trajectory_id, spec.source) == (
        "I need to pass on your left, can you move?",
        "MoveAway",
        "trajectory:17",
        17,
        "predictor",
    )
    assert cell.service.counters["robot_prompts_duplicate"] == 2


def test_a_warning_that_only_describes_is_turned_into_a_question():
    cell = make_cell()
    cell.link.push_robot_event(_warning(8, text="I will have to slow down near the center area"))
    cell.link.push_robot_event(_warning(9, text=""))
    cell.poll()
    texts = sorted(p.spec.text for p in cell.service.manager.list_prompts())
    assert texts == ["I need to pass, can you move?", "I will have to slow down near the center area. Can you move?"]


def test_task_layer_prompt_and_cancel_by_correlation():
    cell = make_cell()
    cell.link.push_robot_event({"type": "prompt", "text": "I can't reach the part, shall I re-plan?", "kind": "confirm",
                                "answers": {"yes": "REPLAN_TRAJECTORY", "no": "WAIT_FOR_COMMAND"},
                                "expires_s": 30, "correlation_id": "reach:3"})  # fmt: skip
    cell.poll()
    (prompt,) = cell.service.manager.list_prompts()
    assert prompt.state.value == "created" and prompt.expires_at - prompt.created_at == 30
    cell.link.push_robot_event({"type": "cancel", "correlation_id": "reach:3"})
    cell.poll()
    assert prompt.state.value == "cancelled"


@pytest.mark.parametrize(
    "event",
    [
        "not a dict",
        42,
        {"type": "shout", "text": "x"},
        {"type": "prompt"},
        {"type": "prompt", "text": "x" * 501},
        {"type": "prompt", "text": "ok?", "kind": "question"},
        {"type": "prompt", "text": "ok?", "answers": {"yes": "FLY_AWAY"}},
        {"type": "prompt", "text": "ok?", "expires_s": 0.1},
        {"type": "prompt", "text": "ok?", "expires_s": "soon"},
        {"type": "prompt", "text": "ok?", "dialog": "Nonsense"},
        {"type": "prompt", "text": "ok?", "colour": "red"},
        {"type": "prompt", "text": "ok?", "trajectory_id": "seven"},
        {"type": "prompt", "text": "ok?", "conversation_id": "c-unknown"},
        {"type": "prompt", "kind": "inform", "text": "hi", "expected": ["yes"]},
        {"type": "cancel"},
    ],
)
def test_malformed_robot_events_are_rejected_and_the_poller_goes_on(event):
    cell = make_cell()
    cell.link.push_robot_event(event)
    cell.link.push_robot_event({"type": "prompt", "dialog": "MoveAway"})
    cell.poll()
    assert cell.service.counters["robot_events_rejected"] == 1
    assert len(cell.service.manager.list_prompts()) == 1


def test_a_failing_link_poll_is_counted_not_fatal():
    cell = make_cell()

    def broken():
        raise RuntimeError("channel closed")

    cell.link.poll_robot_events = broken
    cell.poll()
    cell.poll()
    assert cell.service.counters["poll_errors"] == 2
    assert cell.client.get("/healthz").status_code == 200
