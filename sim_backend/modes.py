"""Controller enumerations and status bits as RTDE reports them (reference/rtde.md §9)."""

from __future__ import annotations

from enum import IntEnum


class RobotMode(IntEnum):
    """``robot_mode`` (INT32)."""

    NO_CONTROLLER = -1
    DISCONNECTED = 0
    CONFIRM_SAFETY = 1
    BOOTING = 2
    POWER_OFF = 3
    POWER_ON = 4
    IDLE = 5
    BACKDRIVE = 6
    RUNNING = 7
    UPDATING_FIRMWARE = 8


class SafetyMode(IntEnum):
    """``safety_mode`` / ``safety_status`` (INT32); the values the simulator can take."""

    NORMAL = 1
    REDUCED = 2
    PROTECTIVE_STOP = 3
    RECOVERY = 4
    SAFEGUARD_STOP = 5
    SYSTEM_EMERGENCY_STOP = 6
    ROBOT_EMERGENCY_STOP = 7
    VIOLATION = 8
    FAULT = 9


class RuntimeState(IntEnum):
    """``runtime_state`` (UINT32)."""

    STOPPING = 0
    STOPPED = 1
    PLAYING = 2
    PAUSING = 3
    PAUSED = 4
    RESUMING = 5


# robot_status_bits
ROBOT_BIT_POWER_ON = 1 << 0
ROBOT_BIT_PROGRAM_RUNNING = 1 << 1

# safety_status_bits
SAFETY_BIT_NORMAL = 1 << 0
SAFETY_BIT_REDUCED = 1 << 1
SAFETY_BIT_PROTECTIVE_STOP = 1 << 2
SAFETY_BIT_RECOVERY = 1 << 3
SAFETY_BIT_SAFEGUARD_STOP = 1 << 4
SAFETY_BIT_SYSTEM_ESTOP = 1 << 5
SAFETY_BIT_ROBOT_ESTOP = 1 << 6
SAFETY_BIT_ESTOP = 1 << 7
SAFETY_BIT_VIOLATION = 1 << 8
SAFETY_BIT_FAULT = 1 << 9
SAFETY_BIT_STOPPED_DUE_TO_SAFETY = 1 << 10

# joint_mode (rtde.md §9.5, project choice: 253 with brakes released, 255 when idle)
JOINT_MODE_RUNNING = 253
JOINT_MODE_IDLE = 255
JOINT_MODE_POWER_OFF = 239

POWERED_MODES = frozenset({RobotMode.POWER_ON, RobotMode.IDLE, RobotMode.BACKDRIVE, RobotMode.RUNNING})


_SAFETY_BITS: dict[int, int] = {
    SafetyMode.NORMAL: SAFETY_BIT_NORMAL,
    SafetyMode.REDUCED: SAFETY_BIT_REDUCED,
    SafetyMode.PROTECTIVE_STOP: SAFETY_BIT_PROTECTIVE_STOP | SAFETY_BIT_STOPPED_DUE_TO_SAFETY,
    SafetyMode.RECOVERY: SAFETY_BIT_RECOVERY,
    SafetyMode.SAFEGUARD_STOP: SAFETY_BIT_SAFEGUARD_STOP | SAFETY_BIT_STOPPED_DUE_TO_SAFETY,
    SafetyMode.SYSTEM_EMERGENCY_STOP: SAFETY_BIT_SYSTEM_ESTOP | SAFETY_BIT_ESTOP | SAFETY_BIT_STOPPED_DUE_TO_SAFETY,
    SafetyMode.ROBOT_EMERGENCY_STOP: SAFETY_BIT_ROBOT_ESTOP | SAFETY_BIT_ESTOP | SAFETY_BIT_STOPPED_DUE_TO_SAFETY,
    SafetyMode.VIOLATION: SAFETY_BIT_VIOLATION | SAFETY_BIT_STOPPED_DUE_TO_SAFETY,
    SafetyMode.FAULT: SAFETY_BIT_FAULT | SAFETY_BIT_STOPPED_DUE_TO_SAFETY,
}


def safety_status_bits(mode: SafetyMode) -> int:
    """The consistent ``safety_status_bits`` for a safety mode (rtde.md §9.6)."""
    return _SAFETY_BITS[mode]
