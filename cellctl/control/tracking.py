"""Path tracking: where on the path we are (s) and the joint velocity to command at α = 1.

The path-velocity decomposition of safety.md §5.1: ``q_des(s)``, ``q̇_des = q'(s)·ṡ``. Each tick
the tracker gives the velocity ``d = q'(s)·ṡ_nom + c`` that the safety layer scales by α, where
``c = K·(q(s) − q)`` is a tracking correction whose largest joint component is bounded by
``max_correction_rad_s`` (the direction is kept). Choice: the correction is part of the velocity
that α scales, so the whole command ``α·d`` satisfies the safety constraints (a correction added
after scaling would be a velocity the SSM bound never saw) and α = 0 commands a true standstill.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class TrackingCommand:
    """The velocity at α = 1 and its parts, at the tracker's current ``s``."""

    qd_path_rad_s: np.ndarray  # feed-forward + correction: what α scales
    feedforward_rad_s: np.ndarray
    correction_rad_s: np.ndarray
    q_ref_rad: np.ndarray
    s_dot_nom: float


class PathTracker:
    """Tracks one path: ``s`` in [0, s_end], advanced by ``ṡ_nom(s)·α·dt``."""

    def __init__(
        self,
        path: Any,
        gain_per_s: float,
        max_correction_rad_s: float,
        trajectory_id: int,
        waypoints_rad: tuple[tuple[float, ...], ...] = (),
        s0: float = 0.0,
    ) -> None:
        self.path = path
        self.gain_per_s = float(gain_per_s)
        self.max_correction_rad_s = float(max_correction_rad_s)
        self.trajectory_id = int(trajectory_id)
        self.waypoints_rad = waypoints_rad
        self.s_end = float(path_end(path))
        self.s = min(max(float(s0), 0.0), self.s_end)

    def command(self, q_rad: np.ndarray) -> TrackingCommand:
        """Feed-forward at the current ``s`` plus the bounded correction towards ``q(s)``."""
        point = self.path.at(self.s)
        s_dot = float(point.s_dot_nom) if self.s < self.s_end else 0.0
        feedforward = np.asarray(point.dq_ds, dtype=float) * s_dot
        q_ref = np.asarray(point.q_rad, dtype=float)
        correction = bounded(self.gain_per_s * (q_ref - q_rad), self.max_correction_rad_s)
        return TrackingCommand(feedforward + correction, feedforward, correction, q_ref, s_dot)

    def advance(self, s_dot_nom: float, alpha: float, dt_s: float) -> float:
        """``s += ṡ·α·dt``, clamped to the end of the path."""
        self.s = min(self.s + s_dot_nom * alpha * dt_s, self.s_end)
        return self.s

    def at_end(self) -> bool:
        return self.s >= self.s_end

    def error_rad(self, q_rad: np.ndarray) -> float:
        """Largest joint distance between ``q`` and ``q(s)``."""
        return float(np.max(np.abs(np.asarray(self.path.at(self.s).q_rad) - q_rad)))

    def reproject(self, q_rad: np.ndarray) -> float:
        """Move ``s`` to the path point nearest to the measured ``q`` (after a stop or fault)."""
        self.s = min(max(float(self.path.nearest_s(q_rad, self.s)), 0.0), self.s_end)
        return self.s


def bounded(v: np.ndarray, limit: float) -> np.ndarray:
    """``v`` scaled down (direction kept) so that its largest component is at most ``limit``."""
    peak = float(np.max(np.abs(v)))
    if peak <= limit:
        return v
    return v * (limit / peak)


def path_end(path: Any) -> float:
    """The last value of the path parameter (``s_end`` of the JointPath)."""
    for name in ("s_end", "duration_s"):
        value = getattr(path, name, None)
        if value is not None:
            return float(value)
    raise TypeError(f"{type(path).__name__} has no s_end")
