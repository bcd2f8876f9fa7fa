"""The Dashboard server of the simulated controller (port 29999; reference/rtde.md §13, §14).

ASCII lines: a greeting on connect, one reply line per command, in the reply formats of a
PolyScope 5 controller. Commands are matched case-insensitively with whitespace collapsed.
In Local control the state-changing commands are refused; queries always work. State changes
act on the arm between two cycles, so RTDE reports them in the next package.
"""

from __future__ import annotations

import logging
import socket
from collections.abc import Callable
from typing import Any

from sim_backend.arm import SimArm
from sim_backend.connection import ReactorConnection
from sim_backend.modes import RuntimeState, SafetyMode
from sim_backend.reactor import Reactor

log = logging.getLogger("sim_backend.dashboard")

GREETING = "Connected: Universal Robots Dashboard Server"
MAX_LINE_BYTES = 4096
BUILD_DATE = "Jan 01 2025"
SERIAL_NUMBER = "20235500001"
ROBOT_MODEL = "UR10"
UNLOCK_TOO_EARLY = (
    "Cannot unlock protective stop until 5s after occurrence. Always inspect cause of protective stop before unlocking"
)
STATE_CHANGING = frozenset(
    {"power on", "power off", "brake release", "play", "stop", "pause", "unlock protective stop", "load",
     "restart safety", "shutdown"}
)  # fmt: skip


class Dashboard:
    """The command interpreter (no sockets): ``reply(line)`` → the controller's reply line."""

    def __init__(self, arm: SimArm, version: tuple[int, ...] = (5, 17, 0, 0)) -> None:
        self.arm = arm
        self.version = tuple(version)
        self.loaded_program = ""
        self._commands: dict[str, Callable[[str], str]] = {
            "power on": self._power_on,
            "power off": self._power_off,
            "brake release": self._brake_release,
            "play": self._play,
            "stop": self._stop,
            "pause": self._pause,
            "unlock protective stop": self._unlock,
            "close safety popup": lambda _a: self._close_safety_popup(),
            "close popup": lambda _a: "closing popup",
            "robotmode": lambda _a: f"Robotmode: {self.arm.robot_mode.name}",
            "safetystatus": lambda _a: f"Safetystatus: {self.arm.safety_mode.name}",
            "safetymode": lambda _a: f"Safetymode: {self.arm.safety_mode.name}",
            "programstate": lambda _a: f"{self._program_state()} {self._program_label()}",
            "running": lambda _a: f"Program running: {str(self.arm.runtime_state == RuntimeState.PLAYING).lower()}",
            "get loaded program": self._loaded_program,
            "is in remote control": lambda _a: str(self.arm.remote_control).lower(),
            "polyscopeversion": lambda _a: f"URSoftware {'.'.join(map(str, self.version))} ({BUILD_DATE})",
            "get serial number": lambda _a: SERIAL_NUMBER,
            "get robot model": lambda _a: ROBOT_MODEL,
            "restart safety": self._restart_safety,
            "load": self._load,
            "quit": lambda _a: "Disconnected",
        }

    def reply(self, line: str) -> str:
        text = " ".join(line.strip().split())
        lower = text.lower()
        command, argument = lower, ""
        if lower.startswith("load "):
            command, argument = "load", text[5:].strip()
        handler = self._commands.get(command)
        if handler is None:
            return f"could not understand: '{text}'"
        if command in STATE_CHANGING and not self.arm.remote_control:
            return f"Failed to execute: {text} (the robot is in Local control: switch the teach pendant to Remote)"
        return handler(argument)

    # ------------------------------------------------------------------ commands
    def _power_on(self, _arg: str) -> str:
        reason = self.arm.power_on()
        return "Powering on" if not reason else f"Failed to execute: power on ({reason})"

    def _power_off(self, _arg: str) -> str:
        self.arm.power_off()
        return "Powering off"

    def _brake_release(self, _arg: str) -> str:
        reason = self.arm.brake_release()
        return "Brake releasing" if not reason else f"Failed to execute: brake release ({reason})"

    def _play(self, _arg: str) -> str:
        if self.arm.runtime_state == RuntimeState.PAUSED:
            return "Starting program" if not self.arm.resume_program() else "Failed to execute: play"
        return "Failed to execute: play"  # no loaded .urp program to start in the simulator

    def _stop(self, _arg: str) -> str:
        self.arm.stop_program("stopped from the Dashboard")
        return "Stopped"

    def _pause(self, _arg: str) -> str:
        if self.arm.runtime_state != RuntimeState.PLAYING:
            return "Failed to execute: pause"
        self.arm.pause_program("paused from the Dashboard")
        return "Pausing program"

    def _unlock(self, _arg: str) -> str:
        reason = self.arm.unlock_protective_stop()
        if not reason:
            return "Protective stop releasing"
        if reason == "too early":
            return UNLOCK_TOO_EARLY
        return f"Failed to execute: unlock protective stop ({reason})"

    def _close_safety_popup(self) -> str:
        self.arm.close_safety_popup()
        return "closing safety popup"

    def _restart_safety(self, _arg: str) -> str:
        arm = self.arm
        if arm.emergency_stop_pressed:
            return "Failed to execute: restart safety (the emergency stop is pressed)"
        arm.power_off()
        arm.safety_mode = SafetyMode.NORMAL
        arm.protective_stop_at_s = None
        return "Restarting safety"

    def _load(self, path: str) -> str:
        return f"File not found: {path}"  # the simulator has no program files

    def _loaded_program(self, _arg: str) -> str:
        return f"Loaded program: {self.loaded_program}" if self.loaded_program else "No program loaded"

    def _program_state(self) -> str:
        state = self.arm.runtime_state
        if state in (RuntimeState.PLAYING, RuntimeState.RESUMING):
            return "PLAYING"
        if state in (RuntimeState.PAUSED, RuntimeState.PAUSING):
            return "PAUSED"
        return "STOPPED"

    def _program_label(self) -> str:
        return self.arm.program_name if self.arm.program is not None else "<unnamed>"


class DashboardConnection(ReactorConnection):
    def __init__(self, service: DashboardService, sock: socket.socket, addr: Any) -> None:
        super().__init__(service, sock, addr)
        self.buffer = bytearray()
        self.quitting = False
        self.send_line(GREETING)

    def __repr__(self) -> str:
        return f"<dashboard client {self.addr}>"

    def on_readable(self) -> None:
        data = self.receive(4096)
        if data is None:
            return
        if not data:
            self.close("the client closed the connection")
            return
        self.buffer += data
        while not self.quitting and (end := self.buffer.find(b"\n")) >= 0:
            raw = bytes(self.buffer[:end])
            del self.buffer[: end + 1]
            self._command(raw.decode("latin-1").rstrip("\r"))
        if len(self.buffer) > MAX_LINE_BYTES:
            self.buffer.clear()
            self.send_line(f"could not understand: line longer than {MAX_LINE_BYTES} bytes")

    def _command(self, line: str) -> None:
        if not line.strip():
            return
        reply = self.service.dashboard.reply(line)
        log.debug("%r: %r -> %r", self, line, reply)
        self.send_line(reply)
        if reply == "Disconnected":
            self.quitting = True
            self.on_writable()
            if not self.out:
                self.close("quit")

    def send_line(self, text: str) -> None:
        if len(self.out) > 64 * 1024:
            self.close("the client does not read its replies")
            return
        self.out += text.encode("latin-1", "replace") + b"\n"
        self.on_writable()

    def finished(self) -> bool:
        return self.quitting and not self.out


class DashboardService:
    def __init__(self, reactor: Reactor, version: tuple[int, ...] = (5, 17, 0, 0)) -> None:
        self.reactor = reactor
        self.dashboard = Dashboard(reactor.arm, version)
        self.connections: list[DashboardConnection] = []

    def accept(self, sock: socket.socket, addr: Any) -> None:
        conn = DashboardConnection(self, sock, addr)
        if conn.closed:
            return
        self.connections.append(conn)
        self.reactor.register(sock, conn, write=bool(conn.out))
