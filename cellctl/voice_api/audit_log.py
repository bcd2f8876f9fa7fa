"""The append-only audit log of the voice API: one JSON line per request that changed something.

Each line carries the wall time, who (a token id or an Alexa user hash, never a secret), by which
channel, what was done (the action), and its effects (prompt id, answer, loop command, voice
input). The file is opened in append mode and each line is flushed as it is written; a bounded
copy stays in memory for ``GET /v1/audit`` and tests.
"""

from __future__ import annotations

import collections
import datetime
import json
import logging
import os
import threading
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)


class AuditLog:
    def __init__(self, path: str | None, clock: Callable[[], float], memory: int = 1000) -> None:
        self.path = path or None
        self._clock = clock
        self._lock = threading.Lock()
        self._recent: collections.deque[dict[str, Any]] = collections.deque(maxlen=memory)
        self._file = None
        self.write_errors = 0
        if self.path:
            directory = os.path.dirname(os.path.abspath(self.path))
            os.makedirs(directory, exist_ok=True)
            self._file = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 - kept open for appends

    def record(self, action: str, **fields: Any) -> dict[str, Any]:
        """Append one entry; never raises (a failing disk is logged and counted)."""
        now = self._clock()
        entry = {"t": _iso(now), "t_s": round(now, 6), "action": action}
        entry.update({k: v for k, v in fields.items() if v is not None})
        line = json.dumps(entry, sort_keys=True, default=str)
        with self._lock:
            self._recent.append(entry)
            if self._file is not None:
                try:
                    self._file.write(line + "\n")
                    self._file.flush()
                except OSError as exc:
                    self.write_errors += 1
                    log.error("audit log %s: write failed: %s", self.path, exc)
        return entry

    def recent(self, limit: int = 100) -> list[dict[str, Any]]:
        with self._lock:
            return list(self._recent)[-limit:]

    def close(self) -> None:
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None


def _iso(t_s: float) -> str:
    return datetime.datetime.fromtimestamp(t_s, tz=datetime.UTC).isoformat(timespec="milliseconds")
