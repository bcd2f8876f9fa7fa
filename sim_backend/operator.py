"""The simulated operator: a person as capsules around the robot's table, driven by an explicit time.

The body is six capsules in the robot base frame (metres): torso, head, and the upper arm and
forearm (to the palm) of each side. Its motion is a script of :class:`Keyframe` s — where the
person stands, which way they face, how far they lean over the table, where each hand is —
interpolated with a minimum-jerk blend, so positions and velocities are smooth and the same
time always gives the same capsules. Time is an argument, never a clock: the in-process
simulator passes virtual time, the publisher real time.

- :func:`demo_scene`: the README's scene on a fixed clock — the operator walks from a shelf to a
  hand-over area, works there in the robot's path, steps back, comes back, walks away (periodic);
  :class:`DemoStage` holds its places and :class:`LiveOperator` lets ``cellctl demo`` cue the
  same moves live (the operator there answers the robot's prompts and steps back when asked).
- :func:`random_scene`: seeded walks between the table and the shelves, with random reaches
  into the shared space.
- :class:`OperatorSource`: the operator as a human-tracking source in the loop's own time.
- :class:`OperatorPublisher` / ``python -m sim_backend.operator``: the operator sent over the
  UDP feed that a real tracker uses (:mod:`cellctl.tracking.schema`).

A behaviour model (reacting to the robot, answering prompts) can build on this: it produces
keyframes (:meth:`ScriptedOperator.extend`) ahead of time; the body and the feed stay the same.
"""

from __future__ import annotations

import argparse
import math
import socket
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

BODY_PARTS = ("torso", "head", "left_upper_arm", "left_forearm", "right_upper_arm", "right_forearm")
Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Body:
    """Body dimensions (an adult of about 1.75 m) and capsule radii, metres."""

    floor_z_m: float = -0.85  # the floor in the base frame (the robot stands on a table)
    hip_height_m: float = 0.95
    neck_height_m: float = 1.47
    shoulder_height_m: float = 1.42
    shoulder_half_width_m: float = 0.19
    head_height_m: float = 1.62  # centre of the head
    upper_arm_m: float = 0.30
    forearm_m: float = 0.36  # elbow to the palm
    torso_radius_m: float = 0.20
    head_radius_m: float = 0.12
    upper_arm_radius_m: float = 0.08
    forearm_radius_m: float = 0.07

    def radii_m(self) -> np.ndarray:
        r_u, r_f = self.upper_arm_radius_m, self.forearm_radius_m
        return np.array([self.torso_radius_m, self.head_radius_m, r_u, r_f, r_u, r_f])


# hand position relative to its shoulder in the body frame (x forward, y left, z up): arms hanging
REST_HAND: Vec3 = (0.06, 0.0, -0.62)


@dataclass(frozen=True)
class Pose:
    """Where the person is: feet centre (x, y) on the floor, heading, lean, hands.

    ``yaw_rad`` is the direction the person faces (0 = base +x). ``lean_m`` moves the shoulders
    forward (bending over the table). Hands are relative to their shoulder in the body frame.
    """

    x_m: float
    y_m: float
    yaw_rad: float = 0.0
    lean_m: float = 0.0
    left_hand: Vec3 = REST_HAND
    right_hand: Vec3 = REST_HAND

    def facing(self, x_m: float, y_m: float) -> Pose:
        """The same pose turned towards a point on the floor plan."""
        return replace(self, yaw_rad=math.atan2(y_m - self.y_m, x_m - self.x_m))

    def rest(self) -> Pose:
        return replace(self, left_hand=REST_HAND, right_hand=REST_HAND, lean_m=0.0)


@dataclass(frozen=True)
class Keyframe:
    t_s: float
    pose: Pose


@dataclass(frozen=True)
class OperatorSample:
    """The body at one instant: capsules and their velocities, base frame, SI units."""

    t_s: float
    names: tuple[str, ...]
    a_m: np.ndarray  # (6, 3)
    b_m: np.ndarray  # (6, 3)
    radius_m: np.ndarray  # (6,)
    velocity_m_s: np.ndarray  # (6, 3): per capsule, the velocity of its faster end point
    pose: Pose


def _min_jerk(tau: float) -> float:
    tau = min(max(tau, 0.0), 1.0)
    return tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau))


def _wrap(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def blend(p: Pose, q: Pose, w: float) -> Pose:
    """Pose between p (w = 0) and q (w = 1); the heading turns the short way."""

    def mix(a: Vec3, b: Vec3) -> Vec3:
        return tuple(x + w * (y - x) for x, y in zip(a, b, strict=True))  # type: ignore[return-value]

    return Pose(
        x_m=p.x_m + w * (q.x_m - p.x_m),
        y_m=p.y_m + w * (q.y_m - p.y_m),
        yaw_rad=p.yaw_rad + w * _wrap(q.yaw_rad - p.yaw_rad),
        lean_m=p.lean_m + w * (q.lean_m - p.lean_m),
        left_hand=mix(p.left_hand, q.left_hand),
        right_hand=mix(p.right_hand, q.right_hand),
    )


class ScriptedOperator:
    """A person following keyframes; ``period_s`` repeats the script (its last pose must equal its first)."""

    def __init__(self, keyframes: Sequence[Keyframe], body: Body | None = None, period_s: float | None = None) -> None:
        if not keyframes:
            raise ValueError("a script needs at least one keyframe")
        times = [k.t_s for k in keyframes]
        if any(b < a for a, b in zip(times, times[1:], strict=False)):
            raise ValueError("keyframe times must not decrease")
        if period_s is not None and not period_s > times[-1] - times[0]:
            raise ValueError("period_s must be longer than the script")
        self.keyframes: list[Keyframe] = list(keyframes)
        self.body = body or Body()
        self.period_s = period_s
        self._radii = self.body.radii_m()

    def extend(self, keyframes: Sequence[Keyframe]) -> None:
        """Append keyframes (not earlier than the last one), e.g. from a behaviour model."""
        for k in keyframes:
            if k.t_s < self.keyframes[-1].t_s:
                raise ValueError(f"keyframe at {k.t_s} s is earlier than the script's end {self.keyframes[-1].t_s} s")
            self.keyframes.append(k)

    @property
    def duration_s(self) -> float:
        return self.period_s if self.period_s is not None else self.keyframes[-1].t_s

    def pose_at(self, t_s: float) -> Pose:
        frames = self.keyframes
        t0 = frames[0].t_s
        if self.period_s is not None:
            t_s = t0 + (t_s - t0) % self.period_s
            frames = [*frames, Keyframe(t0 + self.period_s, frames[0].pose)]
        if t_s <= frames[0].t_s:
            return frames[0].pose
        for k0, k1 in zip(frames, frames[1:], strict=False):
            if t_s < k1.t_s:
                span = k1.t_s - k0.t_s
                return blend(k0.pose, k1.pose, _min_jerk((t_s - k0.t_s) / span) if span > 0 else 1.0)
        return frames[-1].pose

    def capsules_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Capsule end points (a, b), each (6, 3), base frame."""
        return body_capsules(self.pose_at(t_s), self.body)

    def sample(self, t_s: float, dt_s: float = 1e-3) -> OperatorSample:
        """Capsules at ``t_s`` with velocities by a central difference over ± ``dt_s``."""
        pose = self.pose_at(t_s)
        points = np.array(
            [skeleton_points(p, self.body) for p in (pose, self.pose_at(t_s + dt_s), self.pose_at(t_s - dt_s))]
        )
        a3, b3 = points[:, _CAPSULE_A], points[:, _CAPSULE_B]
        va = (a3[1] - a3[2]) / (2.0 * dt_s)
        vb = (b3[1] - b3[2]) / (2.0 * dt_s)
        faster_b = np.einsum("ij,ij->i", vb, vb) > np.einsum("ij,ij->i", va, va)
        velocity = np.where(faster_b[:, None], vb, va)
        return OperatorSample(t_s, BODY_PARTS, a3[0], b3[0], self._radii.copy(), velocity, pose)


# the skeleton's points, and which of them are each capsule's end points
_SKELETON = (
    "hip", "neck", "head_low", "head_high", "l_shoulder", "l_elbow", "l_palm", "r_shoulder", "r_elbow", "r_palm",
)  # fmt: skip
_CAPSULE_A = np.array([0, 2, 4, 5, 7, 8])
_CAPSULE_B = np.array([1, 3, 5, 6, 8, 9])


def body_capsules(pose: Pose, body: Body) -> tuple[np.ndarray, np.ndarray]:
    """The six capsules of a pose: (a, b) end points, (6, 3) each, in the base frame."""
    points = np.array(skeleton_points(pose, body))
    return points[_CAPSULE_A], points[_CAPSULE_B]


def skeleton_points(pose: Pose, body: Body) -> list[tuple[float, float, float]]:
    """The ten skeleton points of :data:`_SKELETON` in the base frame (plain floats: fast for one pose)."""
    lean = pose.lean_m
    local = [
        (0.0, 0.0, body.hip_height_m),
        (lean, 0.0, body.neck_height_m),
        (1.15 * lean, 0.0, body.head_height_m - 0.04),
        (1.15 * lean, 0.0, body.head_height_m + 0.05),
    ]
    for side, hand in ((1.0, pose.left_hand), (-1.0, pose.right_hand)):
        shoulder = (lean, side * body.shoulder_half_width_m, body.shoulder_height_m)
        local += [shoulder, *_arm_ik(shoulder, hand, side, body.upper_arm_m, body.forearm_m)]
    c, s = math.cos(pose.yaw_rad), math.sin(pose.yaw_rad)
    x0, y0, z0 = pose.x_m, pose.y_m, body.floor_z_m
    return [(c * x - s * y + x0, s * x + c * y + y0, z + z0) for x, y, z in local]


def _arm_ik(shoulder: Vec3, hand_rel: Vec3, side: float, l1: float, l2: float) -> tuple[Vec3, Vec3]:
    """Elbow and palm (body frame) for a hand target relative to the shoulder.

    A target out of reach gives an arm stretched towards it; the elbow points down, out and back.
    """
    hx, hy, hz = hand_rel
    dist = math.sqrt(hx * hx + hy * hy + hz * hz)
    ux, uy, uz = (hx / dist, hy / dist, hz / dist) if dist > 1e-9 else (0.0, 0.0, -1.0)
    d = min(max(dist, abs(l1 - l2) + 1e-3), l1 + l2 - 1e-4)
    wx, wy, wz = -0.3, 0.5 * side, -1.0  # elbow hint, made perpendicular to the shoulder-hand line
    dot = wx * ux + wy * uy + wz * uz
    wx, wy, wz = wx - ux * dot, wy - uy * dot, wz - uz * dot
    norm = math.sqrt(wx * wx + wy * wy + wz * wz)
    wx, wy, wz = wx / norm, wy / norm, wz / norm
    cos_t = (l1 * l1 + d * d - l2 * l2) / (2.0 * l1 * d)
    sin_t = math.sqrt(max(0.0, 1.0 - cos_t * cos_t))
    ex, ey, ez = cos_t * ux + sin_t * wx, cos_t * uy + sin_t * wy, cos_t * uz + sin_t * wz
    sx, sy, sz = shoulder
    return (sx + l1 * ex, sy + l1 * ey, sz + l1 * ez), (sx + d * ux, sy + d * uy, sz + d * uz)


def reach(pose: Pose, side: str, target_in_base: Vec3, body: Body | None = None) -> Pose:
    """The pose with one hand ("left" / "right") moved to a point in the base frame (as far as it reaches)."""
    body = body or Body()
    c, s = math.cos(pose.yaw_rad), math.sin(pose.yaw_rad)
    sign = 1.0 if side == "left" else -1.0
    shoulder_body = np.array([pose.lean_m, sign * body.shoulder_half_width_m, body.shoulder_height_m])
    feet = np.array([pose.x_m, pose.y_m, body.floor_z_m])
    rel_base = np.asarray(target_in_base, dtype=float) - feet
    rel_body = np.array([c * rel_base[0] + s * rel_base[1], -s * rel_base[0] + c * rel_base[1], rel_base[2]])
    hand = tuple(float(x) for x in rel_body - shoulder_body)
    return replace(pose, **{f"{side}_hand": hand})


# ---------------------------------------------------------------------------------- scenes
TABLE_FRONT_X_M = 1.20  # where an operator stands across the table from the robot
SHELF_A = (2.6, -1.8)
SHELF_B = (2.6, 1.8)


@dataclass(frozen=True)
class DemoStage:
    """Where the demo's operator works, steps back to and fetches things from (floor plan, base frame, metres).

    The operator works at the table edge in front of a hand-over area (``area_xy_m``, where the robot
    puts its parts down), hands on the table at ``hands_x_m``: in the robot's way. Stepping back moves
    them ``step_back_m`` (dx, dy), diagonally back from the table and away from its middle: far
    enough that the robot's approach to the area no longer has to slow for them (``cellctl demo``'s
    route; tests/unit/test_demo.py). ``shelf_xy_m`` is where they come from and go to.
    """

    area_xy_m: tuple[float, float] = (0.6, 0.45)  # task.areas "left" of the default config
    station_x_m: float = TABLE_FRONT_X_M
    hands_x_m: float = 0.98
    lean_m: float = 0.1
    step_back_m: tuple[float, float] = (1.3, 0.6)
    shelf_xy_m: tuple[float, float] = SHELF_B
    walk_speed_m_s: float = 1.25  # walking speed (the peak of a walk's min-jerk blend)
    step_back_s: float = 2.4  # time to step back (a few quick steps, still facing the table)

    def station(self) -> Pose:
        return Pose(self.station_x_m, self.area_xy_m[1], yaw_rad=math.pi)

    def working(self, body: Body | None = None) -> Pose:
        """At the station, leaning over the table edge, both hands on the table in front of the area."""
        body = body or Body()
        y = self.area_xy_m[1]
        pose = replace(self.station(), lean_m=self.lean_m)
        pose = reach(pose, "left", (self.hands_x_m, y + 0.15, 0.06), body)
        return reach(pose, "right", (self.hands_x_m, y - 0.15, 0.06), body)

    def stepped_back(self) -> Pose:
        dx, dy = self.step_back_m
        return Pose(self.station_x_m + dx, self.area_xy_m[1] + dy, yaw_rad=math.pi)

    def at_shelf(self) -> Pose:
        """At the shelf, facing the table."""
        return Pose(*self.shelf_xy_m).facing(self.station_x_m, self.area_xy_m[1])

    def leaving(self) -> Pose:
        """At the shelf, having walked there from the table (facing away from it)."""
        shelf = self.at_shelf()
        return replace(shelf, yaw_rad=shelf.yaw_rad + math.pi)

    @classmethod
    def for_area(cls, area_xyz_m: Sequence[float], **changes: Any) -> DemoStage:
        """The stage for a hand-over area: stepping back and the shelf on the area's side of the table."""
        x, y = float(area_xyz_m[0]), float(area_xyz_m[1])
        side = 1.0 if y >= 0.0 else -1.0
        dx, dy = cls.step_back_m
        values = {"area_xy_m": (x, y), "step_back_m": (dx, side * abs(dy)),
                  "shelf_xy_m": SHELF_B if side > 0 else SHELF_A}  # fmt: skip
        return cls(**{**values, **changes})


def walk_time_s(a: Pose, b: Pose, speed_m_s: float) -> float:
    """How long a person takes from pose ``a`` to ``b``: a posture change, or a walk peaking at ``speed_m_s``."""
    distance = math.hypot(b.x_m - a.x_m, b.y_m - a.y_m)
    if distance < 0.05:
        return 0.8
    return 0.4 + 1.875 * distance / speed_m_s  # a min-jerk blend peaks at 1.875× its mean speed


def turn_time_s(a: Pose, b: Pose) -> float:
    """How long turning on the spot from ``a``'s heading to ``b``'s takes (about 150°/s, at least 0.3 s)."""
    return 0.3 + 0.4 * abs(_wrap(b.yaw_rad - a.yaw_rad))


def walk_frames(t_s: float, start: Pose, goal: Pose, speed_m_s: float) -> list[Keyframe]:
    """Keyframes after ``t_s`` of a walk: turn towards the goal (arms down), walk, arrive in the goal's pose."""
    if math.hypot(goal.x_m - start.x_m, goal.y_m - start.y_m) < 0.05:
        return [Keyframe(t_s + walk_time_s(start, goal, speed_m_s), goal)]
    turned = start.rest().facing(goal.x_m, goal.y_m)
    t_turned = t_s + turn_time_s(start, turned)
    return [Keyframe(t_turned, turned), Keyframe(t_turned + walk_time_s(start, goal, speed_m_s), goal)]


class LiveOperator(ScriptedOperator):
    """A person whose plan changes while the scene runs: :meth:`go` and :meth:`walk` replace what is left of it.

    The body starts from where it is at that moment (at rest: a min-jerk blend from there), so a
    behaviour model or a demo director can send the person somewhere at any time.
    """

    def __init__(self, start: Pose, body: Body | None = None) -> None:
        super().__init__([Keyframe(0.0, start)], body)

    def go(self, t_s: float, pose: Pose, duration_s: float) -> float:
        """From the pose at scene time ``t_s`` to ``pose`` in ``duration_s`` (no turn); returns the arrival time."""
        end_s = t_s + max(float(duration_s), 0.05)
        self.keyframes = [Keyframe(t_s, self.pose_at(t_s)), Keyframe(end_s, pose)]
        return end_s

    def walk(self, t_s: float, pose: Pose, speed_m_s: float) -> float:
        """Turn towards ``pose`` and walk there (peak speed ``speed_m_s``); returns the arrival time."""
        current = self.pose_at(t_s)
        self.keyframes = [Keyframe(t_s, current), *walk_frames(t_s, current, pose, speed_m_s)]
        return self.keyframes[-1].t_s

    def goal(self) -> Pose:
        return self.keyframes[-1].pose


DEMO_PERIOD_S = 30.0


def demo_scene(body: Body | None = None, stage: DemoStage | None = None) -> ScriptedOperator:
    """The README's scene on a fixed clock, 30 s, repeating (``cellctl demo`` cues the same moves live).

    From the shelf to the hand-over area on the left, working there in the robot's path (~5 s);
    stepping back (~6 s, as if asked to) and staying back while the robot passes; back to work
    (~14 s); walking away to the shelf (~24 s), and from there the scene starts over. The robot of
    ``cellctl demo`` brings its parts to that area (``cellctl.demo``).
    """
    body = body or Body()
    stage = stage or DemoStage()
    shelf, working, back = stage.at_shelf(), stage.working(body), stage.stepped_back()
    v = stage.walk_speed_m_s
    frames = [Keyframe(0.0, shelf), Keyframe(0.5, shelf), *walk_frames(0.5, shelf, working, v)]
    frames += [Keyframe(6.0, working), Keyframe(6.0 + stage.step_back_s, back), Keyframe(14.0, back),
               Keyframe(14.0 + walk_time_s(back, working, v), working), Keyframe(24.0, working)]
    frames += walk_frames(24.0, working, stage.leaving(), v)  # then turns round at the shelf (the period's wrap)
    if frames[-1].t_s > DEMO_PERIOD_S - 1.0:
        raise ValueError("the demo stage's walks do not fit into the scene's period")
    return ScriptedOperator(frames, body, period_s=DEMO_PERIOD_S)


@dataclass(frozen=True)
class RandomSceneParams:
    """Distributions of :func:`random_scene` (uniform ranges)."""

    walk_speed_m_s: tuple[float, float] = (0.6, 1.3)
    dwell_s: tuple[float, float] = (1.0, 5.0)
    reach_probability: float = 0.6  # at a table station
    reach_s: tuple[float, float] = (0.6, 1.5)  # time to move the hand out (and back)
    hold_s: tuple[float, float] = (0.5, 3.0)
    table_y_m: tuple[float, float] = (-0.6, 0.6)
    shared_space_x_m: tuple[float, float] = (0.55, 0.9)  # where hands reach to (base frame)
    shared_space_z_m: tuple[float, float] = (0.0, 0.3)
    stations: tuple[tuple[float, float], ...] = field(default=(SHELF_A, SHELF_B, (1.9, 0.0), (0.3, 1.4)))


def random_scene(seed: int, duration_s: float, params: RandomSceneParams | None = None) -> ScriptedOperator:
    """Seeded random motion around the table: walk, dwell, reach into the shared space; deterministic per seed."""
    params = params or RandomSceneParams()
    rng = np.random.default_rng(seed)
    body = Body()
    pose = Pose(*params.stations[0])
    t_s = 0.0
    frames = [Keyframe(0.0, pose)]
    while t_s < duration_s:
        to_table = rng.random() < 0.5
        if to_table:
            goal = Pose(TABLE_FRONT_X_M, float(rng.uniform(*params.table_y_m)), yaw_rad=math.pi)
        else:
            x, y = params.stations[int(rng.integers(len(params.stations)))]
            goal = Pose(x, y)
        distance = math.hypot(goal.x_m - pose.x_m, goal.y_m - pose.y_m)
        if distance > 0.05:
            turned = pose.facing(goal.x_m, goal.y_m)
            t_s += 0.5
            frames.append(Keyframe(t_s, turned))
            t_s += 1.875 * distance / float(rng.uniform(*params.walk_speed_m_s))  # min-jerk peak = 1.875 × mean
            goal = goal if to_table else replace(goal, yaw_rad=turned.yaw_rad)
            frames.append(Keyframe(t_s, goal))
        pose = goal
        t_s += float(rng.uniform(*params.dwell_s))
        frames.append(Keyframe(t_s, pose))
        if to_table and rng.random() < params.reach_probability:
            side = "right" if rng.random() < 0.5 else "left"
            target = (
                float(rng.uniform(*params.shared_space_x_m)),
                pose.y_m + float(rng.uniform(-0.3, 0.3)),
                float(rng.uniform(*params.shared_space_z_m)),
            )
            reaching = reach(replace(pose, lean_m=float(rng.uniform(0.0, 0.2))), side, target, body)
            t_s += float(rng.uniform(*params.reach_s))
            frames.append(Keyframe(t_s, reaching))
            t_s += float(rng.uniform(*params.hold_s))
            frames.append(Keyframe(t_s, reaching))
            t_s += float(rng.uniform(*params.reach_s))
            frames.append(Keyframe(t_s, pose))
    return ScriptedOperator(frames, body)


SCENES: dict[str, Callable[..., ScriptedOperator]] = {
    "demo": lambda seed=0, duration_s=60.0: demo_scene(),
    "random": lambda seed=0, duration_s=60.0: random_scene(seed, duration_s),
}


def make_scene(name: str, seed: int = 0, duration_s: float = 3600.0) -> ScriptedOperator:
    if name not in SCENES:
        raise ValueError(f"unknown operator scene {name!r}; known scenes: {', '.join(sorted(SCENES))}")
    return SCENES[name](seed=seed, duration_s=duration_s)


# ---------------------------------------------------------------------------------- sources
class OperatorSource:
    """The simulated operator as a human-tracking source, in the loop's own time (virtual or real).

    The scene starts at the first ``poll``. It is sampled at ``rate_hz`` like a real tracker and
    held in between, each sample stamped with the time it was taken.
    """

    name = "sim"

    def __init__(self, operator: ScriptedOperator, rate_hz: float = 50.0) -> None:
        from cellctl.safety import HumanState  # imported here: sim_backend may use cellctl, not vice versa

        self._human_state = HumanState
        self.operator = operator
        self.period_s = 1.0 / float(rate_hz)
        self._t0: float | None = None
        self._next_sample_s = -math.inf
        self._latest = None
        self._samples = 0

    @classmethod
    def from_config(cls, config: Any, **options: Any) -> OperatorSource:
        human = config.human
        scene = options.pop("scene", getattr(human, "sim_scene", "demo"))
        seed = options.pop("seed", getattr(human, "sim_seed", 0))
        options.setdefault("rate_hz", getattr(human, "sim_rate_hz", 50.0))
        return cls(make_scene(scene, seed), **options)

    def poll(self, now_s: float) -> Any:
        if self._t0 is None:
            self._t0 = now_s
        if now_s >= self._next_sample_s:
            sample = self.operator.sample(now_s - self._t0)
            self._latest = self._human_state(
                a_m=sample.a_m,
                b_m=sample.b_m,
                radius_m=sample.radius_m,
                stamp_s=now_s,
                velocity_m_s=sample.velocity_m_s,
                names=sample.names,
            )
            self._samples += 1
            following = self._next_sample_s + self.period_s  # keep the cadence, but never catch up in bursts
            self._next_sample_s = following if following > now_s else now_s + self.period_s
        return self._latest

    def stats(self) -> dict[str, Any]:
        return {"samples": self._samples, "rate_hz": 1.0 / self.period_s}

    def close(self) -> None:
        return None


class OperatorPublisher:
    """Sends the operator over the UDP human feed at ``rate_hz``, stamped with the wall clock."""

    def __init__(
        self,
        operator: ScriptedOperator,
        address: tuple[str, int],
        rate_hz: float = 50.0,
        wall: Callable[[], float] = time.time,
    ) -> None:
        from cellctl.tracking.schema import encode_sample

        self._encode = encode_sample
        self.operator, self.address, self.period_s, self._wall = operator, address, 1.0 / rate_hz, wall
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        self.seq = 0
        self.dropped = 0

    def send(self, t_scene_s: float) -> bytes:
        """Send the body at scene time ``t_scene_s``; returns the datagram."""
        sample = self.operator.sample(t_scene_s)
        data = self._encode(
            self._wall(), sample.names, sample.a_m, sample.b_m, sample.radius_m, sample.velocity_m_s, seq=self.seq
        )
        self.seq += 1
        try:
            self._sock.sendto(data, self.address)
        except OSError:  # buffer full or nobody listening (ICMP): a tracker just loses the datagram
            self.dropped += 1
        return data

    def run(self, duration_s: float | None = None, should_stop: Callable[[], bool] = lambda: False) -> int:
        """Publish in real time until ``duration_s`` or ``should_stop()``; returns datagrams sent."""
        start = time.monotonic()
        next_s = start
        while not should_stop():
            now = time.monotonic()
            if duration_s is not None and now - start >= duration_s:
                break
            self.send(now - start)
            next_s += self.period_s
            time.sleep(max(0.0, next_s - time.monotonic()))
        return self.seq

    def close(self) -> None:
        self._sock.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim_backend.operator", description=OperatorPublisher.__doc__)
    parser.add_argument("--host", default="127.0.0.1", help="where the human feed listens")
    parser.add_argument("--port", type=int, default=30400, help="UDP port of the human feed")
    parser.add_argument("--scene", default="demo", choices=sorted(SCENES))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rate", type=float, default=50.0, help="datagrams per second")
    parser.add_argument("--duration", type=float, default=None, help="seconds (default: until killed)")
    args = parser.parse_args(argv)
    publisher = OperatorPublisher(make_scene(args.scene, args.seed), (args.host, args.port), args.rate)
    try:
        publisher.run(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        publisher.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
