"""The network human feed: JSON datagrams over UDP (format: :mod:`cellctl.tracking.schema`).

:class:`UdpHumanFeed` owns a non-blocking UDP socket. ``poll()`` drains what has arrived
(at most ``max_drain`` datagrams per call, so a flood cannot eat a tick), validates the newest
first and stops at the first good one; older ones in the same batch are superseded unchecked.
A bad datagram is counted by reason and logged (rate-limited), and never replaces the last good
state: that one simply ages, and the loop's staleness rule turns it into α = 0.

Clock conventions (``human.feed_clock``), all producing a stamp on this process's
``time.monotonic()`` scale:

- ``shared`` (default): the sender's ``t`` is on the receiver's wall clock (``time.time()``):
  the same host, or hosts synchronised by PTP (or NTP, if its error is well below
  ``human.max_age_s``). Age = receive wall time − ``t``. A stamp more than
  :data:`FUTURE_TOLERANCE_S` in the future is rejected (``future``): the clocks disagree.
- ``estimated``: the sender's clock is unrelated (e.g. its monotonic clock). The offset is the
  minimum of ``receive_monotonic − t`` over the last :data:`OFFSET_WINDOW_S` seconds, a lower
  envelope that converges to offset + the smallest one-way delay; age = that sample's excess
  over the minimum. It under-states the age by the smallest network delay (sub-millisecond on a
  wired cell network) and assumes a sender clock that does not drift noticeably in the window.
- ``receive``: the stamp is the receive time minus ``human.feed_latency_s`` (the tracker's
  stated latency); ``t`` only orders datagrams.

Datagrams that arrive already older than ``human.max_age_s`` are rejected (``stale``), and one
not newer than the last accepted one (by ``t``) is rejected (``order``).
"""

from __future__ import annotations

import collections
import logging
import socket
import time
from typing import Any

from cellctl.safety import HumanState
from cellctl.tracking.schema import MAX_DATAGRAM_BYTES, REASONS, FeedError, FeedLimits, FeedSample, parse_datagram

log = logging.getLogger(__name__)

CLOCKS = ("shared", "estimated", "receive")
FUTURE_TOLERANCE_S = 0.05
OFFSET_WINDOW_S = 10.0


class UdpHumanFeed:
    """A non-blocking receiver of the human feed; usable inside the loop's process."""

    name = "udp"

    def __init__(
        self,
        limits: FeedLimits,
        max_age_s: float,
        *,
        bind_host: str = "127.0.0.1",
        port: int = 0,
        clock: str = "shared",
        latency_s: float = 0.0,
        max_drain: int = 64,
        log_interval_s: float = 1.0,
        monotonic=time.monotonic,
        wall=time.time,
    ) -> None:
        if clock not in CLOCKS:
            raise ValueError(f"unknown feed clock {clock!r}; known: {', '.join(CLOCKS)}")
        self.limits, self.max_age_s, self.clock = limits, float(max_age_s), clock
        self.latency_s, self.max_drain, self.log_interval_s = float(latency_s), int(max_drain), float(log_interval_s)
        self._monotonic, self._wall = monotonic, wall
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 18)
            self._sock.bind((bind_host, port))
        except OSError as exc:
            self._sock.close()
            raise OSError(f"cannot bind the human feed to {bind_host}:{port}: {exc}") from exc
        self._sock.setblocking(False)
        self._latest: HumanState | None = None
        self._last_t_sender: float | None = None
        self._last_seq: int | None = None
        self._offsets: collections.deque[tuple[float, float]] = collections.deque()
        self._counts: dict[str, int] = {"received": 0, "accepted": 0, "superseded": 0, "lost": 0}
        self._rejected: dict[str, int] = dict.fromkeys(REASONS, 0)
        self._last_error = ""
        self._unlogged: dict[str, int] = {}
        self._next_log_s = 0.0

    @classmethod
    def from_config(cls, config: Any, **options: Any) -> UdpHumanFeed:
        human = config.human
        kwargs: dict[str, Any] = dict(
            bind_host=getattr(human, "feed_bind_host", "127.0.0.1"),
            port=human.feed_port,
            clock=getattr(human, "feed_clock", "shared"),
            latency_s=getattr(human, "feed_latency_s", 0.0),
        )
        kwargs.update(options)
        return cls(FeedLimits.from_config(human), human.max_age_s, **kwargs)

    @property
    def address(self) -> tuple[str, int]:
        return self._sock.getsockname()[:2]

    @property
    def port(self) -> int:
        return int(self._sock.getsockname()[1])

    def fileno(self) -> int:
        """The socket's descriptor (for ``select``)."""
        return self._sock.fileno()

    def latest(self) -> HumanState | None:
        """The last accepted state, without touching the socket."""
        return self._latest

    def poll(self, now_s: float | None = None) -> HumanState | None:
        """Drain the socket, validate the newest datagram first; the newest good state or ``None``."""
        batch = self._drain()
        if batch:
            now_mono, now_wall = self._monotonic(), self._wall()
            for newest_first, data in enumerate(reversed(batch)):
                try:
                    self._latest = self._accept(parse_datagram(data, self.limits), now_mono, now_wall)
                except FeedError as exc:
                    self._reject(exc, now_mono)
                    continue
                self._counts["superseded"] += len(batch) - newest_first - 1
                break
            self._maybe_log(now_mono)
        return self._latest

    def stats(self) -> dict[str, Any]:
        rejected = {k: v for k, v in self._rejected.items() if v}
        return {
            **self._counts,
            "rejected": sum(rejected.values()),
            "rejected_by_reason": rejected,
            "last_error": self._last_error,
            "port": self.port,
            "clock": self.clock,
        }

    def close(self) -> None:
        try:
            self._sock.close()
        except OSError:
            pass

    # ---------------------------------------------------------------------------- internals
    def _drain(self) -> list[bytes]:
        batch: list[bytes] = []
        while len(batch) < self.max_drain:
            try:
                batch.append(self._sock.recv(MAX_DATAGRAM_BYTES + 1))
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # e.g. ICMP errors surfaced on the socket; never fatal
                self._last_error = f"socket: {exc}"
                break
        self._counts["received"] += len(batch)
        return batch

    def _accept(self, sample: FeedSample, now_mono: float, now_wall: float) -> HumanState:
        if self._last_t_sender is not None and sample.t_sender_s <= self._last_t_sender:
            raise FeedError("order", f"t = {sample.t_sender_s:.6f} s is not newer than {self._last_t_sender:.6f} s")
        age_s = self._age_s(sample.t_sender_s, now_mono, now_wall)
        if age_s > self.max_age_s:
            raise FeedError("stale", f"{age_s * 1e3:.1f} ms old on arrival (limit {self.max_age_s * 1e3:.0f} ms)")
        if sample.seq is not None and self._last_seq is not None and sample.seq > self._last_seq + 1:
            self._counts["lost"] += sample.seq - self._last_seq - 1
        self._last_t_sender, self._last_seq = sample.t_sender_s, sample.seq
        self._counts["accepted"] += 1
        return HumanState(
            a_m=sample.a_m,
            b_m=sample.b_m,
            radius_m=sample.radius_m,
            stamp_s=now_mono - max(age_s, 0.0),
            velocity_m_s=sample.velocity_m_s,
            names=sample.names,
        )

    def _age_s(self, t_sender_s: float, now_mono: float, now_wall: float) -> float:
        if self.clock == "shared":
            age_s = now_wall - t_sender_s
            if age_s < -FUTURE_TOLERANCE_S:
                raise FeedError("future", f"t is {-age_s:.3f} s ahead of this clock: synchronise the clocks")
            return age_s
        if self.clock == "receive":
            return self.latency_s
        offset = now_mono - t_sender_s
        while self._offsets and self._offsets[0][0] < now_mono - OFFSET_WINDOW_S:
            self._offsets.popleft()
        self._offsets.append((now_mono, offset))
        return offset - min(o for _, o in self._offsets)

    def _reject(self, exc: FeedError, now_mono: float) -> None:
        self._rejected[exc.reason] = self._rejected.get(exc.reason, 0) + 1
        self._unlogged[exc.reason] = self._unlogged.get(exc.reason, 0) + 1
        self._last_error = str(exc)

    def _maybe_log(self, now_mono: float) -> None:
        if not self._unlogged or now_mono < self._next_log_s:
            return
        counts = ", ".join(f"{k}: {v}" for k, v in sorted(self._unlogged.items()))
        log.warning("human feed rejected datagrams (%s); last: %s", counts, self._last_error)
        self._unlogged.clear()
        self._next_log_s = now_mono + self.log_interval_s


def send_datagram(sock: socket.socket, address: tuple[str, int], data: bytes) -> bool:
    """Send one datagram without blocking; False when the OS dropped it (buffer full, no route)."""
    try:
        sock.sendto(data, address)
        return True
    except (BlockingIOError, OSError):
        return False

