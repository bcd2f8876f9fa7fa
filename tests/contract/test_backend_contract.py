"""One Backend contract, run against every backend: the test double, the in-process simulator,
and the RTDE driver against ``cellctl sim``'s server on loopback.

A backend whose module is not importable is skipped with the reason.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from cellctl.backend import BACKENDS, BackendError, RobotState, create_backend
from cellctl.config import CellConfig
from cellctl.control.state_machine import LoopState
from cellctl.messages import LoopCommand
from cellctl.testing.scenes import NobodySource, make_loop

Q0 = np.array([0.0, -1.2, 1.2, -1.57, -1.57, 0.0])
BACKEND_NAMES = ("double", "sim", "ur")


@dataclass
class Rig:
    backend: Any
    inject: Any  # inject(fault_name): the robot-side fault, however this backend's robot takes it
    server: Any = None

    def close(self) -> None:
        self.backend.close()
        if self.server is not None:
            self.server.stop()


def _require(module: str) -> None:
    try:
        importlib.import_module(module)
    except ImportError as exc:
        pytest.skip(f"{module} is not available yet: {exc}")


def _rig(name: str, config: CellConfig) -> Rig:
    if name == "double":
        backend = create_backend("double", config, q0_rad=Q0, tcp_pose=True)
        return Rig(backend, backend.inject)
    if name == "sim":
        _require("sim_backend.inprocess")
        backend = create_backend("sim", config, q0_rad=Q0)
        return Rig(backend, backend.inject)
    _require("sim_backend.server")
    _require("cellctl.driver.backend")
    from sim_backend.server import SimServer

    server = SimServer.from_config(config, rtde_port=0, dashboard_port=0, script_ports=(0, 0, 0), q0_rad=Q0)
    ports = server.start()
    try:
        backend = create_backend("ur", config, host=ports.host, rtde_port=ports.rtde,
                                 dashboard_port=ports.dashboard, script_port=ports.secondary)
    except Exception:
        server.stop()
        raise
    return Rig(backend, server.inject, server)


@pytest.fixture(params=BACKEND_NAMES)
def rig(request):
    rig = _rig(request.param, CellConfig())
    yield rig
    rig.close()


def _hold(backend, cycles: int, qd=None, accel: float = 5.0) -> list[RobotState]:
    """Read and command ``qd`` (default zero) for ``cycles`` robot cycles."""
    states = []
    target = np.zeros(6) if qd is None else np.asarray(qd, dtype=float)
    for _ in range(cycles):
        states.append(backend.read())
        backend.send_speedj(target, accel)
    return states


def test_registry_knows_every_backend():
    assert set(BACKEND_NAMES) <= set(BACKENDS)
    with pytest.raises(ValueError, match="known backends: double, sim, ur"):
        create_backend("nope", CellConfig())


def test_identity(rig):
    assert rig.backend.name in BACKENDS
    assert rig.backend.period_s == pytest.approx(0.002)


def test_read_returns_the_robot_state(rig):
    states = _hold(rig.backend, 10)
    for state in states:
        assert isinstance(state, RobotState)
        assert state.q_rad.shape == (6,) and state.qd_rad_s.shape == (6,)
        assert np.isfinite(state.q_rad).all() and np.isfinite(state.qd_rad_s).all()
    t = np.array([s.t_robot_s for s in states])
    cycles = np.diff(t) / rig.backend.period_s
    assert (cycles >= 1 - 1e-6).all(), cycles  # at least one whole cycle per read (more when one was missed)
    np.testing.assert_allclose(cycles, np.round(cycles), atol=1e-6)
    assert states[-1].can_move
    np.testing.assert_allclose(states[-1].q_rad, Q0, atol=1e-9)
    np.testing.assert_allclose(states[-1].qd_rad_s, 0.0, atol=1e-12)


def test_speedj_ramps_at_the_given_acceleration_and_holds_the_speed(rig):
    target = np.array([0.1, -0.05, 0.08, 0.1, -0.1, 0.1])
    accel = 2.0  # leading joint: 0.1 rad/s in 0.05 s = 25 cycles
    states = _hold(rig.backend, 120, target, accel)
    qd = np.array([s.qd_rad_s for s in states])
    dt = np.diff([s.t_robot_s for s in states])  # robot time between the states (a missed cycle counts)
    steps = np.abs(np.diff(qd, axis=0)).max(axis=1)
    assert (steps <= accel * dt + 1e-9).all(), (steps / dt).max()
    np.testing.assert_allclose(qd[-1], target, atol=1e-9)
    moved = states[-1].q_rad - states[0].q_rad
    t = states[-1].t_robot_s - states[0].t_robot_s
    assert np.all(np.sign(moved) == np.sign(target))
    np.testing.assert_allclose(moved, target * t, atol=0.1 * 0.06)  # minus the ramp and the latency


def test_stop_brings_the_arm_to_rest_and_never_raises(rig):
    target = np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.2])
    _hold(rig.backend, 100, target, 5.0)
    rig.backend.stop()
    rig.backend.stop()  # twice is fine
    states = [rig.backend.read() for _ in range(150)]  # 0.3 s at ≥ 4 rad/s² stops 0.3 rad/s in 75 ms
    assert np.abs(states[-1].qd_rad_s).max() < 1e-9
    assert np.abs(states[-2].q_rad - states[-1].q_rad).max() < 1e-9


def test_bad_speedj_is_refused_and_nothing_moves(rig):
    _hold(rig.backend, 5)
    for bad in ([np.nan, 0, 0, 0, 0, 0], [0.1] * 5, [np.inf, 0, 0, 0, 0, 0]):
        with pytest.raises(ValueError):
            rig.backend.send_speedj(np.array(bad), 5.0)
    with pytest.raises(ValueError):
        rig.backend.send_speedj(np.zeros(6), float("nan"))
    states = [rig.backend.read() for _ in range(20)]
    np.testing.assert_allclose(states[-1].qd_rad_s, 0.0, atol=1e-12)
    np.testing.assert_allclose(states[-1].q_rad, Q0, atol=1e-9)


def test_close_is_idempotent_and_later_reads_fail(rig):
    _hold(rig.backend, 3)
    rig.backend.close()
    rig.backend.close()
    rig.backend.stop()  # never raises, even closed
    with pytest.raises(BackendError):
        rig.backend.read()


def test_protective_stop_is_reported(rig):
    _hold(rig.backend, 20, [0.1, 0, 0, 0, 0, 0], 5.0)
    rig.inject("protective_stop")
    states = _hold(rig.backend, 100)
    assert not states[-1].can_move
    assert states[-1].protective_stop
    assert np.abs(states[-1].qd_rad_s).max() < 1e-9


def test_the_loop_drives_the_backend_to_a_pose(rig):
    config = CellConfig()
    target = Q0 + np.array([0.15, -0.05, 0.05, 0.0, 0.05, 0.0])
    loop = make_loop(config, rig.backend, NobodySource())
    loop.submit(LoopCommand("path", 0.0, waypoints_rad=(tuple(target),), trajectory_id=7))
    loop.run(max_ticks=3000, until=lambda lp: lp.ticks > 5 and lp.loop_state == LoopState.IDLE)
    assert loop.loop_state == LoopState.IDLE
    assert [e.text for e in loop.events if e.kind == "state"] == ["trajectory 7 (path)", "trajectory 7 done"]
    np.testing.assert_allclose(loop.state.q_rad, target, atol=config.loop.path_end_tolerance_rad)


def test_the_loop_faults_on_a_protective_stop_and_waits_for_resume(rig):
    loop = make_loop(CellConfig(), rig.backend, NobodySource())
    loop.submit(LoopCommand("path", 0.0, waypoints_rad=(tuple(Q0 + [0.6, 0, 0, 0, 0, 0]),)))
    loop.run(max_ticks=200)
    assert loop.loop_state == LoopState.MOVING
    rig.inject("protective_stop")
    loop.run(max_ticks=50, until=lambda lp: lp.loop_state == LoopState.FAULT)
    assert loop.loop_state == LoopState.FAULT
    loop.run(max_ticks=100)
    assert loop.loop_state == LoopState.FAULT  # never resumes by itself
    assert np.abs(loop.qd_cmd).max() == 0.0
    loop.submit(LoopCommand("resume", 0.0, source="test"))
    loop.run(max_ticks=2)
    assert loop.loop_state == LoopState.FAULT  # the robot still reports the stop
    assert any(e.kind == "rejected" and "cannot resume" in e.text for e in loop.events)
