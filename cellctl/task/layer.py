"""The task layer: what to fetch, where to put it, and what every fused command does.

For each part of the sequence the robot moves to the part's bin (``above`` → ``at``), grasps
(``task.grasp_s``), and carries the part to the hand-over area the operator asked for
(``above`` → ``at``), puts it down (``task.place_s``), moves back up, and goes on with the next
part; after the last one it returns home. Motions are ``path`` commands to the control loop; the
loop's events tell the layer when one is done, stopped or paused. The layer never waits: it is
driven by :meth:`TaskLayer.on_fused`, :meth:`TaskLayer.on_loop_event`,
:meth:`TaskLayer.on_warning` and :meth:`TaskLayer.update` (timers), each with a
:class:`RobotView` of the cell at that instant.

Effects of the fused commands (reference/fusion.md §3.1):

=============================  =======================================================================
EMPTY_COMMAND                  nothing
PLACE_OBJECT_GIVEN_AREA (1/2)  the part in hand (or the next one) goes to the spoken area; a motion
                               already under way is re-targeted; an unknown area is said and ignored
PLACE_OBJECT_POINT_AT (3)      the same with the pointed-at area (no area: "Where shall I put it?")
POINT_AT (4)                   remembered as the last pointed-at area; no motion
STOP (5)                       loop ``stop`` (the motion is dropped); held until CAN_GO / START, then
                               the rest of the motion is planned again from where the robot is
PAUSE (6)                      loop ``pause``; held until CAN_GO / START (loop ``resume``)
START_EXPERIMENT (7)           starts the task; releases any hold
OBJECT_MOVED (8), USER_MOVED (9)  the way should be clear: releases a "blocked" wait (the loop re-checks
                               separation before it speeds up), retries a grasp from an empty bin (8)
USER_CANT_MOVE (10),           re-plan the rest of the motion around the person's current and predicted
REPLAN_TRAJECTORY (11)         occupancy (:mod:`cellctl.planning.replan`); none exists ⇒ say so, pause,
                               and wait until the way is clear (checked on the tracked person) or the
                               operator says go
WAIT_FOR_COMMAND (12)          pause; held until CAN_GO / START
CAN_GO (13)                    releases any hold (``resume``); after an empty bin: the grasp is retried
WAIT_TIME (14)                 pause for ``wait_time_s``, then go on by itself (CAN_GO ends it early)
=============================  =======================================================================

Relaxing commands only *release holds*; the loop's own re-check of separation (DESIGN.md §5)
decides when the robot actually speeds up. The robot asks (only with ``task.dialogue``) when the
predictor warns, when a part is missing, when it holds a part without a target area for
``task.handover_timeout_s``, and when safety has held a motion for ``task.blocked_prompt_s``;
its announcements ("I found another way around you") are off without ``task.dialogue`` too. It
answers "what are you doing?" through :meth:`TaskLayer.describe` (the voice API's status reply).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from cellctl.config import CellConfig
from cellctl.messages import FusedCommand, FusedId, LoopCommand, LoopEvent, PredictorWarning
from cellctl.planning.replan import Occupancy, Replanner, ReplanResult, ReplanSettings, remaining_waypoints
from cellctl.task import conversation as talk
from cellctl.task.poses import TaskPoses, compute_poses
from cellctl.task.scenario import BinInventory, PartSensor, Scenario, Step

log = logging.getLogger("cellctl.task")
SOURCE = "task"


class Phase(StrEnum):
    WAITING_START = "waiting_start"
    TO_BIN = "to_bin"
    GRASP = "grasp"
    MISSING = "missing"
    WAIT_AREA = "wait_area"
    CARRY = "carry"
    PLACE = "place"
    RETREAT = "retreat"
    HOME = "home"
    DONE = "done"


LIMIT_MARGIN_RAD = 0.1  # a base angle this close to its limit is avoided (the stop would cross it)
MOTION_PHASES = frozenset({Phase.TO_BIN, Phase.CARRY, Phase.RETREAT, Phase.HOME})


class Hold(StrEnum):
    STOP = "stop"
    PAUSE = "pause"
    WAIT_COMMAND = "wait_command"
    WAIT_TIME = "wait_time"
    BLOCKED = "blocked"  # no way around the person: waits until the way is clear
    FAULT = "fault"


RELEASED_BY: dict[FusedId, frozenset[Hold]] = {
    FusedId.CAN_GO: frozenset(Hold),
    FusedId.START_EXPERIMENT: frozenset(Hold),
    FusedId.USER_MOVED: frozenset({Hold.BLOCKED}),
    FusedId.OBJECT_MOVED: frozenset({Hold.BLOCKED}),
}


@dataclass(frozen=True)
class RobotView:
    """What the task layer reads of the cell: robot configuration, loop state, α, the tracked person."""

    now_s: float
    q_rad: np.ndarray
    loop_state: str  # idle | moving | paused | stopping | fault
    alpha: float = 1.0
    trajectory_id: int | None = None
    human: Any = None  # the latest valid HumanState, or None
    limited_by: str = ""


@dataclass
class Motion:
    name: str  # to_bin | lift | carry | retreat | home | retry
    start_rad: np.ndarray
    targets: list[np.ndarray]
    trajectory_id: int
    sent_s: float
    started: bool = False
    pending: bool = False  # not executing in the loop (stopped, or made during a hold): sent on release
    replanned: int = 0


@dataclass(frozen=True)
class TaskEvent:
    """One entry of the task's log (for the experiment's counters and for debugging)."""

    t_s: float
    kind: str  # phase | hold | release | prompt | say | replan | command | motion | warning | error
    text: str
    data: dict = field(default_factory=dict)


class TaskLayer:
    """The assembly task as a state machine; see the module docstring for the command table."""

    def __init__(
        self,
        config: CellConfig,
        model,
        send: Callable[[LoopCommand], None],
        robot_event: Callable[[Any], None],
        *,
        parts: PartSensor | None = None,
        dialogue: bool | None = None,
        poses: TaskPoses | None = None,
        replanner: Replanner | None = None,
        first_trajectory_id: int = 1000,
    ) -> None:
        self.config = config
        self.task = config.task
        self.scenario = Scenario.from_config(config)
        self.poses = poses or compute_poses(model, config)
        self.replanner = replanner or Replanner(model, ReplanSettings.from_config(config))
        self._limits = model.limits
        self.parts = parts if parts is not None else BinInventory.full(self.scenario)
        self.dialogue = self.task.dialogue if dialogue is None else bool(dialogue)
        self._send_loop = send
        self._robot_event = robot_event
        self._next_tid = int(first_trajectory_id)
        self.phase = Phase.WAITING_START
        self.step_index = 0
        self.destinations: dict[int, str] = {}
        self.last_pointed_area: str | None = None
        self.motion: Motion | None = None
        self.hold: Hold | None = None
        self.hold_until_s: float | None = None
        self.has_part = False
        self.started_s: float | None = None
        self.finished_s: float | None = None
        self.log: list[TaskEvent] = []
        self._phase_since_s = 0.0
        self._dwell_until_s: float | None = None
        self._asked: set[str] = set()
        self._open_prompts: set[str] = set()
        self._warned: set[int] = set()
        self._slow_since_s: float | None = None
        self._next_clear_check_s = 0.0
        self._now_s = 0.0

    # ------------------------------------------------------------------ public state
    @property
    def done(self) -> bool:
        return self.phase == Phase.DONE

    @property
    def current_step(self) -> Step | None:
        steps = self.scenario.steps
        return steps[self.step_index] if self.step_index < len(steps) else None

    def has_motion_to_do(self) -> bool:
        """The robot should be moving now: a motion is under way, held, or waits to be planned again."""
        return self.phase in MOTION_PHASES and self.motion is not None

    def waiting_for_operator(self) -> str | None:
        """What the robot needs from the operator, if anything: ``"area"``, ``"refill"``, ``"start"``, or a hold."""
        if self.phase == Phase.WAITING_START:
            return "start"
        if self.phase == Phase.WAIT_AREA:
            return "area"
        if self.phase == Phase.MISSING:
            return "refill"
        if self.hold in (Hold.STOP, Hold.PAUSE, Hold.WAIT_COMMAND):
            return "go"
        return None

    def describe(self) -> str:
        """What the robot is doing, in words (the answer to "what are you doing?")."""
        step = self.current_step
        part = _spoken(step.part) if step else "part"
        area = self.destinations.get(self.step_index)
        where = f"the {area} area" if area else "its area"
        text = {
            Phase.WAITING_START: "waiting for you to start the task",
            Phase.TO_BIN: f"fetching the {part} from {_spoken(step.bin) if step else 'its bin'}",
            Phase.GRASP: f"picking up the {part}",
            Phase.MISSING: f"waiting for a {part}: {_spoken(step.bin) if step else 'the bin'} is empty",
            Phase.WAIT_AREA: f"holding the {part}, waiting to hear where you want it",
            Phase.CARRY: f"bringing the {part} to {where}",
            Phase.PLACE: f"putting the {part} down on {where}",
            Phase.RETREAT: f"moving back from {where}",
            Phase.HOME: "going home: every part is delivered",
            Phase.DONE: f"done: all {len(self.scenario.steps)} parts are delivered",
        }[self.phase]
        if self.hold == Hold.STOP:
            text += ", stopped until you say go"
        elif self.hold in (Hold.PAUSE, Hold.WAIT_COMMAND):
            text += ", paused until you say go"
        elif self.hold == Hold.WAIT_TIME and self.hold_until_s is not None:
            text += f", waiting {max(0.0, self.hold_until_s - self._now_s):.0f} more seconds"
        elif self.hold == Hold.BLOCKED:
            text += ", waiting until the way is clear"
        elif self._slow_since_s is not None:
            text += ", slowed down because someone is close"
        return text

    def status(self) -> dict[str, Any]:
        step = self.current_step
        return {
            "phase": self.phase.value,
            "step": self.step_index,
            "steps": len(self.scenario.steps),
            "part": step.part if step else None,
            "bin": step.bin if step else None,
            "area": self.destinations.get(self.step_index),
            "hold": self.hold.value if self.hold else None,
            "trajectory_id": self.motion.trajectory_id if self.motion else None,
            "doing": self.describe(),
            "waiting_for": self.waiting_for_operator(),
        }

    # ------------------------------------------------------------------ inputs
    def start(self, view: RobotView) -> None:
        """Start the task (as START_EXPERIMENT does)."""
        self._now_s = view.now_s
        if self.phase != Phase.WAITING_START:
            return
        self.started_s = view.now_s
        self._note("phase", "task started")
        self._begin_step(view)

    def on_fused(self, command: FusedCommand, view: RobotView) -> None:
        """Apply one fused command (the table of the module docstring)."""
        self._now_s = view.now_s
        cid = FusedId(command.command)
        self._note("command", cid.name, area=command.area, wait_s=command.wait_time_s)
        handler = _HANDLERS.get(cid)
        if handler is not None:
            handler(self, command, view)

    def on_loop_event(self, event: LoopEvent, view: RobotView) -> None:
        """Follow the loop: trajectory started / done, stopped or paused from elsewhere, faults, rejections."""
        self._now_s = view.now_s
        m = self.motion
        tid = event.data.get("trajectory_id") if isinstance(event.data, dict) else None
        if event.kind == "rejected" and m is not None and not m.started and not m.pending \
                and event.data.get("kind") == "path":  # fmt: skip
            self._note("error", f"the loop rejected motion {m.name}: {event.text}")
            m.pending = True
            self._enter_hold(Hold.FAULT, view, send=False)
            return
        if event.kind not in ("state", "command"):
            return
        if m is not None and tid == m.trajectory_id:
            m.started = True
        state = event.state
        if m is None or not m.started or m.pending:
            return
        if event.kind == "state" and state == "idle" and tid == m.trajectory_id and "done" in event.text:
            self._motion_done(view)
        elif state == "stopping":
            m.pending = True
            if self.hold != Hold.STOP:
                self._enter_hold(Hold.STOP, view, send=False)
        elif state == "paused" and self.hold is None:
            self._enter_hold(Hold.PAUSE, view, send=False)
        elif state == "fault":
            m.pending = True
            self._enter_hold(Hold.FAULT, view, send=False)

    def on_warning(self, warning: PredictorWarning, view: RobotView) -> None:
        """A forecast slowdown for one of our motions: ask the operator to make room (dialogue only)."""
        self._now_s = view.now_s
        self._note("warning", warning.text or "predicted slowdown", trajectory_id=warning.trajectory_id,
                   seconds_lost=warning.seconds_lost)
        current = self.motion.trajectory_id if self.motion is not None else None
        if not self.dialogue or warning.trajectory_id in self._warned or warning.trajectory_id != current:
            return
        self._warned.add(warning.trajectory_id)
        self._open_prompts.add(f"trajectory:{warning.trajectory_id}")
        self._emit(warning, "prompt", "MoveAway")

    def update(self, view: RobotView) -> None:
        """Timers: dwells, the hand-over timeout, WAIT_TIME, the blocked check and prompt."""
        self._now_s = now = view.now_s
        if self.hold == Hold.WAIT_TIME and self.hold_until_s is not None and now >= self.hold_until_s:
            self._release(view, "the wait is over")
        if self.hold == Hold.BLOCKED and now >= self._next_clear_check_s:
            self._next_clear_check_s = now + self.task.clear_check_s
            if self._way_clear(view):
                self._release(view, "the way is clear")
        if self.hold == Hold.FAULT and view.loop_state == "idle":
            self._release(view, "the loop runs again")
        if self.hold is None and self._dwell_until_s is not None and now >= self._dwell_until_s:
            self._dwell_until_s = None
            self._dwell_done(view)
        if self.phase == Phase.WAIT_AREA and now - self._phase_since_s >= self.task.handover_timeout_s:
            self._ask_where()
        self._watch_slowdown(view)

    # ------------------------------------------------------------------ the sequence
    def _begin_step(self, view: RobotView) -> None:
        step = self.current_step
        if step is None:
            self._set_phase(Phase.HOME, view)
            self._move("home", [self.poses.home_rad], view)
            return
        self.has_part = False
        self._set_phase(Phase.TO_BIN, view)
        self._move("to_bin", [self.poses.above(step.bin), self.poses.at(step.bin)], view)

    def _motion_done(self, view: RobotView) -> None:
        m = self.motion
        self.motion = None
        self._slow_since_s = None
        self._cancel(f"trajectory:{m.trajectory_id}")
        self._cancel(f"task:blocked:{m.trajectory_id}")
        self._note("motion", f"{m.name} done", trajectory_id=m.trajectory_id)
        if self.hold == Hold.BLOCKED:
            self.hold = None  # it got through: the way was clear after all
        if m.name == "to_bin" or m.name == "retry":
            self._set_phase(Phase.GRASP, view)
            self._dwell_until_s = view.now_s + self.task.grasp_s
        elif m.name == "lift":
            self._set_phase(Phase.WAIT_AREA if self.has_part else Phase.MISSING, view)
            if self.has_part:
                self._maybe_carry(view)
            else:
                self._report_missing(view)
        elif m.name == "carry":
            self._set_phase(Phase.PLACE, view)
            self._dwell_until_s = view.now_s + self.task.place_s
        elif m.name == "retreat":
            self.step_index += 1
            self._begin_step(view)
        elif m.name == "home":
            self._set_phase(Phase.DONE, view)
            self.finished_s = view.now_s
            self._note("phase", "task finished")

    def _dwell_done(self, view: RobotView) -> None:
        step = self.current_step
        if self.phase == Phase.GRASP:
            self.has_part = bool(self.parts.take(step.bin, step.part))
            self._note("phase", "grasped" if self.has_part else "part missing", part=step.part, bin=step.bin)
            area = self.destinations.get(self.step_index)
            if self.has_part and area is not None:
                self._set_phase(Phase.CARRY, view)
                self._move("carry", [self.poses.above(step.bin), self.poses.above(area), self.poses.at(area)], view)
            else:
                self._set_phase(Phase.TO_BIN, view)  # still on the way: up out of the bin
                self._move("lift", [self.poses.above(step.bin)], view)
        elif self.phase == Phase.PLACE:
            area = self.destinations[self.step_index]
            self.parts.placed(step.part, area, view.now_s)
            self.has_part = False
            self._note("phase", "placed", part=step.part, area=area)
            self._set_phase(Phase.RETREAT, view)
            self._move("retreat", [self.poses.above(area)], view)

    def _maybe_carry(self, view: RobotView) -> None:
        area = self.destinations.get(self.step_index)
        if area is None:
            return
        self._cancel(f"task:where:{self.step_index}")
        self._set_phase(Phase.CARRY, view)
        self._move("carry", [self.poses.above(area), self.poses.at(area)], view)

    def _report_missing(self, view: RobotView) -> None:
        step = self.current_step
        self._note("phase", f"{step.part} missing from {step.bin}")
        if self.dialogue:
            self._ask(f"task:missing:{self.step_index}",
                      talk.missing_part(self.step_index, step.part, step.bin, self.task.missing_expires_s))

    def _retry_grasp(self, view: RobotView) -> None:
        if self.phase != Phase.MISSING:
            return
        self._cancel(f"task:missing:{self.step_index}")
        step = self.current_step
        self._set_phase(Phase.TO_BIN, view)
        self._move("retry", [self.poses.at(step.bin)], view)

    # ------------------------------------------------------------------ motions
    def _move(self, name: str, targets: list[np.ndarray], view: RobotView) -> None:
        """Send a motion; during a stop, pause or wait it is kept and sent when the hold is released."""
        tid = self._next_tid
        self._next_tid += 1
        old = self.motion
        if old is not None:
            self._cancel(f"trajectory:{old.trajectory_id}")
            self._cancel(f"task:blocked:{old.trajectory_id}")
        held = self.hold is not None and self.hold != Hold.BLOCKED
        start = np.asarray(view.q_rad, dtype=float).copy()
        self.motion = Motion(name, start, self._short_way(start, targets), tid, view.now_s, pending=held)
        self._slow_since_s = None
        if held:
            if old is not None and not old.pending and view.loop_state in ("moving", "paused"):
                self._send("stop", detail=f"{old.name} replaced during a hold")  # the old one must not go on
            self._note("motion", f"{name} waits for the hold to end", trajectory_id=tid)
            return
        self._send("path", waypoints=self.motion.targets, trajectory_id=tid, detail=name)
        self._note("motion", f"{name} sent", trajectory_id=tid)

    def _short_way(self, start: np.ndarray, targets: list[np.ndarray]) -> list[np.ndarray]:
        """Each target's base angle as the 2π-equivalent nearest the previous one (inside the limits):
        the base turns the short way (poses are computed once, the robot may come from anywhere)."""
        lo, hi = float(self._limits.q_min_rad[0]), float(self._limits.q_max_rad[0])
        out, prev = [], float(start[0])
        for target in targets:
            t = np.asarray(target, dtype=float).copy()
            options = [t[0] + k * 2.0 * math.pi for k in (-2, -1, 0, 1, 2)]
            inside = [x for x in options if lo + LIMIT_MARGIN_RAD <= x <= hi - LIMIT_MARGIN_RAD]
            options = inside or [x for x in options if lo <= x <= hi] or [t[0]]
            t[0] = min(options, key=lambda x: abs(x - prev))
            out.append(t)
            prev = float(t[0])
        return out

    def _resend_rest(self, view: RobotView, targets: list[np.ndarray] | None = None) -> None:
        """Plan the rest of the current motion again from where the robot is (after a stop)."""
        m = self.motion
        if m is None:
            return
        rest = targets if targets is not None else remaining_waypoints(view.q_rad, m.start_rad, m.targets)
        replanned = m.replanned
        self._move(m.name, rest, view)
        self.motion.replanned = replanned
        if not self.motion.pending and view.loop_state == "paused":
            self._send("resume", detail="the new path replaces the paused one")

    def _send(self, kind: str, waypoints=None, trajectory_id: int | None = None, detail: str = "") -> None:
        wp = tuple(tuple(float(x) for x in w) for w in (waypoints or ()))
        self._send_loop(LoopCommand(kind, self._now_s, source=SOURCE, waypoints_rad=wp, trajectory_id=trajectory_id,
                                    detail=detail))

    # ------------------------------------------------------------------ holds
    def _enter_hold(self, hold: Hold, view: RobotView, send: bool = True, until_s: float | None = None) -> None:
        if send:
            if hold == Hold.STOP and view.loop_state in ("moving", "paused"):
                self._send("stop", detail="operator stop")
                if self.motion is not None:
                    self.motion.pending = True
            elif hold not in (Hold.STOP, Hold.BLOCKED) and view.loop_state == "moving":
                self._send("pause", detail=f"task hold: {hold.value}")
        if self.hold == Hold.STOP and hold != Hold.STOP:
            hold = Hold.STOP  # a stopped motion stays stopped: only a go re-plans it
        self.hold, self.hold_until_s = hold, until_s
        self._note("hold", hold.value, until_s=until_s)

    def _release(self, view: RobotView, why: str) -> None:
        hold = self.hold
        if hold is None:
            return
        self.hold, self.hold_until_s = None, None
        self._note("release", f"{hold.value}: {why}")
        m = self.motion
        if m is not None and m.pending:
            self._resend_rest(view)
        elif view.loop_state == "paused":
            self._send("resume", detail=f"released: {why}")
        elif m is None and self.phase == Phase.WAIT_AREA:
            self._maybe_carry(view)
        elif m is None and self.phase == Phase.MISSING:
            self._retry_grasp(view)

    def _way_clear(self, view: RobotView) -> bool:
        m = self.motion
        if m is None or view.human is None:
            return view.human is not None
        occ = self._occupancy(view)
        rest = remaining_waypoints(view.q_rad, m.start_rad, m.targets)
        prev = np.asarray(view.q_rad, dtype=float)
        for target in rest:
            if not self.replanner.segment_clear(prev, target, occ, start_bound_m=0.0)[0]:
                return False
            prev = target
        return True

    def _occupancy(self, view: RobotView) -> Occupancy:
        if view.human is None:
            return Occupancy.none()
        return Occupancy.from_human(view.human, self.task.replan_horizon_s, 0.25, self.task.replan_max_speed_m_s)

    def _watch_slowdown(self, view: RobotView) -> None:
        m = self.motion
        moving = m is not None and m.started and not m.pending and view.loop_state == "moving" and self.hold is None
        if not moving or view.alpha >= self.task.blocked_alpha:
            self._slow_since_s = None
            return
        if self._slow_since_s is None:
            self._slow_since_s = view.now_s
            return
        if self.dialogue and view.now_s - self._slow_since_s >= self.task.blocked_prompt_s:
            tid = m.trajectory_id
            if f"trajectory:{tid}" in self._open_prompts:
                return  # the predictor's "can you move?" is still open for this motion
            self._ask(f"task:blocked:{tid}", talk.blocked(tid, self.task.prompt_expires_s))

    # ------------------------------------------------------------------ re-planning
    def replan(self, view: RobotView, why: str) -> ReplanResult | None:
        """Re-plan the rest of the current motion around the person; None when no motion is under way."""
        m = self.motion
        if m is None:
            self._say("I'm not moving right now, so there is nothing to re-plan.")
            return None
        rest = remaining_waypoints(view.q_rad, m.start_rad, m.targets)
        result = self.replanner.plan(view.q_rad, rest, self._occupancy(view))
        self._note("replan", result.reason, found=result.found, direct=result.direct, vias=result.vias,
                   clearance_m=result.min_clearance_m, why=why)
        if result.found and not result.direct:
            m.replanned += 1
            self.hold, self.hold_until_s = None, None
            self._resend_rest(view, [np.asarray(w) for w in result.waypoints_rad])
            self._say("I found another way around you.")
        elif result.found:
            self._say("My way is clear now; I'll go on once I'm sure.")
            if self.hold == Hold.BLOCKED:
                self._release(view, "the planned path is clear")
            else:
                self._send("recheck", detail="re-plan: the planned path is clear")
        else:
            self._say("I can't find a way around you. I'll wait until the way is clear.")
            self._enter_hold(Hold.BLOCKED, view)  # the loop keeps the path: SSM holds it until the way clears
            self._next_clear_check_s = view.now_s + self.task.clear_check_s
        return result

    # ------------------------------------------------------------------ destinations
    def set_destination(self, area: str | None, view: RobotView, how: str) -> None:
        if area is None:
            if self.dialogue and self.current_step is not None:
                self._asked.discard(f"task:where:{self.step_index}")  # asked for: ask (again)
                self._ask_where()
            else:
                self._say("Where shall I put it? Say an area, or point at it.")
            return
        if area not in self.task.areas:
            names = ", ".join(self.scenario.areas)
            self._say(f"I don't know an area called {area}. I can use: {names}.")
            self._note("error", f"unknown area {area!r}")
            return
        if self.phase in (Phase.PLACE, Phase.RETREAT):
            index = self.step_index + 1  # this part is down already: the order is for the next one
        else:
            index = self.step_index
        if index >= len(self.scenario.steps):
            return
        previous = self.destinations.get(index)
        self.destinations[index] = area
        self._note("phase", f"part {index} goes to {area} ({how})", step=index, area=area)
        if index != self.step_index:
            return
        self._cancel(f"task:where:{index}")
        if self.phase == Phase.WAIT_AREA and self.motion is None:
            self._maybe_carry(view)
        elif self.phase == Phase.CARRY and previous != area and self.motion is not None:
            self._move("carry", [self.poses.above(area), self.poses.at(area)], view)  # re-targeted

    # ------------------------------------------------------------------ helpers
    def _set_phase(self, phase: Phase, view: RobotView) -> None:
        if phase != self.phase:
            self.phase = phase
            self._phase_since_s = view.now_s
            self._note("phase", phase.value)

    def _ask(self, correlation_id: str, event: dict[str, Any]) -> None:
        if not self.dialogue or correlation_id in self._asked:
            return
        self._asked.add(correlation_id)
        self._open_prompts.add(correlation_id)
        self._emit(event, "prompt", correlation_id)

    def _ask_where(self) -> None:
        step = self.current_step
        if step is not None:
            event = talk.where_to_put(self.step_index, step.part, self.scenario.areas, self.task.prompt_expires_s)
            self._ask(f"task:where:{self.step_index}", event)

    def _cancel(self, correlation_id: str) -> None:
        if correlation_id in self._open_prompts:
            self._open_prompts.discard(correlation_id)
            self._emit(talk.cancel(correlation_id), "cancel", correlation_id)

    def _say(self, text: str) -> None:
        """An announcement (no answer expected); like the questions, only with ``task.dialogue``."""
        if not self.dialogue:
            self._note("say", f"(not said: no dialogue) {text}")
            return
        self._emit(talk.say(text), "say", text)

    def _emit(self, event: Any, kind: str, text: str) -> None:
        self._note(kind, text)
        try:
            self._robot_event(event)
        except Exception:  # the dialogue side must never stop the task
            log.exception("robot event could not be sent: %s", text)

    def _note(self, kind: str, text: str, **data: Any) -> None:
        self.log.append(TaskEvent(self._now_s, kind, text, {k: v for k, v in data.items() if v is not None}))


# ---------------------------------------------------------------------- the command table
def _place(task: TaskLayer, command: FusedCommand, view: RobotView) -> None:
    how = "pointed at" if command.command == FusedId.PLACE_OBJECT_POINT_AT else "said"
    task.set_destination(command.area, view, how)


def _point_at(task: TaskLayer, command: FusedCommand, view: RobotView) -> None:
    task.last_pointed_area = command.area


def _stop(task: TaskLayer, command: FusedCommand, view: RobotView) -> None:
    task._enter_hold(Hold.STOP, view)


def _pause(task: TaskLayer, command: FusedCommand, view: RobotView) -> None:
    task._enter_hold(Hold.PAUSE, view)


def _start(task: TaskLayer, command: FusedCommand, view: RobotView) -> None:
    if task.phase == Phase.WAITING_START:
        task.start(view)
    else:
        _go(task, command, view)


def _moved(task: TaskLayer, command: FusedCommand, view: RobotView) -> None:
    if task.hold in RELEASED_BY[FusedId(command.command)]:
        task._release(view, f"operator: {FusedId(command.command).name}")
    if command.command == FusedId.OBJECT_MOVED and task.phase == Phase.MISSING:
        task._retry_grasp(view)


def _cant_move(task: TaskLayer, command: FusedCommand, view: RobotView) -> None:
    task.replan(view, FusedId(command.command).name)


def _wait_command(task: TaskLayer, command: FusedCommand, view: RobotView) -> None:
    task._enter_hold(Hold.WAIT_COMMAND, view)


def _go(task: TaskLayer, command: FusedCommand, view: RobotView) -> None:
    if task.hold is not None:
        task._release(view, f"operator: {FusedId(command.command).name}")
    elif task.phase == Phase.MISSING:
        task._retry_grasp(view)


def _wait_time(task: TaskLayer, command: FusedCommand, view: RobotView) -> None:
    seconds = command.wait_time_s
    if seconds is None or not math.isfinite(seconds) or seconds <= 0:
        task._say("How long shall I wait? Say for example: wait thirty seconds.")
        return
    task._enter_hold(Hold.WAIT_TIME, view, until_s=view.now_s + float(seconds))


_HANDLERS: dict[FusedId, Callable[[TaskLayer, FusedCommand, RobotView], None]] = {
    FusedId.PLACE_OBJECT_GIVEN_AREA: _place,
    FusedId.PLACE_OBJECT_GIVEN_AREA_POINT_AT: _place,
    FusedId.PLACE_OBJECT_POINT_AT: _place,
    FusedId.POINT_AT: _point_at,
    FusedId.STOP: _stop,
    FusedId.PAUSE: _pause,
    FusedId.START_EXPERIMENT: _start,
    FusedId.OBJECT_MOVED: _moved,
    FusedId.USER_MOVED: _moved,
    FusedId.USER_CANT_MOVE: _cant_move,
    FusedId.REPLAN_TRAJECTORY: _cant_move,
    FusedId.WAIT_FOR_COMMAND: _wait_command,
    FusedId.CAN_GO: _go,
    FusedId.WAIT_TIME: _wait_time,
}


def _spoken(name: str) -> str:
    return name.replace("_", " ")
