"""cellctl's URScript control program: the package resource, its rendering, recognition and reference model.

``render_control_program(watchdog_hz)`` gives the text the driver uploads. ``parse_control_program``
recognises it (by :data:`~cellctl.driver.registers.CONTROL_PROGRAM_MARKER`) and reads back the
templated values — the simulator uses it so it does not have to interpret URScript.
:class:`ControlProgramModel` is the program's register protocol as a pure state machine (no clock,
no motion): the simulator runs it once per cycle and integrates the motion it returns.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources

from cellctl.driver import registers as R

PROGRAM_RESOURCE = "cellctl_control.script"
WATCHDOG_PLACEHOLDER = "{watchdog_hz}"
WATCHDOG_LINE_PREFIX = "global cellctl_watchdog_hz = "
WATCHDOG_HZ_RANGE = (1.0, 500.0)  # what the driver will render


class ScriptError(ValueError):
    """A URScript text breaks the controller's layout rules or is not a valid cellctl program."""


@dataclass(frozen=True)
class ControlProgramInfo:
    version: int
    watchdog_hz: float


def program_template() -> str:
    """The packaged program text, with the ``{watchdog_hz}`` placeholder."""
    return resources.files("cellctl.driver").joinpath(PROGRAM_RESOURCE).read_text(encoding="ascii")


def render_control_program(watchdog_hz: float) -> str:
    """The program text to upload, with the watchdog minimum frequency filled in."""
    lo, hi = WATCHDOG_HZ_RANGE
    if not (math.isfinite(watchdog_hz) and lo <= watchdog_hz <= hi):
        raise ValueError(f"watchdog minimum frequency must be in [{lo}, {hi}] Hz, got {watchdog_hz}")
    text = program_template().replace(WATCHDOG_PLACEHOLDER, repr(float(watchdog_hz)))
    check_script_layout(text)
    return text


def check_script_layout(text: str) -> None:
    """The rules of the script ports (rtde.md §12.1): ASCII; first line ``def``/``sec`` in column 0;
    every other non-empty line indented; last line ``end`` in column 0."""
    try:
        text.encode("ascii")
    except UnicodeEncodeError as exc:
        raise ScriptError(f"script is not ASCII (position {exc.start})") from None
    lines = text.rstrip("\n").split("\n")
    if len(lines) < 2:
        raise ScriptError("script needs at least a 'def' line and an 'end' line")
    if not (lines[0].startswith("def ") or lines[0].startswith("sec ")):
        raise ScriptError(f"first line must start with 'def' or 'sec' in column 0, got {lines[0][:40]!r}")
    if lines[-1].rstrip() != "end":
        raise ScriptError(f"last line must be 'end' in column 0, got {lines[-1][:40]!r}")
    for number, line in enumerate(lines[1:-1], start=2):
        if line.strip() and not line[0].isspace():
            raise ScriptError(f"line {number} is not indented: {line[:40]!r}")


def parse_control_program(text: str) -> ControlProgramInfo | None:
    """Recognise cellctl's control program: None if the marker is absent; ScriptError if it is
    present but the text is malformed (layout, missing or bad watchdog line, unknown version)."""
    lines = [line.strip() for line in text.split("\n")]
    marker = next((line for line in lines if line.startswith("# cellctl-control-program ")), None)
    if marker is None:
        return None
    check_script_layout(text)
    if marker != R.CONTROL_PROGRAM_MARKER:
        expected = R.CONTROL_PROGRAM_MARKER
        raise ScriptError(f"unsupported cellctl control program version {marker!r}; expected {expected!r}")
    watchdog = [line for line in lines if line.startswith(WATCHDOG_LINE_PREFIX)]
    if len(watchdog) != 1:
        raise ScriptError(f"expected one '{WATCHDOG_LINE_PREFIX}<Hz>' line, found {len(watchdog)}")
    try:
        watchdog_hz = float(watchdog[0][len(WATCHDOG_LINE_PREFIX) :])
    except ValueError:
        raise ScriptError(f"watchdog frequency is not a number: {watchdog[0]!r}") from None
    if not (math.isfinite(watchdog_hz) and watchdog_hz > 0):
        raise ScriptError(f"watchdog frequency must be positive, got {watchdog_hz}")
    return ControlProgramInfo(R.CONTROL_PROGRAM_VERSION, watchdog_hz)


# ------------------------------------------------------------------------- reference model
@dataclass(frozen=True)
class Motion:
    """What the program commands this cycle: ``speedj(qd, accel, time_s)`` or ``stopj(accel)``."""

    kind: str  # "speedj" or "stopj"
    qd_rad_s: tuple[float, ...]
    accel_rad_s2: float
    time_s: float


_ZERO = (0.0,) * 6


class ControlProgramModel:
    """The program's register protocol (registers.py docstring), one ``step`` per controller cycle.

    ``start(inputs)`` at program start; ``step(inputs, joint_speed_norm_rad_s)`` each cycle returns
    the motion to execute; ``outputs`` maps output register field → value; ``running`` turns False
    after EXIT. ``inputs`` maps input register field names to their current values (missing = 0).
    The watchdog *timing* is the caller's (it knows when input_int_register_24 was last updated):
    once ``watchdog_armed`` is True and no update arrived for ``1 / watchdog_hz`` s, stop the program.
    """

    def __init__(self, watchdog_hz: float) -> None:
        self.watchdog_hz = float(watchdog_hz)
        self.watchdog_armed = False
        self.running = False
        self.outputs: dict[str, float | int] = {r.field: 0 for r in R.REGISTERS if r.direction == "output"}
        self._latch = 0
        self._fault = R.FaultCode.NONE
        self._heartbeat = 0

    def _out(self, key: str, value: float | int) -> None:
        self.outputs[R.field(key)] = value

    def start(self, inputs: Mapping[str, float | int]) -> None:
        self.running = True
        self.watchdog_armed = False
        self._latch, self._fault, self._heartbeat = 0, R.FaultCode.NONE, 0
        self._out("heartbeat", 0)
        self._out("handshake_echo", int(inputs.get(R.field("handshake"), 0)))
        self._out("sequence_echo", int(inputs.get(R.field("sequence"), 0)))
        self._out("program_version", R.CONTROL_PROGRAM_VERSION)
        self._out("fault", 0)
        self._out("watchdog_hz", 0.0)
        self._out("state", int(R.ProgramState.IDLE))

    def step(self, inputs: Mapping[str, float | int], joint_speed_norm_rad_s: float) -> Motion:
        if not self.running:
            raise RuntimeError("control program is not running")
        get = inputs.get
        cmd = int(get(R.field("command"), 0))
        acc = float(get(R.field("accel"), 0.0))
        t = float(get(R.field("speedj_time"), 0.0))
        dec = float(get(R.field("stop_decel"), 0.0))
        t_ok = R.SPEEDJ_TIME_MIN_S <= t <= R.SPEEDJ_TIME_MAX_S
        dec_ok = 0.0 < dec <= R.ACCEL_MAX_RAD_S2
        t_safe = t if t_ok else R.SPEEDJ_TIME_MIN_S
        dec_safe = dec if dec_ok else R.FAULT_DECEL_RAD_S2
        if cmd == R.Command.EXIT:
            self.running = False
            self._out("state", int(R.ProgramState.NOT_RUNNING))
            return Motion("stopj", _ZERO, dec_safe, 0.0)
        if cmd == R.Command.IDLE:
            self._latch, self._fault = 0, R.FaultCode.NONE
        elif cmd == R.Command.STOP:
            if self._latch == 0:
                self._latch = R.ProgramState.STOPPED
        elif cmd == R.Command.SPEEDJ:
            if self._latch == 0:
                if not 0.0 < acc <= R.ACCEL_MAX_RAD_S2:
                    self._fault = R.FaultCode.BAD_ACCEL
                elif not t_ok:
                    self._fault = R.FaultCode.BAD_SPEEDJ_TIME
                elif not dec_ok:
                    self._fault = R.FaultCode.BAD_STOP_DECEL
                if self._fault != R.FaultCode.NONE:
                    self._latch = R.ProgramState.FAULT
        else:
            self._latch, self._fault = R.ProgramState.FAULT, R.FaultCode.UNKNOWN_COMMAND

        if self._latch == 0 and cmd == R.Command.SPEEDJ:
            if not self.watchdog_armed:
                self.watchdog_armed = True
                self._out("watchdog_hz", self.watchdog_hz)
            state = R.ProgramState.SPEEDJ
            qd = tuple(float(get(f, 0.0)) for f in R.QD_TARGET_FIELDS)
            motion = Motion("speedj", qd, acc, t_safe)
        elif self._latch == R.ProgramState.FAULT:
            state = R.ProgramState.FAULT
            motion = Motion("speedj", _ZERO, R.FAULT_DECEL_RAD_S2, t_safe)
        elif self._latch == R.ProgramState.STOPPED:
            moving = joint_speed_norm_rad_s >= R.MOVING_THRESHOLD_RAD_S
            state = R.ProgramState.STOPPING if moving else R.ProgramState.STOPPED
            motion = Motion("speedj", _ZERO, dec_safe, t_safe)
        else:
            state = R.ProgramState.IDLE
            motion = Motion("speedj", _ZERO, dec_safe, t_safe)
        self._heartbeat = self._heartbeat + 1 if self._heartbeat + 1 < R.SEQUENCE_MAX else 0
        self._out("state", int(state))
        self._out("heartbeat", self._heartbeat)
        self._out("sequence_echo", int(get(R.field("sequence"), 0)))
        self._out("fault", int(self._fault))
        return motion
