"""Live gesture recognition: frames in, one at a time; debounced :class:`~cellctl.messages.GestureEvent` out.

Per frame: the resampler decides how many model ticks the frame fills (the model's rate, R7); a frame
that fills any is encoded (the same encoder as training) and its row enters a sliding window of the
model's length; with the window full, the classifier runs once. A class counts when its probability
is at least ``gestures.confidence_threshold`` and it is not NO_GESTURE; it becomes an event after
``gestures.debounce_windows`` consecutive agreeing windows. A held gesture is reported again every
``gestures.repeat_s`` (and a point-at again when its area changes); once ``debounce_windows``
consecutive windows show no gesture, the next occurrence is a new event (a single flicker is not).
Gestures made while the shoulder centre is outside the operator zone are ignored (R12).

A POINT_AT event carries the filtered point-at area and its angular uncertainty. The point-at filter
runs only while the classifier's top class is POINT_AT (or a point-at is active), over the last
``gestures.pointing_filter_frames`` frames, and keeps its area through a brief loss of the arm. A
POINT_AT counts only while the filtered ray meets the table plane (an arm held level, up, or not seen
is not pointing at the table).

The process that runs this owns torch; the control loop never imports this module.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from cellctl.config import CellConfig
from cellctl.gestures.features import encode_frame
from cellctl.gestures.frames import L_SHOULDER, R_SHOULDER, FrameError, LandmarkFrame, Resampler
from cellctl.gestures.geometry import IMAGE_UP, SensorGeometry
from cellctl.gestures.model import GestureModel
from cellctl.gestures.pointat import PointAtFilter, PointAtSettings
from cellctl.messages import GestureEvent, GestureId


@dataclass(frozen=True)
class RecognizerSettings:
    confidence_threshold: float = 0.8
    debounce_windows: int = 2
    repeat_s: float = 2.0
    max_frame_gap_s: float = 0.5
    operator_zone_min_in_base_m: tuple[float, float, float] = (-np.inf, -np.inf, -np.inf)
    operator_zone_max_in_base_m: tuple[float, float, float] = (np.inf, np.inf, np.inf)
    visibility_threshold: float = 0.5

    @classmethod
    def from_config(cls, config: CellConfig) -> RecognizerSettings:
        g = config.gestures
        return cls(g.confidence_threshold, g.debounce_windows, g.repeat_s, g.max_frame_gap_s,
                   tuple(g.operator_zone_min_in_base_m), tuple(g.operator_zone_max_in_base_m),
                   g.visibility_threshold)


@dataclass
class RecognizerStats:
    frames: int = 0
    windows: int = 0
    events: int = 0
    restarts: int = 0
    outside_zone: int = 0
    point_without_ray: int = 0
    per_class_windows: dict[str, int] = field(default_factory=dict)


class GestureRecognizer:
    """Sliding-window recogniser; :meth:`push` one frame, get at most one event back."""

    def __init__(self, model: GestureModel, geometry: SensorGeometry, settings: RecognizerSettings | None = None,
                 pointat: PointAtSettings | None = None) -> None:
        self.model = model
        self.geometry = geometry
        self.settings = settings or RecognizerSettings()
        self._window_frames = model.spec.window_frames
        self._resampler = Resampler(model.spec.rate_hz, self.settings.max_frame_gap_s)
        self._rows: deque[np.ndarray] = deque(maxlen=self._window_frames)
        self._filter = PointAtFilter(geometry, pointat) if pointat is not None else None
        # Frames not yet given to the point-at filter: it runs only while a point-at is (being) recognised,
        # on the last ``filter_frames`` frames, which is all its median window needs.
        self._unfiltered: deque[LandmarkFrame] = deque(maxlen=max(1, pointat.filter_frames if pointat else 1))
        self.stats = RecognizerStats()
        self.last_probabilities: np.ndarray | None = None
        self.last_window: np.ndarray | None = None
        self._reset_votes()

    @classmethod
    def from_config(cls, config: CellConfig, model: GestureModel | None = None) -> GestureRecognizer:
        if model is None:
            model = GestureModel.load(config.gestures.model_path or None, threads=config.gestures.threads)
        return cls(model, SensorGeometry.from_config(config), RecognizerSettings.from_config(config),
                   PointAtSettings.from_config(config))

    def _reset_votes(self) -> None:
        self._streak_class = GestureId.NO_GESTURE
        self._streak = 0
        self._streak_conf: deque[float] = deque(maxlen=self.settings.debounce_windows)
        self._active: GestureId = GestureId.NO_GESTURE
        self._active_area: str | None = None
        self._last_emit_s = -np.inf

    def reset(self) -> None:
        """Forget all history (a new person, a new session)."""
        self._resampler.reset()
        self._rows.clear()
        self._unfiltered.clear()
        if self._filter is not None:
            self._filter.reset()
        self._reset_votes()

    def _in_zone(self, frame: LandmarkFrame) -> bool:
        if not frame.metric:
            return True
        vis = frame.pose_visibility
        if vis[L_SHOULDER] < self.settings.visibility_threshold or vis[R_SHOULDER] < self.settings.visibility_threshold:
            return True  # cannot tell; the classifier sees no body frame anyway
        centre = self.geometry.to_base(0.5 * (frame.pose_xyz[L_SHOULDER] + frame.pose_xyz[R_SHOULDER]))
        lo = np.array(self.settings.operator_zone_min_in_base_m)
        hi = np.array(self.settings.operator_zone_max_in_base_m)
        return bool(np.all(centre >= lo) and np.all(centre <= hi))

    def encode(self, frame: LandmarkFrame) -> np.ndarray:
        up = self.geometry.up_in_sensor if frame.metric else IMAGE_UP
        return encode_frame(frame, up, self.model.spec.visibility_threshold)

    def push(self, frame: LandmarkFrame) -> GestureEvent | None:
        """Feed one frame; returns an event when a gesture is (re)recognised."""
        if not isinstance(frame, LandmarkFrame):
            raise FrameError(f"expected a LandmarkFrame, got {type(frame).__name__}")
        self.stats.frames += 1
        restarted, ticks = self._resampler.push(frame.stamp_s)
        if restarted:
            if self.stats.frames > 1:
                self.stats.restarts += 1
            self._rows.clear()
            self._unfiltered.clear()
            if self._filter is not None:
                self._filter.reset()
            self._reset_votes()
        if self._filter is not None and frame.metric:
            self._unfiltered.append(frame)
        if ticks == 0:
            return None
        row = self.encode(frame)
        for _ in range(ticks):
            self._rows.append(row)
        if len(self._rows) < self._window_frames:
            return None
        window = np.stack(self._rows)
        self.last_window = window
        probs = self.model.predict_proba(window[None])[0]
        self.last_probabilities = probs
        self.stats.windows += 1
        top = GestureId(int(np.argmax(probs)))
        conf = float(probs[top])
        candidate = top if conf >= self.settings.confidence_threshold else GestureId.NO_GESTURE
        if candidate != GestureId.NO_GESTURE and not self._in_zone(frame):
            self.stats.outside_zone += 1
            candidate = GestureId.NO_GESTURE
        self.stats.per_class_windows[candidate.name] = self.stats.per_class_windows.get(candidate.name, 0) + 1
        self._update_pointing(top == GestureId.POINT_AT or self._active == GestureId.POINT_AT)
        if candidate == GestureId.POINT_AT and self._filter is not None and self._filter.result.hit_in_base_m is None:
            # No arm whose ray meets the table: whatever the classifier says, nobody points at the table.
            self.stats.point_without_ray += 1
            candidate = GestureId.NO_GESTURE
        return self._vote(candidate, conf, frame.stamp_s)

    def _update_pointing(self, pointing: bool) -> None:
        if self._filter is None:
            return
        if not pointing:
            self._filter.reset()
            return
        while self._unfiltered:
            self._filter.update(self._unfiltered.popleft())

    def _vote(self, candidate: GestureId, conf: float, stamp_s: float) -> GestureEvent | None:
        if candidate == self._streak_class:
            self._streak += 1
        else:
            self._streak_class, self._streak = candidate, 1
            self._streak_conf.clear()
        self._streak_conf.append(conf)
        if self._streak < self.settings.debounce_windows:
            return None
        if candidate == GestureId.NO_GESTURE:  # released for as long as it takes to recognise: re-armed
            self._active, self._active_area = GestureId.NO_GESTURE, None
            return None
        area, sigma = None, None
        if candidate == GestureId.POINT_AT and self._filter is not None:
            area, sigma = self._filter.result.area, self._filter.result.uncertainty_rad
            if area is None and self._active == GestureId.POINT_AT:
                area = self._active_area  # a point-at keeps its area through a brief loss of the arm
        new = candidate != self._active
        repeat = stamp_s - self._last_emit_s >= self.settings.repeat_s
        moved = candidate == GestureId.POINT_AT and area is not None and area != self._active_area
        if not (new or repeat or moved):
            return None
        self._active, self._active_area, self._last_emit_s = candidate, area, stamp_s
        self.stats.events += 1
        confidence = float(np.mean(self._streak_conf))
        return GestureEvent(candidate, confidence, float(stamp_s), area, sigma)


def run_source(
    frames,
    recognizer: GestureRecognizer,
    on_event: Callable[[GestureEvent], None],
    should_stop: Callable[[], bool] = lambda: False,
    restamp: bool = False,
) -> int:
    """Feed every frame of an iterable to the recogniser and hand each event to ``on_event``.

    ``restamp`` replaces source stamps by ``time.monotonic()`` at arrival (for files played live), so
    events carry the clock the fusion's time manager uses. Returns the number of frames processed.
    """
    n = 0
    for frame in frames:
        if should_stop():
            break
        if restamp:
            frame = LandmarkFrame(time.monotonic(), frame.pose_xyz, frame.pose_visibility, frame.hands_xyz,
                                  frame.hands_present, frame.hands_visibility, frame.metric)
        event = recognizer.push(frame)
        n += 1
        if event is not None:
            on_event(event)
    return n


