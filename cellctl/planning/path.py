"""A joint path through waypoints, time-parameterized with ruckig (path-velocity decomposition).

Each pair of consecutive waypoints is one rest-to-rest ruckig move with *phase synchronization*,
so all joints follow scaled copies of one profile and the segment is a straight line in joint
space. Community ruckig has no intermediate waypoints (safety.md §10), hence rest-to-rest; the
path stops briefly at every waypoint. The path parameter ``s`` is the nominal time (ṡ_nom = 1), so
``q'(s)`` is the nominal joint velocity and ``q''(s)`` the nominal acceleration; the safety layer
scales ``ṡ = α·ṡ_nom``.
"""

from __future__ import annotations

import bisect
import itertools
from dataclasses import dataclass

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Synchronization, Trajectory

from cellctl.kinematics import Limits

_IDS = itertools.count(1)
_SAME_WAYPOINT_RAD = 1e-12


@dataclass(frozen=True)
class PathPoint:
    """The path at ``s``: ``q(s)``, ``q'(s)``, ``q''(s)`` and the nominal rate ``ṡ_nom`` (= 1)."""

    s: float
    q_rad: np.ndarray
    dq_ds: np.ndarray
    d2q_ds2: np.ndarray
    s_dot_nom: float = 1.0


class _Segment:
    """One straight rest-to-rest move from ``q0`` to ``q1``."""

    def __init__(self, q0: np.ndarray, q1: np.ndarray, v_max, a_max, j_max) -> None:
        self.q0, self.q1 = q0, q1
        self.delta = q1 - q0
        self.lead = int(np.argmax(np.abs(self.delta)))
        inp = InputParameter(6)
        inp.current_position = q0.tolist()
        inp.target_position = q1.tolist()
        inp.max_velocity = list(v_max)
        inp.max_acceleration = list(a_max)
        inp.max_jerk = list(j_max)
        inp.synchronization = Synchronization.Phase
        self.traj = Trajectory(6)
        result = Ruckig(6).calculate(inp, self.traj)
        if result not in (Result.Working, Result.Finished):
            raise ValueError(f"ruckig could not plan {q0.tolist()} -> {q1.tolist()}: {result}")
        self.duration = float(self.traj.duration)
        self._check_straight()

    def _check_straight(self) -> None:
        for frac in (0.25, 0.5, 0.75):
            q, _, _ = self.at(frac * self.duration)
            u = (q[self.lead] - self.q0[self.lead]) / self.delta[self.lead]
            if np.abs(q - (self.q0 + u * self.delta)).max() > 1e-9:
                raise ValueError("ruckig did not phase-synchronize a rest-to-rest move (path not straight)")

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pos, vel, acc = self.traj.at_time(min(max(t, 0.0), self.duration))
        return np.array(pos), np.array(vel), np.array(acc)

    def progress(self, t: float) -> float:
        """Fraction u ∈ [0, 1] of the line covered at local time t."""
        pos, _, _ = self.traj.at_time(min(max(t, 0.0), self.duration))
        return (pos[self.lead] - self.q0[self.lead]) / self.delta[self.lead]

    def time_of(self, u: float) -> float:
        """Local time at which the progress reaches ``u`` (bisection on a monotone profile)."""
        lo, hi = 0.0, self.duration
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if self.progress(mid) < u:
                lo = mid
            else:
                hi = mid
            if hi - lo < 1e-12:
                break
        return 0.5 * (lo + hi)

    def project(self, q: np.ndarray) -> tuple[float, float]:
        """``(distance_rad, u)`` of the closest point of the line segment to ``q``."""
        u = float(np.clip(np.dot(q - self.q0, self.delta) / np.dot(self.delta, self.delta), 0.0, 1.0))
        return float(np.linalg.norm(q - (self.q0 + u * self.delta))), u


class JointPath:
    """A piecewise-straight joint path with its nominal time law; ``s`` ∈ [0, duration_s]."""

    def __init__(self, waypoints_rad: np.ndarray, segments: list[_Segment]) -> None:
        self.waypoints_rad = waypoints_rad
        self._segments = segments
        self._starts = list(itertools.accumulate([0.0] + [seg.duration for seg in segments]))
        self.duration_s = float(self._starts[-1])
        self.trajectory_id = next(_IDS)

    @classmethod
    def from_waypoints(
        cls,
        waypoints_rad,
        limits: Limits,
        qd_scale: float = 1.0,
        qdd_nominal: float | None = None,
    ) -> JointPath:
        """Plan through ``waypoints_rad`` (M, 6) under the joint velocity limits × ``qd_scale``,
        acceleration ``qdd_nominal`` (every joint; default the limits' hard cap) and the jerk limits.
        Repeated waypoints are merged. Raises ``ValueError`` naming what is wrong with the input."""
        wp = np.array(waypoints_rad, dtype=float)
        if wp.ndim != 2 or wp.shape[1] != 6 or wp.shape[0] < 1:
            raise ValueError(f"waypoints_rad: expected shape (M, 6) with M >= 1, got {wp.shape}")
        if not np.isfinite(wp).all():
            raise ValueError("waypoints_rad: NaN or inf in the waypoints")
        bad = np.argwhere((wp < limits.q_min_rad) | (wp > limits.q_max_rad))
        if bad.size:
            i, j = bad[0]
            raise ValueError(f"waypoints_rad[{i}][{j}] = {wp[i, j]:.4f} rad is outside the joint limits")
        if not 0.0 < qd_scale <= 1.0:
            raise ValueError(f"qd_scale must be in (0, 1], got {qd_scale}")
        if qdd_nominal is not None and not 0.0 < qdd_nominal <= float(np.min(limits.qdd_max_rad_s2)):
            raise ValueError(f"qdd_nominal must be in (0, hard cap], got {qdd_nominal}")
        v_max = np.asarray(limits.qd_max_rad_s) * qd_scale
        a_max = np.asarray(limits.qdd_max_rad_s2) if qdd_nominal is None else np.full(6, float(qdd_nominal))
        j_max = np.asarray(limits.qddd_max_rad_s3)
        keep = [0] + [i for i in range(1, len(wp)) if np.abs(wp[i] - wp[i - 1]).max() > _SAME_WAYPOINT_RAD]
        wp = wp[keep]
        wp.flags.writeable = False
        segments = [_Segment(wp[i], wp[i + 1], v_max, a_max, j_max) for i in range(len(wp) - 1)]
        return cls(wp, segments)

    @property
    def waypoint_s(self) -> tuple[float, ...]:
        """The ``s`` at which the path is at each (merged) waypoint, at rest."""
        return tuple(self._starts)

    def _locate(self, s: float) -> tuple[int, float]:
        s = min(max(float(s), 0.0), self.duration_s)
        k = min(bisect.bisect_right(self._starts, s) - 1, len(self._segments) - 1)
        return k, s - self._starts[k]

    def at(self, s: float) -> PathPoint:
        """``q(s)``, ``q'(s)``, ``q''(s)``; ``s`` is clamped to [0, duration_s]."""
        s_c = min(max(float(s), 0.0), self.duration_s)
        if not self._segments:
            zero = np.zeros(6)
            return PathPoint(s_c, self.waypoints_rad[0].copy(), zero, zero.copy())
        k, t = self._locate(s_c)
        q, dq, ddq = self._segments[k].at(t)
        return PathPoint(s_c, q, dq, ddq)

    def remaining_s(self, s: float) -> float:
        """Nominal (α = 1) duration from ``s`` to the end."""
        return self.duration_s - min(max(float(s), 0.0), self.duration_s)

    def sample(self, s_grid) -> tuple[np.ndarray, np.ndarray]:
        """``q(s)`` and ``q'(s)`` at every ``s`` of the grid: (N, 6) each."""
        grid = np.asarray(s_grid, dtype=float).ravel()
        q = np.empty((grid.size, 6))
        dq = np.empty((grid.size, 6))
        for i, s in enumerate(grid):
            point = self.at(s)
            q[i], dq[i] = point.q_rad, point.dq_ds
        return q, dq

    def nearest_s(self, q_rad, s_hint: float | None = None) -> float:
        """The ``s`` whose ``q(s)`` is nearest to ``q_rad`` (Euclidean in joint space).

        With ``s_hint`` only the hint's segment and its neighbours are searched, and among equally
        near points the one nearest the hint wins, so a path that passes the same configuration twice
        projects to the pass the robot is on. Without a hint the earliest nearest point is returned.
        """
        q = np.asarray(q_rad, dtype=float)
        if not self._segments:
            return 0.0
        if s_hint is None:
            candidates = range(len(self._segments))
        else:
            k, _ = self._locate(s_hint)
            candidates = range(max(0, k - 1), min(len(self._segments), k + 2))
        projections = {i: self._segments[i].project(q) for i in candidates}
        best_dist = min(dist for dist, _ in projections.values())
        hint = 0.0 if s_hint is None else float(s_hint)
        best_s = None
        for i, (dist, u) in projections.items():
            if dist > best_dist + 1e-9:
                continue
            seg = self._segments[i]
            t = 0.0 if u <= 0.0 else seg.duration if u >= 1.0 else seg.time_of(u)
            s_i = self._starts[i] + t
            if best_s is None or (s_hint is not None and abs(s_i - hint) < abs(best_s - hint)):
                best_s = s_i
        return best_s
