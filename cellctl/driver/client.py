"""RTDE client on its own socket (port 30004): handshake, recipes, start/pause, newest-state reads.

The session, each step with its own timeout and an error that names it:
``connect`` → ``negotiate_protocol`` (v2, else v1) → ``get_controller_version`` →
``setup_outputs`` (at the controller's maximum rate: 500 Hz e-Series, 125 Hz CB3) →
``setup_inputs`` → ``start``. Then ``receive()`` hands back the *newest* data package: it drains
whatever has arrived, keeps the last one and counts the others as skipped. Text messages are
tolerated anywhere (logged and kept in ``messages``). No threads: the caller reads every cycle.
"""

from __future__ import annotations

import collections
import errno
import logging
import select
import socket
import time
from collections.abc import Sequence

from cellctl.driver import codec as C
from cellctl.driver import fields as F
from cellctl.driver.codec import PackageType as T

log = logging.getLogger(__name__)

RECV_CHUNK = 1 << 16


class RtdeError(RuntimeError):
    """An RTDE step failed. ``step`` names it; the message says what happened and what to do."""

    def __init__(self, step: str, message: str) -> None:
        super().__init__(f"RTDE {step}: {message}")
        self.step = step


class RtdeTimeout(RtdeError):
    """No (complete) reply within the step's timeout."""


class RtdeRefused(RtdeError):
    """The controller answered, but refused the request."""


class RtdeNotFound(RtdeRefused):
    """A recipe names fields the controller does not know; ``fields`` lists them."""

    def __init__(self, step: str, message: str, fields: Sequence[str]) -> None:
        super().__init__(step, message)
        self.fields = tuple(fields)


class RtdeInUse(RtdeRefused):
    """Input fields are owned by a fieldbus adapter or another RTDE client; ``fields`` lists them."""

    def __init__(self, step: str, message: str, fields: Sequence[str]) -> None:
        super().__init__(step, message)
        self.fields = tuple(fields)


class RtdeConnectionLost(RtdeError):
    """The connection closed, failed or delivered bytes that break the protocol."""


class RtdeClient:
    """One RTDE session. Not thread-safe: one owner reads and writes."""

    def __init__(self, host: str, port: int = 30004, *, timeout_s: float = 5.0, max_messages: int = 100) -> None:
        self.host, self.port, self.timeout_s = host, port, timeout_s
        self.protocol = 1  # until a REQUEST_PROTOCOL_VERSION is accepted
        self.controller_version: C.ControllerVersion | None = None
        self.output_recipe: C.Recipe | None = None
        self.output_frequency_hz: float | None = None
        self.input_recipes: list[C.Recipe] = []
        self.started = False
        self.messages: collections.deque[C.TextMessage] = collections.deque(maxlen=max_messages)
        self.skipped_total = 0  # data packages drained and dropped, whole session
        self.received_total = 0
        self.unknown_packages = 0
        self._sock: socket.socket | None = None
        self._reader = C.FrameReader()
        self._pending: collections.deque[C.Package] = collections.deque()

    # ------------------------------------------------------------------ connection
    @property
    def connected(self) -> bool:
        return self._sock is not None

    def connect(self) -> None:
        try:
            sock = socket.create_connection((self.host, self.port), timeout=self.timeout_s)
        except TimeoutError:
            raise RtdeTimeout(
                "connect", f"no answer from {self.host}:{self.port} within {self.timeout_s} s; check the address, "
                "the cable and that the RTDE service is enabled (Settings → Security → Services)"
            ) from None
        except OSError as exc:
            raise RtdeConnectionLost(
                "connect", f"cannot connect to {self.host}:{self.port}: {exc.strerror or exc}; is the controller "
                "(or `cellctl sim`) running and is RTDE enabled?"
            ) from None
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        self._sock = sock
        self._reader = C.FrameReader()
        self._pending.clear()
        self.protocol, self.started = 1, False
        self.output_recipe, self.input_recipes = None, []

    def close(self) -> None:
        """Close the socket (no PAUSE; the controller frees our inputs). Never raises."""
        sock, self._sock = self._sock, None
        self.started = False
        if sock is not None:
            try:
                sock.close()
            except OSError:
                pass

    def __enter__(self) -> RtdeClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ handshake
    def negotiate_protocol(self, preferred: int = 2) -> int:
        """Ask for ``preferred`` (2), stepping down to 1 if refused (rtde.md §3.3)."""
        for version in range(preferred, 0, -1):
            payload = self._request(C.encode_request_protocol_version(version), T.REQUEST_PROTOCOL_VERSION, "protocol")
            if self._decode("protocol", C.decode_protocol_version_reply, payload):
                self.protocol = version
                return version
            log.info("controller refused RTDE protocol version %d", version)
        raise RtdeRefused("protocol", "the controller refused protocol versions 2 and 1; it is not an RTDE server")

    def get_controller_version(self) -> C.ControllerVersion:
        payload = self._request(C.encode_get_urcontrol_version(), T.GET_URCONTROL_VERSION, "controller version")
        version = self._decode("controller version", C.decode_urcontrol_version_reply, payload)
        self.controller_version = version
        log.info("controller software %s (%s)", version, "CB3" if version.is_cb3 else "e-Series or newer")
        return version

    def max_frequency_hz(self) -> float:
        return self.controller_version.max_frequency_hz if self.controller_version else 125.0

    def check_available(self, names: Sequence[str], *, output: bool, step: str) -> None:
        """Refuse, before asking the controller, fields its reported version does not have (R14)."""
        table = F.OUTPUT_FIELDS if output else F.INPUT_FIELDS
        unknown = [n for n in names if n not in table]
        version = self.controller_version.as_tuple() if self.controller_version else None
        missing = unknown + ([n for n in names if n in table and not F.available(n, version, output=output)]
                             if version else [])  # fmt: skip
        if missing:
            raise RtdeNotFound(step, self._missing_message(missing, output), missing)

    def setup_outputs(self, names: Sequence[str], frequency_hz: float | None = None) -> C.Recipe:
        """The one output recipe; ``frequency_hz`` None = the controller's maximum rate."""
        step = "setup outputs"
        names = tuple(names)
        frequency_hz = self.max_frequency_hz() if frequency_hz is None else frequency_hz
        if not 0 < frequency_hz <= self.max_frequency_hz():
            raise ValueError(f"output frequency must be in (0, {self.max_frequency_hz()}] Hz, got {frequency_hz}")
        self.check_available(names, output=True, step=step)
        request = self._encode(step, C.encode_setup_outputs, names, frequency_hz, protocol=self.protocol)
        payload = self._request(request, T.CONTROL_PACKAGE_SETUP_OUTPUTS, step)
        reply = self._decode(step, lambda p: C.decode_setup_outputs_reply(p, protocol=self.protocol), payload)
        self._check_reply(step, names, reply, output=True)
        recipe_id = 1 if reply.recipe_id is None else reply.recipe_id
        recipe = C.Recipe(recipe_id, names, reply.types, with_id=self.protocol == 2)
        self.output_recipe, self.output_frequency_hz = recipe, frequency_hz
        return recipe

    def setup_inputs(self, names: Sequence[str]) -> C.Recipe:
        step = "setup inputs"
        names = tuple(names)
        self.check_available(names, output=False, step=step)
        request = self._encode(step, C.encode_setup_inputs, names)
        payload = self._request(request, T.CONTROL_PACKAGE_SETUP_INPUTS, step)
        reply = self._decode(step, C.decode_setup_inputs_reply, payload)
        self._check_reply(step, names, reply, output=False)
        recipe = C.Recipe(reply.recipe_id, names, reply.types)
        self.input_recipes.append(recipe)
        return recipe

    def start(self) -> None:
        payload = self._request(C.encode_start(), T.CONTROL_PACKAGE_START, "start")
        if not self._decode("start", C.decode_start_reply, payload):
            raise RtdeRefused("start", "the controller refused START (no valid output recipe? set up outputs first)")
        self.started = True

    def pause(self) -> None:
        payload = self._request(C.encode_pause(), T.CONTROL_PACKAGE_PAUSE, "pause")
        if not self._decode("pause", C.decode_pause_reply, payload):
            raise RtdeRefused("pause", "the controller refused PAUSE")
        self.started = False
        self._pending = collections.deque(p for p in self._pending if p.type != T.DATA_PACKAGE)

    def send_message(self, message: str, level: C.MessageLevel = C.MessageLevel.INFO, source: str = "cellctl") -> None:
        self.send(C.encode_text_message(C.TextMessage(message, source, level)))

    # ------------------------------------------------------------------ streaming
    def send(self, package: bytes, timeout_s: float | None = None) -> None:
        """Write one whole package (e.g. ``recipe.encode(values)``)."""
        sock = self._require("send")
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        view, deadline = memoryview(package), None
        while view:
            try:
                sent = sock.send(view)
            except BlockingIOError:
                deadline = deadline or time.monotonic() + timeout_s
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RtdeTimeout("send", f"the controller has not accepted data for {timeout_s} s") from None
                select.select([], [sock], [], left)
                continue
            except OSError as exc:
                self.close()
                raise RtdeConnectionLost("send", f"connection failed while sending: {exc}") from None
            view = view[sent:]

    def receive(self, timeout_s: float | None = None) -> tuple[tuple, int]:
        """The newest output data package, decoded, and how many older ones were dropped.

        Blocks until at least one data package has arrived (the controller is the clock).
        Raises RtdeTimeout after ``timeout_s`` without data, RtdeConnectionLost on EOF or bad bytes.
        """
        recipe = self.output_recipe
        if recipe is None or not self.started:
            raise RtdeError("receive", "not streaming: set up outputs and START first")
        newest = self._newest_data()
        if newest is None:
            timeout_s = self.timeout_s if timeout_s is None else timeout_s
            deadline = time.monotonic() + timeout_s
            while newest is None:
                left = deadline - time.monotonic()
                if left <= 0 or not self._wait_readable(left):
                    raise RtdeTimeout("receive", f"no data package from the controller for {timeout_s} s")
                newest = self._newest_data()
        payload, count = newest
        skipped = count - 1
        self.skipped_total += skipped
        self.received_total += count
        try:
            return recipe.decode(payload), skipped
        except C.RtdeProtocolError as exc:
            self.close()
            raise RtdeConnectionLost("receive", f"malformed data package from the controller: {exc}") from None

    def _newest_data(self) -> tuple[bytes, int] | None:
        """Drain the socket; the newest data package's payload and the count of data packages seen."""
        self._fill("receive")
        newest, count = None, 0
        pending = self._pending
        while pending:
            package = pending.popleft()
            if package.type == T.DATA_PACKAGE:
                newest, count = package.payload, count + 1
            else:
                self._side_package(package)
        return None if newest is None else (newest, count)

    # ------------------------------------------------------------------ internals
    def _require(self, step: str) -> socket.socket:
        if self._sock is None:
            raise RtdeConnectionLost(step, "not connected (connect or reconnect first)")
        return self._sock

    def _fill(self, step: str) -> None:
        """Move every byte the kernel holds into the frame reader, then frames into ``_pending``."""
        sock = self._require(step)
        while True:
            try:
                data = sock.recv(RECV_CHUNK)
            except BlockingIOError:
                break
            except InterruptedError:
                continue
            except OSError as exc:
                self.close()
                if exc.errno in (errno.ECONNRESET, errno.EPIPE):
                    raise RtdeConnectionLost(step, "the controller reset the connection") from None
                raise RtdeConnectionLost(step, f"connection failed: {exc}") from None
            if not data:
                self.close()
                raise RtdeConnectionLost(step, "the controller closed the connection")
            self._reader.feed(data)
            if len(data) < RECV_CHUNK:
                break
        while True:
            try:
                package = self._reader.next_package()
            except C.RtdeProtocolError as exc:
                if exc.fatal:
                    self.close()
                    raise RtdeConnectionLost(step, f"the controller's bytes break RTDE framing: {exc}") from None
                self.unknown_packages += 1
                log.warning("RTDE %s: skipped a package: %s", step, exc)
                continue
            if package is None:
                return
            self._pending.append(package)

    def _wait_readable(self, timeout_s: float) -> bool:
        sock = self._require("receive")
        readable, _, _ = select.select([sock], [], [], max(timeout_s, 0.0))
        return bool(readable)

    def _side_package(self, package: C.Package) -> None:
        """A package nobody waits for: keep text messages, drop the rest."""
        if package.type == T.TEXT_MESSAGE:
            try:
                msg = C.decode_text_message(package.payload, v1_controller_layout=self.protocol == 1)
            except C.RtdeProtocolError as exc:
                log.warning("RTDE: malformed text message from the controller: %s", exc)
                return
            self.messages.append(msg)
            log.log(_LOG_LEVEL.get(int(msg.level), logging.INFO), "controller [%s]: %s", msg.source, msg.message)
        elif package.type != T.DATA_PACKAGE:
            log.debug("RTDE: ignored an unsolicited %s package", package.type.name)

    def _request(self, package: bytes, reply_type: T, step: str) -> bytes:
        """Send a setup request and wait for the one reply of the same type byte."""
        self.send(package)
        deadline = time.monotonic() + self.timeout_s
        while True:
            self._fill(step)
            while self._pending:
                reply = self._pending.popleft()
                if reply.type == reply_type:
                    return reply.payload
                self._side_package(reply)
            left = deadline - time.monotonic()
            if left <= 0 or not self._wait_readable(left):
                hint = self._last_message_hint()
                raise RtdeTimeout(step, f"no {reply_type.name} reply within {self.timeout_s} s{hint}")

    def _decode(self, step: str, decoder, payload: bytes):
        try:
            return decoder(payload)
        except C.RtdeProtocolError as exc:
            self.close()
            raise RtdeConnectionLost(step, f"malformed reply: {exc}") from None

    def _encode(self, step: str, encoder, *args, **kwargs) -> bytes:
        try:
            return encoder(*args, **kwargs)
        except C.RtdeProtocolError as exc:
            raise RtdeError(step, str(exc)) from None

    def _check_reply(self, step: str, names: tuple[str, ...], reply: C.SetupReply, *, output: bool) -> None:
        if len(reply.types) != len(names):
            self.close()
            raise RtdeConnectionLost(step, f"the reply types {len(reply.types)} fields, the request named {len(names)}")
        not_found = [n for n, t in zip(names, reply.types, strict=True) if t == F.NOT_FOUND]
        if not_found:
            raise RtdeNotFound(step, self._missing_message(not_found, output), not_found)
        in_use = [n for n, t in zip(names, reply.types, strict=True) if t == F.IN_USE]
        if in_use:
            raise RtdeInUse(step, _in_use_message(in_use), in_use)
        if reply.recipe_id == 0:
            raise RtdeRefused(step, f"the controller answered recipe id 0 (invalid) for {', '.join(names)}")
        table = F.OUTPUT_FIELDS if output else F.INPUT_FIELDS
        wrong = [f"{n} is {t}, expected {table[n]}" for n, t in zip(names, reply.types, strict=True) if table[n] != t]
        if wrong:
            self.close()
            raise RtdeConnectionLost(step, "the controller types fields unlike UR's table: " + "; ".join(wrong))

    def _missing_message(self, names: Sequence[str], output: bool) -> str:
        version = self.controller_version
        shown = f"software {version}" if version else "this controller"
        parts = [F.describe_missing(n, version.as_tuple() if version else None, output=output) for n in names]
        return (
            f"{shown} does not provide {len(parts)} field(s): " + "; ".join(parts)
            + ". Update PolyScope or leave the field(s) out."
        )  # fmt: skip

    def _last_message_hint(self) -> str:
        return f" (last controller message: {self.messages[-1].message!r})" if self.messages else ""


def _in_use_message(names: Sequence[str]) -> str:
    fieldbus = [n for n in names if n in F.FIELDBUS_RANGE_INPUTS]
    owner = (
        "an industrial fieldbus adapter (EtherNet/IP, PROFINET or MODBUS) or another RTDE client"
        if fieldbus
        else "another RTDE client (a second cellctl, ur_rtde, a ROS driver or a URCap)"
        " — or a fieldbus adapter, which on some versions claims every input"
    )
    return (
        f"input field(s) {', '.join(names)} are IN_USE: {owner} owns them. Disconnect the other client, or "
        "disable the fieldbus adapter in the installation (Installation → Fieldbus), or move cellctl's registers; "
        "cellctl uses only registers 24..47, which fieldbus adapters do not reach."
    )


_LOG_LEVEL = {0: logging.ERROR, 1: logging.ERROR, 2: logging.WARNING, 3: logging.INFO}
