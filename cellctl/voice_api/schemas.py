"""Request bodies of the REST API (strict pydantic models: wrong types and unknown fields are 422)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from cellctl.messages import GestureId

_KEY = Field(default=None, min_length=1, max_length=128, description="repeat a request safely: same key + same body "
             "returns the stored result; same key + another body is refused")  # fmt: skip


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class ConversationIn(_Strict):
    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra={"examples": [{"channel": "hmi"}, {}]})
    channel: str = Field(default="rest", min_length=1, max_length=32, pattern=r"^[a-z0-9_.-]+$")


class MessageIn(_Strict):
    """An operator turn: free ``text`` or a structured ``intent`` with ``slots`` (exactly one)."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={
            "examples": [
                {"text": "put the block on the left"},
                {"text": "yes, I moved", "in_reply_to": "p-3f2a9c1b0d4e", "idempotency_key": "hmi-42"},
                {"intent": "WaitTimeIntent", "slots": {"duration": "PT30S"}},
                {"intent": "AMAZON.YesIntent"},
            ]
        },
    )
    text: str | None = Field(default=None, min_length=1, max_length=500)
    intent: str | None = Field(default=None, min_length=1, max_length=64)
    slots: dict[str, str] = Field(default_factory=dict, max_length=8)
    in_reply_to: str | None = Field(default=None, min_length=1, max_length=64, description="the prompt answered")
    idempotency_key: str | None = _KEY

    @model_validator(mode="after")
    def _one_of(self) -> MessageIn:
        if (self.text is None) == (self.intent is None):
            raise ValueError("give exactly one of 'text' or 'intent'")
        if self.slots and self.intent is None:
            raise ValueError("'slots' go with 'intent'")
        if any(len(v) > 200 or len(k) > 64 for k, v in self.slots.items()):
            raise ValueError("slot names are at most 64 and values at most 200 characters")
        return self


class CommandIn(_Strict):
    model_config = ConfigDict(
        extra="forbid", strict=True,
        json_schema_extra={"examples": [{"text": "wait thirty seconds"}, {"text": "stop"}]},
    )  # fmt: skip
    text: str = Field(min_length=1, max_length=500)
    idempotency_key: str | None = _KEY


class ReasonIn(_Strict):
    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra={"examples": [{"reason": "HMI button"}]})
    reason: str = Field(default="", max_length=200)


class AnswerIn(_Strict):
    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={
            "examples": [
                {"answer": "yes", "source": "ui", "idempotency_key": "hmi-7"},
                {"answer": "left", "source": "voice", "utterance": "on the left please"},
            ]
        },
    )
    answer: str = Field(min_length=1, max_length=64)
    source: Literal["voice", "ui", "api"] = "api"
    utterance: str | None = Field(default=None, max_length=500)
    idempotency_key: str | None = _KEY


class PromptIn(_Strict):
    """A robot prompt (controller scope); the same fields as the task layer's prompt dict."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={
            "examples": [
                {"dialog": "MoveAway", "correlation_id": "trajectory:17", "trajectory_id": 17},
                {"text": "I can't reach the part, shall I re-plan?", "kind": "confirm",
                 "answers": {"yes": "REPLAN_TRAJECTORY", "no": "WAIT_FOR_COMMAND"}, "expires_s": 30},
                {"text": "Where shall I put the block?", "kind": "elicit", "expected": ["left", "right", "box"]},
                {"text": "Experiment finished, thank you.", "kind": "inform"},
            ]
        },
    )  # fmt: skip
    text: str | None = Field(default=None, min_length=1, max_length=500)
    kind: Literal["confirm", "elicit", "inform"] | None = None
    dialog: str | None = Field(default=None, max_length=64)
    expires_s: float | None = Field(default=None, ge=1.0, le=600.0)
    expected: list[str] | None = Field(default=None, min_length=1, max_length=32)
    answers: dict[str, str | None] | None = Field(default=None, max_length=32)
    reprompt: str | None = Field(default=None, max_length=500)
    ssml: str | None = Field(default=None, max_length=2000)
    correlation_id: str | None = Field(default=None, max_length=128)
    trajectory_id: int | None = None
    conversation_id: str | None = Field(default=None, max_length=64)


class GestureIn(_Strict):
    model_config = ConfigDict(
        extra="forbid", strict=True,
        json_schema_extra={"examples": [{"gesture": "POINT_AT", "confidence": 0.9, "area": "left"},
                                        {"gesture": "STOP"}]},
    )  # fmt: skip
    gesture: Literal[tuple(GestureId.__members__)]  # type: ignore[valid-type]
    confidence: float = Field(default=1.0, ge=0.0, le=1.0)
    area: str | None = Field(default=None, max_length=32)
    pointing_uncertainty_rad: float | None = Field(default=None, ge=0.0, le=3.2)
