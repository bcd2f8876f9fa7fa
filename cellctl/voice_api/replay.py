"""Replay protection: Alexa request ids seen in the window, and idempotency keys with their results."""

from __future__ import annotations

import collections
import hashlib
import json
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any


class SeenIds:
    """Ids remembered for ``window_s`` (bounded; the oldest go first). ``add`` is False for a repeat."""

    def __init__(self, window_s: float, clock: Callable[[], float], max_entries: int = 65536) -> None:
        self._window_s = window_s
        self._clock = clock
        self._max = max_entries
        self._seen: collections.OrderedDict[str, float] = collections.OrderedDict()
        self._lock = threading.Lock()

    def add(self, key: str) -> bool:
        now = self._clock()
        with self._lock:
            self._prune(now)
            if key in self._seen:
                return False
            self._seen[key] = now + self._window_s
            while len(self._seen) > self._max:
                self._seen.popitem(last=False)
            return True

    def _prune(self, now: float) -> None:
        while self._seen:
            key, expiry = next(iter(self._seen.items()))
            if expiry > now:
                break
            del self._seen[key]


@dataclass(frozen=True)
class StoredResult:
    fingerprint: str
    status: int
    body: dict[str, Any]


class IdempotencyMismatch(ValueError):
    """An idempotency key was reused with a different request body."""


class IdempotencyStore:
    """``key -> (body fingerprint, response)`` for at least the replay window."""

    def __init__(self, window_s: float, clock: Callable[[], float], max_entries: int = 4096) -> None:
        self._window_s = window_s
        self._clock = clock
        self._max = max_entries
        self._items: collections.OrderedDict[str, tuple[float, StoredResult]] = collections.OrderedDict()
        self._lock = threading.Lock()

    @staticmethod
    def fingerprint(body: Any) -> str:
        return hashlib.sha256(json.dumps(body, sort_keys=True, default=str).encode()).hexdigest()

    def lookup(self, key: str, fingerprint: str) -> StoredResult | None:
        now = self._clock()
        with self._lock:
            while self._items:
                first, (expiry, _) = next(iter(self._items.items()))
                if expiry > now:
                    break
                del self._items[first]
            item = self._items.get(key)
        if item is None:
            return None
        stored = item[1]
        if stored.fingerprint != fingerprint:
            raise IdempotencyMismatch("this idempotency key was used with a different request body")
        return stored

    def store(self, key: str, fingerprint: str, status: int, body: dict[str, Any]) -> None:
        with self._lock:
            self._items[key] = (self._clock() + self._window_s, StoredResult(fingerprint, status, body))
            self._items.move_to_end(key)
            while len(self._items) > self._max:
                self._items.popitem(last=False)
