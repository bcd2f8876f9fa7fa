"""One run of the experiment: the whole cell in one process, in virtual time.

The parts are the ones ``cellctl run`` uses, joined as on a cell, with the in-process simulator
as the robot and :mod:`sim_backend.participant` as the operator:

    participant ──voice──► POST /alexa (voice API, local mode) ─► dialogue ─► voice inputs ─┐
        │      └─gesture─► landmark frames ─► GestureRecognizer (LSTM) ─► gesture events ───┤
        │                                                                                    ▼
        │ body (capsules)                       task layer ◄── fused commands ◄── FusionService
        ▼                                           │ paths, stop/pause/resume
    HumanState ─────────────► ControlLoop (SafetyScaler) ─► InProcessBackend (SimArm)
                                  │ snapshots                    ▲ the robot's clock
                                  ▼                              │
                           PredictorService ──warnings──► task layer ──prompts──► voice API ─► participant hears

Every tick is one ``ControlLoop.tick()`` + ``after_tick()`` (the loop's own code, with the real
safety evaluation); every ``experiment.step_s`` of robot time the rest runs once: the
participant, the voice API's robot-event poll, fusion's time manager, the task layer's timers.
All clocks are the robot's virtual clock (the voice API gets it as Unix time from an epoch).

Modes: **baseline** — safety as the low-level layer, no predictor, no robot-initiated dialogue
(``task.dialogue = false``; fusion's "Did you mean ...?" stays: it answers the operator's own
command). **proposed** — the predictor runs on the loop's snapshots and the task layer asks.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cellctl.cell_link import LocalCellLink
from cellctl.config import CellConfig
from cellctl.control.state_machine import LoopState
from cellctl.messages import FusedCommand, LoopCommand, PredictorWarning
from cellctl.task.layer import Hold, Phase, RobotView, TaskLayer
from cellctl.task.scenario import BinInventory, Scenario

log = logging.getLogger("cellctl.experiment")
MODES = ("baseline", "proposed")
EPOCH_UNIX_S = 1_767_225_600.0  # 2026-01-01T00:00:00Z: virtual time 0 for the voice API's Unix clock
TOKEN = "experiment-participant-token-0001"


def run_config(config: CellConfig, mode: str, control_period_s: float | None = None) -> CellConfig:
    """The cell's configuration for one run: the experiment's control period, the mode's switches.

    Also: the predictor's virtual step equals the control period (the forecast integrates as the
    loop does), and the voice API's rate limit is lifted (the simulated person's requests arrive
    at wall-clock speed, many times faster than a person speaks).
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    period = float(control_period_s if control_period_s is not None else config.experiment.control_period_s)
    return dataclasses.replace(
        config,
        ssm=dataclasses.replace(config.ssm, t_ctrl_s=period),
        predictor=dataclasses.replace(config.predictor, enabled=mode == "proposed", t_sim_s=period),
        task=dataclasses.replace(config.task, dialogue=mode == "proposed"),
        voice=dataclasses.replace(config.voice, mode="local", rate_limit_per_s=100_000.0, rate_burst=1_000_000,
                                  notifier_url="", audit_log_path=""),
    )


@dataclass
class Metrics:
    """Per-tick accounting (robot time). Definitions in docs/experiment.md."""

    alpha_down: float
    downtime_s: float = 0.0
    downtime_safety_s: float = 0.0
    downtime_held_s: float = 0.0
    waiting_input_s: float = 0.0
    moving_s: float = 0.0
    alpha_sum_s: float = 0.0
    protective_stop_s: float = 0.0

    def tick(self, dt: float, task: TaskLayer, loop_state: LoopState, alpha: float, protective: bool) -> None:
        m = task.motion
        if task.phase in (Phase.WAIT_AREA, Phase.MISSING):
            self.waiting_input_s += dt
        if m is None or task.phase not in (Phase.TO_BIN, Phase.CARRY, Phase.RETREAT, Phase.HOME):
            return
        if not (m.started or m.pending):
            return  # sent, not yet taken by the loop (its next tick)
        if loop_state == LoopState.IDLE and not m.pending:
            return  # just ended: the task layer hears of it at its next step
        self.moving_s += dt
        if loop_state == LoopState.MOVING:
            self.alpha_sum_s += alpha * dt
        if protective:
            self.protective_stop_s += dt
        held = m.pending or (task.hold is not None and task.hold != Hold.BLOCKED) or loop_state != LoopState.MOVING
        if held:
            self.downtime_s += dt
            self.downtime_held_s += dt
        elif alpha < self.alpha_down:
            self.downtime_s += dt
            self.downtime_safety_s += dt


class _Sink:
    """A ``put()`` target for the loop's event and snapshot outputs (in-process, no shared memory)."""

    def __init__(self, on_put=None) -> None:
        self.items: list[Any] = []
        self.on_put = on_put

    def put(self, item: Any) -> bool:
        if self.on_put is not None:
            self.on_put(item)
        else:
            self.items.append(item)
        return True

    def take(self) -> list[Any]:
        items, self.items = self.items, []
        return items


class ExperimentLink(LocalCellLink):
    """The voice API's view of the cell: loop commands to the loop, inputs to fusion, status from the task."""

    def __init__(self, cell: VirtualCell) -> None:
        super().__init__()
        self.cell = cell

    def status(self) -> dict[str, Any]:
        cell = self.cell
        loop = cell.loop
        task = cell.task.status()
        return {
            "robot": {"state": task["doing"]},
            "safety": {"alpha": float(loop.alpha), "limited_by": loop.limited_by},
            "loop": {"state": loop.loop_state.name.lower()},
            "task": task,
        }

    def send_loop_command(self, command: LoopCommand) -> None:
        super().send_loop_command(command)
        self.cell.loop.submit(command)

    def send_voice_input(self, voice) -> None:
        super().send_voice_input(voice)
        self.cell.fusion.submit(voice)

    def send_gesture_event(self, gesture) -> None:
        super().send_gesture_event(gesture)
        self.cell.fusion.submit(gesture)


@dataclass
class RunResult:
    participant: int
    mode: str
    order: int
    completed: bool
    exec_time_s: float
    downtime_s: float
    downtime_safety_s: float
    downtime_held_s: float
    waiting_input_s: float
    robot_motion_s: float
    mean_alpha_in_motion: float
    protective_stop_s: float
    robot_done_s: float
    operator_done_s: float
    warnings: int
    prompts: int
    prompts_answered: int
    move_questions: int
    replans: int
    replans_found: int
    stops: int
    holds: int
    made_room: int
    complied: int
    declined: int
    noticed: int
    intrusions: int
    missing_parts: int
    utterances: int
    gestures: int
    gesture_events: int
    fused_commands: int
    clarifications: int
    ticks: int
    virtual_s: float
    wall_s: float
    error: str = ""
    extra: dict = field(default_factory=dict)

    def as_row(self) -> dict[str, Any]:
        row = dataclasses.asdict(self)
        row.pop("extra")
        return row


class VirtualCell:
    """The cell of one run (see the module docstring); :meth:`run` plays it to the end."""

    def __init__(self, config: CellConfig, mode: str, participant_params, plans, *, seed: int, order: int = 0,
                 gesture_model=None, fusion_classifier=None, progress=None) -> None:  # fmt: skip
        from fastapi.testclient import TestClient

        from cellctl.fusion.service import FusionService
        from cellctl.gestures.recognizer import GestureRecognizer
        from cellctl.gestures.synthetic import Scene
        from cellctl.loop import model_from_config
        from cellctl.voice_api.app import create_app
        from sim_backend.participant import AlexaChannel, GestureChannel, Participant

        self.mode = mode
        self.order = order
        self.config = cfg = run_config(config, mode)
        self.params = participant_params
        self.plans = plans
        self.progress = progress
        self.model = model = model_from_config(cfg)
        self.scenario = Scenario.from_config(cfg)
        self.inventory = BinInventory.full(self.scenario)
        for plan, step in zip(plans, self.scenario.steps, strict=False):
            if plan.missing:
                self.inventory.stock[(step.bin, step.part)] -= 1  # not there when the robot first looks
        self.home_rad = np.asarray(cfg.loop.poses_rad[cfg.task.home_pose], dtype=float)
        self.events = _Sink()
        self.warnings: collections.deque[PredictorWarning] = collections.deque()
        self.predictor = None
        snapshots = None
        if mode == "proposed":
            from cellctl.predictor import PredictorService

            self.predictor = PredictorService(cfg, model)
            snapshots = _Sink(self._on_snapshot)
        self.clock_s = 0.0
        self.link = ExperimentLink(self)
        self.app = create_app(cfg, self.link, tokens={TOKEN: {"operator"}}, clock=self._unix, monotonic=self._now,
                              start_poller=False, environ={}, audit_log_path="")  # fmt: skip
        self.client = TestClient(self.app, base_url="http://127.0.0.1")
        self.voice = self.app.state.voice
        kwargs = {"known_areas": tuple(cfg.task.areas), "clock": self._now}
        if fusion_classifier is not None:
            self.fusion = FusionService(fusion_classifier, cfg.fusion, on_fused=self._on_fused,
                                        on_prompt=self.link.push_robot_event, **kwargs)  # fmt: skip
        else:
            self.fusion = FusionService.from_config(cfg, on_fused=self._on_fused, on_prompt=self.link.push_robot_event,
                                                    **kwargs)  # fmt: skip
        recognizer = GestureRecognizer.from_config(cfg, model=gesture_model)
        self._fused: collections.deque[FusedCommand] = collections.deque()
        self.task = TaskLayer(cfg, model, self._submit, self.link.push_robot_event, parts=self.inventory,
                              dialogue=mode == "proposed")  # fmt: skip
        # the operator: body, voice and gestures; created last, at the loop's start time
        self._kin = model.workspace()
        self.loop = None
        self.metrics = Metrics(cfg.experiment.alpha_down)
        t0 = self.clock_s = self._start_robot(cfg)
        voice = AlexaChannel(self.client, TOKEN, self._unix, manager=self.voice.manager,
                             session=f"amzn1.echo-api.session.p{participant_params.participant}-{mode}")
        gestures = GestureChannel(recognizer, Scene.from_config(cfg), self.link.send_gesture_event,
                                  seed=seed * 1000 + participant_params.participant)
        steps = self.scenario.steps
        self.participant = Participant(
            participant_params, plans, t0_s=t0, areas={k: tuple(v) for k, v in cfg.task.areas.items()},
            bins={k: tuple(v) for k, v in cfg.task.bins.items()},
            parts=[s.part for s in steps], part_bins=[s.bin for s in steps], inventory=self.inventory,
            voice=voice, gestures=gestures, rate_hz=cfg.human.sim_rate_hz, seed=seed, mode=mode,
        )  # fmt: skip
        self.loop = self._make_loop(cfg, snapshots)

    # ------------------------------------------------------------------ the robot (overridden for real time)
    def _start_robot(self, cfg: CellConfig) -> float:
        """Create the robot; returns the clock's value now (virtual: the simulated controller's time)."""
        from sim_backend.inprocess import InProcessBackend

        self.backend = InProcessBackend.from_config(cfg, q0_rad=self.home_rad, tcp_pose=False)
        self.period_s = float(self.backend.period_s)
        return float(self.backend.arm.time_s)

    def _make_loop(self, cfg: CellConfig, snapshots):
        from cellctl.testing.scenes import make_loop

        return make_loop(cfg, self.backend, self.participant.source, events=self.events, snapshots=snapshots)

    def _close_robot(self) -> None:
        self.backend.close()

    # ------------------------------------------------------------------ clocks and sinks
    def _now(self) -> float:
        return self.clock_s

    def _unix(self) -> float:
        return EPOCH_UNIX_S + self.clock_s

    def _submit(self, command: LoopCommand) -> None:
        self.loop.submit(command)

    def _on_snapshot(self, snapshot) -> None:
        warning = self.predictor.on_snapshot(snapshot)
        if warning is not None:
            self.warnings.append(warning)

    def _on_fused(self, command: FusedCommand) -> None:
        self.link.fused.append(command)
        self._fused.append(command)

    def view(self) -> RobotView:
        loop = self.loop
        state = loop.state
        q = np.asarray(state.q_rad, dtype=float) if state is not None else self.task.poses.home_rad
        tracker = loop.tracker
        return RobotView(loop.now_s, q, loop.loop_state.name.lower(), float(loop.alpha),
                         tracker.trajectory_id if tracker else None, loop.human if loop.human_reason is None else None,
                         loop.limited_by)  # fmt: skip

    # ------------------------------------------------------------------ the run
    def run(self, max_s: float | None = None) -> RunResult:
        from sim_backend.participant import CellView

        cfg = self.config
        loop, task, participant = self.loop, self.task, self.participant
        period = self.period_s
        every = max(1, round(cfg.experiment.step_s / period))
        limit_s = float(max_s if max_s is not None else cfg.experiment.max_run_s)
        wall0 = time.perf_counter()
        t_start = None
        ticks = 0
        error = ""
        next_progress = 10.0
        try:
            while True:
                loop.tick()
                loop.after_tick()
                ticks += 1
                self.clock_s = loop.now_s
                scaling = loop.scaling
                protective = bool(scaling.protective_stop) if scaling is not None else False
                self.metrics.tick(period, task, loop.loop_state, float(loop.alpha), protective)
                if ticks % every:
                    continue
                view = self.view()
                for event in self.events.take():
                    task.on_loop_event(event, view)
                while self.warnings:
                    task.on_warning(self.warnings.popleft(), view)
                self.fusion.step(view.now_s)
                while self._fused:
                    task.on_fused(self._fused.popleft(), self.view())
                task.update(self.view())
                self.voice.poll_once()
                participant.step(self._cell_view(CellView))
                if t_start is None and task.started_s is not None:
                    t_start = task.started_s
                elapsed = loop.now_s - (t_start if t_start is not None else participant.t0_s)
                if self.progress is not None and elapsed >= next_progress:
                    next_progress += 10.0
                    self.progress(elapsed)
                if task.done and participant.finished_s is not None:
                    break
                if loop.loop_state == LoopState.FAULT:
                    error = f"robot fault: {loop.sm.reason} (phase {task.phase.value})"
                    break
                if elapsed > limit_s:
                    error = f"not finished after {limit_s:.0f} s of virtual time (phase {task.phase.value})"
                    break
        except Exception as exc:  # noqa: BLE001 - one broken run is reported, the experiment goes on
            log.exception("run failed")
            error = f"{type(exc).__name__}: {exc}"
        finally:
            self._close_robot()
            self.client.close()
        return self._result(ticks, time.perf_counter() - wall0, t_start, error)

    def _cell_view(self, cls):
        loop = self.loop
        state = loop.state
        tcp = self._kin.tcp_pose(np.asarray(state.q_rad))[:3, 3] if state is not None else None
        scaling = loop.scaling
        sep = float(scaling.min_separation_m) if scaling is not None and math.isfinite(scaling.min_separation_m) \
            else math.inf  # fmt: skip
        return cls(loop.now_s, self.task.status(), loop.loop_state.name.lower(), float(loop.alpha), sep, tcp,
                   {k: list(v) for k, v in self.inventory.on_table.items()})

    def _result(self, ticks: int, wall_s: float, t_start: float | None, error: str) -> RunResult:
        task, p, m = self.task, self.participant, self.metrics
        completed = not error and task.done and p.finished_s is not None and t_start is not None
        robot_done = (task.finished_s - t_start) if task.finished_s is not None and t_start is not None else math.nan
        operator_done = (p.finished_s - t_start) if p.finished_s is not None and t_start is not None else math.nan
        exec_s = max(robot_done, operator_done) if completed else math.nan
        kinds = collections.Counter(e.kind for e in task.log)
        replans = [e for e in task.log if e.kind == "replan"]
        prompts = [pr for pr in self.voice.manager.list_prompts() if pr.spec.source != "rest"]
        fused = list(self.link.fused)
        gestures = p.gestures
        return RunResult(
            participant=self.params.participant, mode=self.mode, order=self.order, completed=completed,
            exec_time_s=exec_s, downtime_s=m.downtime_s, downtime_safety_s=m.downtime_safety_s,
            downtime_held_s=m.downtime_held_s, waiting_input_s=m.waiting_input_s, robot_motion_s=m.moving_s,
            mean_alpha_in_motion=m.alpha_sum_s / m.moving_s if m.moving_s > 0 else math.nan,
            protective_stop_s=m.protective_stop_s, robot_done_s=robot_done, operator_done_s=operator_done,
            warnings=self.predictor.stats.warnings if self.predictor is not None else 0,
            prompts=len(prompts), prompts_answered=sum(pr.state.value == "answered" for pr in prompts),
            move_questions=sum(pr.spec.dialog in ("MoveAway", "RobotStoppedScaling") for pr in prompts),
            replans=len(replans), replans_found=sum(bool(e.data.get("found")) for e in replans),
            stops=sum(1 for e in task.log if e.kind == "hold" and e.text == Hold.STOP.value),
            holds=kinds["hold"], made_room=p.counters["made_room"], complied=p.counters["comply"],
            declined=p.counters["decline"], noticed=p.counters["notice"], intrusions=p.counters["intrude"],
            missing_parts=sum(plan.missing for plan in self.plans), utterances=len(p.voice.sent),
            gestures=len(gestures.performed) if gestures else 0, gesture_events=len(gestures.events) if gestures else 0,
            fused_commands=len(fused), clarifications=int(self.fusion.stats.get("prompts", 0)),
            ticks=ticks, virtual_s=ticks * self.period_s, wall_s=wall_s, error=error,
            extra={"predictor": self.predictor.stats.summary() if self.predictor is not None else None,
                   "voice_errors": p.voice.errors},
        )  # fmt: skip
