"""The 500 Hz control loop (DESIGN.md §4) and the OS process it runs in (§2).

In-process use (tests, the in-process simulator, the predictor's experiments)::

    loop = ControlLoop(config, backend, scaler, human_source=source)
    loop.submit(LoopCommand("goto", stamp_s=0.0, pose_name="home"))
    loop.run(max_ticks=5000)            # tick() + after_tick() until done or shutdown

As its own process (what ``cellctl run`` does)::

    proc = LoopProcess(config, backend="sim", backend_options={}, human_source="udp")
    proc.start()                        # spawn; returns once the loop is ticking (LoopStartError if not)
    proc.send(LoopCommand("goto", time.monotonic(), pose_name="home"))   # the mailbox
    proc.publish_human(human_state)     # when human_source="channel"
    proc.reader().summary()             # telemetry figures for /v1/status
    proc.poll_events()                  # LoopEvent list: state changes, faults, rejected commands
    proc.channels.snapshots / .warnings # predictor hook: LoopSnapshot out, PredictorWarning in
    proc.shutdown()                     # stop the robot, close the backend, join; returns the exit code

The loop never imports torch or the web stack; it only polls its inputs (channels never block)
and the only blocking call in a tick is ``backend.read()``.
"""

from __future__ import annotations

import collections
import dataclasses
import gc
import logging
import math
import multiprocessing
import os
import signal
import sys
import time
import traceback
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cellctl.backend import Backend, RobotState, create_backend
from cellctl.channels import Channel, ChannelError
from cellctl.config import CellConfig, ConfigError
from cellctl.control.state_machine import LoopState, StateMachine
from cellctl.control.tracking import PathTracker
from cellctl.messages import LoopCommand, LoopEvent, LoopSnapshot, PredictorWarning
from cellctl.telemetry import (
    STATUS_EXITED,
    STATUS_FAILED,
    STATUS_READY,
    STATUS_STARTING,
    TelemetryHandle,
    TelemetryReader,
    TelemetryWriter,
    create_telemetry,
)

log = logging.getLogger("cellctl.loop")

COMMAND_KINDS = ("stop", "pause", "resume", "goto", "path", "recheck", "answer")
HEAVY_MODULES = ("torch", "fastapi", "uvicorn", "starlette")


# ------------------------------------------------------------------------------- model and inputs
def model_from_config(config: CellConfig):
    """The UR10e model with the configured tool offset, capsules and joint limits."""
    from cellctl.kinematics import build_ur10e, default_limits
    from cellctl.kinematics.capsules import DEFAULT_LINK_CAPSULES, ToolCapsule

    caps = config.capsules
    known = {c.name for c in DEFAULT_LINK_CAPSULES} | {"tool"}
    for name in caps.radius_overrides_m:
        if name not in known:
            known_text = ", ".join(sorted(known))
            raise ConfigError(f"capsules.radius_overrides_m.{name}", f"unknown capsule (known: {known_text})")
    links = tuple(
        dataclasses.replace(c, radius_m=float(caps.radius_overrides_m.get(c.name, c.radius_m)))
        for c in DEFAULT_LINK_CAPSULES
    )
    tool_radius_m = float(caps.radius_overrides_m.get("tool", caps.tool_radius_m))
    tool = ToolCapsule(length_m=caps.tool_length_m, radius_m=tool_radius_m)
    base = default_limits()
    limits = dataclasses.replace(
        base,
        qd_max_rad_s=np.array(config.limits.qd_max_rad_s, dtype=float),
        qdd_max_rad_s2=np.array(config.limits.qdd_max_rad_s2, dtype=float),
        qddd_max_rad_s3=np.array(config.limits.qddd_max_rad_s3, dtype=float),
    )
    return build_ur10e(
        tool_offset_xyz_m=tuple(config.robot.tool_offset_xyz_m),
        tool_offset_rpy_rad=tuple(config.robot.tool_offset_rpy_rad),
        tool_capsule=tool,
        link_capsules=links,
        limits=limits,
    )


def check_poses(config: CellConfig) -> dict[str, np.ndarray]:
    """The named poses of ``loop.poses_rad`` as arrays; a bad one is a ConfigError."""
    poses = {}
    for name, values in config.loop.poses_rad.items():
        q = np.asarray(values, dtype=float)
        if q.shape != (6,) or not np.isfinite(q).all():
            raise ConfigError(f"loop.poses_rad.{name}", f"expected 6 finite joint positions, got {values!r}")
        poses[name] = q
    return poses


def is_virtual_time(backend: Any) -> bool:
    """Whether the backend runs in virtual time (``read()`` returns at once, robot time is the clock).

    A backend says so with ``virtual_time``; one that only has ``realtime`` (the in-process
    simulator) runs in virtual time when that is False.
    """
    virtual = getattr(backend, "virtual_time", None)
    if virtual is None:
        virtual = getattr(backend, "realtime", None) is False
    return bool(virtual)


class ChannelHumanSource:
    """A human source fed through a :class:`Channel` (newest message wins); keeps the last state."""

    name = "channel"

    def __init__(self, channel: Channel) -> None:
        self._channel = channel
        self._latest = None
        self.updates = 0

    def poll(self, now_s: float):
        message = self._channel.poll_latest()
        if message is not None:
            self._latest = message
            self.updates += 1
        return self._latest

    def stats(self) -> dict[str, Any]:
        return dataclasses.asdict(self._channel.stats())

    def close(self) -> None:
        pass


# ------------------------------------------------------------------------------------ the loop
class ControlLoop:
    """One tick per robot cycle: read → human → mailbox → path point → α → speedj → telemetry."""

    def __init__(
        self,
        config: CellConfig,
        backend: Backend,
        scaler: Any,
        *,
        human_source: Any = None,
        mailbox: Channel | None = None,
        warnings: Channel | None = None,
        snapshots: Channel | None = None,
        events: Channel | None = None,
        telemetry: TelemetryWriter | None = None,
        limits: Any = None,
        clock: str = "auto",
    ) -> None:
        from cellctl.safety.human import HumanRules

        self.config = config
        self.backend = backend
        self.scaler = scaler
        self.human_source = human_source
        self.mailbox = mailbox
        self.warnings_in = warnings
        self.snapshots_out = snapshots
        self.events_out = events
        self.telemetry = telemetry or TelemetryWriter(create_telemetry(slots=256, kmax=config.loop.max_human_parts))
        self._limits = limits if limits is not None else getattr(getattr(scaler, "model", None), "limits", None)
        if clock not in ("auto", "monotonic", "robot"):
            raise ValueError(f"clock must be auto, monotonic or robot, not {clock!r}")
        if clock == "auto":
            clock = "robot" if is_virtual_time(backend) else "monotonic"
        self.clock = clock
        self._rules = HumanRules.from_config(config.human)
        self._poses = check_poses(config)
        lc = config.loop
        self._gain, self._max_corr = lc.tracking_gain_per_s, lc.max_correction_rad_s
        self._accel, self._brake = lc.speedj_accel_rad_s2, lc.brake_accel_rad_s2
        self._period = float(backend.period_s)
        rate = lc.snapshot_rate_hz
        self._snapshot_every = max(1, round(1.0 / (rate * self._period))) if rate > 0 else 0

        self.sm = StateMachine()
        self.tracker: PathTracker | None = None
        self._inbox: collections.deque[LoopCommand] = collections.deque()
        self._pending_plans: list[LoopCommand] = []
        self._pending_events: list[LoopEvent] = []
        self.events: collections.deque[LoopEvent] = collections.deque(maxlen=512)
        self._next_trajectory_id = 1
        self._gate_since: float | None = None
        self.ticks = 0
        self.alpha = 0.0
        self.qd_cmd = np.zeros(6)
        self.accel_cmd = self._brake
        self.scaling = None
        self.limited_by = "start"
        self.human = None
        self.human_reason: str | None = "missing: no human data"
        self.state: RobotState | None = None
        self.now_s = 0.0
        self._prev_read: float | None = None
        self._prev_t_robot: float | None = None
        self._last_human_obj = None
        self._last_gc = time.monotonic()
        self.counters = collections.Counter()
        self.last_warning: PredictorWarning | None = None
        self._init_row()

    # -- commands from the same process -----------------------------------------------------
    def submit(self, command: LoopCommand) -> None:
        """Queue a command for the next tick (in-process users; other processes use the mailbox)."""
        self._inbox.append(command)

    @property
    def loop_state(self) -> LoopState:
        return self.sm.state

    # -- the tick ------------------------------------------------------------------------------
    def tick(self) -> None:
        """One control cycle. Any exception sends a stop to the robot before it propagates."""
        try:
            self._tick()
        except BaseException:
            self.backend.stop()
            self.counters["exceptions"] += 1
            raise

    def _tick(self) -> None:
        state = self.backend.read()  # 1. blocks on the robot's cycle
        t_read = time.monotonic()
        self.state = state
        now = state.t_robot_s if self.clock == "robot" else t_read
        self.now_s = now
        q, qd = np.asarray(state.q_rad, dtype=float), np.asarray(state.qd_rad_s, dtype=float)
        dt = self._step_s(state)
        human = self.human_source.poll(now) if self.human_source is not None else None  # 2. never blocks
        self._robot_check(state)
        for command in self._poll_commands():  # 3. stop/pause act in this tick
            self._handle(command, q)
        reason = self._quick_human_check(human, now)  # presence and age here; shapes and NaN in the scaler
        valid = reason is None
        tracking = self.sm.state in (LoopState.MOVING, LoopState.PAUSED) and self.tracker is not None
        cmd = self.tracker.command(q) if tracking else None  # 4. path point
        d = cmd.qd_path_rad_s if cmd is not None else np.zeros(6)
        res = self.scaler.scale(q, qd, d, human if valid else None, now)  # 5. safety scaling
        if valid and res.limited_by == "human_invalid":
            valid, reason = False, res.reason.removeprefix("human invalid: ")
        self.human, self.human_reason = human, reason
        alpha_safe = float(res.alpha)
        alpha, limited = (alpha_safe, res.limited_by) if 0.0 <= alpha_safe <= 1.0 else (0.0, "invalid_alpha")
        if not valid:
            alpha, limited = 0.0, "human_data"
        if self.sm.state != LoopState.MOVING:
            alpha, limited = 0.0, self.sm.state.name.lower()
        elif self._gate_since is not None:
            if valid and human.stamp_s > self._gate_since:
                self._gate_since = None
            elif alpha > self.alpha:
                alpha, limited = self.alpha, "recheck"
        if cmd is not None:  # 6. path tracking
            self.tracker.advance(cmd.s_dot_nom, alpha, dt)
            self._correction_norm = alpha * float(np.abs(cmd.correction_rad_s).max())
        else:
            self._correction_norm = math.nan
        qd_cmd = alpha * d
        if not np.isfinite(qd_cmd).all():
            raise FloatingPointError(f"non-finite joint velocity command {qd_cmd.tolist()}")
        braking = self.sm.state != LoopState.MOVING or res.accel_overridden or res.protective_stop
        accel = self._brake if braking else self._accel
        self.backend.send_speedj(qd_cmd, accel)  # 7. command, then telemetry
        t_sent = time.monotonic()
        self.alpha, self.qd_cmd, self.accel_cmd, self.scaling, self.limited_by = alpha, qd_cmd, accel, res, limited
        self._push_telemetry(state, q, qd, t_read, t_sent, now, dt, alpha_safe, res, human, valid)
        self._end_checks(q, qd)  # transitions at the end of a motion show from the next tick
        self.ticks += 1

    # -- tick helpers --------------------------------------------------------------------------
    def _poll_commands(self) -> list[LoopCommand]:
        commands = []
        while self._inbox:
            commands.append(self._inbox.popleft())
        if self.mailbox is not None:
            commands.extend(self.mailbox.poll(self.config.loop.max_commands_per_tick))
        return commands

    def _robot_check(self, state: RobotState) -> None:
        if state.can_move or self.sm.state == LoopState.FAULT:
            return
        if state.emergency_stop:
            why = "robot reports an emergency stop"
        elif state.protective_stop:
            why = "robot reports a protective stop"
        elif not state.program_running:
            why = "robot control program is not running"
        else:
            why = f"robot not running (robot_mode {state.robot_mode})"
        self._goto_state(LoopState.FAULT, why + "; clear it on the robot, then send resume")

    def _step_s(self, state: RobotState) -> float:
        """Robot time since the previous state: the t_robot difference, within [1, 10] cycles
        (one cycle per skipped package when the timestamps are unusable)."""
        t, prev = state.t_robot_s, self._prev_t_robot
        self._prev_t_robot = t
        fallback = self._period * (1 + state.skipped_packages)
        if prev is None or not (t - prev >= 0.5 * self._period):  # first tick, NaN, or time went back
            return fallback
        return min(max(t - prev, self._period), 10.0 * self._period)

    def _quick_human_check(self, human: Any, now: float) -> str | None:
        """Missing or stale ⇒ a reason (α = 0); the scaler checks shapes, NaN and the workspace."""
        if human is None:
            return "missing: no human data"
        try:
            age = now - float(human.stamp_s)
        except (AttributeError, TypeError, ValueError):
            return f"malformed: {type(human).__name__} is not a HumanState"
        max_age = self._rules.max_age_s
        if not age <= max_age:  # NaN fails too
            return f"stale: {age * 1e3:.1f} ms old (max {max_age * 1e3:.1f} ms)"
        if age < -max_age:
            return f"timestamp {-age * 1e3:.1f} ms in the future (clock fault)"
        return None

    def _end_checks(self, q: np.ndarray, qd: np.ndarray) -> None:
        at_rest = float(np.max(np.abs(qd))) < self.config.loop.rest_speed_rad_s
        if self.sm.state == LoopState.STOPPING and at_rest:
            self._goto_state(LoopState.IDLE, "stopped")
        elif self.sm.state == LoopState.MOVING and self.tracker is not None and self.tracker.at_end():
            if at_rest and self.tracker.error_rad(q) < self.config.loop.path_end_tolerance_rad:
                done = self.tracker.trajectory_id
                self.tracker = None
                self._goto_state(LoopState.IDLE, f"trajectory {done} done", trajectory_id=done)

    def _goto_state(self, target: LoopState, reason: str, **data: Any) -> None:
        before = self.sm.state
        if self.sm.to(target, reason):
            log.info("loop %s → %s: %s", before.name.lower(), target.name.lower(), reason)
            self._event("state", reason, previous=before.name.lower(), **data)

    def _event(self, event_kind: str, text: str, /, **data: Any) -> None:
        event = LoopEvent(event_kind, self.now_s, self.sm.state.name.lower(), text, data)
        self._pending_events.append(event)
        self.events.append(event)

    # -- commands --------------------------------------------------------------------------------
    def _handle(self, command: Any, q: np.ndarray) -> None:
        if not isinstance(command, LoopCommand) or command.kind not in COMMAND_KINDS:
            kind = getattr(command, "kind", type(command).__name__)
            self._reject(command, f"unknown command {kind!r} (known: {', '.join(COMMAND_KINDS)})")
            return
        self.counters["commands"] += 1
        kind, state = command.kind, self.sm.state
        if kind == "stop":
            self._pending_plans.clear()
            if state in (LoopState.MOVING, LoopState.PAUSED):
                self.tracker = None
                self._goto_state(LoopState.STOPPING, f"stop from {command.source or 'unknown'}")
            elif state == LoopState.FAULT:
                self.tracker = None
        elif kind == "pause":
            if state == LoopState.MOVING:
                self._goto_state(LoopState.PAUSED, f"pause from {command.source or 'unknown'}")
        elif kind == "resume":
            self._resume(command, q)
        elif kind in ("recheck", "answer"):
            self._gate_since = self.now_s
            self._event("command", f"{kind}: separation is re-checked before speeding up",
                        kind=kind, detail=command.detail, source=command.source)
        else:  # goto / path
            if state in (LoopState.FAULT, LoopState.STOPPING):
                self._reject(command, f"cannot start a motion while {state.name.lower()}")
            else:
                self._pending_plans.append(command)

    def _resume(self, command: LoopCommand, q: np.ndarray) -> None:
        state = self.sm.state
        if state == LoopState.PAUSED:
            self._gate_since = self.now_s
            self.tracker.reproject(q)
            self._goto_state(LoopState.MOVING, f"resume from {command.source or 'unknown'}")
        elif state == LoopState.FAULT:
            if self.state is None or not self.state.can_move:
                self._reject(command, "cannot resume: the robot still reports that it cannot move")
                return
            self._gate_since = self.now_s
            if self.tracker is not None:
                self.tracker.reproject(q)
                self._goto_state(LoopState.MOVING, "resume after fault")
            else:
                self._goto_state(LoopState.IDLE, "fault cleared")
        elif state == LoopState.MOVING:
            self._gate_since = self.now_s

    def _reject(self, command: Any, why: str) -> None:
        self.counters["rejected"] += 1
        log.warning("loop rejected a command: %s", why)
        self._event("rejected", why, kind=str(getattr(command, "kind", "?")))

    # -- between ticks ---------------------------------------------------------------------------
    def after_tick(self) -> None:
        """Work outside the tick's critical part: planning, predictor hook, events, gc."""
        try:
            if self._pending_plans:
                command = self._pending_plans.pop(0)
                self._plan(command)
            if self.warnings_in is not None:
                for warning in self.warnings_in.poll(4):
                    self._on_warning(warning)
            if self._snapshot_every and self.snapshots_out is not None and self.ticks % self._snapshot_every == 0:
                self._publish_snapshot()
            self._flush_events()
            interval = self.config.loop.gc_interval_s
            if interval > 0 and self.sm.state == LoopState.IDLE and not gc.isenabled():
                now = time.monotonic()
                if now - self._last_gc > interval:
                    gc.collect(0)
                    self._last_gc = now
        except BaseException:
            self.backend.stop()
            raise

    def _plan(self, command: LoopCommand) -> None:
        from cellctl.planning.path import JointPath

        if self.sm.state in (LoopState.FAULT, LoopState.STOPPING) or self.state is None:
            self._reject(command, f"cannot start a motion while {self.sm.state.name.lower()}")
            return
        q = np.asarray(self.state.q_rad, dtype=float)
        try:
            waypoints = self._waypoints(command, q)
        except ValueError as exc:
            self._reject(command, str(exc))
            return
        if len(waypoints) < 2:
            self._event("command", "already there: nothing to move", kind=command.kind)
            return
        try:
            path = JointPath.from_waypoints(np.array(waypoints), self._limits)
        except Exception as exc:  # noqa: BLE001 - a planner failure rejects the command, the loop goes on
            self._reject(command, f"path planning failed: {type(exc).__name__}: {str(exc).strip()[:300]}")
            return
        tid = command.trajectory_id if command.trajectory_id is not None else self._next_trajectory_id
        self._next_trajectory_id = max(self._next_trajectory_id, tid) + 1
        wp = tuple(tuple(float(v) for v in w) for w in waypoints)
        self.tracker = PathTracker(path, self._gain, self._max_corr, tid, wp)
        if self.sm.state == LoopState.IDLE:
            self._goto_state(LoopState.MOVING, f"trajectory {tid} ({command.kind})", trajectory_id=tid)
        else:
            self._event("command", f"trajectory {tid} replaces the current one", trajectory_id=tid)

    def _waypoints(self, command: LoopCommand, q: np.ndarray) -> list[np.ndarray]:
        """The waypoints of a goto/path command, starting at the measured q."""
        if command.kind == "goto":
            if command.pose_name not in self._poses:
                raise ValueError(f"unknown pose {command.pose_name!r} (known: {', '.join(sorted(self._poses))})")
            targets = [self._poses[command.pose_name]]
        else:
            targets = []
            for i, w in enumerate(command.waypoints_rad):
                arr = np.asarray(w, dtype=float)
                if arr.shape != (6,) or not np.isfinite(arr).all():
                    raise ValueError(f"waypoint {i} must be 6 finite joint positions, got {w!r}")
                targets.append(arr)
            if not targets:
                raise ValueError("a path command needs at least one waypoint")
        limits = self._limits
        if limits is not None:
            for i, w in enumerate(targets):
                if (w < limits.q_min_rad).any() or (w > limits.q_max_rad).any():
                    raise ValueError(f"waypoint {i} {np.round(w, 4).tolist()} is outside the joint limits")
        join_tol, end_tol = self.config.loop.join_tolerance_rad, self.config.loop.path_end_tolerance_rad
        out = [q.copy()]
        for i, w in enumerate(targets):
            # A first waypoint next to q is replaced by q itself; near-duplicates are dropped.
            tol = join_tol if (i == 0 and len(targets) > 1) else end_tol
            if float(np.max(np.abs(w - out[-1]))) > tol:
                out.append(w)
        return out

    def _on_warning(self, warning: Any) -> None:
        if not isinstance(warning, PredictorWarning):
            self._reject(warning, f"not a PredictorWarning: {type(warning).__name__}")
            return
        self.counters["warnings"] += 1
        self.last_warning = warning
        self._event("warning", warning.text, trajectory_id=warning.trajectory_id, seconds_lost=warning.seconds_lost,
                    min_alpha=warning.min_alpha, robot_part=warning.robot_part, human_part=warning.human_part,
                    slowdown_in_s=warning.slowdown_in_s, suggested_action=warning.suggested_action)

    def _publish_snapshot(self) -> None:
        tracker, state = self.tracker, self.state
        if state is None:
            return
        snapshot = LoopSnapshot(
            stamp_s=self.now_s,
            t_robot_s=state.t_robot_s,
            state=self.sm.state.name.lower(),
            trajectory_id=tracker.trajectory_id if tracker else None,
            waypoints_rad=tracker.waypoints_rad if tracker else (),
            s=tracker.s if tracker else 0.0,
            s_end=tracker.s_end if tracker else 0.0,
            q_rad=tuple(float(v) for v in state.q_rad),
            qd_rad_s=tuple(float(v) for v in state.qd_rad_s),
            alpha=self.alpha,
            human=self.human if self.human_reason is None else None,
        )
        try:
            self.snapshots_out.put(snapshot)
        except ChannelError as exc:
            self.counters["snapshot_errors"] += 1
            if self.counters["snapshot_errors"] == 1:
                self._event("fault", f"snapshot not published: {exc}")

    def _flush_events(self) -> None:
        if self.events_out is not None:
            for event in self._pending_events:
                try:
                    self.events_out.put(event)
                except ChannelError:
                    self.counters["event_errors"] += 1
        self._pending_events.clear()

    def run(self, max_ticks: int | None = None, until=None) -> None:
        """Tick until the shutdown flag (telemetry control word), ``max_ticks``, or ``until(loop)``."""
        n = 0
        while not self.telemetry.shutdown_requested:
            self.tick()
            self.after_tick()
            n += 1
            if (max_ticks is not None and n >= max_ticks) or (until is not None and until(self)):
                break

    # -- telemetry -------------------------------------------------------------------------------
    def _init_row(self) -> None:
        tw = self.telemetry
        self._ix = tw.layout.index
        self._sl = tw.layout.slices
        self._kmax = tw.layout.kmax
        self._codes = {name: tw.code(name) for name in ("", "start", "human_data", "recheck", "invalid_alpha")}
        self._n_scalars = len(tw.layout.index)
        self._human_count = math.nan
        self._correction_norm = math.nan

    def _code(self, text: Any) -> int:
        if not text:
            return 0
        text = str(text)
        code = self._codes.get(text)
        if code is None:
            code = self._codes[text] = self.telemetry.code(text)
        return code

    def _push_telemetry(self, state, q, qd, t_read, t_sent, now, dt, alpha_safe, res, human, valid) -> None:
        row, sl = self.telemetry.row, self._sl
        period = t_read - self._prev_read if self._prev_read is not None else math.nan
        self._prev_read = t_read
        compute = t_sent - t_read
        c = self.counters
        if compute > self._period:
            c["overruns"] += 1
        c["missed_cycles"] += state.skipped_packages
        tracker, warning, nan = self.tracker, self.last_warning, math.nan
        stamp = _num(getattr(human, "stamp_s", None))
        # One assignment of all scalar columns, in telemetry.SCALAR_COLUMNS order.
        row[: self._n_scalars] = (
            self.ticks, t_sent, t_read, state.t_robot_s, now, period, compute, dt,
            int(self.sm.state), self.alpha, alpha_safe, self._code(self.limited_by),
            bool(res.feasible), bool(res.accel_overridden), bool(res.protective_stop),
            _num(res.min_separation_m), _num(res.v_approach_m_s), _num(res.v_lim_m_s),
            self._code(res.robot_part), self._code(res.human_part),
            tracker.s if tracker else nan, tracker.s_end if tracker else nan,
            tracker.trajectory_id if tracker else nan,
            self.accel_cmd, self._correction_norm,
            valid, stamp, now - stamp, self._human_count, self._code(_reason_code(self.human_reason)),
            state.can_move, state.protective_stop, state.emergency_stop, state.robot_mode, state.safety_status,
            state.program_running, state.speed_scaling, state.skipped_packages,
            self._gate_since is not None,
            c["overruns"], c["missed_cycles"], self.mailbox.dropped if self.mailbox is not None else 0,
            c["commands"], c["rejected"], getattr(self.human_source, "updates", nan), c["warnings"],
            warning.trajectory_id if warning else nan, warning.seconds_lost if warning else nan,
            warning.min_alpha if warning else nan, warning.slowdown_in_s if warning else nan,
            self.sm.transitions,
        )  # fmt: skip
        row[sl["q"]] = q
        row[sl["qd"]] = qd
        row[sl["qd_cmd"]] = self.qd_cmd
        tcp = state.tcp_pose
        row[sl["tcp_pose"]] = math.nan if tcp is None else tcp
        if human is not self._last_human_obj:
            self._write_human(human)
        self.telemetry.push()

    def _write_human(self, human) -> None:
        row, sl, kmax = self.telemetry.row, self._sl, self._kmax
        self._last_human_obj = human
        row[sl["human_a"]] = math.nan
        row[sl["human_b"]] = math.nan
        row[sl["human_r"]] = math.nan
        row[sl["human_v"]] = math.nan
        self._human_count = math.nan
        try:
            a, b, r = np.asarray(human.a_m), np.asarray(human.b_m), np.asarray(human.radius_m)
            k = min(a.shape[0], kmax)
            if a.shape != (a.shape[0], 3) or b.shape != a.shape or r.shape != (a.shape[0],):
                raise ValueError
        except (AttributeError, ValueError, IndexError):
            self._human_count = math.nan
            return
        if a.shape[0] > kmax:
            self.counters["human_parts_truncated"] += 1
        start_a, start_b, start_r = sl["human_a"].start, sl["human_b"].start, sl["human_r"].start
        row[start_a : start_a + 3 * k] = a[:k].ravel()
        row[start_b : start_b + 3 * k] = b[:k].ravel()
        row[start_r : start_r + k] = r[:k]
        v = getattr(human, "velocity_m_s", None)
        if v is not None and np.shape(v) == a.shape:
            start_v = sl["human_v"].start
            row[start_v : start_v + 3 * k] = np.asarray(v)[:k].ravel()
        self._human_count = a.shape[0]


def _num(value: Any) -> float:
    try:
        return float(value) if value is not None else math.nan
    except (TypeError, ValueError):
        return math.nan


def _reason_code(reason: str | None) -> str:
    """The short code of a human-data rejection ("stale", "non-finite", ...), for the string table."""
    if reason is None:
        return ""
    return reason.split(":", 1)[0][:40]


# ------------------------------------------------------------------------------------- process
@dataclass(frozen=True)
class RealtimeResult:
    fifo_priority: int | None
    cpu: int | None
    warnings: tuple[str, ...]


def apply_realtime(priority: int, cpu: int) -> RealtimeResult:
    """Pin this process to a core and ask for SCHED_FIFO; a refusal is a warning, not an error."""
    warnings: list[str] = []
    pinned = None
    try:
        allowed = sorted(os.sched_getaffinity(0))
        target = allowed[-1] if cpu < 0 else cpu
        if target in allowed:
            os.sched_setaffinity(0, {target})
            pinned = target
        else:
            warnings.append(f"loop.cpu = {target} is not one of the allowed cores {allowed}; the loop is not pinned")
    except (AttributeError, OSError) as exc:
        warnings.append(f"could not pin the loop to a core ({exc}); it may migrate between cores")
    fifo = None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        fifo = priority
    except (AttributeError, OSError) as exc:
        warnings.append(
            f"real-time scheduling (SCHED_FIFO {priority}) refused: {exc}. The loop runs at normal priority and "
            "may miss cycles under load; grant CAP_SYS_NICE or an rtprio limit (ulimit -r) to enable it"
        )
    return RealtimeResult(fifo, pinned, tuple(warnings))


@dataclass(frozen=True)
class LoopChannels:
    """The loop's channels. Created by the supervisor, passed to every process that needs one."""

    mailbox: Channel  # LoopCommand → loop (many writers)
    human: Channel  # HumanState → loop (newest wins), used when human_source = "channel"
    events: Channel  # LoopEvent ← loop
    snapshots: Channel | None = None  # LoopSnapshot ← loop, for the predictor
    warnings: Channel | None = None  # PredictorWarning → loop

    @classmethod
    def create(cls, config: CellConfig, predictor: bool = True) -> LoopChannels:
        return cls(
            mailbox=Channel.create("mailbox", slots=config.loop.mailbox_slots, slot_bytes=32768, writers="many"),
            human=Channel.create("human", slots=8, slot_bytes=16384, writers="many"),
            events=Channel.create("events", slots=256, slot_bytes=8192, writers="one"),
            snapshots=Channel.create("snapshots", slots=8, slot_bytes=65536, writers="one") if predictor else None,
            warnings=Channel.create("warnings", slots=16, slot_bytes=8192, writers="many") if predictor else None,
        )

    def unlink(self) -> None:
        for ch in (self.mailbox, self.human, self.events, self.snapshots, self.warnings):
            if ch is not None:
                ch.unlink()


@dataclass(frozen=True)
class LoopSpec:
    """Everything the loop process is started with (picklable)."""

    config: CellConfig
    backend: str
    backend_options: dict = field(default_factory=dict)
    channels: LoopChannels | None = None
    telemetry: TelemetryHandle | None = None
    human_source: str | None = "channel"  # "channel", a tracking source name, or None (no human data)
    human_options: dict = field(default_factory=dict)
    realtime: bool | None = None  # None: config.loop.realtime, but never for a virtual-time backend
    clock: str = "auto"
    initial_commands: tuple[LoopCommand, ...] = ()


class LoopStartError(RuntimeError):
    """The loop process did not come up; the message is the loop's own reason."""


def _make_human_source(spec: LoopSpec):
    if spec.human_source is None:
        return None
    if spec.human_source == "channel":
        return ChannelHumanSource(spec.channels.human)
    from cellctl.tracking.source import create_source

    return create_source(spec.human_source, spec.config, **spec.human_options)


def loop_process_main(spec: LoopSpec) -> None:
    """Entry point of the loop process (spawned). Exit code 0 after a requested shutdown."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the supervisor handles Ctrl-C and asks us to stop
    logging.basicConfig(level=logging.INFO, format="%(asctime)s loop[%(process)d] %(levelname)s %(message)s")
    writer = TelemetryWriter(spec.telemetry)
    writer.set_status(STATUS_STARTING, pid=os.getpid())
    signal.signal(signal.SIGTERM, lambda *_: writer.request_shutdown())
    events = spec.channels.events

    def emit(kind: str, text: str, **data: Any) -> None:
        try:
            events.put(LoopEvent(kind, time.monotonic(), "idle", text[-4000:], data))
        except ChannelError:
            pass

    backend = source = None
    code = 0
    try:
        backend = create_backend(spec.backend, spec.config, **spec.backend_options)
        realtime = spec.config.loop.realtime if spec.realtime is None else spec.realtime
        if spec.realtime is None and is_virtual_time(backend):
            realtime = False  # a virtual-time backend never blocks: SCHED_FIFO would starve the machine
        rt = apply_realtime(spec.config.loop.rt_priority, spec.config.loop.cpu) if realtime else None
        for text in rt.warnings if rt else ():
            log.warning("%s", text)
            emit("realtime", text)
        from cellctl.safety import SafetyScaler

        model = model_from_config(spec.config)
        scaler = SafetyScaler.from_config(model, spec.config)
        source = _make_human_source(spec)
        ch = spec.channels
        loop = ControlLoop(spec.config, backend, scaler, human_source=source, mailbox=ch.mailbox,
                           warnings=ch.warnings, snapshots=ch.snapshots, events=events, telemetry=writer,
                           limits=model.limits, clock=spec.clock)
        for command in spec.initial_commands:
            loop.submit(command)
        gc.collect()
        gc.freeze()
        gc.disable()
        writer.set_realtime(rt.fifo_priority if rt else None, rt.cpu if rt else None, gc_frozen=True)
        writer.set_status(STATUS_READY)
        heavy = [m for m in HEAVY_MODULES if m in sys.modules]
        emit("ready", f"loop ticking on backend {spec.backend!r}", pid=os.getpid(), heavy_modules=heavy,
             realtime=writer.realtime(), clock=loop.clock)
        parent = os.getppid()

        def orphaned(lp: ControlLoop) -> bool:  # the supervisor died: stop the robot and exit
            if lp.ticks % 50 or os.getppid() == parent:
                return False
            log.error("the supervising process (pid %d) is gone; stopping the robot and exiting", parent)
            return True

        loop.run(until=orphaned)
        backend.stop()
    except BaseException as exc:  # the tick already sent a stop; make sure once more
        code = 2 if writer.status == STATUS_STARTING else 3
        if backend is not None:
            backend.stop()
        text = "".join(traceback.format_exception(exc))
        log.error("loop process failed: %s", text)
        emit("exception", f"{type(exc).__name__}: {exc}\n{text}", error=f"{type(exc).__name__}: {exc}")
    finally:
        if backend is not None:
            backend.close()
        if source is not None:
            source.close()
        writer.set_status(STATUS_EXITED if code == 0 else STATUS_FAILED, exit_code=code)
    sys.exit(code)


class LoopProcess:
    """The control loop in its own OS process (multiprocessing, spawn context)."""

    def __init__(
        self,
        config: CellConfig,
        backend: str,
        backend_options: dict | None = None,
        *,
        channels: LoopChannels | None = None,
        telemetry: TelemetryHandle | None = None,
        human_source: str | None = "channel",
        human_options: dict | None = None,
        realtime: bool | None = None,
        clock: str = "auto",
        predictor: bool = True,
        initial_commands: tuple[LoopCommand, ...] = (),
    ) -> None:
        self.channels = channels or LoopChannels.create(config, predictor=predictor)
        self.telemetry = telemetry or create_telemetry(config.loop.telemetry_slots, config.loop.max_human_parts)
        self.spec = LoopSpec(config, backend, dict(backend_options or {}), self.channels, self.telemetry,
                             human_source, dict(human_options or {}), realtime, clock, tuple(initial_commands))
        self._process = None
        self._events: list[LoopEvent] = []
        self._reader = TelemetryReader(self.telemetry)

    def start(self, timeout_s: float = 60.0) -> None:
        """Spawn the loop and wait until it ticks; raises :class:`LoopStartError` with its reason."""
        ctx = multiprocessing.get_context("spawn")
        self._process = ctx.Process(target=loop_process_main, args=(self.spec,), name="cellctl-loop", daemon=True)
        self._process.start()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            status = self._reader.status
            if status == STATUS_READY:
                return
            if status in (STATUS_FAILED, STATUS_EXITED) or not self._process.is_alive():
                self._process.join(5.0)
                raise LoopStartError(self._failure_text())
            time.sleep(0.01)
        self.kill()
        raise LoopStartError(f"the loop process did not become ready within {timeout_s:.0f} s")

    def _failure_text(self) -> str:
        self._events = self.poll_events()
        errors = [e for e in self._events if e.kind == "exception"]
        if errors:
            return errors[-1].data.get("error", errors[-1].text)
        return f"the loop process exited with code {self.exitcode} before it was ready"

    @property
    def pid(self) -> int | None:
        return self._process.pid if self._process is not None else None

    @property
    def exitcode(self) -> int | None:
        return self._process.exitcode if self._process is not None else None

    def is_alive(self) -> bool:
        return self._process is not None and self._process.is_alive()

    def send(self, command: LoopCommand) -> bool:
        """Into the mailbox (never blocks); False when the oldest queued command was dropped."""
        return self.channels.mailbox.put(command)

    def publish_human(self, human: Any) -> None:
        """Latest human state for ``human_source="channel"``."""
        self.channels.human.put(human)

    def reader(self) -> TelemetryReader:
        """A fresh telemetry reader (its own cursor)."""
        return TelemetryReader(self.telemetry)

    def poll_events(self) -> list[LoopEvent]:
        events = self._events + self.channels.events.poll()
        self._events = []
        return events

    def shutdown(self, timeout_s: float = 5.0) -> int | None:
        """Ask the loop to stop the robot and exit; kill it if it does not. Returns the exit code."""
        if self._process is None:
            return None
        self._reader.request_shutdown()
        self._process.join(timeout_s)
        if self._process.is_alive():
            log.error("loop process did not exit within %.1f s; killing it", timeout_s)
            self.kill()
        return self._process.exitcode

    def kill(self) -> None:
        if self._process is not None and self._process.is_alive():
            self._process.kill()
            self._process.join(5.0)

    def close(self) -> None:
        """Remove the shared memory (after the process has exited)."""
        self.channels.unlink()
        self.telemetry.block.unlink()
