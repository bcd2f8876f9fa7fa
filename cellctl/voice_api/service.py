"""The voice API's parts wired together, the robot-event poller, and the SSE wake-up signal."""

from __future__ import annotations

import asyncio
import collections
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from cellctl.cell_link import CellLink
from cellctl.config import VoiceConfig
from cellctl.voice_api.audit_log import AuditLog
from cellctl.voice_api.dialogue import Actor, DialogueError, DialogueManager, Event
from cellctl.voice_api.notifier import Notifier
from cellctl.voice_api.prompts import CancelSpec, PromptRequestError, parse_robot_event
from cellctl.voice_api.replay import IdempotencyStore, SeenIds
from cellctl.voice_api.security import RateLimiter, TokenStore
from cellctl.voice_api.skill import AlexaSkill
from cellctl.voice_api.verify import AlexaVerifier

log = logging.getLogger(__name__)

ROBOT = Actor("robot", "robot")


class Broadcaster:
    """Wakes SSE streams and long polls when an event is emitted (callable from any thread)."""

    def __init__(self) -> None:
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread_id: int | None = None
        self._event: asyncio.Event | None = None

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop, self._thread_id, self._event = loop, threading.get_ident(), asyncio.Event()

    def current(self) -> asyncio.Event | None:
        """Take this *before* reading events, then wait on it: no wake-up is lost in between."""
        return self._event

    def notify(self) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        if threading.get_ident() == self._thread_id:
            self._fire()
        else:
            loop.call_soon_threadsafe(self._fire)

    def _fire(self) -> None:
        event, self._event = self._event, asyncio.Event()
        if event is not None:
            event.set()

    async def wait(self, event: asyncio.Event | None, timeout_s: float) -> bool:
        """True when woken, False on timeout."""
        if event is None:
            await asyncio.sleep(min(timeout_s, 0.05))
            return False
        try:
            await asyncio.wait_for(event.wait(), timeout_s)
            return True
        except TimeoutError:
            return False


@dataclass
class VoiceService:
    config: VoiceConfig
    link: CellLink
    manager: DialogueManager
    skill: AlexaSkill
    tokens: TokenStore
    verifier: AlexaVerifier | None
    seen_requests: SeenIds
    idempotency: IdempotencyStore
    limiter: RateLimiter
    audit: AuditLog
    notifier: Notifier | None
    clock: Callable[[], float]
    monotonic: Callable[[], float]
    broadcaster: Broadcaster = field(default_factory=Broadcaster)
    counters: collections.Counter[str] = field(default_factory=collections.Counter)
    streams: int = 0
    closing: bool = False
    poller_task: asyncio.Task | None = None

    @property
    def production(self) -> bool:
        return self.config.mode == "production"

    def on_event(self, event: Event) -> None:
        self.broadcaster.notify()
        if self.notifier is not None and event.type in _NOTIFIED:
            prompt = event.data.get("prompt", {})
            self.notifier.submit({"event": event.type, "prompt": prompt, "text": prompt.get("text"),
                                  "ssml": prompt.get("ssml")})  # fmt: skip

    def notifier_delivered(self, payload: dict[str, Any]) -> None:
        if payload.get("event") == "prompt.created":
            self.manager.mark_delivered(payload["prompt"]["id"], "notifier")

    # ------------------------------------------------------------------------------ robot side
    def handle_robot_event(self, event: Any) -> None:
        """One PredictorWarning or robot-event dict -> a prompt (or a cancellation). Never raises."""
        self.counters["robot_events"] += 1
        try:
            request = parse_robot_event(event, default_expires_s=self.config.prompt_expiry_s,
                                        areas=self.manager.areas)  # fmt: skip
            if isinstance(request, CancelSpec):
                self.manager.cancel(request, ROBOT)
                return
            actor = Actor(request.source, "robot")
            prompt, created = self.manager.create_prompt(request, actor)
            if not created:
                self.counters["robot_prompts_duplicate"] += 1
                log.debug("robot prompt for %s already open as %s", request.correlation_id, prompt.id)
        except (PromptRequestError, DialogueError) as exc:
            self.counters["robot_events_rejected"] += 1
            log.warning("robot event rejected: %s (%r)", exc, _short(event))
        except Exception:
            self.counters["robot_events_rejected"] += 1
            log.exception("robot event could not be handled: %r", _short(event))

    async def poll_forever(self) -> None:
        """The background task: robot events every ``poll_interval_s`` and the expiry sweep."""
        interval = self.config.poll_interval_s
        while not self.closing:
            self.poll_once()
            await asyncio.sleep(interval)

    def poll_once(self) -> None:
        try:
            events = self.link.poll_robot_events()
        except Exception:
            self.counters["poll_errors"] += 1
            log.exception("poll_robot_events failed")
            events = []
        for event in events or ():
            self.handle_robot_event(event)
        try:
            self.manager.sweep()
        except Exception:
            self.counters["sweep_errors"] += 1
            log.exception("dialogue sweep failed")

    def status_text(self) -> str:
        try:
            return describe_status(self.link.status())
        except Exception:
            log.exception("link.status() failed")
            return "I can't read the cell status right now."

    def api_stats(self) -> dict[str, Any]:
        return {
            "mode": self.config.mode,
            "open_prompts": len(self.manager.list_prompts("open")),
            "open_conversations": sum(c.is_open for c in self.manager.list_conversations()),
            "streams": self.streams,
            "last_seq": self.manager.last_seq,
            "rate_limited": self.limiter.rejected,
            "notifier": self.notifier.stats() if self.notifier else None,
            "poller_alive": self.poller_alive,
            "counters": dict(self.counters),
            "certificate_fetches": self.verifier.fetches if self.verifier else None,
        }

    @property
    def poller_alive(self) -> bool | None:
        if self.poller_task is None:
            return None
        return not self.poller_task.done()


_NOTIFIED = frozenset({"prompt.created", "prompt.answered", "prompt.expired", "prompt.cancelled"})


def describe_status(status: dict[str, Any]) -> str:
    """A spoken summary of ``CellLink.status()`` (robot mode, speed scaling, what limits it)."""
    robot = status.get("robot") or {}
    safety = status.get("safety") or {}
    loop = status.get("loop") or {}
    parts = []
    mode = robot.get("mode") or robot.get("state") or loop.get("state")
    if isinstance(mode, str) and mode:
        parts.append(f"The robot is {mode.lower().replace('_', ' ')}.")
    alpha = safety.get("alpha")
    if isinstance(alpha, (int, float)) and not isinstance(alpha, bool):
        parts.append(f"Speed is at {100.0 * float(alpha):.0f} percent.")
    reason = safety.get("reason") or safety.get("limited_by")
    if isinstance(reason, str) and reason:
        parts.append(f"Limited by {reason.replace('_', ' ')}.")
    return " ".join(parts) or "The cell is running."


def _short(event: Any) -> str:
    text = repr(event)
    return text if len(text) <= 200 else text[:200] + "..."
