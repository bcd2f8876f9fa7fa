"""Who may call the voice API, from where, how often and how much.

- Bearer tokens with scopes ``viewer`` (read), ``operator`` (talk, answer, command) and
  ``controller`` (create and cancel prompts: the robot side). ``operator`` and ``controller``
  imply ``viewer``; ``controller`` does not imply ``operator`` (the robot does not answer itself).
  Stop and pause need only *some* valid token (more cautious needs no strong authentication).
- Tokens come from the environment only: ``$CELLCTL_TOKENS`` = ``"TOKEN=scope,scope;TOKEN2=scope"``
  and/or a file named by ``$CELLCTL_TOKEN_FILE`` with ``TOKEN scope,scope`` lines (``#`` comments).
  Only SHA-256 digests are kept; logs and the audit name a token by ``tok-`` + 8 hex digits.
- :class:`GuardMiddleware` (pure ASGI) checks the Host header against an allow-list (DNS
  rebinding), applies a per-client token-bucket rate limit, caps the body size and requires a
  JSON content type on bodies (with the bearer header, this blocks cross-site form posts).
"""

from __future__ import annotations

import collections
import hashlib
import json
import logging
import os
import re
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)

SCOPES = ("viewer", "operator", "controller")
_IMPLIED = {"viewer": {"viewer"}, "operator": {"operator", "viewer"}, "controller": {"controller", "viewer"}}
MIN_TOKEN_CHARS = 16
_TOKEN_RE = re.compile(r"^[A-Za-z0-9._~+/=-]+$")


class TokenError(ValueError):
    """A token definition is malformed (too short, bad characters, unknown scope)."""


@dataclass(frozen=True)
class Identity:
    token_id: str
    scopes: frozenset[str]

    def has(self, scope: str) -> bool:
        return scope in self.scopes


def token_id(token: str) -> str:
    return "tok-" + hashlib.sha256(token.encode()).hexdigest()[:8]


class TokenStore:
    """Bearer token -> :class:`Identity`, keyed by digest so no secret stays in memory as such."""

    def __init__(self, tokens: Mapping[str, Iterable[str]]) -> None:
        self._by_digest: dict[bytes, Identity] = {}
        for token, scopes in tokens.items():
            if not isinstance(token, str) or len(token) < MIN_TOKEN_CHARS or not _TOKEN_RE.match(token):
                raise TokenError(
                    f"token {token_id(str(token))}: a token needs at least {MIN_TOKEN_CHARS} characters "
                    "from A-Z a-z 0-9 . _ ~ + / = -"
                )
            scope_set = set(scopes)
            unknown = scope_set - set(SCOPES)
            if unknown or not scope_set:
                raise TokenError(f"token {token_id(token)}: scopes must be some of {', '.join(SCOPES)}, "
                                 f"got {sorted(scope_set) or 'none'}")  # fmt: skip
            implied: set[str] = set()
            for scope in scope_set:
                implied |= _IMPLIED[scope]
            self._by_digest[_digest(token)] = Identity(token_id(token), frozenset(implied))

    def __len__(self) -> int:
        return len(self._by_digest)

    def identify(self, token: str) -> Identity | None:
        return self._by_digest.get(_digest(token))

    def from_header(self, authorization: str | None) -> Identity | None:
        token = bearer_token(authorization)
        return self.identify(token) if token else None

    @classmethod
    def from_environment(cls, env_var: str, file_env_var: str, environ: Mapping[str, str] | None = None) -> TokenStore:
        environ = os.environ if environ is None else environ
        tokens: dict[str, set[str]] = {}
        spec = environ.get(env_var, "").strip()
        if spec:
            tokens.update(parse_token_spec(spec, source=f"${env_var}"))
        path = environ.get(file_env_var, "").strip()
        if path:
            try:
                text = open(path, encoding="utf-8").read()  # noqa: SIM115
            except OSError as exc:
                raise TokenError(f"${file_env_var}: cannot read token file {path}: {exc.strerror}") from None
            tokens.update(parse_token_file(text, source=path))
        return cls(tokens)


def parse_token_spec(spec: str, source: str = "tokens") -> dict[str, set[str]]:
    """``"TOKEN=scope,scope;TOKEN2=scope"`` (``;`` or whitespace between entries)."""
    tokens: dict[str, set[str]] = {}
    for n, entry in enumerate(e for e in re.split(r"[;\s]+", spec) if e):
        token, sep, scopes = entry.rpartition("=")
        if not sep or not token:
            raise TokenError(f"{source}: entry {n + 1} must look like TOKEN=scope[,scope]")
        tokens[token] = {s.strip() for s in scopes.split(",") if s.strip()}
    return tokens


def parse_token_file(text: str, source: str = "token file") -> dict[str, set[str]]:
    """Lines ``TOKEN scope[,scope]``; blank lines and ``#`` comments are ignored."""
    tokens: dict[str, set[str]] = {}
    for n, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) != 2:
            raise TokenError(f"{source}:{n}: expected 'TOKEN scope[,scope]'")
        tokens[parts[0]] = {s.strip() for s in parts[1].split(",") if s.strip()}
    return tokens


def bearer_token(authorization: str | None) -> str | None:
    if not authorization:
        return None
    scheme, _, value = authorization.partition(" ")
    if scheme.lower() != "bearer" or not value.strip():
        return None
    return value.strip()


def _digest(token: str) -> bytes:
    return hashlib.sha256(token.encode()).digest()


# ------------------------------------------------------------------------------- rate limit
class RateLimiter:
    """Token buckets per client key (bounded number of keys, least recently used dropped)."""

    def __init__(self, rate_per_s: float, burst: int, clock: Callable[[], float] = time.monotonic,
                 max_clients: int = 4096) -> None:  # fmt: skip
        self.rate_per_s = rate_per_s
        self.burst = float(burst)
        self._clock = clock
        self._max = max_clients
        self._buckets: collections.OrderedDict[str, tuple[float, float]] = collections.OrderedDict()
        self._lock = threading.Lock()
        self.rejected = 0

    def allow(self, key: str) -> tuple[bool, float]:
        """``(allowed, retry_after_s)``."""
        now = self._clock()
        with self._lock:
            level, last = self._buckets.pop(key, (self.burst, now))
            level = min(self.burst, level + (now - last) * self.rate_per_s)
            allowed = level >= 1.0
            if allowed:
                level -= 1.0
            else:
                self.rejected += 1
            self._buckets[key] = (level, now)
            while len(self._buckets) > self._max:
                self._buckets.popitem(last=False)
            return allowed, 0.0 if allowed else (1.0 - level) / self.rate_per_s


# ------------------------------------------------------------------------------- middleware
def normalize_host(host_header: str) -> str:
    """``"LocalHost:8080"`` -> ``"localhost"``; ``"[::1]:80"`` -> ``"::1"``."""
    host = host_header.strip().lower()
    if host.startswith("["):
        return host[1 : host.find("]")] if "]" in host else host
    if host.count(":") == 1:
        host = host.split(":", 1)[0]
    return host.rstrip(".")


class GuardMiddleware:
    """Host allow-list, rate limit, body-size cap and JSON content type, before any routing."""

    def __init__(self, app: Any, *, allowed_hosts: Iterable[str], max_body_bytes: int, limiter: RateLimiter,
                 tokens: TokenStore, exempt_paths: tuple[str, ...] = ("/healthz",)) -> None:  # fmt: skip
        self.app = app
        self.allowed_hosts = frozenset(normalize_host(h) for h in allowed_hosts)
        self.max_body_bytes = max_body_bytes
        self.limiter = limiter
        self.tokens = tokens
        self.exempt_paths = exempt_paths

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        host = normalize_host(headers.get("host", ""))
        if host not in self.allowed_hosts:
            log.warning("refused request for host %r (allowed: %s)", host, sorted(self.allowed_hosts))
            await _reply(send, 400, "host not allowed", f"Host {host!r} is not in voice.allowed_hosts")
            return
        identity = self.tokens.from_header(headers.get("authorization"))
        client = scope.get("client") or ("?", 0)
        key = identity.token_id if identity else f"ip:{client[0]}"
        if scope.get("path") not in self.exempt_paths:
            allowed, retry_s = self.limiter.allow(key)
            if not allowed:
                await _reply(send, 429, "rate limited", f"more than {self.limiter.rate_per_s:g} requests/s",
                             extra_headers=[(b"retry-after", str(max(1, round(retry_s))).encode())])  # fmt: skip
                return
        if scope["method"] in ("POST", "PUT", "PATCH", "DELETE"):
            body = await self._read_body(headers, receive, send)
            if body is None:
                return
            if body and not headers.get("content-type", "").lower().startswith("application/json"):
                await _reply(send, 415, "unsupported media type", "send the body as Content-Type: application/json")
                return
            receive = _replay(body, receive)
        await self.app(scope, receive, send)

    async def _read_body(self, headers: dict[str, str], receive: Callable, send: Callable) -> bytes | None:
        declared = headers.get("content-length")
        if declared is not None:
            if not declared.isdigit():
                await _reply(send, 400, "bad request", "Content-Length is not a number")
                return None
            if int(declared) > self.max_body_bytes:
                await _reply(send, 413, "body too large", f"bodies are limited to {self.max_body_bytes} bytes")
                return None
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return None
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_body_bytes:
                await _reply(send, 413, "body too large", f"bodies are limited to {self.max_body_bytes} bytes")
                return None
            chunks.append(chunk)
            if not message.get("more_body", False):
                return b"".join(chunks)


def _replay(body: bytes, original: Callable) -> Callable:
    """A ``receive`` that hands the already-read body to the app, then waits for the real disconnect."""
    sent = False

    async def receive() -> dict:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await original()

    return receive


async def _reply(send: Callable, status: int, error: str, detail: str,
                 extra_headers: list[tuple[bytes, bytes]] | None = None) -> None:  # fmt: skip
    body = json.dumps({"error": error, "detail": detail}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": status, "headers": headers + (extra_headers or [])})
    await send({"type": "http.response.body", "body": body})
