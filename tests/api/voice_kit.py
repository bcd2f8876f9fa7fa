"""Helpers for the voice API tests: tokens, a settable clock, Alexa envelopes, a test PKI, a live server."""

from __future__ import annotations

import base64
import contextlib
import datetime
import json
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric import padding, rsa
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from fastapi.testclient import TestClient

from cellctl.cell_link import LocalCellLink
from cellctl.config import CellConfig, parse_config
from cellctl.messages import PredictorWarning
from cellctl.voice_api.app import create_app
from cellctl.voice_api.verify import VerificationError

FIXTURES = Path(__file__).parent / "fixtures" / "alexa"
VIEWER = "viewer-token-0123456789"
OPERATOR = "operator-token-0123456789"
CONTROLLER = "controller-token-0123456789"
TOKENS = {VIEWER: {"viewer"}, OPERATOR: {"operator"}, CONTROLLER: {"controller"}}
SKILL_ID = "amzn1.ask.skill.test-cell-0001"
CERT_URL = "https://s3.amazonaws.com/echo.api/echo-api-cert-test.pem"
T0 = 1_715_163_335.0  # 2024-05-08T10:15:35Z
BASE = "http://127.0.0.1"


def auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


class FakeClock:
    def __init__(self, t: float = T0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt_s: float) -> None:
        self.t += dt_s


def iso(t_s: float) -> str:
    return datetime.datetime.fromtimestamp(t_s, tz=datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def config(**voice: Any) -> CellConfig:
    return parse_config({"voice": voice}) if voice else CellConfig()


@dataclass
class Cell:
    client: TestClient
    link: LocalCellLink
    clock: FakeClock
    app: Any

    @property
    def service(self) -> Any:
        return self.app.state.voice

    def poll(self) -> None:
        self.service.poll_once()

    def forget(self, t_s: float) -> None:
        """Reuse this cell for an unrelated request set: empty the link, forget request ids, set the clock."""
        from cellctl.voice_api.replay import SeenIds

        for queue in (self.link.loop_commands, self.link.voice_inputs, self.link.gesture_events):
            queue.clear()
        self.service.seen_requests = SeenIds(self.service.config.replay_window_s, self.clock)
        self.clock.t = t_s


def make_cell(
    *, mode: str = "local", voice: dict[str, Any] | None = None, clock: FakeClock | None = None,
    link: LocalCellLink | None = None, **kwargs: Any,
) -> Cell:  # fmt: skip
    """An app on a LocalCellLink, with a TestClient (not started: no background poller unless used as context)."""
    settings = {"mode": mode, **(voice or {})}
    if mode == "production":
        settings.setdefault("skill_id", SKILL_ID)
    clock = clock or FakeClock()
    link = link or LocalCellLink()
    kwargs.setdefault("tokens", TOKENS)
    kwargs.setdefault("start_poller", False)
    app = create_app(config(**settings), link, clock=clock, **kwargs)
    return Cell(TestClient(app, base_url=BASE), link, clock, app)


def warning(trajectory_id: int = 17, text: str = "I need to pass, can you move?") -> PredictorWarning:
    return PredictorWarning(trajectory_id=trajectory_id, t_rem_s=8.0, t_virt_s=11.0, seconds_lost=3.0,
                            slowdown_in_s=2.0, s_slowdown=0.4, min_alpha=0.2, robot_part="forearm",
                            human_part="torso", near_area="left", min_separation_m=0.4, human_model="static",
                            suggested_action="ask_to_move", text=text)  # fmt: skip


# -------------------------------------------------------------------------- Alexa envelopes
def alexa_body(
    request: dict[str, Any], clock: FakeClock, *, session_id: str | None = "amzn1.echo-api.session.test-1",
    app_id: str = SKILL_ID, attributes: dict[str, Any] | None = None, new: bool = False,
    user_id: str = "amzn1.ask.account.operator-1",
) -> dict[str, Any]:  # fmt: skip
    request = {"requestId": f"amzn1.echo-api.request.{uuid.uuid4()}", "timestamp": iso(clock()), "locale": "en-US",
               **request}  # fmt: skip
    body: dict[str, Any] = {
        "version": "1.0",
        "context": {"System": {"application": {"applicationId": app_id}, "user": {"userId": user_id},
                               "device": {"deviceId": "amzn1.ask.device.echo-1", "supportedInterfaces": {}}}},
        "request": request,
    }  # fmt: skip
    if session_id is not None:
        body["session"] = {"new": new, "sessionId": session_id, "application": {"applicationId": app_id},
                           "attributes": attributes or {}, "user": {"userId": user_id}}  # fmt: skip
    return body


def intent(name: str, slots: dict[str, str] | None = None, confirmation: str = "NONE") -> dict[str, Any]:
    slot_objs = {k: {"name": k, "value": v, "confirmationStatus": "NONE"} for k, v in (slots or {}).items()}
    return {"type": "IntentRequest", "dialogState": "COMPLETED",
            "intent": {"name": name, "confirmationStatus": confirmation, "slots": slot_objs}}  # fmt: skip


def launch() -> dict[str, Any]:
    return {"type": "LaunchRequest"}


def session_ended(reason: str = "USER_INITIATED") -> dict[str, Any]:
    return {"type": "SessionEndedRequest", "reason": reason}


def api_invoked(name: str, arguments: dict[str, Any] | None = None) -> dict[str, Any]:
    args = arguments or {}
    return {"type": "Dialog.API.Invoked",
            "apiRequest": {"name": name, "arguments": args,
                           "slots": {k: {"type": "Simple", "value": str(v)} for k, v in args.items()}}}  # fmt: skip


def speech_of(response: dict[str, Any]) -> str:
    out = response["response"]["outputSpeech"]
    return out.get("text") or out.get("ssml", "")


# -------------------------------------------------------------------------- a test PKI
def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "cellctl test"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])  # fmt: skip


def _key() -> rsa.RSAPrivateKey:
    return rsa.generate_private_key(public_exponent=65537, key_size=2048)


def _ca(cn: str, key: rsa.RSAPrivateKey, issuer: x509.Certificate | None, issuer_key: rsa.RSAPrivateKey | None,
        now: datetime.datetime) -> x509.Certificate:  # fmt: skip
    signer_key = issuer_key or key
    builder = (
        x509.CertificateBuilder()
        .subject_name(_name(cn))
        .issuer_name(issuer.subject if issuer else _name(cn))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(days=3650))
        .not_valid_after(now + datetime.timedelta(days=3650))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None if issuer is None else 0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=False,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )  # fmt: skip
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(signer_key.public_key()), critical=False)
    )
    return builder.sign(signer_key, hashes.SHA256())


@dataclass
class TestPki:
    root: x509.Certificate
    root_key: rsa.RSAPrivateKey
    inter: x509.Certificate
    inter_key: rsa.RSAPrivateKey
    leaf_key: rsa.RSAPrivateKey
    rogue_root: x509.Certificate
    rogue_key: rsa.RSAPrivateKey
    now: datetime.datetime

    def leaf(self, *, san: str = "echo-api.amazon.com", valid_from_days: float = -1.0, valid_to_days: float = 30.0,
             rogue: bool = False) -> x509.Certificate:  # fmt: skip
        issuer, issuer_key = (self.rogue_root, self.rogue_key) if rogue else (self.inter, self.inter_key)
        return (
            x509.CertificateBuilder()
            .subject_name(_name(san))
            .issuer_name(issuer.subject)
            .public_key(self.leaf_key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(self.now + datetime.timedelta(days=valid_from_days))
            .not_valid_after(self.now + datetime.timedelta(days=valid_to_days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(
                x509.KeyUsage(
                    digital_signature=True,
                    content_commitment=False,
                    key_encipherment=True,
                    data_encipherment=False,
                    key_agreement=False,
                    key_cert_sign=False,
                    crl_sign=False,
                    encipher_only=False,
                    decipher_only=False,
                ),
                critical=True,
            )  # fmt: skip
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
            .add_extension(x509.SubjectAlternativeName([x509.DNSName(san)]), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(self.leaf_key.public_key()), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(issuer_key.public_key()), critical=False)
            .sign(issuer_key, hashes.SHA256())
        )

    def chain_pem(self, leaf: x509.Certificate, rogue: bool = False) -> bytes:
        from cryptography.hazmat.primitives.serialization import Encoding

        parts = [leaf] if rogue else [leaf, self.inter]
        return b"".join(c.public_bytes(Encoding.PEM) for c in parts)

    def sign(self, body: bytes, algorithm: hashes.HashAlgorithm | None = None) -> str:
        signature = self.leaf_key.sign(body, padding.PKCS1v15(), algorithm or hashes.SHA256())
        return base64.b64encode(signature).decode()


def make_pki(now_s: float = T0) -> TestPki:
    now = datetime.datetime.fromtimestamp(now_s, tz=datetime.UTC)
    root_key, inter_key, rogue_key = _key(), _key(), _key()
    root = _ca("cellctl test root", root_key, None, None, now)
    inter = _ca("cellctl test intermediate", inter_key, root, root_key, now)
    rogue = _ca("rogue root", rogue_key, None, None, now)
    return TestPki(root, root_key, inter, inter_key, _key(), rogue, rogue_key, now)


class DictFetcher:
    """An offline certificate fetcher: URL -> PEM bytes; counts the fetches."""

    def __init__(self, chains: dict[str, bytes] | None = None) -> None:
        self.chains = dict(chains or {})
        self.calls: list[str] = []

    def __call__(self, url: str) -> bytes:
        self.calls.append(url)
        if url not in self.chains:
            raise VerificationError(f"test fetcher has no chain for {url}")
        return self.chains[url]


def signed_post(client: TestClient, pki: TestPki, body: dict[str, Any] | bytes, *, url: str = CERT_URL,
                tamper: bool = False, headers: dict[str, str] | None = None) -> Any:  # fmt: skip
    raw = body if isinstance(body, bytes) else json.dumps(body).encode()
    signature = pki.sign(raw)
    if tamper:
        raw = raw.replace(b'"version"', b'"version" ', 1)
    sent = {"Content-Type": "application/json;charset=UTF-8", "SignatureCertChainUrl": url, "Signature-256": signature}
    sent.update(headers or {})
    return client.post("/alexa", content=raw, headers=sent)


# -------------------------------------------------------------------------- a live server
@contextlib.contextmanager
def live_server(app: Any) -> Iterator[str]:
    """Serve ``app`` with uvicorn on 127.0.0.1 and an ephemeral port; yields the base URL."""
    import uvicorn

    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)  # so asyncio sets TCP_NODELAY
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", timeout_graceful_shutdown=1, lifespan="on"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30.0
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.01)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(10.0)
        sock.close()
