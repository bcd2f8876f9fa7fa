"""The control program's register map: ONE table, used by the driver, the URScript program and the simulator.

All registers are in the external-client range 24..47 (``reference/rtde.md`` §11), so a fieldbus
adapter never owns them. ``docs/driver.md`` shows the same table; ``tests/unit/test_codec_registers.py``
checks that the two agree and that the URScript program uses exactly these registers.

Program semantics (what the robot runs and what ``sim_backend`` must reproduce, once per 2 ms cycle):

* Start: write outputs HEARTBEAT = 0, HANDSHAKE_ECHO = input HANDSHAKE, SEQUENCE_ECHO = input
  SEQUENCE, PROGRAM_VERSION = :data:`CONTROL_PROGRAM_VERSION`, FAULT = 0, WATCHDOG_HZ = 0, and
  last STATE = IDLE. ``watchdog_hz`` is fixed in the program text (see ``program.py``).
* Each cycle the program reads COMMAND and acts as below, where ``t`` is SPEEDJ_TIME if it lies
  in [0.002, 0.1] else 0.002, and ``dec`` is STOP_DECEL if it lies in (0, 40] else 4.0.
  - SPEEDJ (no latch): checks ACCEL ∈ (0, 40] (else fault BAD_ACCEL), SPEEDJ_TIME ∈ [0.002, 0.1]
    (else BAD_SPEEDJ_TIME), STOP_DECEL ∈ (0, 40] (else BAD_STOP_DECEL); a fault latches FAULT.
    If valid: on the first SPEEDJ since the start the program arms
    ``rtde_set_watchdog("input_int_register_24", watchdog_hz, "stop")`` and writes WATCHDOG_HZ;
    then ``speedj(QD_TARGET, ACCEL, t)``, STATE = SPEEDJ. From then on, if no RTDE package updating
    input_int_register_24 arrives for 1 / watchdog_hz seconds, the controller stops the program
    (the arm decelerates and the program is gone; the driver must upload it again).
  - IDLE: clears any latch (and FAULT = 0); ``speedj(zeros, dec, t)``: decelerate and hold, STATE = IDLE.
  - STOP: latches STOPPED (SPEEDJ is ignored until IDLE); ``speedj(zeros, dec, t)``; STATE = STOPPING
    while the norm of the actual joint speeds is ≥ 0.001 rad/s, then STOPPED.
  - EXIT: ``stopj(dec)``, STATE = NOT_RUNNING, the program ends.
  - any other value: latches FAULT with UNKNOWN_COMMAND.
  - FAULT latched: ``speedj(zeros, 4.0, t)``, STATE = FAULT, FAULT holds the :class:`FaultCode`.
  - Every cycle: HEARTBEAT += 1 (reaching 2**31 - 1 it becomes 0), SEQUENCE_ECHO = input SEQUENCE.
  The watchdog is armed at the first SPEEDJ, not at the start, so the program may wait idle
  while the PC is still connecting; it is armed before the first motion command runs.
* Output registers keep their last value after the program ends: a stale STATE is not proof of
  life; the driver checks ``runtime_state == PLAYING`` and an advancing HEARTBEAT.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

REGISTER_BASE = 24
CONTROL_PROGRAM_VERSION = 1
#: first comment line of the uploaded program; the simulator recognises cellctl's program by it
CONTROL_PROGRAM_MARKER = f"# cellctl-control-program v{CONTROL_PROGRAM_VERSION}"
#: deceleration used when the program itself detects bad inputs (URCL's stopj value)
FAULT_DECEL_RAD_S2 = 4.0
ACCEL_MAX_RAD_S2 = 40.0  # speedj/stopj argument bound enforced by the program
SPEEDJ_TIME_MIN_S = 0.002
SPEEDJ_TIME_MAX_S = 0.1
MOVING_THRESHOLD_RAD_S = 0.001  # STOPPING → STOPPED once the norm of the joint speeds is below this
SEQUENCE_MAX = 2**31 - 1  # the PC's counter wraps from here to 1 (0 = never written)


class Command(IntEnum):
    """input_int_register_24: what the program does this cycle."""

    IDLE = 0
    SPEEDJ = 1
    STOP = 2
    EXIT = 3


class ProgramState(IntEnum):
    """output_int_register_24: what the program is doing (0 is the register's power-on value)."""

    NOT_RUNNING = 0
    IDLE = 1
    SPEEDJ = 2
    STOPPING = 3
    STOPPED = 4
    FAULT = 5


class FaultCode(IntEnum):
    """output_int_register_29: why the program is in FAULT."""

    NONE = 0
    BAD_ACCEL = 1
    BAD_SPEEDJ_TIME = 2
    BAD_STOP_DECEL = 3
    UNKNOWN_COMMAND = 4


@dataclass(frozen=True)
class Register:
    """One row of the map. ``direction``: "input" (PC → robot) or "output" (robot → PC)."""

    key: str
    direction: str
    kind: str  # "int" (INT32) or "double" (DOUBLE)
    index: int
    unit: str
    meaning: str

    @property
    def field(self) -> str:
        """The RTDE field name, e.g. ``input_int_register_24``."""
        return f"{self.direction}_{self.kind}_register_{self.index}"

    @property
    def script_call(self) -> str:
        """The URScript call the program uses for this register."""
        if self.direction == "input":
            name = "read_input_integer_register" if self.kind == "int" else "read_input_float_register"
        else:
            name = "write_output_integer_register" if self.kind == "int" else "write_output_float_register"
        return f"{name}({self.index})"


_JOINTS = ("base", "shoulder", "elbow", "wrist 1", "wrist 2", "wrist 3")


def _qd(i: int) -> Register:
    return Register(
        f"qd_target_{i}", "input", "double", 24 + i, "rad/s", f"speedj target velocity, joint {i} ({_JOINTS[i]})"
    )


#: THE register map (index = absolute register number).
REGISTERS: tuple[Register, ...] = (
    Register("command", "input", "int", 24, "-", "Command word: 0 IDLE, 1 SPEEDJ, 2 STOP, 3 EXIT; watchdog variable"),
    Register("sequence", "input", "int", 25, "-", "PC write counter, +1 per package, wraps 2**31-1 → 1"),
    Register("handshake", "input", "int", 26, "-", "nonce written before the upload; the program echoes it"),
    *(_qd(i) for i in range(6)),
    Register("accel", "input", "double", 30, "rad/s²", "speedj acceleration of the leading joint"),
    Register("speedj_time", "input", "double", 31, "s", "speedj t (time before speedj returns)"),
    Register("stop_decel", "input", "double", 32, "rad/s²", "deceleration of IDLE, STOP and EXIT"),
    Register(
        "state", "output", "int", 24, "-",
        "ProgramState: 0 NOT_RUNNING, 1 IDLE, 2 SPEEDJ, 3 STOPPING, 4 STOPPED, 5 FAULT",
    ),
    Register("heartbeat", "output", "int", 25, "cycles", "+1 every program cycle"),
    Register("handshake_echo", "output", "int", 26, "-", "copy of input handshake at program start"),
    Register("sequence_echo", "output", "int", 27, "-", "input sequence seen this cycle"),
    Register("program_version", "output", "int", 28, "-", f"control program version ({CONTROL_PROGRAM_VERSION})"),
    Register("fault", "output", "int", 29, "-", "FaultCode: 0 none, 1 accel, 2 speedj t, 3 stop decel, 4 command"),
    Register("watchdog_hz", "output", "double", 24, "Hz", "armed watchdog minimum frequency (0 = not armed yet)"),
)  # fmt: skip

BY_KEY: dict[str, Register] = {r.key: r for r in REGISTERS}


def field(key: str) -> str:
    """RTDE field name of a register by key, e.g. ``field("command") == "input_int_register_24"``."""
    return BY_KEY[key].field


QD_TARGET_FIELDS: tuple[str, ...] = tuple(field(f"qd_target_{i}") for i in range(6))
WATCHDOG_FIELD = field("command")

#: the ONE input recipe the driver sends every cycle (order = package layout)
COMMAND_RECIPE: tuple[str, ...] = (
    field("command"),
    field("sequence"),
    field("handshake"),
    *QD_TARGET_FIELDS,
    field("accel"),
    field("speedj_time"),
    field("stop_decel"),
)
#: the output registers the driver streams
STATUS_FIELDS: tuple[str, ...] = tuple(r.field for r in REGISTERS if r.direction == "output")

_used = [(r.direction, r.kind, r.index) for r in REGISTERS]
assert len(set(_used)) == len(_used), "register map has a duplicate"
assert all(REGISTER_BASE <= r.index <= 47 for r in REGISTERS), "register map leaves 24..47"
