"""The RTDE server of the simulated controller (port 30004; reference/rtde.md §2–§8, §15).

Per connection: protocol v1 until a REQUEST_PROTOCOL_VERSION for 1 or 2 is accepted; one output
recipe (id 1; any unknown or too-new name → ``NOT_FOUND``, id 0, nothing output); input recipes
numbered 1, 2, … per connection (a field another connection or a simulated fieldbus owns →
``IN_USE``, id 0); inputs are accepted before START and applied at the next 2 ms cycle; START
needs a valid output recipe; PAUSE is always answered; exactly one reply per setup request.

Output runs on the controller's own clock: every ``floor(500 / frequency)`` cycles (the CB3
rate, 125 Hz, for protocol v1 and for a reported major version below 5). Packages are never
queued behind a slow reader: when the kernel's send buffer is full (and our own holds more than
``send_buffer_bytes``), the cycle's package is skipped and counted; a client that takes nothing
for ``stall_timeout_s`` is dropped. A protocol violation (lost framing, an oversized, short or malformed package) gets
an ERROR text message, then the connection is closed; the other clients are not affected.
Unknown package types and data for an unknown input recipe are ignored and logged.
"""

from __future__ import annotations

import collections
import itertools
import logging
import math
import socket
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from cellctl.driver import codec
from cellctl.driver.codec import ControllerVersion, FrameReader, MessageLevel, PackageType, Recipe, RtdeProtocolError
from cellctl.driver.fields import IN_USE, NOT_FOUND, available, input_type, output_type
from sim_backend.arm import SimArm
from sim_backend.outputs import compile_getters
from sim_backend.reactor import Reactor

log = logging.getLogger("sim_backend.rtde")

TEXT_SOURCE = "sim_backend"


@dataclass(frozen=True)
class RtdeOptions:
    """RTDE server parameters."""

    controller_version: tuple[int, int, int, int] = (5, 17, 0, 0)  # ≥ 5.11: every standard field exists
    # our own buffer beyond the kernel's: with more pending, the cycle's package is skipped (0: skip
    # whenever the kernel buffer is full, so a client only ever gets the newest state)
    send_buffer_bytes: int = 0
    stall_timeout_s: float = 10.0  # a client that takes nothing this long is dropped (rtde.md §6: < 11 s)
    max_package_size: int = 4096  # larger size fields are a protocol error (setup lists are ≤ 2048 B)
    socket_send_buffer_bytes: int | None = None  # SO_SNDBUF for client sockets (None: the OS default)
    close_linger_s: float = 1.0  # after an error message, wait this long for the client to close
    fieldbus_inputs: frozenset[str] = field(default_factory=frozenset)  # inputs a fieldbus owns (IN_USE)

    @property
    def version(self) -> ControllerVersion:
        return ControllerVersion(*self.controller_version)


class RtdeConnection:
    """One RTDE client."""

    def __init__(self, service: RtdeService, sock: socket.socket, addr: Any, number: int) -> None:
        self.service = service
        self.sock = sock
        self.addr = addr
        self.number = number
        self.protocol = 1
        self.reader = FrameReader(service.options.max_package_size)
        self.out = bytearray()
        self.output_recipe: Recipe | None = None
        self._getters: Callable[[SimArm], list[Any]] | None = None
        self.frequency_hz = 0.0
        self.decimation = 1
        self.next_output_cycle = 0
        self.input_recipes: dict[int, Recipe] = {}
        self.owned_inputs: set[str] = set()
        self.started = False
        self.closed = False
        self.closing_until_s: float | None = None  # error sent, waiting for the client to close
        self.last_progress_s = time.perf_counter()
        self.delayed: collections.deque[tuple[float, bytes]] = collections.deque()
        # statistics
        self.packages_sent = 0
        self.packages_skipped = 0
        self.ignored_packages = 0
        self.close_reason = ""

    def __repr__(self) -> str:
        return f"<RTDE client #{self.number} {self.addr}>"

    # ------------------------------------------------------------------ receiving
    def on_readable(self) -> None:
        try:
            data = self.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self.close(f"receive failed: {exc}")
            return
        if not data:
            self.close("the client closed the connection")
            return
        if self.closing_until_s is not None:
            return  # draining until the client closes
        self.reader.feed(data)
        while not self.closed and self.closing_until_s is None:
            try:
                package = self.reader.next_package()
            except RtdeProtocolError as exc:
                if exc.fatal:
                    self.fail(str(exc))
                    return
                self.ignored_packages += 1
                log.warning("%r: ignored: %s", self, exc)
                continue
            if package is None:
                return
            try:
                self._handle(package)
            except RtdeProtocolError as exc:
                self.fail(f"bad {package.type.name} package: {exc}")
                return

    def _handle(self, package: codec.Package) -> None:
        kind, payload = package.type, package.payload
        if kind == PackageType.DATA_PACKAGE:
            self._on_inputs(payload)
        elif kind == PackageType.REQUEST_PROTOCOL_VERSION:
            version = codec.decode_request_protocol_version(payload)
            accepted = version in codec.PROTOCOL_VERSIONS
            self.send_reply(codec.encode_protocol_version_reply(accepted))
            if accepted:
                self.protocol = version
        elif kind == PackageType.GET_URCONTROL_VERSION:
            codec.decode_get_urcontrol_version(payload)
            self.send_reply(codec.encode_urcontrol_version_reply(self.service.options.version))
        elif kind == PackageType.CONTROL_PACKAGE_SETUP_OUTPUTS:
            self._setup_outputs(codec.decode_setup_outputs_request(payload, protocol=self.protocol))
        elif kind == PackageType.CONTROL_PACKAGE_SETUP_INPUTS:
            self._setup_inputs(codec.decode_setup_inputs_request(payload).names)
        elif kind == PackageType.CONTROL_PACKAGE_START:
            codec.decode_start_request(payload)
            accepted = self.output_recipe is not None
            if accepted:
                self.started = True
                self.next_output_cycle = self.service.arm.cycle_count + 1
            self.send_reply(codec.encode_start_reply(accepted))
        elif kind == PackageType.CONTROL_PACKAGE_PAUSE:
            codec.decode_pause_request(payload)
            self.started = False
            self.delayed.clear()
            self.send_reply(codec.encode_pause_reply(True))
        elif kind == PackageType.TEXT_MESSAGE:
            msg = codec.decode_text_message(payload)
            log.info("%r says (%s, level %s): %s", self, msg.source, msg.level, msg.message)

    def _setup_outputs(self, request: codec.SetupRequest) -> None:
        version = self.service.options.controller_version
        types = [
            t if (t := output_type(name)) is not None and available(name, version) else NOT_FOUND
            for name in request.names
        ]
        frequency = request.frequency_hz if request.frequency_hz is not None else self.service.cb3_frequency_hz
        ok = NOT_FOUND not in types and math.isfinite(frequency) and frequency > 0
        if self.started:
            log.warning("%r: SETUP_OUTPUTS while started (undocumented); replacing the recipe", self)
        if ok:
            self.output_recipe = Recipe.for_outputs(1, request.names, protocol=self.protocol)
            self._getters = compile_getters(request.names)
            self.frequency_hz = min(frequency, self.service.max_frequency_hz)
            self.decimation = max(1, math.floor(self.service.cycle_rate_hz / self.frequency_hz + 1e-9))
        else:
            self.output_recipe, self._getters, self.started = None, None, False
            missing = [n for n, t in zip(request.names, types, strict=True) if t == NOT_FOUND]
            log.info("%r: output recipe refused (NOT_FOUND: %s; frequency %s)", self, missing, frequency)
        self.send_reply(codec.encode_setup_outputs_reply(1 if ok else 0, types, protocol=self.protocol))

    def _setup_inputs(self, names: Iterable[str]) -> None:
        names = tuple(names)
        service = self.service
        types = []
        for name in names:
            t = input_type(name)
            if t is None or not available(name, service.options.controller_version, output=False):
                types.append(NOT_FOUND)
            elif service.owner_of(name) not in (None, self):
                types.append(IN_USE)
            else:
                types.append(t)
        recipe_id = 0
        if NOT_FOUND not in types and IN_USE not in types:
            recipe_id = len(self.input_recipes) + 1
            if recipe_id > 255:
                recipe_id = 0
                log.warning("%r: more than 255 input recipes", self)
        if recipe_id:
            self.input_recipes[recipe_id] = Recipe.for_inputs(recipe_id, names)
            self.owned_inputs.update(names)
            service.claim(self, names)
        else:
            conflicts = {n: service.owner_description(n) for n, t in zip(names, types, strict=True) if t == IN_USE}
            log.info("%r: input recipe refused (types %s, owners %s)", self, types, conflicts)
        self.send_reply(codec.encode_setup_inputs_reply(recipe_id, types))

    def _on_inputs(self, payload: bytes) -> None:
        recipe = self.input_recipes.get(codec.peek_recipe_id(payload))
        if recipe is None:
            self.ignored_packages += 1
            log.debug("%r: data for unknown input recipe %d ignored", self, payload[0])
            return
        self.service.stage_inputs(recipe.decode_dict(payload))

    # ------------------------------------------------------------------ sending
    def send_reply(self, data: bytes) -> None:
        """A reply or message: always queued (small, and the client waits for it)."""
        self.out += data
        self.flush()

    def send_state(self, data: bytes, now_s: float) -> None:
        """A state package: skipped (never queued) when the buffer is over its bound."""
        if self.out and len(self.out) >= self.service.options.send_buffer_bytes:
            self.packages_skipped += 1
            return
        self.out += data
        self.packages_sent += 1
        self.flush(now_s)

    def send_text(self, message: str, level: MessageLevel = MessageLevel.INFO) -> None:
        msg = codec.TextMessage(message, TEXT_SOURCE, level)
        self.send_reply(codec.encode_text_message(msg, v1_controller_layout=self.protocol == 1))

    def flush(self, now_s: float | None = None) -> None:
        if self.closed:
            return
        if self.out:
            try:
                sent = self.sock.send(self.out)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError as exc:
                self.close(f"send failed: {exc}")
                return
            if sent:
                del self.out[:sent]
                self.last_progress_s = now_s if now_s is not None else time.perf_counter()
        else:
            self.last_progress_s = now_s if now_s is not None else time.perf_counter()
        self.service.reactor.want_write(self.sock, self, bool(self.out))

    def on_writable(self) -> None:
        self.flush()

    # ------------------------------------------------------------------ per cycle
    def on_cycle(self, now_s: float, package: Callable[[RtdeConnection], bytes | None]) -> None:
        if self.closing_until_s is not None:
            if now_s > self.closing_until_s:
                self.close(self.close_reason or "closed after a protocol error")
            return
        if self.out and now_s - self.last_progress_s > self.service.options.stall_timeout_s:
            self.close(f"the client read nothing for {now_s - self.last_progress_s:.1f} s (slow reader dropped)")
            return
        while self.delayed and self.delayed[0][0] <= now_s:
            self.send_state(self.delayed.popleft()[1], now_s)
        if not self.started or self.output_recipe is None:
            return
        cycle = self.service.arm.cycle_count
        if cycle < self.next_output_cycle:
            return
        missed = (cycle - self.next_output_cycle) // self.decimation
        self.packages_skipped += missed
        self.next_output_cycle += (missed + 1) * self.decimation
        data = package(self)
        if data is not None:
            if self.service.delay_s > 0:
                self.delayed.append((now_s + self.service.delay_s, data))
            else:
                self.send_state(data, now_s)

    def encode_state(self) -> bytes:
        assert self.output_recipe is not None and self._getters is not None
        return self.output_recipe.encode(self._getters(self.service.arm))

    # ------------------------------------------------------------------ closing
    def fail(self, reason: str) -> None:
        """Protocol violation: tell the client (ERROR text message), then close."""
        log.warning("%r: %s; closing the connection", self, reason)
        self.close_reason = f"protocol error: {reason}"
        self.started = False
        self.send_text(f"protocol error: {reason}; closing the connection", MessageLevel.ERROR)
        self.service.release_inputs(self)
        try:
            self.sock.shutdown(socket.SHUT_WR)
        except OSError:
            pass
        self.closing_until_s = time.perf_counter() + self.service.options.close_linger_s

    def close(self, reason: str) -> None:
        if self.closed:
            return
        self.closed = True
        self.close_reason = self.close_reason or reason
        log.info("%r closed: %s", self, reason)
        self.service.forget(self)
        self.service.reactor.unregister(self.sock)
        try:
            self.sock.close()
        except OSError:
            pass


class RtdeService:
    """All RTDE connections of one simulated controller."""

    def __init__(self, reactor: Reactor, options: RtdeOptions | None = None) -> None:
        self.reactor = reactor
        self.arm = reactor.arm
        self.options = options or RtdeOptions()
        self.cycle_rate_hz = 1.0 / self.arm.period_s
        self.cb3_frequency_hz = 125.0
        self.max_frequency_hz = 125.0 if self.options.controller_version[0] < 5 else self.cycle_rate_hz
        self.connections: list[RtdeConnection] = []
        self.closed_connections: collections.deque[RtdeConnection] = collections.deque(maxlen=64)
        self._owners: dict[str, RtdeConnection] = {}
        self.fieldbus_inputs: set[str] = set(self.options.fieldbus_inputs)
        self._staged: list[dict[str, Any]] = []
        self._numbers = itertools.count(1)
        # faults
        self.delay_s = 0.0
        self.stall_until_s = 0.0
        self.refuse_until_s = 0.0
        reactor.before_cycle(self._apply_inputs)
        reactor.after_cycle(self._after_cycle)

    def accept(self, sock: socket.socket, addr: Any) -> None:
        if time.perf_counter() < self.refuse_until_s:
            sock.close()  # link down (fault injection)
            return
        if self.options.socket_send_buffer_bytes:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.options.socket_send_buffer_bytes)
        conn = RtdeConnection(self, sock, addr, next(self._numbers))
        self.connections.append(conn)
        self.reactor.register(sock, conn)
        log.info("%r connected", conn)

    # ------------------------------------------------------------------ inputs
    def owner_of(self, name: str) -> RtdeConnection | str | None:
        if name in self.fieldbus_inputs:
            return "fieldbus"
        return self._owners.get(name)

    def owner_description(self, name: str) -> str:
        owner = self.owner_of(name)
        return "a fieldbus adapter" if owner == "fieldbus" else f"RTDE client #{getattr(owner, 'number', '?')}"

    def stage_inputs(self, values: dict[str, Any]) -> None:
        self._staged.append(values)

    def release_inputs(self, conn: RtdeConnection) -> None:
        for name in conn.owned_inputs:
            if self._owners.get(name) is conn:
                del self._owners[name]
        conn.owned_inputs.clear()
        conn.input_recipes.clear()

    def _apply_inputs(self) -> None:
        staged, self._staged = self._staged, []
        for values in staged:
            self.arm.write_inputs(values)

    def forget(self, conn: RtdeConnection) -> None:
        self.release_inputs(conn)
        if conn in self.connections:
            self.connections.remove(conn)
            self.closed_connections.append(conn)

    def claim(self, conn: RtdeConnection, names: Iterable[str]) -> None:
        for name in names:
            self._owners[name] = conn

    # ------------------------------------------------------------------ per cycle
    def _after_cycle(self, now_s: float) -> None:
        stalled = now_s < self.stall_until_s
        cache: dict[tuple[str, ...], bytes] = {}

        def package(conn: RtdeConnection) -> bytes | None:
            if stalled:
                conn.packages_skipped += 1
                return None
            assert conn.output_recipe is not None
            key = (str(conn.protocol), *conn.output_recipe.names)
            data = cache.get(key)
            if data is None:
                data = cache[key] = conn.encode_state()
            return data

        for conn in list(self.connections):
            conn.on_cycle(now_s, package)

    # ------------------------------------------------------------------ faults and messages
    def drop_all(self, refuse_s: float = 0.0) -> int:
        """Close every connection at once (a link drop); refuse new ones for ``refuse_s``."""
        self.refuse_until_s = time.perf_counter() + refuse_s
        dropped = list(self.connections)
        for conn in dropped:
            conn.close("link dropped (fault injection)")
        return len(dropped)

    def broadcast_text(self, message: str, level: MessageLevel = MessageLevel.INFO) -> None:
        for conn in list(self.connections):
            conn.send_text(message, level)

    def stats(self) -> list[dict[str, Any]]:
        return [
            {
                "client": c.number,
                "protocol": c.protocol,
                "started": c.started,
                "frequency_hz": c.frequency_hz,
                "sent": c.packages_sent,
                "skipped": c.packages_skipped,
                "ignored": c.ignored_packages,
                "inputs": sorted(c.owned_inputs),
            }
            for c in self.connections
        ]
