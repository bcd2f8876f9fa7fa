"""The FastAPI app of the voice channel: the Alexa webhook, the REST dialogue API, and security.

``create_app(config, link)`` builds everything from the cell's configuration and a
:class:`~cellctl.cell_link.CellLink`; ``serve(app, host, port)`` runs it with uvicorn (the web
process of ``cellctl run`` does exactly that). A background task polls
``link.poll_robot_events()`` every ``voice.poll_interval_s`` and turns predictor warnings and
task-layer prompt requests into robot-initiated prompts (schema: :mod:`cellctl.voice_api.prompts`).
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import json
import logging
import os
import time
import urllib.parse
from collections.abc import AsyncIterator, Callable, Mapping, Sequence
from typing import Any

from cryptography import x509
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from cellctl.cell_link import CellLink
from cellctl.config import CellConfig, ConfigError
from cellctl.voice_api.audit_log import AuditLog
from cellctl.voice_api.dialogue import Actor, DialogueError, DialogueManager
from cellctl.voice_api.envelope import EnvelopeError, parse_request, speech_response
from cellctl.voice_api.intents import IntentError, known_areas
from cellctl.voice_api.notifier import Notifier
from cellctl.voice_api.prompts import PromptRequestError
from cellctl.voice_api.replay import IdempotencyStore, SeenIds
from cellctl.voice_api.routes import ApiError, build_router, error_body
from cellctl.voice_api.security import GuardMiddleware, RateLimiter, TokenError, TokenStore
from cellctl.voice_api.service import VoiceService
from cellctl.voice_api.skill import AlexaSkill, alexa_identity
from cellctl.voice_api.verify import (
    AlexaVerifier,
    Fetcher,
    UrlFetcher,
    VerificationError,
    check_skill_id,
    check_timestamp,
    load_trust_roots,
)

log = logging.getLogger("cellctl.voice_api")

_ALEXA_EXAMPLE = {
    "version": "1.0",
    "session": {"new": False, "sessionId": "amzn1.echo-api.session.0000",
                "application": {"applicationId": "amzn1.ask.skill.0000"}, "attributes": {},
                "user": {"userId": "amzn1.ask.account.0000"}},
    "context": {"System": {"application": {"applicationId": "amzn1.ask.skill.0000"},
                           "user": {"userId": "amzn1.ask.account.0000"}}},
    "request": {"type": "IntentRequest", "requestId": "amzn1.echo-api.request.0001",
                "timestamp": "2024-05-08T10:15:35Z", "locale": "en-US",
                "intent": {"name": "PlaceObjectIntent", "confirmationStatus": "NONE",
                           "slots": {"area": {"name": "area", "value": "left side", "confirmationStatus": "NONE"}}}},
}  # fmt: skip

_UNREACHABLE = "I could not reach the robot controller. Use the emergency stop if you need to stop it now."

_DESCRIPTION = """\
The voice channel of a cellctl robot cell: an Alexa custom-skill webhook (`POST /alexa`) and a
REST dialogue API. Robot-initiated prompts ("I need to pass, can you move?") reach clients through
the Alexa session, SSE streams (`/v1/events/stream`, `/v1/conversations/{id}/stream`), polling and
an optional notifier. Authenticate with `Authorization: Bearer <token>`; scopes: **viewer** (read),
**operator** (talk, answer, command), **controller** (create and cancel prompts). Stop and pause
take any valid token. Answers that relax safety only ask the control loop to re-check separation.
"""


def create_app(
    config: CellConfig,
    link: CellLink,
    *,
    tokens: Mapping[str, set[str]] | None = None,
    audit_log_path: str | None = None,
    clock: Callable[[], float] = time.time,
    monotonic: Callable[[], float] = time.monotonic,
    trust_roots: Sequence[x509.Certificate] | None = None,
    cert_fetcher: Fetcher | None = None,
    environ: Mapping[str, str] | None = None,
    start_poller: bool = True,
) -> FastAPI:
    """Build the voice API app.

    ``tokens``: bearer token -> scopes; ``None`` reads ``$CELLCTL_TOKENS`` / ``$CELLCTL_TOKEN_FILE``
    (names from ``voice.token_env`` / ``voice.token_file_env``). ``audit_log_path`` overrides
    ``voice.audit_log_path``. ``clock`` (Unix seconds) drives timestamps, certificate validity and
    prompt expiry; ``monotonic`` stamps voice inputs and loop commands. ``trust_roots`` and
    ``cert_fetcher`` replace the system trust store and the HTTPS fetch of Alexa certificate chains
    (production mode). Raises :class:`~cellctl.config.ConfigError` on an unusable configuration.
    """
    voice = config.voice
    env = os.environ if environ is None else environ
    _check_config(config)
    try:
        store = TokenStore(tokens) if tokens is not None else TokenStore.from_environment(
            voice.token_env, voice.token_file_env, env)  # fmt: skip
    except TokenError as exc:
        raise ConfigError("voice.tokens", str(exc)) from None
    audit = AuditLog(audit_log_path if audit_log_path is not None else voice.audit_log_path, clock)
    manager = DialogueManager(
        link, audit, clock=clock, monotonic=monotonic, areas=known_areas(list(config.task.areas)),
        conversation_idle_s=voice.conversation_idle_s, max_conversations=voice.max_conversations,
    )  # fmt: skip
    verifier = _verifier(config, clock, trust_roots, cert_fetcher) if voice.mode == "production" else None
    service = VoiceService(
        config=voice, link=link, manager=manager, skill=None,  # type: ignore[arg-type]
        tokens=store, verifier=verifier, seen_requests=SeenIds(voice.replay_window_s, clock),
        idempotency=IdempotencyStore(voice.replay_window_s, clock),
        limiter=RateLimiter(voice.rate_limit_per_s, voice.rate_burst), audit=audit, notifier=None,
        clock=clock, monotonic=monotonic,
    )  # fmt: skip
    service.skill = AlexaSkill(manager, service.status_text)
    if voice.notifier_url:
        service.notifier = Notifier(voice.notifier_url, timeout_s=voice.notifier_timeout_s,
                                    max_queue=voice.notifier_queue, token=env.get(voice.notifier_token_env) or None,
                                    on_delivered=service.notifier_delivered)  # fmt: skip
    manager.on_event = service.on_event
    _announce(service, len(store))

    app = FastAPI(
        title="cellctl voice API", version="1", description=_DESCRIPTION,
        lifespan=_lifespan(service, start_poller),
    )  # fmt: skip
    app.state.voice = service
    _install_errors(app)
    app.include_router(build_router(service))
    _add_alexa_route(app, service)
    _add_health(app, service)
    if voice.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=list(voice.cors_origins),
                           allow_methods=["GET", "POST", "DELETE"],
                           allow_headers=["Authorization", "Content-Type", "Last-Event-ID"])  # fmt: skip
    app.add_middleware(GuardMiddleware, allowed_hosts=_allowed_hosts(voice), max_body_bytes=voice.max_body_bytes,
                       limiter=service.limiter, tokens=store)  # fmt: skip
    return app


def serve(app: FastAPI, host: str | None = None, port: int | None = None, **uvicorn_options: Any) -> None:
    """Run the app with uvicorn (blocking). Defaults: ``voice.bind_host`` (127.0.0.1) and ``voice.port``."""
    import uvicorn

    service: VoiceService = app.state.voice
    host = host or service.config.bind_host
    port = service.config.port if port is None else port
    if not _is_loopback(host):
        log.warning("voice API listens on %s, beyond this machine: use TLS (a reverse proxy) and keep "
                    "voice.allowed_hosts tight", host)  # fmt: skip
    options = {"log_level": "info", "timeout_graceful_shutdown": 2, "access_log": False} | uvicorn_options
    uvicorn.run(app, host=host, port=port, **options)


# -------------------------------------------------------------------------- construction
def _check_config(config: CellConfig) -> None:
    voice = config.voice
    if voice.mode == "production" and not voice.skill_id.strip():
        raise ConfigError("voice.skill_id", "production mode needs the skill id (amzn1.ask.skill....) to check")
    if any(origin.strip() == "*" for origin in voice.cors_origins):
        raise ConfigError("voice.cors_origins", "'*' is refused: list the browser origins explicitly")
    if voice.notifier_url:
        scheme = urllib.parse.urlsplit(voice.notifier_url).scheme
        if scheme not in ("http", "https"):
            raise ConfigError("voice.notifier_url", f"must be an http or https URL, got scheme {scheme!r}")
    if not voice.allowed_hosts:
        raise ConfigError("voice.allowed_hosts", "must name at least one host")


def _verifier(config: CellConfig, clock: Callable[[], float], trust_roots: Sequence[x509.Certificate] | None,
              fetcher: Fetcher | None) -> AlexaVerifier:  # fmt: skip
    voice = config.voice
    if trust_roots is None:
        try:
            trust_roots = load_trust_roots(voice.trust_store_path)
        except FileNotFoundError as exc:
            raise ConfigError("voice.trust_store_path", str(exc)) from None
    return AlexaVerifier(
        skill_id=voice.skill_id, trust_roots=trust_roots, fetcher=fetcher or UrlFetcher(voice.cert_fetch_timeout_s),
        clock=clock, tolerance_s=voice.timestamp_tolerance_s, cache_size=voice.cert_cache_size,
    )  # fmt: skip


def _allowed_hosts(voice: Any) -> list[str]:
    hosts = list(voice.allowed_hosts)
    if voice.bind_host not in ("0.0.0.0", "::"):
        hosts.append(voice.bind_host)
    return hosts


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _announce(service: VoiceService, token_count: int) -> None:
    voice = service.config
    if voice.mode == "local":
        log.warning(
            "\n" + "!" * 78 + "\n!! VOICE API IN LOCAL MODE: Amazon request signatures are NOT checked.\n"
            "!! POST /alexa accepts any caller holding an operator bearer token (simulators, tests).\n"
            '!! Use voice.mode = "production" for a real Alexa skill.\n' + "!" * 78
        )
    else:
        log.info("voice API in production mode: Alexa signatures, timestamps and skill id %s are checked",
                 voice.skill_id)  # fmt: skip
    if token_count == 0:
        log.warning("voice API: no bearer tokens configured ($%s / $%s): every REST endpoint will answer 401",
                    voice.token_env, voice.token_file_env)  # fmt: skip
    if not service.audit.path:
        log.warning("voice API: voice.audit_log_path is empty, the audit log is kept in memory only")


def _lifespan(service: VoiceService, start_poller: bool) -> Callable[[FastAPI], Any]:
    @contextlib.asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        service.broadcaster.bind(asyncio.get_running_loop())
        service.closing = False
        _announce_start(service)
        if service.notifier is not None:
            service.notifier.start()
        if start_poller:
            service.poller_task = asyncio.create_task(service.poll_forever(), name="voice-robot-events")
        try:
            yield
        finally:
            service.closing = True
            service.broadcaster.notify()
            if service.poller_task is not None:
                service.poller_task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await service.poller_task
            if service.notifier is not None:
                await run_in_threadpool(service.notifier.close)
            service.audit.close()

    return lifespan


def _announce_start(service: VoiceService) -> None:
    if service.config.mode == "local":
        log.warning("voice API started in LOCAL mode (no Amazon signature checks on /alexa)")
    else:
        log.info("voice API started in production mode")


# -------------------------------------------------------------------------- errors
def _install_errors(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def api_error(_request: Request, exc: ApiError) -> JSONResponse:
        headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else None
        return JSONResponse(error_body(exc.error, exc.detail, **exc.info), status_code=exc.status, headers=headers)

    @app.exception_handler(DialogueError)
    async def dialogue_error(_request: Request, exc: DialogueError) -> JSONResponse:
        names = {404: "not found", 409: "conflict", 422: "invalid", 429: "too many", 503: "cell unavailable"}
        return JSONResponse(error_body(names.get(exc.status, "bad request"), exc.message, **exc.info),
                            status_code=exc.status)  # fmt: skip

    @app.exception_handler(PromptRequestError)
    @app.exception_handler(IntentError)
    async def invalid_request(_request: Request, exc: ValueError) -> JSONResponse:
        return JSONResponse(error_body("invalid", str(exc)), status_code=422)

    @app.exception_handler(RequestValidationError)
    async def validation_error(_request: Request, exc: RequestValidationError) -> JSONResponse:
        problems = []
        for err in exc.errors():
            if err.get("type") == "json_invalid":
                return JSONResponse(error_body("malformed JSON", f"the body is not valid JSON: {err.get('msg')}"),
                                    status_code=400)  # fmt: skip
            where = ".".join(str(p) for p in err.get("loc", ()) if p != "body") or "body"
            problems.append(f"{where}: {err.get('msg')}")
        return JSONResponse(error_body("invalid", "; ".join(problems) or "invalid request"), status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(_request: Request, exc: StarletteHTTPException) -> JSONResponse:
        names = {404: "not found", 405: "method not allowed"}
        return JSONResponse(error_body(names.get(exc.status_code, "error"), str(exc.detail)),
                            status_code=exc.status_code, headers=getattr(exc, "headers", None))  # fmt: skip

    @app.exception_handler(Exception)
    async def internal_error(_request: Request, exc: Exception) -> JSONResponse:
        log.exception("voice API internal error: %s", exc)
        return JSONResponse(error_body("internal error", "the voice API failed; see its log"), status_code=500)


# -------------------------------------------------------------------------- /alexa and /healthz
def _add_alexa_route(app: FastAPI, service: VoiceService) -> None:
    @app.post(
        "/alexa",
        tags=["alexa"],
        summary="the Alexa custom-skill endpoint",
        description="Production mode: Amazon's checks (Signature-256 + SignatureCertChainUrl, 150 s timestamp, "
        "skill id). Local mode: an operator bearer token instead. Any failure is HTTP 400 (reason in the log).",
        openapi_extra={"requestBody": {"required": True, "content": {"application/json": {
            "schema": {"type": "object"}, "example": _ALEXA_EXAMPLE}}}},
        responses={200: {"content": {"application/json": {"example": {
            "version": "1.0", "sessionAttributes": {"conversation_id": "c-0a1b2c3d4e5f"},
            "response": {"outputSpeech": {"type": "PlainText", "text": "OK, I'll put it on the left."},
                         "shouldEndSession": True}}}}}},
    )  # fmt: skip
    async def alexa(request: Request) -> JSONResponse:
        return await handle_alexa(service, request)


async def handle_alexa(service: VoiceService, request: Request) -> JSONResponse:
    body = await request.body()
    remote = request.client.host if request.client else None
    token_identity = None
    if service.production:
        assert service.verifier is not None
        try:
            url, signature = service.verifier.signature_inputs(request.headers)
            chain = service.verifier.cached_chain(url)
            if chain is None:
                chain = await run_in_threadpool(service.verifier.load_chain, url)
            service.verifier.verify_signature(chain, signature, body)
        except VerificationError as exc:
            return _alexa_reject(service, remote, f"signature: {exc}", public=False)
    else:
        token_identity = service.tokens.from_header(request.headers.get("authorization"))
        if token_identity is None:
            return JSONResponse(error_body("unauthorized", "local mode: /alexa needs an operator bearer token"),
                                status_code=401, headers={"WWW-Authenticate": "Bearer"})  # fmt: skip
        if not token_identity.has("operator"):
            return JSONResponse(error_body("forbidden", "this token lacks the 'operator' scope"), status_code=403)
    try:
        doc = json.loads(body.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        return _alexa_reject(service, remote, f"the body is not valid JSON: {exc}")
    try:
        req = parse_request(doc)
        check_timestamp(req.timestamp_s, service.clock(), service.config.timestamp_tolerance_s)
        if service.production or service.config.skill_id:
            check_skill_id(req.application_id, service.config.skill_id)
    except (EnvelopeError, VerificationError) as exc:
        return _alexa_reject(service, remote, str(exc))
    if not service.seen_requests.add(req.request_id):
        return _alexa_reject(service, remote, f"requestId {req.request_id!r} was seen already (replay)")
    identity = token_identity.token_id if token_identity else alexa_identity(req)
    actor = Actor(identity, "alexa", remote, f"POST /alexa {req.request_type} {req.request_id}")
    try:
        response = service.skill.handle(req, actor)
    except EnvelopeError as exc:
        return _alexa_reject(service, remote, str(exc))
    except DialogueError as exc:
        log.warning("POST /alexa %s: %s", req.request_type, exc.message)
        if exc.status == 503:  # say it: the operator must know the robot did not get the command
            return JSONResponse(speech_response(_UNREACHABLE, end_session=True))
        return JSONResponse(error_body("cannot handle", exc.message), status_code=exc.status)
    return JSONResponse(response)


def _alexa_reject(service: VoiceService, remote: str | None, reason: str, public: bool = True) -> JSONResponse:
    service.counters["alexa_rejected"] += 1
    log.warning("POST /alexa from %s rejected: %s", remote, reason)
    detail = reason if public or not service.production else "request verification failed"
    return JSONResponse(error_body("bad request", detail), status_code=400)


def _add_health(app: FastAPI, service: VoiceService) -> None:
    @app.get("/healthz", tags=["cell"], summary="liveness (no token needed)")
    async def healthz() -> JSONResponse:
        alive = service.poller_alive
        ok = alive is not False
        return JSONResponse({"ok": ok, "mode": service.config.mode, "poller_alive": alive},
                            status_code=200 if ok else 503)  # fmt: skip
