"""Robot-initiated prompts: their templates, their request schema and their life.

A prompt is created by the predictor (a :class:`~cellctl.messages.PredictorWarning`), by the task
layer (a prompt-request dict from ``CellLink.poll_robot_events()``) or by a controller client
(``POST /v1/prompts``). Its life: ``queued`` (another question is open in the same scope) →
``created`` → ``delivered`` (spoken in an Alexa session, sent on an SSE stream, returned by a poll,
or accepted by the notifier) → ``answered`` | ``expired`` | ``cancelled``.

Robot-event dict schema (task layer → voice API), validated by :func:`parse_robot_event`::

    {"type": "prompt",                      # a question or an announcement
     "text": "I can't reach the part, shall I re-plan?",   # 1..500 chars; optional if "dialog" is given
     "kind": "confirm" | "elicit" | "inform",  # default: the dialog's, else "confirm"
     "dialog": "Replan",                     # optional template name, see DIALOGS
     "expires_s": 20.0,                      # optional, 1..600 s (default voice.prompt_expiry_s)
     "expected": ["yes", "no"],              # optional accepted answers (lower case)
     "answers": {"yes": "REPLAN_TRAJECTORY", "no": "WAIT_FOR_COMMAND"},  # answer -> VoiceId name or null
     "reprompt": "Shall I find another way?",  # optional
     "ssml": "<speak>...</speak>",           # optional
     "correlation_id": "trajectory:17",      # optional; at most one open prompt per correlation id
     "trajectory_id": 17,                    # optional int
     "conversation_id": "c-..."}             # optional; default: the whole cell
    {"type": "cancel", "correlation_id": "trajectory:17"}   # or {"type": "cancel", "prompt_id": "p-..."}
    {"type": "say", "text": "Experiment finished."}         # shorthand for an "inform" prompt

For ``elicit`` prompts the answer is an area; ``answers`` may hold the single key ``"*"`` whose
voice command is sent with ``area`` = the answer (default PUT_OBJECT_IN_GIVEN_AREA).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from cellctl.messages import PredictorWarning, VoiceId

MAX_TEXT_CHARS = 500
MAX_EXPIRES_S = 600.0
KINDS = ("confirm", "elicit", "inform")
YES_NO = ("yes", "no")


class PromptState(StrEnum):
    QUEUED = "queued"
    CREATED = "created"
    DELIVERED = "delivered"
    ANSWERED = "answered"
    EXPIRED = "expired"
    CANCELLED = "cancelled"


OPEN_STATES = frozenset({PromptState.QUEUED, PromptState.CREATED, PromptState.DELIVERED})


@dataclass(frozen=True)
class DialogTemplate:
    text: str
    reprompt: str
    kind: str = "confirm"
    answers: dict[str, VoiceId | None] = field(default_factory=dict)


#: The paper's robot-initiated dialogues (reference/alexa.md §3.3, §5.3) as templates.
DIALOGS: dict[str, DialogTemplate] = {
    "MoveAway": DialogTemplate(
        "I need to pass, can you move?", "Can you step back a little?",
        answers={"yes": VoiceId.USER_MOVED, "no": VoiceId.USER_CANT_MOVE},
    ),
    "RobotStoppedScaling": DialogTemplate(
        "I'm getting too close to you, can you move?", "Can you step back a little?",
        answers={"yes": VoiceId.USER_MOVED, "no": VoiceId.USER_CANT_MOVE},
    ),
    "ObstacleDetected": DialogTemplate(
        "There is something in my way. Can you move it?", "Can you move the obstacle?",
        answers={"yes": VoiceId.MOVED_OBJECT, "no": VoiceId.USER_CANT_MOVE},
    ),
    "Replan": DialogTemplate(
        "I can't reach the part, shall I re-plan?", "Shall I find another way?",
        answers={"yes": VoiceId.REPLAN_TRAJECTORY, "no": VoiceId.WAIT_FOR_COMMAND},
    ),
    "MoveToUser": DialogTemplate(
        "Shall I bring the part to you now?", "Can I come to you?",
        answers={"yes": VoiceId.CAN_GO, "no": VoiceId.WAIT_FOR_COMMAND},
    ),
    "WhereToPut": DialogTemplate(
        "Where shall I put the part?", "Say left, right, front, back, box or center.",
        kind="elicit", answers={"*": VoiceId.PUT_OBJECT_IN_GIVEN_AREA},
    ),
    "Inform": DialogTemplate("", "", kind="inform"),
}  # fmt: skip


class PromptRequestError(ValueError):
    """A prompt request (robot event or REST body) is malformed; the message says what is wrong."""


@dataclass(frozen=True)
class PromptSpec:
    """A validated request for a new prompt."""

    text: str
    kind: str
    dialog: str
    expected: tuple[str, ...]
    answers: dict[str, VoiceId | None]
    expires_s: float
    reprompt: str = ""
    ssml: str = ""
    correlation_id: str | None = None
    trajectory_id: int | None = None
    conversation_id: str | None = None
    source: str = "task"


@dataclass(frozen=True)
class CancelSpec:
    """A request to cancel an open prompt (its condition has cleared)."""

    prompt_id: str | None = None
    correlation_id: str | None = None


# ------------------------------------------------------------------------------- parsing
def parse_robot_event(
    event: Any, *, default_expires_s: float, areas: tuple[str, ...], source: str = "task"
) -> PromptSpec | CancelSpec:
    """A :class:`PredictorWarning` or a robot-event dict -> a prompt or cancel request."""
    if isinstance(event, PredictorWarning):
        return prompt_from_warning(event, default_expires_s)
    if not isinstance(event, dict):
        raise PromptRequestError(f"robot event must be a dict or a PredictorWarning, got {type(event).__name__}")
    kind = event.get("type")
    if kind == "cancel":
        return _parse_cancel(event)
    if kind == "say":
        body = {k: v for k, v in event.items() if k != "type"}
        body.setdefault("kind", "inform")
        body.setdefault("dialog", "Inform")
        return parse_prompt_request(body, default_expires_s=default_expires_s, areas=areas, source=source)
    if kind == "prompt":
        body = {k: v for k, v in event.items() if k != "type"}
        return parse_prompt_request(body, default_expires_s=default_expires_s, areas=areas, source=source)
    raise PromptRequestError(f"robot event 'type' must be 'prompt', 'say' or 'cancel', got {kind!r}")


def prompt_from_warning(warning: PredictorWarning, default_expires_s: float) -> PromptSpec:
    """The predictor's forecast slowdown -> "I need to pass, can you move?" (once per trajectory)."""
    template = DIALOGS["MoveAway"]
    text = warning.text.strip() if isinstance(warning.text, str) else ""
    if text and not text.endswith("?"):  # the predictor describes; the prompt must ask
        text = text.rstrip(".! ") + ". Can you move?"
    return PromptSpec(
        text=text[:MAX_TEXT_CHARS] or template.text,
        kind="confirm",
        dialog="MoveAway",
        expected=YES_NO,
        answers=dict(template.answers),
        expires_s=default_expires_s,
        reprompt=template.reprompt,
        correlation_id=f"trajectory:{warning.trajectory_id}",
        trajectory_id=int(warning.trajectory_id),
        source="predictor",
    )


_PROMPT_KEYS = frozenset(
    {"text", "kind", "dialog", "expires_s", "expected", "answers", "reprompt", "ssml", "correlation_id",
     "trajectory_id", "conversation_id"}
)  # fmt: skip


def parse_prompt_request(
    body: dict[str, Any], *, default_expires_s: float, areas: tuple[str, ...], source: str
) -> PromptSpec:
    """Validate the prompt fields of a robot event or of ``POST /v1/prompts``."""
    unknown = sorted(set(body) - _PROMPT_KEYS)
    if unknown:
        raise PromptRequestError(f"unknown field {unknown[0]!r} (known: {', '.join(sorted(_PROMPT_KEYS))})")
    dialog = _opt_str(body, "dialog") or ""
    if dialog and dialog not in DIALOGS:
        raise PromptRequestError(f"unknown dialog {dialog!r} (known: {', '.join(DIALOGS)})")
    template = DIALOGS.get(dialog)
    kind = _opt_str(body, "kind") or (template.kind if template else "confirm")
    if kind not in KINDS:
        raise PromptRequestError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    text = (_opt_str(body, "text") or (template.text if template else "")).strip()
    if not text:
        raise PromptRequestError("text is required (1..500 characters) unless a dialog with a text is given")
    if len(text) > MAX_TEXT_CHARS:
        raise PromptRequestError(f"text is {len(text)} characters long, at most {MAX_TEXT_CHARS} are allowed")
    answers = _parse_answers(body.get("answers"), template, kind)
    expected = _parse_expected(body.get("expected"), kind, answers, areas)
    return PromptSpec(
        text=text,
        kind=kind,
        dialog=dialog or ("Inform" if kind == "inform" else "Custom"),
        expected=expected,
        answers=answers,
        expires_s=_parse_expires(body.get("expires_s", default_expires_s)),
        reprompt=(_opt_str(body, "reprompt") or (template.reprompt if template else "") or text)[:MAX_TEXT_CHARS],
        ssml=(_opt_str(body, "ssml") or "")[: 4 * MAX_TEXT_CHARS],
        correlation_id=_opt_str(body, "correlation_id"),
        trajectory_id=_opt_int(body, "trajectory_id"),
        conversation_id=_opt_str(body, "conversation_id"),
        source=source,
    )


def _parse_cancel(event: dict[str, Any]) -> CancelSpec:
    prompt_id, correlation_id = _opt_str(event, "prompt_id"), _opt_str(event, "correlation_id")
    if not prompt_id and not correlation_id:
        raise PromptRequestError("a cancel event needs 'prompt_id' or 'correlation_id'")
    return CancelSpec(prompt_id=prompt_id, correlation_id=correlation_id)


def _parse_answers(raw: Any, template: DialogTemplate | None, kind: str) -> dict[str, VoiceId | None]:
    if raw is None:
        if template and template.answers:
            return dict(template.answers)
        return {"*": VoiceId.PUT_OBJECT_IN_GIVEN_AREA} if kind == "elicit" else {}
    if not isinstance(raw, dict):
        raise PromptRequestError(f"answers must be an object of answer -> VoiceId name, got {type(raw).__name__}")
    answers: dict[str, VoiceId | None] = {}
    for key, name in raw.items():
        if not isinstance(key, str) or not key.strip():
            raise PromptRequestError("answers keys must be non-empty strings")
        if name is None:
            answers[key.strip().lower()] = None
            continue
        if not isinstance(name, str) or name not in VoiceId.__members__:
            known = ", ".join(VoiceId.__members__)
            raise PromptRequestError(f"answers[{key!r}] must be a VoiceId name or null, got {name!r} (known: {known})")
        answers[key.strip().lower()] = VoiceId[name]
    return answers


def _parse_expected(raw: Any, kind: str, answers: dict[str, VoiceId | None], areas: tuple[str, ...]) -> tuple[str, ...]:
    if kind == "inform":
        if raw not in (None, []):
            raise PromptRequestError("an inform prompt expects no answer; leave 'expected' out")
        return ()
    if raw is None:
        if kind == "confirm":
            keys = tuple(k for k in answers if k != "*")
            return keys or YES_NO
        return tuple(areas)
    if not isinstance(raw, list) or not raw or not all(isinstance(x, str) and x.strip() for x in raw):
        raise PromptRequestError("expected must be a non-empty list of non-empty strings")
    if len(raw) > 32:
        raise PromptRequestError(f"expected has {len(raw)} entries, at most 32 are allowed")
    return tuple(dict.fromkeys(x.strip().lower() for x in raw))


def _parse_expires(raw: Any) -> float:
    if isinstance(raw, bool) or not isinstance(raw, (int, float)) or not math.isfinite(raw):
        raise PromptRequestError(f"expires_s must be a number of seconds, got {raw!r}")
    if not 1.0 <= raw <= MAX_EXPIRES_S:
        raise PromptRequestError(f"expires_s must be within 1..{MAX_EXPIRES_S:g} s, got {raw}")
    return float(raw)


def _opt_str(body: dict[str, Any], key: str) -> str | None:
    value = body.get(key)
    if value is None:
        return None
    if not isinstance(value, str):
        raise PromptRequestError(f"{key} must be a string, got {type(value).__name__}")
    if len(value) > 4 * MAX_TEXT_CHARS:
        raise PromptRequestError(f"{key} is too long ({len(value)} characters)")
    return value


def _opt_int(body: dict[str, Any], key: str) -> int | None:
    value = body.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int):
        raise PromptRequestError(f"{key} must be an integer, got {value!r}")
    return value


# ------------------------------------------------------------------------------- the prompt
@dataclass
class Prompt:
    """A prompt and its life (mutable; owned by the dialogue manager, read under its lock)."""

    id: str
    spec: PromptSpec
    created_at: float
    expires_at: float
    state: PromptState = PromptState.CREATED
    delivered_via: list[str] = field(default_factory=list)
    delivered_at: float | None = None
    answer: str | None = None
    answered_by: str | None = None
    answered_via: str | None = None
    answered_at: float | None = None
    ended_at: float | None = None
    end_reason: str = ""

    @property
    def is_open(self) -> bool:
        return self.state in OPEN_STATES

    @property
    def answerable(self) -> bool:
        return self.spec.kind != "inform" and self.state in (PromptState.CREATED, PromptState.DELIVERED)

    def to_dict(self) -> dict[str, Any]:
        spec = self.spec
        return {
            "id": self.id,
            "conversation_id": spec.conversation_id,
            "kind": spec.kind,
            "dialog": spec.dialog,
            "text": spec.text,
            "ssml": spec.ssml or None,
            "reprompt": spec.reprompt,
            "expected": list(spec.expected),
            "answers": {k: (v.name if v is not None else None) for k, v in spec.answers.items()},
            "correlation_id": spec.correlation_id,
            "trajectory_id": spec.trajectory_id,
            "source": spec.source,
            "state": self.state.value,
            "created_at": self.created_at,
            "expires_at": self.expires_at,
            "delivered_via": list(self.delivered_via),
            "delivered_at": self.delivered_at,
            "answer": self.answer,
            "answered_by": self.answered_by,
            "answered_via": self.answered_via,
            "answered_at": self.answered_at,
            "ended_at": self.ended_at,
            "end_reason": self.end_reason or None,
        }

    def accepts(self, answer: str) -> bool:
        """Whether ``answer`` (lower case) is a valid answer."""
        if self.spec.kind == "inform":
            return False
        return answer in self.spec.expected if self.spec.expected else bool(answer)

    def voice_for(self, answer: str) -> VoiceId | None:
        """The voice command an accepted answer becomes (``None``: no voice input)."""
        answers = self.spec.answers
        if answer in answers:
            return answers[answer]
        return answers.get("*")

    def answer_for_voice(self, voice: VoiceId) -> str | None:
        """The answer a spoken command gives ("I moved" answers "can you move?" with "yes")."""
        for key, value in self.spec.answers.items():
            if value == voice and key != "*" and self.accepts(key):
                return key
        return None
