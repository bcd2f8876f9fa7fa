"""The register map: one table in code, the same table in docs/driver.md, and the URScript program using exactly it."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from cellctl.driver import codec as C
from cellctl.driver import fields as F
from cellctl.driver import program as P
from cellctl.driver import registers as R
from cellctl.driver.registers import Command, FaultCode, ProgramState

DOC = Path(__file__).resolve().parents[2] / "docs" / "driver.md"


def test_every_register_is_an_rtde_field_in_the_client_range() -> None:
    for reg in R.REGISTERS:
        table = F.INPUT_FIELDS if reg.direction == "input" else F.OUTPUT_FIELDS
        assert reg.field in table, reg
        assert table[reg.field] == ("INT32" if reg.kind == "int" else "DOUBLE")
        assert 24 <= reg.index <= 47
        assert reg.field not in F.FIELDBUS_RANGE_INPUTS
    assert R.WATCHDOG_FIELD == "input_int_register_24"
    assert R.WATCHDOG_FIELD in R.COMMAND_RECIPE  # the watched register is in every command package
    C.Recipe.for_inputs(1, R.COMMAND_RECIPE)
    C.Recipe.for_outputs(1, R.STATUS_FIELDS)


def test_docs_table_matches_the_code_table() -> None:
    rows = re.findall(r"^\| `(\w+_register_\d+)` \| `(\w+)` \| ([^|]+) \|", DOC.read_text(), re.MULTILINE)
    assert [(f, k, u.strip()) for f, k, u in rows] == [(r.field, r.key, r.unit) for r in R.REGISTERS]


def test_program_uses_exactly_the_table() -> None:
    text = P.program_template()
    reads_int = {int(n) for n in re.findall(r"read_input_integer_register\((\d+)\)", text)}
    reads_float = {int(n) for n in re.findall(r"read_input_float_register\((\d+)\)", text)}
    writes_int = {int(n) for n in re.findall(r"write_output_integer_register\((\d+)", text)}
    writes_float = {int(n) for n in re.findall(r"write_output_float_register\((\d+)", text)}

    def indices(direction: str, kind: str) -> set[int]:
        return {r.index for r in R.REGISTERS if r.direction == direction and r.kind == kind}

    assert reads_int == indices("input", "int")
    assert reads_float == indices("input", "double")
    assert writes_int == indices("output", "int")
    assert writes_float == indices("output", "double")
    assert f'rtde_set_watchdog("{R.WATCHDOG_FIELD}", cellctl_watchdog_hz, "stop")' in text
    for command in Command:
        assert f"cmd == {int(command)}" in text


def test_rendered_program_is_recognised() -> None:
    text = P.render_control_program(62.5)
    assert text.splitlines()[1].strip() == R.CONTROL_PROGRAM_MARKER
    assert P.parse_control_program(text) == P.ControlProgramInfo(1, 62.5)
    P.check_script_layout(text)
    assert P.parse_control_program("def other():\n  textmsg(1)\nend\n") is None
    with pytest.raises(ValueError):
        P.render_control_program(0.5)
    with pytest.raises(P.ScriptError, match="version"):
        P.parse_control_program(text.replace("program v1", "program v9"))
    with pytest.raises(P.ScriptError, match="watchdog"):
        P.parse_control_program(text.replace(P.WATCHDOG_LINE_PREFIX, "x = "))


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("  def f():\n  x = 1\nend\n", "first line"),
        ("def f():\nx = 1\nend\n", "line 2 is not indented"),
        ("def f():\n  x = 1\n  end\n", "last line"),
        ("def f():\n  textmsg(\"é\")\nend\n", "ASCII"),
    ],
)
def test_layout_rules(text: str, match: str) -> None:
    with pytest.raises(P.ScriptError, match=match):
        P.check_script_layout(text)


def _inputs(command: Command | int, qd=(0.0,) * 6, accel=5.0, t=0.002, decel=4.0, seq=1, nonce=77) -> dict:
    values = {R.field("command"): int(command), R.field("sequence"): seq, R.field("handshake"): nonce,
              R.field("accel"): accel, R.field("speedj_time"): t, R.field("stop_decel"): decel}
    values.update(zip(R.QD_TARGET_FIELDS, qd, strict=True))
    return values


def test_program_model_speedj_arms_the_watchdog_once() -> None:
    model = P.ControlProgramModel(62.5)
    model.start(_inputs(Command.IDLE))
    out = model.outputs
    assert out[R.field("handshake_echo")] == 77 and out[R.field("state")] == ProgramState.IDLE
    assert out[R.field("program_version")] == 1 and out[R.field("watchdog_hz")] == 0.0
    idle = model.step(_inputs(Command.IDLE), 0.0)
    assert idle == P.Motion("speedj", (0.0,) * 6, 4.0, 0.002) and not model.watchdog_armed
    qd = (0.1, 0.2, 0.3, 0.0, 0.0, -0.1)
    motion = model.step(_inputs(Command.SPEEDJ, qd, seq=2), 0.0)
    assert motion == P.Motion("speedj", qd, 5.0, 0.002)
    assert model.watchdog_armed and out[R.field("watchdog_hz")] == 62.5
    assert out[R.field("state")] == ProgramState.SPEEDJ and out[R.field("sequence_echo")] == 2
    assert out[R.field("heartbeat")] == 2


def test_program_model_stop_is_latched_until_idle() -> None:
    model = P.ControlProgramModel(62.5)
    model.start(_inputs(Command.IDLE))
    model.step(_inputs(Command.SPEEDJ, (0.5,) * 6), 0.0)
    stop = model.step(_inputs(Command.STOP, decel=8.0), 0.9)
    assert stop == P.Motion("speedj", (0.0,) * 6, 8.0, 0.002)
    assert model.outputs[R.field("state")] == ProgramState.STOPPING
    assert model.step(_inputs(Command.SPEEDJ, (0.5,) * 6), 0.0).qd_rad_s == (0.0,) * 6  # latched
    assert model.outputs[R.field("state")] == ProgramState.STOPPED
    model.step(_inputs(Command.IDLE), 0.0)
    assert model.step(_inputs(Command.SPEEDJ, (0.5,) * 6), 0.0).qd_rad_s == (0.5,) * 6


@pytest.mark.parametrize(
    ("inputs", "code"),
    [
        (_inputs(Command.SPEEDJ, accel=0.0), FaultCode.BAD_ACCEL),
        (_inputs(Command.SPEEDJ, accel=41.0), FaultCode.BAD_ACCEL),
        (_inputs(Command.SPEEDJ, t=0.0), FaultCode.BAD_SPEEDJ_TIME),
        (_inputs(Command.SPEEDJ, decel=-1.0), FaultCode.BAD_STOP_DECEL),
        (_inputs(17), FaultCode.UNKNOWN_COMMAND),
    ],
)
def test_program_model_faults(inputs: dict, code: FaultCode) -> None:
    model = P.ControlProgramModel(62.5)
    model.start(_inputs(Command.IDLE))
    motion = model.step(inputs, 0.0)
    assert motion == P.Motion("speedj", (0.0,) * 6, R.FAULT_DECEL_RAD_S2, 0.002)
    assert model.outputs[R.field("state")] == ProgramState.FAULT and model.outputs[R.field("fault")] == code
    model.step(_inputs(Command.SPEEDJ, (0.5,) * 6), 0.0)
    assert model.outputs[R.field("state")] == ProgramState.FAULT  # latched
    model.step(_inputs(Command.IDLE), 0.0)
    assert model.outputs[R.field("fault")] == FaultCode.NONE


def test_program_model_exit() -> None:
    model = P.ControlProgramModel(62.5)
    model.start(_inputs(Command.IDLE))
    assert model.step(_inputs(Command.EXIT, decel=6.0), 0.0) == P.Motion("stopj", (0.0,) * 6, 6.0, 0.0)
    assert not model.running and model.outputs[R.field("state")] == ProgramState.NOT_RUNNING
