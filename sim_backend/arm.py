"""The kinematic UR10e controller core: motion, modes, safety reactions, I/O, watchdogs.

No sockets and no clock: whoever owns time calls :meth:`SimArm.step` once per controller
cycle (2 ms). Inputs written with :meth:`SimArm.write_inputs` take effect in the next step,
as the controller applies RTDE inputs in the cycle they arrive.

Motion model (rtde.md §12.2, project choice): the commanded joint velocity moves towards the
speedj target along a straight line in joint space, the leading joint changing by at most
``a·dt`` per cycle and the others scaled so that all arrive together; positions integrate the
velocity (trapezoid rule). Actual equals target (a kinematic arm). The safety system watches
joint speed (limit + 1.15°/s tolerance) and joint position (the stop must end inside the limit);
either violation is a protective stop that decelerates the arm and pauses the program.
"""

from __future__ import annotations

import collections
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import pinocchio as pin

from cellctl.kinematics import Limits, RobotModel
from sim_backend.modes import (
    POWERED_MODES,
    ROBOT_BIT_POWER_ON,
    ROBOT_BIT_PROGRAM_RUNNING,
    RobotMode,
    RuntimeState,
    SafetyMode,
    safety_status_bits,
)

N_JOINTS = 6
N_REGISTERS = 48
_ZERO6: tuple[float, ...] = (0.0,) * N_JOINTS
WATCHDOG_ACTIONS = ("ignore", "pause", "stop")


class ProgramRejected(RuntimeError):
    """The controller refused to start a program; the message says why and what to do."""


class Program(Protocol):
    """A robot-side program model: what a URScript program does to registers and motion."""

    name: str
    stop_decel_rad_s2: float  # deceleration of the stop when the program is stopped or paused

    def start(self, arm: SimArm) -> None:
        """Called once when the program starts playing."""
        ...

    def cycle(self, arm: SimArm) -> None:
        """Called once per controller cycle while the program plays."""
        ...


@dataclass(frozen=True)
class ArmOptions:
    """Simulated controller parameters (placeholders where UR publishes no figure)."""

    period_s: float = 0.002
    timestamp0_s: float = 42.0  # above 40 s: URCL's "robot booted" check (rtde.md §15.5)
    speedj_accel_max_rad_s2: float = 40.0  # leading-axis acceleration bound of speedj (ur_rtde's bound)
    protective_stop_decel_rad_s2: float = 10.0  # placeholder: UR publishes no UR10e figure
    emergency_stop_decel_rad_s2: float = 10.0  # placeholder (category 1 stop, then power off)
    qd_tolerance_rad_s: float = math.radians(1.15)  # safety joint-speed tolerance (ur10e.md §6)
    unlock_delay_s: float = 5.0  # protective stop cannot be unlocked earlier (rtde.md §13)
    power_on_delay_s: float = 0.2
    brake_release_delay_s: float = 0.3
    payload_kg: float = 1.0
    remote_control: bool = True
    initial_mode: str = "running"  # "power_off" | "idle" | "running"
    speed_slider_fraction: float = 1.0


@dataclass(frozen=True)
class ArmEvent:
    """Something the controller would log (time in controller seconds)."""

    t_s: float
    kind: str
    text: str


@dataclass
class Watchdog:
    variable: str
    period_s: float
    action: str
    armed_at_s: float


# Input fields the controller accepts from RTDE clients, with their defaults.
def _default_inputs() -> dict[str, object]:
    values: dict[str, object] = {
        "speed_slider_mask": 0,
        "speed_slider_fraction": 0.0,
        "standard_digital_output_mask": 0,
        "standard_digital_output": 0,
        "configurable_digital_output_mask": 0,
        "configurable_digital_output": 0,
        "tool_digital_output_mask": 0,
        "tool_digital_output": 0,
        "standard_analog_output_mask": 0,
        "standard_analog_output_type": 0,
        "standard_analog_output_0": 0.0,
        "standard_analog_output_1": 0.0,
        "input_bit_registers0_to_31": 0,
        "input_bit_registers32_to_63": 0,
        "external_force_torque": (0.0,) * 6,
    }
    for i in range(N_REGISTERS):
        values[f"input_int_register_{i}"] = 0
        values[f"input_double_register_{i}"] = 0.0
    for i in range(64, 128):
        values[f"input_bit_register_{i}"] = False
    return values


INPUT_NAMES: frozenset[str] = frozenset(_default_inputs())
_DIGITAL_OUTPUT_INPUTS = frozenset(n for n in INPUT_NAMES if n.endswith(("digital_output", "digital_output_mask")))
_ANALOG_OUTPUT_INPUTS = frozenset(n for n in INPUT_NAMES if n.startswith("standard_analog_output"))
_INT_INPUTS = tuple(f"input_int_register_{i}" for i in range(N_REGISTERS))
_DOUBLE_INPUTS = tuple(f"input_double_register_{i}" for i in range(N_REGISTERS))


class SimArm:
    """A kinematic UR10e with its controller's modes, safety reactions, registers and watchdogs."""

    def __init__(
        self,
        model: RobotModel,
        limits: Limits | None = None,
        options: ArmOptions | None = None,
        q0_rad: np.ndarray | None = None,
    ) -> None:
        self.model = model
        self.kin = model.workspace()
        self._pin_data = model.pin_model.createData()
        self.limits = limits or model.limits
        self.options = options or ArmOptions()
        self.period_s = self.options.period_s
        self._q_min = tuple(float(x) for x in self.limits.q_min_rad)
        self._q_max = tuple(float(x) for x in self.limits.q_max_rad)
        self._qd_max = tuple(float(x) + self.options.qd_tolerance_rad_s for x in self.limits.qd_max_rad_s)
        self._half_inv_stop_decel = 0.5 / self.options.protective_stop_decel_rad_s2
        # the tightest limits over all joints, for a quick "all inside" test
        self._qd_max_min, self._q_min_max, self._q_max_min = min(self._qd_max), max(self._q_min), min(self._q_max)
        q0 = np.zeros(N_JOINTS) if q0_rad is None else np.asarray(q0_rad, dtype=float).copy()
        if q0.shape != (N_JOINTS,) or not np.all(np.isfinite(q0)):
            raise ValueError(f"q0_rad must be 6 finite joint positions, got {q0_rad!r}")
        if np.any(q0 < self._q_min) or np.any(q0 > self._q_max):
            raise ValueError(f"q0_rad {q0.tolist()} is outside the joint position limits")
        # joint state as tuples of floats: the 6-vector math is faster in plain Python than numpy
        self._q: tuple[float, ...] = tuple(q0.tolist())
        self._qd: tuple[float, ...] = _ZERO6
        self._qdd: tuple[float, ...] = _ZERO6
        self.time_s = self.options.timestamp0_s
        self.cycle_count = 0
        self.last_step_s = 0.0  # wall time of the last step (reported as actual_execution_time)
        # motion goal: the joint velocity the arm ramps towards, at this leading-axis rate
        self._goal: tuple[float, ...] = _ZERO6
        self._accel = self.options.protective_stop_decel_rad_s2
        self._stop_decel = self.options.protective_stop_decel_rad_s2
        # modes
        initial = self.options.initial_mode
        if initial not in ("power_off", "idle", "running"):
            raise ValueError(f"initial_mode must be power_off, idle or running, got {initial!r}")
        self.robot_mode = {"power_off": RobotMode.POWER_OFF, "idle": RobotMode.IDLE, "running": RobotMode.RUNNING}[
            initial
        ]
        self.safety_mode = SafetyMode.NORMAL
        self.runtime_state = RuntimeState.STOPPED
        self.program: Program | None = None
        self.program_name = "<unnamed>"
        self.remote_control = self.options.remote_control
        self.emergency_stop_pressed = False
        self.safety_popup = False
        self.protective_stop_at_s: float | None = None
        self.watchdogs: list[Watchdog] = []
        self._pending: list[tuple[float, Callable[[], None]]] = []
        # I/O
        self.inputs: dict[str, object] = _default_inputs()
        self.input_updated_s: dict[str, float] = {}
        self.out_int = [0] * N_REGISTERS
        self.out_double = [0.0] * N_REGISTERS
        self.out_bits = 0  # output bit registers 0..127 as one integer
        self.digital_input_bits = 0
        self.digital_output_bits = 0
        self.analog_output = [0.0, 0.0]
        self.analog_output_types = 0
        self.speed_slider_fraction = self.options.speed_slider_fraction
        self.payload_kg = self.options.payload_kg
        self.events: collections.deque[ArmEvent] = collections.deque(maxlen=256)
        self._cache: dict[str, object] = {}

    # ------------------------------------------------------------------ status
    @property
    def powered(self) -> bool:
        return self.robot_mode in POWERED_MODES

    @property
    def robot_status_bits(self) -> int:
        bits = ROBOT_BIT_POWER_ON if self.powered else 0
        if self.runtime_state == RuntimeState.PLAYING:
            bits |= ROBOT_BIT_PROGRAM_RUNNING
        return bits

    @property
    def safety_status_bits(self) -> int:
        return safety_status_bits(self.safety_mode)

    @property
    def can_move(self) -> bool:
        """True when a playing program's speedj moves the arm."""
        return (
            self.robot_mode == RobotMode.RUNNING
            and self.safety_mode in (SafetyMode.NORMAL, SafetyMode.REDUCED)
            and self.runtime_state == RuntimeState.PLAYING
        )

    @property
    def q(self) -> np.ndarray:
        """Joint positions (rad), a copy."""
        return np.array(self._q)

    @property
    def qd(self) -> np.ndarray:
        """Joint velocities (rad/s), a copy."""
        return np.array(self._qd)

    @property
    def qdd(self) -> np.ndarray:
        """Joint accelerations of the last cycle (rad/s²), a copy."""
        return np.array(self._qdd)

    @property
    def q_tuple(self) -> tuple[float, ...]:
        return self._q

    @property
    def qd_tuple(self) -> tuple[float, ...]:
        return self._qd

    @property
    def qdd_tuple(self) -> tuple[float, ...]:
        return self._qdd

    @property
    def max_joint_speed_rad_s(self) -> float:
        return max(map(abs, self._qd))

    @property
    def at_rest(self) -> bool:
        return not any(self._qd)

    def log(self, kind: str, text: str) -> None:
        self.events.append(ArmEvent(self.time_s, kind, text))

    # ------------------------------------------------------------------ cycle
    def step(self, dt_s: float | None = None) -> None:
        """Advance the controller by ``dt_s`` (default one cycle), in cycles of at most 2 ms."""
        dt_s = self.period_s if dt_s is None else float(dt_s)
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be positive, got {dt_s}")
        n = max(1, math.ceil(dt_s / self.period_s - 1e-9))
        for _ in range(n):
            self._cycle(dt_s / n)

    def _cycle(self, dt: float) -> None:
        t_wall = time.perf_counter()
        self.time_s += dt
        self.cycle_count += 1
        self._cache.clear()
        self._run_pending()
        if self.runtime_state == RuntimeState.PLAYING:
            if self.watchdogs:
                self._check_watchdogs()
            if self.runtime_state == RuntimeState.PLAYING and self.program is not None:
                self.program.cycle(self)
        self._move(dt)
        if self.emergency_stop_pressed and self.robot_mode in POWERED_MODES and self.at_rest:
            self.robot_mode = RobotMode.POWER_OFF
            self.log("power", "powered off after the emergency stop")
        self.last_step_s = time.perf_counter() - t_wall

    def _run_pending(self) -> None:
        if not self._pending:
            return
        due = [p for p in self._pending if p[0] <= self.time_s + 1e-12]
        self._pending = [p for p in self._pending if p[0] > self.time_s + 1e-12]
        for _t, action in due:
            action()

    def _move(self, dt: float) -> None:
        if self.can_move:
            f = self.speed_slider_fraction
            goal, accel = (tuple(g * f for g in self._goal) if f != 1.0 else self._goal), self._accel
        else:
            goal, accel = _ZERO6, self._stop_decel
        q, qd = self._q, self._qd
        if goal == qd:  # cruising or at rest: no ramp (the common case, kept cheap)
            qd_new = qd
            if not any(qd):
                self._qdd = _ZERO6
                return
        else:
            qd_new = _ramp(qd, goal, accel * dt)
        h = 0.5 * dt
        q_new = tuple([x + (v + w) * h for x, v, w in zip(q, qd, qd_new, strict=True)])
        violation = self._violation(q_new, qd_new)
        if violation:
            self.protective_stop(violation)
            qd_new = _ramp(qd, _ZERO6, self._stop_decel * dt)
            q_new = tuple(x + (v + w) * h for x, v, w in zip(q, qd, qd_new, strict=True))
            # a late detection's stop may touch a limit: the arm is held there
            lo, hi = self._q_min, self._q_max
            if any(x < lo[j] or x > hi[j] for j, x in enumerate(q_new)):
                qd_new = tuple(0.0 if not lo[j] <= x <= hi[j] else qd_new[j] for j, x in enumerate(q_new))
                q_new = tuple(min(max(x, lo[j]), hi[j]) for j, x in enumerate(q_new))
        if qd_new is qd:
            self._qdd = _ZERO6
        else:
            inv_dt = 1.0 / dt
            self._qdd = tuple([(w - v) * inv_dt for v, w in zip(qd, qd_new, strict=True)])
        self._q, self._qd = q_new, qd_new

    def _violation(self, q_next: tuple[float, ...], qd_new: tuple[float, ...]) -> str:
        """The safety system's verdict on the next state: '' when within limits.

        Speed: above the limit plus tolerance. Position: the protective stop that would follow
        must end inside the limits (the safety system accounts for stopping travel, ur10e.md §6);
        so positions stay inside the limits whatever the program commands.
        """
        if self.safety_mode != SafetyMode.NORMAL and self.safety_mode != SafetyMode.REDUCED:
            return ""
        k = self._half_inv_stop_decel
        q_stop = [x + v * abs(v) * k for x, v in zip(q_next, qd_new, strict=True)]
        if (
            max(map(abs, qd_new)) <= self._qd_max_min
            and min(q_stop) >= self._q_min_max
            and max(q_stop) <= self._q_max_min
        ):
            return ""  # well inside every limit: the per-joint check below is not needed
        for j in range(N_JOINTS):
            speed = abs(qd_new[j])
            if speed > self._qd_max[j]:
                return f"joint {j} speed limit: {speed:.3f} rad/s exceeds {self.limits.qd_max_rad_s[j]:.3f} rad/s"
            if q_stop[j] < self._q_min[j] or q_stop[j] > self._q_max[j]:
                return f"joint {j} position limit: the arm would stop at {q_stop[j]:.3f} rad, beyond the limit"
        return ""

    # ------------------------------------------------------------------ motion commands (from a program)
    def speedj(self, qd_rad_s: np.ndarray, accel_rad_s2: float) -> None:
        """URScript ``speedj``: ramp to ``qd`` at leading-axis acceleration ``a`` and keep that speed."""
        goal = tuple(map(float, qd_rad_s))
        if len(goal) != N_JOINTS or not all(map(math.isfinite, goal)) or not math.isfinite(accel_rad_s2):
            self.stopj(self.options.protective_stop_decel_rad_s2)
            self.log("program", "speedj with a bad argument: stopping")
            return
        self._goal = goal
        self._accel = min(max(float(accel_rad_s2), 0.0), self.options.speedj_accel_max_rad_s2)

    def stopj(self, decel_rad_s2: float) -> None:
        """URScript ``stopj``: decelerate to rest at leading-axis deceleration ``a``."""
        self._goal = _ZERO6
        a = float(decel_rad_s2) if math.isfinite(decel_rad_s2) and decel_rad_s2 > 0 else self._stop_decel
        self._accel = min(a, self.options.speedj_accel_max_rad_s2)

    # ------------------------------------------------------------------ I/O
    def write_inputs(self, values: Mapping[str, object]) -> None:
        """Apply one RTDE input package's fields (time-stamped for the watchdogs)."""
        names = values.keys()
        unknown = names - INPUT_NAMES
        if unknown:
            raise KeyError(f"{sorted(unknown)} are not RTDE input fields")
        self.inputs.update(values)
        self.input_updated_s.update(dict.fromkeys(names, self.time_s))
        if not names.isdisjoint(_DIGITAL_OUTPUT_INPUTS):
            self._apply_digital_outputs()
        if not names.isdisjoint(_ANALOG_OUTPUT_INPUTS):
            self._apply_analog_outputs()
        if "speed_slider_mask" in names and self.inputs["speed_slider_mask"]:
            fraction = float(self.inputs["speed_slider_fraction"])  # type: ignore[arg-type]
            if math.isfinite(fraction):
                self.speed_slider_fraction = min(max(fraction, 0.0), 1.0)

    def _apply_digital_outputs(self) -> None:
        bits = self.digital_output_bits
        for prefix, shift, width in (("standard", 0, 8), ("configurable", 8, 8), ("tool", 16, 2)):
            mask = int(self.inputs[f"{prefix}_digital_output_mask"]) & ((1 << width) - 1)  # type: ignore[arg-type]
            value = int(self.inputs[f"{prefix}_digital_output"])  # type: ignore[arg-type]
            bits = (bits & ~(mask << shift)) | ((value & mask) << shift)
        self.digital_output_bits = bits

    def _apply_analog_outputs(self) -> None:
        mask = int(self.inputs["standard_analog_output_mask"])  # type: ignore[arg-type]
        types = int(self.inputs["standard_analog_output_type"])  # type: ignore[arg-type]
        for k in range(2):
            if mask & (1 << k):
                ratio = min(max(float(self.inputs[f"standard_analog_output_{k}"]), 0.0), 1.0)  # type: ignore[arg-type]
                voltage = bool(types & (1 << k))
                self.analog_output[k] = ratio * (10.0 if voltage else 0.020)  # V, or A (0..20 mA)
                self.analog_output_types = (self.analog_output_types & ~(1 << (k + 2))) | (int(voltage) << (k + 2))

    def input_int(self, register: int) -> int:
        return int(self.inputs[_INT_INPUTS[register]])  # type: ignore[arg-type]

    def input_double(self, register: int) -> float:
        return float(self.inputs[_DOUBLE_INPUTS[register]])  # type: ignore[arg-type]

    def write_output_int(self, register: int, value: int) -> None:
        self.out_int[register] = int(value)

    def write_output_double(self, register: int, value: float) -> None:
        self.out_double[register] = float(value)

    def write_output_bit(self, register: int, value: bool) -> None:
        self.out_bits = (self.out_bits | (1 << register)) if value else (self.out_bits & ~(1 << register))

    # ------------------------------------------------------------------ watchdogs
    def set_watchdog(self, variable: str, min_frequency_hz: float, action: str = "pause") -> None:
        """URScript ``rtde_set_watchdog``: act when ``variable`` gets no update for 1/f seconds."""
        if variable not in INPUT_NAMES:
            raise ValueError(f"rtde_set_watchdog: {variable!r} is not an RTDE input variable")
        if action not in WATCHDOG_ACTIONS:
            raise ValueError(f"rtde_set_watchdog: action must be one of {WATCHDOG_ACTIONS}, got {action!r}")
        if not (math.isfinite(min_frequency_hz) and min_frequency_hz > 0):
            raise ValueError(f"rtde_set_watchdog: min_frequency must be positive, got {min_frequency_hz}")
        self.watchdogs = [w for w in self.watchdogs if w.variable != variable]
        self.watchdogs.append(Watchdog(variable, 1.0 / min_frequency_hz, action, self.time_s))

    def _check_watchdogs(self) -> None:
        for dog in self.watchdogs:
            last = max(self.input_updated_s.get(dog.variable, -math.inf), dog.armed_at_s)
            if self.time_s - last > dog.period_s + 1e-9:
                text = (
                    f"RTDE watchdog on {dog.variable}: no update for {self.time_s - last:.3f} s "
                    f"(minimum frequency {1.0 / dog.period_s:g} Hz), action {dog.action}"
                )
                if dog.action == "stop":
                    self.stop_program(text)
                    return
                if dog.action == "pause":
                    self.pause_program(text)
                    return
                self.log("watchdog", text)
                dog.armed_at_s = self.time_s

    # ------------------------------------------------------------------ programs
    def start_program(self, program: Program) -> None:
        """Start a program (a new one replaces the running one). Raises ProgramRejected."""
        reason = self.start_refusal()
        if reason:
            self.log("program", f"program {program.name!r} refused: {reason}")
            raise ProgramRejected(reason)
        if self.program is not None and self.runtime_state != RuntimeState.STOPPED:
            self.stop_program(f"replaced by program {program.name!r}")
        self.program, self.program_name = program, program.name
        self.watchdogs = []
        self._goal, self._accel = _ZERO6, program.stop_decel_rad_s2
        self._stop_decel = program.stop_decel_rad_s2
        self.runtime_state = RuntimeState.PLAYING
        self.log("program", f"program {program.name!r} started")
        program.start(self)

    def start_refusal(self) -> str:
        """Why a program cannot start now ('' when it can)."""
        if not self.remote_control:
            return "the robot is in local control: enable Remote Control on the teach pendant (C210)"
        if self.emergency_stop_pressed or self.safety_mode in (
            SafetyMode.ROBOT_EMERGENCY_STOP,
            SafetyMode.SYSTEM_EMERGENCY_STOP,
        ):
            return "the robot is emergency stopped: release the emergency stop, then power on"
        if self.safety_mode == SafetyMode.PROTECTIVE_STOP:
            return "the robot is in a protective stop: inspect the cause, then unlock it on the Dashboard"
        if self.safety_mode not in (SafetyMode.NORMAL, SafetyMode.REDUCED):
            return f"the safety system is in {self.safety_mode.name}"
        if self.robot_mode != RobotMode.RUNNING:
            return f"the robot is {self.robot_mode.name}, not RUNNING: power on and release the brakes"
        return ""

    def stop_program(self, reason: str) -> None:
        """Stop the program: the arm decelerates with the program's stop; watchdogs are removed."""
        if self.runtime_state == RuntimeState.STOPPED:
            return
        self.runtime_state = RuntimeState.STOPPED
        self.watchdogs = []
        self._stop_with(self._program_stop_decel())
        self.log("program", f"program {self.program_name!r} stopped: {reason}")

    def pause_program(self, reason: str) -> None:
        """Pause the program (watchdog "pause", Dashboard ``pause``, protective stop)."""
        if self.runtime_state != RuntimeState.PLAYING:
            return
        self.runtime_state = RuntimeState.PAUSED
        self._stop_with(self._program_stop_decel())
        self.log("program", f"program {self.program_name!r} paused: {reason}")

    def _program_stop_decel(self) -> float:
        """The program's stop deceleration; a safety stop already under way is never made gentler."""
        decel = self.program.stop_decel_rad_s2 if self.program is not None else self._stop_decel
        if self.safety_mode not in (SafetyMode.NORMAL, SafetyMode.REDUCED):
            decel = max(decel, self._stop_decel)
        return decel

    def resume_program(self) -> str:
        """Dashboard ``play`` on a paused program; returns '' or why not."""
        if self.runtime_state != RuntimeState.PAUSED or self.program is None:
            return "no paused program to resume"
        reason = self.start_refusal()
        if reason:
            return reason
        self.runtime_state = RuntimeState.PLAYING
        self._stop_decel = self.program.stop_decel_rad_s2
        self.log("program", f"program {self.program_name!r} resumed")
        return ""

    def _stop_with(self, decel_rad_s2: float) -> None:
        self._goal = _ZERO6
        self._stop_decel = decel_rad_s2

    # ------------------------------------------------------------------ safety events and faults
    def protective_stop(self, reason: str) -> None:
        """A protective stop: decelerate, pause the program; unlock only after 5 s via the Dashboard."""
        if self.safety_mode == SafetyMode.PROTECTIVE_STOP:
            return
        if self.safety_mode in (SafetyMode.ROBOT_EMERGENCY_STOP, SafetyMode.SYSTEM_EMERGENCY_STOP):
            return
        self.safety_mode = SafetyMode.PROTECTIVE_STOP
        self.protective_stop_at_s = self.time_s
        self.safety_popup = True
        self._stop_decel = self.options.protective_stop_decel_rad_s2
        self.pause_program(f"protective stop: {reason}")
        self._stop_decel = self.options.protective_stop_decel_rad_s2
        self.log("safety", f"protective stop: {reason}")

    def emergency_stop(self, reason: str = "emergency stop button pressed") -> None:
        """Robot emergency stop: category 1 stop, program stopped, then power off."""
        self.emergency_stop_pressed = True
        self.safety_mode = SafetyMode.ROBOT_EMERGENCY_STOP
        self.safety_popup = True
        self.stop_program(f"emergency stop: {reason}")
        self._stop_decel = self.options.emergency_stop_decel_rad_s2
        self._pending = []
        self.log("safety", f"emergency stop: {reason}")

    def release_emergency_stop(self) -> None:
        """The emergency stop button is released: the robot stays powered off until powered on."""
        if not self.emergency_stop_pressed:
            return
        self.emergency_stop_pressed = False
        self.safety_mode = SafetyMode.NORMAL
        self.log("safety", "emergency stop released")

    def unlock_protective_stop(self) -> str:
        """Dashboard ``unlock protective stop``; returns '' or why it was refused."""
        if self.safety_mode != SafetyMode.PROTECTIVE_STOP:
            return "the robot is not in a protective stop"
        assert self.protective_stop_at_s is not None
        if self.time_s - self.protective_stop_at_s < self.options.unlock_delay_s - 1e-9:
            return "too early"
        if not self.at_rest:
            return "the arm is still moving"
        self.safety_mode = SafetyMode.NORMAL
        self.protective_stop_at_s = None
        self.log("safety", "protective stop unlocked")
        return ""

    def close_safety_popup(self) -> None:
        self.safety_popup = False

    # ------------------------------------------------------------------ power and brakes
    def power_on(self) -> str:
        """Dashboard ``power on``; returns '' or why it was refused."""
        if self.emergency_stop_pressed:
            return "the emergency stop is pressed"
        if self.robot_mode == RobotMode.POWER_OFF:
            self.robot_mode = RobotMode.POWER_ON
            self._after(self.options.power_on_delay_s, self._powered_idle)
        return ""

    def _powered_idle(self) -> None:
        if self.robot_mode == RobotMode.POWER_ON:
            self.robot_mode = RobotMode.IDLE
            self.log("power", "powered on, brakes engaged")

    def power_off(self) -> None:
        """Dashboard ``power off``: program stopped, motors off at once (category 0)."""
        self.stop_program("power off")
        self._qd = _ZERO6
        self._goal = _ZERO6
        self._pending = []
        self.robot_mode = RobotMode.POWER_OFF
        self.log("power", "powered off")

    def brake_release(self) -> str:
        """Dashboard ``brake release``; returns '' or why it was refused."""
        if self.robot_mode == RobotMode.RUNNING:
            return ""
        if self.robot_mode not in (RobotMode.IDLE, RobotMode.POWER_ON):
            return f"the robot is {self.robot_mode.name}: power on first"
        self._after(self.options.brake_release_delay_s + self.options.power_on_delay_s, self._brakes_released)
        return ""

    def _brakes_released(self) -> None:
        if self.robot_mode in (RobotMode.IDLE, RobotMode.POWER_ON) and not self.emergency_stop_pressed:
            self.robot_mode = RobotMode.RUNNING
            self.log("power", "brakes released")

    def _after(self, delay_s: float, action: Callable[[], None]) -> None:
        self._pending.append((self.time_s + delay_s, action))

    # ------------------------------------------------------------------ derived quantities (cached per cycle)
    def tcp_pose_vector(self) -> tuple[float, ...]:
        """(x, y, z, rx, ry, rz) of the TCP in the base frame (rotation vector)."""
        pose = self._cache.get("tcp")
        if pose is None:
            # the model's own TCP frame; one frame placement is cheaper than Kinematics.tcp_pose (all frames)
            pm, data = self.model.pin_model, self._pin_data
            pin.forwardKinematics(pm, data, np.array(self._q))
            placement = pin.updateFramePlacement(pm, data, self.model.tcp_frame_id)
            rv = pin.log3(placement.rotation)
            x, y, z = placement.translation
            pose = (float(x), float(y), float(z), float(rv[0]), float(rv[1]), float(rv[2]))
            self._cache["tcp"] = pose
        return pose  # type: ignore[return-value]

    def tcp_speed_vector(self) -> tuple[float, ...]:
        """(vx, vy, vz, wx, wy, wz) of the TCP in the base frame."""
        speed = self._cache.get("tcp_speed")
        if speed is None:
            speed = tuple((self.kin.frame_jacobian(np.array(self._q), "tcp") @ np.array(self._qd)).tolist())
            self._cache["tcp_speed"] = speed
        return speed  # type: ignore[return-value]

    def elbow_position(self) -> tuple[float, ...]:
        frames = self.kin.frames(np.array(self._q))
        return tuple(frames[2, :3, 3].tolist())

    def elbow_velocity(self) -> tuple[float, ...]:
        return tuple((self.kin.frame_jacobian(np.array(self._q), "dh2")[:3] @ np.array(self._qd)).tolist())

    def tcp_offset_vector(self) -> tuple[float, ...]:
        return _pose_vector(self.model.tool_offset.homogeneous)


def _ramp(qd: tuple[float, ...], goal: tuple[float, ...], max_step: float) -> tuple[float, ...]:
    """Move ``qd`` towards ``goal`` on a straight line; the leading joint changes by ``max_step``."""
    delta = tuple(g - v for g, v in zip(goal, qd, strict=True))
    lead = max(map(abs, delta))
    if lead <= max_step:
        return goal
    k = max_step / lead
    return tuple(v + d * k for v, d in zip(qd, delta, strict=True))


def _pose_vector(pose: np.ndarray) -> tuple[float, ...]:
    """4×4 homogeneous transform → (x, y, z, rx, ry, rz) with a rotation vector."""
    rv = pin.log3(np.ascontiguousarray(pose[:3, :3]))
    return (float(pose[0, 3]), float(pose[1, 3]), float(pose[2, 3]), float(rv[0]), float(rv[1]), float(rv[2]))
