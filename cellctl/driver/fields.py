"""RTDE field tables: output and input field names → RTDE type, and the software version that added them.

One table for both sides of the wire: the driver builds its recipes from it and checks the
controller's reply against it; ``sim_backend`` answers setup requests from it. Source:
``reference/rtde.md`` §8 (outputs) and §10 (inputs); types are UR's exact type names (§7).
"""

from __future__ import annotations

from typing import NamedTuple

# RTDE type name -> (struct codes without byte order, number of scalars, size in bytes)
TYPE_STRUCT: dict[str, tuple[str, int, int]] = {
    "BOOL": ("?", 1, 1),
    "UINT8": ("B", 1, 1),
    "UINT32": ("I", 1, 4),
    "UINT64": ("Q", 1, 8),
    "INT32": ("i", 1, 4),
    "DOUBLE": ("d", 1, 8),
    "VECTOR3D": ("3d", 3, 24),
    "VECTOR6D": ("6d", 6, 48),
    "VECTOR6INT32": ("6i", 6, 24),
    "VECTOR6UINT32": ("6I", 6, 24),
}
NOT_FOUND = "NOT_FOUND"
IN_USE = "IN_USE"
ERROR_TOKENS = (NOT_FOUND, IN_USE)

Version = tuple[int, ...]  # (major, minor[, bugfix])


class Since(NamedTuple):
    """First software version with a field: CB3 (3.x) and e-Series (5.x); None = not on that line."""

    cb3: Version | None
    eseries: Version | None


ALWAYS = Since((3, 4), (5, 0))
_REGISTERS_UPPER = Since((3, 9), (5, 3))

# ------------------------------------------------------------------ outputs (controller → client)
_OUTPUTS: list[tuple[str, str, Since | None]] = [
    ("timestamp", "DOUBLE", ALWAYS),
    ("target_q", "VECTOR6D", ALWAYS),
    ("target_qd", "VECTOR6D", ALWAYS),
    ("target_qdd", "VECTOR6D", ALWAYS),
    ("target_current", "VECTOR6D", ALWAYS),
    ("target_moment", "VECTOR6D", ALWAYS),
    ("actual_q", "VECTOR6D", ALWAYS),
    ("actual_qd", "VECTOR6D", ALWAYS),
    ("actual_current", "VECTOR6D", ALWAYS),
    ("actual_current_window", "VECTOR6D", None),
    ("actual_current_as_torque", "VECTOR6D", Since(None, (5, 23))),
    ("joint_control_output", "VECTOR6D", ALWAYS),
    ("actual_TCP_pose", "VECTOR6D", ALWAYS),
    ("actual_TCP_speed", "VECTOR6D", ALWAYS),
    ("actual_TCP_force", "VECTOR6D", ALWAYS),
    ("target_TCP_pose", "VECTOR6D", ALWAYS),
    ("target_TCP_speed", "VECTOR6D", ALWAYS),
    ("actual_digital_input_bits", "UINT64", ALWAYS),
    ("joint_temperatures", "VECTOR6D", ALWAYS),
    ("actual_execution_time", "DOUBLE", ALWAYS),
    ("robot_mode", "INT32", ALWAYS),
    ("joint_mode", "VECTOR6INT32", ALWAYS),
    ("safety_mode", "INT32", ALWAYS),
    ("safety_status", "INT32", Since((3, 10), (5, 4))),
    ("actual_tool_accelerometer", "VECTOR3D", ALWAYS),
    ("speed_scaling", "DOUBLE", ALWAYS),
    ("target_speed_fraction", "DOUBLE", ALWAYS),
    ("actual_momentum", "DOUBLE", ALWAYS),
    ("actual_main_voltage", "DOUBLE", ALWAYS),
    ("actual_robot_voltage", "DOUBLE", ALWAYS),
    ("actual_robot_current", "DOUBLE", ALWAYS),
    ("actual_joint_voltage", "VECTOR6D", ALWAYS),
    ("actual_digital_output_bits", "UINT64", ALWAYS),
    ("runtime_state", "UINT32", ALWAYS),
    ("elbow_position", "VECTOR3D", Since((3, 5), (5, 0))),
    ("elbow_velocity", "VECTOR3D", Since((3, 5), (5, 0))),
    ("robot_status_bits", "UINT32", ALWAYS),
    ("safety_status_bits", "UINT32", ALWAYS),
    ("analog_io_types", "UINT32", ALWAYS),
    ("standard_analog_input0", "DOUBLE", ALWAYS),
    ("standard_analog_input1", "DOUBLE", ALWAYS),
    ("standard_analog_output0", "DOUBLE", ALWAYS),
    ("standard_analog_output1", "DOUBLE", ALWAYS),
    ("io_current", "DOUBLE", ALWAYS),
    ("euromap67_input_bits", "UINT32", ALWAYS),
    ("euromap67_output_bits", "UINT32", ALWAYS),
    ("euromap67_24V_voltage", "DOUBLE", ALWAYS),
    ("euromap67_24V_current", "DOUBLE", ALWAYS),
    ("tool_mode", "UINT32", ALWAYS),
    ("tool_analog_input_types", "UINT32", ALWAYS),
    ("tool_analog_input0", "DOUBLE", ALWAYS),
    ("tool_analog_input1", "DOUBLE", ALWAYS),
    ("tool_output_voltage", "INT32", ALWAYS),
    ("tool_output_current", "DOUBLE", ALWAYS),
    ("tool_temperature", "DOUBLE", ALWAYS),
    ("tcp_force_scalar", "DOUBLE", ALWAYS),
    ("tool_output_mode", "UINT8", ALWAYS),
    ("tool_digital_output0_mode", "UINT8", ALWAYS),
    ("tool_digital_output1_mode", "UINT8", ALWAYS),
    ("payload", "DOUBLE", Since((3, 11), (5, 5, 1))),
    ("payload_cog", "VECTOR3D", Since((3, 11), (5, 5, 1))),
    ("payload_inertia", "VECTOR6D", Since((3, 15), (5, 11))),
    ("script_control_line", "UINT32", Since((3, 14), (5, 9))),
    ("ft_raw_wrench", "VECTOR6D", Since(None, (5, 9))),
    ("tcp_offset", "VECTOR6D", None),
    ("joint_position_deviation_ratio", "DOUBLE", None),
    ("collision_detection_ratio", "DOUBLE", None),
    ("time_scale_source", "INT32", None),
    ("output_bit_registers0_to_31", "UINT32", ALWAYS),
    ("output_bit_registers32_to_63", "UINT32", ALWAYS),
    ("input_bit_registers0_to_31", "UINT32", ALWAYS),
    ("input_bit_registers32_to_63", "UINT32", ALWAYS),
]
for _x in range(64, 128):
    _OUTPUTS.append((f"output_bit_register_{_x}", "BOOL", _REGISTERS_UPPER))
    _OUTPUTS.append((f"input_bit_register_{_x}", "BOOL", _REGISTERS_UPPER))
for _x in range(48):
    _since = ALWAYS if _x < 24 else _REGISTERS_UPPER
    for _kind, _t in (("int", "INT32"), ("double", "DOUBLE")):
        _OUTPUTS.append((f"output_{_kind}_register_{_x}", _t, _since))
        _OUTPUTS.append((f"input_{_kind}_register_{_x}", _t, _since))

# ------------------------------------------------------------------ inputs (client → controller)
_INPUTS: list[tuple[str, str, Since | None]] = [
    ("speed_slider_mask", "UINT32", ALWAYS),
    ("speed_slider_fraction", "DOUBLE", ALWAYS),
    ("standard_digital_output_mask", "UINT8", ALWAYS),
    ("standard_digital_output", "UINT8", ALWAYS),
    ("configurable_digital_output_mask", "UINT8", ALWAYS),
    ("configurable_digital_output", "UINT8", ALWAYS),
    ("tool_digital_output_mask", "UINT8", ALWAYS),
    ("tool_digital_output", "UINT8", ALWAYS),
    ("standard_analog_output_mask", "UINT8", ALWAYS),
    ("standard_analog_output_type", "UINT8", ALWAYS),
    ("standard_analog_output_0", "DOUBLE", ALWAYS),
    ("standard_analog_output_1", "DOUBLE", ALWAYS),
    ("input_bit_registers0_to_31", "UINT32", ALWAYS),
    ("input_bit_registers32_to_63", "UINT32", ALWAYS),
    ("external_force_torque", "VECTOR6D", ALWAYS),
]
for _x in range(64, 128):
    _INPUTS.append((f"input_bit_register_{_x}", "BOOL", _REGISTERS_UPPER))
for _x in range(48):
    _since = ALWAYS if _x < 24 else _REGISTERS_UPPER
    _INPUTS.append((f"input_int_register_{_x}", "INT32", _since))
    _INPUTS.append((f"input_double_register_{_x}", "DOUBLE", _since))

#: output field name -> RTDE type
OUTPUT_FIELDS: dict[str, str] = {name: t for name, t, _ in _OUTPUTS}
#: input field name -> RTDE type
INPUT_FIELDS: dict[str, str] = {name: t for name, t, _ in _INPUTS}
#: field name -> first version per product line; None = version not recorded (assumed available)
OUTPUT_SINCE: dict[str, Since | None] = {name: s for name, _, s in _OUTPUTS}
INPUT_SINCE: dict[str, Since | None] = {name: s for name, _, s in _INPUTS}

#: input fields a fieldbus adapter (EtherNet/IP, PROFINET, MODBUS) may own (rtde.md §11)
FIELDBUS_RANGE_INPUTS: frozenset[str] = frozenset(
    [f"input_int_register_{x}" for x in range(24)]
    + [f"input_double_register_{x}" for x in range(24)]
    + ["input_bit_registers0_to_31", "input_bit_registers32_to_63"]
)

# ur_rtde's default output list (rtde.md §15.6), useful for compatibility tests and benchmarks.
UR_RTDE_DEFAULT_OUTPUTS: tuple[str, ...] = (
    "timestamp", "target_q", "target_qd", "target_qdd", "target_current", "target_moment",
    "actual_q", "actual_qd", "actual_current", "joint_control_output", "actual_TCP_pose",
    "actual_TCP_speed", "actual_TCP_force", "target_TCP_pose", "target_TCP_speed",
    "actual_digital_input_bits", "joint_temperatures", "actual_execution_time", "robot_mode",
    "joint_mode", "safety_mode", "actual_tool_accelerometer", "speed_scaling",
    "target_speed_fraction", "actual_momentum", "actual_main_voltage", "actual_robot_voltage",
    "actual_robot_current", "actual_joint_voltage", "actual_digital_output_bits", "runtime_state",
    "standard_analog_input0", "standard_analog_input1", "standard_analog_output0",
    "standard_analog_output1", "robot_status_bits", "safety_status_bits", "output_int_register_2",
    *(f"output_int_register_{x}" for x in range(12, 20)),
    *(f"output_double_register_{x}" for x in range(12, 20)),
    "ft_raw_wrench", "payload", "payload_cog", "payload_inertia",
)  # fmt: skip


def output_type(name: str) -> str | None:
    """RTDE type of an output field, or None if the name is unknown."""
    return OUTPUT_FIELDS.get(name)


def input_type(name: str) -> str | None:
    """RTDE type of an input field, or None if the name is unknown."""
    return INPUT_FIELDS.get(name)


def minimum_version(name: str, major: int, *, output: bool = True) -> Version | None:
    """First version of the product line of ``major`` (3 = CB3, ≥ 5 = e-Series) that has the field.

    None when the field is unknown, not recorded, or does not exist on that line (see :func:`available`).
    """
    since = (OUTPUT_SINCE if output else INPUT_SINCE).get(name)
    if since is None:
        return None
    return since.cb3 if major < 5 else since.eseries


def available(name: str, version: Version, *, output: bool = True) -> bool:
    """Whether a controller of ``version`` (major, minor, bugfix, ...) knows the field.

    Unknown names are unavailable; fields whose first version is not recorded count as available;
    fields that do not exist on a product line (e.g. ``ft_raw_wrench`` on CB3) are unavailable there.
    PolyScope X (major ≥ 10) is treated like e-Series 5.x for these gates.
    """
    table = OUTPUT_SINCE if output else INPUT_SINCE
    if name not in table:
        return False
    since = table[name]
    if since is None:
        return True
    first = since.cb3 if version[0] < 5 else since.eseries
    if first is None:
        return False
    if version[0] >= 10:
        return True
    return tuple(version[: len(first)]) >= first


def format_version(version: Version) -> str:
    return ".".join(str(v) for v in version)


def describe_missing(name: str, controller_version: Version | None, *, output: bool = True) -> str:
    """One line for a NOT_FOUND field: what it is and which software version has it, if known."""
    table = OUTPUT_SINCE if output else INPUT_SINCE
    if name not in table:
        return f"{name!r} (not an RTDE {'output' if output else 'input'} field known to cellctl; check the spelling)"
    since = table[name]
    if since is None:
        return f"{name!r} (added in a newer software version; the exact version is not recorded)"
    parts = []
    if since.eseries is not None:
        parts.append(f"PolyScope ≥ {format_version(since.eseries)} (e-Series)")
    else:
        parts.append("not available on e-Series")
    if since.cb3 is not None:
        parts.append(f"≥ {format_version(since.cb3)} (CB3)")
    else:
        parts.append("not available on CB3")
    return f"{name!r} (needs {', '.join(parts)})"
