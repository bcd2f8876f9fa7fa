"""Every RTDE output field of ``cellctl.driver.fields`` as a getter on :class:`SimArm`.

Values have the Python shape of their RTDE type (vectors as tuples, ints for INT32/UINT*,
bool for BOOL), so a compiled :class:`cellctl.driver.codec.Recipe` packs them directly.
Fields the kinematic arm does not model (currents, forces, temperatures, euromap, tool I/O)
report plausible constants of an idle, healthy UR10e.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from cellctl.driver.fields import OUTPUT_FIELDS
from sim_backend.arm import SimArm
from sim_backend.modes import JOINT_MODE_IDLE, JOINT_MODE_POWER_OFF, JOINT_MODE_RUNNING, RobotMode

Getter = Callable[[SimArm], Any]

_ZERO3 = (0.0, 0.0, 0.0)
_ZERO6 = (0.0,) * 6
JOINT_TEMPERATURE_C = 32.0
MAIN_VOLTAGE_V = 48.0


def _vec(attr: str) -> Getter:
    return lambda arm: getattr(arm, attr)


def _const(value: Any) -> Getter:
    return lambda arm: value


def _joint_mode(arm: SimArm) -> tuple[int, ...]:
    if arm.robot_mode == RobotMode.RUNNING:
        mode = JOINT_MODE_RUNNING
    elif arm.powered:
        mode = JOINT_MODE_IDLE
    else:
        mode = JOINT_MODE_POWER_OFF
    return (mode,) * 6


def _powered(value: Any, off: Any) -> Getter:
    return lambda arm: value if arm.powered else off


def _momentum(arm: SimArm) -> float:
    vx, vy, vz = arm.tcp_speed_vector()[:3]
    return arm.payload_kg * (vx * vx + vy * vy + vz * vz) ** 0.5


def _bits(word: str, lo: int) -> Getter:
    if word == "out":
        return lambda arm: (arm.out_bits >> lo) & 0xFFFFFFFF
    return lambda arm: int(arm.inputs[f"input_bit_registers{lo}_to_{lo + 31}"])


def _build() -> dict[str, Getter]:
    g: dict[str, Getter] = {
        "timestamp": lambda arm: arm.time_s,
        "target_q": _vec("q_tuple"),
        "target_qd": _vec("qd_tuple"),
        "target_qdd": _vec("qdd_tuple"),
        "target_current": _const(_ZERO6),
        "target_moment": _const(_ZERO6),
        "actual_q": _vec("q_tuple"),
        "actual_qd": _vec("qd_tuple"),
        "actual_current": _const(_ZERO6),
        "actual_current_window": _const(_ZERO6),
        "actual_current_as_torque": _const(_ZERO6),
        "joint_control_output": _const(_ZERO6),
        "actual_TCP_pose": lambda arm: arm.tcp_pose_vector(),
        "actual_TCP_speed": lambda arm: arm.tcp_speed_vector(),
        "actual_TCP_force": _const(_ZERO6),
        "target_TCP_pose": lambda arm: arm.tcp_pose_vector(),
        "target_TCP_speed": lambda arm: arm.tcp_speed_vector(),
        "actual_digital_input_bits": lambda arm: arm.digital_input_bits,
        "joint_temperatures": _const((JOINT_TEMPERATURE_C,) * 6),
        "actual_execution_time": lambda arm: arm.last_step_s,
        "robot_mode": lambda arm: int(arm.robot_mode),
        "joint_mode": _joint_mode,
        "safety_mode": lambda arm: int(arm.safety_mode),
        "safety_status": lambda arm: int(arm.safety_mode),
        "actual_tool_accelerometer": _const((0.0, 0.0, -9.81)),
        "speed_scaling": _const(1.0),
        "target_speed_fraction": lambda arm: arm.speed_slider_fraction,
        "actual_momentum": _momentum,
        "actual_main_voltage": _const(MAIN_VOLTAGE_V),
        "actual_robot_voltage": _powered(MAIN_VOLTAGE_V, 0.0),
        "actual_robot_current": _powered(0.6, 0.0),
        "actual_joint_voltage": _powered((MAIN_VOLTAGE_V,) * 6, _ZERO6),
        "actual_digital_output_bits": lambda arm: arm.digital_output_bits,
        "runtime_state": lambda arm: int(arm.runtime_state),
        "elbow_position": lambda arm: arm.elbow_position(),
        "elbow_velocity": lambda arm: arm.elbow_velocity(),
        "robot_status_bits": lambda arm: arm.robot_status_bits,
        "safety_status_bits": lambda arm: arm.safety_status_bits,
        "analog_io_types": lambda arm: arm.analog_output_types,
        "standard_analog_input0": _const(0.0),
        "standard_analog_input1": _const(0.0),
        "standard_analog_output0": lambda arm: arm.analog_output[0],
        "standard_analog_output1": lambda arm: arm.analog_output[1],
        "io_current": _const(0.0),
        "euromap67_input_bits": _const(0),
        "euromap67_output_bits": _const(0),
        "euromap67_24V_voltage": _const(0.0),
        "euromap67_24V_current": _const(0.0),
        "tool_mode": _const(0),
        "tool_analog_input_types": _const(0),
        "tool_analog_input0": _const(0.0),
        "tool_analog_input1": _const(0.0),
        "tool_output_voltage": _const(0),
        "tool_output_current": _const(0.0),
        "tool_temperature": _const(JOINT_TEMPERATURE_C),
        "tcp_force_scalar": _const(0.0),
        "tool_output_mode": _const(0),
        "tool_digital_output0_mode": _const(0),
        "tool_digital_output1_mode": _const(0),
        "payload": lambda arm: arm.payload_kg,
        "payload_cog": _const(_ZERO3),
        "payload_inertia": _const(_ZERO6),
        "script_control_line": lambda arm: 1 if arm.runtime_state == 2 else 0,
        "ft_raw_wrench": _const(_ZERO6),
        "tcp_offset": lambda arm: arm.tcp_offset_vector(),
        "joint_position_deviation_ratio": _const(0.0),
        "collision_detection_ratio": _const(0.0),
        "time_scale_source": _const(0),
        "output_bit_registers0_to_31": _bits("out", 0),
        "output_bit_registers32_to_63": _bits("out", 32),
        "input_bit_registers0_to_31": _bits("in", 0),
        "input_bit_registers32_to_63": _bits("in", 32),
    }
    for x in range(64, 128):
        g[f"output_bit_register_{x}"] = lambda arm, x=x: bool((arm.out_bits >> x) & 1)
        g[f"input_bit_register_{x}"] = lambda arm, x=x: bool(arm.inputs[f"input_bit_register_{x}"])
    for x in range(48):
        g[f"output_int_register_{x}"] = lambda arm, x=x: arm.out_int[x]
        g[f"output_double_register_{x}"] = lambda arm, x=x: arm.out_double[x]
        g[f"input_int_register_{x}"] = lambda arm, x=x: arm.inputs[f"input_int_register_{x}"]
        g[f"input_double_register_{x}"] = lambda arm, x=x: arm.inputs[f"input_double_register_{x}"]
    missing = sorted(set(OUTPUT_FIELDS) - set(g))
    if missing:
        raise RuntimeError(f"simulator has no value for output fields {missing}")
    return g


OUTPUT_GETTERS: dict[str, Getter] = _build()


def compile_getters(names: Sequence[str]) -> Callable[[SimArm], list[Any]]:
    """One function that reads a recipe's values from the arm, in recipe order."""
    getters = [OUTPUT_GETTERS[name] for name in names]
    return lambda arm: [get(arm) for get in getters]
