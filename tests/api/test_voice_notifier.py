"""The outbound notifier: prompts POSTed to a local HTTP receiver; failures are counted, never raised."""

from __future__ import annotations

import http.server
import json
import threading
import time

from voice_kit import CONTROLLER, make_cell

from cellctl.voice_api.notifier import Notifier


class Receiver:
    def __init__(self, status: int = 200) -> None:
        self.bodies: list[dict] = []
        self.headers: list[dict] = []
        receiver = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_POST(self):  # noqa: N802 - http.server API
                length = int(self.headers["Content-Length"])
                receiver.bodies.append(json.loads(self.rfile.read(length)))
                receiver.headers.append(dict(self.headers))
                self.send_response(status)
                self.end_headers()

            def log_message(self, *args):
                pass

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/speak"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


def _wait(predicate, timeout_s: float = 20.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return False


def test_prompts_reach_the_notifier_and_count_as_delivered():
    receiver = Receiver()
    try:
        cell = make_cell(voice={"notifier_url": receiver.url}, environ={"CELLCTL_NOTIFIER_TOKEN": "flow-secret"})
        with cell.client as client:
            prompt = client.post("/v1/prompts", json={"dialog": "MoveAway"},
                                 headers={"Authorization": f"Bearer {CONTROLLER}"}).json()["prompt"]  # fmt: skip
            assert _wait(lambda: cell.service.manager.get_prompt(prompt["id"]).delivered_via == ["notifier"])
            client.post(f"/v1/prompts/{prompt['id']}/cancel", headers={"Authorization": f"Bearer {CONTROLLER}"})
            assert _wait(lambda: len(receiver.bodies) == 2)
        first, second = receiver.bodies
        assert first["event"] == "prompt.created" and first["text"] == "I need to pass, can you move?"
        assert second["event"] == "prompt.cancelled"
        assert receiver.headers[0]["Authorization"] == "Bearer flow-secret"
    finally:
        receiver.close()


def test_a_failing_notifier_is_counted_and_the_api_keeps_serving():
    receiver = Receiver(status=500)
    try:
        cell = make_cell(voice={"notifier_url": receiver.url, "notifier_timeout_s": 1.0})
        with cell.client as client:
            response = client.post("/v1/prompts", json={"dialog": "Replan"},
                                   headers={"Authorization": f"Bearer {CONTROLLER}"})  # fmt: skip
            assert response.status_code == 201
            assert _wait(lambda: cell.service.notifier.failed == 1)
            prompt = cell.service.manager.get_prompt(response.json()["prompt"]["id"])
            assert prompt.state.value == "created" and prompt.delivered_via == []
    finally:
        receiver.close()


def test_the_backlog_is_bounded_and_drops_the_oldest():
    notifier = Notifier("http://127.0.0.1:9/unused", max_queue=3)  # never started: nothing is sent
    for n in range(5):
        notifier.submit({"n": n})
    assert notifier.dropped == 2
    assert [notifier._queue.get_nowait()["n"] for _ in range(3)] == [2, 3, 4]


def test_an_unreachable_notifier_fails_quietly():
    notifier = Notifier("http://127.0.0.1:9/nothing-listens", timeout_s=0.5)
    notifier.start()
    notifier.submit({"event": "prompt.created", "prompt": {"id": "p-1"}})
    assert _wait(lambda: notifier.failed == 1)
    notifier.close()
