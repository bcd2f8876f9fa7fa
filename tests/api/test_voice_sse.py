"""Prompts reach connected clients over SSE on a real uvicorn server (127.0.0.1, ephemeral port)."""

from __future__ import annotations

import json
import time

import httpx
import pytest
from voice_kit import CONTROLLER, OPERATOR, TOKENS, VIEWER, auth, config, live_server
from voice_kit import warning as _warning

from cellctl.cell_link import LocalCellLink
from cellctl.voice_api.app import create_app

TIMEOUT_S = 30.0  # generous: the machine may be loaded; nothing here measures speed


class SseReader:
    def __init__(self, response: httpx.Response) -> None:
        self._lines = response.iter_lines()

    def next_event(self, deadline_s: float = TIMEOUT_S) -> dict:
        """The next SSE event as {"id", "event", "data"} (comments/heartbeats skipped)."""
        end = time.monotonic() + deadline_s
        event: dict = {}
        for line in self._lines:
            if time.monotonic() > end:
                break
            if line.startswith(":"):
                continue
            if not line:
                if event:
                    return event
                continue
            key, _, value = line.partition(": ")
            event[key] = json.loads(value) if key == "data" else value
        raise AssertionError("no SSE event in time")

    def until(self, kind: str) -> dict:
        end = time.monotonic() + TIMEOUT_S
        while time.monotonic() < end:
            event = self.next_event()
            if event.get("event") == kind:
                return event
        raise AssertionError(f"no {kind} event in time")


@pytest.fixture
def server():
    link = LocalCellLink()
    app = create_app(config(sse_heartbeat_s=0.2, poll_interval_s=0.02), link, tokens=TOKENS)
    with live_server(app) as base, httpx.Client(base_url=base, timeout=TIMEOUT_S) as client:
        yield client, link, app.state.voice


def test_prompt_life_cycle_over_sse(server):
    client, link, service = server
    with client.stream("GET", "/v1/events/stream", headers=auth(VIEWER)) as response:
        assert response.status_code == 200
        assert response.headers["content-type"].startswith("text/event-stream")
        sse = SseReader(response)
        snapshot = sse.next_event()
        assert snapshot["event"] == "snapshot" and snapshot["data"]["open_prompts"] == []

        link.push_robot_event(_warning(5))  # the background poller picks it up
        created = sse.until("prompt.created")
        prompt = created["data"]["data"]["prompt"]
        assert prompt["text"] == "I need to pass, can you move?" and prompt["trajectory_id"] == 5
        delivered = sse.until("prompt.delivered")
        assert delivered["data"]["data"]["via"] == "sse"
        assert int(delivered["id"]) > int(created["id"])

        answer = client.post(f"/v1/prompts/{prompt['id']}/answer", json={"answer": "yes"}, headers=auth(OPERATOR))
        assert answer.status_code == 200
        answered = sse.until("prompt.answered")
        assert answered["data"]["data"]["prompt"]["answer"] == "yes"
        last_id = answered["id"]

    # Resume after a disconnect: Last-Event-ID replays what was missed.
    client.post("/v1/prompts", json={"dialog": "Replan"}, headers=auth(CONTROLLER))
    with client.stream("GET", "/v1/events/stream", headers={**auth(VIEWER), "Last-Event-ID": last_id}) as response:
        assert SseReader(response).until("prompt.created")["data"]["data"]["prompt"]["dialog"] == "Replan"
    assert [c.kind for c in link.loop_commands] == ["answer", "recheck"]


def test_expiry_over_sse(server):
    client, _link, _service = server
    with client.stream("GET", "/v1/events/stream", headers=auth(VIEWER)) as response:
        sse = SseReader(response)
        sse.next_event()
        client.post("/v1/prompts", json={"dialog": "MoveAway", "expires_s": 1}, headers=auth(CONTROLLER))
        expired = sse.until("prompt.expired")
        assert expired["data"]["data"]["prompt"]["end_reason"] == "no answer in time"


def test_a_robot_prompt_reaches_a_rest_conversation_stream(server):
    client, link, _service = server
    conv = client.post("/v1/conversations", headers=auth(OPERATOR)).json()
    with client.stream("GET", conv["stream_url"], headers=auth(VIEWER)) as response:
        sse = SseReader(response)
        sse.next_event()
        link.push_robot_event({"type": "prompt", "dialog": "ObstacleDetected", "correlation_id": "obst:1"})
        prompt = sse.until("prompt.created")["data"]["data"]["prompt"]
        reply = client.post(f"/v1/conversations/{conv['conversation_id']}/messages",
                            json={"text": "I moved the obstacle", "in_reply_to": prompt["id"]},
                            headers=auth(OPERATOR)).json()  # fmt: skip
        assert reply["answered_prompt"]["answer"] == "yes"
        assert sse.until("prompt.answered")["data"]["data"]["prompt"]["id"] == prompt["id"]
    assert link.voice_inputs[-1].command.name == "MOVED_OBJECT"


def test_snapshot_delivers_prompts_created_before_connecting(server):
    client, _link, service = server
    created = client.post("/v1/prompts", json={"dialog": "MoveToUser"}, headers=auth(CONTROLLER)).json()["prompt"]
    with client.stream("GET", "/v1/events/stream", headers=auth(VIEWER)) as response:
        snapshot = SseReader(response).next_event()
        assert [p["id"] for p in snapshot["data"]["open_prompts"]] == [created["id"]]
    assert service.manager.get_prompt(created["id"]).delivered_via == ["sse"]


def test_long_poll_wakes_on_a_new_prompt(server):
    client, link, _service = server
    cursor = client.get("/v1/events", headers=auth(VIEWER)).json()["last_seq"]
    link.push_robot_event({"type": "prompt", "dialog": "Replan"})
    polled = client.get("/v1/events", params={"after": cursor, "wait_s": 20}, headers=auth(VIEWER)).json()
    assert "prompt.created" in [e["type"] for e in polled["events"]]


def test_stream_needs_a_token_and_a_known_conversation(server):
    client, _link, _service = server
    assert client.get("/v1/events/stream").status_code == 401
    assert client.get("/v1/conversations/c-nope/stream", headers=auth(VIEWER)).status_code == 404
    assert client.get("/v1/events/stream", headers={**auth(VIEWER), "Last-Event-ID": "x"}).status_code == 400


def test_healthz_reports_a_live_poller(server):
    client, _link, _service = server
    body = client.get("/healthz").json()
    assert body == {"ok": True, "mode": "local", "poller_alive": True}
