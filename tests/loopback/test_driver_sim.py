"""The driver end to end against sim_backend's SimServer over real sockets on 127.0.0.1 (ephemeral ports).

Timing is checked in *robot* time (the controller's ``timestamp``), never in wall time, so the
tests hold on a loaded machine. Watchdog periods are generous except where the watchdog is tested.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from cellctl.backend import BackendError, create_backend
from cellctl.config import parse_config
from cellctl.driver import registers as R
from cellctl.driver.backend import URBackend
from cellctl.driver.client import RtdeClient, RtdeInUse, RtdeNotFound

sim_server = pytest.importorskip("sim_backend.server")
sim_arm = pytest.importorskip("sim_backend.arm")

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def sim():
    server = sim_server.SimServer(
        rtde_port=0, dashboard_port=0, script_ports=(0, 0, 0), arm_options=sim_arm.ArmOptions(unlock_delay_s=0.5)
    )
    server.start()
    yield server
    server.stop()


def _backend(sim, **kwargs) -> URBackend:
    ports = sim.ports
    options = dict(rtde_port=ports.rtde, dashboard_port=ports.dashboard, script_port=ports.secondary,
                   watchdog_hz=2.0, read_timeout_s=2.0, connect_timeout_s=5.0)  # 500 ms: no trips under load
    options.update(kwargs)
    return URBackend("127.0.0.1", **options)


def _drive(backend: URBackend, qd: np.ndarray, cycles: int, accel: float = 5.0) -> list:
    states = []
    for _ in range(cycles):
        states.append(backend.read())
        backend.send_speedj(qd, accel)
    return states


def test_handshake(sim) -> None:
    config = parse_config({"robot": {"rtde_port": sim.ports.rtde, "dashboard_port": sim.ports.dashboard,
                                     "script_port": sim.ports.secondary, "watchdog_min_frequency_hz": 10.0}})
    backend = create_backend("ur", config, host="127.0.0.1", read_timeout_s=2.0)
    assert isinstance(backend, URBackend) and backend.watchdog_hz == 10.0
    try:
        assert backend.period_s == pytest.approx(0.002)
        assert backend.controller_version.major >= 5
        assert backend.polyscope_version is not None
        state = backend.read()
        assert state.program_running and state.can_move and not state.protective_stop
        assert state.t_robot_s > 40.0
        snap = sim.snapshot()
        assert snap["runtime_state"] == 2 and snap["program"] == "cellctl_control"
        assert backend.program_status.handshake_echo == backend._nonce
    finally:
        backend.close()


def test_500_hz_stream_newest_package_and_skips(sim) -> None:
    backend = _backend(sim)
    try:
        backend.read()
        t_prev = backend.read().t_robot_s
        counted, t_first, per_package = 0, t_prev, []
        for _ in range(300):
            state = backend.read()
            backend.send_speedj(np.zeros(6), 5.0)
            cycles = (state.t_robot_s - t_prev) / 0.002
            assert cycles == pytest.approx(round(cycles), abs=1e-6) and round(cycles) >= 1
            assert state.skipped_packages <= round(cycles) - 1  # skipped ones are counted, never invented
            counted += 1 + state.skipped_packages
            per_package.append((state.t_robot_s - t_prev) / (1 + state.skipped_packages))
            t_prev = state.t_robot_s
        assert backend._rtde.output_frequency_hz == 500.0
        assert counted <= round((t_prev - t_first) / 0.002)
        assert np.median(per_package) == pytest.approx(0.002)  # one package per 2 ms controller cycle
    finally:
        backend.close()


def test_speedj_moves_the_simulated_arm(sim) -> None:
    backend = _backend(sim)
    try:
        q0 = backend.read().q_rad.copy()
        qd = np.array([0.2, -0.1, 0.15, 0.0, 0.05, -0.3])
        states = _drive(backend, qd, 400)
        last = states[-1]
        np.testing.assert_allclose(last.qd_rad_s, qd, atol=1e-9)
        assert backend.program_status.state == R.ProgramState.SPEEDJ
        assert backend.program_status.watchdog_hz == backend.watchdog_hz == 2.0
        # the arm ramps at `accel` on the leading joint, then holds qd: q - q0 ≈ qd·(T - ramp/2)
        duration = last.t_robot_s - states[0].t_robot_s
        ramp = np.max(np.abs(qd)) / 5.0
        expected = qd * (duration - ramp / 2)
        np.testing.assert_allclose(last.q_rad - q0, expected, atol=0.02)
        np.testing.assert_allclose(sim.snapshot()["q_rad"], last.q_rad, atol=0.05)
        backend.stop()
        stopped = None
        for _ in range(2000):
            state = backend.read()
            backend.stop()
            if backend.program_status.state == R.ProgramState.STOPPED:
                stopped = state
                break
        assert stopped is not None and np.all(np.abs(stopped.qd_rad_s) < R.MOVING_THRESHOLD_RAD_S)
        resumed = _drive(backend, qd, 100)  # first send releases the STOP latch (IDLE), then SPEEDJ
        assert np.allclose(resumed[-1].qd_rad_s, qd)
    finally:
        backend.close()


def test_watchdog_stops_the_arm_when_the_writer_stops(sim) -> None:
    hz = 10.0
    backend = _backend(sim, watchdog_hz=hz)
    try:
        qd = np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0])
        states = _drive(backend, qd, 200)
        assert backend.program_status.watchdog_hz == hz and states[-1].program_running
        last_seq = backend._sequence
        t_last_write = None
        states = []
        for _ in range(5000):  # read only: the writer has stopped
            state = backend.read()
            states.append((state, backend.program_status))
            if t_last_write is None and backend.program_status.sequence_echo == last_seq:
                t_last_write = state.t_robot_s
            if backend.program_status.runtime_state != 2 and not np.any(state.qd_rad_s):
                break
        stop_t = next(s.t_robot_s for s, status in states if status.runtime_state != 2)
        rest_t = states[-1][0].t_robot_s
        assert not states[-1][0].program_running
        # stop within one watchdog period (+ cycles) of the last package the robot saw, then decelerate
        assert stop_t - t_last_write <= 1.0 / hz + 0.006
        assert rest_t - stop_t <= 0.3 / 4.0 + 0.3  # v / a of the controller's stop, generous
        events = [e.text for e in sim.snapshot()["events"]]
        assert any("watchdog" in text for text in events)
        backend.restart_program()  # the operator's recovery: upload again, new handshake, IDLE
        state = backend.read()
        assert state.program_running and backend.program_status.state == R.ProgramState.IDLE
        assert backend.program_status.watchdog_hz == 0.0  # re-armed only by the next SPEEDJ
        with pytest.raises(BackendError, match="link is down"):
            backend.close()
            backend.read()
    finally:
        backend.close()


_WRITER = textwrap.dedent(
    """
    import sys, numpy as np
    from cellctl.driver.backend import URBackend
    rtde, dash, script = map(int, sys.argv[1:4])
    b = URBackend("127.0.0.1", rtde_port=rtde, dashboard_port=dash, script_port=script, watchdog_hz=10.0)
    for i in range(100000):
        b.read()
        b.send_speedj(np.array([0.25, 0, 0, 0, 0, 0]), 5.0)
        if i == 100:
            print("moving", flush=True)
    """
)


def test_watchdog_stops_the_arm_when_the_writer_process_is_killed(sim) -> None:
    ports = sim.ports
    env = dict(os.environ, PYTHONPATH=os.getcwd() + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(ports.rtde), str(ports.dashboard),
                             str(ports.secondary)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stdout.readline()
        assert line.strip() == "moving", proc.stderr.read()
        assert sim.snapshot()["qd_rad_s"][0] == pytest.approx(0.25)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            snap = sim.snapshot()
            if snap["runtime_state"] != 2 and not np.any(snap["qd_rad_s"]):
                break
            time.sleep(0.02)
        assert snap["runtime_state"] != 2 and not np.any(snap["qd_rad_s"])
        assert any("watchdog" in e.text for e in snap["events"])
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
        proc.stderr.close()


def test_protective_stop_reported_and_cleared_via_dashboard(sim) -> None:
    backend = _backend(sim)
    try:
        qd = np.array([0.1, 0, 0, 0, 0, 0])
        _drive(backend, qd, 50)
        sim.inject("protective_stop", reason="test")
        state = None
        for _ in range(1000):
            state = backend.read()
            backend.send_speedj(qd, 5.0)
            if state.protective_stop and not np.any(state.qd_rad_s):
                break
        assert state.protective_stop and not state.can_move and not state.program_running
        with pytest.raises(BackendError, match="unlock protective stop"):
            backend.unlock_protective_stop()  # within the controller's delay: refused with its text
        time.sleep(0.6)
        backend.unlock_protective_stop()
        state = backend.read()
        assert not state.protective_stop and state.program_running and state.can_move
        states = _drive(backend, qd, 200)
        assert np.allclose(states[-1].qd_rad_s, qd)
    finally:
        backend.close()


def test_link_drop_raises_once_and_reconnect_starts_idle(sim) -> None:
    backend = _backend(sim)
    try:
        _drive(backend, np.array([0.1, 0, 0, 0, 0, 0]), 50)
        sim.inject("link_drop")
        with pytest.raises(BackendError, match="robot link lost"):
            _drive(backend, np.zeros(6), 5000)
        with pytest.raises(BackendError, match="link is down"):
            backend.read()
        backend.stop()
        backend.reconnect()
        states = [backend.read() for _ in range(50)]
        assert states[-1].program_running and not np.any(states[-1].qd_rad_s)
        assert backend.program_status.state == R.ProgramState.IDLE
    finally:
        backend.close()


def test_not_found_and_in_use_against_the_simulator(sim) -> None:
    first = _backend(sim)
    try:
        with pytest.raises(BackendError, match="IN_USE"):
            _backend(sim)
        with RtdeClient("127.0.0.1", sim.ports.rtde) as client:
            client.connect()
            client.negotiate_protocol()
            client.setup_outputs(["timestamp"])
            with pytest.raises(RtdeInUse, match=R.field("command")):
                client.setup_inputs([R.field("command")])
    finally:
        first.close()


def test_not_found_from_an_older_simulated_controller() -> None:
    with sim_server.SimServer(rtde_port=0, dashboard_port=0, script_ports=(0, 0, 0),
                              controller_version=(5, 10, 0, 0)) as old:
        with RtdeClient("127.0.0.1", old.ports.rtde) as client:
            client.connect()
            client.negotiate_protocol()
            # no version query: the controller's own NOT_FOUND reply must be reported
            with pytest.raises(RtdeNotFound, match="payload_inertia.*5.11") as info:
                client.setup_outputs(["timestamp", "payload_inertia"])
            assert info.value.fields == ("payload_inertia",)
