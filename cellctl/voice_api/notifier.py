"""The optional outbound notifier: robot prompts POSTed as JSON to a configured URL.

This is the local stand-in for the paper's Node-RED push (a flow that makes the Echo speak or
opens the skill with a text command). Non-blocking for the caller: a bounded queue drained by
one worker thread; when the queue is full the oldest notification is dropped and counted; every
failure is logged and counted, never raised. A 2xx answer to a ``prompt.created`` notification
marks the prompt delivered through ``notifier``.

Body: ``{"event": "prompt.created", "prompt": {...prompt fields...}, "text": "...", "ssml": ...}``.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import urllib.error
import urllib.request
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)

_STOP = object()


class Notifier:
    def __init__(
        self,
        url: str,
        *,
        timeout_s: float = 2.0,
        max_queue: int = 64,
        token: str | None = None,
        on_delivered: Callable[[dict[str, Any]], None] | None = None,
    ) -> None:
        self.url = url
        self.timeout_s = timeout_s
        self._token = token
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=max_queue)
        self._on_delivered = on_delivered
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.sent = 0
        self.failed = 0
        self.dropped = 0

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="voice-notifier", daemon=True)
            self._thread.start()

    def submit(self, payload: dict[str, Any]) -> None:
        """Queue one notification; never blocks (drops the oldest when full)."""
        with self._lock:
            while True:
                try:
                    self._queue.put_nowait(payload)
                    return
                except queue.Full:
                    try:
                        self._queue.get_nowait()
                        self.dropped += 1
                        log.warning("notifier backlog full: dropped the oldest notification")
                    except queue.Empty:
                        pass

    def close(self, timeout_s: float = 2.0) -> None:
        if self._thread is None:
            return
        with self._lock:
            try:
                self._queue.put_nowait(_STOP)
            except queue.Full:
                self._queue.get_nowait()
                self._queue.put_nowait(_STOP)
        self._thread.join(timeout_s)
        self._thread = None

    def stats(self) -> dict[str, int]:
        return {"sent": self.sent, "failed": self.failed, "dropped": self.dropped, "queued": self._queue.qsize()}

    def _run(self) -> None:
        while True:
            payload = self._queue.get()
            if payload is _STOP:
                return
            if self._post(payload):
                self.sent += 1
                if self._on_delivered is not None:
                    try:
                        self._on_delivered(payload)
                    except Exception:
                        log.exception("notifier delivery callback failed")
            else:
                self.failed += 1

    def _post(self, payload: dict[str, Any]) -> bool:
        data = json.dumps(payload).encode()
        headers = {"Content-Type": "application/json"}
        if self._token:
            headers["Authorization"] = f"Bearer {self._token}"
        request = urllib.request.Request(self.url, data=data, headers=headers, method="POST")
        try:
            with urllib.request.urlopen(request, timeout=self.timeout_s) as response:
                response.read(4096)
                ok = 200 <= response.status < 300
        except (urllib.error.URLError, OSError, ValueError) as exc:
            log.warning("notifier POST to %s failed: %s", self.url, exc)
            return False
        if not ok:
            log.warning("notifier POST to %s answered HTTP %s", self.url, response.status)
        return ok
