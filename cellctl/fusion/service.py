"""FusionService: gesture events and voice inputs in, fused commands and clarification prompts out.

This is what ``cellctl run`` hosts in its fusion/perception process (no web imports; torch only
through the classifier). Inputs may come from any thread (:meth:`FusionService.submit`, which
never blocks) or from any non-blocking source polled on each step (:meth:`add_source`, e.g. a
channel's ``poll`` or :func:`queue_source` for a ``multiprocessing.Queue``). Each
:meth:`~FusionService.step` drains them, runs the time manager on the explicit clock ``now_s``,
and for every closed window applies :func:`cellctl.fusion.decision.decide`:

- a command goes to ``on_fused(FusedCommand)``;
- a question goes to ``on_prompt(dict)`` as a robot event of the voice API
  (``cellctl/voice_api/prompts.py``): ``{"type": "prompt", "kind": "confirm" | "elicit" | "inform",
  "text": "Did you mean: …?", "expires_s": 20.0, "correlation_id": "fusion:N", …}``; a question made
  obsolete is withdrawn with ``{"type": "cancel", "correlation_id": "fusion:N"}``;
- every outcome (also "no command") goes to ``on_decision(Decision)`` and into ``history``.

Answers: the prompt's ``answers`` map "yes" (confirm) or the spoken area (elicit) to a voice
command, which the voice API sends back as a ``VoiceInput(source="prompt-answer")``. While the
question is pending (``fusion.clarify_expires_s``) such an answer is fused at once with the inputs
that made the question (e.g. the point-at gesture and its area) instead of opening a new window.

STOP and PAUSE gestures take a fast path (reference/fusion.md R11): they are decided (alone) and
sent the moment they arrive, once per window (a repeat in the same window is not sent again). The
window they are part of still closes and is decided as usual; when it comes to that same STOP or
PAUSE it is logged but not sent a second time.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any, Protocol

from cellctl.config import CellConfig, FusionConfig
from cellctl.fusion.decision import CLARIFY, COMMAND, Clarification, Decision, DecisionRules, decide
from cellctl.fusion.time_manager import Input, TimeManager, Window, check_input, encode_tensor
from cellctl.messages import FusedCommand, FusedId, GestureEvent, GestureId, VoiceId, VoiceInput

log = logging.getLogger(__name__)

FAST_GESTURES = frozenset({GestureId.STOP, GestureId.PAUSE})
PROMPT_ANSWER_SOURCE = "prompt-answer"


class Classifier(Protocol):
    """What FusionService needs of a classifier (:class:`~cellctl.fusion.model.FusionClassifier`)."""

    slots_per_channel: int

    def predict_proba(self, tensor: Any) -> Any: ...


def queue_source(q: Any, max_items: int = 256) -> Callable[[], list[Any]]:
    """A source that drains a ``queue.Queue`` / ``multiprocessing.Queue`` without blocking."""
    import queue as queue_module

    def poll() -> list[Any]:
        items: list[Any] = []
        while len(items) < max_items:
            try:
                items.append(q.get_nowait())
            except queue_module.Empty:
                break
        return items

    return poll


class _Pending:
    def __init__(self, correlation_id: str, clarification: Clarification, expires_s: float) -> None:
        self.correlation_id = correlation_id
        self.clarification = clarification
        self.expires_s = expires_s


class FusionService:
    """Runs the time manager and the classifier; see the module docstring for the contract."""

    def __init__(
        self,
        classifier: Classifier,
        config: FusionConfig = FusionConfig(),  # noqa: B008 - frozen
        *,
        on_fused: Callable[[FusedCommand], None] | None = None,
        on_prompt: Callable[[dict[str, Any]], None] | None = None,
        on_decision: Callable[[Decision], None] | None = None,
        known_areas: Iterable[str] | None = None,
        clock: Callable[[], float] = time.monotonic,
        history_slots: int = 256,
    ) -> None:
        self.classifier = classifier
        self.config = config
        self.on_fused = on_fused
        self.on_prompt = on_prompt
        self.on_decision = on_decision
        self.clock = clock
        areas = tuple(a.strip().lower() for a in known_areas) if known_areas is not None else None
        self.rules = DecisionRules(config.confidence_threshold, areas, config.max_wait_s)
        self.time_manager = TimeManager(config.window_s, classifier.slots_per_channel, config.grace_s)
        self.history: collections.deque[Decision] = collections.deque(maxlen=history_slots)
        self._inbox: collections.deque[Any] = collections.deque()
        self._inbox_lock = threading.Lock()
        self._step_lock = threading.Lock()
        self._sources: list[Callable[[], Iterable[Any]]] = []
        self._fast_sent: dict[int, GestureEvent] = {}  # id(event) -> event, for STOP / PAUSE sent early
        self._pending: _Pending | None = None
        self._prompt_count = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.stats: collections.Counter[str] = collections.Counter()

    @classmethod
    def from_config(cls, cell: CellConfig, **kwargs: Any) -> FusionService:
        """The service of a cell: its fusion settings, its model, its named areas."""
        from cellctl.fusion.model import FusionClassifier

        classifier = FusionClassifier.load(cell.fusion.model_path or None)
        kwargs.setdefault("known_areas", tuple(cell.task.areas))
        return cls(classifier, cell.fusion, **kwargs)

    # ------------------------------------------------------------------ inputs (any thread)
    def submit(self, item: GestureEvent | VoiceInput) -> None:
        """Queue one input; never blocks. A full queue drops its oldest input (counted)."""
        with self._inbox_lock:
            if len(self._inbox) >= self.config.queue_slots:
                self._inbox.popleft()
                self.stats["dropped_queue_full"] += 1
            self._inbox.append(item)

    submit_gesture = submit
    submit_voice = submit

    def add_source(self, poll: Callable[[], Iterable[Any]]) -> None:
        """Poll ``poll()`` (non-blocking, returns inputs) on every step."""
        self._sources.append(poll)

    # ------------------------------------------------------------------ the step
    def step(self, now_s: float | None = None) -> list[Decision]:
        """Take the queued inputs, close due windows at ``now_s`` (default: the clock), decide, emit."""
        with self._step_lock:
            now = self.clock() if now_s is None else float(now_s)
            decisions: list[Decision] = []
            for item in self._drain():
                decisions.extend(self._take(item, now))
            for window in self.time_manager.poll(now):
                decisions.append(self._close(window))
            self._expire_pending(now)
            return decisions

    def flush(self, now_s: float | None = None) -> list[Decision]:
        """Decide every open window now (shutdown)."""
        with self._step_lock:
            now = self.clock() if now_s is None else float(now_s)
            return [self._close(w) for w in self.time_manager.flush(now)]

    # ------------------------------------------------------------------ background thread
    def start(self, period_s: float = 0.01) -> None:
        """Step on the service clock every ``period_s`` in a daemon thread until :meth:`stop`."""
        if self._thread is not None:
            raise RuntimeError("FusionService is already running")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, args=(period_s,), name="fusion", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def _run(self, period_s: float) -> None:
        while not self._stop.is_set():
            try:
                self.step()
            except Exception:  # the service keeps serving; the cause is logged and counted
                self.stats["step_errors"] += 1
                log.exception("fusion step failed")
            self._stop.wait(period_s)

    # ------------------------------------------------------------------ internals
    def _drain(self) -> list[Any]:
        with self._inbox_lock:
            items = list(self._inbox)
            self._inbox.clear()
        for poll in self._sources:
            try:
                items.extend(poll())
            except Exception as exc:
                self.stats["source_errors"] += 1
                log.warning("fusion input source %r failed: %s", poll, exc)
        return items

    def _take(self, item: Any, now: float) -> list[Decision]:
        try:
            check_input(item)
            self._check_time(item, now)
        except ValueError as exc:
            self.stats["rejected"] += 1
            log.warning("fusion input rejected: %s", exc)
            return []
        self.stats["inputs"] += 1
        if isinstance(item, VoiceInput) and self._answers_pending(item, now):
            return [self._resolve(item, now)]
        decisions: list[Decision] = []
        if self.config.fast_stop and isinstance(item, GestureEvent) and item.gesture in FAST_GESTURES:
            decisions.extend(self._fast(item, now))
        self.time_manager.add(item)
        return decisions

    def _check_time(self, item: Input, now: float) -> None:
        age = now - item.stamp_s
        if age > self.config.max_input_age_s:
            limit = self.config.max_input_age_s
            raise ValueError(f"{type(item).__name__} stamped {age:.3f} s ago is stale (> {limit:g} s)")
        if -age > self.config.max_future_s:
            limit = self.config.max_future_s
            raise ValueError(
                f"{type(item).__name__} stamped {-age:.3f} s ahead of the fusion clock (> {limit:g} s);"
                " stamps must be time.monotonic() seconds of this machine"
            )

    def _classify(self, window: Window) -> Decision:
        return decide(window, self.classifier.predict_proba(window.tensor), self.rules)

    def _single_window(self, gestures: tuple[GestureEvent, ...], voices: tuple[VoiceInput, ...], now: float) -> Window:
        k = self.classifier.slots_per_channel
        tensor, overflow = encode_tensor([int(g.gesture) for g in gestures], [int(v.command) for v in voices], k)
        return Window(-1, now, now, now, gestures, voices, tensor, overflow)

    def _fast(self, gesture: GestureEvent, now: float) -> list[Decision]:
        """Decide a STOP / PAUSE alone at once; anything short of a command waits for the window."""
        if any(sent.gesture == gesture.gesture for sent in self._fast_sent.values()):
            self._fast_sent[id(gesture)] = gesture
            self.stats["fast_path_repeat"] += 1  # a repeat within a window means the same: sent once
            return []
        decision = self._classify(self._single_window((gesture,), (), now))
        if decision.kind != COMMAND:
            return []
        self._fast_sent[id(gesture)] = gesture
        self.stats["fast_path"] += 1
        return [self._emit(decision, fast=True)]

    def _close(self, window: Window) -> Decision:
        decision = self._classify(window)
        already = [g for g in window.gestures if id(g) in self._fast_sent]
        for g in already:
            self._fast_sent.pop(id(g), None)
        duplicate = (
            decision.kind == COMMAND
            and decision.command is not None
            and decision.command.command in (FusedId.STOP, FusedId.PAUSE)
            and any(FusedId[g.gesture.name] == decision.command.command for g in already)
        )
        return self._emit(decision, duplicate=duplicate)

    def _emit(self, decision: Decision, fast: bool = False, duplicate: bool = False) -> Decision:
        self.history.append(decision)
        self.stats[f"decision_{decision.kind}"] += 1
        log.info("fusion %s%s: %s", decision.kind, " (fast path)" if fast else "", decision.reason)
        if decision.kind == COMMAND and decision.command is not None:
            if not fast:
                self._withdraw_pending()
            if duplicate:
                self.stats["fast_path_not_repeated"] += 1
            else:
                self._call(self.on_fused, decision.command)
        elif decision.kind == CLARIFY and decision.clarification is not None:
            self._ask(decision.clarification, decision.window.closed_s)
        self._call(self.on_decision, decision)
        return decision

    def _ask(self, clarification: Clarification, now: float) -> None:
        self._withdraw_pending()
        self._prompt_count += 1
        correlation_id = f"fusion:{self._prompt_count}"
        prompt: dict[str, Any] = {
            "type": "prompt",
            "kind": clarification.kind,
            "text": clarification.text,
            "expires_s": float(self.config.clarify_expires_s),
            "correlation_id": correlation_id,
        }
        if clarification.kind == "confirm" and clarification.answer_voice is not None:
            prompt["expected"] = ["yes", "no"]
            prompt["answers"] = {"yes": clarification.answer_voice.name, "no": None}
        elif clarification.kind == "elicit":
            if self.rules.known_areas:
                prompt["expected"] = list(self.rules.known_areas)
            prompt["answers"] = {"*": VoiceId.PUT_OBJECT_IN_GIVEN_AREA.name}
        if clarification.kind in ("confirm", "elicit") and clarification.answer_voice is not None:
            self._pending = _Pending(correlation_id, clarification, now + self.config.clarify_expires_s)
        self.stats["prompts"] += 1
        self._call(self.on_prompt, prompt)

    def _withdraw_pending(self) -> None:
        if self._pending is not None:
            self._call(self.on_prompt, {"type": "cancel", "correlation_id": self._pending.correlation_id})
            self._pending = None

    def _expire_pending(self, now: float) -> None:
        if self._pending is not None and now >= self._pending.expires_s:
            self._pending = None  # the voice API expires its prompt by itself

    def _answers_pending(self, voice: VoiceInput, now: float) -> bool:
        pending = self._pending
        return (
            pending is not None
            and voice.source == PROMPT_ANSWER_SOURCE
            and now < pending.expires_s
            and pending.clarification.answer_voice == voice.command
        )

    def _resolve(self, answer: VoiceInput, now: float) -> Decision:
        """Fuse an answer with the inputs of the question it answers (no new window)."""
        assert self._pending is not None
        c = self._pending.clarification
        self._pending = None
        self.stats["answers_fused"] += 1
        window = self._single_window(c.context_gestures, c.context_voices + (answer,), now)
        return self._emit(self._classify(window))

    def _call(self, callback: Callable[[Any], None] | None, value: Any) -> None:
        if callback is None:
            return
        try:
            callback(value)
        except Exception:  # a consumer's bug must not stop the fusion
            self.stats["callback_errors"] += 1
            log.exception("fusion callback %r failed", callback)

