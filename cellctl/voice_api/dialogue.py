"""The dialogue manager: conversations, robot-initiated prompts, the event log, and turns.

Every channel (the Alexa webhook, REST messages, prompt answers) goes through one
:class:`DialogueManager`, so the same transition is reached by every route. It is the only
writer of voice inputs and loop commands in the web process:

- stop and pause go to ``CellLink.send_loop_command`` at once, before anything else is done;
- a voice command becomes a :class:`~cellctl.messages.VoiceInput` for fusion;
- an answer becomes a voice input (with ``prompt_id``) and an ``answer`` loop command;
- anything that relaxes safety (USER_MOVED, MOVED_OBJECT, CAN_GO) only sends ``recheck`` or
  ``resume``: the loop re-checks separation before it speeds up (DESIGN.md §5).

Thread-safe (one re-entrant lock); nothing here blocks.
"""

from __future__ import annotations

import collections
import json
import logging
import secrets
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from cellctl.cell_link import CellLink
from cellctl.messages import LoopCommand, VoiceId, VoiceInput
from cellctl.voice_api.audit_log import AuditLog
from cellctl.voice_api.intents import RELAXING_LOOP_KIND, Interpretation, normalize_area
from cellctl.voice_api.prompts import CancelSpec, Prompt, PromptSpec, PromptState

log = logging.getLogger(__name__)

MAX_OPEN_PROMPTS = 64
PROMPT_HISTORY = 500
EVENT_HISTORY = 10_000


class DialogueError(Exception):
    """Base of the errors a client can cause; ``status`` is the HTTP status it maps to."""

    status = 400

    def __init__(self, message: str, **info: Any) -> None:
        super().__init__(message)
        self.message = message
        self.info = info


class UnknownIdError(DialogueError):
    status = 404


class ConflictError(DialogueError):
    status = 409


class InvalidAnswerError(DialogueError):
    status = 422


class CapacityError(DialogueError):
    status = 429


class CellUnavailableError(DialogueError):
    """The link to the loop or fusion refused a message (channel closed or full of rejects)."""

    status = 503


@dataclass(frozen=True)
class Actor:
    """Who asked for a change and how: for the audit log and the loop command's ``source``."""

    identity: str  # "tok-1a2b3c4d" (a bearer token), "amzn-9f8e7d6c" (an Alexa user), "predictor", "task"
    via: str  # "rest", "alexa", "robot"
    remote: str | None = None
    request: str | None = None  # "POST /v1/prompts/p-1/answer"

    @property
    def source(self) -> str:
        return f"{self.via}:{self.identity}"


@dataclass(frozen=True)
class Event:
    seq: int
    type: str
    at: float
    conversation_id: str | None
    data: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {"seq": self.seq, "type": self.type, "at": self.at, "conversation_id": self.conversation_id,
                "data": self.data}  # fmt: skip


@dataclass
class Conversation:
    id: str
    channel: str
    owner: str
    created_at: float
    last_active_at: float
    external_id: str | None = None
    closed_at: float | None = None
    close_reason: str = ""
    turns: int = 0
    slots: dict[str, Any] = field(default_factory=dict)
    pending_prompt_id: str | None = None
    spoken: set[str] = field(default_factory=set)

    @property
    def is_open(self) -> bool:
        return self.closed_at is None


@dataclass
class TurnResult:
    """The robot's side of one turn."""

    messages: list[str] = field(default_factory=list)
    reprompt: str | None = None
    voice_inputs: list[VoiceInput] = field(default_factory=list)
    loop_commands: list[LoopCommand] = field(default_factory=list)
    answered: dict[str, Any] | None = None
    prompt: dict[str, Any] | None = None
    end_session: bool = False
    understood: bool = True
    problem: str | None = None

    @property
    def speech(self) -> str:
        return " ".join(m for m in self.messages if m)


_ACK: dict[VoiceId, str] = {
    VoiceId.EXPERIMENT_START: "Starting the experiment.",
    VoiceId.MOVED_OBJECT: "Thanks. I'll check that the way is clear before I move on.",
    VoiceId.PUT_OBJECT_IN_AREA: "Where shall I put it? Say an area or point at it.",
    VoiceId.PUT_OBJECT_IN_AREA_GESTURE: "OK, point at where you want it.",
    VoiceId.USER_MOVED: "Thanks. I'll check the distance before I speed up.",
    VoiceId.USER_CANT_MOVE: "OK, I'll keep my distance.",
    VoiceId.REPLAN_TRAJECTORY: "OK, I'll look for another way.",
    VoiceId.WAIT_FOR_COMMAND: "OK, I'll wait for your command.",
    VoiceId.CAN_GO: "OK, I'll continue once the space is clear.",
}
_REPLIES = {
    "launch": "Robot cell ready. What should I do?",
    "help": "You can say: put it on the left, I moved, wait thirty seconds, re-plan, pause, or stop the robot.",
    "fallback": "Sorry, I didn't understand that. Say help to hear what you can say.",
    "end": "Goodbye.",
}


class DialogueManager:
    def __init__(
        self,
        link: CellLink,
        audit: AuditLog,
        *,
        clock: Callable[[], float],
        monotonic: Callable[[], float],
        areas: tuple[str, ...],
        conversation_idle_s: float = 600.0,
        max_conversations: int = 64,
    ) -> None:
        self._link = link
        self._audit = audit
        self._clock = clock
        self._monotonic = monotonic
        self.areas = areas
        self._idle_s = conversation_idle_s
        self._max_conversations = max_conversations
        self._lock = threading.RLock()
        self._conversations: dict[str, Conversation] = {}
        self._by_external: dict[str, str] = {}
        self._prompts: dict[str, Prompt] = {}
        self._events: collections.deque[Event] = collections.deque(maxlen=EVENT_HISTORY)
        self._seq = 0
        self.on_event: Callable[[Event], None] | None = None  # wakes SSE streams, feeds the notifier
        self.counters: collections.Counter[str] = collections.Counter()

    # --------------------------------------------------------------------- conversations
    def create_conversation(self, actor: Actor, channel: str, external_id: str | None = None) -> Conversation:
        with self._lock:
            now = self._clock()
            self._evict_if_full(now)
            conv = Conversation(
                id=f"c-{secrets.token_hex(6)}", channel=channel, owner=actor.identity, created_at=now,
                last_active_at=now, external_id=external_id,
            )  # fmt: skip
            self._conversations[conv.id] = conv
            if external_id:
                self._by_external[external_id] = conv.id
            self._emit("conversation.created", conv.id, {"channel": channel, "owner": actor.identity})
            self._record("conversation.create", actor, conversation_id=conv.id, channel=channel)
            return conv

    def conversation_for(self, external_id: str, actor: Actor, channel: str) -> Conversation:
        """The open conversation of an external session (an Alexa session or device), created on first use."""
        with self._lock:
            cid = self._by_external.get(external_id)
            conv = self._conversations.get(cid) if cid else None
            if conv is not None and conv.is_open:
                return conv
            return self.create_conversation(actor, channel, external_id)

    def get_conversation(self, conversation_id: str) -> Conversation:
        with self._lock:
            conv = self._conversations.get(conversation_id)
            if conv is None:
                raise UnknownIdError(f"unknown conversation {conversation_id!r}")
            return conv

    def open_conversation(self, conversation_id: str) -> Conversation:
        conv = self.get_conversation(conversation_id)
        if not conv.is_open:
            raise ConflictError(f"conversation {conversation_id} is closed ({conv.close_reason})")
        return conv

    def close_conversation(self, conversation_id: str, reason: str, actor: Actor) -> Conversation:
        with self._lock:
            conv = self.get_conversation(conversation_id)
            if conv.is_open:
                self._close(conv, reason, actor)
            return conv

    def list_conversations(self) -> list[Conversation]:
        with self._lock:
            return list(self._conversations.values())

    def conversation_state(self, conv: Conversation) -> dict[str, Any]:
        with self._lock:
            question = self._active_question(conv.id) if conv.is_open else None
            pending = self._prompts.get(conv.pending_prompt_id or "")
            if pending is None or not pending.is_open:
                pending = question
            return {
                "id": conv.id,
                "channel": conv.channel,
                "owner": conv.owner,
                "state": "open" if conv.is_open else "closed",
                "close_reason": conv.close_reason or None,
                "created_at": conv.created_at,
                "last_active_at": conv.last_active_at,
                "turns": conv.turns,
                "slots": dict(conv.slots),
                "pending_prompt": pending.to_dict() if pending is not None else None,
                "last_seq": self._seq,
            }

    def _close(self, conv: Conversation, reason: str, actor: Actor) -> None:
        conv.closed_at = self._clock()
        conv.close_reason = reason
        if conv.external_id and self._by_external.get(conv.external_id) == conv.id:
            del self._by_external[conv.external_id]
        for prompt in list(self._prompts.values()):
            if prompt.is_open and prompt.spec.conversation_id == conv.id:
                self._end(prompt, PromptState.CANCELLED, f"conversation closed: {reason}")
        self._emit("conversation.closed", conv.id, {"reason": reason})
        self._record("conversation.close", actor, conversation_id=conv.id, reason=reason)

    def _evict_if_full(self, now: float) -> None:
        closed = sorted((c for c in self._conversations.values() if not c.is_open), key=lambda c: c.closed_at or 0.0)
        for conv in closed[: max(0, len(self._conversations) - 4 * self._max_conversations)]:
            del self._conversations[conv.id]
        open_convs = [c for c in self._conversations.values() if c.is_open]
        if len(open_convs) >= self._max_conversations:
            oldest = min(open_convs, key=lambda c: c.last_active_at)
            self._close(oldest, "evicted: too many open conversations", Actor("dialogue", "internal"))

    # --------------------------------------------------------------------- prompts
    def create_prompt(self, spec: PromptSpec, actor: Actor) -> tuple[Prompt, bool]:
        """A new prompt, or the open one with the same correlation id (``created`` is then False)."""
        with self._lock:
            if spec.correlation_id:
                for prompt in self._prompts.values():
                    if prompt.is_open and prompt.spec.correlation_id == spec.correlation_id:
                        return prompt, False
            if spec.conversation_id is not None:
                self.open_conversation(spec.conversation_id)
            if sum(p.is_open for p in self._prompts.values()) >= MAX_OPEN_PROMPTS:
                raise CapacityError(f"{MAX_OPEN_PROMPTS} prompts are open already; answer or cancel some first")
            now = self._clock()
            prompt = Prompt(id=f"p-{secrets.token_hex(6)}", spec=spec, created_at=now, expires_at=now + spec.expires_s)
            busy = spec.kind != "inform" and self._question_in_scope(spec.conversation_id) is not None
            prompt.state = PromptState.QUEUED if busy else PromptState.CREATED
            self._prompts[prompt.id] = prompt
            self._purge_prompts()
            self._emit(f"prompt.{prompt.state.value}", spec.conversation_id, {"prompt": prompt.to_dict()})
            self._record("prompt.create", actor, prompt_id=prompt.id, kind=spec.kind, dialog=spec.dialog,
                         text=spec.text, correlation_id=spec.correlation_id, state=prompt.state.value)  # fmt: skip
            return prompt, True

    def get_prompt(self, prompt_id: str) -> Prompt:
        with self._lock:
            prompt = self._prompts.get(prompt_id)
            if prompt is None:
                raise UnknownIdError(f"unknown prompt {prompt_id!r}")
            self._expire_if_due(prompt, self._clock())
            return prompt

    def list_prompts(self, state: str | None = None) -> list[Prompt]:
        with self._lock:
            self.sweep()
            prompts = list(self._prompts.values())
            if state == "open":
                return [p for p in prompts if p.is_open]
            if state:
                return [p for p in prompts if p.state.value == state]
            return prompts

    def cancel(self, request: CancelSpec, actor: Actor, reason: str = "condition cleared") -> list[Prompt]:
        """Cancel by prompt id (unknown → 404, not open → 409) or every open prompt of a correlation id."""
        with self._lock:
            if request.prompt_id:
                prompt = self.get_prompt(request.prompt_id)
                if not prompt.is_open:
                    raise ConflictError(f"prompt {prompt.id} is {prompt.state.value}", prompt=prompt.to_dict())
                targets = [prompt]
            else:
                wanted = request.correlation_id
                targets = [p for p in self._prompts.values() if p.is_open and p.spec.correlation_id == wanted]
            for prompt in targets:
                self._end(prompt, PromptState.CANCELLED, reason)
                self._record("prompt.cancel", actor, prompt_id=prompt.id, reason=reason)
            return targets

    def mark_delivered(self, prompt_id: str, via: str) -> None:
        with self._lock:
            prompt = self._prompts.get(prompt_id)
            if prompt is None or not prompt.is_open or prompt.state == PromptState.QUEUED:
                return
            if via not in prompt.delivered_via:
                prompt.delivered_via.append(via)
            if prompt.state == PromptState.CREATED:
                prompt.state = PromptState.DELIVERED
                prompt.delivered_at = self._clock()
                self._emit("prompt.delivered", prompt.spec.conversation_id, {"prompt": prompt.to_dict(), "via": via})

    def answer_prompt(self, prompt_id: str, answer: str, actor: Actor, utterance: str = "") -> TurnResult:
        """The single-use transition to ``answered``; a second answer is a :class:`ConflictError`."""
        with self._lock:
            prompt = self.get_prompt(prompt_id)
            self._check_answerable(prompt)
            value = answer.strip().lower()
            if not prompt.accepts(value):
                raise InvalidAnswerError(
                    f"{answer!r} is not an answer to prompt {prompt.id} (expected: {', '.join(prompt.spec.expected)})",
                    expected=list(prompt.spec.expected),
                )
            result = TurnResult()
            self._answer(prompt, value, actor, utterance, result)
            return result

    def _check_answerable(self, prompt: Prompt) -> None:
        if prompt.answerable:
            return
        if prompt.state == PromptState.QUEUED:
            raise ConflictError(f"prompt {prompt.id} has not been asked yet (queued)", prompt=prompt.to_dict())
        if prompt.spec.kind == "inform":
            raise ConflictError(f"prompt {prompt.id} is an announcement and takes no answer", prompt=prompt.to_dict())
        raise ConflictError(f"prompt {prompt.id} is {prompt.state.value} already", prompt=prompt.to_dict())

    def _answer(self, prompt: Prompt, value: str, actor: Actor, utterance: str, result: TurnResult) -> None:
        # Send first: if the cell refuses (CellUnavailableError), the prompt stays open for a retry.
        voice = prompt.voice_for(value)
        spec = prompt.spec
        if voice is not None:
            area = value if spec.kind == "elicit" else None
            vi = VoiceInput(command=voice, stamp_s=self._monotonic(), area=area, text=utterance or value,
                            source="prompt-answer", prompt_id=prompt.id)  # fmt: skip
            self._send_voice(vi)
            result.voice_inputs.append(vi)
        detail = json.dumps({
            "prompt_id": prompt.id, "answer": value, "dialog": spec.dialog, "correlation_id": spec.correlation_id,
            "voice": voice.name if voice else None,
        })  # fmt: skip
        result.loop_commands.append(self._loop("answer", actor, detail, spec.trajectory_id))
        relax = RELAXING_LOOP_KIND.get(voice) if voice is not None else None
        if relax:
            why = f"answer {value!r} to {prompt.id}"
            result.loop_commands.append(self._loop(relax, actor, why, spec.trajectory_id))
        prompt.state = PromptState.ANSWERED
        prompt.answer, prompt.answered_by, prompt.answered_via = value, actor.identity, actor.via
        prompt.answered_at = prompt.ended_at = self._clock()
        result.answered = prompt.to_dict()
        result.messages.append(_ACK.get(voice, "OK.") if voice is not None else "OK.")
        self._emit("prompt.answered", spec.conversation_id, {"prompt": prompt.to_dict()})
        self._record("prompt.answer", actor, prompt_id=prompt.id, answer=value, utterance=utterance or None,
                     voice=voice.name if voice else None, loop=[c.kind for c in result.loop_commands])  # fmt: skip
        self._activate_next(spec.conversation_id)

    def _end(self, prompt: Prompt, state: PromptState, reason: str) -> None:
        prompt.state = state
        prompt.ended_at = self._clock()
        prompt.end_reason = reason
        self._emit(f"prompt.{state.value}", prompt.spec.conversation_id, {"prompt": prompt.to_dict()})
        self._activate_next(prompt.spec.conversation_id)

    def _activate_next(self, scope: str | None) -> None:
        if self._question_in_scope(scope) is not None:
            return
        queued = [p for p in self._prompts.values()
                  if p.state == PromptState.QUEUED and p.spec.conversation_id == scope]  # fmt: skip
        if queued:
            head = min(queued, key=lambda p: p.created_at)
            head.state = PromptState.CREATED
            self._emit("prompt.created", scope, {"prompt": head.to_dict()})

    def _question_in_scope(self, scope: str | None) -> Prompt | None:
        """The open (created/delivered) question whose scope is exactly ``scope``."""
        for prompt in self._prompts.values():
            if prompt.answerable and prompt.spec.conversation_id == scope:
                return prompt
        return None

    def _active_question(self, conversation_id: str | None) -> Prompt | None:
        """The oldest open question a conversation sees: its own or the cell-wide one."""
        candidates = [p for p in self._prompts.values()
                      if p.answerable and p.spec.conversation_id in (None, conversation_id)]  # fmt: skip
        return min(candidates, key=lambda p: p.created_at) if candidates else None

    def _expire_if_due(self, prompt: Prompt, now: float) -> None:
        if prompt.is_open and now >= prompt.expires_at:
            self._end(prompt, PromptState.EXPIRED, "no answer in time")
            self._record("prompt.expire", Actor("dialogue", "internal"), prompt_id=prompt.id)

    def expire(self, prompt_id: str, reason: str) -> None:
        with self._lock:
            prompt = self._prompts.get(prompt_id)
            if prompt is not None and prompt.is_open:
                self._end(prompt, PromptState.EXPIRED, reason)
                self._record("prompt.expire", Actor("dialogue", "internal"), prompt_id=prompt.id, reason=reason)

    def _purge_prompts(self) -> None:
        ended = [p for p in self._prompts.values() if not p.is_open]
        if len(ended) > PROMPT_HISTORY:
            ended.sort(key=lambda p: p.ended_at or 0.0)
            for prompt in ended[: len(ended) - PROMPT_HISTORY]:
                del self._prompts[prompt.id]

    def sweep(self) -> None:
        """Expire due prompts and close idle conversations (called by the poller and on reads)."""
        with self._lock:
            now = self._clock()
            for prompt in sorted(self._prompts.values(), key=lambda p: p.created_at):
                self._expire_if_due(prompt, now)
            for conv in list(self._conversations.values()):
                if conv.is_open and now - conv.last_active_at > self._idle_s:
                    self._close(conv, "idle", Actor("dialogue", "internal"))

    # --------------------------------------------------------------------- events
    def events_after(
        self, after: int, conversation_id: str | None = None, limit: int = 100, deliver_via: str | None = None
    ) -> tuple[list[Event], bool]:
        """Events with ``seq > after`` (a conversation sees its own and the cell-wide ones).

        Returns ``(events, truncated)``; ``truncated`` when events after the cursor were dropped.
        With ``deliver_via`` the open prompts among them count as delivered through that channel.
        """
        with self._lock:
            self.sweep()
            truncated = bool(self._events) and self._events[0].seq > after + 1
            newer: list[Event] = []
            for event in reversed(self._events):  # newest first: cost grows with the new events only
                if event.seq <= after:
                    break
                newer.append(event)
            newer.reverse()
            out = [e for e in newer if _visible(e.conversation_id, conversation_id)][:limit]
            if deliver_via:
                for event in out:
                    if event.type == "prompt.created":
                        self.mark_delivered(event.data["prompt"]["id"], deliver_via)
            return out, truncated

    @property
    def last_seq(self) -> int:
        return self._seq

    def open_prompts_for(self, conversation_id: str | None) -> list[Prompt]:
        with self._lock:
            prompts = self._prompts.values()
            return [p for p in prompts if p.is_open and _visible(p.spec.conversation_id, conversation_id)]

    def _emit(self, kind: str, conversation_id: str | None, data: dict[str, Any]) -> None:
        self._seq += 1
        event = Event(self._seq, kind, self._clock(), conversation_id, data)
        self._events.append(event)
        self.counters[kind] += 1
        if self.on_event is not None:
            try:
                self.on_event(event)
            except Exception:  # a broken listener must not break the dialogue
                log.exception("event listener failed on %s", kind)

    def _record(self, action: str, actor: Actor, **fields: Any) -> None:
        self._audit.record(action, identity=actor.identity, via=actor.via, remote=actor.remote,
                           request=actor.request, **fields)  # fmt: skip

    # --------------------------------------------------------------------- commands
    def loop_command(self, kind: str, actor: Actor, detail: str = "") -> LoopCommand:
        """Send a loop command at once (stop/pause from any authenticated channel) and audit it."""
        with self._lock:
            command = self._loop(kind, actor, detail, None)
            self._record("loop." + kind, actor, detail=detail or None)
            return command

    def _loop(self, kind: str, actor: Actor, detail: str, trajectory_id: int | None) -> LoopCommand:
        command = LoopCommand(kind=kind, stamp_s=self._monotonic(), source=actor.source, detail=detail,
                              trajectory_id=trajectory_id)  # fmt: skip
        try:
            self._link.send_loop_command(command)
        except Exception as exc:
            self.counters["loop_command_failed"] += 1
            log.error("the loop did not take the %s command: %s", kind, exc)
            raise CellUnavailableError(f"the control loop did not take the {kind} command: {exc}") from None
        self._emit("command.sent", None, {"kind": kind, "source": actor.source, "detail": detail})
        return command

    def _send_voice(self, voice: VoiceInput) -> None:
        try:
            self._link.send_voice_input(voice)
        except Exception as exc:
            self.counters["voice_input_failed"] += 1
            log.error("fusion did not take the voice input %s: %s", voice.command.name, exc)
            raise CellUnavailableError(f"fusion did not take the voice input: {exc}") from None

    # --------------------------------------------------------------------- turns
    def handle_turn(
        self,
        conv: Conversation,
        meaning: Interpretation,
        actor: Actor,
        *,
        in_reply_to: str | None = None,
        status: Callable[[], str] | None = None,
    ) -> TurnResult:
        """One operator turn in a conversation -> the robot's reply and the effects sent to the cell."""
        result = TurnResult()
        if meaning.loop in ("stop", "pause"):  # more cautious: at once, before anything else
            command = self.loop_command(meaning.loop, actor, meaning.text or meaning.intent)
            result.loop_commands.append(command)
            result.messages.append("Stopping the robot." if meaning.loop == "stop" else "Pausing the robot.")
        with self._lock:
            target, value = self._resolve_answer(conv, meaning, in_reply_to)  # raises before anything changes
            conv.turns += 1
            conv.last_active_at = self._clock()
            self._emit("user.message", conv.id, {"intent": meaning.intent, "text": meaning.text, "by": actor.identity})
            if target is not None and value is not None:
                self._answer(target, value, actor, meaning.text, result)
                if conv.pending_prompt_id == target.id:
                    conv.pending_prompt_id = None
            else:
                self._act(conv, meaning, actor, result, status)
            if meaning.reply == "end":
                result.end_session = True
            self._ask_pending(conv, result)
            for message in result.messages:
                self._emit("bot.message", conv.id, {"text": message})
            return result

    def _resolve_answer(
        self, conv: Conversation, meaning: Interpretation, in_reply_to: str | None
    ) -> tuple[Prompt | None, str | None]:
        """The prompt this turn answers and the answer, if any; an explicit ``in_reply_to`` must fit."""
        if in_reply_to is not None:
            target = self.get_prompt(in_reply_to)
            self._check_answerable(target)
        else:
            target = self._prompts.get(conv.pending_prompt_id or "")
            if target is None or not target.answerable:
                target = self._active_question(conv.id)
        if target is None:
            return None, None
        value = self._answer_value(target, meaning)
        if value is None and in_reply_to is not None:
            raise InvalidAnswerError(
                f"this message does not answer prompt {target.id} (expected: {', '.join(target.spec.expected)})",
                expected=list(target.spec.expected),
            )
        return target, value

    def _answer_value(self, prompt: Prompt, meaning: Interpretation) -> str | None:
        if meaning.answer is not None:
            return meaning.answer if prompt.accepts(meaning.answer) else None
        if prompt.spec.kind == "elicit":
            area = meaning.area or normalize_area(meaning.text, self.areas)
            return area if area and prompt.accepts(area) else None
        if meaning.voice is not None:
            return prompt.answer_for_voice(meaning.voice)
        return None

    def _act(
        self, conv: Conversation, meaning: Interpretation, actor: Actor, result: TurnResult,
        status: Callable[[], str] | None,
    ) -> None:  # fmt: skip
        if meaning.loop in ("stop", "pause"):
            return
        if meaning.answer is not None:
            result.messages.append("There is no question waiting for an answer.")
            return
        if meaning.problem:
            result.messages.append(f"Sorry, {meaning.problem}.")
            result.understood, result.problem = False, meaning.problem
            return
        if meaning.voice is not None:
            self._voice(conv, meaning, actor, result)
            return
        reply = meaning.reply or "fallback"
        if reply == "launch" and self._active_question(conv.id) is not None:
            return  # the robot's open question is the whole greeting
        if reply == "status":
            result.messages.append(status() if status is not None else "The cell is running.")
        else:
            result.messages.append(_REPLIES.get(reply, _REPLIES["fallback"]))
        result.understood = reply != "fallback"

    def _voice(self, conv: Conversation, meaning: Interpretation, actor: Actor, result: TurnResult) -> None:
        voice = meaning.voice
        assert voice is not None
        vi = VoiceInput(command=voice, stamp_s=self._monotonic(), area=meaning.area,
                        text=meaning.text or _describe(meaning), source=actor.via)  # fmt: skip
        self._send_voice(vi)
        result.voice_inputs.append(vi)
        relax = RELAXING_LOOP_KIND.get(voice)
        if relax:
            result.loop_commands.append(self._loop(relax, actor, f"voice {voice.name}", None))
        for key in ("area", "part", "wait_s"):
            if getattr(meaning, key) is not None:
                conv.slots[key] = getattr(meaning, key)
        conv.slots["last_command"] = voice.name
        if voice == VoiceId.PUT_OBJECT_IN_GIVEN_AREA:
            result.messages.append(f"OK, I'll put it {_area_phrase(meaning.area or '')}.")
        elif voice == VoiceId.WAIT_TIME:
            result.messages.append(f"OK, I'll wait {meaning.area}.")
        else:
            result.messages.append(_ACK.get(voice, "OK."))
        self._record("voice.input", actor, conversation_id=conv.id, voice=voice.name, area=meaning.area,
                     text=vi.text, loop=[c.kind for c in result.loop_commands])  # fmt: skip

    def _ask_pending(self, conv: Conversation, result: TurnResult) -> None:
        """Deliver announcements and the open question through this conversation's channel."""
        if result.end_session:
            return
        for prompt in list(self._prompts.values()):
            if prompt.is_open and prompt.spec.kind == "inform" and prompt.id not in conv.spoken \
                    and prompt.spec.conversation_id in (None, conv.id):  # fmt: skip
                result.messages.append(prompt.spec.text)
                conv.spoken.add(prompt.id)
                self.mark_delivered(prompt.id, conv.channel)
        question = self._active_question(conv.id)
        if question is None:
            return
        if question.id in conv.spoken:
            result.messages.append(f"I still need an answer: {question.spec.text}")
        else:
            result.messages.append(question.spec.text)
            conv.spoken.add(question.id)
        conv.pending_prompt_id = question.id
        result.reprompt = question.spec.reprompt or question.spec.text
        self.mark_delivered(question.id, conv.channel)
        result.prompt = question.to_dict()

    def pending_for(self, conv: Conversation) -> Prompt | None:
        with self._lock:
            return self._active_question(conv.id)


def _visible(scope: str | None, viewer: str | None) -> bool:
    """Whether something in ``scope`` (None = cell-wide) is seen from conversation ``viewer`` (None = all)."""
    return viewer is None or scope is None or scope == viewer


def _describe(meaning: Interpretation) -> str:
    parts = [meaning.intent] + [f"{k}={getattr(meaning, k)}" for k in ("area", "part") if getattr(meaning, k)]
    return " ".join(parts)


def _area_phrase(area: str) -> str:
    return {"box": "in the box", "front": "in front", "back": "at the back"}.get(area, f"on the {area}")
