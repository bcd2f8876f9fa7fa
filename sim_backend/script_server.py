"""The script ports of the simulated controller (30001 primary, 30002 secondary, 30003 real-time).

A client sends URScript text; every complete ``def``/``sec`` … ``end`` block is one program.
cellctl's control program (recognised by its version marker) starts at once and the controller
reports ``runtime_state`` PLAYING; anything else is refused as not supported, as are programs
the robot cannot start now (local control, protective or emergency stop, brakes engaged).

Each outcome is reported three ways: one plain-text line on that socket
(``sim_backend: <what happened>``; the driver's script client shows it), an RTDE TEXT_MESSAGE to
every *streaming* RTDE client (never mid-handshake), and the log. The simulator does not model
the binary robot-state streams of the real ports; it sends nothing else on them.
"""

from __future__ import annotations

import collections
import logging
import socket
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from cellctl.driver.codec import MessageLevel
from sim_backend.arm import ProgramRejected
from sim_backend.connection import ReactorConnection
from sim_backend.program import UnsupportedProgram, recognise_program
from sim_backend.reactor import Reactor

if TYPE_CHECKING:
    from sim_backend.rtde_server import RtdeService

log = logging.getLogger("sim_backend.script")

MAX_SCRIPT_BYTES = 1 << 20  # a program larger than 1 MiB is refused
REPLY_PREFIX = "sim_backend: "


@dataclass(frozen=True)
class ScriptEvent:
    """One program delivery: what arrived on which port, and what the controller did."""

    t_s: float  # controller time
    port: int
    name: str
    accepted: bool
    reason: str


class ScriptConnection(ReactorConnection):
    """One client on a script port."""

    def __init__(self, service: ScriptService, sock: socket.socket, addr: Any, port: int) -> None:
        super().__init__(service, sock, addr)
        self.port = port
        self.partial = ""  # bytes after the last newline
        self.block: list[str] | None = None  # lines of the program being received
        self.block_bytes = 0

    def __repr__(self) -> str:
        return f"<script client {self.addr} on :{self.port}>"

    def on_readable(self) -> None:
        data = self.receive(65536)
        if data is None:
            return
        if not data:
            self._lines([self.partial] if self.partial else [])
            self.partial = ""
            if self.block is not None:
                self.service.report(self, self.block[0].strip()[:60], False, "program has no closing 'end' line")
                self.block = None
            self.close("the client closed the connection")
            return
        lines = (self.partial + data.decode("latin-1")).split("\n")
        self.partial = lines.pop()  # an unfinished line
        self._lines(lines)
        if self.block_bytes + len(self.partial) > MAX_SCRIPT_BYTES:
            self.service.report(self, "<too large>", False, f"script larger than {MAX_SCRIPT_BYTES} bytes refused")
            self.block, self.block_bytes, self.partial = None, 0, ""

    def _lines(self, lines: list[str]) -> None:
        """Collect ``def``/``sec`` … ``end`` blocks (``end`` in column 0) and run each one."""
        for line in lines:
            if self.block is None:
                if not line.strip():
                    continue
                if line.startswith(("def ", "sec ")):
                    self.block, self.block_bytes = [line], len(line)
                    continue
                self.service.report(
                    self,
                    "<statement>",
                    False,
                    f"not supported: only complete programs (def/sec ... end) are accepted, got {line.strip()[:60]!r}",
                )
                continue
            self.block.append(line)
            self.block_bytes += len(line) + 1
            if line.rstrip() == "end":
                text = "\n".join(self.block) + "\n"
                self.block, self.block_bytes = None, 0
                self.service.run_program(self, text)

    def send(self, data: bytes) -> None:
        if self.closed:
            return
        if len(self.out) > 256 * 1024:
            return  # not reading its replies: drop them, never block the controller
        self.out += data
        self.on_writable()

class ScriptService:
    """The script ports: program delivery and the minimal primary-interface stream."""

    def __init__(self, reactor: Reactor, rtde: RtdeService | None = None, version: tuple[int, ...] = (5, 17, 0, 0)):
        self.reactor = reactor
        self.arm = reactor.arm
        self.rtde = rtde
        self.version = tuple(version)
        self.connections: list[ScriptConnection] = []
        self.events: collections.deque[ScriptEvent] = collections.deque(maxlen=256)
        self.refuse_until_s = 0.0
        # programs start at the next cycle, after that cycle's RTDE inputs (the driver's handshake nonce)
        self._pending: list[tuple[ScriptConnection, str]] = []
        reactor.before_cycle(self._start_pending)

    def acceptor(self, port_role: str):
        """An accept callback for one script port; ``port_role`` is primary, secondary or realtime."""

        def accept(sock: socket.socket, addr: Any) -> None:
            if time.perf_counter() < self.refuse_until_s:
                sock.close()
                return
            port = sock.getsockname()[1]
            conn = ScriptConnection(self, sock, addr, port)
            self.connections.append(conn)
            self.reactor.register(sock, conn, write=bool(conn.out))
            log.info("%r connected (%s)", conn, port_role)

        return accept

    def run_program(self, conn: ScriptConnection, text: str) -> None:
        """Queue a received program; it starts at the next controller cycle."""
        self._pending.append((conn, text))

    def _start_pending(self) -> None:
        pending, self._pending = self._pending, []
        for conn, text in pending:
            self._start(conn, text)

    def _start(self, conn: ScriptConnection, text: str) -> None:
        try:
            program = recognise_program(text)
            self.arm.start_program(program)
        except UnsupportedProgram as exc:
            name = text.split("\n", 1)[0].strip()[:60]
            self.report(conn, name, False, str(exc))
            return
        except ProgramRejected as exc:
            self.report(conn, text.split("\n", 1)[0].strip()[:60], False, f"program not started: {exc}")
            return
        self.report(conn, program.name, True, f"program {program.name!r} started (watchdog {program.watchdog_hz:g} Hz)")

    def report(self, conn: ScriptConnection, name: str, accepted: bool, reason: str) -> None:
        self.events.append(ScriptEvent(self.arm.time_s, conn.port, name, accepted, reason))
        (log.info if accepted else log.warning)("%r: %s", conn, reason)
        conn.send(f"{REPLY_PREFIX}{reason}\n".encode("latin-1", "replace"))
        if self.rtde is not None:
            level = MessageLevel.INFO if accepted else MessageLevel.ERROR
            for rtde_conn in list(self.rtde.connections):
                if rtde_conn.started:
                    rtde_conn.send_text(reason, level)
