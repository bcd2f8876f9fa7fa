"""The Alexa request envelope (tolerant parsing) and response builders (reference/alexa.md §1–3).

Parsing checks only what the webhook relies on — ``version`` "1.0", ``request.type``,
``request.requestId`` and an ISO-8601 ``request.timestamp`` — and tolerates everything real
requests omit: no ``session`` (AudioPlayer events, virtual-alexa's API invocations), no
``context``, null user ids, missing attributes. Id formats are never validated.
"""

from __future__ import annotations

import datetime
from dataclasses import dataclass, field
from typing import Any

from cellctl.voice_api.intents import Intent

MAX_SPEECH_CHARS = 8000

#: Request types a custom skill handles, and prefixes of the event families it acknowledges.
HANDLED_TYPES = frozenset(
    {"LaunchRequest", "IntentRequest", "SessionEndedRequest", "CanFulfillIntentRequest", "Dialog.API.Invoked",
     "System.ExceptionEncountered", "SessionResumedRequest"}
)  # fmt: skip
ACKNOWLEDGED_PREFIXES = ("Display.", "AudioPlayer.", "PlaybackController.", "Dialog.", "Connections.")


class EnvelopeError(ValueError):
    """The body is not a usable Alexa request; the message says which field is wrong."""


@dataclass(frozen=True)
class AlexaRequest:
    request_type: str
    request_id: str
    timestamp_s: float
    locale: str | None
    application_id: str | None
    session_id: str | None
    session_new: bool
    session_attributes: dict[str, Any]
    user_id: str | None
    device_id: str | None
    intent: Intent | None = None
    confirmation: str | None = None  # intent.confirmationStatus
    dialog_state: str | None = None
    api_name: str | None = None
    reason: str | None = None
    error: dict[str, Any] | None = None
    raw_slot_names: tuple[str, ...] = field(default=())

    @property
    def correlation_key(self) -> str:
        """What ties turns together: the session, else the device, else the user, else the skill."""
        if self.session_id:
            return f"session:{self.session_id}"
        if self.device_id:
            return f"device:{self.device_id}"
        if self.user_id:
            return f"user:{self.user_id}"
        return "alexa"


def parse_timestamp(value: Any) -> float:
    """ISO 8601 (``Z`` or an offset; naive = UTC) or integer epoch milliseconds -> Unix seconds."""
    if isinstance(value, bool):
        raise EnvelopeError(f"request.timestamp is not a time: {value!r}")
    if isinstance(value, int):
        return value / 1000.0
    if not isinstance(value, str):
        raise EnvelopeError(f"request.timestamp is not a time: {value!r}")
    try:
        stamp = datetime.datetime.fromisoformat(value.strip())
    except ValueError:
        raise EnvelopeError(f"request.timestamp is not an ISO-8601 time: {value[:64]!r}") from None
    if stamp.tzinfo is None:
        stamp = stamp.replace(tzinfo=datetime.UTC)
    return stamp.timestamp()


def parse_request(doc: Any) -> AlexaRequest:
    if not isinstance(doc, dict):
        raise EnvelopeError(f"the body must be a JSON object, got {type(doc).__name__}")
    if doc.get("version") != "1.0":
        raise EnvelopeError(f'version must be "1.0", got {doc.get("version")!r}')
    request = doc.get("request")
    if not isinstance(request, dict):
        raise EnvelopeError("request must be an object")
    request_type = request.get("type")
    if not isinstance(request_type, str) or not request_type:
        raise EnvelopeError("request.type must be a non-empty string")
    request_id = request.get("requestId")
    if not isinstance(request_id, str) or not request_id:
        raise EnvelopeError("request.requestId must be a non-empty string")
    if "timestamp" not in request:
        raise EnvelopeError("request.timestamp is missing")
    timestamp_s = parse_timestamp(request["timestamp"])
    session = _obj(doc.get("session"))
    system = _obj(_obj(doc.get("context")).get("System"))
    attributes = session.get("attributes")
    intent_obj = _obj(request.get("intent"))
    intent, slot_names = _intent(intent_obj) if intent_obj else (None, ())
    api = _obj(request.get("apiRequest"))
    if request_type == "Dialog.API.Invoked":
        if not isinstance(api.get("name"), str) or not api.get("name"):
            raise EnvelopeError("request.apiRequest.name must be a non-empty string")
        intent, slot_names = _api_intent(api)
    locale = request.get("locale")
    reason = request.get("reason")
    error = request.get("error")
    return AlexaRequest(
        request_type=request_type,
        request_id=request_id,
        timestamp_s=timestamp_s,
        locale=locale if isinstance(locale, str) else None,
        application_id=_str(_obj(system.get("application")).get("applicationId"))
        or _str(_obj(session.get("application")).get("applicationId")),
        session_id=_str(session.get("sessionId")),
        session_new=session.get("new") is True,
        session_attributes=attributes if isinstance(attributes, dict) else {},
        user_id=_str(_obj(system.get("user")).get("userId")) or _str(_obj(session.get("user")).get("userId")),
        device_id=_str(_obj(system.get("device")).get("deviceId")),
        intent=intent,
        confirmation=_str(intent_obj.get("confirmationStatus")),
        dialog_state=_str(request.get("dialogState")),
        api_name=_str(api.get("name")),
        reason=reason if isinstance(reason, str) else (str(reason) if isinstance(reason, int) else None),
        error=error if isinstance(error, dict) else None,
        raw_slot_names=slot_names,
    )


def _intent(intent_obj: dict[str, Any]) -> tuple[Intent | None, tuple[str, ...]]:
    name = intent_obj.get("name")
    if not isinstance(name, str) or not name:
        raise EnvelopeError("request.intent.name must be a non-empty string")
    slots_obj = intent_obj.get("slots")
    if slots_obj is not None and not isinstance(slots_obj, dict):
        raise EnvelopeError("request.intent.slots must be an object")
    slots: dict[str, str] = {}
    for key, slot in (slots_obj or {}).items():
        value = slot_value(slot)
        if value:
            slots[key] = value
    return Intent(name, slots), tuple((slots_obj or {}).keys())


def _api_intent(api: dict[str, Any]) -> tuple[Intent, tuple[str, ...]]:
    """An Alexa Conversations API call as an intent named after the API (mapped later)."""
    slots: dict[str, str] = {}
    for key, slot in _obj(api.get("slots")).items():
        value = slot_value(slot)
        if value:
            slots[key] = value
    for key, value in _obj(api.get("arguments")).items():
        if isinstance(value, (str, int, float)) and not isinstance(value, bool):
            slots[key] = str(value)
    return Intent(str(api["name"]), slots), tuple(slots)


def slot_value(slot: Any) -> str | None:
    """The resolved canonical value (``ER_SUCCESS_MATCH``) else the spoken value, else None."""
    if not isinstance(slot, dict):
        return None
    for authority in _list(_obj(slot.get("resolutions")).get("resolutionsPerAuthority")):
        authority = _obj(authority)
        if _obj(authority.get("status")).get("code") == "ER_SUCCESS_MATCH":
            values = _list(authority.get("values"))
            if values:
                name = _obj(_obj(values[0]).get("value")).get("name")
                if isinstance(name, str) and name:
                    return name
    value = slot.get("value")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return str(value)
    return value if isinstance(value, str) and value else None


def _obj(value: Any) -> dict[str, Any]:
    return value if isinstance(value, dict) else {}


def _list(value: Any) -> list[Any]:
    return value if isinstance(value, list) else []


def _str(value: Any) -> str | None:
    return value if isinstance(value, str) and value else None


# ------------------------------------------------------------------------------- responses
def speech(text: str, ssml: str = "") -> dict[str, Any]:
    if ssml:
        return {"type": "SSML", "ssml": ssml[:MAX_SPEECH_CHARS]}
    return {"type": "PlainText", "text": text[:MAX_SPEECH_CHARS]}


def speech_response(
    text: str, *, end_session: bool, reprompt: str | None = None, attributes: dict[str, Any] | None = None,
    card_title: str | None = None,
) -> dict[str, Any]:  # fmt: skip
    response: dict[str, Any] = {"outputSpeech": speech(text), "shouldEndSession": end_session}
    if reprompt and not end_session:
        response["reprompt"] = {"outputSpeech": speech(reprompt)}
    if card_title:
        response["card"] = {"type": "Simple", "title": card_title, "content": text[:MAX_SPEECH_CHARS]}
    return {"version": "1.0", "sessionAttributes": attributes or {}, "response": response}


def empty_response() -> dict[str, Any]:
    return {"version": "1.0", "response": {}}


def api_response(end_session: bool, attributes: dict[str, Any] | None = None) -> dict[str, Any]:
    body: dict[str, Any] = {"version": "1.0", "response": {"apiResponse": {}, "shouldEndSession": end_session}}
    if attributes:
        body["sessionAttributes"] = attributes
    return body


def can_fulfill_response(can: str, slots: dict[str, dict[str, str]]) -> dict[str, Any]:
    return {"version": "1.0", "response": {"canFulfillIntent": {"canFulfill": can, "slots": slots}}}
