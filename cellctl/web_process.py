"""The web process: the voice/REST API (FastAPI under uvicorn) in its own OS process (DESIGN.md §2).

It joins the cell through :class:`ChannelCellLink`, a :class:`~cellctl.cell_link.CellLink` backed
by the loop's non-blocking channels and its shared-memory telemetry: ``status()`` reads the
telemetry ring, ``send_loop_command`` writes the loop's mailbox, robot events (predictor warnings,
loop faults) arrive on a channel that the supervisor fills. Nothing here can make the loop wait.

The supervisor binds the listening socket (so a busy port is reported before anything starts,
and port 0 gives an ephemeral one) and passes it to the spawned process. The process ignores
SIGINT (Ctrl-C is the supervisor's: it stops the robot first), leaves on SIGTERM, and leaves by
itself when its parent dies.
"""

from __future__ import annotations

import collections
import logging
import math
import multiprocessing
import os
import signal
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from cellctl.channels import Channel, ChannelError
from cellctl.child import ChildHandle
from cellctl.config import CellConfig
from cellctl.messages import FusedCommand, GestureEvent, LoopCommand, PredictorWarning, VoiceInput
from cellctl.telemetry import STATUS_NAMES, TelemetryHandle, TelemetryReader

log = logging.getLogger("cellctl.web")
TIMING_REFRESH_S = 0.5  # the timing percentiles copy ~2500 telemetry rows: not on every request


@dataclass(frozen=True)
class WebChannels:
    """What the web process shares with the rest of the cell (picklable)."""

    mailbox: Channel  # LoopCommand → the loop (many writers)
    telemetry: TelemetryHandle  # the loop's telemetry ring (read only here)
    robot_events: Channel  # PredictorWarning / dict ← supervisor, predictor, task layer
    fusion_in: Channel  # VoiceInput / GestureEvent → the fusion's time manager
    fused: Channel | None = None  # FusedCommand ← fusion, newest last


@dataclass(frozen=True)
class CellInfo:
    """Static facts about the running cell for /v1/status."""

    backend: str
    robot: str
    human_source: str
    started_at: float = field(default_factory=time.time)
    extra: dict = field(default_factory=dict)


class ChannelCellLink:
    """A :class:`~cellctl.cell_link.CellLink` over the loop's channels and telemetry; never blocks."""

    def __init__(self, channels: WebChannels, info: CellInfo, window_ticks: int = 2500) -> None:
        self._channels = channels
        self._reader = TelemetryReader(channels.telemetry)
        self._info = info
        self._window = window_ticks
        self._lock = threading.Lock()  # the app may call from several threads; the reader has one cursor
        self._fused: collections.deque[FusedCommand] = collections.deque(maxlen=256)
        self._fused_count = 0
        self._last_warning: PredictorWarning | None = None
        self._warning_count = 0
        self._timing: dict[str, Any] = {}
        self._timing_at = -math.inf
        self.counters: collections.Counter[str] = collections.Counter()

    def status(self) -> dict[str, Any]:
        """The latest tick on every call; the timing window's percentiles at most every ``TIMING_REFRESH_S``."""
        with self._lock:
            now = time.monotonic()
            if not self._timing or now - self._timing_at >= TIMING_REFRESH_S:
                self._timing = self._reader.summary(self._window).get("timing", {})
                self._timing_at = now
            summary = {
                "loop_status": STATUS_NAMES.get(self._reader.status, "unknown"),
                "ticks": self._reader.head,
                "realtime": self._reader.realtime(),
                "timing": self._timing,
                "latest": self._reader.latest(),
            }
            self._drain_fused()
            fused = self._fused[-1] if self._fused else None
        body = status_body(summary, self._info, self._last_warning, self.counters)
        body["predictor"]["warnings"] = self._warning_count
        body["fusion"] = {"last_fused": _fused_body(fused), "fused": self._fused_count}
        return body

    def send_loop_command(self, command: LoopCommand) -> None:
        self._put(self._channels.mailbox, command, "loop_commands")

    def send_voice_input(self, voice: VoiceInput) -> None:
        self._put(self._channels.fusion_in, voice, "voice_inputs")

    def send_gesture_event(self, gesture: GestureEvent) -> None:
        self._put(self._channels.fusion_in, gesture, "gesture_events")

    def poll_robot_events(self) -> list[PredictorWarning | dict[str, Any]]:
        with self._lock:
            events = self._channels.robot_events.poll()
        for event in events:
            if isinstance(event, PredictorWarning):
                self._last_warning = event
                self._warning_count += 1
        self.counters["robot_events"] += len(events)
        return events

    def latest_fused(self, limit: int = 20) -> list[FusedCommand]:
        with self._lock:
            self._drain_fused()
            return list(self._fused)[-limit:]

    def _drain_fused(self) -> None:
        """Take the fused commands the perception process published (caller holds the lock)."""
        if self._channels.fused is not None:
            new = [f for f in self._channels.fused.poll() if isinstance(f, FusedCommand)]
            self._fused.extend(new)
            self._fused_count += len(new)

    def _put(self, channel: Channel, message: Any, counter: str) -> None:
        try:
            kept = channel.put(message)
        except ChannelError as exc:
            self.counters[f"{counter}_rejected"] += 1
            raise ValueError(str(exc)) from None
        self.counters[counter] += 1
        if not kept:
            self.counters[f"{counter}_dropped_oldest"] += 1


def status_body(
    summary: dict[str, Any], info: CellInfo, warning: PredictorWarning | None, counters: Any
) -> dict[str, Any]:
    """The JSON body of /v1/status: robot, safety and loop figures from a telemetry summary."""
    row = summary.get("latest") or {}
    loop = {
        "status": summary.get("loop_status"),
        "state": row.get("state", "unknown"),
        "ticks": summary.get("ticks", 0),
        "trajectory_id": _int(row.get("trajectory_id")),
        "s": row.get("s"),
        "s_end": row.get("s_end"),
        "timing": summary.get("timing", {}),
        "realtime": summary.get("realtime", {}),
        "overruns": _int(row.get("overruns")),
        "missed_cycles": _int(row.get("missed_cycles")),
        "mailbox_dropped": _int(row.get("mailbox_dropped")),
        "commands": _int(row.get("commands")),
        "commands_rejected": _int(row.get("commands_rejected")),
    }
    robot = {
        "backend": info.backend,
        "address": info.robot,
        "can_move": _bool(row.get("can_move")),
        "robot_mode": _int(row.get("robot_mode")),
        "safety_status": _int(row.get("safety_status")),
        "program_running": _bool(row.get("program_running")),
        "protective_stop": _bool(row.get("robot_protective_stop")),
        "emergency_stop": _bool(row.get("robot_emergency_stop")),
        "speed_scaling": row.get("speed_scaling"),
        "t_robot_s": row.get("t_robot"),
        "q_rad": row.get("q"),
        "qd_rad_s": row.get("qd"),
        "qd_cmd_rad_s": row.get("qd_cmd"),
        "tcp_pose": row.get("tcp_pose"),
    }
    safety = {
        "alpha": row.get("alpha"),
        "alpha_safety": row.get("alpha_safety"),
        "limited_by": row.get("limited_by"),
        "min_separation_m": row.get("min_separation_m"),
        "v_approach_m_s": row.get("v_approach_m_s"),
        "v_lim_m_s": row.get("v_lim_m_s"),
        "robot_part": row.get("robot_part"),
        "human_part": row.get("human_part"),
        "ssm_protective_stop": _bool(row.get("ssm_protective_stop")),
        "human": {
            "source": info.human_source,
            "valid": _bool(row.get("human_valid")),
            "reason": row.get("human_reason"),
            "age_s": row.get("human_age_s"),
            "parts": _int(row.get("human_count")),
        },
    }
    body: dict[str, Any] = {
        "cell": {"uptime_s": round(time.time() - info.started_at, 3), **info.extra},
        "robot": robot,
        "safety": safety,
        "loop": loop,
        "predictor": {"last_warning": _warning_body(warning)},
        "web": dict(counters),
    }
    return body


def _warning_body(warning: PredictorWarning | None) -> dict[str, Any] | None:
    if warning is None:
        return None
    return {
        "trajectory_id": warning.trajectory_id,
        "text": warning.text,
        "seconds_lost": warning.seconds_lost,
        "slowdown_in_s": warning.slowdown_in_s,
        "robot_part": warning.robot_part,
        "human_part": warning.human_part,
        "near_area": warning.near_area,
        "min_separation_m": warning.min_separation_m,
        "suggested_action": warning.suggested_action,
        "stamp_s": warning.stamp_s,
    }


def _fused_body(fused: FusedCommand | None) -> dict[str, Any] | None:
    if fused is None:
        return None
    return {
        "command": fused.command.name,
        "area": fused.area,
        "wait_time_s": fused.wait_time_s,
        "confidence": fused.confidence,
        "stamp_s": fused.stamp_s,
        "gestures": [g.gesture.name for g in fused.gestures],
        "voices": [v.command.name for v in fused.voices],
    }


def _int(value: Any) -> int | None:
    return int(value) if isinstance(value, (int, float)) and math.isfinite(value) else None


def _bool(value: Any) -> bool | None:
    return bool(value) if isinstance(value, (int, float)) and math.isfinite(value) else None


# ---------------------------------------------------------------------------------- the app
def build_app(config: CellConfig, link: ChannelCellLink, tokens: dict[str, set[str]] | None = None) -> Any:
    """The voice API's app with this link; ``tokens`` None: from ``$CELLCTL_TOKENS`` / the token file."""
    from cellctl.voice_api.app import create_app

    return create_app(config, link, tokens=tokens)


# ---------------------------------------------------------------------------------- process
@dataclass(frozen=True)
class WebSpec:
    """Everything the web process is started with (picklable; the socket travels as a descriptor)."""

    config: CellConfig
    channels: WebChannels
    info: CellInfo
    sock: socket.socket
    parent_pid: int
    tokens: dict[str, set[str]] | None = None  # bearer token -> scopes; None: the voice API reads its env
    log_level: str = "warning"


def bind_listener(host: str, port: int) -> socket.socket:
    """The web API's listening socket; a clear error when the address is taken."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    # proto IPPROTO_TCP, not 0: asyncio sets TCP_NODELAY only on sockets whose proto says TCP (accepted
    # sockets inherit the listener's), and without it every small response waits ~40 ms for Nagle.
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
        sock.listen(128)
    except OSError as exc:
        sock.close()
        raise OSError(
            f"cannot listen on {host}:{port} for the web API ({exc.strerror or exc}); "
            "choose another with --port or voice.port"
        ) from None
    return sock


def web_process_main(spec: WebSpec) -> None:
    """Entry point of the web process (spawned)."""
    import uvicorn

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s web[%(process)d] %(levelname)s %(message)s")
    link = ChannelCellLink(spec.channels, spec.info)
    app = build_app(spec.config, link, spec.tokens)
    server = _QuietServer(uvicorn.Config(app, log_level=spec.log_level, access_log=False, lifespan="auto"))
    signal.signal(signal.SIGTERM, lambda *_: setattr(server, "should_exit", True))
    threading.Thread(target=_watch_parent, args=(spec.parent_pid, server), daemon=True, name="parent-watch").start()
    server.run(sockets=[spec.sock])


class _QuietServer:
    """uvicorn.Server without its own signal handlers (the supervisor owns Ctrl-C)."""

    def __new__(cls, config: Any) -> Any:
        import contextlib

        import uvicorn

        class Server(uvicorn.Server):
            @contextlib.contextmanager
            def capture_signals(self):  # noqa: D401 - uvicorn hook
                yield

        return Server(config)


def _watch_parent(parent_pid: int, server: Any) -> None:
    while not server.should_exit:
        if os.getppid() != parent_pid:
            log.error("the supervisor (pid %d) is gone; the web process exits", parent_pid)
            server.should_exit = True
            return
        time.sleep(0.5)


class WebProcess(ChildHandle):
    """The web API in its own process; ``start()`` returns once it answers /healthz."""

    def __init__(self, config: CellConfig, channels: WebChannels, info: CellInfo, host: str | None = None,
                 port: int | None = None, tokens: dict[str, set[str]] | None = None) -> None:  # fmt: skip
        self.config = config
        self.host = host if host is not None else config.voice.bind_host
        self.sock = bind_listener(self.host, config.voice.port if port is None else port)
        self.port = int(self.sock.getsockname()[1])
        self.spec = WebSpec(config, channels, info, self.sock, os.getpid(), tokens)
        self._process: Any = None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"

    def start(self, timeout_s: float = 60.0) -> None:
        """:meth:`spawn` and :meth:`wait_ready`."""
        self.spawn()
        self.wait_ready(timeout_s)

    def spawn(self) -> None:
        """Start the process without waiting for it (it imports the web stack meanwhile)."""
        ctx = multiprocessing.get_context("spawn")
        self._process = ctx.Process(target=web_process_main, args=(self.spec,), name="cellctl-web", daemon=True)
        self._process.start()
        self.sock.close()  # the child holds its own descriptor

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        """Return once /healthz answers 200; raises RuntimeError if the process exits or is too slow."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if not self._process.is_alive():
                raise RuntimeError(f"the web process exited with code {self._process.exitcode} while starting")
            if _healthy(self.host, self.port):
                return
            time.sleep(0.05)
        self.kill()
        raise RuntimeError(f"the web process did not answer /healthz within {timeout_s:.0f} s")



def _healthy(host: str, port: int) -> bool:
    host = {"0.0.0.0": "127.0.0.1", "": "127.0.0.1", "::": "::1"}.get(host, host)
    try:
        with socket.create_connection((host, port), timeout=1.0) as conn:
            conn.sendall(f"GET /healthz HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n".encode())
            return conn.recv(64).startswith(b"HTTP/1.1 200")
    except OSError:
        return False
