"""InProcessBackend: the Backend contract on SimArm in virtual time."""

from __future__ import annotations

import time

import numpy as np
import pytest

from cellctl.backend import BackendError, create_backend
from cellctl.config import CellConfig, parse_config
from cellctl.driver import registers as R
from sim_backend.inprocess import InProcessBackend
from sim_backend.modes import RuntimeState

Q0 = np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0])
QD = np.array([0.3, -0.1, 0.0, 0.0, 0.0, 0.2])


def _backend(**options) -> InProcessBackend:
    return InProcessBackend.from_config(CellConfig(), q0_rad=Q0, **options)


def _drive(backend, qd, cycles: int, accel: float = 5.0):
    state = None
    for _ in range(cycles):
        state = backend.read()
        backend.send_speedj(qd, accel)
    return state


def test_registry_builds_it_from_config() -> None:
    config = parse_config({"robot": {"payload_kg": 2.5, "tool_offset_xyz_m": [0.0, 0.0, 0.2]}})
    backend = create_backend("sim", config, q0_rad=Q0)
    assert isinstance(backend, InProcessBackend) and backend.name == "sim" and backend.period_s == 0.002
    assert backend.arm.payload_kg == 2.5
    state = backend.read()
    flange = backend.arm.model.workspace().frames(Q0)[6]
    assert np.allclose(state.tcp_pose[:3], flange[:3, 3] + 0.2 * flange[:3, 2])


def test_read_advances_one_cycle_and_speedj_moves_the_arm() -> None:
    backend = _backend()
    first = backend.read()
    assert first.can_move and first.program_running and first.robot_mode == 7 and first.safety_status == 1
    state = _drive(backend, QD, 1000)
    assert state.t_robot_s - first.t_robot_s == pytest.approx(1000 * 0.002)
    assert np.allclose(state.qd_rad_s, QD)
    # 999 cycles at QD minus the ramp (0.3 rad/s at 5 rad/s² → 0.06 s, 9 mrad lost on the base)
    assert state.q_rad[0] - Q0[0] == pytest.approx(0.3 * 1.998 - 0.3 * 0.06 / 2, abs=1e-4)


def test_runs_much_faster_than_real_time() -> None:
    """Virtual time: read() returns at once (no speed is asserted beyond 'not paced')."""
    backend = _backend()
    t0 = time.perf_counter()
    _drive(backend, QD, 500)
    assert time.perf_counter() - t0 < 10.0  # 1 s of robot time; generous for a loaded machine


def test_stop_latches_and_the_next_speedj_releases_it() -> None:
    backend = _backend()
    _drive(backend, QD, 200)
    for _ in range(200):  # the loop keeps writing (here: STOP), or the watchdog ends the program
        backend.stop()
        state = backend.read()
    assert np.allclose(state.qd_rad_s, 0.0) and state.program_running
    assert backend.arm.out_int[R.BY_KEY["state"].index] == R.ProgramState.STOPPED
    state = _drive(backend, QD, 300)
    assert np.allclose(state.qd_rad_s, QD)


def test_watchdog_stops_the_arm_when_the_loop_stops_writing() -> None:
    backend = _backend(watchdog_hz=50.0)
    _drive(backend, QD, 200)
    for _ in range(30):  # 60 ms of reads without writes
        state = backend.read()
    assert not state.program_running and not state.can_move
    assert backend.arm.runtime_state == RuntimeState.STOPPED
    for _ in range(200):
        state = backend.read()
    assert np.allclose(state.qd_rad_s, 0.0)


def test_bad_speedj_stops_and_raises() -> None:
    backend = _backend()
    _drive(backend, QD, 100)
    with pytest.raises(ValueError, match="6 finite"):
        backend.send_speedj(np.array([np.nan, 0, 0, 0, 0, 0]), 5.0)
    with pytest.raises(ValueError, match="accel"):
        backend.send_speedj(QD, 0.0)
    with pytest.raises(ValueError):
        backend.send_speedj(np.zeros(5), 5.0)
    for _ in range(100):
        state = backend.read()
    assert np.allclose(state.qd_rad_s, 0.0)


def test_protective_stop_is_reported_and_unlocked_by_the_operator() -> None:
    backend = _backend()
    _drive(backend, QD, 100)
    backend.inject("protective_stop", reason="test")
    state = _drive(backend, QD, 10)
    assert state.protective_stop and not state.can_move and state.safety_status == 3
    with pytest.raises(BackendError, match="too early"):
        backend.unlock_protective_stop()
    _drive(backend, QD, int(5.0 / 0.002))
    backend.unlock_protective_stop()
    state = _drive(backend, QD, 300)
    assert state.can_move and not state.protective_stop and np.allclose(state.qd_rad_s, QD)


def test_emergency_stop_and_link_drop() -> None:
    backend = _backend()
    _drive(backend, QD, 100)
    backend.inject("link_drop", duration_s=0.05)
    with pytest.raises(BackendError, match="link drop"):
        backend.read()
    with pytest.raises(BackendError):
        backend.send_speedj(QD, 5.0)
    backend.stop()  # never raises
    for _ in range(40):
        try:
            backend.read()
            break
        except BackendError:
            pass
    assert backend.arm.runtime_state == RuntimeState.STOPPED  # the watchdog acted while the link was down
    backend.inject("emergency_stop")
    state = backend.read()
    assert state.emergency_stop and not state.can_move


def test_delayed_packets() -> None:
    backend = _backend()
    _drive(backend, QD, 10)
    backend.inject("delay_packets", delay_s=0.02)
    states = [backend.read() for _ in range(20)]
    assert backend.arm.time_s - states[-1].t_robot_s == pytest.approx(0.02)


def test_realtime_pacer_follows_the_wall_clock() -> None:
    backend = _backend(realtime=True)
    t0 = time.perf_counter()
    _drive(backend, QD, 100)
    assert time.perf_counter() - t0 >= 0.19  # 100 cycles of 2 ms, never faster


def test_close_is_idempotent_and_never_raises() -> None:
    backend = _backend()
    _drive(backend, QD, 10)
    backend.close()
    backend.close()
    with pytest.raises(BackendError, match="closed"):
        backend.read()
    backend.stop()


def test_unknown_option_is_refused() -> None:
    with pytest.raises(TypeError, match="warp_drive"):
        _backend(warp_drive=True)
