"""sim_backend's Dashboard server (29999) and script ports (30001–30003) over real loopback sockets."""

from __future__ import annotations

import socket
import time

import pytest

from cellctl.driver.program import render_control_program
from sim_backend.arm import ArmOptions
from sim_backend.modes import RobotMode, RuntimeState
from sim_backend.server import SimServer

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def sim():
    server = SimServer(
        rtde_port=0, dashboard_port=0, script_ports=(0, 0, 0),
        arm_options=ArmOptions(power_on_delay_s=0.05, brake_release_delay_s=0.05),
    )  # fmt: skip
    server.start()
    yield server
    server.stop()


class Dash:
    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5.0)
        self.file = self.sock.makefile("rw", newline="\n")
        self.greeting = self.file.readline().rstrip("\n")

    def ask(self, line: str) -> str:
        self.file.write(line + "\n")
        self.file.flush()
        return self.file.readline().rstrip("\n")

    def wait_mode(self, mode: str, timeout_s: float = 5.0) -> None:
        deadline = time.perf_counter() + timeout_s
        while (reply := self.ask("robotmode")) != f"Robotmode: {mode}":
            assert time.perf_counter() < deadline, reply
            time.sleep(0.02)


def send_script(port: int, text: str, chunks: int = 1) -> str:
    """Send a script (optionally in pieces), return the server's reply lines."""
    with socket.create_connection(("127.0.0.1", port), timeout=5.0) as s:
        data = text.encode("ascii")
        step = max(1, len(data) // chunks)
        for i in range(0, len(data), step):
            s.sendall(data[i : i + step])
            time.sleep(0.01)
        s.shutdown(socket.SHUT_WR)
        reply = b""
        while chunk := s.recv(4096):
            reply += chunk
    return reply.decode()


def test_greeting_queries_and_reply_formats(sim) -> None:
    d = Dash(sim.ports.dashboard)
    assert d.greeting == "Connected: Universal Robots Dashboard Server"
    assert d.ask("robotmode") == "Robotmode: RUNNING"
    assert d.ask("ROBOTMODE") == "Robotmode: RUNNING"  # case-insensitive
    assert d.ask("safetystatus") == "Safetystatus: NORMAL"
    assert d.ask("safetymode") == "Safetymode: NORMAL"
    assert d.ask("programState") == "STOPPED <unnamed>"
    assert d.ask("running") == "Program running: false"
    assert d.ask("is in remote control") == "true"
    assert d.ask("PolyscopeVersion").startswith("URSoftware 5.17.0.0 (")
    assert d.ask("get serial number").startswith("20")
    assert d.ask("get robot model") == "UR10"
    assert d.ask("get loaded program") == "No program loaded"
    assert d.ask("close popup") == "closing popup"
    assert d.ask("play") == "Failed to execute: play"
    assert d.ask("pause") == "Failed to execute: pause"
    assert d.ask("stop") == "Stopped"
    assert d.ask("load /programs/x.urp") == "File not found: /programs/x.urp"
    assert d.ask("fly to the moon") == "could not understand: 'fly to the moon'"
    assert d.ask("unlock protective stop").startswith("Failed to execute: unlock protective stop")
    assert d.ask("quit") == "Disconnected"
    assert d.sock.recv(10) == b""  # the server closed


def test_power_cycle_through_the_dashboard(sim) -> None:
    d = Dash(sim.ports.dashboard)
    assert d.ask("power off") == "Powering off"
    assert d.ask("robotmode") == "Robotmode: POWER_OFF"
    assert d.ask("brake release").startswith("Failed to execute: brake release")
    assert d.ask("power on") == "Powering on"
    d.wait_mode("IDLE")
    assert d.ask("brake release") == "Brake releasing"
    d.wait_mode("RUNNING")


def test_local_control_refuses_state_changes_and_scripts(sim) -> None:
    sim.inject("local_control")
    d = Dash(sim.ports.dashboard)
    assert d.ask("is in remote control") == "false"
    assert d.ask("power off").startswith("Failed to execute: power off")
    assert d.ask("robotmode") == "Robotmode: RUNNING"  # queries still work
    reply = send_script(sim.ports.secondary, render_control_program(20.0))
    assert "local control" in reply.lower()
    assert sim.call(lambda arm: arm.runtime_state) == RuntimeState.STOPPED


def test_emergency_stop_and_recovery(sim) -> None:
    d = Dash(sim.ports.dashboard)
    sim.inject("emergency_stop")
    assert d.ask("safetystatus") == "Safetystatus: ROBOT_EMERGENCY_STOP"
    d.wait_mode("POWER_OFF")
    assert d.ask("power on").startswith("Failed to execute: power on")
    sim.inject("release_emergency_stop")
    assert d.ask("close safety popup") == "closing safety popup"
    assert d.ask("power on") == "Powering on"
    d.wait_mode("IDLE")
    assert d.ask("brake release") == "Brake releasing"
    d.wait_mode("RUNNING")
    assert d.ask("safetystatus") == "Safetystatus: NORMAL"


@pytest.mark.parametrize("role", ["primary", "secondary", "realtime"])
def test_the_control_program_is_accepted_on_every_script_port(sim, role) -> None:
    port = getattr(sim.ports, role)
    reply = send_script(port, render_control_program(20.0), chunks=5)  # arrives in pieces
    assert reply.startswith("sim_backend: program 'cellctl_control' started")
    state = sim.call(lambda arm: (arm.runtime_state, arm.program_name, arm.robot_status_bits))
    assert state == (RuntimeState.PLAYING, "cellctl_control", 0b11)
    d = Dash(sim.ports.dashboard)
    assert d.ask("programState") == "PLAYING cellctl_control"
    assert d.ask("running") == "Program running: true"
    events = sim.script_events
    assert events[-1].accepted and events[-1].port == port


def test_anything_else_is_not_supported(sim) -> None:
    reply = send_script(sim.ports.secondary, "def move_it():\n  movej([0, -1.57, 0, 0, 0, 0])\nend\n")
    assert "not supported" in reply and "move_it" in reply
    reply = send_script(sim.ports.secondary, "movej([0, -1.57, 0, 0, 0, 0])\n")
    assert "not supported" in reply
    bad_layout = render_control_program(20.0).replace("\n  zero =", "\nzero =")
    assert "not indented" in send_script(sim.ports.secondary, bad_layout)
    unfinished = render_control_program(20.0).rsplit("end", 1)[0]
    assert "no closing 'end'" in send_script(sim.ports.secondary, unfinished)
    assert sim.call(lambda arm: arm.runtime_state) == RuntimeState.STOPPED
    assert not any(e.accepted for e in sim.script_events)


def test_program_refused_in_a_protective_stop_and_with_brakes_on(sim) -> None:
    sim.inject("protective_stop")
    assert "protective stop" in send_script(sim.ports.secondary, render_control_program(20.0))
    with SimServer(rtde_port=0, dashboard_port=0, script_ports=(0, 0, 0),
                   arm_options=ArmOptions(initial_mode="idle")) as idle:  # fmt: skip
        assert "not RUNNING" in send_script(idle.ports.secondary, render_control_program(20.0))
        assert idle.call(lambda arm: arm.robot_mode) == RobotMode.IDLE


def test_a_new_program_replaces_another_running_one(sim) -> None:
    sim.inject("foreign_program", name="palletizing.urp")
    d = Dash(sim.ports.dashboard)
    assert d.ask("programState") == "PLAYING palletizing.urp"
    assert "started" in send_script(sim.ports.secondary, render_control_program(20.0))
    assert d.ask("programState") == "PLAYING cellctl_control"
