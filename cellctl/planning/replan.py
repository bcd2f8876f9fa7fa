"""Re-planning around a person: a joint path that keeps its distance, or a clear "none exists".

When the operator cannot move out of the robot's way ("I can't move", "find another way"), the
task layer asks for a path from the robot's configuration through the remaining waypoints of its
motion that keeps every robot capsule at least ``clearance_m`` (surface to surface) from the
person's *occupancy*: the tracked capsules now and where they would be within a short horizon at
their measured velocity (speed bounded), then held — the same kind of short-horizon prediction
the predictor uses.

Method (deterministic for a seed):

1. Every goal must be clear itself; a goal inside the occupancy has no path ("none exists").
2. Each leg (previous point → next goal) is kept as the straight joint-space segment when it is
   clear; otherwise via-points are tried: a fixed set of shoulder/elbow/base perturbations of the
   leg's midpoint (lift over, fold back, swing round) plus ``samples`` seeded random ones. Each
   candidate must be clear by itself; candidates are tried in order of the estimated travel time
   (joint distance over the speed limits), one via-point first, then pairs.
3. A segment is accepted only if the capsule model is clear at every configuration sampled along
   it with a largest-joint step of ``step_rad`` (both ends included). Robot points must also stay
   above the table plane (``table_z_m``) except the base column and shoulder, which stand on it.

A robot that is already closer than ``clearance_m`` (it stopped next to the person) may leave as
long as it never gets closer than it is: until the path first reaches the full clearance, the
bound is the start's clearance. The planner does not check self-collision: via-points only move
the base, shoulder and elbow away from a straight path between poses of the same arm branch.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from cellctl.kinematics import Limits, RobotModel
from cellctl.safety.geometry import HumanSide, pair_core

_FIXED_DELTAS_RAD = (  # (base, shoulder, elbow) offsets of the midpoint
    (0.0, -0.4, 0.0), (0.0, -0.8, 0.0), (0.0, -1.2, 0.0), (0.0, -0.6, 0.6), (0.0, -0.9, 1.2),
    (0.0, 0.0, 0.8), (0.0, 0.0, -0.8), (0.0, 0.4, -0.8), (0.5, -0.4, 0.0), (-0.5, -0.4, 0.0),
    (1.0, -0.4, 0.0), (-1.0, -0.4, 0.0), (0.5, -0.8, 0.8), (-0.5, -0.8, 0.8),
)  # fmt: skip
_GROUNDED = frozenset({"base_column", "shoulder"})
_PAIR_CANDIDATES = 8


@dataclass(frozen=True)
class Occupancy:
    """Capsules the robot must keep away from (base frame, metres): the person now and predicted."""

    a_m: np.ndarray  # (K, 3)
    b_m: np.ndarray  # (K, 3)
    radius_m: np.ndarray  # (K,)

    @property
    def empty(self) -> bool:
        return self.a_m.shape[0] == 0

    @classmethod
    def none(cls) -> Occupancy:
        return cls(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))

    @classmethod
    def from_human(cls, human, horizon_s: float = 1.0, step_s: float = 0.25, max_speed_m_s: float = 1.6) -> Occupancy:
        """The tracked capsules now and moved at their measured velocity (each part's speed bounded by
        ``max_speed_m_s``) at every ``step_s`` up to ``horizon_s``; without velocities, just now."""
        a = np.asarray(human.a_m, dtype=float).reshape(-1, 3)
        b = np.asarray(human.b_m, dtype=float).reshape(-1, 3)
        r = np.asarray(human.radius_m, dtype=float).reshape(-1)
        v = getattr(human, "velocity_m_s", None)
        if v is None or horizon_s <= 0.0 or a.shape[0] == 0:
            return cls(a, b, r)
        v = np.asarray(v, dtype=float).reshape(-1, 3)
        speed = np.linalg.norm(v, axis=1, keepdims=True)
        v = np.where(speed > max_speed_m_s, v * (max_speed_m_s / np.maximum(speed, 1e-12)), v)
        if not np.any(v):
            return cls(a, b, r)
        taus = np.arange(1, int(math.ceil(horizon_s / step_s - 1e-9)) + 1) * step_s
        taus = np.minimum(taus, horizon_s)
        a_all = [a] + [a + tau * v for tau in taus]
        b_all = [b] + [b + tau * v for tau in taus]
        return cls(np.concatenate(a_all), np.concatenate(b_all), np.tile(r, len(taus) + 1))


@dataclass(frozen=True)
class ReplanSettings:
    clearance_m: float = 0.45
    step_rad: float = 0.02
    samples: int = 96
    seed: int = 0
    table_z_m: float = 0.0

    @classmethod
    def from_config(cls, config) -> ReplanSettings:
        task = config.task
        return cls(task.replan_clearance_m, task.replan_step_rad, task.replan_samples, task.replan_seed,
                   config.gestures.table_z_m)


@dataclass(frozen=True)
class ReplanResult:
    """``waypoints_rad`` excludes the start; empty when ``found`` is False (``reason`` says why)."""

    found: bool
    waypoints_rad: tuple[tuple[float, ...], ...]
    reason: str
    min_clearance_m: float
    direct: bool  # the requested waypoints were clear as they were
    vias: int  # via-points inserted
    configs_checked: int


class Replanner:
    """Collision-free re-planning against an :class:`Occupancy` (one per thread: it owns a work buffer)."""

    def __init__(self, model: RobotModel, settings: ReplanSettings | None = None, limits: Limits | None = None) -> None:
        self.model = model
        self.settings = settings or ReplanSettings()
        self.limits = limits or model.limits
        self._kin = model.workspace()
        names = model.capsule_names
        self._lifted = np.array([n not in _GROUNDED for n in names])
        self._speed = np.maximum(np.asarray(self.limits.qd_max_rad_s, dtype=float), 1e-6)
        self._checked = 0

    # ------------------------------------------------------------------ geometry
    def clearance_m(self, q_rad, occupancy: Occupancy) -> float:
        """Smallest surface distance between the robot's capsules at ``q`` and the occupancy (inf if empty)."""
        return self._clearance(np.asarray(q_rad, dtype=float), self._side(occupancy))

    def _side(self, occupancy: Occupancy) -> HumanSide | None:
        return None if occupancy.empty else HumanSide(occupancy.a_m, occupancy.b_m, occupancy.radius_m)

    def _clearance(self, q: np.ndarray, side: HumanSide | None) -> float:
        self._checked += 1
        caps = self._kin.capsule_state(q)
        if side is None:
            return math.inf
        dist = pair_core(caps.a_m, caps.b_m, side)[5]
        gap = dist - (caps.radius_m[:, None] + side.radius_m[None, :])
        return float(gap.min())

    def _config_ok(self, q: np.ndarray, side: HumanSide | None, bound_m: float) -> tuple[bool, float]:
        lim = self.limits
        if (q < lim.q_min_rad).any() or (q > lim.q_max_rad).any():
            return False, -math.inf
        caps = self._kin.capsule_state(q)
        self._checked += 1
        z_min = min(caps.a_m[self._lifted, 2].min(), caps.b_m[self._lifted, 2].min())
        if z_min < self.settings.table_z_m:
            return False, -math.inf
        if side is None:
            return True, math.inf
        dist = pair_core(caps.a_m, caps.b_m, side)[5]
        clearance = float((dist - (caps.radius_m[:, None] + side.radius_m[None, :])).min())
        return clearance >= bound_m, clearance

    def segment_clear(self, q0, q1, occupancy: Occupancy, start_bound_m: float | None = None) -> tuple[bool, float]:
        """Whether the straight joint segment is clear at every ``step_rad`` sample; its least clearance."""
        return self._segment(np.asarray(q0, float), np.asarray(q1, float), self._side(occupancy), start_bound_m)

    def _segment(self, q0: np.ndarray, q1: np.ndarray, side: HumanSide | None,
                 start_bound_m: float | None) -> tuple[bool, float]:  # fmt: skip
        n = max(1, int(math.ceil(float(np.abs(q1 - q0).max()) / self.settings.step_rad)))
        full = self.settings.clearance_m
        bound = full if start_bound_m is None else min(full, start_bound_m)
        least = math.inf
        for k in range(n + 1):
            ok, clearance = self._config_ok(q0 + (k / n) * (q1 - q0), side, bound - 1e-9)
            least = min(least, clearance)
            if not ok:
                return False, least
            if clearance >= full:
                bound = full  # once clear of the person, keep the full clearance
        return True, least

    # ------------------------------------------------------------------ planning
    def plan(self, q_start_rad, waypoints_rad, occupancy: Occupancy) -> ReplanResult:
        """A clear path from ``q_start_rad`` through every waypoint in order, or the reason there is none."""
        self._checked = 0
        q0 = np.asarray(q_start_rad, dtype=float)
        goals = [np.asarray(w, dtype=float) for w in waypoints_rad]
        if not goals:
            return self._result(False, [], "no waypoints to plan to", math.inf, False, 0)
        side = self._side(occupancy)
        full = self.settings.clearance_m
        for i, goal in enumerate(goals):
            ok, clearance = self._config_ok(goal, side, full)
            if not ok:
                what = "outside the joint limits or below the table" if clearance == -math.inf else \
                    f"{clearance:.2f} m from the person (needs {full:.2f} m)"
                return self._result(False, [], f"no path: waypoint {i + 1} of {len(goals)} is {what}", clearance,
                                    False, 0)
        start_clearance = self._clearance(q0, side)
        out: list[np.ndarray] = []
        least, vias, direct = math.inf, 0, True
        prev, bound = q0, (start_clearance if start_clearance < full else None)
        for i, goal in enumerate(goals):
            ok, clearance = self._segment(prev, goal, side, bound)
            if ok:
                out.append(goal)
            else:
                direct = False
                leg = self._detour(prev, goal, side, bound)
                if leg is None:
                    return self._result(False, [], f"no path: no clear detour found for leg {i + 1} of {len(goals)}",
                                        start_clearance, False, vias)
                points, clearance = leg
                out.extend(points)
                vias += len(points) - 1
            least = min(least, clearance)
            prev, bound = goal, None
        reason = "the planned path is clear" if direct else f"detour with {vias} via-point(s)"
        return self._result(True, out, reason, least, direct, vias)

    def _detour(self, qa: np.ndarray, qb: np.ndarray, side: HumanSide | None,
                bound: float | None) -> tuple[list[np.ndarray], float] | None:  # fmt: skip
        full = self.settings.clearance_m
        candidates = [v for v in self._candidates(qa, qb) if self._config_ok(v, side, full)[0]]
        candidates.sort(key=lambda v: self._travel_s(qa, v) + self._travel_s(v, qb))
        first_ok: list[np.ndarray] = []
        last_ok: list[np.ndarray] = []
        for v in candidates:
            ok1, c1 = self._segment(qa, v, side, bound)
            if not ok1:
                continue
            ok2, c2 = self._segment(v, qb, side, None)
            if ok2:
                return [v, qb], min(c1, c2)
            if len(first_ok) < _PAIR_CANDIDATES:
                first_ok.append(v)
        if not first_ok:
            return None
        for v in candidates:
            if len(last_ok) >= _PAIR_CANDIDATES:
                break
            if self._segment(v, qb, side, None)[0]:
                last_ok.append(v)
        pairs = sorted(itertools.product(first_ok, last_ok),
                       key=lambda p: self._travel_s(qa, p[0]) + self._travel_s(p[0], p[1]) + self._travel_s(p[1], qb))
        for v1, v2 in pairs:
            if v1 is v2:
                continue
            ok, c = self._segment(v1, v2, side, None)
            if ok:
                return [v1, v2, qb], c
        return None

    def _candidates(self, qa: np.ndarray, qb: np.ndarray) -> list[np.ndarray]:
        mid = 0.5 * (qa + qb)
        out = []
        for d0, d1, d2 in _FIXED_DELTAS_RAD:
            v = mid.copy()
            v[:3] += (d0, d1, d2)
            out.append(v)
        rng = np.random.default_rng([self.settings.seed, 7])
        sigma = np.array([0.9, 0.7, 0.9, 0.6, 0.6, 0.6])
        for _ in range(self.settings.samples):
            out.append(mid + rng.normal(0.0, 1.0, 6) * sigma)
        lo, hi = self.limits.q_min_rad, self.limits.q_max_rad
        return [v for v in out if (v >= lo).all() and (v <= hi).all()]

    def _travel_s(self, q0: np.ndarray, q1: np.ndarray) -> float:
        return float(np.max(np.abs(q1 - q0) / self._speed))

    def _result(self, found: bool, points: list[np.ndarray], reason: str, least: float, direct: bool,
                vias: int) -> ReplanResult:  # fmt: skip
        wp = tuple(tuple(float(x) for x in p) for p in points)
        return ReplanResult(found, wp, reason, float(least), direct, vias, self._checked)


def remaining_waypoints(q_rad, start_rad, targets_rad) -> list[np.ndarray]:
    """The targets of a piecewise-straight motion ``start → targets[0] → targets[1] → …`` still ahead of ``q``.

    The segment nearest to ``q`` in joint space (the robot may be off the path after a stop)
    decides: on segment k the remaining targets are ``targets[k:]``.
    """
    q = np.asarray(q_rad, dtype=float)
    pts = [np.asarray(start_rad, dtype=float)] + [np.asarray(w, dtype=float) for w in targets_rad]
    best, best_d = 0, math.inf
    for k in range(len(pts) - 1):
        a, d = pts[k], pts[k + 1] - pts[k]
        u = float(np.clip(np.dot(q - a, d) / max(float(np.dot(d, d)), 1e-12), 0.0, 1.0))
        dist = float(np.linalg.norm(q - (a + u * d)))
        if dist < best_d - 1e-12:
            best, best_d = k, dist
    return pts[best + 1:]
