"""The versioned REST API: status, conversations, prompts, events (poll and SSE), commands."""

import json
from collections.abc import AsyncIterator, Callable
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Header, Query, Request, Security
from fastapi.responses import JSONResponse, StreamingResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from cellctl.messages import FusedCommand, GestureEvent, GestureId, VoiceInput
from cellctl.voice_api.dialogue import Actor, Conversation, Event, TurnResult
from cellctl.voice_api.intents import Intent, interpret, parse_text
from cellctl.voice_api.prompts import CancelSpec, parse_prompt_request
from cellctl.voice_api.replay import IdempotencyMismatch, IdempotencyStore
from cellctl.voice_api.schemas import (
    AnswerIn,
    CommandIn,
    ConversationIn,
    GestureIn,
    MessageIn,
    PromptIn,
    ReasonIn,
)
from cellctl.voice_api.security import Identity
from cellctl.voice_api.service import VoiceService

bearer = HTTPBearer(auto_error=False, description="a token from $CELLCTL_TOKENS (scopes viewer, operator, controller)")


class ApiError(Exception):
    def __init__(self, status: int, error: str, detail: str, **info: Any) -> None:
        super().__init__(detail)
        self.status, self.error, self.detail, self.info = status, error, detail, info


def error_body(error: str, detail: str, **info: Any) -> dict[str, Any]:
    return {"error": error, "detail": detail, **info}


_PROMPT_EXAMPLE = {
    "id": "p-3f2a9c1b0d4e", "conversation_id": None, "kind": "confirm", "dialog": "MoveAway",
    "text": "I need to pass, can you move?", "expected": ["yes", "no"],
    "answers": {"yes": "USER_MOVED", "no": "USER_CANT_MOVE"}, "state": "delivered", "delivered_via": ["sse"],
    "correlation_id": "trajectory:17", "expires_at": 1715163350.0,
}  # fmt: skip
_TURN_EXAMPLE = {
    "conversation_id": "c-0a1b2c3d4e5f",
    "messages": ["Thanks. I'll check the distance before I speed up."],
    "understood": True,
    "voice_inputs": [{"command": "USER_MOVED", "command_id": 6, "area": None, "prompt_id": "p-3f2a9c1b0d4e"}],
    "loop_commands": ["answer", "recheck"],
    "answered_prompt": _PROMPT_EXAMPLE | {"state": "answered", "answer": "yes"},
    "pending_prompt": None,
}


def _ok(example: dict[str, Any]) -> dict[int | str, dict[str, Any]]:
    return {200: {"content": {"application/json": {"example": example}}}}


def build_router(service: VoiceService) -> APIRouter:
    router = APIRouter(prefix="/v1")
    manager = service.manager

    def require(scope: str | None) -> Callable[..., Identity]:
        async def dependency(creds: Annotated[HTTPAuthorizationCredentials | None, Security(bearer)]) -> Identity:
            if creds is None:
                raise ApiError(401, "unauthorized", "missing bearer token (send Authorization: Bearer <token>)")
            identity = service.tokens.identify(creds.credentials)
            if identity is None:
                raise ApiError(401, "unauthorized", "unknown bearer token")
            if scope is not None and not identity.has(scope):
                raise ApiError(403, "forbidden", f"this token lacks the {scope!r} scope")
            return identity

        return dependency

    AnyToken = Annotated[Identity, Depends(require(None))]  # noqa: N806 - dependency types
    Viewer = Annotated[Identity, Depends(require("viewer"))]  # noqa: N806
    Operator = Annotated[Identity, Depends(require("operator"))]  # noqa: N806
    Controller = Annotated[Identity, Depends(require("controller"))]  # noqa: N806

    def actor(identity: Identity, request: Request) -> Actor:
        client = request.client.host if request.client else None
        return Actor(identity.token_id, "rest", client, f"{request.method} {request.url.path}")

    # ---------------------------------------------------------------------- cell
    @router.get("/status", tags=["cell"], summary="robot, safety and loop figures, and the voice API's own")
    async def status(_: Viewer) -> dict[str, Any]:
        try:
            cell = service.link.status()
        except Exception as exc:
            raise ApiError(503, "cell unavailable", f"the cell did not report its status: {exc}") from None
        return {"cell": cell, "voice_api": service.api_stats()}

    @router.get("/fused", tags=["cell"], summary="the latest fused commands, newest last")
    async def fused(_: Viewer, limit: int = Query(20, ge=1, le=200)) -> dict[str, Any]:
        return {"fused": [fused_dict(f) for f in service.link.latest_fused(limit)]}

    @router.get("/audit", tags=["cell"], summary="the most recent audit entries (controller scope)")
    async def audit(_: Controller, limit: int = Query(100, ge=1, le=1000)) -> dict[str, Any]:
        return {"entries": service.audit.recent(limit), "path": service.audit.path}

    # ---------------------------------------------------------------------- commands
    def loop_command(kind: str, identity: Identity, request: Request, reason: str) -> dict[str, Any]:
        command = manager.loop_command(kind, actor(identity, request), reason)
        return {"sent": kind, "source": command.source, "stamp_s": command.stamp_s}

    cautious_body = {"requestBody": {"required": False, "content": {"application/json": {
        "schema": ReasonIn.model_json_schema(), "example": {"reason": "HMI button"}}}}}  # fmt: skip

    @router.post("/commands/stop", tags=["commands"], openapi_extra=cautious_body,
                 summary="stop the robot at once (any valid token; a malformed body never blocks a stop)")  # fmt: skip
    async def stop(request: Request, identity: AnyToken) -> dict[str, Any]:
        reason, note = await _lenient_reason(request)
        return loop_command("stop", identity, request, reason) | note

    @router.post("/commands/pause", tags=["commands"], openapi_extra=cautious_body,
                 summary="pause the robot at once (any valid token; a bad body never blocks a pause)")  # fmt: skip
    async def pause(request: Request, identity: AnyToken) -> dict[str, Any]:
        reason, note = await _lenient_reason(request)
        return loop_command("pause", identity, request, reason) | note

    @router.post("/commands/resume", tags=["commands"],
                 summary="ask the loop to resume; it re-checks separation before it speeds up")  # fmt: skip
    async def resume(request: Request, identity: Operator, body: ReasonIn | None = None) -> dict:
        return loop_command("resume", identity, request, body.reason if body else "")

    @router.post("/commands", tags=["commands"], summary="an operator command by text", responses=_ok(_TURN_EXAMPLE))
    async def command(body: CommandIn, request: Request, identity: Operator) -> JSONResponse:
        who = actor(identity, request)

        def run() -> tuple[int, dict[str, Any]]:
            conv = manager.conversation_for(f"commands:{identity.token_id}", who, "rest")
            meaning = interpret(parse_text(body.text, manager.areas), manager.areas)
            return 200, turn_body(conv, manager.handle_turn(conv, meaning, who, status=service.status_text))

        return idempotent(service.idempotency, identity, request, body.idempotency_key, body.model_dump(), run)

    if service.config.gesture_endpoint:

        @router.post("/gestures", tags=["commands"], summary="post a gesture for fusion (tests, integration)")
        async def gesture(body: GestureIn, request: Request, identity: Operator) -> dict[str, Any]:
            who = actor(identity, request)
            gesture_id = GestureId[body.gesture]
            sent = []
            if gesture_id in (GestureId.STOP, GestureId.PAUSE):  # more cautious: at once, then fusion
                sent.append(manager.loop_command(gesture_id.name.lower(), who, "gesture via REST").kind)
            event = GestureEvent(gesture=gesture_id, confidence=body.confidence, stamp_s=service.monotonic(),
                                 area=body.area, pointing_uncertainty_rad=body.pointing_uncertainty_rad)  # fmt: skip
            service.link.send_gesture_event(event)
            service.audit.record("gesture", identity=who.identity, via=who.via, remote=who.remote,
                                 request=who.request, gesture=gesture_id.name, area=body.area)  # fmt: skip
            return {"sent": gesture_id.name, "loop_commands": sent, "stamp_s": event.stamp_s}

    # ---------------------------------------------------------------------- conversations
    @router.post("/conversations", tags=["conversations"], status_code=201, summary="open a conversation",
                 responses={201: {"content": {"application/json": {"example": {
                     "conversation_id": "c-0a1b2c3d4e5f", "stream_url": "/v1/conversations/c-0a1b2c3d4e5f/stream",
                     "events_url": "/v1/conversations/c-0a1b2c3d4e5f/events", "expires_in": 600}}}}})  # fmt: skip
    async def create_conversation(
        request: Request, identity: Operator, body: ConversationIn | None = None
    ) -> dict[str, Any]:
        conv = manager.create_conversation(actor(identity, request), (body or ConversationIn()).channel)
        return {
            "conversation_id": conv.id,
            "stream_url": f"/v1/conversations/{conv.id}/stream",
            "events_url": f"/v1/conversations/{conv.id}/events",
            "expires_in": service.config.conversation_idle_s,
            "conversation": manager.conversation_state(conv),
        }

    @router.get("/conversations", tags=["conversations"], summary="all conversations")
    async def list_conversations(_: Viewer) -> dict[str, Any]:
        return {"conversations": [manager.conversation_state(c) for c in manager.list_conversations()]}

    @router.get("/conversations/{conversation_id}", tags=["conversations"], summary="state of one conversation")
    async def get_conversation(conversation_id: str, _: Viewer) -> dict[str, Any]:
        return manager.conversation_state(manager.get_conversation(conversation_id))

    @router.delete("/conversations/{conversation_id}", tags=["conversations"], summary="close a conversation")
    async def close_conversation(conversation_id: str, request: Request, identity: Operator) -> dict[str, Any]:
        conv = manager.close_conversation(conversation_id, "closed by client", actor(identity, request))
        return manager.conversation_state(conv)

    @router.post("/conversations/{conversation_id}/messages", tags=["conversations"],
                 summary="post an operator turn; returns the robot's reply", responses=_ok(_TURN_EXAMPLE))  # fmt: skip
    async def post_message(conversation_id: str, body: MessageIn, request: Request, identity: Operator) -> JSONResponse:
        who = actor(identity, request)

        def run() -> tuple[int, dict[str, Any]]:
            conv = manager.open_conversation(conversation_id)
            if body.text is not None:
                meaning = interpret(parse_text(body.text, manager.areas), manager.areas)
            else:
                assert body.intent is not None
                meaning = interpret(Intent(body.intent, dict(body.slots)), manager.areas, strict=True)
            result = manager.handle_turn(conv, meaning, who, in_reply_to=body.in_reply_to, status=service.status_text)
            return 200, turn_body(conv, result)

        return idempotent(service.idempotency, identity, request, body.idempotency_key, body.model_dump(), run)

    @router.get("/conversations/{conversation_id}/events", tags=["events"], summary="poll events after a cursor")
    async def conversation_events(
        conversation_id: str,
        _: Viewer,
        after: int = Query(0, ge=0, description="the last seq seen"),
        limit: int = Query(100, ge=1, le=1000),
        wait_s: float = Query(0.0, ge=0.0, le=30.0, description="long poll: wait up to this long for an event"),
    ) -> dict[str, Any]:
        manager.get_conversation(conversation_id)
        return await poll(service, after, conversation_id, limit, wait_s)

    @router.get("/conversations/{conversation_id}/stream", tags=["events"], summary="SSE stream of one conversation",
                response_class=StreamingResponse)  # fmt: skip
    async def conversation_stream(
        conversation_id: str,
        request: Request,
        _: Viewer,
        after: int | None = Query(None, ge=0),
        last_event_id: str | None = Header(None),
    ) -> StreamingResponse:
        manager.get_conversation(conversation_id)
        return open_stream(service, request, conversation_id, _cursor(after, last_event_id))

    @router.get("/events", tags=["events"], summary="poll every event of the cell after a cursor")
    async def events(
        _: Viewer,
        after: int = Query(0, ge=0),
        limit: int = Query(100, ge=1, le=1000),
        wait_s: float = Query(0.0, ge=0.0, le=30.0),
    ) -> dict[str, Any]:
        return await poll(service, after, None, limit, wait_s)

    @router.get("/events/stream", tags=["events"], summary="SSE stream of every event of the cell",
                response_class=StreamingResponse)  # fmt: skip
    async def event_stream(
        request: Request, _: Viewer, after: int | None = Query(None, ge=0), last_event_id: str | None = Header(None)
    ) -> StreamingResponse:
        return open_stream(service, request, None, _cursor(after, last_event_id))

    # ---------------------------------------------------------------------- prompts
    @router.get("/prompts", tags=["prompts"], summary="prompts, optionally by state ('open' = not yet ended)")
    async def list_prompts(
        _: Viewer,
        state: str | None = Query(None, pattern="^(open|queued|created|delivered|answered|expired|cancelled)$"),
    ) -> dict[str, Any]:
        return {"prompts": [p.to_dict() for p in manager.list_prompts(state)]}

    @router.post("/prompts", tags=["prompts"], status_code=201, summary="create a robot prompt (controller scope)",
                 responses={201: {"content": {"application/json": {"example": {"prompt": _PROMPT_EXAMPLE,
                                                                               "created": True}}}}})  # fmt: skip
    async def create_prompt(body: PromptIn, request: Request, identity: Controller) -> JSONResponse:
        spec = parse_prompt_request(body.model_dump(exclude_none=True),
                                    default_expires_s=service.config.prompt_expiry_s, areas=manager.areas,
                                    source=f"rest:{identity.token_id}")  # fmt: skip
        prompt, created = manager.create_prompt(spec, actor(identity, request))
        return JSONResponse({"prompt": prompt.to_dict(), "created": created}, status_code=201 if created else 200)

    @router.get("/prompts/{prompt_id}", tags=["prompts"], summary="one prompt", responses=_ok(_PROMPT_EXAMPLE))
    async def get_prompt(prompt_id: str, _: Viewer) -> dict[str, Any]:
        return manager.get_prompt(prompt_id).to_dict()

    @router.post("/prompts/{prompt_id}/answer", tags=["prompts"], summary="answer a prompt (single use)",
                 responses=_ok(_TURN_EXAMPLE))  # fmt: skip
    async def answer_prompt(prompt_id: str, body: AnswerIn, request: Request, identity: Operator):
        who = actor(identity, request)
        who = Actor(who.identity, f"rest-{body.source}", who.remote, who.request)

        def run() -> tuple[int, dict[str, Any]]:
            result = manager.answer_prompt(prompt_id, body.answer, who, body.utterance or "")
            return 200, turn_body(None, result)

        return idempotent(service.idempotency, identity, request, body.idempotency_key, body.model_dump(), run)

    @router.post("/prompts/{prompt_id}/cancel", tags=["prompts"], summary="cancel a prompt whose condition cleared")
    async def cancel_prompt(
        prompt_id: str, request: Request, identity: Controller, body: ReasonIn | None = None
    ) -> dict[str, Any]:
        reason = (body.reason if body else "") or "cancelled by controller"
        (prompt,) = manager.cancel(CancelSpec(prompt_id=prompt_id), actor(identity, request), reason)
        return prompt.to_dict()

    return router


# -------------------------------------------------------------------------- helpers
def idempotent(
    store: IdempotencyStore, identity: Identity, request: Request, key: str | None, body: dict[str, Any],
    run: Callable[[], tuple[int, dict[str, Any]]],
) -> JSONResponse:  # fmt: skip
    if key is None:
        status, payload = run()
        return JSONResponse(payload, status_code=status)
    scoped = f"{identity.token_id}:{request.url.path}:{key}"
    fingerprint = store.fingerprint(body)
    try:
        stored = store.lookup(scoped, fingerprint)
    except IdempotencyMismatch as exc:
        raise ApiError(422, "idempotency key reused", str(exc)) from None
    if stored is not None:
        return JSONResponse(stored.body, status_code=stored.status, headers={"Idempotent-Replayed": "true"})
    status, payload = run()
    store.store(scoped, fingerprint, status, payload)
    return JSONResponse(payload, status_code=status)


def turn_body(conv: Conversation | None, result: TurnResult) -> dict[str, Any]:
    return {
        "conversation_id": conv.id if conv else None,
        "messages": result.messages,
        "understood": result.understood,
        "problem": result.problem,
        "voice_inputs": [voice_dict(v) for v in result.voice_inputs],
        "loop_commands": [c.kind for c in result.loop_commands],
        "answered_prompt": result.answered,
        "pending_prompt": result.prompt,
        "end_session": result.end_session,
    }


def voice_dict(v: VoiceInput) -> dict[str, Any]:
    return {"command": v.command.name, "command_id": int(v.command), "area": v.area, "text": v.text,
            "source": v.source, "prompt_id": v.prompt_id, "stamp_s": v.stamp_s}  # fmt: skip


def fused_dict(f: FusedCommand) -> dict[str, Any]:
    return {
        "command": f.command.name, "command_id": int(f.command), "confidence": f.confidence, "stamp_s": f.stamp_s,
        "area": f.area, "wait_time_s": f.wait_time_s,
        "gestures": [{"gesture": g.gesture.name, "confidence": g.confidence, "stamp_s": g.stamp_s, "area": g.area}
                     for g in f.gestures],
        "voices": [voice_dict(v) for v in f.voices],
    }  # fmt: skip


async def _lenient_reason(request: Request) -> tuple[str, dict[str, str]]:
    """The optional ``{"reason": ...}`` of a stop or pause; anything else is ignored (and said so), never refused."""
    raw = await request.body()
    if not raw.strip():
        return "", {}
    try:
        reason = ReasonIn.model_validate_json(raw).reason
        return reason, {}
    except ValueError as exc:
        first = str(exc).splitlines()[0][:200]
        return "", {"note": f"body ignored ({first}); the command was sent anyway"}


def _cursor(after: int | None, last_event_id: str | None) -> int | None:
    if after is not None:
        return after
    if last_event_id is not None:
        if not last_event_id.strip().isdigit():
            raise ApiError(400, "bad Last-Event-ID", "Last-Event-ID must be an event sequence number")
        return int(last_event_id.strip())
    return None


async def poll(service: VoiceService, after: int, conversation_id: str | None, limit: int,
               wait_s: float) -> dict[str, Any]:  # fmt: skip
    manager = service.manager
    waiter = service.broadcaster.current()
    found, truncated = manager.events_after(after, conversation_id, limit, deliver_via="poll")
    if not found and wait_s > 0:
        await service.broadcaster.wait(waiter, wait_s)
        found, truncated = manager.events_after(after, conversation_id, limit, deliver_via="poll")
    cursor = found[-1].seq if found else after
    return {"events": [e.to_dict() for e in found], "cursor": cursor, "last_seq": manager.last_seq,
            "truncated": truncated}  # fmt: skip


def sse(event_type: str, seq: int, data: dict[str, Any]) -> str:
    return f"id: {seq}\nevent: {event_type}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n"


def open_stream(service: VoiceService, request: Request, conversation_id: str | None,
                cursor: int | None) -> StreamingResponse:  # fmt: skip
    if service.streams >= service.config.max_streams:
        raise ApiError(429, "too many streams", f"at most {service.config.max_streams} SSE streams at once")
    return StreamingResponse(
        _stream(service, request, conversation_id, cursor),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )


async def _stream(service: VoiceService, _request: Request, conversation_id: str | None,
                  cursor: int | None) -> AsyncIterator[str]:  # fmt: skip
    manager = service.manager
    service.streams += 1
    try:
        if cursor is None:  # a new client: what is open now, then everything after
            cursor = manager.last_seq
            prompts = manager.open_prompts_for(conversation_id)
            snapshot = sse("snapshot", cursor, {"open_prompts": [p.to_dict() for p in prompts], "last_seq": cursor})
            for prompt in prompts:  # marked as it is handed to the socket (code after a yield may never run)
                manager.mark_delivered(prompt.id, "sse")
            yield snapshot
        else:
            yield ": resuming\n\n"
        while not service.closing:
            waiter = service.broadcaster.current()
            found, _truncated = manager.events_after(cursor, conversation_id, limit=500)
            for event in found:
                cursor = event.seq
                _delivered(service, event)
                yield sse(event.type, event.seq, event.to_dict())
            if not await service.broadcaster.wait(waiter, service.config.sse_heartbeat_s):
                yield ": keep-alive\n\n"
    finally:
        service.streams -= 1


def _delivered(service: VoiceService, event: Event) -> None:
    if event.type == "prompt.created":
        service.manager.mark_delivered(event.data["prompt"]["id"], "sse")
