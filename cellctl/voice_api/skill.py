"""The Alexa custom skill: one parsed request in, one response dict out (after verification).

- LaunchRequest: the robot's open question if there is one (the paper's "robot speaks first":
  a flow makes the Echo open the skill and the webhook speaks the prompt), else a greeting.
- IntentRequest: the cell's intents and the built-ins (Yes/No answer the prompt held in the
  session; ``confirmationStatus`` CONFIRMED/DENIED after ``Dialog.ConfirmIntent`` does too).
- Dialog.API.Invoked: the authors' Alexa Conversations APIs; answers ``apiResponse``.
- SessionEndedRequest: closes the conversation; EXCEEDED_MAX_REPROMPTS expires its prompt.
- CanFulfillIntentRequest: answered without any side effect.
- AudioPlayer/PlaybackController/Display/Connections/System events: acknowledged, ignored.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Callable
from typing import Any

from cellctl.voice_api import envelope
from cellctl.voice_api.dialogue import Actor, Conversation, DialogueManager, TurnResult, UnknownIdError
from cellctl.voice_api.envelope import AlexaRequest, EnvelopeError
from cellctl.voice_api.intents import API_INTENTS, KNOWN_INTENTS, Intent, Interpretation, interpret

log = logging.getLogger(__name__)

KEEP_OPEN_REPLIES = frozenset({"launch", "help", "fallback"})


def alexa_identity(req: AlexaRequest) -> str:
    """A stable, non-secret name for the Alexa user (for the audit log)."""
    if not req.user_id:
        return "amzn-anonymous"
    return "amzn-" + hashlib.sha256(req.user_id.encode()).hexdigest()[:8]


class AlexaSkill:
    def __init__(self, manager: DialogueManager, status_text: Callable[[], str]) -> None:
        self._manager = manager
        self._status_text = status_text

    def handle(self, req: AlexaRequest, actor: Actor) -> dict[str, Any]:
        kind = req.request_type
        if kind == "CanFulfillIntentRequest":
            return self._can_fulfill(req)
        if kind == "LaunchRequest":
            return self._turn(req, actor, Interpretation("LaunchRequest", reply="launch"))
        if kind == "IntentRequest":
            if req.intent is None:
                raise EnvelopeError("an IntentRequest needs request.intent")
            return self._turn(req, actor, self._meaning(req))
        if kind == "Dialog.API.Invoked":
            return self._api(req, actor)
        if kind == "SessionEndedRequest":
            return self._session_ended(req, actor)
        if kind in envelope.HANDLED_TYPES or kind.startswith(envelope.ACKNOWLEDGED_PREFIXES):
            log.info("alexa %s acknowledged (%s)", kind, req.request_id)
            return envelope.empty_response()
        raise EnvelopeError(f"unsupported request type {kind!r}")

    # ------------------------------------------------------------------------------ turns
    def _meaning(self, req: AlexaRequest) -> Interpretation:
        assert req.intent is not None
        yes_no = ("AMAZON.YesIntent", "AMAZON.NoIntent")
        if req.confirmation in ("CONFIRMED", "DENIED") and req.intent.name not in yes_no:
            conv = self._conversation(req, None)
            if conv is not None and self._manager.pending_for(conv) is not None:
                answer = "yes" if req.confirmation == "CONFIRMED" else "no"
                return Interpretation(req.intent.name, answer=answer, text=f"{req.intent.name} {req.confirmation}")
        return interpret(req.intent, self._manager.areas)

    def _turn(self, req: AlexaRequest, actor: Actor, meaning: Interpretation) -> dict[str, Any]:
        conv = self._conversation(req, actor)
        assert conv is not None
        result = self._manager.handle_turn(conv, meaning, actor, status=self._status_text)
        keep_open = result.prompt is not None or meaning.reply in KEEP_OPEN_REPLIES or not result.understood
        end = result.end_session or not keep_open
        return envelope.speech_response(
            result.speech or "OK.",
            end_session=end,
            reprompt=result.reprompt or ("What should I do?" if not end else None),
            attributes=self._attributes(req, conv.id, result),
        )

    def _api(self, req: AlexaRequest, actor: Actor) -> dict[str, Any]:
        assert req.intent is not None and req.api_name is not None
        mapped = API_INTENTS.get(req.api_name)
        if mapped is None:
            raise EnvelopeError(f"unknown Alexa Conversations API {req.api_name!r} (known: {', '.join(API_INTENTS)})")
        meaning = interpret(Intent(mapped, req.intent.slots, req.api_name), self._manager.areas)
        conv = self._conversation(req, actor)
        assert conv is not None
        result = self._manager.handle_turn(conv, meaning, actor, status=self._status_text)
        attributes = self._attributes(req, conv.id, result)
        return envelope.api_response(end_session=result.prompt is None, attributes=attributes)

    def _session_ended(self, req: AlexaRequest, actor: Actor) -> dict[str, Any]:
        conv = self._conversation(req, None)
        if conv is not None:
            pending = conv.pending_prompt_id
            if req.reason == "EXCEEDED_MAX_REPROMPTS" and pending:
                self._manager.expire(pending, "no answer in the Alexa session (EXCEEDED_MAX_REPROMPTS)")
            self._manager.close_conversation(conv.id, f"alexa session ended ({req.reason or 'no reason'})", actor)
        if req.error:
            log.warning("alexa session ended with error %s", req.error)
        return envelope.empty_response()

    def _can_fulfill(self, req: AlexaRequest) -> dict[str, Any]:
        """Name-free interaction: say whether we could, with no side effect at all."""
        intent = req.intent
        if intent is None or intent.name not in KNOWN_INTENTS:
            slots = {name: {"canUnderstand": "NO", "canFulfill": "NO"} for name in req.raw_slot_names}
            return envelope.can_fulfill_response("NO", slots)
        meaning = interpret(intent, self._manager.areas)
        slots = {}
        for name in req.raw_slot_names:
            ok = "NO" if meaning.problem else "YES"
            slots[name] = {"canUnderstand": ok, "canFulfill": ok}
        return envelope.can_fulfill_response("MAYBE" if meaning.problem else "YES", slots)

    # ------------------------------------------------------------------------------ helpers
    def _conversation(self, req: AlexaRequest, actor: Actor | None) -> Conversation | None:
        """With an actor: the session's conversation, created on first use; without: lookup only."""
        if actor is None:
            cid = req.session_attributes.get("conversation_id")
            try:
                conv = self._manager.get_conversation(cid) if isinstance(cid, str) else None
            except UnknownIdError:
                conv = None
            if conv is None or not conv.is_open:
                conv = next((c for c in self._manager.list_conversations()
                             if c.is_open and c.external_id == req.correlation_key), None)  # fmt: skip
            return conv
        return self._manager.conversation_for(req.correlation_key, actor, "alexa")

    @staticmethod
    def _attributes(_req: AlexaRequest, conversation_id: str, result: TurnResult) -> dict[str, Any]:
        attributes: dict[str, Any] = {"conversation_id": conversation_id}
        if result.prompt is not None:
            attributes["pending_prompt_id"] = result.prompt["id"]
        return attributes
