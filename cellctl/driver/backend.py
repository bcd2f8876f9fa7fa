"""URBackend: the Backend contract over RTDE, the control program and the Dashboard (a UR10e or `cellctl sim`).

``connect()`` (called by ``from_config``): Dashboard checks → RTDE handshake → first state →
readiness checks → upload the control program → handshake (runtime state PLAYING, our nonce
echoed, heartbeat advancing). ``read()`` blocks on the robot's next state package;
``send_speedj`` writes the command recipe with an incrementing sequence number; ``stop()``
commands a latched STOP and never raises. A lost link stops what it can (STOP over RTDE,
Dashboard ``stop``), raises :class:`~cellctl.backend.BackendError` and stays down until
``reconnect()``; motion never resumes by itself.
"""

from __future__ import annotations

import contextlib
import logging
import math
import secrets
import time
from dataclasses import dataclass

import numpy as np

from cellctl.backend import BackendError, RobotState
from cellctl.driver import fields as F
from cellctl.driver import registers as R
from cellctl.driver.client import RtdeClient, RtdeError
from cellctl.driver.dashboard import DashboardClient, DashboardError
from cellctl.driver.program import render_control_program
from cellctl.driver.registers import Command, ProgramState
from cellctl.driver.script_client import ScriptConnection, ScriptUploadError, upload_script

log = logging.getLogger(__name__)

RUNTIME_PLAYING = 2
RUNTIME_NAMES = {0: "STOPPING", 1: "STOPPED", 2: "PLAYING", 3: "PAUSING", 4: "PAUSED", 5: "RESUMING"}
ROBOT_MODE_NAMES = {
    -1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF",
    4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING", 8: "UPDATING_FIRMWARE",
}  # fmt: skip
SAFETY_NAMES = {
    1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
    6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT",
    10: "VALIDATE_JOINT_ID", 11: "UNDEFINED_SAFETY_MODE", 12: "AUTOMATIC_MODE_SAFEGUARD_STOP",
    13: "SYSTEM_THREE_POSITION_ENABLING_STOP", 14: "TP_THREE_POSITION_ENABLING_STOP",
    15: "IMMI_EMERGENCY_STOP", 16: "IMMI_SAFEGUARD_STOP", 20: "PROFISAFE_EMERGENCY_STOP",
}  # fmt: skip
EMERGENCY_STOPS = frozenset({6, 7, 15, 20})
PROTECTIVE_STOP = 3
SAFETY_BIT_PROTECTIVE, SAFETY_BIT_EMERGENCY = 1 << 2, 1 << 7
HEARTBEAT_STALE_S = 0.05  # program counts as dead when its heartbeat has not moved for this long (robot time)
ROBOT_RUNNING = 7

#: output recipe of the backend (``safety_status`` is added when the controller has it, 5.4+ / 3.10+)
STATE_FIELDS: tuple[str, ...] = (
    "timestamp", "actual_q", "actual_qd", "actual_TCP_pose", "robot_mode", "safety_mode", "runtime_state",
    "robot_status_bits", "safety_status_bits", "speed_scaling", "target_speed_fraction",
)  # fmt: skip


@dataclass(frozen=True)
class ProgramStatus:
    """The control program's output registers as last read (registers.py)."""

    state: ProgramState | int
    heartbeat: int
    handshake_echo: int
    sequence_echo: int
    program_version: int
    fault: int
    watchdog_hz: float
    runtime_state: int


class URBackend:
    """A UR e-Series arm (or `cellctl sim`) through cellctl's own RTDE client and control program."""

    name = "ur"

    def __init__(
        self,
        host: str = "127.0.0.1",
        *,
        rtde_port: int = 30004,
        dashboard_port: int | None = 29999,
        script_port: int = 30002,
        watchdog_hz: float = 62.5,
        connect_timeout_s: float = 5.0,
        program_start_timeout_s: float = 5.0,
        read_timeout_s: float = 0.25,
        speedj_time_s: float = 0.002,
        stop_decel_rad_s2: float = 4.0,
        power_on: bool = False,
        stop_running_program: bool = False,
        require_remote_control: bool = True,
        connect: bool = True,
    ) -> None:
        self.host, self.rtde_port, self.dashboard_port, self.script_port = host, rtde_port, dashboard_port, script_port
        self.watchdog_hz = watchdog_hz
        self.connect_timeout_s, self.program_start_timeout_s = connect_timeout_s, program_start_timeout_s
        self.read_timeout_s = read_timeout_s
        self.speedj_time_s, self.stop_decel_rad_s2 = speedj_time_s, stop_decel_rad_s2
        self.power_on, self.stop_running_program = power_on, stop_running_program
        self.require_remote_control = require_remote_control
        self.program_text = render_control_program(watchdog_hz)
        self.period_s = 0.002
        self.controller_version = None
        self.polyscope_version: str | None = None
        self.program_status: ProgramStatus | None = None
        self.last_state: RobotState | None = None
        self._rtde: RtdeClient | None = None
        self._dash: DashboardClient | None = None
        self._command_recipe = None
        self._index: dict[str, int] = {}
        self._nonce = 0
        self._sequence = 0
        self._stop_latched = False
        self._down: str | None = "not connected yet"
        self._heartbeat = (None, 0.0)  # (last value, robot time it last changed)
        if connect:
            self.connect()

    @classmethod
    def from_config(cls, config, host: str | None = None, **options) -> URBackend:
        """Connect to ``host`` (default ``config.robot.host``) with the robot section's ports and timeouts."""
        robot = config.robot
        kwargs = dict(
            rtde_port=robot.rtde_port,
            dashboard_port=robot.dashboard_port,
            script_port=robot.script_port,
            watchdog_hz=robot.watchdog_min_frequency_hz,
            connect_timeout_s=robot.connect_timeout_s,
            program_start_timeout_s=robot.program_start_timeout_s,
            speedj_time_s=robot.speedj_time_s,
            stop_decel_rad_s2=robot.stop_decel_rad_s2,
        )
        kwargs.update(options)
        return cls(host or robot.host, **kwargs)

    # ================================================================== connect
    def connect(self) -> None:
        """Set up everything; BackendError names the failed step and what to do."""
        self._teardown()
        try:
            self._connect_dashboard()
            self._connect_rtde()
            values = self._receive_values("first state")
            self._check_ready(values)
            self._stop_other_program()
            self._start_program()
        except BackendError:
            self._teardown()
            raise
        except (RtdeError, DashboardError, ScriptUploadError) as exc:
            self._teardown()
            raise BackendError(str(exc)) from None
        self._down = None
        log.info("UR backend ready: %s, program v%d, watchdog %.1f Hz", self.host, R.CONTROL_PROGRAM_VERSION,
                 self.watchdog_hz)  # fmt: skip

    def reconnect(self) -> None:
        """Tear down and connect again (re-upload, new handshake). The command starts as IDLE."""
        self.connect()

    def _connect_dashboard(self) -> None:
        if self.dashboard_port is None:
            return
        dash = DashboardClient(self.host, self.dashboard_port, timeout_s=self.connect_timeout_s)
        try:
            dash.connect()
        except DashboardError as exc:
            if self.require_remote_control:
                raise BackendError(
                    f"{exc}. The Dashboard is needed to check Remote Control; pass dashboard_port=None and "
                    "require_remote_control=False to run without it"
                ) from None
            log.warning("no Dashboard (%s); continuing without Remote Control check", exc)
            return
        self._dash = dash
        with contextlib.suppress(DashboardError):
            self.polyscope_version = dash.polyscope_version()
        if self.require_remote_control and not dash.is_in_remote_control():
            raise BackendError(
                "robot is in Local control: enable Remote Control on the teach pendant (Settings → System → "
                "Remote Control, then switch Local → Remote in the upper-right corner); programs cannot be "
                "started from the PC in Local mode"
            )

    def _connect_rtde(self) -> None:
        client = RtdeClient(self.host, self.rtde_port, timeout_s=self.connect_timeout_s)
        self._rtde = client
        client.connect()
        protocol = client.negotiate_protocol(2)
        version = client.get_controller_version()
        self.controller_version = version
        if version.major >= 10:
            log.warning("PolyScope X %s: the control program targets PolyScope 5; no Dashboard before 10.11", version)
        names = list(STATE_FIELDS)
        if F.available("safety_status", version.as_tuple()):
            names.append("safety_status")
        names.extend(R.STATUS_FIELDS)
        recipe = client.setup_outputs(names)  # the controller's maximum rate
        self._index = {n: i for i, n in enumerate(recipe.names)}
        self.period_s = 1.0 / client.max_frequency_hz()
        self._command_recipe = client.setup_inputs(R.COMMAND_RECIPE)
        client.start()
        log.info("RTDE protocol v%d, controller %s, %d outputs at %.0f Hz", protocol, version, len(names),
                 client.max_frequency_hz())  # fmt: skip

    def _check_ready(self, values: tuple) -> None:
        mode = values[self._index["robot_mode"]]
        safety = self._safety(values)
        if safety in EMERGENCY_STOPS or values[self._index["safety_status_bits"]] & SAFETY_BIT_EMERGENCY:
            raise BackendError(
                f"emergency stop is active ({SAFETY_NAMES.get(safety, safety)}): release the e-stop, close the safety "
                "popup, power on and release the brakes, then reconnect"
            )
        if safety == PROTECTIVE_STOP or values[self._index["safety_status_bits"]] & SAFETY_BIT_PROTECTIVE:
            raise BackendError(
                "protective stop is active: inspect its cause, then unlock it (pendant, or Dashboard 'unlock "
                "protective stop' at least 5 s after the stop) and reconnect"
            )
        if safety != 1 and safety != 2:
            raise BackendError(f"safety status is {SAFETY_NAMES.get(safety, safety)}, not NORMAL: resolve it first")
        if mode != ROBOT_RUNNING:
            if not self.power_on or self._dash is None:
                raise BackendError(
                    f"robot is not ready: robot mode {ROBOT_MODE_NAMES.get(mode, mode)}; power on and release the "
                    "brakes (pendant, or Dashboard 'power on' and 'brake release'; URBackend(power_on=True) does it)"
                )
            self._power_up()

    def _power_up(self) -> None:
        assert self._dash is not None
        timeout = max(4 * self.program_start_timeout_s, 20.0)
        self._dash.power_on()
        self._dash.wait_for_robot_mode(("IDLE", "RUNNING"), timeout)
        self._dash.brake_release()
        self._dash.wait_for_robot_mode(("RUNNING",), timeout)
        self._wait_until(lambda v: v[self._index["robot_mode"]] == ROBOT_RUNNING, timeout, "power on")

    def _stop_other_program(self) -> None:
        """A program already PLAYING: ours from an earlier session is told to EXIT; another is refused."""
        values = self._receive_values("program check")
        if values[self._index["runtime_state"]] not in (RUNTIME_PLAYING, 3, 4, 5):
            return
        looks_like_ours = self._status(values).program_version == R.CONTROL_PROGRAM_VERSION
        self._nonce = 0
        self._write(Command.EXIT)
        try:
            self._wait_until(lambda v: v[self._index["runtime_state"]] in (0, 1), 0.5, "program check")
            return
        except BackendError:
            pass
        if (self.stop_running_program or looks_like_ours) and self._dash is not None:
            self._dash.stop()
            self._wait_until(lambda v: v[self._index["runtime_state"]] in (0, 1), self.connect_timeout_s,
                             "stopping the running program")  # fmt: skip
            return
        state = ""
        if self._dash is not None:
            with contextlib.suppress(DashboardError):
                state = " (" + " ".join(self._dash.program_state()) + ")"
        raise BackendError(
            f"another program is running on the controller{state}: stop it on the pendant or with Dashboard 'stop', "
            "or pass stop_running_program=True, then reconnect"
        )

    def _start_program(self) -> None:
        self._nonce = secrets.randbelow(R.SEQUENCE_MAX - 1) + 1
        self._stop_latched = False
        self._write(Command.IDLE)
        script: ScriptConnection | None = None
        try:
            script = upload_script(self.host, self.script_port, self.program_text, timeout_s=self.connect_timeout_s)
            self._await_handshake(script)
        finally:
            if script is not None:
                script.close()

    def _await_handshake(self, script: ScriptConnection) -> None:
        deadline = time.monotonic() + self.program_start_timeout_s
        beats: set[int] = set()
        values = None
        while time.monotonic() < deadline:
            values = self._receive_values("program start")
            self._write(Command.IDLE)  # keep our inputs fresh while the program starts
            script.drain()
            status = self._status(values)
            if status.runtime_state == RUNTIME_PLAYING and status.handshake_echo == self._nonce:
                beats.add(status.heartbeat)
                if len(beats) >= 2:
                    if status.program_version != R.CONTROL_PROGRAM_VERSION:
                        raise BackendError(
                            f"control program reports version {status.program_version}, expected "
                            f"{R.CONTROL_PROGRAM_VERSION}: registers 24..47 are written by something else"
                        )
                    return
        raise BackendError(self._why_not_started(values, script))

    def _why_not_started(self, values: tuple | None, script: ScriptConnection) -> str:
        head = f"the control program did not start within {self.program_start_timeout_s} s"
        reply = script.text_reply()
        suffix = f" (script port {self.script_port} answered {reply!r})" if reply else ""
        if values is None:
            return head + suffix
        status = self._status(values)
        safety = self._safety(values)
        mode = values[self._index["robot_mode"]]
        if safety == PROTECTIVE_STOP:
            return f"{head}: the robot is in a protective stop; inspect, unlock, reconnect{suffix}"
        if safety in EMERGENCY_STOPS:
            return f"{head}: emergency stop ({SAFETY_NAMES.get(safety)}){suffix}"
        if mode != ROBOT_RUNNING:
            return f"{head}: robot mode is {ROBOT_MODE_NAMES.get(mode, mode)}, not RUNNING{suffix}"
        if self._dash is not None:
            with contextlib.suppress(DashboardError):
                if not self._dash.is_in_remote_control():
                    return f"{head}: the robot is in Local control; enable Remote Control on the pendant{suffix}"
        runtime = RUNTIME_NAMES.get(status.runtime_state, status.runtime_state)
        if status.runtime_state == RUNTIME_PLAYING:
            return (
                f"{head}: a program is PLAYING but it is not cellctl's control program (no handshake echo in "
                f"{R.field('handshake_echo')}); another program is running — stop it and reconnect{suffix}"
            )
        return (
            f"{head}: runtime state stayed {runtime} after the upload to port {self.script_port}; the controller "
            f"refused or discarded the script (Remote Control? Secondary client interface enabled?){suffix}"
        )

    # ================================================================== the Backend contract
    def read(self) -> RobotState:
        values, skipped = self._receive(self.read_timeout_s)
        state = self._robot_state(values, skipped)
        self.last_state = state
        return state

    def send_speedj(self, qd_rad_s: np.ndarray, accel_rad_s2: float) -> None:
        if self._down is not None:
            raise BackendError(f"robot link is down ({self._down}); call reconnect()")
        qd = np.asarray(qd_rad_s, dtype=float).reshape(-1)
        if qd.shape != (6,) or not np.all(np.isfinite(qd)) or not (0.0 < accel_rad_s2 <= R.ACCEL_MAX_RAD_S2):
            self.stop()
            raise ValueError(
                f"send_speedj needs 6 finite joint velocities and 0 < accel <= {R.ACCEL_MAX_RAD_S2} rad/s²; got "
                f"qd={qd.tolist()}, accel={accel_rad_s2}: the arm was stopped"
            )
        if self._stop_latched:  # the program ignores SPEEDJ until it sees IDLE once
            self._stop_latched = False
            self._write(Command.IDLE)
            return
        self._write(Command.SPEEDJ, qd.tolist(), float(accel_rad_s2))

    def stop(self) -> None:
        """Latched STOP at ``stop_decel_rad_s2``; the next ``send_speedj`` first releases the latch. Never raises.

        Like ``send_speedj`` it feeds the robot-side watchdog: a caller that stops writing altogether
        (neither ``stop`` nor ``send_speedj`` each cycle) has the program ended by the watchdog.
        """
        try:
            if self._rtde is not None and self._rtde.connected and self._command_recipe is not None:
                self._write(Command.STOP)
                self._stop_latched = True
        except Exception as exc:  # noqa: BLE001 - stop() must never raise
            log.warning("stop over RTDE failed: %s", exc)
            self._dashboard_stop()

    def close(self) -> None:
        """Stop, end the program (EXIT), release the sockets. Never raises."""
        try:
            if self._rtde is not None and self._rtde.connected and self._command_recipe is not None:
                self._write(Command.STOP)
                self._write(Command.EXIT)
        except Exception as exc:  # noqa: BLE001
            log.warning("close: could not end the control program over RTDE: %s", exc)
        self._teardown()
        self._down = "closed"

    # ================================================================== operator recovery
    def unlock_protective_stop(self) -> None:
        """Operator action (never automatic): Dashboard unlock + close the popup, then restart the program."""
        dash = self._require_dashboard()
        try:
            dash.unlock_protective_stop()
            with contextlib.suppress(DashboardError):
                dash.close_safety_popup()
        except DashboardError as exc:
            raise BackendError(str(exc)) from None
        self.restart_program()

    def restart_program(self) -> None:
        """Stop the control program (if it still runs) and upload it again with a new handshake."""
        if self._down is not None:
            raise BackendError(f"robot link is down ({self._down}); call reconnect()")
        try:
            self._wait_until(lambda v: v[self._index["robot_mode"]] == ROBOT_RUNNING
                             and self._safety(v) in (1, 2), self.connect_timeout_s, "restart")  # fmt: skip
            values = self._receive_values("restart")
            if values[self._index["runtime_state"]] != 1 and self._dash is not None:
                self._dash.stop()  # a paused program (after a protective stop) is stopped, not resumed
                self._wait_until(lambda v: v[self._index["runtime_state"]] in (0, 1), self.connect_timeout_s,
                                 "restart")  # fmt: skip
            self._start_program()
        except (RtdeError, DashboardError, ScriptUploadError) as exc:
            raise BackendError(f"restart of the control program failed: {exc}") from None

    def _require_dashboard(self) -> DashboardClient:
        if self._dash is None:
            raise BackendError("no Dashboard connection (dashboard_port=None or unreachable)")
        return self._dash

    # ================================================================== internals
    def _write(self, command: Command, qd: list[float] | None = None, accel: float = 1.0) -> None:
        assert self._rtde is not None and self._command_recipe is not None
        self._sequence = self._sequence + 1 if self._sequence < R.SEQUENCE_MAX else 1
        values = [int(command), self._sequence, self._nonce, *(qd or (0.0,) * 6), accel, self.speedj_time_s,
                  self.stop_decel_rad_s2]  # fmt: skip
        try:
            self._rtde.send(self._command_recipe.encode(values), timeout_s=self.read_timeout_s)
        except RtdeError as exc:
            raise self._lost(str(exc)) from None

    def _receive(self, timeout_s: float) -> tuple[tuple, int]:
        if self._down is not None:
            raise BackendError(f"robot link is down ({self._down}); call reconnect()")
        assert self._rtde is not None
        try:
            return self._rtde.receive(timeout_s)
        except RtdeError as exc:
            raise self._lost(str(exc)) from None

    def _receive_values(self, step: str) -> tuple:
        assert self._rtde is not None
        try:
            values, _ = self._rtde.receive(self.connect_timeout_s)
        except RtdeError as exc:
            raise BackendError(f"{step}: {exc}") from None
        return values

    def _wait_until(self, predicate, timeout_s: float, step: str) -> tuple:
        deadline = time.monotonic() + timeout_s
        while True:
            values = self._receive_values(step)
            if predicate(values):
                return values
            if time.monotonic() > deadline:
                raise BackendError(f"{step}: condition not reached within {timeout_s} s")

    def _lost(self, reason: str) -> BackendError:
        """Mark the link down, stop what we can, and build the one error the caller sees."""
        if self._down is not None:  # still connecting: connect() reports the step
            return BackendError(reason)
        self._down = reason
        stopped = self._dashboard_stop()
        if self._rtde is not None:
            self._rtde.close()
        how = "the Dashboard stopped the program" if stopped else "the Dashboard could not be reached"
        return BackendError(
            f"robot link lost: {reason}. The robot-side watchdog stops the arm within {1000 / self.watchdog_hz:.0f} ms "
            f"of the last command plus deceleration; {how}. Call reconnect() when the link is back; motion does "
            "not resume by itself"
        )

    def _dashboard_stop(self) -> bool:
        if self._dash is None:
            return False
        try:
            self._dash.timeout_s = min(self._dash.timeout_s, 0.5)
            self._dash.stop()
            return True
        except Exception as exc:  # noqa: BLE001 - best effort while failing
            log.warning("Dashboard stop failed: %s", exc)
            return False

    def _teardown(self) -> None:
        for closer in (self._rtde, self._dash):
            if closer is not None:
                with contextlib.suppress(Exception):
                    closer.close()
        self._rtde, self._dash, self._command_recipe = None, None, None
        self._heartbeat = (None, 0.0)

    def _safety(self, values: tuple) -> int:
        index = self._index.get("safety_status", self._index["safety_mode"])
        return values[index]

    def _status(self, values: tuple) -> ProgramStatus:
        ix = self._index
        state = values[ix[R.field("state")]]
        with contextlib.suppress(ValueError):
            state = ProgramState(state)
        return ProgramStatus(
            state=state,
            heartbeat=values[ix[R.field("heartbeat")]],
            handshake_echo=values[ix[R.field("handshake_echo")]],
            sequence_echo=values[ix[R.field("sequence_echo")]],
            program_version=values[ix[R.field("program_version")]],
            fault=values[ix[R.field("fault")]],
            watchdog_hz=values[ix[R.field("watchdog_hz")]],
            runtime_state=values[ix["runtime_state"]],
        )

    def _robot_state(self, values: tuple, skipped: int) -> RobotState:
        ix = self._index
        t = values[ix["timestamp"]]
        status = self._status(values)
        self.program_status = status
        last, since = self._heartbeat
        if status.heartbeat != last:
            self._heartbeat = (status.heartbeat, t)
            since = t
        program_running = (
            status.runtime_state == RUNTIME_PLAYING
            and status.handshake_echo == self._nonce
            and status.state not in (ProgramState.NOT_RUNNING, ProgramState.FAULT)
            and t - since <= HEARTBEAT_STALE_S
        )
        safety = self._safety(values)
        bits = values[ix["safety_status_bits"]]
        scaling = values[ix["speed_scaling"]] * values[ix["target_speed_fraction"]]
        return RobotState(
            t_robot_s=t,
            q_rad=np.array(values[ix["actual_q"]]),
            qd_rad_s=np.array(values[ix["actual_qd"]]),
            tcp_pose=np.array(values[ix["actual_TCP_pose"]]),
            robot_mode=values[ix["robot_mode"]],
            safety_status=safety,
            program_running=program_running,
            protective_stop=safety == PROTECTIVE_STOP or bool(bits & SAFETY_BIT_PROTECTIVE),
            emergency_stop=safety in EMERGENCY_STOPS or bool(bits & SAFETY_BIT_EMERGENCY),
            speed_scaling=float(scaling) if math.isfinite(scaling) else 0.0,
            skipped_packages=skipped,
        )

    @property
    def link_up(self) -> bool:
        return self._down is None

    @property
    def skipped_total(self) -> int:
        return self._rtde.skipped_total if self._rtde is not None else 0
