"""Point-at: the pointing ray from the arm's landmarks, intersected with the table, mapped to a named area.

Geometry (``reference/fusion.md`` §5.5), all in metres in the robot base frame:

- the ray starts at the wrist and follows the forearm, ``d_arm = wrist - elbow``; when the hand of
  that arm is detected with a straight index finger, the direction is refined towards the finger,
  ``d_finger = index tip (8) - index MCP (5)``, by an inverse-variance weighted mean of the two unit
  vectors, and the ray then starts at the fingertip;
- the table is the plane ``z = gestures.table_z_m``; with ``p(t) = a + t d`` the hit is at
  ``t = (z_table - a_z) / d_z``; the ray misses when it is flatter than
  ``gestures.min_ray_table_angle_rad`` to the plane ("parallel"), when ``t <= 0`` (pointing up or
  away from the table, "away"), or when the hit is farther than ``gestures.max_ray_length_m``
  along the ray ("too-far");
- the hit maps to the nearest area of ``task.areas`` within ``gestures.max_area_distance_m``,
  otherwise to no area ("no-area").

Angular uncertainty (1 sigma, rad): the direction noise of each segment is
``sqrt(2) * noise / segment_length`` (``gestures.landmark_noise_m``; hand landmarks count with
0.4 of it); arm and finger combine as independent estimates (inverse variance), and
``sigma = sqrt(bias^2 + combined_noise^2 + (half the arm-finger angle)^2)``, where
``gestures.pointing_bias_rad`` models how well people aim. :class:`PointAtFilter` adds the
spread of the ray over its median window (R1); it changes the chosen area only while the ray holds
still (spread at most ``gestures.pointing_max_spread_rad``: not while the arm sweeps up or down)
and only to an area nearer by ``gestures.area_hysteresis_m``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from cellctl.config import CellConfig
from cellctl.gestures.features import assign_hands
from cellctl.gestures.frames import (
    ELBOW,
    H_INDEX_DIP,
    H_INDEX_MCP,
    H_INDEX_PIP,
    H_INDEX_TIP,
    SHOULDER,
    WRIST,
    LandmarkFrame,
)
from cellctl.gestures.geometry import SensorGeometry

HAND_NOISE_FACTOR = 0.4  # hand landmarks are relatively more precise than pose landmarks
MIN_EXTENSION = 0.6  # shoulder-wrist distance over arm length below which an arm is not pointing
MIN_POINTING_SCORE = 0.3  # extension x sin(angle of shoulder->wrist from straight down)
MAX_FINGER_ARM_ANGLE_RAD = math.radians(35.0)
MIN_FINGER_STRAIGHTNESS = 0.9


class PointAtError(ValueError):
    """Point-at cannot work on this input (e.g. landmarks that are not metric)."""


@dataclass(frozen=True, eq=False)
class PointAtSettings:
    areas: dict[str, np.ndarray]
    table_z_m: float = 0.0
    max_area_distance_m: float = 0.25
    max_ray_length_m: float = 3.0
    min_ray_table_angle_rad: float = 0.1
    visibility_threshold: float = 0.5
    landmark_noise_m: float = 0.01
    pointing_bias_rad: float = 0.05
    filter_frames: int = 9
    area_hysteresis_m: float = 0.05
    max_spread_rad: float = 0.1

    @classmethod
    def from_config(cls, config: CellConfig) -> PointAtSettings:
        g = config.gestures
        return cls(
            areas={name: np.array(c, dtype=np.float64) for name, c in config.task.areas.items()},
            table_z_m=g.table_z_m,
            max_area_distance_m=g.max_area_distance_m,
            max_ray_length_m=g.max_ray_length_m,
            min_ray_table_angle_rad=g.min_ray_table_angle_rad,
            visibility_threshold=g.visibility_threshold,
            landmark_noise_m=g.landmark_noise_m,
            pointing_bias_rad=g.pointing_bias_rad,
            filter_frames=g.pointing_filter_frames,
            area_hysteresis_m=g.area_hysteresis_m,
            max_spread_rad=g.pointing_max_spread_rad,
        )


@dataclass(frozen=True)
class PointingRay:
    """A pointing ray in the base frame."""

    origin_in_base_m: tuple[float, float, float]
    direction_in_base: tuple[float, float, float]  # unit
    uncertainty_rad: float
    side: str  # "left" | "right" (anatomical)
    used_finger: bool


@dataclass(frozen=True)
class PointAtResult:
    """Where a ray meets the table and which area that is; ``reason`` is "hit" or why there is no area."""

    area: str | None
    reason: str  # "hit" | "no-arm" | "parallel" | "away" | "too-far" | "no-area" | "unsteady"
    hit_in_base_m: tuple[float, float, float] | None = None
    distance_to_area_m: float | None = None
    uncertainty_rad: float | None = None
    ray: PointingRay | None = None
    steady: bool = True  # filtered results: the ray has held still over the filter window


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _angle(u: np.ndarray, v: np.ndarray) -> float:
    return float(np.arccos(np.clip(np.dot(_unit(u), _unit(v)), -1.0, 1.0)))


def pointing_ray(frame: LandmarkFrame, geometry: SensorGeometry, settings: PointAtSettings,
                 side: int | None = None) -> PointingRay | None:
    """The pointing ray of the pointing arm (or of ``side``: 0 left, 1 right); None if no arm points.

    The pointing arm is the one with the largest ``extension * sin(angle from hanging)``, where
    extension is the shoulder-wrist distance over the arm's length: a hanging arm is straight but
    not raised, an arm akimbo is raised but not extended.
    """
    if not frame.metric:
        raise PointAtError("point-at needs metric landmarks (metres in the sensor frame); this source gives "
                           "normalised image coordinates")
    pose = geometry.to_base(frame.pose_xyz)
    visible = frame.pose_visibility >= settings.visibility_threshold
    best: tuple[float, int] | None = None
    for s in (0, 1) if side is None else (side,):
        if not (visible[SHOULDER[s]] and visible[ELBOW[s]] and visible[WRIST[s]]):
            continue
        upper = np.linalg.norm(pose[ELBOW[s]] - pose[SHOULDER[s]])
        fore = np.linalg.norm(pose[WRIST[s]] - pose[ELBOW[s]])
        if fore < 1e-3:
            continue
        reach = pose[WRIST[s]] - pose[SHOULDER[s]]
        extension = np.linalg.norm(reach) / max(upper + fore, 1e-9)
        # A pointing arm is extended *and* raised away from hanging straight down.
        raised = math.sqrt(max(0.0, 1.0 - (float(-reach[2]) / max(np.linalg.norm(reach), 1e-9)) ** 2))
        if float(-reach[2]) < 0.0:
            raised = 1.0
        score = extension * raised
        if extension >= MIN_EXTENSION and score >= MIN_POINTING_SCORE and (best is None or score > best[0]):
            best = (score, s)
    if best is None:
        return None
    s = best[1]
    elbow, wrist = pose[ELBOW[s]], pose[WRIST[s]]
    fore_m = float(np.linalg.norm(wrist - elbow))
    d_arm = _unit(wrist - elbow)
    noise_arm = math.sqrt(2.0) * settings.landmark_noise_m / fore_m
    direction, origin, noise, disagreement, used_finger = d_arm, wrist, noise_arm, 0.0, False
    finger = _finger_ray(frame, geometry, settings, s)
    if finger is not None:
        d_finger, tip, finger_m = finger
        if _angle(d_finger, d_arm) <= MAX_FINGER_ARM_ANGLE_RAD:
            noise_finger = math.sqrt(2.0) * HAND_NOISE_FACTOR * settings.landmark_noise_m / finger_m
            w_arm, w_finger = 1.0 / max(noise_arm, 1e-9) ** 2, 1.0 / max(noise_finger, 1e-9) ** 2
            direction = _unit(w_arm * d_arm + w_finger * d_finger)
            noise = (w_arm + w_finger) ** -0.5
            disagreement = 0.5 * _angle(d_arm, d_finger)
            origin, used_finger = tip, True
    # The aiming bias is common to both estimates, so it is added after combining them.
    sigma = math.sqrt(settings.pointing_bias_rad**2 + noise**2 + disagreement**2)
    return PointingRay(tuple(map(float, origin)), tuple(map(float, direction)), float(sigma),
                       "left" if s == 0 else "right", used_finger)


def _finger_ray(frame: LandmarkFrame, geometry: SensorGeometry, settings: PointAtSettings, side: int
                ) -> tuple[np.ndarray, np.ndarray, float] | None:
    """(direction, tip, length) of a straight index finger of the hand on ``side``, or None."""
    visible = frame.pose_visibility >= settings.visibility_threshold
    hands, present = assign_hands(frame.pose_xyz[None], visible[None], frame.hands_xyz[None],
                                  frame.hands_present[None])
    if not present[0, side]:
        return None
    hand = geometry.to_base(hands[0, side])
    chain = hand[[H_INDEX_MCP, H_INDEX_PIP, H_INDEX_DIP, H_INDEX_TIP]]
    path_m = float(np.sum(np.linalg.norm(np.diff(chain, axis=0), axis=1)))
    span_m = float(np.linalg.norm(chain[-1] - chain[0]))
    if path_m < 1e-3 or span_m / path_m < MIN_FINGER_STRAIGHTNESS:
        return None
    return _unit(chain[-1] - chain[0]), chain[-1], span_m


def intersect_table(origin: np.ndarray, direction: np.ndarray, settings: PointAtSettings
                    ) -> tuple[np.ndarray | None, str]:
    """Hit of the ray with the plane ``z = table_z_m``: (point, "hit") or (None, why it misses)."""
    origin, direction = np.asarray(origin, dtype=np.float64), _unit(np.asarray(direction, dtype=np.float64))
    n_dot_d = float(direction[2])
    if abs(n_dot_d) < math.sin(settings.min_ray_table_angle_rad) or abs(n_dot_d) < 1e-9:
        return None, "parallel"
    t = (settings.table_z_m - float(origin[2])) / n_dot_d
    if t <= 0.0:
        return None, "away"
    if t > settings.max_ray_length_m:
        return None, "too-far"
    return origin + t * direction, "hit"


def nearest_area(point: np.ndarray, settings: PointAtSettings) -> tuple[str | None, float | None]:
    """The nearest area centre within ``max_area_distance_m`` of ``point``: (name, distance) or (None, nearest)."""
    if not settings.areas:
        return None, None
    names = sorted(settings.areas)
    dist = [float(np.linalg.norm(np.asarray(point) - settings.areas[n])) for n in names]
    k = int(np.argmin(dist))
    return (names[k], dist[k]) if dist[k] <= settings.max_area_distance_m else (None, dist[k])


def resolve_ray(ray: PointingRay | None, settings: PointAtSettings) -> PointAtResult:
    if ray is None:
        return PointAtResult(None, "no-arm")
    hit, reason = intersect_table(np.array(ray.origin_in_base_m), np.array(ray.direction_in_base), settings)
    if hit is None:
        return PointAtResult(None, reason, uncertainty_rad=ray.uncertainty_rad, ray=ray)
    area, dist = nearest_area(hit, settings)
    return PointAtResult(area, "hit" if area else "no-area", tuple(map(float, hit)), dist, ray.uncertainty_rad, ray)


def point_at(frame: LandmarkFrame, geometry: SensorGeometry, settings: PointAtSettings,
             side: int | None = None) -> PointAtResult:
    """Point-at on a single frame (no filtering)."""
    return resolve_ray(pointing_ray(frame, geometry, settings, side), settings)


class PointAtFilter:
    """Median-filtered pointing ray over the last ``filter_frames`` frames, with hysteresis on the area."""

    def __init__(self, geometry: SensorGeometry, settings: PointAtSettings) -> None:
        self.geometry = geometry
        self.settings = settings
        self._rays: deque[PointingRay] = deque(maxlen=max(1, settings.filter_frames))
        self._area: str | None = None
        self._misses = 0
        self.result = PointAtResult(None, "no-arm")

    def reset(self) -> None:
        self._rays.clear()
        self._area = None
        self._misses = 0
        self.result = PointAtResult(None, "no-arm")

    def update(self, frame: LandmarkFrame) -> PointAtResult:
        """Add a frame; a frame without a pointing arm keeps the last result for up to ``filter_frames`` frames."""
        ray = pointing_ray(frame, self.geometry, self.settings)
        if ray is None:
            self._misses += 1
            if self._misses > self.settings.filter_frames:
                self.reset()
            return self.result
        self._misses = 0
        if self._rays and self._rays[-1].side != ray.side:
            self._rays.clear()
        self._rays.append(ray)
        dirs = np.array([r.direction_in_base for r in self._rays])
        origin = np.median(np.array([r.origin_in_base_m for r in self._rays]), axis=0)
        direction = _unit(np.median(dirs, axis=0))
        spread = float(np.sqrt(np.mean([_angle(d, direction) ** 2 for d in dirs]))) if len(dirs) > 1 else 0.0
        sigma = math.hypot(float(np.median([r.uncertainty_rad for r in self._rays])), spread)
        filtered = PointingRay(tuple(map(float, origin)), tuple(map(float, direction)), sigma, ray.side,
                               any(r.used_finger for r in self._rays))
        result = resolve_ray(filtered, self.settings)
        steady = len(self._rays) >= min(3, self._rays.maxlen or 1) and spread <= self.settings.max_spread_rad
        if steady:
            self._area = self._hysteresis(result)
        area = self._area
        if area != result.area or not steady:
            dist = (float(np.linalg.norm(np.array(result.hit_in_base_m) - self.settings.areas[area]))
                    if area is not None and result.hit_in_base_m is not None else None)
            reason = "hit" if area else ("unsteady" if not steady else result.reason)
            result = PointAtResult(area, reason, result.hit_in_base_m, dist, result.uncertainty_rad, result.ray, steady)
        self.result = result
        return result

    def _hysteresis(self, result: PointAtResult) -> str | None:
        current = self._area
        if result.hit_in_base_m is None:
            return None
        if current is None or result.area == current:
            return result.area
        hit = np.array(result.hit_in_base_m)
        d_current = float(np.linalg.norm(hit - self.settings.areas[current]))
        limit = self.settings.max_area_distance_m + self.settings.area_hysteresis_m
        if d_current > limit:
            return result.area
        if result.area is not None and result.distance_to_area_m + self.settings.area_hysteresis_m < d_current:
            return result.area
        return current
