"""Latency of the voice API under a steady open-loop load on loopback.

Two phases against one uvicorn server in its own process (production mode, so /alexa runs the
full Amazon check with a test CA; the chain is fetched once, then served from the cache):

- ``alexa``: signed ``IntentRequest``s (PlaceObjectIntent) to ``POST /alexa``;
- ``rest``:  operator text messages to ``POST /v1/conversations/{id}/messages``.

Each phase sends ``--rate`` requests/s for ``--duration-s`` seconds over keep-alive connections.
Requests are scheduled in advance (open loop): latency is measured from the scheduled send time,
so a stalled server cannot hide its queueing (no coordinated omission). Bodies are signed before
the clock starts. The server's rate limit is raised for the run (the default is 100 requests/s
per client). Target: p99 <= 20 ms and no error.

    .venv/bin/python benchmarks/api.py --duration-s 30 --rate 200
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import datetime
import json
import multiprocessing
import os
import socket
import statistics
import sys
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

SKILL_ID = "amzn1.ask.skill.benchmark-0001"
CERT_URL = "https://s3.amazonaws.com/echo.api/echo-api-cert-bench.pem"
TOKEN = "benchmark-operator-token-000000"
TARGET_P99_MS = 20.0


# ------------------------------------------------------------------------------ the server process
def _serve(conn: Any, root_pem: bytes, chain_pem: bytes) -> None:
    import logging

    import uvicorn
    from cryptography import x509

    from cellctl.cell_link import LocalCellLink
    from cellctl.config import parse_config
    from cellctl.voice_api.app import create_app

    logging.basicConfig(level=logging.ERROR)
    config = parse_config({"voice": {"mode": "production", "skill_id": SKILL_ID, "rate_limit_per_s": 100_000.0,
                                     "rate_burst": 1_000_000}})  # fmt: skip
    app = create_app(config, LocalCellLink(), tokens={TOKEN: {"operator", "controller"}},
                     trust_roots=[x509.load_pem_x509_certificate(root_pem)],
                     cert_fetcher=lambda _url: chain_pem)  # fmt: skip
    # proto=IPPROTO_TCP matters: asyncio sets TCP_NODELAY only on sockets that say so, and uvicorn
    # writes headers and body separately (Nagle + delayed ACK would add ~40 ms to every response).
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(app, log_level="error", access_log=False, lifespan="on",
                                           timeout_keep_alive=120, timeout_graceful_shutdown=1))  # fmt: skip
    conn.send(sock.getsockname()[1])
    server.run(sockets=[sock])


# ------------------------------------------------------------------------------ a test PKI
def _pki() -> tuple[bytes, bytes, Any]:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import rsa
    from cryptography.hazmat.primitives.serialization import Encoding
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.UTC)
    root_key = rsa.generate_private_key(public_exponent=65537, key_size=2048)
    leaf_key = rsa.generate_private_key(public_exponent=65537, key_size=2048)
    root_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "benchmark root")])
    usage = dict(content_commitment=False, data_encipherment=False, key_agreement=False, encipher_only=False,
                 decipher_only=False)  # fmt: skip
    root = (
        x509.CertificateBuilder().subject_name(root_name).issuer_name(root_name).public_key(root_key.public_key())
        .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(days=1))
        .not_valid_after(now + datetime.timedelta(days=30))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=False, key_encipherment=False, key_cert_sign=True,
                                     crl_sign=True, **usage), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(root_key.public_key()), critical=False)
        .sign(root_key, hashes.SHA256())
    )  # fmt: skip
    leaf = (
        x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME,
                                                                             "echo-api.amazon.com")]))
        .issuer_name(root_name).public_key(leaf_key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(days=1)).not_valid_after(now + datetime.timedelta(days=7))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_encipherment=True, key_cert_sign=False,
                                     crl_sign=False, **usage), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .add_extension(x509.SubjectAlternativeName([x509.DNSName("echo-api.amazon.com")]), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(root_key.public_key()), critical=False)
        .sign(root_key, hashes.SHA256())
    )  # fmt: skip
    return root.public_bytes(Encoding.PEM), leaf.public_bytes(Encoding.PEM), leaf_key


# ------------------------------------------------------------------------------ requests
def _http(path: str, body: bytes, headers: dict[str, str]) -> bytes:
    head = [f"POST {path} HTTP/1.1", "Host: 127.0.0.1", "Content-Type: application/json",
            f"Content-Length: {len(body)}"] + [f"{k}: {v}" for k, v in headers.items()]  # fmt: skip
    return ("\r\n".join(head) + "\r\n\r\n").encode() + body


def alexa_requests(count: int, leaf_key: Any) -> list[bytes]:
    """Signed PlaceObjectIntent requests with fresh request ids and current timestamps."""
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import padding

    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    out = []
    for n in range(count):
        body = json.dumps({
            "version": "1.0",
            "session": {"new": False, "sessionId": f"amzn1.echo-api.session.bench-{n % 8}",
                        "application": {"applicationId": SKILL_ID}, "attributes": {},
                        "user": {"userId": "amzn1.ask.account.bench"}},
            "context": {"System": {"application": {"applicationId": SKILL_ID},
                                   "user": {"userId": "amzn1.ask.account.bench"}}},
            "request": {"type": "IntentRequest", "requestId": f"amzn1.echo-api.request.{uuid.uuid4()}",
                        "timestamp": stamp, "locale": "en-US",
                        "intent": {"name": "PlaceObjectIntent", "confirmationStatus": "NONE",
                                   "slots": {"area": {"name": "area", "value": "left"}}}},
        }).encode()  # fmt: skip
        signature = base64.b64encode(leaf_key.sign(body, padding.PKCS1v15(), hashes.SHA256())).decode()
        out.append(_http("/alexa", body, {"SignatureCertChainUrl": CERT_URL, "Signature-256": signature}))
    return out


def rest_requests(count: int, conversation_id: str) -> list[bytes]:
    texts = ["put it on the left", "wait thirty seconds", "what are you doing", "find another way"]
    path = f"/v1/conversations/{conversation_id}/messages"
    return [_http(path, json.dumps({"text": texts[n % len(texts)]}).encode(), {"Authorization": f"Bearer {TOKEN}"})
            for n in range(count)]  # fmt: skip


# ------------------------------------------------------------------------------ an open-loop client
@dataclass
class Result:
    name: str
    latencies_ms: list[float] = field(default_factory=list)
    service_ms: list[float] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    elapsed_s: float = 0.0
    server_cpu_s: float = float("nan")


def process_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (Linux /proc; NaN elsewhere)."""
    try:
        fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return float("nan")


class Connection:
    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer

    @classmethod
    async def open(cls, port: int) -> Connection:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        writer.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return cls(reader, writer)

    async def request(self, raw: bytes) -> tuple[int, bytes]:
        self.writer.write(raw)
        await self.writer.drain()
        head = await self.reader.readuntil(b"\r\n\r\n")
        lines = head.decode("latin-1").split("\r\n")
        status = int(lines[0].split()[1])
        fields = (h.partition(": ") for h in lines[1:])
        length = next((int(v) for k, _, v in fields if k.lower() == "content-length"), 0)
        return status, await self.reader.readexactly(length)


async def run_phase(name: str, port: int, requests: list[bytes], rate_per_s: float,
                    max_connections: int = 64) -> Result:  # fmt: skip
    result = Result(name)
    idle: asyncio.Queue[Connection] = asyncio.Queue()
    for _ in range(4):
        idle.put_nowait(await Connection.open(port))
    opened = 4
    tasks = []
    start = time.perf_counter() + 0.05

    async def one(raw: bytes, scheduled: float) -> None:
        nonlocal opened
        if idle.empty() and opened < max_connections:
            opened += 1
            idle.put_nowait(await Connection.open(port))
        conn = await idle.get()
        sent = time.perf_counter()
        try:
            status, body = await conn.request(raw)
        except (OSError, asyncio.IncompleteReadError, ValueError) as exc:
            result.errors.append(f"{type(exc).__name__}: {exc}")
            opened -= 1
            return
        done = time.perf_counter()
        idle.put_nowait(conn)
        if status != 200:
            result.errors.append(f"HTTP {status}: {body[:200]!r}")
        result.latencies_ms.append((done - scheduled) * 1e3)
        result.service_ms.append((done - sent) * 1e3)

    for k, raw in enumerate(requests):
        scheduled = start + k / rate_per_s
        delay = scheduled - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        tasks.append(asyncio.create_task(one(raw, scheduled)))
    await asyncio.gather(*tasks)
    result.elapsed_s = time.perf_counter() - start
    while not idle.empty():
        idle.get_nowait().writer.close()
    return result


def _pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q / 100.0 * (len(ordered) - 1))))]


def report(results: list[Result], rate: float, duration_s: float) -> bool:
    print(f"\nvoice API latency, open loop at {rate:g} requests/s for {duration_s:g} s per phase (loopback)")
    print(f"{'phase':<8} {'sent':>6} {'errors':>6} {'rate/s':>7} {'p50 ms':>7} {'p90 ms':>7} {'p99 ms':>7} "
          f"{'max ms':>7} {'svc p99':>7} {'cpu ms/req':>10}")  # fmt: skip
    ok = True
    for r in results:
        achieved = len(r.latencies_ms) / r.elapsed_s if r.elapsed_s else 0.0
        p99 = _pct(r.latencies_ms, 99)
        print(f"{r.name:<8} {len(r.latencies_ms) + len(r.errors):>6} {len(r.errors):>6} {achieved:>7.1f} "
              f"{_pct(r.latencies_ms, 50):>7.2f} {_pct(r.latencies_ms, 90):>7.2f} {p99:>7.2f} "
              f"{max(r.latencies_ms, default=float('nan')):>7.2f} {_pct(r.service_ms, 99):>7.2f} "
              f"{1e3 * r.server_cpu_s / max(1, len(r.latencies_ms)):>10.2f}")  # fmt: skip
        for error in r.errors[:3]:
            print(f"    error: {error}")
        ok = ok and not r.errors and p99 <= TARGET_P99_MS
    print(f"target p99 <= {TARGET_P99_MS:g} ms and no error: {'met' if ok else 'NOT met'}")
    print("latency = response complete - scheduled send; svc = response complete - actual send;")
    print("cpu ms/req = the server process's CPU time per request (independent of other load)")
    print(f"load average at the end: {' '.join(f'{x:.2f}' for x in os.getloadavg())} on {os.cpu_count()} CPUs")
    return ok


# ------------------------------------------------------------------------------ main
async def _phase(name: str, port: int, requests: list[bytes], rate: float, server_pid: int) -> Result:
    cpu0 = process_cpu_s(server_pid)
    result = await run_phase(name, port, requests, rate)
    result.server_cpu_s = process_cpu_s(server_pid) - cpu0
    return result


async def _main(args: argparse.Namespace, port: int, leaf_key: Any, server_pid: int) -> list[Result]:
    count = max(1, int(args.rate * args.duration_s))
    results = []
    warm = await Connection.open(port)
    if args.phase in ("both", "alexa"):
        status, body = await warm.request(alexa_requests(1, leaf_key)[0])  # fills the certificate cache
        if status != 200:
            raise SystemExit(f"warm-up /alexa failed: HTTP {status} {body[:200]!r}")
        signed = alexa_requests(count, leaf_key)
        results.append(await _phase("alexa", port, signed, args.rate, server_pid))
    if args.phase in ("both", "rest"):
        warm.writer.close()
        warm = await Connection.open(port)
        raw = _http("/v1/conversations", b"{}", {"Authorization": f"Bearer {TOKEN}"})
        status, body = await warm.request(raw)
        if status != 201:
            raise SystemExit(f"creating a conversation failed: HTTP {status} {body[:200]!r}")
        conversation_id = json.loads(body)["conversation_id"]
        results.append(await _phase("rest", port, rest_requests(count, conversation_id), args.rate, server_pid))
    warm.writer.close()
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=30.0, help="length of each phase")
    parser.add_argument("--rate", type=float, default=200.0, help="requests per second")
    parser.add_argument("--phase", choices=("both", "alexa", "rest"), default="both")
    args = parser.parse_args(argv)
    if args.duration_s <= 0 or args.rate <= 0:
        parser.error("--duration-s and --rate must be positive")
    root_pem, chain_pem, leaf_key = _pki()
    ctx = multiprocessing.get_context("spawn")
    parent, child = ctx.Pipe()
    server = ctx.Process(target=_serve, args=(child, root_pem, chain_pem), daemon=True)
    server.start()
    try:
        if not parent.poll(60.0):
            raise SystemExit("the server did not start")
        port = parent.recv()
        _wait_for(port)
        results = asyncio.run(_main(args, port, leaf_key, server.pid))
    finally:
        server.terminate()
        server.join(10.0)
    ok = report(results, args.rate, args.duration_s)
    counts = [len(r.latencies_ms) for r in results]
    if counts and statistics.fmean(counts) == 0:
        return 1
    return 0 if ok else 2


def _wait_for(port: int, timeout_s: float = 30.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1.0):
                return
        except OSError:
            time.sleep(0.05)
    raise SystemExit(f"the server on port {port} did not accept connections")


if __name__ == "__main__":
    sys.exit(main())
