"""Robot-side program models the simulated controller can run (it does not interpret URScript).

:class:`CellctlProgram` runs cellctl's control program through the driver's own reference model
(:class:`cellctl.driver.program.ControlProgramModel`, the register protocol of
``cellctl/driver/registers.py``), so the simulator and the URScript program share one definition.
:func:`recognise_program` turns an uploaded script into a program model or says why it cannot run.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from cellctl.driver import registers as reg
from cellctl.driver.program import ControlProgramModel, ScriptError, check_script_layout, parse_control_program
from cellctl.driver.registers import Command, FaultCode, ProgramState

if TYPE_CHECKING:
    from sim_backend.arm import SimArm

_OUTPUT_REGISTERS = tuple((r.field, r.kind, r.index) for r in reg.REGISTERS if r.direction == "output")


class UnsupportedProgram(ValueError):
    """An uploaded script is not a program this simulator can run; the message says why."""


_IN = {r.key: r.field for r in reg.REGISTERS if r.direction == "input"}
_OUT_INDEX = {r.key: r.index for r in reg.REGISTERS if r.direction == "output"}
_CMD, _ACC, _T, _DEC, _SEQ = (_IN[k] for k in ("command", "accel", "speedj_time", "stop_decel", "sequence"))
_QD_FIELDS = reg.QD_TARGET_FIELDS
_O_STATE, _O_HEARTBEAT, _O_SEQ, _O_FAULT, _O_WATCHDOG = (
    _OUT_INDEX[k] for k in ("state", "heartbeat", "sequence_echo", "fault", "watchdog_hz")
)
_T_MIN, _T_MAX, _A_MAX = reg.SPEEDJ_TIME_MIN_S, reg.SPEEDJ_TIME_MAX_S, reg.ACCEL_MAX_RAD_S2
_ZERO6 = (0.0,) * 6
_LATCH_STOP, _LATCH_FAULT = int(ProgramState.STOPPED), int(ProgramState.FAULT)


class CellctlProgram:
    """cellctl's control program on the simulated controller, with the controller built-ins it
    calls (speedj, stopj, rtde_set_watchdog, output registers).

    The register protocol is the driver's :class:`~cellctl.driver.program.ControlProgramModel`
    (the reference, which mirrors the URScript text). By default it runs as an equivalent inlined
    state machine, ~3× faster (the in-process simulator runs it 500 times per simulated second);
    ``reference_model=True`` runs the driver's model itself. A unit test checks that both produce
    identical outputs and motions on random command sequences.
    """

    def __init__(self, watchdog_hz: float, name: str = "cellctl_control", *, reference_model: bool = False) -> None:
        self.name = name
        self.watchdog_hz = float(watchdog_hz)
        self.reference_model = reference_model
        self.model = ControlProgramModel(self.watchdog_hz)
        self.running = False
        self.watchdog_armed = False
        self._latch = 0
        self._fault = 0
        self._heartbeat = 0
        self._inputs: dict[str, object] = {}

    @property
    def stop_decel_rad_s2(self) -> float:
        """Deceleration when the controller stops the program (watchdog, Dashboard ``stop``): the
        program's own stop deceleration (input STOP_DECEL when valid, else the fault deceleration)."""
        value = float(self._inputs.get(_DEC, 0.0))  # type: ignore[arg-type]
        return value if math.isfinite(value) and 0.0 < value <= _A_MAX else reg.FAULT_DECEL_RAD_S2

    def start(self, arm: SimArm) -> None:
        self._inputs = arm.inputs
        self.model = ControlProgramModel(self.watchdog_hz)
        self.model.start(arm.inputs)  # type: ignore[arg-type]
        self.running, self.watchdog_armed = True, False
        self._latch, self._fault, self._heartbeat = 0, 0, 0
        self._write_model_outputs(arm)

    def cycle(self, arm: SimArm) -> None:
        if self.reference_model:
            self._cycle_reference(arm)
        else:
            self._cycle_inline(arm)
        if not self.running:
            arm.stop_program("the control program exited (command EXIT)")

    # -- the reference model ------------------------------------------------------------------
    def _cycle_reference(self, arm: SimArm) -> None:
        speed_norm = math.sqrt(sum(v * v for v in arm.qd_tuple))
        motion = self.model.step(arm.inputs, speed_norm)  # type: ignore[arg-type]
        if self.model.watchdog_armed and not self.watchdog_armed:
            self.watchdog_armed = True
            arm.set_watchdog(reg.WATCHDOG_FIELD, self.watchdog_hz, "stop")
        if motion.kind == "stopj":
            arm.stopj(motion.accel_rad_s2)
        else:
            arm.speedj(motion.qd_rad_s, motion.accel_rad_s2)
        self._write_model_outputs(arm)
        self.running = self.model.running

    def _write_model_outputs(self, arm: SimArm) -> None:
        outputs = self.model.outputs
        for r in _OUTPUT_REGISTERS:
            name, kind, index = r
            if kind == "int":
                arm.out_int[index] = int(outputs[name])
            else:
                arm.out_double[index] = float(outputs[name])

    # -- the same state machine, inlined -------------------------------------------------------
    def _cycle_inline(self, arm: SimArm) -> None:  # noqa: C901 - one branch per command, as the script
        inputs = arm.inputs
        cmd = int(inputs[_CMD])  # type: ignore[call-overload]
        acc = float(inputs[_ACC])  # type: ignore[arg-type]
        t = float(inputs[_T])  # type: ignore[arg-type]
        dec = float(inputs[_DEC])  # type: ignore[arg-type]
        t_ok = _T_MIN <= t <= _T_MAX
        dec_ok = 0.0 < dec <= _A_MAX
        dec_safe = dec if dec_ok else reg.FAULT_DECEL_RAD_S2
        out_int = arm.out_int
        if cmd == Command.EXIT:
            self.running = False
            out_int[_O_STATE] = int(ProgramState.NOT_RUNNING)
            arm.stopj(dec_safe)
            return
        if cmd == Command.IDLE:
            self._latch, self._fault = 0, 0
        elif cmd == Command.STOP:
            if self._latch == 0:
                self._latch = _LATCH_STOP
        elif cmd == Command.SPEEDJ:
            if self._latch == 0:
                if not 0.0 < acc <= _A_MAX:
                    self._fault = int(FaultCode.BAD_ACCEL)
                elif not t_ok:
                    self._fault = int(FaultCode.BAD_SPEEDJ_TIME)
                elif not dec_ok:
                    self._fault = int(FaultCode.BAD_STOP_DECEL)
                if self._fault != 0:
                    self._latch = _LATCH_FAULT
        else:
            self._latch, self._fault = _LATCH_FAULT, int(FaultCode.UNKNOWN_COMMAND)
        if self._latch == 0 and cmd == Command.SPEEDJ:
            if not self.watchdog_armed:
                self.watchdog_armed = True
                arm.out_double[_O_WATCHDOG] = self.watchdog_hz
                arm.set_watchdog(reg.WATCHDOG_FIELD, self.watchdog_hz, "stop")
            state = ProgramState.SPEEDJ
            arm.speedj([float(inputs[f]) for f in _QD_FIELDS], acc)  # type: ignore[arg-type]
        elif self._latch == _LATCH_FAULT:
            state = ProgramState.FAULT
            arm.speedj(_ZERO6, reg.FAULT_DECEL_RAD_S2)
        elif self._latch == _LATCH_STOP:
            speed_norm = math.sqrt(sum(v * v for v in arm.qd_tuple))
            state = ProgramState.STOPPING if speed_norm >= reg.MOVING_THRESHOLD_RAD_S else ProgramState.STOPPED
            arm.speedj(_ZERO6, dec_safe)
        else:
            state = ProgramState.IDLE
            arm.speedj(_ZERO6, dec_safe)
        self._heartbeat = self._heartbeat + 1 if self._heartbeat + 1 < reg.SEQUENCE_MAX else 0
        out_int[_O_STATE] = int(state)
        out_int[_O_HEARTBEAT] = self._heartbeat
        out_int[_O_SEQ] = int(inputs[_SEQ])  # type: ignore[call-overload]
        out_int[_O_FAULT] = self._fault


class ForeignProgram:
    """Some other program playing on the controller (fault injection: "another program is running")."""

    def __init__(self, name: str = "other_program.urp") -> None:
        self.name = name
        self.stop_decel_rad_s2 = reg.FAULT_DECEL_RAD_S2

    def start(self, arm: SimArm) -> None:
        arm.stopj(self.stop_decel_rad_s2)

    def cycle(self, arm: SimArm) -> None:
        return


def program_name(text: str) -> str:
    """The name in the script's ``def name():`` / ``sec name():`` line ('' if none)."""
    first = text.lstrip("\n").split("\n", 1)[0]
    for keyword in ("def ", "sec "):
        if first.startswith(keyword):
            return first[len(keyword) :].split("(", 1)[0].strip()
    return ""


def recognise_program(text: str) -> CellctlProgram:
    """A program model for an uploaded script, or :class:`UnsupportedProgram` with the reason.

    Checks the script-port layout rules (rtde.md §12.1), then recognises cellctl's control program
    by its version marker and reads its watchdog frequency (``cellctl.driver.program``).
    """
    try:
        check_script_layout(text)
        info = parse_control_program(text)
    except ScriptError as exc:
        raise UnsupportedProgram(str(exc)) from None
    name = program_name(text) or "<unnamed>"
    if info is None:
        raise UnsupportedProgram(
            f"program {name!r} is not supported: this simulator runs only cellctl's control program "
            f"(first comment {reg.CONTROL_PROGRAM_MARKER!r})"
        )
    if text.startswith("sec"):
        raise UnsupportedProgram("cellctl's control program must be a 'def' program, not a secondary 'sec' program")
    return CellctlProgram(info.watchdog_hz, name=name)
