"""SimArm: the kinematic UR10e controller core (no sockets, stepped by hand)."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from cellctl.driver import registers as R
from cellctl.driver.codec import Recipe
from cellctl.driver.fields import OUTPUT_FIELDS, UR_RTDE_DEFAULT_OUTPUTS
from cellctl.driver.program import ControlProgramModel, render_control_program
from cellctl.kinematics import build_ur10e
from sim_backend.arm import ArmOptions, ProgramRejected, SimArm
from sim_backend.faults import FaultError, inject_arm_fault
from sim_backend.modes import RobotMode, RuntimeState, SafetyMode
from sim_backend.outputs import OUTPUT_GETTERS, compile_getters
from sim_backend.program import CellctlProgram, UnsupportedProgram, recognise_program

Q0 = np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0])
DT = 0.002
MODEL = build_ur10e(tool_offset_xyz_m=(0.0, 0.0, 0.1))


def _arm(**options) -> SimArm:
    return SimArm(MODEL, options=ArmOptions(**options), q0_rad=Q0)


def _command(arm: SimArm, command: int, qd=(0.0,) * 6, accel: float = 5.0, t: float = 0.002, dec: float = 4.0,
             seq: int = 1) -> None:  # fmt: skip
    values = {
        R.field("command"): int(command),
        R.field("sequence"): seq,
        R.field("accel"): accel,
        R.field("speedj_time"): t,
        R.field("stop_decel"): dec,
    }
    values.update(zip(R.QD_TARGET_FIELDS, qd, strict=True))
    arm.write_inputs(values)


def _playing(watchdog_hz: float = 50.0, **options) -> SimArm:
    arm = _arm(**options)
    arm.start_program(CellctlProgram(watchdog_hz))
    return arm


def _drive(arm: SimArm, qd, cycles: int, accel: float = 5.0) -> None:
    for i in range(cycles):
        _command(arm, R.Command.SPEEDJ, qd, accel, seq=i + 1)
        arm.step()


# ------------------------------------------------------------------ motion
def test_speedj_acceleration_is_honoured_on_the_leading_joint() -> None:
    arm = _playing()
    target = (1.0, 0.5, 0.0, 0.0, 0.0, -0.25)
    accel = 2.0
    _drive(arm, target, 1)  # the first cycle only starts the program's speedj
    speeds = []
    for i in range(300):
        _command(arm, R.Command.SPEEDJ, target, accel, seq=i + 2)
        arm.step()
        speeds.append(arm.qd.copy())
    speeds = np.array(speeds)
    lead_steps = np.diff(speeds[:, 0])
    ramp = lead_steps[lead_steps > 1e-12]
    assert np.all(ramp <= accel * DT + 1e-12), "the leading joint changes by at most a·dt per cycle"
    assert np.allclose(ramp[:-1], accel * DT), "... and by exactly a·dt until the last (partial) step"
    # straight line in joint space: the other joints are scaled so that all arrive together
    moving = speeds[speeds[:, 0] < 1.0 - 1e-9]
    assert np.allclose(moving[:, 1], 0.5 * moving[:, 0]) and np.allclose(moving[:, 5], -0.25 * moving[:, 0])
    n_ramp = int(np.argmax(speeds[:, 0] >= 1.0 - 1e-12)) + 2  # cycles to the target, the first included
    assert n_ramp == pytest.approx(1.0 / (accel * DT), abs=1)
    assert np.allclose(speeds[-1], target)


def test_position_integrates_velocity() -> None:
    arm = _playing()
    _drive(arm, (0.2, 0, 0, 0, 0, 0), 600, accel=40.0)
    # after the ~2.5-cycle ramp the base moves at 0.2 rad/s; 600 cycles = 1.2 s
    assert arm.q[0] == pytest.approx(0.2 * 1.2, abs=0.002)
    assert arm.time_s == pytest.approx(ArmOptions().timestamp0_s + 1.2, abs=1e-9)


def test_speedj_acceleration_is_bounded_by_the_controller() -> None:
    arm = _playing()
    _drive(arm, (3.0, 0, 0, 0, 0, 0), 3, accel=40.0)
    assert arm.qd[0] <= 40.0 * DT * 3 + 1e-12


def test_joint_speed_limit_raises_a_protective_stop() -> None:
    arm = _playing()
    _drive(arm, (2.5, 0, 0, 0, 0, 0), 400, accel=10.0)  # base limit 2.094 rad/s
    assert arm.safety_mode == SafetyMode.PROTECTIVE_STOP
    assert arm.runtime_state == RuntimeState.PAUSED
    assert arm.safety_status_bits & (1 << 2) and arm.safety_status_bits & (1 << 10)
    assert arm.qd[0] <= MODEL.limits.qd_max_rad_s[0] + math.radians(1.15)
    assert any("speed limit" in e.text for e in arm.events)
    for _ in range(200):
        arm.step()
    assert arm.at_rest and arm.robot_mode == RobotMode.RUNNING


def test_speed_at_the_limit_is_allowed() -> None:
    arm = _playing()
    _drive(arm, (2.094, 0, 0, 0, 0, 0), 300, accel=10.0)
    assert arm.safety_mode == SafetyMode.NORMAL and arm.qd[0] == pytest.approx(2.094)


def test_joint_position_limit_stops_the_arm_inside_the_limit() -> None:
    q0 = Q0.copy()
    q0[2] = 2.9  # elbow limit is ±π
    arm = SimArm(MODEL, q0_rad=q0)
    arm.start_program(CellctlProgram(50.0))
    _drive(arm, (0, 0, 1.0, 0, 0, 0), 1000, accel=5.0)
    assert arm.safety_mode == SafetyMode.PROTECTIVE_STOP
    assert any("position limit" in e.text for e in arm.events)
    assert arm.at_rest
    assert arm.q[2] <= math.pi


def test_protective_stop_unlock_needs_five_seconds_and_rest() -> None:
    arm = _playing()
    _drive(arm, (0.5, 0, 0, 0, 0, 0), 200)
    inject_arm_fault(arm, "protective_stop", reason="test")
    assert arm.safety_mode == SafetyMode.PROTECTIVE_STOP and arm.runtime_state == RuntimeState.PAUSED
    arm.step()
    assert arm.unlock_protective_stop() == "too early"
    for _ in range(int(5.0 / DT)):
        arm.step()
    assert arm.at_rest
    assert arm.unlock_protective_stop() == ""
    assert arm.safety_mode == SafetyMode.NORMAL
    assert arm.runtime_state == RuntimeState.PAUSED  # stays paused until play or a restart
    assert arm.resume_program() == ""
    assert arm.runtime_state == RuntimeState.PLAYING


def test_emergency_stop_powers_off_and_refuses_programs() -> None:
    arm = _playing()
    _drive(arm, (0.5, 0, 0, 0, 0, 0), 200)
    inject_arm_fault(arm, "emergency_stop")
    assert arm.safety_mode == SafetyMode.ROBOT_EMERGENCY_STOP and arm.runtime_state == RuntimeState.STOPPED
    assert arm.safety_status_bits == (1 << 6) | (1 << 7) | (1 << 10)
    for _ in range(200):
        arm.step()
    assert arm.at_rest and arm.robot_mode == RobotMode.POWER_OFF and arm.robot_status_bits == 0
    with pytest.raises(ProgramRejected, match="emergency"):
        arm.start_program(CellctlProgram(50.0))
    assert arm.power_on() != ""
    inject_arm_fault(arm, "release_emergency_stop")
    assert arm.power_on() == ""
    assert arm.robot_mode == RobotMode.POWER_ON
    for _ in range(200):
        arm.step()
    assert arm.robot_mode == RobotMode.IDLE and arm.robot_status_bits == 1
    assert arm.brake_release() == ""
    for _ in range(400):
        arm.step()
    assert arm.robot_mode == RobotMode.RUNNING
    arm.start_program(CellctlProgram(50.0))
    assert arm.runtime_state == RuntimeState.PLAYING and arm.robot_status_bits == 0b11


def test_program_refused_in_local_control_and_with_brakes_on() -> None:
    arm = _arm(initial_mode="idle")
    with pytest.raises(ProgramRejected, match="not RUNNING"):
        arm.start_program(CellctlProgram(50.0))
    arm = _arm()
    inject_arm_fault(arm, "local_control")
    with pytest.raises(ProgramRejected, match="local control"):
        arm.start_program(CellctlProgram(50.0))
    with pytest.raises(FaultError, match="unknown fault"):
        inject_arm_fault(arm, "meteor")


# ------------------------------------------------------------------ the control program's registers and watchdog
def test_watchdog_stops_the_program_when_writes_stop() -> None:
    watchdog_hz = 50.0  # 20 ms
    arm = _playing(watchdog_hz)
    _drive(arm, (0.5, 0, 0, 0, 0, 0), 300)
    assert arm.out_double[R.BY_KEY["watchdog_hz"].index] == watchdog_hz
    t_last_write = arm.time_s
    cycles = 0
    while arm.runtime_state == RuntimeState.PLAYING:
        arm.step()
        cycles += 1
        assert cycles < 100
    assert arm.time_s - t_last_write == pytest.approx(1.0 / watchdog_hz + DT, abs=DT + 1e-9)
    assert arm.watchdogs == []  # removed with the program
    # the arm decelerates with the program's stop deceleration (STOP_DECEL input, 4 rad/s²)
    v0 = arm.qd[0]
    arm.step()
    assert v0 - arm.qd[0] == pytest.approx(4.0 * DT)
    for _ in range(200):
        arm.step()
    assert arm.at_rest


def test_watchdog_is_quiet_while_writes_continue() -> None:
    arm = _playing(50.0)
    _drive(arm, (0.1, 0, 0, 0, 0, 0), 2000)
    assert arm.runtime_state == RuntimeState.PLAYING
    assert arm.out_int[R.BY_KEY["heartbeat"].index] == 2000


def test_stop_latch_idle_and_exit() -> None:
    arm = _playing()
    _drive(arm, (0.5, 0, 0, 0, 0, 0), 200)
    state = R.BY_KEY["state"].index
    _command(arm, R.Command.STOP, dec=10.0)
    arm.step()
    assert arm.out_int[state] == R.ProgramState.STOPPING
    for _ in range(100):  # 0.5 rad/s at 10 rad/s²: 25 cycles
        _command(arm, R.Command.SPEEDJ, (0.5, 0, 0, 0, 0, 0), dec=10.0)  # ignored: latched
        arm.step()
    assert arm.out_int[state] == R.ProgramState.STOPPED and arm.at_rest
    _command(arm, R.Command.IDLE)
    arm.step()
    assert arm.out_int[state] == R.ProgramState.IDLE
    _drive(arm, (0.5, 0, 0, 0, 0, 0), 10)
    assert arm.out_int[state] == R.ProgramState.SPEEDJ and arm.qd[0] > 0
    _command(arm, R.Command.EXIT)
    arm.step()
    assert arm.runtime_state == RuntimeState.STOPPED and arm.out_int[state] == R.ProgramState.NOT_RUNNING


def test_bad_inputs_latch_a_fault() -> None:
    arm = _playing()
    _drive(arm, (0.5, 0, 0, 0, 0, 0), 5, accel=0.0)
    assert arm.out_int[R.BY_KEY["state"].index] == R.ProgramState.FAULT
    assert arm.out_int[R.BY_KEY["fault"].index] == R.FaultCode.BAD_ACCEL
    assert arm.at_rest


def test_inline_program_matches_the_drivers_reference_model() -> None:
    """Random command sequences through both implementations give identical registers and motion."""
    rng = random.Random(7)
    commands = [0, 1, 1, 1, 1, 2, 3, 7]
    for trial in range(20):
        arms = [_arm(), _arm()]
        arms[0].start_program(CellctlProgram(50.0))
        arms[1].start_program(CellctlProgram(50.0, reference_model=True))
        command, qd, accel, t, dec = 0, [0.0] * 6, 5.0, 0.002, 4.0
        for cycle in range(300):
            if rng.random() < 0.2:
                command = rng.choice(commands)
                qd = [rng.uniform(-0.5, 0.5) for _ in range(6)]
                accel = rng.choice([0.0, 2.0, 5.0, 41.0, float("nan")])
                t = rng.choice([0.002, 0.05, 0.0005, 0.2])
                dec = rng.choice([4.0, 10.0, 0.0, 50.0])
            if rng.random() < 0.95:  # sometimes a write goes missing
                for arm in arms:
                    _command(arm, command, qd, accel, t, dec, seq=cycle + 1)
            for arm in arms:
                arm.step()
            a, b = arms
            assert a.out_int == b.out_int and a.out_double == b.out_double, (trial, cycle)
            assert a.q_tuple == b.q_tuple and a.qd_tuple == b.qd_tuple, (trial, cycle)
            assert a.runtime_state == b.runtime_state, (trial, cycle)


def test_reference_model_is_the_drivers() -> None:
    program = CellctlProgram(50.0, reference_model=True)
    assert isinstance(program.model, ControlProgramModel)


# ------------------------------------------------------------------ outputs and programs
def test_every_output_field_has_a_value_of_its_rtde_type() -> None:
    arm = _playing()
    _drive(arm, (0.3, -0.2, 0.1, 0, 0, 0.4), 50)
    names = sorted(OUTPUT_FIELDS)
    assert set(OUTPUT_GETTERS) >= set(names)
    package = Recipe.for_outputs(1, names).encode(compile_getters(names)(arm))
    decoded = Recipe.for_outputs(1, names).decode(package[3:])
    values = dict(zip(names, decoded, strict=True))
    assert values["actual_q"] == pytest.approx(tuple(arm.q))
    assert values["robot_mode"] == 7 and values["runtime_state"] == 2 and values["safety_status_bits"] == 1
    assert values["robot_status_bits"] == 0b11
    assert values["output_int_register_24"] == R.ProgramState.SPEEDJ
    assert values["input_double_register_24"] == pytest.approx(0.3)
    assert values["joint_mode"] == (253,) * 6
    assert values["payload"] == pytest.approx(ArmOptions().payload_kg)
    assert values["timestamp"] > 40.0
    # ur_rtde's default list encodes too (58 fields)
    assert len(Recipe.for_outputs(1, UR_RTDE_DEFAULT_OUTPUTS).encode(compile_getters(UR_RTDE_DEFAULT_OUTPUTS)(arm)))


def test_tcp_pose_is_the_kinematic_model() -> None:
    arm = _playing()
    _drive(arm, (0.3, -0.2, 0.1, 0.2, 0.1, 0.4), 100)
    pose = MODEL.workspace().tcp_pose(arm.q)
    x, y, z, rx, ry, rz = arm.tcp_pose_vector()
    assert (x, y, z) == pytest.approx(tuple(pose[:3, 3]), abs=1e-12)
    rv = np.array([rx, ry, rz])
    angle = np.linalg.norm(rv)
    k = rv / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    rot = np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx
    assert np.allclose(rot, pose[:3, :3], atol=1e-9)
    speed = arm.tcp_speed_vector()
    assert np.allclose(speed, MODEL.workspace().frame_jacobian(arm.q, "tcp") @ arm.qd)


def test_digital_outputs_and_speed_slider_inputs() -> None:
    arm = _arm()
    arm.write_inputs({"standard_digital_output_mask": 0b101, "standard_digital_output": 0b111})
    assert arm.digital_output_bits == 0b101
    arm.write_inputs({"speed_slider_mask": 1, "speed_slider_fraction": 0.5})
    assert arm.speed_slider_fraction == 0.5
    with pytest.raises(KeyError):
        arm.write_inputs({"actual_q": 1})


def test_recognise_program() -> None:
    program = recognise_program(render_control_program(25.0))
    assert isinstance(program, CellctlProgram) and program.watchdog_hz == 25.0
    with pytest.raises(UnsupportedProgram, match="not supported"):
        recognise_program("def other():\n  movej([0,0,0,0,0,0])\nend\n")
    with pytest.raises(UnsupportedProgram, match="indented"):
        recognise_program(render_control_program(25.0).replace("  zero =", "zero =", 1))
    with pytest.raises(UnsupportedProgram, match="version"):
        text = render_control_program(25.0).replace(R.CONTROL_PROGRAM_MARKER, "# cellctl-control-program v9")
        recognise_program(text)


def test_bad_construction_is_refused() -> None:
    with pytest.raises(ValueError, match="outside the joint position limits"):
        SimArm(MODEL, q0_rad=np.array([0, 0, 4.0, 0, 0, 0]))
    with pytest.raises(ValueError, match="6 finite"):
        SimArm(MODEL, q0_rad=np.array([0, 0, np.nan, 0, 0, 0]))
    with pytest.raises(ValueError, match="initial_mode"):
        SimArm(MODEL, options=ArmOptions(initial_mode="flying"))
