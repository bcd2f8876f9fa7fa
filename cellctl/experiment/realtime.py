"""``cellctl experiment --realtime``: one run of the same scenario in real time, over RTDE.

The control loop runs in its own process (:class:`cellctl.loop.LoopProcess`, as under
``cellctl run``) against ``cellctl sim`` — started here on ephemeral loopback ports, or the one
at ``--host`` (with the ``robot.*`` ports) — at the robot's own 2 ms. The participant's body is
published to the loop's human channel at 50 Hz from a thread; the participant, voice API,
fusion, gestures, task layer and predictor run in this process on the wall clock, reading the
loop through its telemetry, events and snapshot channels, writing to its mailbox. A demonstration
of the experiment's scenario on the real process layout; its figures are not part of the
statistics.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import multiprocessing
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from cellctl.config import CellConfig
from cellctl.control.state_machine import LoopState
from cellctl.experiment.cell import VirtualCell
from cellctl.messages import LoopCommand

log = logging.getLogger("cellctl.experiment")
HUMAN_RATE_HZ = 50.0
NICE = 10


def _simulator(config: CellConfig, q0_rad: tuple[float, ...], conn, stop) -> None:
    from sim_backend.server import SimServer

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s sim[%(process)d] %(levelname)s %(message)s")
    server = SimServer.from_config(config, rtde_port=0, dashboard_port=0, script_ports=(0, 0, 0),
                                   q0_rad=np.array(q0_rad))  # fmt: skip
    ports = server.start()
    try:
        conn.send(dataclasses.asdict(ports))
        stop.wait()
    finally:
        server.stop()


@dataclasses.dataclass
class _State:
    q_rad: np.ndarray


@dataclasses.dataclass
class _Tracker:
    trajectory_id: int


@dataclasses.dataclass
class _Scaling:
    min_separation_m: float
    protective_stop: bool


class ProcessLoop:
    """The loop process seen through the attributes the cell reads of an in-process ``ControlLoop``."""

    def __init__(self, proc, source) -> None:
        self.proc = proc
        self.reader = proc.reader()
        self.source = source
        self.now_s = time.monotonic()
        self.state: _State | None = None
        self.loop_state = LoopState.IDLE
        self.alpha, self.limited_by = 0.0, "start"
        self.tracker: _Tracker | None = None
        self.human, self.human_reason = None, "missing"
        self.scaling: _Scaling | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._publish, name="participant-body", daemon=True)

    def submit(self, command: LoopCommand) -> None:
        self.proc.send(command)

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)

    def _publish(self) -> None:
        period = 1.0 / HUMAN_RATE_HZ
        next_s = time.monotonic()
        while not self._stop.is_set():
            human = self.source.poll(time.monotonic())
            if human is not None:
                self.human = human
                self.proc.publish_human(human)
            next_s += period
            time.sleep(max(0.0, next_s - time.monotonic()))

    def refresh(self):
        """New telemetry rows; the attributes follow the newest."""
        rows = self.reader.read_new()
        self.now_s = time.monotonic()
        if len(rows):
            last = rows.data[-1]
            idx = rows.layout.index
            self.state = _State(np.array(rows.col("q")[-1]))
            self.loop_state = LoopState(int(last[idx["state"]]))
            self.alpha = float(last[idx["alpha"]])
            self.limited_by = self.reader.string(last[idx["limited_by"]])
            tid = last[idx["trajectory_id"]]
            self.tracker = _Tracker(int(tid)) if math.isfinite(tid) else None
            valid = bool(last[idx["human_valid"]])
            self.human_reason = None if valid else "invalid"
            self.scaling = _Scaling(float(last[idx["min_separation_m"]]), bool(last[idx["ssm_protective_stop"]]))
        return rows


class RealtimeCell(VirtualCell):
    """The experiment's cell with the loop in its own process against a simulator over RTDE."""

    def __init__(self, *args: Any, host: str | None = None, **kwargs: Any) -> None:
        self._host = host
        self._sim = self._sim_stop = None
        self.proc = None
        super().__init__(*args, **kwargs)

    def _start_robot(self, cfg: CellConfig) -> float:
        from cellctl.loop import LoopProcess

        options: dict[str, Any] = {}
        if self._host is None:
            ctx = multiprocessing.get_context("spawn")
            parent, child = ctx.Pipe()
            self._sim_stop = ctx.Event()
            self._sim = ctx.Process(target=_simulator, args=(cfg, tuple(self.home_rad), child, self._sim_stop),
                                    name="cellctl-sim", daemon=True)  # fmt: skip
            self._sim.start()
            if not parent.poll(60.0):
                raise RuntimeError("the simulator did not start within 60 s")
            ports = parent.recv()
            options = {"host": ports["host"], "rtde_port": ports["rtde"], "dashboard_port": ports["dashboard"],
                       "script_port": ports["secondary"]}  # fmt: skip
            print(f"simulated UR10e on {ports['host']}: RTDE {ports['rtde']}, Dashboard {ports['dashboard']}",
                  file=sys.stderr)  # fmt: skip
        else:
            options = {"host": self._host}
        self.proc = LoopProcess(cfg, "ur", options, human_source="channel", predictor=self.mode == "proposed")
        self.proc.start()
        try:  # this process (participant, dialogue, gestures, predictor) yields the CPU to the loop's
            os.nice(NICE)
        except OSError:
            pass
        self.period_s = float(cfg.ssm.t_ctrl_s)
        return time.monotonic()

    def _make_loop(self, cfg: CellConfig, snapshots):
        loop = ProcessLoop(self.proc, self.participant.source)
        loop.start()
        return loop

    def _close_robot(self) -> None:
        if self.loop is not None:
            self.loop.close()
        if self.proc is not None:
            self.proc.shutdown()
            self.proc.close()
        if self._sim is not None:
            self._sim_stop.set()
            self._sim.join(10.0)

    def run(self, max_s: float | None = None):
        from sim_backend.participant import CellView

        cfg = self.config
        loop, task, participant = self.loop, self.task, self.participant
        step_s = cfg.experiment.step_s
        limit_s = float(max_s if max_s is not None else cfg.experiment.max_run_s)
        wall0 = time.perf_counter()
        t_start, ticks, error = None, 0, ""
        next_step, next_status = time.monotonic(), time.monotonic() + 1.0
        try:
            while True:
                next_step += step_s
                time.sleep(max(0.0, next_step - time.monotonic()))
                rows = loop.refresh()
                self.clock_s = loop.now_s
                if len(rows):
                    idx = rows.layout.index
                    for row in rows.data:
                        self.metrics.tick(float(row[idx["dt_s"]]), task, LoopState(int(row[idx["state"]])),
                                          float(row[idx["alpha"]]), bool(row[idx["ssm_protective_stop"]]))
                    ticks += len(rows)
                view = self.view()
                for event in self.proc.poll_events():
                    task.on_loop_event(event, view)
                if self.predictor is not None and self.proc.channels.snapshots is not None:
                    snapshot = self.proc.channels.snapshots.poll_latest()
                    if snapshot is not None:
                        self._on_snapshot(snapshot)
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
                if time.monotonic() >= next_status:
                    next_status += 1.0
                    print(f"\r{loop.now_s - (t_start or loop.now_s):6.1f} s  {loop.loop_state.name.lower():<8} "
                          f"alpha {loop.alpha:4.2f}  {task.describe()[:70]:<70}", end="", file=sys.stderr,
                          flush=True)  # fmt: skip
                if task.done and participant.finished_s is not None:
                    break
                if t_start is not None and loop.now_s - t_start > limit_s:
                    error = f"not finished after {limit_s:.0f} s (phase {task.phase.value})"
                    break
                if not self.proc.is_alive():
                    error = f"the loop process exited (code {self.proc.exitcode})"
                    break
                if loop.loop_state == LoopState.FAULT:
                    error = f"robot fault ({task.describe()}); see the loop's log above"
                    break
        except KeyboardInterrupt:
            error = "interrupted"
        except Exception as exc:  # noqa: BLE001 - reported like a virtual run's failure
            log.exception("real-time run failed")
            error = f"{type(exc).__name__}: {exc}"
        finally:
            print(file=sys.stderr)
            self._close_robot()
            self.client.close()
        return self._result(ticks, time.perf_counter() - wall0, t_start, error)


def run_realtime(config: CellConfig, args) -> int:
    """One participant, one mode, in real time; prints the figures and writes ``realtime_run.json``."""
    from cellctl.experiment.runner import _worker_init, make_plan

    _worker_init()
    config = dataclasses.replace(config, experiment=dataclasses.replace(config.experiment, control_period_s=0.002))
    plan = make_plan(config, 1, config.experiment.seed)
    spec = next(s for s in plan.runs if s.mode == args.mode)
    print(f"cellctl experiment --realtime: participant 0, {args.mode} mode, {len(config.task.sequence)} parts, "
          "in real time (Ctrl-C stops the robot and ends the run)", file=sys.stderr)  # fmt: skip
    cell = RealtimeCell(config, args.mode, plan.params[0], plan.plans[0], seed=spec.seed, host=args.host)
    result = cell.run()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "realtime_run.json").write_text(json.dumps(result.as_row(), indent=2, default=str) + "\n")
    state = "complete" if result.completed else f"FAILED: {result.error}"
    print(f"{args.mode}: execution {result.exec_time_s:.1f} s, robot downtime {result.downtime_s:.1f} s, "
          f"{result.warnings} warning(s), {result.prompts} prompt(s), {result.made_room} time(s) made room; "
          f"{result.ticks} ticks; {state}; {out / 'realtime_run.json'}", file=sys.stderr)  # fmt: skip
    return 0 if result.completed else 1
