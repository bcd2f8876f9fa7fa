"""The in-process simulator behind the Backend contract: SimArm in virtual time, no sockets.

``read()`` advances the controller by one 2 ms cycle and returns at once (or, with
``realtime=True``, at the cycle's wall-clock deadline, for demos). Commands go through the
control program's input registers exactly as the driver writes them, so the program model,
its STOP latch and the RTDE watchdog behave as on the robot: a loop that reads but stops
writing has its arm stopped by the watchdog.
"""

from __future__ import annotations

import collections
import math
import time
from dataclasses import fields as dataclass_fields
from typing import Any

import numpy as np

from cellctl.backend import BackendError, RobotState
from cellctl.driver import registers as reg
from cellctl.driver.registers import Command, ProgramState
from cellctl.kinematics import build_ur10e
from cellctl.kinematics.capsules import ToolCapsule
from sim_backend.arm import ArmOptions, ProgramRejected, SimArm
from sim_backend.faults import ARM_FAULTS, FaultError, inject_arm_fault
from sim_backend.modes import SAFETY_BIT_ESTOP, SAFETY_BIT_PROTECTIVE_STOP, RuntimeState
from sim_backend.program import CellctlProgram

N_JOINTS = 6
_F = {r.key: r.field for r in reg.REGISTERS}


class InProcessBackend:
    """A simulated UR10e running cellctl's control program, stepped by ``read()``."""

    name = "sim"

    def __init__(
        self,
        arm: SimArm,
        *,
        watchdog_hz: float = 62.5,
        speedj_time_s: float = 0.002,
        stop_decel_rad_s2: float = 4.0,
        realtime: bool = False,
        handshake: int = 1,
        with_tcp_pose: bool = True,
    ) -> None:
        self.arm = arm
        self.period_s = arm.period_s
        self.watchdog_hz = float(watchdog_hz)
        self.realtime = realtime
        self.speedj_time_s = float(speedj_time_s)
        self.stop_decel_rad_s2 = float(stop_decel_rad_s2)
        self.closed = False
        self._sequence = 0
        self._stop_latched = False
        self._link_down_until_s: float | None = None
        self._delay_cycles = 0
        self._states: collections.deque[RobotState] = collections.deque()
        self._next_wall_s: float | None = None
        self.overruns = 0  # realtime: cycles whose deadline had already passed
        self.with_tcp_pose = with_tcp_pose
        # the command package, in the driver's recipe (reg.COMMAND_RECIPE), reused every cycle
        self._package: dict[str, object] = {name: 0 for name in reg.COMMAND_RECIPE}
        self._package[_F["speedj_time"]] = self.speedj_time_s
        self._package[_F["stop_decel"]] = self.stop_decel_rad_s2
        self._package[_F["handshake"]] = int(handshake)
        arm.write_inputs({_F["handshake"]: int(handshake), _F["stop_decel"]: self.stop_decel_rad_s2})
        arm.start_program(CellctlProgram(watchdog_hz))

    @classmethod
    def from_config(
        cls, config: Any, q0_rad: np.ndarray | None = None, realtime: bool = False, **options: Any
    ) -> InProcessBackend:
        """Build from a ``CellConfig``. ``options``: any :class:`ArmOptions` field (``initial_mode``,
        ``protective_stop_decel_rad_s2``, ...), ``watchdog_hz``, ``handshake``, ``limits`` (a
        kinematics ``Limits``: the robot's safety limits, default the published ones), ``tcp_pose``
        (False leaves ``RobotState.tcp_pose`` None and saves the forward kinematics)."""
        robot = config.robot
        model = build_ur10e(
            tool_offset_xyz_m=tuple(robot.tool_offset_xyz_m),
            tool_offset_rpy_rad=tuple(robot.tool_offset_rpy_rad),
            tool_capsule=ToolCapsule(config.capsules.tool_length_m, config.capsules.tool_radius_m),
        )
        arm_fields = {f.name for f in dataclass_fields(ArmOptions)}
        arm_kwargs = {k: options.pop(k) for k in list(options) if k in arm_fields}
        arm_kwargs.setdefault("period_s", config.ssm.t_ctrl_s)
        arm_kwargs.setdefault("payload_kg", robot.payload_kg)
        limits = options.pop("limits", None)
        arm = SimArm(model, limits, ArmOptions(**arm_kwargs), q0_rad=q0_rad)
        watchdog_hz = options.pop("watchdog_hz", robot.watchdog_min_frequency_hz)
        handshake = options.pop("handshake", 1)
        with_tcp_pose = options.pop("tcp_pose", True)
        if options:
            raise TypeError(f"unknown InProcessBackend option(s): {', '.join(sorted(options))}")
        return cls(
            arm,
            watchdog_hz=watchdog_hz,
            speedj_time_s=robot.speedj_time_s,
            stop_decel_rad_s2=robot.stop_decel_rad_s2,
            realtime=realtime,
            handshake=handshake,
            with_tcp_pose=with_tcp_pose,
        )

    # ------------------------------------------------------------------ Backend contract
    def read(self) -> RobotState:
        """Advance one controller cycle and return its state (a delayed one under ``delay_packets``)."""
        if self.closed:
            raise BackendError("in-process simulator is closed")
        if self.realtime:
            self._pace()
        self.arm.step()
        if self._link_down_until_s is not None:
            if self.arm.time_s < self._link_down_until_s:
                raise BackendError(
                    f"simulated link drop: no state from the robot (t_robot = {self.arm.time_s:.3f} s); "
                    "the arm keeps running on its own and its watchdog stops it"
                )
            self._link_down_until_s = None
        state = self._state()
        if self._delay_cycles <= 0:
            self._states.clear()
            return state
        self._states.append(state)
        while len(self._states) > self._delay_cycles + 1:
            self._states.popleft()
        return self._states[0]

    def send_speedj(self, qd_rad_s: np.ndarray, accel_rad_s2: float) -> None:
        """Write the command registers: SPEEDJ with target ``qd`` and leading-axis acceleration ``a``.

        After :meth:`stop` the program's STOP latch ignores SPEEDJ; the first call after a stop
        sends IDLE (which clears the latch and keeps the arm decelerating), later calls SPEEDJ.
        """
        self._check_link()
        qd = np.asarray(qd_rad_s, dtype=float).reshape(-1).tolist()
        accel = float(accel_rad_s2)
        if len(qd) != N_JOINTS or not all(map(math.isfinite, qd)) or not 0.0 < accel <= reg.ACCEL_MAX_RAD_S2:
            self.stop()
            raise ValueError(
                f"send_speedj needs {N_JOINTS} finite joint velocities and 0 < accel <= {reg.ACCEL_MAX_RAD_S2} "
                f"rad/s²; got qd={qd_rad_s!r}, accel={accel_rad_s2!r}: the arm was stopped"
            )
        command = Command.SPEEDJ
        if self._stop_latched:
            command, self._stop_latched = Command.IDLE, False
            qd = [0.0] * N_JOINTS
        self._write(command, qd, accel)

    def stop(self) -> None:
        """Command STOP (decelerate at the configured stop deceleration, latched). Never raises."""
        try:
            if self.closed or self._link_down_until_s is not None:
                return
            self._stop_latched = True
            self._write(Command.STOP, [0.0] * N_JOINTS, self.stop_decel_rad_s2)
        except Exception as exc:  # noqa: BLE001 - stop() must never raise
            self.arm.log("backend", f"stop failed: {exc!r}")

    def close(self) -> None:
        """Stop and let the arm come to rest (the program keeps holding it). Never raises."""
        if self.closed:
            return
        self.stop()
        self.closed = True

    # ------------------------------------------------------------------ faults
    def inject(self, fault: str, /, **params: Any) -> None:
        """Inject a fault: any of :data:`sim_backend.faults.ARM_FAULTS`, or ``link_drop``
        (``duration_s``, default 0.1 s) or ``delay_packets`` (``delay_s``; 0 clears it)."""
        if fault in ARM_FAULTS:
            inject_arm_fault(self.arm, fault, **params)
        elif fault == "link_drop":
            duration_s = float(params.get("duration_s", 0.1))
            self._link_down_until_s = self.arm.time_s + duration_s
        elif fault == "delay_packets":
            delay_s = float(params.get("delay_s", 0.0))
            self._delay_cycles = max(0, round(delay_s / self.period_s))
        else:
            raise FaultError(f"fault {fault!r} is not available in process (arm faults, link_drop, delay_packets)")

    def unlock_protective_stop(self) -> None:
        """Operator action (never automatic): unlock (≥ 5 s after the stop), close the popup, restart
        the program — what URBackend does through the Dashboard. BackendError if refused."""
        reason = self.arm.unlock_protective_stop()
        if reason:
            raise BackendError(f"unlock protective stop refused: {reason}")
        self.arm.close_safety_popup()
        self.restart_program()

    def restart_program(self) -> None:
        """Stop the control program if it still runs (a paused one is stopped, not resumed) and start
        it again; the command starts as IDLE. BackendError if the controller refuses."""
        program = self.arm.program
        hz = program.watchdog_hz if isinstance(program, CellctlProgram) else self.watchdog_hz
        self.arm.stop_program("restarted by the backend")
        self._stop_latched = False
        self._write(Command.IDLE, [0.0] * N_JOINTS, 1.0)
        try:
            self.arm.start_program(CellctlProgram(hz))
        except ProgramRejected as exc:
            raise BackendError(f"restart of the control program failed: {exc}") from None

    # ------------------------------------------------------------------ internals
    def _write(self, command: Command, qd: list[float], accel: float) -> None:
        self._sequence = self._sequence + 1 if self._sequence < reg.SEQUENCE_MAX else 1
        values = self._package
        values[_F["command"]] = int(command)
        values[_F["sequence"]] = self._sequence
        values[_F["accel"]] = accel
        for name, v in zip(reg.QD_TARGET_FIELDS, qd, strict=True):
            values[name] = v
        self.arm.write_inputs(values)

    def _check_link(self) -> None:
        if self.closed:
            raise BackendError("in-process simulator is closed")
        if self._link_down_until_s is not None:
            raise BackendError("simulated link drop: cannot send to the robot")

    def _state(self) -> RobotState:
        arm = self.arm
        program = arm.program
        running = (
            arm.runtime_state == RuntimeState.PLAYING
            and isinstance(program, CellctlProgram)
            and arm.out_int[reg.BY_KEY["state"].index] != ProgramState.NOT_RUNNING
        )
        bits = arm.safety_status_bits
        return RobotState(
            t_robot_s=arm.time_s,
            q_rad=arm.q,
            qd_rad_s=arm.qd,
            tcp_pose=np.array(arm.tcp_pose_vector()) if self.with_tcp_pose else None,
            robot_mode=int(arm.robot_mode),
            safety_status=int(arm.safety_mode),
            program_running=running,
            protective_stop=bool(bits & SAFETY_BIT_PROTECTIVE_STOP),
            emergency_stop=bool(bits & SAFETY_BIT_ESTOP),
            speed_scaling=arm.speed_slider_fraction,  # speed_scaling (1.0) × target_speed_fraction
        )

    def _pace(self) -> None:
        now = time.perf_counter()
        if self._next_wall_s is None:
            self._next_wall_s = now
        self._next_wall_s += self.period_s
        wait = self._next_wall_s - now
        if wait > 0:
            time.sleep(wait)
        elif wait < -self.period_s:
            self.overruns += 1
            if wait < -0.1:  # far behind (suspended, debugger): restart the schedule
                self._next_wall_s = now
