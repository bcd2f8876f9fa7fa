"""The driver against fake controllers written here (real sockets on 127.0.0.1, ephemeral ports).

The fakes are deliberately small and scriptable: they answer the RTDE setup requests from the
field table, stream data packages at 500 Hz, run cellctl's program model when a script arrives,
and can misbehave on request (garbage, short/oversized/lying packages, silence, NOT_FOUND, IN_USE).
"""

from __future__ import annotations

import contextlib
import socket
import struct
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest

from cellctl.backend import BackendError
from cellctl.driver import codec as C
from cellctl.driver import fields as F
from cellctl.driver import registers as R
from cellctl.driver.backend import URBackend
from cellctl.driver.client import (
    RtdeClient,
    RtdeConnectionLost,
    RtdeInUse,
    RtdeNotFound,
    RtdeRefused,
    RtdeTimeout,
)
from cellctl.driver.codec import PackageType as T
from cellctl.driver.dashboard import DashboardClient, DashboardError
from cellctl.driver.program import ControlProgramModel, parse_control_program

pytestmark = pytest.mark.timeout(60)


def _listener() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    sock.listen(8)
    sock.settimeout(0.2)
    return sock


def _zero(t: str):
    code, count, _ = F.TYPE_STRUCT[t]
    base = 0.0 if code.endswith("d") else (False if code == "?" else 0)
    return tuple([base] * count) if count > 1 else base


class FakeController:
    """A scriptable RTDE (+ script port) controller. ``values`` holds every output field's value."""

    def __init__(self, *, version=(5, 15, 0, 1), accept_versions=(1, 2), not_found=(), in_use=(),
                 refuse_start=False, silent_on: tuple[T, ...] = (), text_during_handshake=False,
                 program_starts=True, after_start: Callable[[socket.socket], None] | None = None) -> None:
        self.version = C.ControllerVersion(*version)
        self.accept_versions, self.not_found, self.in_use = accept_versions, set(not_found), set(in_use)
        self.refuse_start, self.silent_on, self.text_during_handshake = refuse_start, silent_on, text_during_handshake
        self.program_starts, self.after_start = program_starts, after_start
        self.values: dict[str, object] = {n: _zero(t) for n, t in F.OUTPUT_FIELDS.items()}
        self.values.update(timestamp=41.0, robot_mode=7, safety_mode=1, safety_status=1, runtime_state=1,
                           safety_status_bits=1, robot_status_bits=1, speed_scaling=1.0, target_speed_fraction=1.0)
        self.inputs: dict[str, object] = {}
        self.input_packages = 0
        self.program: ControlProgramModel | None = None
        self.scripts: list[str] = []
        self.lock = threading.Lock()
        self.rtde = _listener()
        self.script = _listener()
        self.port = self.rtde.getsockname()[1]
        self.script_port = self.script.getsockname()[1]
        self._stop = threading.Event()
        self._conns: list[socket.socket] = []
        self._threads = [threading.Thread(target=self._accept_rtde, daemon=True),
                         threading.Thread(target=self._accept_script, daemon=True)]
        for thread in self._threads:
            thread.start()

    def close(self) -> None:
        self._stop.set()
        for sock in [self.rtde, self.script, *self._conns]:
            with contextlib.suppress(OSError):
                sock.close()
        for thread in self._threads:
            thread.join(timeout=2)

    def drop_connections(self) -> None:
        for sock in self._conns:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
                sock.close()

    # -------------------------------------------------------------- RTDE
    def _accept_rtde(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.rtde.accept()
            except (TimeoutError, OSError):
                continue
            self._conns.append(conn)
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, conn: socket.socket) -> None:
        reader, protocol = C.FrameReader(), 1
        output: C.Recipe | None = None
        inputs: dict[int, C.Recipe] = {}
        streaming = threading.Event()
        conn.settimeout(0.2)
        try:
            while not self._stop.is_set():
                try:
                    data = conn.recv(65536)
                except TimeoutError:
                    continue
                if not data:
                    return
                for package in reader.packages(data):
                    if package.type in self.silent_on:
                        continue
                    if self.text_during_handshake and package.type != T.DATA_PACKAGE:
                        conn.sendall(C.encode_text_message(C.TextMessage("SafetySetup not confirmed", "ctrl", 2)))
                    if package.type == T.REQUEST_PROTOCOL_VERSION:
                        wanted = C.decode_request_protocol_version(package.payload)
                        ok = wanted in self.accept_versions
                        conn.sendall(C.encode_protocol_version_reply(ok))
                        protocol = wanted if ok else protocol
                    elif package.type == T.GET_URCONTROL_VERSION:
                        conn.sendall(C.encode_urcontrol_version_reply(self.version))
                    elif package.type == T.CONTROL_PACKAGE_SETUP_OUTPUTS:
                        request = C.decode_setup_outputs_request(package.payload, protocol=protocol)
                        types = ["NOT_FOUND" if n in self.not_found or n not in F.OUTPUT_FIELDS else F.OUTPUT_FIELDS[n]
                                 for n in request.names]
                        ok = "NOT_FOUND" not in types
                        conn.sendall(C.encode_setup_outputs_reply(1 if ok else 0, types, protocol=protocol))
                        output = C.Recipe(1, request.names, tuple(types), with_id=protocol == 2) if ok else None
                    elif package.type == T.CONTROL_PACKAGE_SETUP_INPUTS:
                        request = C.decode_setup_inputs_request(package.payload)
                        if any(n in self.in_use for n in request.names):
                            conn.sendall(C.encode_setup_inputs_reply(0, ["IN_USE"] * len(request.names)))
                        else:
                            rid = len(inputs) + 1
                            inputs[rid] = C.Recipe.for_inputs(rid, request.names)
                            conn.sendall(C.encode_setup_inputs_reply(rid, inputs[rid].types))
                    elif package.type == T.CONTROL_PACKAGE_START:
                        ok = output is not None and not self.refuse_start
                        conn.sendall(C.encode_start_reply(ok))
                        if ok and self.after_start is not None:
                            self.after_start(conn)
                        elif ok:
                            streaming.set()
                            threading.Thread(target=self._stream, args=(conn, output, streaming), daemon=True).start()
                    elif package.type == T.CONTROL_PACKAGE_PAUSE:
                        streaming.clear()
                        conn.sendall(C.encode_pause_reply(True))
                    elif package.type == T.DATA_PACKAGE:
                        recipe = inputs.get(C.peek_recipe_id(package.payload))
                        if recipe is not None:
                            with self.lock:
                                self.inputs.update(recipe.decode_dict(package.payload))
                                self.input_packages += 1
        except (OSError, C.RtdeProtocolError):
            return
        finally:
            streaming.clear()
            with contextlib.suppress(OSError):
                conn.close()

    def _stream(self, conn: socket.socket, recipe: C.Recipe, streaming: threading.Event) -> None:
        next_t = time.monotonic()
        while streaming.is_set() and not self._stop.is_set():
            with self.lock:
                self._cycle()
                package = recipe.encode([self.values[n] for n in recipe.names])
            try:
                conn.sendall(package)
            except OSError:
                return
            next_t += 0.002
            time.sleep(max(0.0, next_t - time.monotonic()))

    def _cycle(self) -> None:
        self.values["timestamp"] = float(self.values["timestamp"]) + 0.002
        program = self.program
        if program is None or not program.running:
            return
        motion = program.step(self.inputs, 0.0)
        self.values.update(program.outputs)
        if motion.kind == "speedj":
            self.values["actual_qd"] = motion.qd_rad_s
            q = np.asarray(self.values["actual_q"]) + 0.002 * np.asarray(motion.qd_rad_s)
            self.values["actual_q"] = tuple(q.tolist())
        if not program.running:
            self.values["runtime_state"] = 1

    # -------------------------------------------------------------- script port
    def _accept_script(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.script.accept()
            except (TimeoutError, OSError):
                continue
            self._conns.append(conn)
            text = b""
            conn.settimeout(1.0)
            with contextlib.suppress(OSError):
                while not text.rstrip().endswith(b"\nend"):
                    chunk = conn.recv(65536)
                    if not chunk:
                        break
                    text += chunk
            self.scripts.append(text.decode())
            info = parse_control_program(text.decode())
            if info is not None and self.program_starts:
                with self.lock:
                    self.program = ControlProgramModel(info.watchdog_hz)
                    self.program.start(self.inputs)
                    self.values.update(self.program.outputs)
                    self.values["runtime_state"] = 2


class FakeDashboard:
    """Answers Dashboard commands from a dict (command → reply line); unknown commands get no reply."""

    def __init__(self, replies: dict[str, str], greeting: str = "Connected: Universal Robots Dashboard Server") -> None:
        self.replies, self.greeting, self.received = replies, greeting, []
        self.sock = _listener()
        self.port = self.sock.getsockname()[1]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except (TimeoutError, OSError):
                continue
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, conn: socket.socket) -> None:
        with contextlib.suppress(OSError), conn:
            conn.sendall(self.greeting.encode() + b"\n")
            buf = b""
            conn.settimeout(0.2)
            while not self._stop.is_set():
                try:
                    data = conn.recv(4096)
                except TimeoutError:
                    continue
                if not data:
                    return
                buf += data
                while b"\n" in buf:
                    line, _, buf = buf.partition(b"\n")
                    command = line.decode().strip()
                    self.received.append(command)
                    if command in self.replies:
                        conn.sendall(self.replies[command].encode() + b"\n")

    def close(self) -> None:
        self._stop.set()
        self.sock.close()
        self._thread.join(timeout=2)


@pytest.fixture
def fake():
    controllers: list[FakeController] = []

    def make(**kwargs) -> FakeController:
        controllers.append(FakeController(**kwargs))
        return controllers[-1]

    yield make
    for controller in controllers:
        controller.close()


def _handshake(client: RtdeClient, outputs=("timestamp", "actual_q")) -> C.Recipe:
    client.connect()
    client.negotiate_protocol()
    client.get_controller_version()
    recipe = client.setup_outputs(outputs)
    client.setup_inputs(R.COMMAND_RECIPE)
    client.start()
    return recipe


# ================================================================== client: handshake and stream
def test_handshake_and_newest_state(fake) -> None:
    ctrl = fake()
    with RtdeClient("127.0.0.1", ctrl.port, timeout_s=5) as client:
        _handshake(client)
        assert client.protocol == 2 and client.controller_version.major == 5
        assert client.max_frequency_hz() == 500.0
        (t0, q), _ = client.receive(2.0)
        assert t0 > 40.0 and len(q) == 6
        time.sleep(0.1)  # ~50 packages queue up
        (t1, _), skipped = client.receive(2.0)
        assert skipped >= 5, "receive() must drain the backlog and hand back the newest package only"
        assert t1 > t0 + 0.05
        assert client.skipped_total >= skipped


def test_inputs_reach_the_controller(fake) -> None:
    ctrl = fake()
    with RtdeClient("127.0.0.1", ctrl.port) as client:
        _handshake(client)
        recipe = client.input_recipes[0]
        client.send(recipe.encode([1, 7, 9, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 5.0, 0.002, 4.0]))
        deadline = time.monotonic() + 5
        while ctrl.input_packages == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert ctrl.inputs[R.field("sequence")] == 7
        assert ctrl.inputs[R.field("qd_target_5")] == 0.6


def test_protocol_v1_fallback(fake) -> None:
    ctrl = fake(accept_versions=(1,), version=(3, 15, 0, 1))
    with RtdeClient("127.0.0.1", ctrl.port) as client:
        recipe = _handshake(client, ("timestamp", "robot_mode"))
        assert client.protocol == 1 and not recipe.with_id
        assert client.max_frequency_hz() == 125.0
        (t, mode), _ = client.receive(2.0)
        assert t > 40 and mode == 7


def test_no_protocol_accepted(fake) -> None:
    ctrl = fake(accept_versions=())
    with RtdeClient("127.0.0.1", ctrl.port) as client:
        client.connect()
        with pytest.raises(RtdeRefused, match="refused protocol versions 2 and 1"):
            client.negotiate_protocol()


def test_text_messages_during_handshake_are_tolerated(fake) -> None:
    ctrl = fake(text_during_handshake=True)
    with RtdeClient("127.0.0.1", ctrl.port) as client:
        _handshake(client)
        client.receive(2.0)
        assert any("SafetySetup" in m.message for m in client.messages)


# ================================================================== client: refusals
def test_not_found_names_fields_and_versions(fake) -> None:
    ctrl = fake(not_found={"payload_inertia"})
    with RtdeClient("127.0.0.1", ctrl.port) as client:
        client.connect()
        client.negotiate_protocol()
        client.get_controller_version()
        with pytest.raises(RtdeNotFound) as info:
            client.setup_outputs(["timestamp", "payload_inertia"])
    assert info.value.fields == ("payload_inertia",)
    assert info.value.step == "setup outputs"
    assert "payload_inertia" in str(info.value) and "5.11" in str(info.value) and "5.15.0.1" in str(info.value)


def test_fields_newer_than_the_controller_are_refused_before_asking(fake) -> None:
    ctrl = fake(version=(5, 2, 0, 1))
    with RtdeClient("127.0.0.1", ctrl.port) as client:
        client.connect()
        client.negotiate_protocol()
        client.get_controller_version()
        with pytest.raises(RtdeNotFound) as info:
            client.setup_inputs(R.COMMAND_RECIPE)
    assert "input_int_register_24" in info.value.fields
    assert "PolyScope ≥ 5.3" in str(info.value)


def test_in_use_explains_the_owner(fake) -> None:
    ctrl = fake(in_use={R.field("command")})
    with RtdeClient("127.0.0.1", ctrl.port) as client:
        client.connect()
        client.negotiate_protocol()
        client.get_controller_version()
        client.setup_outputs(["timestamp"])
        with pytest.raises(RtdeInUse) as info:
            client.setup_inputs(R.COMMAND_RECIPE)
    text = str(info.value)
    assert "IN_USE" in text and "another RTDE client" in text and "fieldbus" in text
    assert R.field("command") in info.value.fields


def test_start_refused(fake) -> None:
    ctrl = fake(refuse_start=True)
    with RtdeClient("127.0.0.1", ctrl.port) as client:
        client.connect()
        client.negotiate_protocol()
        client.setup_outputs(["timestamp"])
        with pytest.raises(RtdeRefused, match="START"):
            client.start()


@pytest.mark.parametrize(
    ("silent", "step"),
    [(T.REQUEST_PROTOCOL_VERSION, "protocol"), (T.GET_URCONTROL_VERSION, "controller version"),
     (T.CONTROL_PACKAGE_SETUP_OUTPUTS, "setup outputs"), (T.CONTROL_PACKAGE_START, "start")],
)
def test_timeouts_name_the_step(fake, silent: T, step: str) -> None:
    ctrl = fake(silent_on=(silent,))
    with RtdeClient("127.0.0.1", ctrl.port, timeout_s=0.3) as client:
        t0 = time.monotonic()
        with pytest.raises(RtdeTimeout) as info:
            _handshake(client, ("timestamp",))
        assert time.monotonic() - t0 < 10
    assert info.value.step == step and "0.3 s" in str(info.value)


def test_no_stream_after_start_times_out(fake) -> None:
    ctrl = fake(after_start=lambda conn: None)
    with RtdeClient("127.0.0.1", ctrl.port, timeout_s=2) as client:
        _handshake(client, ("timestamp",))
        with pytest.raises(RtdeTimeout, match="no data package"):
            client.receive(0.2)


def test_connection_refused_is_clear() -> None:
    sock = _listener()
    port = sock.getsockname()[1]
    sock.close()
    with pytest.raises(RtdeConnectionLost, match=f"cannot connect to 127.0.0.1:{port}"):
        RtdeClient("127.0.0.1", port, timeout_s=1).connect()


# ================================================================== client: bad bytes from the controller
def _sender(payload: bytes) -> Callable[[socket.socket], None]:
    return lambda conn: conn.sendall(payload)


_GOOD = C.Recipe.for_outputs(1, ["timestamp", "actual_q"]).encode([42.0, (0.0,) * 6])


@pytest.mark.parametrize(
    ("stream", "match"),
    [
        (b"\x00\x00garbage-garbage", "framing"),
        (b"\x00\x02\x55", "framing"),
        (_GOOD[:-8], "no data package"),  # short: never completes
        (struct.pack(">HB", len(_GOOD) - 8, 0x55) + _GOOD[3:-8], "short DATA_PACKAGE"),
        (struct.pack(">HB", len(_GOOD) + 8, 0x55) + _GOOD[3:] + b"\x00" * 8, "oversized DATA_PACKAGE"),
        (struct.pack(">HB", len(_GOOD), 0x55) + b"\x07" + _GOOD[4:], "recipe id 7"),
        (bytes(range(256)) * 4, "framing|DATA_PACKAGE"),
    ],
    ids=["zero-size", "size-below-header", "truncated", "short", "oversized", "wrong-recipe", "garbage"],
)
def test_garbage_from_the_controller_gives_a_clear_error(fake, stream: bytes, match: str) -> None:
    ctrl = fake(after_start=_sender(stream))
    with RtdeClient("127.0.0.1", ctrl.port, timeout_s=2) as client:
        _handshake(client)
        with pytest.raises((RtdeConnectionLost, RtdeTimeout), match=match):
            client.receive(0.5)


def test_unknown_package_types_are_skipped(fake) -> None:
    ctrl = fake(after_start=_sender(b"\x00\x05\x41ab" + _GOOD))
    with RtdeClient("127.0.0.1", ctrl.port, timeout_s=2) as client:
        _handshake(client)
        (t, _), _ = client.receive(1.0)
        assert t == 42.0 and client.unknown_packages == 1


def test_controller_closing_is_reported(fake) -> None:
    ctrl = fake(after_start=lambda conn: conn.shutdown(socket.SHUT_RDWR))
    with RtdeClient("127.0.0.1", ctrl.port, timeout_s=2) as client:
        _handshake(client)
        with pytest.raises(RtdeConnectionLost, match="closed the connection|reset"):
            client.receive(1.0)


def test_malformed_setup_reply() -> None:
    sock = _listener()
    port = sock.getsockname()[1]

    def serve() -> None:
        conn, _ = sock.accept()
        conn.recv(64)
        conn.sendall(b"\x00\x06\x56\x01\x02\x03")  # protocol reply of 3 bytes instead of 1
        time.sleep(0.5)
        conn.close()

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    with RtdeClient("127.0.0.1", port, timeout_s=2) as client:
        client.connect()
        with pytest.raises(RtdeConnectionLost, match="protocol: malformed reply.*oversized"):
            client.negotiate_protocol()
    thread.join(2)
    sock.close()


# ================================================================== dashboard
_DASH_OK = {
    "power on": "Powering on",
    "brake release": "Brake releasing",
    "robotmode": "Robotmode: RUNNING",
    "safetystatus": "Safetystatus: PROTECTIVE_STOP",
    "programState": "PLAYING cellctl_control",
    "unlock protective stop": "Cannot unlock protective stop until 5s after occurrence. Always inspect cause",
    "close safety popup": "closing safety popup",
    "is in remote control": "true",
    "PolyscopeVersion": "URSoftware 5.15.0.12345 (Jan 01 2024)",
    "play": "Failed to execute: play",
    "stop": "Stopped",
    "running": "Program running: true",
}


def test_dashboard_commands_and_checked_replies() -> None:
    server = FakeDashboard(_DASH_OK)
    try:
        with DashboardClient("127.0.0.1", server.port, timeout_s=1.0) as dash:
            dash.power_on()
            dash.brake_release()
            assert dash.robot_mode() == "RUNNING"
            assert dash.safety_status() == "PROTECTIVE_STOP"
            assert dash.program_state() == ("PLAYING", "cellctl_control")
            assert dash.is_in_remote_control() is True
            assert dash.polyscope_version() == "5.15.0.12345"
            assert dash.running() is True
            dash.close_safety_popup()
            dash.stop()
            with pytest.raises(DashboardError, match="5 s after the stop") as info:
                dash.unlock_protective_stop()
            assert "Cannot unlock" in info.value.reply
            with pytest.raises(DashboardError, match="Failed to execute: play"):
                dash.play()
            with pytest.raises(DashboardError, match="no reply within 0.2 s"):
                dash.command("pause", r"Pausing program", timeout_s=0.2)
        assert server.received[:2] == ["power on", "brake release"]
    finally:
        server.close()


def test_dashboard_wrong_greeting_and_refused_port() -> None:
    server = FakeDashboard({}, greeting="HTTP/1.1 400 Bad Request")
    try:
        with pytest.raises(DashboardError, match="unexpected greeting"):
            DashboardClient("127.0.0.1", server.port, timeout_s=1.0).connect()
    finally:
        server.close()
    with pytest.raises(DashboardError, match="cannot connect"):
        DashboardClient("127.0.0.1", server.port, timeout_s=1.0).connect()


# ================================================================== URBackend against the fakes
def _backend(ctrl: FakeController, dash: FakeDashboard | None = None, **kwargs) -> URBackend:
    options = dict(rtde_port=ctrl.port, script_port=ctrl.script_port, dashboard_port=dash.port if dash else None,
                   require_remote_control=dash is not None, watchdog_hz=10.0, connect_timeout_s=5.0,
                   program_start_timeout_s=8.0, read_timeout_s=1.0)  # generous: the CI machine is shared
    options.update(kwargs)
    return URBackend("127.0.0.1", **options)


def test_backend_end_to_end_on_the_fake(fake) -> None:
    ctrl = fake()
    backend = _backend(ctrl)
    try:
        assert parse_control_program(ctrl.scripts[0]).watchdog_hz == 10.0
        state = backend.read()
        assert state.program_running and state.can_move
        for _ in range(20):
            backend.read()
            backend.send_speedj(np.array([0.1, 0, 0, 0, 0, -0.1]), 2.0)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            state = backend.read()
            backend.send_speedj(np.array([0.1, 0, 0, 0, 0, -0.1]), 2.0)
            if backend.program_status.state == R.ProgramState.SPEEDJ:
                break
        assert backend.program_status.watchdog_hz == 10.0
        assert state.qd_rad_s[0] == pytest.approx(0.1) or backend.read().qd_rad_s[0] == pytest.approx(0.1)
        assert _eventually(lambda: ctrl.inputs[R.field("sequence")] == backend._sequence)
        seq = backend._sequence
        backend.send_speedj(np.zeros(6), 2.0)
        assert _eventually(lambda: ctrl.inputs[R.field("sequence")] == seq + 1)
        backend.stop()
        assert _eventually(lambda: ctrl.inputs[R.field("command")] == R.Command.STOP)
        with pytest.raises(ValueError, match="finite"):
            backend.send_speedj(np.array([np.nan, 0, 0, 0, 0, 0]), 2.0)
        assert ctrl.inputs[R.field("command")] == R.Command.STOP
        backend.send_speedj(np.zeros(6), 2.0)  # the first send after a stop releases the latch: IDLE
        assert _eventually(lambda: ctrl.inputs[R.field("command")] == R.Command.IDLE)
    finally:
        backend.close()
    assert _eventually(lambda: ctrl.inputs[R.field("command")] == R.Command.EXIT)


def _eventually(predicate: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def test_backend_lost_link_raises_once_and_waits_for_reconnect(fake) -> None:
    ctrl = fake()
    backend = _backend(ctrl)
    try:
        backend.read()
        ctrl.drop_connections()
        with pytest.raises(BackendError, match="robot link lost.*reconnect"):
            for _ in range(500):
                backend.read()
                backend.send_speedj(np.zeros(6), 2.0)
        with pytest.raises(BackendError, match="link is down"):
            backend.read()
        with pytest.raises(BackendError, match="link is down"):
            backend.send_speedj(np.zeros(6), 2.0)
        backend.stop()  # never raises
        backend.reconnect()
        assert backend.read().program_running
        assert ctrl.inputs[R.field("command")] == R.Command.IDLE  # nothing resumed by itself
        assert len(ctrl.scripts) == 2
    finally:
        backend.close()


def test_backend_refuses_a_protective_stop(fake) -> None:
    ctrl = fake()
    ctrl.values.update(safety_status=3, safety_mode=3, safety_status_bits=1 << 2 | 1 << 10)
    with pytest.raises(BackendError, match="protective stop is active.*unlock"):
        _backend(ctrl)


def test_backend_refuses_a_powered_off_robot(fake) -> None:
    ctrl = fake()
    ctrl.values.update(robot_mode=3)
    with pytest.raises(BackendError, match="robot mode POWER_OFF.*power on"):
        _backend(ctrl)


def test_backend_reports_another_program(fake) -> None:
    ctrl = fake(program_starts=False)
    ctrl.values.update(runtime_state=2)
    with pytest.raises(BackendError, match="another program is running"):
        _backend(ctrl, program_start_timeout_s=1.0)


def test_backend_reports_a_program_that_never_starts(fake) -> None:
    ctrl = fake(program_starts=False)
    with pytest.raises(BackendError, match="did not start within 0.5 s.*runtime state stayed STOPPED"):
        _backend(ctrl, program_start_timeout_s=0.5)


def test_backend_reports_local_control(fake) -> None:
    ctrl = fake()
    dash = FakeDashboard({**_DASH_OK, "is in remote control": "false"})
    try:
        with pytest.raises(BackendError, match="Local control: enable Remote Control"):
            _backend(ctrl, dash)
        assert ctrl.scripts == []
    finally:
        dash.close()


def test_backend_reports_in_use(fake) -> None:
    ctrl = fake(in_use={R.field("command")})
    with pytest.raises(BackendError, match="IN_USE"):
        _backend(ctrl)
