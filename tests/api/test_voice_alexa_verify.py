"""Amazon's request checks in production mode: a generated test chain, and the real Amazon-signed fixture."""

from __future__ import annotations

import base64
import datetime
import json

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes
from voice_kit import (
    CERT_URL,
    FIXTURES,
    OPERATOR,
    SKILL_ID,
    DictFetcher,
    FakeClock,
    alexa_body,
    auth,
    intent,
    make_cell,
    signed_post,
)

from cellctl.config import ConfigError
from cellctl.voice_api.verify import AlexaVerifier, VerificationError, check_cert_url


def _cell(pki, leaf=None, *, rogue=False, clock=None):
    chain = pki.chain_pem(leaf if leaf is not None else pki.leaf(), rogue=rogue)
    fetcher = DictFetcher({CERT_URL: chain})
    cell = make_cell(mode="production", trust_roots=[pki.root], cert_fetcher=fetcher, clock=clock)
    return cell, fetcher


def _nothing_happened(cell):
    assert not cell.link.voice_inputs and not cell.link.loop_commands
    assert cell.service.manager.list_conversations() == []


# ------------------------------------------------------------------ certificate URL rules (alexa.md §4.3)
@pytest.mark.parametrize(
    ("url", "valid"),
    [
        ("https://s3.amazonaws.com/echo.api/echo-api-cert.pem", True),
        ("https://s3.amazonaws.com:443/echo.api/echo-api-cert.pem", True),
        ("https://s3.amazonaws.com/echo.api/../echo.api/echo-api-cert.pem", True),
        ("HTTPS://S3.AMAZONAWS.COM/echo.api/echo-api-cert.pem", True),
        ("http://s3.amazonaws.com/echo.api/echo-api-cert.pem", False),
        ("https://notamazon.com/echo.api/echo-api-cert.pem", False),
        ("https://s3.amazonaws.com/EcHo.aPi/echo-api-cert.pem", False),
        ("https://s3.amazonaws.com/invalid.path/echo-api-cert.pem", False),
        ("https://s3.amazonaws.com/echo.api/../invalid.path/echo-api-cert.pem", False),
        ("https://s3.amazonaws.com:563/echo.api/echo-api-cert.pem", False),
        ("https://s3.amazonaws.com@evil.example/echo.api/echo-api-cert.pem", False),
        ("https://evil.example/s3.amazonaws.com/echo.api/x.pem", False),
        ("https://s3.amazonaws.com/echo.api/%2e%2e/other-bucket/x.pem", False),
        ("https://s3.amazonaws.com:notaport/echo.api/x.pem", False),
        ("", False),
    ],
)
def test_cert_url_vectors(url: str, valid: bool):
    if valid:
        assert check_cert_url(url).startswith("https://s3.amazonaws.com/echo.api/")
    else:
        with pytest.raises(VerificationError):
            check_cert_url(url)


# ------------------------------------------------------------------ positive
def test_signed_request_is_accepted_and_the_chain_is_cached(pki):
    cell, fetcher = _cell(pki)
    for _ in range(3):
        response = signed_post(cell.client, pki, alexa_body(intent("UserMovedIntent"), cell.clock))
        assert response.status_code == 200, response.text
    assert fetcher.calls == [CERT_URL]  # fetched once, then served from the cache
    assert [v.command.name for v in cell.link.voice_inputs] == ["USER_MOVED"] * 3
    assert [c.kind for c in cell.link.loop_commands] == ["recheck"] * 3


def test_equivalent_cert_urls_share_one_cache_entry(pki):
    cell, fetcher = _cell(pki)
    for url in (CERT_URL, CERT_URL.replace("s3.amazonaws.com", "S3.AMAZONAWS.COM:443"),
                CERT_URL.replace("/echo.api/", "/echo.api/../echo.api/")):  # fmt: skip
        assert (
            signed_post(cell.client, pki, alexa_body(intent("AMAZON.HelpIntent"), cell.clock), url=url).status_code
            == 200
        )
    assert fetcher.calls == [CERT_URL]


def test_header_names_are_case_insensitive(pki):
    cell, _ = _cell(pki)
    raw = json.dumps(alexa_body(intent("AMAZON.HelpIntent"), cell.clock)).encode()
    headers = {"content-type": "application/json", "signaturecertchainurl": CERT_URL, "SIGNATURE-256": pki.sign(raw)}
    response = cell.client.post("/alexa", content=raw, headers=headers)
    assert response.status_code == 200


def test_expired_cached_chain_is_refetched_and_rejected(pki):
    clock = FakeClock()
    cell, fetcher = _cell(pki, pki.leaf(valid_to_days=1.0), clock=clock)
    assert signed_post(cell.client, pki, alexa_body(intent("AMAZON.HelpIntent"), clock)).status_code == 200
    clock.advance(2 * 86400.0)
    assert signed_post(cell.client, pki, alexa_body(intent("AMAZON.HelpIntent"), clock)).status_code == 400
    assert len(fetcher.calls) == 2


# ------------------------------------------------------------------ negative
def test_tampered_body_is_rejected(pki):
    cell, _ = _cell(pki)
    response = signed_post(cell.client, pki, alexa_body(intent("UserMovedIntent"), cell.clock), tamper=True)
    assert response.status_code == 400
    assert response.json()["detail"] == "request verification failed"  # reasons go to the log only
    _nothing_happened(cell)


@pytest.mark.parametrize(
    "url",
    [
        "https://notamazon.com/echo.api/echo-api-cert-test.pem",
        "https://s3.amazonaws.com/invalid.path/echo-api-cert-test.pem",
        "https://s3.amazonaws.com:563/echo.api/echo-api-cert-test.pem",
        "http://s3.amazonaws.com/echo.api/echo-api-cert-test.pem",
    ],
)
def test_bad_cert_urls_are_rejected_without_a_fetch(pki, url):
    cell, fetcher = _cell(pki)
    fetcher.chains[url] = fetcher.chains[CERT_URL]  # even if that URL would serve a good chain
    response = signed_post(cell.client, pki, alexa_body(intent("UserMovedIntent"), cell.clock), url=url)
    assert response.status_code == 400
    assert fetcher.calls == []
    _nothing_happened(cell)


@pytest.mark.parametrize(
    ("leaf_args", "reason"),
    [
        ({"valid_from_days": -30.0, "valid_to_days": -1.0}, "expired"),
        ({"valid_from_days": 1.0, "valid_to_days": 30.0}, "not valid before"),
        ({"san": "echo-api.example.com"}, "not issued for echo-api.amazon.com"),
        ({"rogue": True}, "does not chain to a trusted root"),
    ],
)
def test_bad_certificates_are_rejected(pki, caplog, leaf_args, reason):
    rogue = leaf_args.get("rogue", False)
    cell, _ = _cell(pki, pki.leaf(**leaf_args), rogue=rogue)
    with caplog.at_level("WARNING"):
        response = signed_post(cell.client, pki, alexa_body(intent("UserMovedIntent"), cell.clock))
    assert response.status_code == 400
    assert reason in caplog.text
    _nothing_happened(cell)


@pytest.mark.parametrize("skew_s", [-151.0, 151.0, 3600.0])
def test_timestamp_outside_150_s_is_rejected(pki, skew_s):
    cell, _ = _cell(pki)
    body = alexa_body(intent("UserMovedIntent"), FakeClock(cell.clock() + skew_s))
    response = signed_post(cell.client, pki, body)
    assert response.status_code == 400
    assert "timestamp" in response.json()["detail"]
    _nothing_happened(cell)


def test_timestamp_inside_the_window_is_accepted(pki):
    cell, _ = _cell(pki)
    body = alexa_body(intent("AMAZON.HelpIntent"), FakeClock(cell.clock() - 149.0))
    assert signed_post(cell.client, pki, body).status_code == 200


@pytest.mark.parametrize("app_id", ["amzn1.ask.skill.someone-else", None])
def test_wrong_or_missing_skill_id_is_rejected(pki, app_id):
    cell, _ = _cell(pki)
    body = alexa_body(intent("UserMovedIntent"), cell.clock, app_id=app_id or "")
    if app_id is None:
        body["context"]["System"].pop("application")
        body["session"].pop("application")
    response = signed_post(cell.client, pki, body)
    assert response.status_code == 400
    _nothing_happened(cell)


def test_skill_id_falls_back_to_the_session_application(pki):
    cell, _ = _cell(pki)
    body = alexa_body(intent("AMAZON.HelpIntent"), cell.clock)
    body["context"]["System"].pop("application")
    assert signed_post(cell.client, pki, body).status_code == 200


@pytest.mark.parametrize(
    "headers",
    [
        {"Signature-256": ""},
        {"SignatureCertChainUrl": ""},
        {"Signature-256": "not base64 !!!"},
        {"Signature-256": base64.b64encode(b"\x00" * 256).decode()},
    ],
)
def test_missing_or_broken_signature_headers_are_rejected(pki, headers):
    cell, _ = _cell(pki)
    response = signed_post(cell.client, pki, alexa_body(intent("UserMovedIntent"), cell.clock), headers=headers)
    assert response.status_code == 400
    _nothing_happened(cell)


def test_a_legacy_sha1_signature_header_alone_is_not_enough(pki):
    cell, _ = _cell(pki)
    raw = json.dumps(alexa_body(intent("UserMovedIntent"), cell.clock)).encode()
    response = cell.client.post("/alexa", content=raw, headers={
        "Content-Type": "application/json", "SignatureCertChainUrl": CERT_URL,
        "Signature": pki.sign(raw, hashes.SHA1())})  # fmt: skip
    assert response.status_code == 400
    _nothing_happened(cell)


def test_a_replayed_request_is_rejected(pki):
    cell, _ = _cell(pki)
    raw = json.dumps(alexa_body(intent("UserMovedIntent"), cell.clock)).encode()
    assert signed_post(cell.client, pki, raw).status_code == 200
    assert signed_post(cell.client, pki, raw).status_code == 400
    assert len(cell.link.voice_inputs) == 1


def test_a_bearer_token_does_not_replace_the_signature_in_production(pki):
    cell, _ = _cell(pki)
    response = cell.client.post(
        "/alexa", json=alexa_body(intent("UserMovedIntent"), cell.clock), headers=auth(OPERATOR)
    )
    assert response.status_code == 400
    _nothing_happened(cell)


def test_production_mode_requires_a_skill_id():
    from voice_kit import config

    from cellctl.cell_link import LocalCellLink
    from cellctl.voice_api.app import create_app

    with pytest.raises(ConfigError, match="voice.skill_id"):
        create_app(config(mode="production"), LocalCellLink(), tokens={})


# ------------------------------------------------------------------ the real Amazon-signed request
SIGNED = FIXTURES / "signed"


def _amazon():
    vector = json.loads((SIGNED / "vector.json").read_text())
    certs = x509.load_pem_x509_certificates((SIGNED / "cert.pem").read_bytes())
    at = datetime.datetime.fromisoformat(vector["valid_at_utc"]).timestamp()
    return vector, certs, at


def _amazon_verifier(at_s: float, anchor):
    vector, _certs, _ = _amazon()
    pem = (SIGNED / "cert.pem").read_bytes()
    return AlexaVerifier(skill_id=SKILL_ID, trust_roots=[anchor], fetcher=DictFetcher({vector["cert_chain_url"]: pem}),
                         clock=FakeClock(at_s))  # fmt: skip


@pytest.mark.parametrize("anchor_index", [2, 3], ids=["Amazon Root CA 1", "Starfield Services G2"])
def test_real_amazon_chain_validates_at_the_request_time(anchor_index):
    vector, certs, at = _amazon()
    verifier = _amazon_verifier(at, certs[anchor_index])
    chain = verifier.load_chain(check_cert_url(vector["cert_chain_url"]))
    body = (SIGNED / "body.json").read_bytes()
    assert len(body) == 8556
    signature = base64.b64decode(vector["signature_b64"])
    verifier.verify_signature(chain, signature, body, hashes.SHA1())  # Amazon's legacy SHA-1 signature
    with pytest.raises(VerificationError):
        verifier.verify_signature(chain, signature, body)  # it is not a SHA-256 signature
    with pytest.raises(VerificationError):
        verifier.verify_signature(chain, signature, body + b"\n", hashes.SHA1())
    verifier.check_timestamp(datetime.datetime.fromisoformat(vector["request_timestamp"]).timestamp())


def test_real_amazon_chain_is_rejected_after_it_expired_and_the_timestamp_is_stale():
    vector, certs, at = _amazon()
    late = _amazon_verifier(datetime.datetime(2020, 5, 16, tzinfo=datetime.UTC).timestamp(), certs[2])
    with pytest.raises(VerificationError, match="expired"):
        late.load_chain(check_cert_url(vector["cert_chain_url"]))
    stale = _amazon_verifier(at + 151.0, certs[2])
    with pytest.raises(VerificationError, match="timestamp"):
        stale.check_timestamp(at)


def test_real_amazon_request_over_http_needs_signature_256():
    """The vector predates Signature-256: the webhook rejects it both under its own and under the new header."""
    vector, certs, at = _amazon()
    body = (SIGNED / "body.json").read_bytes()
    fetcher = DictFetcher({check_cert_url(vector["cert_chain_url"]): (SIGNED / "cert.pem").read_bytes()})
    cell = make_cell(mode="production", trust_roots=[certs[2]], cert_fetcher=fetcher, clock=FakeClock(at),
                     voice={"skill_id": "amzn1.ask.skill.placeholder"})  # fmt: skip
    base = {"Content-Type": "application/json", "SignatureCertChainUrl": vector["cert_chain_url"]}
    legacy = cell.client.post("/alexa", content=body, headers={**base, "Signature": vector["signature_b64"]})
    assert legacy.status_code == 400
    as_sha256 = cell.client.post("/alexa", content=body, headers={**base, "Signature-256": vector["signature_b64"]})
    assert as_sha256.status_code == 400
    assert fetcher.calls == [check_cert_url(vector["cert_chain_url"])]  # the chain itself was fine
