"""Dashboard server client (port 29999, PolyScope 5 / CB3): one ASCII line per command and reply.

Every command has a timeout and a checked reply (patterns of ``reference/rtde.md`` §13); a reply
that does not match the success pattern raises :class:`DashboardError` with the controller's text.
State-changing commands need Remote Control; queries work in Local mode too.
"""

from __future__ import annotations

import re
import socket
import time

GREETING = "Connected: Universal Robots Dashboard Server"
ROBOT_MODES = (
    "NO_CONTROLLER", "DISCONNECTED", "CONFIRM_SAFETY", "BOOTING", "POWER_OFF", "POWER_ON", "IDLE",
    "BACKDRIVE", "RUNNING", "UPDATING_FIRMWARE",
)  # fmt: skip


class DashboardError(RuntimeError):
    """A Dashboard command failed, timed out or got an unexpected reply."""

    def __init__(self, command: str, message: str, reply: str | None = None) -> None:
        super().__init__(f"Dashboard {command!r}: {message}")
        self.command = command
        self.reply = reply


class DashboardClient:
    def __init__(self, host: str, port: int = 29999, *, timeout_s: float = 2.0) -> None:
        self.host, self.port, self.timeout_s = host, port, timeout_s
        self._sock: socket.socket | None = None
        self._buf = b""

    # ------------------------------------------------------------------ connection
    @property
    def connected(self) -> bool:
        return self._sock is not None

    def connect(self) -> str:
        """Open the connection and read the greeting line; returns it."""
        try:
            self._sock = socket.create_connection((self.host, self.port), timeout=self.timeout_s)
        except TimeoutError:
            where = f"{self.host}:{self.port}"
            raise DashboardError("connect", f"no answer from {where} within {self.timeout_s} s") from None
        except OSError as exc:
            raise DashboardError(
                "connect",
                f"cannot connect to {self.host}:{self.port}: {exc.strerror or exc}; on PolyScope 5.10+ enable the "
                "Dashboard Server (Settings → Security → Services); PolyScope X before 10.11 has none",
            ) from None
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._buf = b""
        greeting = self._read_line("connect")
        if not greeting.startswith("Connected"):
            self.close()
            raise DashboardError("connect", f"unexpected greeting {greeting!r} (is this a Dashboard server?)", greeting)
        return greeting

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            try:
                sock.close()
            except OSError:
                pass

    def __enter__(self) -> DashboardClient:
        if not self.connected:
            self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ raw exchange
    def command(self, text: str, expect: str, *, timeout_s: float | None = None, failure_hint: str = "") -> re.Match:
        """Send one line, read one line, match ``expect`` (a regex, case-insensitive) or raise."""
        if self._sock is None:
            self.connect()
        assert self._sock is not None
        try:
            self._sock.sendall(text.encode("ascii") + b"\n")
        except OSError as exc:
            self.close()
            raise DashboardError(text, f"connection failed while sending: {exc}") from None
        reply = self._read_line(text, timeout_s)
        match = re.match(expect, reply, re.IGNORECASE)
        if match is None:
            hint = f" {failure_hint}" if failure_hint else ""
            raise DashboardError(text, f"the controller answered {reply!r}.{hint}", reply)
        return match

    def _read_line(self, command: str, timeout_s: float | None = None) -> str:
        assert self._sock is not None
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        while b"\n" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise DashboardError(command, f"no reply within {timeout_s} s")
            self._sock.settimeout(left)
            try:
                data = self._sock.recv(4096)
            except TimeoutError:
                raise DashboardError(command, f"no reply within {timeout_s} s") from None
            except OSError as exc:
                self.close()
                raise DashboardError(command, f"connection failed: {exc}") from None
            if not data:
                self.close()
                raise DashboardError(command, "the Dashboard server closed the connection")
            self._buf += data
            if len(self._buf) > 65536:
                self.close()
                raise DashboardError(command, "reply line longer than 64 KiB: not a Dashboard server")
        line, _, self._buf = self._buf.partition(b"\n")
        return line.decode("utf-8", "replace").strip()

    # ------------------------------------------------------------------ commands (rtde.md §13)
    _REMOTE = "Is the robot in Remote Control (pendant, upper-right corner)?"

    def power_on(self) -> None:
        self.command("power on", r"Powering on", failure_hint=self._REMOTE)

    def power_off(self) -> None:
        self.command("power off", r"Powering off", failure_hint=self._REMOTE)

    def brake_release(self) -> None:
        self.command("brake release", r"Brake releasing", failure_hint=self._REMOTE)

    def play(self) -> None:
        self.command("play", r"Starting program", failure_hint="Is a program loaded and the robot in Remote Control?")

    def stop(self) -> None:
        self.command("stop", r"Stopped", failure_hint=self._REMOTE)

    def pause(self) -> None:
        self.command("pause", r"Pausing program", failure_hint=self._REMOTE)

    def unlock_protective_stop(self) -> None:
        """Release a protective stop. Operator action only, never automatic; refused within 5 s of the stop."""
        self.command(
            "unlock protective stop",
            r"Protective stop releasing",
            failure_hint="UR allows it only 5 s after the stop, after the cause was inspected.",
        )

    def close_safety_popup(self) -> None:
        self.command("close safety popup", r"closing safety popup")

    def close_popup(self) -> None:
        self.command("close popup", r"closing popup")

    def robot_mode(self) -> str:
        """One of :data:`ROBOT_MODES`, e.g. ``"RUNNING"``."""
        return self.command("robotmode", r"Robotmode:\s*(\w+)").group(1).upper()

    def safety_status(self) -> str:
        """e.g. ``"NORMAL"``, ``"PROTECTIVE_STOP"`` (PolyScope 5.4+)."""
        return self.command("safetystatus", r"Safetystatus:\s*(\w+)").group(1).upper()

    def safety_mode(self) -> str:
        return self.command("safetymode", r"Safetymode:\s*(\w+)").group(1).upper()

    def program_state(self) -> tuple[str, str]:
        """(state, loaded program): state is ``STOPPED``, ``PLAYING`` or ``PAUSED``."""
        match = self.command("programState", r"(STOPPED|PLAYING|PAUSED)\s*(.*)$")
        return match.group(1).upper(), match.group(2).strip()

    def running(self) -> bool:
        return self.command("running", r"Program running:\s*(true|false)").group(1).lower() == "true"

    def is_in_remote_control(self) -> bool:
        return self.command("is in remote control", r"(true|false)\s*$").group(1).lower() == "true"

    def polyscope_version(self) -> str:
        """``major.minor.bugfix.build``, e.g. ``"5.15.0.12345"``."""
        return self.command("PolyscopeVersion", r".*?(\d+\.\d+\.\d+\.\d+)").group(1)

    def serial_number(self) -> str:
        return self.command("get serial number", r"(\d+)\s*$").group(1)

    def robot_model(self) -> str:
        return self.command("get robot model", r"(UR\w*)").group(1)

    def wait_for_robot_mode(self, wanted: tuple[str, ...], timeout_s: float, poll_s: float = 0.1) -> str:
        """Poll ``robotmode`` until it is one of ``wanted``; DashboardError naming the last mode on timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            mode = self.robot_mode()
            if mode in wanted:
                return mode
            if time.monotonic() > deadline:
                wanted_text = " or ".join(wanted)
                raise DashboardError("robotmode", f"robot mode is {mode}, not {wanted_text} after {timeout_s} s")
            time.sleep(poll_s)
