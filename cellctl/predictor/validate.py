"""The forecast against the real thing: the loop's own tick on the in-process simulator.

:class:`VirtualCell` is a :class:`cellctl.loop.ControlLoop` (the loop engineer's loop, its tick
unchanged) driving the in-process simulator (``create_backend("sim", ...)``) in virtual time,
with a human source, the loop's snapshot and warning channels, and — optionally — a
:class:`~cellctl.predictor.service.PredictorService` fed synchronously from the snapshot channel
after every tick (its warnings go back through the warning channel, as from the predictor
process). Used by the tests, ``cellctl predict --actual`` and the benchmark.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cellctl.channels import Channel
from cellctl.messages import LoopCommand, PredictorWarning


@dataclass
class TickRecord:
    t_s: float
    state: str
    trajectory_id: int | None
    s: float
    s_end: float
    alpha: float
    limited_by: str


@dataclass
class CellRun:
    """What a :class:`VirtualCell` recorded: one row per tick, the warnings the loop received."""

    ticks: list[TickRecord] = field(default_factory=list)
    warnings: list[tuple[float, PredictorWarning]] = field(default_factory=list)

    def trajectory_ticks(self, trajectory_id: int) -> list[TickRecord]:
        return [r for r in self.ticks if r.trajectory_id == trajectory_id and r.state == "moving"]

    def duration_s(self, trajectory_id: int, period_s: float) -> float | None:
        """Ticks from the first moving tick of the trajectory to the one where s reached s_end, × period."""
        rows = self.trajectory_ticks(trajectory_id)
        for i, r in enumerate(rows):
            if r.s >= r.s_end:
                return (i + 1) * period_s
        return None

    def start_s(self, trajectory_id: int) -> float | None:
        rows = self.trajectory_ticks(trajectory_id)
        return rows[0].t_s if rows else None

    def first_slowdown_s(self, trajectory_id: int, alpha_below: float) -> float | None:
        """Loop time of the first tick of the trajectory with α below ``alpha_below``."""
        for r in self.trajectory_ticks(trajectory_id):
            if r.alpha < alpha_below:
                return r.t_s
        return None


class VirtualCell:
    """Loop + in-process simulator + (optionally) the predictor, all in virtual time, one thread."""

    def __init__(self, config, q0_rad, human_source, *, predictor: bool = True) -> None:
        from cellctl.backend import create_backend
        from cellctl.loop import ControlLoop, model_from_config
        from cellctl.predictor.service import PredictorService
        from cellctl.safety import SafetyScaler
        from cellctl.telemetry import TelemetryWriter, create_telemetry

        self.config = config
        self.model = model_from_config(config)
        self.backend = create_backend("sim", config, q0_rad=np.asarray(q0_rad, dtype=float))
        self.snapshots = Channel.create("pred-snap", slots=8, slot_bytes=65536)
        self.warnings = Channel.create("pred-warn", slots=16, slot_bytes=16384)
        telemetry = TelemetryWriter(create_telemetry(256, config.loop.max_human_parts))
        self.loop = ControlLoop(config, self.backend, SafetyScaler.from_config(self.model, config),
                                human_source=human_source, snapshots=self.snapshots, warnings=self.warnings,
                                telemetry=telemetry, limits=self.model.limits)
        self._telemetry = telemetry
        self.service = PredictorService(config, self.model) if predictor else None
        self.run = CellRun()
        self.period_s = float(self.backend.period_s)

    def submit_path(self, targets_rad, trajectory_id: int | None = None) -> None:
        """A "path" command through ``targets_rad`` (the loop starts it at the measured q)."""
        wps = tuple(tuple(float(x) for x in w) for w in np.atleast_2d(targets_rad))
        self.loop.submit(LoopCommand("path", self.loop.now_s, source="predictor-validate", waypoints_rad=wps,
                                     trajectory_id=trajectory_id))

    def step(self) -> None:
        loop = self.loop
        loop.tick()
        tracker = loop.tracker  # as the tick left it (after_tick may plan a new path)
        self.run.ticks.append(TickRecord(loop.now_s, loop.loop_state.name.lower(),
                                         tracker.trajectory_id if tracker else None,
                                         tracker.s if tracker else math.nan, tracker.s_end if tracker else math.nan,
                                         loop.alpha, loop.limited_by))
        loop.after_tick()
        if self.service is not None:
            snapshot = self.snapshots.poll_latest()
            if snapshot is not None:
                warning = self.service.on_snapshot(snapshot)
                if warning is not None:
                    self.warnings.put(warning)
        last = loop.last_warning
        if last is not None and (not self.run.warnings or self.run.warnings[-1][1] is not last):
            self.run.warnings.append((loop.now_s, last))

    def run_until(self, done, max_s: float) -> bool:
        """Step until ``done(cell)`` or ``max_s`` of virtual time; True if ``done`` held."""
        for _ in range(int(math.ceil(max_s / self.period_s))):
            self.step()
            if done(self):
                return True
        return False

    def trajectory_done(self, trajectory_id: int) -> bool:
        """The last tick brought the trajectory's s to its end."""
        rows = self.run.ticks
        return bool(rows) and rows[-1].trajectory_id == trajectory_id and rows[-1].s >= rows[-1].s_end

    def close(self) -> None:
        self.backend.close()
        self.snapshots.unlink()
        self.warnings.unlink()
        self._telemetry.handle.block.unlink()


__all__ = ["CellRun", "TickRecord", "VirtualCell"]
