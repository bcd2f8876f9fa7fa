"""A joint path through waypoints, time-parameterized with ruckig (path-velocity decomposition).

Each pair of consecutive waypoints is one straight rest-to-rest move in joint space. It is timed
as a *one*-dimensional ruckig problem in the distance ``x`` covered along the line (in radians of
the joint that moves most, the "lead" joint), under the tightest of the joint limits mapped onto
that line (``v_x = min_j v_j·L/|Δ_j|``, same for acceleration and jerk, over the joints that move;
``L = |Δ_lead|``), so ``q(t) = q0 + (x(t)/L)·Δ`` is straight by construction and every joint stays
within its own limits. This is the time-optimal straight-line move, the same one that ruckig's
phase synchronization gives when it succeeds; unlike the 6-DoF call it has no synchronization
edge cases (still joints, a joint whose own profile cannot be scaled).

Ruckig's single-DoF step 1 fails (``RuckigError``, "error in step 1") when the distance sits within
a few ulp of the boundary ``2·a³/j²`` where the acceleration limit is reached exactly (0.1 rad for
the UR10e defaults a = 5 rad/s², j = 50 rad/s³ — the "wrist 2 by 0.1 rad" move). The move is then
re-planned with the jerk limit reduced by a relative 1e-6, 1e-4, 1e-2 in turn: still within the
limits, a different (and well-conditioned) profile class, a duration longer by < 1e-6 relative.

Community ruckig has no intermediate waypoints (safety.md §10), hence rest-to-rest; the path stops
briefly at every waypoint. The path parameter ``s`` is the nominal time (ṡ_nom = 1), so ``q'(s)`` is
the nominal joint velocity and ``q''(s)`` the nominal acceleration; the safety layer scales
``ṡ = α·ṡ_nom``.
"""

from __future__ import annotations

import bisect
import itertools
import math
from dataclasses import dataclass

import numpy as np
from ruckig import InputParameter, Result, Ruckig, RuckigError, Trajectory

from cellctl.kinematics import Limits

_IDS = itertools.count(1)
_SAME_WAYPOINT_RAD = 1e-12
_JERK_RETRY_FACTORS = (1.0, 1.0 - 1e-6, 1.0 - 1e-4, 1.0 - 1e-2)  # see the module docstring


@dataclass(frozen=True)
class PathPoint:
    """The path at ``s``: ``q(s)``, ``q'(s)``, ``q''(s)`` and the nominal rate ``ṡ_nom`` (= 1)."""

    s: float
    q_rad: np.ndarray
    dq_ds: np.ndarray
    d2q_ds2: np.ndarray
    s_dot_nom: float = 1.0


def _path_point(s: float, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> PathPoint:
    """A :class:`PathPoint` without the frozen-dataclass ``__init__`` (it is built every control cycle)."""
    point = object.__new__(PathPoint)
    point.__dict__.update(s=s, q_rad=q, dq_ds=dq, d2q_ds2=ddq, s_dot_nom=1.0)
    return point


class _Segment:
    """One straight rest-to-rest move from ``q0`` to ``q1``: a 1-DoF ruckig profile of the distance along it."""

    def __init__(self, q0: np.ndarray, q1: np.ndarray, v_max, a_max, j_max) -> None:
        self.q0, self.q1 = q0, q1
        self.delta = q1 - q0
        self.lead = int(np.argmax(np.abs(self.delta)))
        self.length = float(abs(self.delta[self.lead]))  # x runs from 0 to length (radians of the lead joint)
        self._unit = self.delta / self.length  # dq/dx; |unit| ≤ 1, exactly ±1 at the lead joint
        moving = self._unit != 0.0
        with np.errstate(over="ignore", divide="ignore"):  # a joint that barely moves limits nothing (inf)
            scale = 1.0 / np.abs(self._unit[moving])  # limit on x from joint j's limit: limit_j / |Δ_j / L|
            v_x = float(np.min(np.asarray(v_max, dtype=float)[moving] * scale))
            a_x = float(np.min(np.asarray(a_max, dtype=float)[moving] * scale))
            j_x = float(np.min(np.asarray(j_max, dtype=float)[moving] * scale))
        self.traj = self._plan(v_x, a_x, j_x)
        self.duration = float(self.traj.duration)

    def _plan(self, v_x: float, a_x: float, j_x: float) -> Trajectory:
        failures = []
        for factor in _JERK_RETRY_FACTORS:
            inp = InputParameter(1)
            inp.current_position = [0.0]
            inp.target_position = [self.length]
            inp.max_velocity = [v_x]
            inp.max_acceleration = [a_x]
            inp.max_jerk = [j_x * factor]
            traj = Trajectory(1)
            try:
                result = Ruckig(1).calculate(inp, traj)
            except RuckigError as exc:
                failures.append(f"{str(exc).strip().splitlines()[0]}")
                continue
            if result in (Result.Working, Result.Finished) and math.isfinite(traj.duration):
                return traj
            failures.append(str(result))
        raise ValueError(f"ruckig could not plan {self.q0.tolist()} -> {self.q1.tolist()} (line of "
                         f"{self.length:.3g} rad, v {v_x:.4g}, a {a_x:.4g}, j {j_x:.4g}): {'; '.join(failures)}")

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if t >= self.duration:
            return self.q1.copy(), np.zeros(6), np.zeros(6)
        pos, vel, acc = self.traj.at_time(max(t, 0.0))
        unit = self._unit
        return self.q0 + pos[0] * unit, vel[0] * unit, acc[0] * unit

    def progress(self, t: float) -> float:
        """Fraction u ∈ [0, 1] of the line covered at local time t."""
        if t >= self.duration:
            return 1.0
        pos, _, _ = self.traj.at_time(max(t, 0.0))
        return min(max(pos[0] / self.length, 0.0), 1.0)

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
        return _path_point(s_c, q, dq, ddq)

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
