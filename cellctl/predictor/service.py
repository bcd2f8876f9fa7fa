"""The predictor's logic between snapshots: which trajectory, when to forecast, one warning each.

Activation (safety.md §7.4): the first snapshot of a new trajectory forecasts at once; then the
forecast is re-run from the current real state (s, q̇, person) every ``1 / recheck_rate_hz``
seconds of the loop's clock — Algorithm 2's outer loop, which restarts from the real state after
each virtual completion — until the trajectory ends or is replaced, or a warning is sent. A
trajectory is warned about at most once; a new trajectory (a re-plan) re-arms the warning.

Snapshots come from the loop (:class:`cellctl.messages.LoopSnapshot`): the path as waypoints,
rebuilt here exactly as the loop plans it (``JointPath.from_waypoints`` with the model's limits)
and checked against the snapshot's ``s_end``. Bad input (not a snapshot, a path that does not
plan or does not match, malformed human data) is counted and skipped; the service keeps serving.
"""

from __future__ import annotations

import collections
import logging
import math
from dataclasses import dataclass, field

import numpy as np

from cellctl.messages import LoopSnapshot, PredictorWarning
from cellctl.predictor.forecast import Forecaster, ForecastResult
from cellctl.predictor.humans import HumanModelParams, VelocityEstimator, forecast_human
from cellctl.predictor.table import PathTable
from cellctl.predictor.warning import WarningParams, compose_warning
from cellctl.safety import HumanRules, HumanState, check_human

log = logging.getLogger("cellctl.predictor")
PATH_MATCH_TOL_S = 1e-6


@dataclass
class _Trajectory:
    trajectory_id: int
    table: PathTable | None  # None: unusable (did not plan or does not match the loop's)
    last_forecast_s: float = -math.inf
    warned: bool = False
    forecasts: int = 0


@dataclass
class ServiceStats:
    snapshots: int = 0
    bad_snapshots: int = 0
    trajectories: int = 0
    unusable_paths: int = 0
    forecasts: int = 0
    warnings: int = 0
    deferred: int = 0
    no_human: int = 0
    wall_s: list[float] = field(default_factory=list)

    def summary(self) -> dict:
        walls = sorted(self.wall_s[-1000:])
        p = (lambda q: walls[min(len(walls) - 1, int(q * len(walls)))] * 1e3) if walls else (lambda q: math.nan)
        return {"snapshots": self.snapshots, "bad_snapshots": self.bad_snapshots, "trajectories": self.trajectories,
                "unusable_paths": self.unusable_paths, "forecasts": self.forecasts, "warnings": self.warnings,
                "deferred": self.deferred, "no_human": self.no_human, "forecast_p50_ms": p(0.5),
                "forecast_max_ms": walls[-1] * 1e3 if walls else math.nan}  # fmt: skip


class PredictorService:
    """Feed it snapshots (:meth:`on_snapshot`); it returns a warning when one is due."""

    def __init__(self, config, model=None) -> None:
        from cellctl.loop import model_from_config

        self.config = config
        self.model = model if model is not None else model_from_config(config)
        self.forecaster = Forecaster(self.model, config)
        self.human_params = HumanModelParams.from_config(config)
        self.warning_params = WarningParams.from_config(config)
        self.rules = HumanRules.from_config(config.human)
        self.recheck_s = 1.0 / config.predictor.recheck_rate_hz
        self.stats = ServiceStats()
        self.current: _Trajectory | None = None
        self.last_result: ForecastResult | None = None
        self.last_warning: PredictorWarning | None = None
        self._warned_ids: collections.deque[int] = collections.deque(maxlen=256)
        self._velocity = VelocityEstimator()

    def on_snapshot(self, snapshot: LoopSnapshot) -> PredictorWarning | None:
        """Handle one snapshot; never raises on bad input (it is counted and logged)."""
        self.stats.snapshots += 1
        if not isinstance(snapshot, LoopSnapshot):
            self.stats.bad_snapshots += 1
            log.warning("predictor: ignored a %s (not a LoopSnapshot)", type(snapshot).__name__)
            return None
        try:
            return self._handle(snapshot)
        except (ValueError, TypeError, IndexError) as exc:
            self.stats.bad_snapshots += 1
            log.warning("predictor: bad snapshot skipped: %s", exc)
            return None

    def _handle(self, snap: LoopSnapshot) -> PredictorWarning | None:
        human = snap.human if isinstance(snap.human, HumanState) else None
        velocity = self._velocity.update(human) if human is not None else None
        if snap.trajectory_id is None or snap.state != "moving":
            if snap.trajectory_id is None:
                self.current = None
            return None
        traj = self.current
        if traj is None or traj.trajectory_id != snap.trajectory_id:
            traj = self.current = self._new_trajectory(snap)
        if traj.table is None or traj.warned or snap.trajectory_id in self._warned_ids:
            return None
        if snap.stamp_s - traj.last_forecast_s < self.recheck_s:
            return None
        traj.last_forecast_s = snap.stamp_s
        if human is None or human.n_parts == 0 or check_human(human, human.stamp_s, self.rules) is not None:
            self.stats.no_human += 1  # nobody tracked (or unusable data): nothing to predict
            return None
        return self._forecast(traj, snap, human, velocity)

    def _new_trajectory(self, snap: LoopSnapshot) -> _Trajectory:
        from cellctl.planning.path import JointPath

        self.stats.trajectories += 1
        try:
            path = JointPath.from_waypoints(np.array(snap.waypoints_rad, dtype=float), self.model.limits)
        except Exception as exc:  # noqa: BLE001 - a path the predictor cannot rebuild is skipped, not fatal
            self.stats.unusable_paths += 1
            log.warning("predictor: trajectory %s: cannot rebuild its path (%s); not forecast", snap.trajectory_id, exc)
            return _Trajectory(int(snap.trajectory_id), None)
        if abs(path.duration_s - float(snap.s_end)) > PATH_MATCH_TOL_S:
            self.stats.unusable_paths += 1
            log.warning("predictor: trajectory %s: rebuilt path lasts %.6f s, the loop's %.6f s; not forecast",
                        snap.trajectory_id, path.duration_s, snap.s_end)
            return _Trajectory(int(snap.trajectory_id), None)
        return _Trajectory(int(snap.trajectory_id), self.forecaster.table(path))

    def _forecast(self, traj: _Trajectory, snap: LoopSnapshot, human: HumanState, velocity) -> PredictorWarning | None:
        model = forecast_human(human, self.human_params, velocity if human.velocity_m_s is None else None)
        result = self.forecaster.run(traj.table, snap.s, np.asarray(snap.qd_rad_s, dtype=float), model)
        traj.forecasts += 1
        self.stats.forecasts += 1
        self.stats.wall_s.append(result.wall_s)
        if len(self.stats.wall_s) > 4000:
            del self.stats.wall_s[:2000]
        self.last_result = result
        if result.status == "deferred":
            self.stats.deferred += 1
        if result.status != "warn":
            return None
        warning = compose_warning(result, traj.table, traj.trajectory_id, self.warning_params, model.base,
                                  stamp_s=snap.stamp_s, extra={"s_now": snap.s, "forecasts": traj.forecasts})
        traj.warned = True
        self._warned_ids.append(traj.trajectory_id)
        self.stats.warnings += 1
        self.last_warning = warning
        log.info("predictor: trajectory %d: %s", traj.trajectory_id, warning.text)
        return warning


__all__ = ["PredictorService", "ServiceStats"]
