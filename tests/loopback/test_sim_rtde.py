"""sim_backend's RTDE server over real sockets on 127.0.0.1 (ephemeral ports), with raw clients.

The clients here build and parse packages with ``struct`` and their own type table (from
reference/rtde.md §7–§8), not with cellctl's codec, so the server is checked independently.
Rates are checked loosely and timing in the controller's own ``timestamp`` (the machine is loaded).
"""

from __future__ import annotations

import socket
import struct
import time

import numpy as np
import pytest

from cellctl.driver import registers as R
from cellctl.driver.program import render_control_program
from sim_backend.arm import ArmOptions
from sim_backend.rtde_server import RtdeOptions
from sim_backend.server import SimServer

pytestmark = pytest.mark.timeout(60)

Q0 = np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0])

# UR's types (rtde.md §8) as struct codes, written out here independently of cellctl.driver.fields
CODE_OF = {"DOUBLE": "d", "VECTOR6D": "6d", "VECTOR3D": "3d", "INT32": "i", "UINT32": "I", "UINT64": "Q",
           "VECTOR6INT32": "6i", "BOOL": "?", "UINT8": "B"}  # fmt: skip
V6 = "VECTOR6D"
UR_RTDE_FIELDS = [
    ("timestamp", "DOUBLE"), ("target_q", V6), ("target_qd", V6), ("target_qdd", V6), ("target_current", V6),
    ("target_moment", V6), ("actual_q", V6), ("actual_qd", V6), ("actual_current", V6),
    ("joint_control_output", V6), ("actual_TCP_pose", V6), ("actual_TCP_speed", V6), ("actual_TCP_force", V6),
    ("target_TCP_pose", V6), ("target_TCP_speed", V6), ("actual_digital_input_bits", "UINT64"),
    ("joint_temperatures", V6), ("actual_execution_time", "DOUBLE"), ("robot_mode", "INT32"),
    ("joint_mode", "VECTOR6INT32"), ("safety_mode", "INT32"), ("actual_tool_accelerometer", "VECTOR3D"),
    ("speed_scaling", "DOUBLE"), ("target_speed_fraction", "DOUBLE"), ("actual_momentum", "DOUBLE"),
    ("actual_main_voltage", "DOUBLE"), ("actual_robot_voltage", "DOUBLE"), ("actual_robot_current", "DOUBLE"),
    ("actual_joint_voltage", V6), ("actual_digital_output_bits", "UINT64"), ("runtime_state", "UINT32"),
    ("standard_analog_input0", "DOUBLE"), ("standard_analog_input1", "DOUBLE"),
    ("standard_analog_output0", "DOUBLE"), ("standard_analog_output1", "DOUBLE"),
    ("robot_status_bits", "UINT32"), ("safety_status_bits", "UINT32"), ("output_int_register_2", "INT32"),
    *((f"output_int_register_{x}", "INT32") for x in range(12, 20)),
    *((f"output_double_register_{x}", "DOUBLE") for x in range(12, 20)),
    ("ft_raw_wrench", V6), ("payload", "DOUBLE"), ("payload_cog", "VECTOR3D"), ("payload_inertia", V6),
]  # fmt: skip
assert len(UR_RTDE_FIELDS) == 58
STATUS = [("timestamp", "DOUBLE"), ("actual_q", V6), ("actual_qd", V6), ("robot_mode", "INT32"),
          ("safety_mode", "INT32"), ("runtime_state", "UINT32"), ("safety_status_bits", "UINT32"),
          ("output_int_register_24", "INT32"), ("output_int_register_25", "INT32"),
          ("output_int_register_26", "INT32"), ("output_int_register_27", "INT32")]  # fmt: skip
# cellctl's command recipe written out from the register map table (docs/driver.md)
COMMAND = [("input_int_register_24", "INT32"), ("input_int_register_25", "INT32"), ("input_int_register_26", "INT32"),
           *((f"input_double_register_{24 + i}", "DOUBLE") for i in range(6)),
           ("input_double_register_30", "DOUBLE"), ("input_double_register_31", "DOUBLE"),
           ("input_double_register_32", "DOUBLE")]  # fmt: skip


def package(kind: str, payload: bytes = b"") -> bytes:
    return struct.pack(">HB", 3 + len(payload), ord(kind)) + payload


def layout(fields) -> str:
    return ">" + "".join(CODE_OF[t] for _, t in fields)


class Raw:
    """A minimal RTDE client: whole packages in, whole packages out."""

    def __init__(self, port: int, timeout_s: float = 5.0, rcvbuf: int | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if rcvbuf:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.settimeout(timeout_s)
        self.sock.connect(("127.0.0.1", port))
        self.buf = b""

    def close(self) -> None:
        self.sock.close()

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def package(self) -> tuple[str, bytes]:
        """The next whole package: (type character, payload). EOFError when the server closed."""
        while len(self.buf) < 3 or len(self.buf) < struct.unpack_from(">H", self.buf)[0]:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise EOFError("server closed the connection")
            self.buf += chunk
        size, kind = struct.unpack_from(">HB", self.buf)
        payload, self.buf = self.buf[3:size], self.buf[size:]
        return chr(kind), payload

    def reply(self, data: bytes) -> tuple[str, bytes]:
        """Send a setup request; the very next package must be its reply (as ur_rtde assumes)."""
        self.send(data)
        kind, payload = self.package()
        assert kind == chr(data[2]), f"expected the {chr(data[2])!r} reply first, got {kind!r} {payload[:60]!r}"
        return kind, payload

    def data(self) -> bytes:
        """The next DATA_PACKAGE payload (other packages skipped)."""
        while True:
            kind, payload = self.package()
            if kind == "U":
                return payload

    def until_closed(self, timeout_s: float = 5.0) -> list[tuple[str, bytes]]:
        self.sock.settimeout(timeout_s)
        seen = []
        try:
            while True:
                seen.append(self.package())
        except EOFError:
            return seen

    # -- handshakes ------------------------------------------------------------------------
    def v2(self) -> None:
        assert self.reply(package("V", struct.pack(">H", 2))) == ("V", b"\x01")

    def outputs(self, fields, frequency_hz: float = 500.0) -> bytes:
        names = ",".join(n for n, _ in fields).encode()
        return self.reply(package("O", struct.pack(">d", frequency_hz) + names))[1]

    def inputs(self, names) -> bytes:
        return self.reply(package("I", ",".join(names).encode()))[1]

    def start(self) -> bytes:
        return self.reply(package("S"))[1]

    def stream(self, fields, frequency_hz: float = 500.0) -> struct.Struct:
        self.v2()
        reply = self.outputs(fields, frequency_hz)
        assert reply[0] == 1, reply
        assert self.start() == b"\x01"
        return struct.Struct(">B" + layout(fields)[1:])


def values(fields, fmt: struct.Struct, payload: bytes) -> dict:
    flat = list(fmt.unpack(payload))
    assert flat.pop(0) == 1  # recipe id
    out = {}
    for name, t in fields:
        n = int(CODE_OF[t][:-1] or 1)
        out[name] = tuple(flat[:n]) if n > 1 else flat[0]
        del flat[:n]
    return out


def upload(sim: SimServer, watchdog_hz: float) -> str:
    with socket.create_connection(("127.0.0.1", sim.ports.secondary), timeout=5.0) as s:
        s.sendall(render_control_program(watchdog_hz).encode("ascii"))
        reply = b""
        while not reply.endswith(b"\n"):
            chunk = s.recv(4096)
            if not chunk:
                break
            reply += chunk
    return reply.decode()


def command(kind: int, seq: int, qd=(0.0,) * 6, accel: float = 5.0, handshake: int = 4711) -> bytes:
    return package("U", struct.pack(">B" + layout(COMMAND)[1:], 1, kind, seq, handshake, *qd, accel, 0.002, 4.0))


@pytest.fixture
def sim():
    server = SimServer(
        rtde_port=0, dashboard_port=0, script_ports=(0, 0, 0), q0_rad=Q0,
        arm_options=ArmOptions(unlock_delay_s=0.3),
        rtde_options=RtdeOptions(stall_timeout_s=0.5, socket_send_buffer_bytes=8192),
    )  # fmt: skip
    server.start()
    yield server
    server.stop()


# ------------------------------------------------------------------ handshakes and streaming
def test_handshake_v2(sim) -> None:
    c = Raw(sim.ports.rtde)
    c.v2()
    kind, payload = c.reply(package("v"))
    assert len(payload) == 16 and struct.unpack(">IIII", payload) == (5, 17, 0, 0)
    assert c.outputs([("timestamp", "DOUBLE"), ("actual_q", V6)]) == b"\x01DOUBLE,VECTOR6D"
    assert c.start() == b"\x01"
    first = c.data()
    assert len(first) == 1 + 8 + 48 and first[0] == 1
    t0 = struct.unpack_from(">d", first, 1)[0]
    t1 = struct.unpack_from(">d", c.data(), 1)[0]
    assert t0 > 40.0 and t1 > t0
    assert struct.unpack_from(">6d", first, 9) == pytest.approx(tuple(Q0))


def test_handshake_v1_and_refused_versions(sim) -> None:
    c = Raw(sim.ports.rtde)
    assert c.reply(package("V", struct.pack(">H", 3))) == ("V", b"\x00")  # v3 refused: still v1
    assert c.reply(package("V", struct.pack(">H", 1))) == ("V", b"\x01")
    kind, reply = c.reply(package("O", b"timestamp,actual_q"))  # v1: names only
    assert reply == b"DOUBLE,VECTOR6D"  # v1: no recipe id
    assert c.start() == b"\x01"
    stamps = [struct.unpack_from(">d", c.data())[0] for _ in range(20)]  # v1 data: no recipe id
    assert np.median(np.diff(stamps)) == pytest.approx(0.008)  # CB3 rate: 125 Hz


def test_500_hz_stream_and_decimation(sim) -> None:
    fast, slow = Raw(sim.ports.rtde), Raw(sim.ports.rtde)
    fmt_fast = fast.stream([("timestamp", "DOUBLE")], 500.0)
    fmt_slow = slow.stream([("timestamp", "DOUBLE")], 125.0)
    t_end = time.perf_counter() + 1.0
    stamps = []
    while time.perf_counter() < t_end:
        stamps.append(fmt_fast.unpack(fast.data())[1])
    slow_stamps = [fmt_slow.unpack(slow.data())[1] for _ in range(20)]
    steps = np.diff(stamps)
    assert len(stamps) > 150  # ~500 expected; loose for a loaded machine
    assert np.median(steps) == pytest.approx(0.002)
    assert np.all(steps > 0)
    assert np.median(np.diff(slow_stamps)) == pytest.approx(0.008)


def test_trailing_comma_and_unknown_package_type_are_tolerated(sim) -> None:
    c = Raw(sim.ports.rtde)
    c.send(package("X", b"whatever"))  # unknown type: ignored
    c.v2()
    assert c.reply(package("O", struct.pack(">d", 500.0) + b"timestamp,actual_q,"))[1] == b"\x01DOUBLE,VECTOR6D"
    assert c.reply(package("I", b"input_int_register_41,"))[1] == b"\x01INT32"


def test_standard_client_conformance_ur_rtde_receive(sim) -> None:
    """What ur_rtde's RTDEReceiveInterface sends (rtde.md §15.1, §15.6), decoded with UR's types."""
    c = Raw(sim.ports.rtde)
    t0 = time.perf_counter()
    c.v2()
    for _ in range(2):  # ur_rtde asks twice
        kind, payload = c.reply(package("v"))
        assert len(payload) == 16
    names = "".join(f"{n}," for n, _ in UR_RTDE_FIELDS)  # trailing comma, as ur_rtde sends it
    reply = c.reply(package("O", struct.pack(">d", 500.0) + names.encode()))[1]
    assert reply[0] == 1
    assert reply[1:].decode().split(",") == [t for _, t in UR_RTDE_FIELDS]
    assert c.start() == b"\x01"
    fmt = struct.Struct(">B" + layout(UR_RTDE_FIELDS)[1:])
    payload = c.data()
    assert time.perf_counter() - t0 < 2.5  # ur_rtde gives up after 2.5 s without data
    assert len(payload) == fmt.size
    v = values(UR_RTDE_FIELDS, fmt, payload)
    assert v["timestamp"] > 40.0 and v["robot_mode"] == 7 and v["safety_mode"] == 1
    assert v["joint_mode"] == (253,) * 6 and v["actual_q"] == pytest.approx(tuple(Q0))
    assert v["safety_status_bits"] == 1 and v["robot_status_bits"] == 1 and v["runtime_state"] == 1
    assert len(v["actual_TCP_pose"]) == 6 and len(v["payload_cog"]) == 3
    assert v["actual_TCP_pose"] == pytest.approx(sim.call(lambda arm: arm.tcp_pose_vector()), abs=1e-6)
    c.close()  # ur_rtde closes without PAUSE


def test_standard_client_conformance_pycl_and_urcl(sim) -> None:
    """UR's Python client (125 Hz, no trailing comma) and URCL (START → PAUSE → SETUP_INPUTS → START)."""
    c = Raw(sim.ports.rtde)
    c.v2()
    assert len(c.reply(package("v"))[1]) == 16
    fields = [("timestamp", "DOUBLE"), ("actual_q", V6), ("output_int_register_0", "INT32")]
    assert c.outputs(fields, 125.0) == b"\x01DOUBLE,VECTOR6D,INT32"
    assert c.start() == b"\x01"
    fmt = struct.Struct(">B" + layout(fields)[1:])
    for _ in range(5):
        assert values(fields, fmt, c.data())["timestamp"] > 40.0
    c.send(package("P"))
    while (pkg := c.package())[0] == "U":  # data already on the wire before the reply is fine
        pass
    assert pkg == ("P", b"\x01")
    c.sock.settimeout(0.3)
    with pytest.raises(TimeoutError):
        c.package()  # nothing after the PAUSE reply
    c.sock.settimeout(5.0)
    names = [f"input_double_register_{i}" for i in range(6)] + ["input_int_register_0"]
    assert c.inputs(names) == b"\x01" + b",".join([b"DOUBLE"] * 6 + [b"INT32"])
    assert c.start() == b"\x01"
    assert values(fields, fmt, c.data())["timestamp"] > 40.0
    c.send(package("M", bytes([5]) + b"hello" + bytes([4]) + b"test" + bytes([3])))  # a log line: no reply
    c.send(package("P"))
    while c.package()[0] != "P":
        pass


def test_inputs_accepted_before_start_and_pause_answered_unstarted(sim) -> None:
    """ur_rtde's IO interface: inputs without any output recipe or START; PAUSE on disconnect."""
    writer, reader = Raw(sim.ports.rtde), Raw(sim.ports.rtde)
    writer.v2()
    assert writer.inputs(["input_int_register_40", "input_double_register_40"]) == b"\x01INT32,DOUBLE"
    writer.send(package("U", struct.pack(">Bid", 1, 123, 2.5)))
    fields = [("input_int_register_40", "INT32"), ("input_double_register_40", "DOUBLE")]
    fmt = reader.stream(fields)
    deadline = time.perf_counter() + 5.0
    while (v := values(fields, fmt, reader.data()))["input_int_register_40"] != 123:
        assert time.perf_counter() < deadline
    assert v["input_double_register_40"] == 2.5
    assert writer.reply(package("P")) == ("P", b"\x01")


# ------------------------------------------------------------------ errors
def test_not_found_and_start_refused(sim) -> None:
    c = Raw(sim.ports.rtde)
    c.v2()
    reply = c.outputs([("timestamp", "DOUBLE"), ("no_such_field", "DOUBLE"), ("actual_q", V6)])
    assert reply == b"\x00DOUBLE,NOT_FOUND,VECTOR6D"
    assert c.start() == b"\x00"  # no valid output recipe
    assert c.inputs(["input_int_register_30", "bogus_input"]) == b"\x00INT32,NOT_FOUND"
    assert c.outputs([("timestamp", "DOUBLE")]) == b"\x01DOUBLE"  # a new recipe replaces the refused one
    assert c.start() == b"\x01"


def test_not_found_for_fields_newer_than_the_reported_version() -> None:
    with SimServer(rtde_port=0, dashboard_port=0, script_ports=(0, 0, 0), controller_version=(5, 4, 0, 0)) as old:
        c = Raw(old.ports.rtde)
        c.v2()
        assert struct.unpack(">IIII", c.reply(package("v"))[1])[:2] == (5, 4)
        reply = c.outputs([("payload", "DOUBLE"), ("payload_inertia", V6), ("safety_status", "INT32")])
        assert reply == b"\x00NOT_FOUND,NOT_FOUND,INT32"


def test_in_use_across_connections_and_freed_on_close(sim) -> None:
    a, b = Raw(sim.ports.rtde), Raw(sim.ports.rtde)
    a.v2()
    b.v2()
    names = ["input_int_register_30", "input_double_register_30"]
    assert a.inputs(names) == b"\x01INT32,DOUBLE"
    assert a.inputs(names) == b"\x02INT32,DOUBLE"  # the owner may name them again (ur_rtde does)
    assert b.inputs(names) == b"\x00IN_USE,IN_USE"
    assert b.inputs(["input_int_register_31"]) == b"\x01INT32"
    sim.inject("claim_inputs", names=["input_int_register_0"])  # a fieldbus adapter
    assert b.inputs(["input_int_register_0"]) == b"\x00IN_USE"
    a.close()
    deadline = time.perf_counter() + 5.0
    while (reply := b.inputs(names)) != b"\x02INT32,DOUBLE":
        assert reply == b"\x00IN_USE,IN_USE" and time.perf_counter() < deadline
        time.sleep(0.02)


def test_garbage_short_and_oversized_packages_get_a_clean_error(sim) -> None:
    good = Raw(sim.ports.rtde)
    fmt = good.stream([("timestamp", "DOUBLE")])
    before = fmt.unpack(good.data())[1]
    bad_inputs = {
        "lost framing": b"\x00\x01\xde\xad\xbe\xef" * 10,  # size field 1 < 3
        "short": package("V", b"\x02"),  # V needs a uint16
        "oversized size field": struct.pack(">HB", 60000, ord("U")) + b"\x00" * 100,
        "oversized name list": package("O", struct.pack(">d", 500.0) + b",".join([b"timestamp"] * 300)),
        "lying data package": package("I", b"input_int_register_44") + package("U", b"\x01\x00"),
    }
    for what, data in bad_inputs.items():
        bad = Raw(sim.ports.rtde)
        bad.send(data)
        seen = bad.until_closed()
        texts = [p for k, p in seen if k == "M"]
        assert texts, f"{what}: no error message before the close ({seen})"
        payload = texts[-1]  # these clients never negotiated v2: the v1 layout, level byte then message
        level, message = payload[0], payload[1:].decode()
        assert "protocol error" in message and level == 1, (what, message)  # level ERROR
        bad.close()
    # the good client was served all along, and still is
    stamps = [fmt.unpack(good.data())[1] for _ in range(50)]
    assert stamps[0] > before and np.all(np.diff(stamps) > 0)
    assert len(sim.rtde_stats()) == 1


def test_slow_reader_is_dropped_and_never_stalls_the_others(sim) -> None:
    good = Raw(sim.ports.rtde)
    fmt = good.stream([("timestamp", "DOUBLE"), ("actual_q", V6)])
    slow = Raw(sim.ports.rtde, rcvbuf=4096)
    slow.stream(UR_RTDE_FIELDS)  # ~1 kB per package at 500 Hz, never read
    t_end = time.perf_counter() + 10.0
    stamps, dropped = [], False
    while time.perf_counter() < t_end:
        stamps.append(fmt.unpack(good.data())[1])
        if len(stamps) % 100 == 0 and len(sim.rtde_stats()) == 1:
            dropped = True
            break
    assert dropped, "the slow reader was not dropped"
    steps = np.diff(stamps)
    assert np.all(steps > 0) and np.median(steps) == pytest.approx(0.002)
    assert sim.rtde.closed_connections[-1].close_reason.startswith("the client read nothing")


def test_text_message_injection_and_link_drop(sim) -> None:
    c = Raw(sim.ports.rtde)
    c.stream([("timestamp", "DOUBLE")])
    sim.inject("text_message", message="SafetySetup has not been confirmed yet", level=2)
    while (pkg := c.package())[0] != "M":
        pass
    payload = pkg[1]
    assert payload[1 : 1 + payload[0]] == b"SafetySetup has not been confirmed yet" and payload[-1] == 2
    sim.inject("link_drop")
    c.until_closed()


# ------------------------------------------------------------------ the control program over RTDE
def _program_client(sim, watchdog_hz: float) -> tuple[Raw, struct.Struct]:
    c = Raw(sim.ports.rtde)
    c.v2()
    assert c.outputs(STATUS)[0] == 1
    assert c.inputs([n for n, _ in COMMAND]) == b"\x01" + b",".join(t.encode() for _, t in COMMAND)
    assert c.start() == b"\x01"
    c.send(command(R.Command.IDLE, 1))
    fmt = struct.Struct(">B" + layout(STATUS)[1:])
    c.data()
    assert "started" in upload(sim, watchdog_hz)
    seq = 1
    while True:  # program running, our handshake echoed
        v = values(STATUS, fmt, c.data())
        seq += 1
        c.send(command(R.Command.IDLE, seq))
        if v["runtime_state"] == 2 and v["output_int_register_26"] == 4711:
            return c, fmt


def test_speedj_registers_move_the_arm_per_the_register_table(sim) -> None:
    c, fmt = _program_client(sim, watchdog_hz=5.0)
    target = (0.3, -0.2, 0.0, 0.0, 0.1, 0.0)
    seq, first = 100, None
    while True:
        v = values(STATUS, fmt, c.data())
        first = first or v
        seq += 1
        c.send(command(R.Command.SPEEDJ, seq, target, accel=10.0))
        if v["timestamp"] - first["timestamp"] > 0.5:
            break
    assert v["output_int_register_24"] == R.ProgramState.SPEEDJ
    assert v["output_int_register_25"] > first["output_int_register_25"]  # heartbeat
    assert seq - 20 < v["output_int_register_27"] <= seq  # sequence echo of a recent write
    assert v["actual_qd"] == pytest.approx(target)
    moved = np.array(v["actual_q"]) - np.array(first["actual_q"])
    elapsed = v["timestamp"] - first["timestamp"]
    assert moved == pytest.approx(np.array(target) * elapsed, abs=0.03)


def test_watchdog_stops_the_arm_when_writes_stop(sim) -> None:
    watchdog_hz = 10.0
    c, fmt = _program_client(sim, watchdog_hz)
    seq = 100
    for _ in range(200):
        v = values(STATUS, fmt, c.data())
        seq += 1
        c.send(command(R.Command.SPEEDJ, seq, (0.4, 0, 0, 0, 0, 0), accel=10.0))
    t_last = v["timestamp"]
    while (v := values(STATUS, fmt, c.data()))["runtime_state"] == 2:
        assert v["timestamp"] - t_last < 1.0
    assert 1.0 / watchdog_hz - 0.004 <= v["timestamp"] - t_last <= 1.0 / watchdog_hz + 0.1
    samples = [(v["timestamp"], v["actual_qd"][0])]
    while samples[-1][1] > 0:
        v = values(STATUS, fmt, c.data())
        samples.append((v["timestamp"], v["actual_qd"][0]))
    t, speed = np.array(samples).T
    decel = -np.diff(speed) / np.diff(t)
    assert np.median(decel[decel > 0]) == pytest.approx(4.0)  # the program's stop deceleration (STOP_DECEL)
    assert "watchdog" in sim.snapshot()["events"][-1].text


def _dashboard(sim):
    sock = socket.create_connection(("127.0.0.1", sim.ports.dashboard), timeout=5.0)
    f = sock.makefile("rw", newline="\n")
    assert f.readline().strip() == "Connected: Universal Robots Dashboard Server"

    def ask(line: str) -> str:
        f.write(line + "\n")
        f.flush()
        return f.readline().strip()

    return sock, ask


def test_protective_stop_is_reported_over_rtde_and_cleared_via_the_dashboard(sim) -> None:
    c, fmt = _program_client(sim, watchdog_hz=5.0)
    seq = 100

    def cycle(cmd=R.Command.SPEEDJ):
        nonlocal seq
        seq += 1
        v = values(STATUS, fmt, c.data())
        c.send(command(cmd, seq, (0.3, 0, 0, 0, 0, 0), accel=10.0))
        return v

    for _ in range(100):
        cycle()
    sim.inject("protective_stop", reason="test")
    v = cycle()
    assert v["safety_mode"] == 3 and v["safety_status_bits"] & (1 << 2) and v["runtime_state"] == 4
    sock, ask = _dashboard(sim)
    assert ask("safetystatus") == "Safetystatus: PROTECTIVE_STOP"
    assert ask("programState") == "PAUSED cellctl_control"
    assert ask("unlock protective stop").startswith("Cannot unlock protective stop until 5s after occurrence")
    t_stop = v["timestamp"]
    while (v := cycle())["timestamp"] - t_stop < 0.35:  # unlock_delay_s = 0.3 in this fixture
        pass
    assert v["actual_qd"] == pytest.approx((0.0,) * 6)  # the arm stopped during the protective stop
    assert ask("unlock protective stop") == "Protective stop releasing"
    assert ask("close safety popup") == "closing safety popup"
    v = cycle()
    assert v["safety_mode"] == 1 and v["safety_status_bits"] == 1 and v["runtime_state"] == 4
    # cellctl restarts its program rather than resuming it: stop, then upload again
    assert ask("stop") == "Stopped"
    assert ask("programState") == "STOPPED cellctl_control"
    for _ in range(3):
        cycle(R.Command.IDLE)
    assert "started" in upload(sim, 5.0)
    while (v := cycle(R.Command.IDLE))["runtime_state"] != 2:
        pass
    for _ in range(100):
        v = cycle()
    assert v["actual_qd"][0] == pytest.approx(0.3)
    sock.close()


def test_delayed_and_stalled_stream(sim) -> None:
    c = Raw(sim.ports.rtde)
    fmt = c.stream([("timestamp", "DOUBLE")])
    stamps = [fmt.unpack(c.data())[1]]
    t_inject = sim.call(lambda arm: arm.time_s)
    sim.inject("stall_stream", duration_s=0.2)
    while stamps[-1] < t_inject + 0.5:  # (packages already buffered before the stall come first)
        stamps.append(fmt.unpack(c.data())[1])
    assert np.max(np.diff(stamps)) >= 0.19  # nothing sent during the stall, nothing sent later
    sim.inject("delay_packets", delay_s=0.1)
    for _ in range(100):
        c.data()
    lag = sim.call(lambda arm: arm.time_s) - fmt.unpack(c.data())[1]
    assert 0.09 <= lag <= 0.3
    sim.inject("delay_packets", delay_s=0.0)
