"""The experiment: every participant does the task in both modes, in a random order, in parallel workers.

Participants are drawn from :class:`sim_backend.participant.Distributions` with the experiment
seed; each (participant, mode) run is independent and goes to a worker process (spawned, one
torch thread each). The mode order of each participant is a seeded permutation; the simulated
person does not learn, so the order is recorded but has no effect (docs/experiment.md).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import multiprocessing
import os
import sys
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass

import numpy as np

from cellctl.config import CellConfig
from cellctl.experiment.cell import MODES, RunResult
from cellctl.task.scenario import Scenario

_MODELS: dict[str, object] = {}


@dataclass(frozen=True)
class RunSpec:
    participant: int
    mode: str
    order: int  # 0: this participant's first run, 1: the second
    seed: int
    config: CellConfig


@dataclass(frozen=True)
class ExperimentPlan:
    config: CellConfig
    seed: int
    participants: int
    runs: tuple[RunSpec, ...]
    params: tuple  # ParticipantParams per participant
    plans: tuple  # tuple[StepPlan, ...] per participant


def reduced(config: CellConfig, parts: int | None) -> CellConfig:
    """The configuration with only the first ``parts`` parts of the sequence (a shorter task)."""
    if parts is None:
        return config
    if not 1 <= parts <= len(config.task.sequence):
        raise ValueError(f"--parts must be within 1..{len(config.task.sequence)}, got {parts}")
    return dataclasses.replace(config, task=dataclasses.replace(config.task, sequence=config.task.sequence[:parts]))


def make_plan(config: CellConfig, participants: int, seed: int) -> ExperimentPlan:
    """Participants, their per-part plans, and the runs in the order they are handed to the workers."""
    from sim_backend.participant import ParticipantParams, plan_steps

    scenario = Scenario.from_config(config)
    bins = {k: tuple(v) for k, v in config.task.bins.items()}
    params, plans, runs = [], [], []
    for p in range(participants):
        pp = ParticipantParams.draw(p, seed, len(scenario.areas))
        params.append(pp)
        plans.append(plan_steps(pp, len(scenario.steps), scenario.areas, bins, seed,
                                config.experiment.missing_probability))  # fmt: skip
        order = np.random.default_rng([int(seed), 23, p]).permutation(len(MODES))
        for position, mode_index in enumerate(order):
            runs.append(RunSpec(p, MODES[int(mode_index)], position, seed, config))
    return ExperimentPlan(config, seed, participants, tuple(runs), tuple(params), tuple(plans))


def _worker_init(quiet: bool = True) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    for name in ("cellctl.voice_api", "cellctl.fusion", "cellctl.predictor", "cellctl.task", "cellctl.loop",
                 "httpx"):  # fmt: skip
        logging.getLogger(name).setLevel(logging.ERROR if quiet else logging.INFO)
    import warnings

    warnings.filterwarnings("ignore", category=DeprecationWarning)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass


def _models(config: CellConfig) -> tuple[object, object]:
    """The gesture model and fusion classifier, loaded once per worker process."""
    key = f"{config.gestures.model_path}|{config.fusion.model_path}"
    if key not in _MODELS:
        from cellctl.fusion.model import FusionClassifier
        from cellctl.gestures.model import GestureModel

        _MODELS[key] = (GestureModel.load(config.gestures.model_path or None),
                        FusionClassifier.load(config.fusion.model_path or None))  # fmt: skip
    return _MODELS[key]


def run_one(spec: RunSpec, params, plans, progress: Callable[[float], None] | None = None) -> RunResult:
    """One run in this process."""
    from cellctl.experiment.cell import VirtualCell

    gesture_model, classifier = _models(spec.config)
    cell = VirtualCell(spec.config, spec.mode, params, plans, seed=spec.seed, order=spec.order,
                       gesture_model=gesture_model, fusion_classifier=classifier, progress=progress)  # fmt: skip
    return cell.run()


def _run_in_worker(spec: RunSpec, params, plans) -> RunResult:
    return run_one(spec, params, plans)


class Progress:
    """Run-by-run lines and a periodic status line with an estimate of the time left."""

    def __init__(self, total: int, stream=None, every_s: float = 15.0) -> None:
        self.total = total
        self.stream = stream or sys.stderr
        self.every_s = every_s
        self.start = time.monotonic()
        self.done = 0
        self._last = self.start

    def run_done(self, r: RunResult) -> None:
        self.done += 1
        status = "ok" if r.completed else f"FAILED: {r.error}"
        self._print(f"[{self.done:>3}/{self.total}] participant {r.participant:>2} {r.mode:<8} "
                    f"execution {r.exec_time_s:6.1f} s  downtime {r.downtime_s:5.1f} s  "
                    f"({r.virtual_s:.0f} s virtual in {r.wall_s:.1f} s)  {status}")  # fmt: skip

    def tick(self) -> None:
        now = time.monotonic()
        if now - self._last < self.every_s:
            return
        self._last = now
        elapsed = now - self.start
        left = elapsed / self.done * (self.total - self.done) if self.done else math.nan
        eta = f", about {_mmss(left)} left" if math.isfinite(left) else ""
        self._print(f"... {self.done}/{self.total} runs done, {_mmss(elapsed)} elapsed{eta}")

    def _print(self, text: str) -> None:
        print(text, file=self.stream, flush=True)


def _mmss(seconds: float) -> str:
    seconds = max(0.0, seconds)
    return f"{int(seconds // 60)}m{int(seconds % 60):02d}s"


def run_all(plan: ExperimentPlan, jobs: int, progress: Progress | None = None) -> list[RunResult]:
    """Every run of the plan, ``jobs`` at a time (``jobs = 1``: in this process)."""
    progress = progress or Progress(len(plan.runs))
    results: list[RunResult] = []
    if jobs <= 1:
        _worker_init()
        for spec in plan.runs:
            result = run_one(spec, plan.params[spec.participant], plan.plans[spec.participant])
            results.append(result)
            progress.run_done(result)
        return results
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_worker_init) as pool:
        pending = {pool.submit(_run_in_worker, spec, plan.params[spec.participant], plan.plans[spec.participant])
                   for spec in plan.runs}  # fmt: skip
        while pending:
            finished, pending = wait(pending, timeout=1.0, return_when=FIRST_COMPLETED)
            for future in finished:
                result = future.result()
                results.append(result)
                progress.run_done(result)
            progress.tick()
    order = {(s.participant, s.mode): i for i, s in enumerate(plan.runs)}
    results.sort(key=lambda r: order[(r.participant, r.mode)])
    return results
