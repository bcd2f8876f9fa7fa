"""Verifying that a webhook request comes from Alexa (reference/alexa.md §4.2, §4.6).

Done with the ``cryptography`` package (the ASK SDK's verifier does not import on current
OpenSSL): the ``SignatureCertChainUrl`` rules, the PEM chain fetched once and cached until the
leaf expires, path validation to a trusted root with the SAN ``echo-api.amazon.com`` at the
current (injectable) time, then RSA PKCS#1 v1.5 / SHA-256 (``Signature-256``) over the raw body;
after parsing, the 150 s timestamp window and the skill id. Every failure raises
:class:`VerificationError` whose message is the reason (logged; the client only gets HTTP 400).

The trust store and the certificate fetcher are parameters, so tests run offline with their own
CA and a frozen clock.
"""

from __future__ import annotations

import base64
import binascii
import collections
import datetime
import logging
import posixpath
import re
import ssl
import threading
import urllib.error
import urllib.parse
import urllib.request
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric import padding, rsa
from cryptography.x509.verification import PolicyBuilder, Store
from cryptography.x509.verification import VerificationError as X509VerificationError

log = logging.getLogger(__name__)

CERT_HOST = "s3.amazonaws.com"
CERT_PATH_PREFIX = "/echo.api/"
SIGNING_SAN = "echo-api.amazon.com"
SIGNATURE_HEADER = "Signature-256"
CERT_URL_HEADER = "SignatureCertChainUrl"
MAX_CHAIN_BYTES = 64 * 1024
TIMESTAMP_TOLERANCE_S = 150.0

Fetcher = Callable[[str], bytes]


class VerificationError(Exception):
    """A request failed one of Amazon's checks; the message is the reason for the log."""


# ------------------------------------------------------------------------------- the URL
def check_cert_url(url: str | None) -> str:
    """Validate a ``SignatureCertChainUrl`` and return its normalised form (the cache key)."""
    if not url or not url.strip():
        raise VerificationError(f"missing {CERT_URL_HEADER} header")
    try:
        parts = urllib.parse.urlsplit(url.strip())
        port = parts.port
    except ValueError as exc:
        raise VerificationError(f"certificate URL is malformed: {exc}") from None
    if parts.scheme.lower() != "https":
        raise VerificationError(f"certificate URL scheme must be https, got {parts.scheme!r}")
    if (parts.hostname or "").lower() != CERT_HOST or parts.username is not None or parts.password is not None:
        raise VerificationError(f"certificate URL host must be {CERT_HOST}, got {parts.hostname!r}")
    if port is not None and port != 443:
        raise VerificationError(f"certificate URL port must be 443, got {port}")
    if "%" in parts.path or "\\" in parts.path:
        raise VerificationError("certificate URL path must not contain escapes or backslashes")
    path = posixpath.normpath(parts.path) if parts.path else ""
    if not path.startswith(CERT_PATH_PREFIX) or path.startswith("//"):
        raise VerificationError(f"certificate URL path must start with {CERT_PATH_PREFIX}, got {parts.path!r}")
    return f"https://{CERT_HOST}{path}"


# ------------------------------------------------------------------------------- trust + fetch
def load_trust_roots(path: str = "") -> list[x509.Certificate]:
    """Root certificates from a PEM bundle; ``""`` = certifi if installed, else the OS bundle."""
    candidates: list[str] = [path] if path else []
    if not path:
        try:
            import certifi

            candidates.append(certifi.where())
        except ImportError:
            pass
        defaults = ssl.get_default_verify_paths()
        candidates += [p for p in (defaults.cafile, defaults.openssl_cafile) if p]
        candidates.append("/etc/ssl/certs/ca-certificates.crt")
    for candidate in candidates:
        file = Path(candidate)
        if file.is_file():
            roots = _load_pem_bundle(file.read_bytes())
            if roots:
                return roots
        elif path:
            raise FileNotFoundError(f"voice.trust_store_path: {path} is not a file")
    raise FileNotFoundError("no trust store found: set voice.trust_store_path to a PEM bundle of root certificates")


def _load_pem_bundle(data: bytes) -> list[x509.Certificate]:
    blocks = re.findall(rb"-----BEGIN CERTIFICATE-----.+?-----END CERTIFICATE-----", data, re.DOTALL)
    roots = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for block in blocks:
            try:
                roots.append(x509.load_pem_x509_certificate(block))
            except ValueError:
                continue
    return roots


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    def redirect_request(self, *args: Any, **kwargs: Any) -> None:
        return None


class UrlFetcher:
    """Fetch a certificate chain over HTTPS with a timeout, a size cap and no redirects (blocking)."""

    def __init__(self, timeout_s: float = 5.0, max_bytes: int = MAX_CHAIN_BYTES) -> None:
        self.timeout_s = timeout_s
        self.max_bytes = max_bytes
        self._opener = urllib.request.build_opener(_NoRedirect())

    def __call__(self, url: str) -> bytes:
        try:
            with self._opener.open(url, timeout=self.timeout_s) as response:
                data = response.read(self.max_bytes + 1)
        except (urllib.error.URLError, OSError, ValueError) as exc:
            raise VerificationError(f"cannot fetch certificate chain {url}: {exc}") from None
        if len(data) > self.max_bytes:
            raise VerificationError(f"certificate chain {url} is larger than {self.max_bytes} bytes")
        return data


# ------------------------------------------------------------------------------- the verifier
@dataclass(frozen=True)
class TrustedChain:
    url: str
    leaf: x509.Certificate
    not_before_s: float
    not_after_s: float


class AlexaVerifier:
    """Amazon's request checks. ``clock`` returns Unix seconds (frozen in tests)."""

    def __init__(
        self,
        *,
        skill_id: str,
        trust_roots: Sequence[x509.Certificate],
        fetcher: Fetcher,
        clock: Callable[[], float],
        tolerance_s: float = TIMESTAMP_TOLERANCE_S,
        cache_size: int = 16,
    ) -> None:
        if not trust_roots:
            raise ValueError("the Alexa verifier needs at least one trusted root certificate")
        self.skill_id = skill_id
        self._store = Store(list(trust_roots))
        self._fetcher = fetcher
        self._clock = clock
        self.tolerance_s = min(float(tolerance_s), TIMESTAMP_TOLERANCE_S)
        self._cache: collections.OrderedDict[str, TrustedChain] = collections.OrderedDict()
        self._cache_size = cache_size
        self._lock = threading.Lock()
        self.fetches = 0

    # -- signature (before parsing) ----------------------------------------------------
    def cached_chain(self, url: str) -> TrustedChain | None:
        """The cached chain for a normalised URL if it is still valid now."""
        now = self._clock()
        with self._lock:
            chain = self._cache.get(url)
            if chain is None:
                return None
            if not chain.not_before_s <= now <= chain.not_after_s:
                del self._cache[url]
                return None
            self._cache.move_to_end(url)
            return chain

    def load_chain(self, url: str) -> TrustedChain:
        """Fetch (blocking), validate and cache the chain of a normalised URL."""
        self.fetches += 1
        data = self._fetcher(url)
        if len(data) > MAX_CHAIN_BYTES:
            raise VerificationError(f"certificate chain {url} is larger than {MAX_CHAIN_BYTES} bytes")
        chain = self.validate_chain(url, data)
        with self._lock:
            self._cache[url] = chain
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        return chain

    def validate_chain(self, url: str, pem: bytes) -> TrustedChain:
        """Leaf validity now, SAN ``echo-api.amazon.com``, and a path to a trusted root."""
        try:
            certs = x509.load_pem_x509_certificates(pem)
        except ValueError as exc:
            raise VerificationError(f"certificate chain {url} is not PEM: {exc}") from None
        leaf, intermediates = certs[0], certs[1:]
        now = self._clock()
        not_before, not_after = leaf.not_valid_before_utc.timestamp(), leaf.not_valid_after_utc.timestamp()
        if now < not_before:
            raise VerificationError(f"signing certificate is not valid before {leaf.not_valid_before_utc.isoformat()}")
        if now > not_after:
            raise VerificationError(f"signing certificate expired at {leaf.not_valid_after_utc.isoformat()}")
        if SIGNING_SAN not in _dns_names(leaf):
            raise VerificationError(f"signing certificate is not issued for {SIGNING_SAN} (SAN: {_dns_names(leaf)})")
        at = datetime.datetime.fromtimestamp(now, tz=datetime.UTC)
        verifier = PolicyBuilder().store(self._store).time(at).build_server_verifier(x509.DNSName(SIGNING_SAN))
        try:
            verifier.verify(leaf, intermediates)
        except X509VerificationError as exc:
            raise VerificationError(f"signing certificate does not chain to a trusted root: {exc}") from None
        if not isinstance(leaf.public_key(), rsa.RSAPublicKey):
            raise VerificationError("signing certificate does not hold an RSA key")
        return TrustedChain(url, leaf, not_before, not_after)

    @staticmethod
    def signature_inputs(headers: Mapping[str, str]) -> tuple[str, bytes]:
        """``(normalised cert URL, signature bytes)`` from the headers (case-insensitive mapping)."""
        url = check_cert_url(headers.get(CERT_URL_HEADER))
        raw = (headers.get(SIGNATURE_HEADER) or "").strip()
        if not raw:
            raise VerificationError(f"missing {SIGNATURE_HEADER} header")
        try:
            signature = base64.b64decode(raw, validate=True)
        except (binascii.Error, ValueError):
            raise VerificationError(f"{SIGNATURE_HEADER} is not base64") from None
        return url, signature

    @staticmethod
    def verify_signature(chain: TrustedChain, signature: bytes, body: bytes,
                         algorithm: hashes.HashAlgorithm | None = None) -> None:  # fmt: skip
        """RSA PKCS#1 v1.5 over the exact body bytes (SHA-256 unless told otherwise)."""
        key = chain.leaf.public_key()
        assert isinstance(key, rsa.RSAPublicKey)
        try:
            key.verify(signature, body, padding.PKCS1v15(), algorithm or hashes.SHA256())
        except InvalidSignature:
            raise VerificationError("signature does not match the body") from None

    def verify_request(self, headers: Mapping[str, str], body: bytes) -> TrustedChain:
        """All the pre-parse checks, synchronously (fetches on a cache miss)."""
        url, signature = self.signature_inputs(headers)
        chain = self.cached_chain(url) or self.load_chain(url)
        self.verify_signature(chain, signature, body)
        return chain

    # -- after parsing -------------------------------------------------------------------
    def check_timestamp(self, timestamp_s: float) -> None:
        check_timestamp(timestamp_s, self._clock(), self.tolerance_s)

    def check_skill_id(self, application_id: str | None) -> None:
        check_skill_id(application_id, self.skill_id)


def check_timestamp(timestamp_s: float, now_s: float, tolerance_s: float) -> None:
    skew = abs(now_s - timestamp_s)
    if skew > tolerance_s:
        raise VerificationError(f"request timestamp is {skew:.0f} s from the server clock (limit {tolerance_s:g} s)")


def check_skill_id(application_id: str | None, skill_id: str) -> None:
    if not application_id:
        raise VerificationError("request carries no application id")
    if application_id != skill_id:
        raise VerificationError(f"skill id {application_id!r} is not the configured voice.skill_id")


def _dns_names(cert: x509.Certificate) -> list[str]:
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return []
    return [name.lower() for name in san.get_values_for_type(x509.DNSName)]
