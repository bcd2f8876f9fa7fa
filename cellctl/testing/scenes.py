"""Scripted human sources and a loop factory for tests, examples and the contract suite.

The sources follow the HumanSource contract of ``cellctl.tracking.source`` (``poll(now_s)``
never blocks) and evaluate their scene on the loop's clock, so they work in virtual time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cellctl.safety.human import HumanState


class NobodySource:
    """A tracker that sees nobody in the cell (fresh, empty human state every tick)."""

    name = "nobody"

    def __init__(self) -> None:
        self.updates = 0

    def poll(self, now_s: float) -> HumanState:
        self.updates += 1
        return HumanState(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), now_s)

    def stats(self) -> dict:
        return {"updates": self.updates}

    def close(self) -> None:
        pass


@dataclass
class WalkingOperator:
    """A person (torso + reaching forearm) who walks in along −x, stays, and walks out again.

    Times are relative to the first poll. ``sample_period_s`` > 0 makes the source publish only
    at that rate (the state between samples is the last one, with its old stamp), like a camera.
    """

    y_m: float = 0.6
    x_far_m: float = 2.2
    x_near_m: float = 0.55
    speed_m_s: float = 1.0
    start_s: float = 0.5
    stay_s: float = 2.0
    torso_radius_m: float = 0.2
    arm_radius_m: float = 0.06
    sample_period_s: float = 0.0
    name: str = "walking-operator"

    def __post_init__(self) -> None:
        self._t0: float | None = None
        self._last: HumanState | None = None
        self._last_sample_s = -math.inf
        self.updates = 0

    def position(self, t_s: float) -> tuple[float, float]:
        """x of the torso and its velocity at scene time ``t_s``."""
        walk = (self.x_far_m - self.x_near_m) / self.speed_m_s
        t_in, t_stay = self.start_s + walk, self.start_s + walk + self.stay_s
        if t_s < self.start_s:
            return self.x_far_m, 0.0
        if t_s < t_in:
            return self.x_far_m - self.speed_m_s * (t_s - self.start_s), -self.speed_m_s
        if t_s < t_stay:
            return self.x_near_m, 0.0
        if t_s < t_stay + walk:
            return self.x_near_m + self.speed_m_s * (t_s - t_stay), self.speed_m_s
        return self.x_far_m, 0.0

    def state_at(self, now_s: float) -> HumanState:
        t = now_s - (self._t0 if self._t0 is not None else now_s)
        x, vx = self.position(t)
        y = self.y_m
        v = np.array([[vx, 0.0, 0.0], [vx, 0.0, 0.0]])
        return HumanState.capsules(
            {
                "torso": ([x, y, -0.4], [x, y, 0.5], self.torso_radius_m),
                "forearm": ([x, y - 0.05, 0.3], [x - 0.35, y - 0.1, 0.3], self.arm_radius_m),
            },
            now_s,
            velocity_m_s=v,
        )

    def poll(self, now_s: float) -> HumanState:
        if self._t0 is None:
            self._t0 = now_s
        if self._last is None or now_s - self._last_sample_s >= self.sample_period_s:
            self._last = self.state_at(now_s)
            self._last_sample_s = now_s
            self.updates += 1
        return self._last

    def stats(self) -> dict:
        return {"updates": self.updates}

    def close(self) -> None:
        pass


def make_loop(config, backend, human_source=None, telemetry_slots: int = 4096, **kwargs):
    """A :class:`~cellctl.loop.ControlLoop` with the real safety scaler for ``config``."""
    from cellctl.loop import ControlLoop, model_from_config
    from cellctl.safety import SafetyScaler
    from cellctl.telemetry import TelemetryWriter, create_telemetry

    model = model_from_config(config)
    scaler = SafetyScaler.from_config(model, config)
    telemetry = TelemetryWriter(create_telemetry(telemetry_slots, config.loop.max_human_parts))
    return ControlLoop(config, backend, scaler, human_source=human_source, telemetry=telemetry,
                       limits=model.limits, **kwargs)


# Robot sweep of the scripted intrusion: from A (arm reaching out along −x) round to B and back.
SWEEP_A_RAD = (0.0, -1.2, 1.2, -1.57, -1.57, 0.0)
SWEEP_B_RAD = (1.5, -1.2, 1.2, -1.57, -1.57, 0.0)


def record_intrusion(path, backend: str = "double", config=None, operator: WalkingOperator | None = None,
                     max_ticks: int = 20_000):
    """Run the scripted intrusion (the arm sweeps A→B→A→B while a person walks in and out) in
    virtual time and write its safety trace to ``path``; returns the :class:`TraceSummary`."""
    from cellctl.backend import create_backend
    from cellctl.config import CellConfig
    from cellctl.control.state_machine import LoopState
    from cellctl.loop import model_from_config
    from cellctl.messages import LoopCommand
    from cellctl.trace import TraceWriter, build_meta

    config = config or CellConfig()
    options = {"q0_rad": np.array(SWEEP_A_RAD)}
    if backend == "double":
        options["tcp_pose"] = True
    robot = create_backend(backend, config, **options)
    loop = make_loop(config, robot, operator or WalkingOperator(), telemetry_slots=8192)
    model = model_from_config(config)
    trace = TraceWriter(loop.telemetry.handle, path, build_meta(config, model, backend=backend, scene="intrusion"),
                        model=model)
    loop.submit(LoopCommand("path", 0.0, source="scene", waypoints_rad=(SWEEP_B_RAD, SWEEP_A_RAD, SWEEP_B_RAD)))

    def done(lp) -> bool:
        if lp.ticks % 2000 == 0:
            trace.drain()  # same thread here; `cellctl run` drains from its own thread
        return lp.ticks > 10 and lp.loop_state == LoopState.IDLE

    try:
        loop.run(max_ticks=max_ticks, until=done)
    finally:
        robot.close()
        summary = trace.close()
    return summary
