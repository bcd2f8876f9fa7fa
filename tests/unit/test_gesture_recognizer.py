"""The live recogniser's window, threshold, debouncing, repeat, area re-emission, zone and gap handling.

The vote logic is tested with a scripted stand-in for the classifier (the edge of this unit); the
recogniser with the real shipped model is tested in ``test_gesture_accuracy.py``.
"""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.gestures.frames import FrameError, LandmarkFrame
from cellctl.gestures.geometry import SensorGeometry
from cellctl.gestures.model import ModelSpec
from cellctl.gestures.pointat import PointAtSettings
from cellctl.gestures.recognizer import GestureRecognizer, RecognizerSettings, run_source
from cellctl.messages import GestureEvent, GestureId

IDENTITY = SensorGeometry(np.eye(3), np.zeros(3))
AREAS = {"left": np.array([0.6, 0.45, 0.0]), "center": np.array([0.75, 0.0, 0.0]), "right": np.array([0.6, -0.45, 0.0])}
NO, PAUSE, POINT, STOP = (np.eye(4)[g] * 0.97 + 0.01 for g in range(4))
WEAK_STOP = np.array([0.25, 0.0, 0.0, 0.75])


class ScriptedModel:
    """Returns the next scripted probability row on every inference."""

    def __init__(self, rows, window_frames: int = 3, rate_hz: float = 10.0) -> None:
        self.spec = ModelSpec(window_frames=window_frames, rate_hz=rate_hz)
        self.rows = list(rows)
        self.calls = 0

    def predict_proba(self, windows: np.ndarray) -> np.ndarray:
        assert windows.shape == (1, self.spec.window_frames, self.spec.feature_size)
        row = self.rows[min(self.calls, len(self.rows) - 1)]
        self.calls += 1
        return np.array([row])


def pointing_frame(stamp_s: float, target=(0.75, 0.0), shoulder_x: float = 1.4) -> LandmarkFrame:
    """A person at x≈1.4 m whose right forearm aims at ``target`` on the table (sensor frame = base frame)."""
    pose = np.zeros((33, 3))
    vis = np.full(33, 0.9)
    wrist = np.array([shoulder_x - 0.4, 0.0, 0.3])
    d = np.array([target[0], target[1], 0.0]) - wrist
    d /= np.linalg.norm(d)
    elbow = wrist - 0.27 * d
    pose[12], pose[14], pose[16] = elbow - 0.3 * d, elbow, wrist
    pose[11] = pose[12] + [0, 0.36, 0]
    pose[13], pose[15] = pose[11] - [0, 0, 0.3], pose[11] - [0, 0, 0.56]
    return LandmarkFrame(stamp_s, pose, vis, np.zeros((2, 21, 3)), np.zeros(2, bool))


def run(rows, stamps, settings=None, pointat=None, frame_fn=pointing_frame):
    model = ScriptedModel(rows)
    rec = GestureRecognizer(model, IDENTITY, settings or RecognizerSettings(), pointat)
    events = [(t, rec.push(frame_fn(t))) for t in stamps]
    return [(t, e) for t, e in events if e is not None], rec, model


def test_window_fills_before_the_first_inference():
    events, rec, model = run([STOP], [0.0, 0.1])
    assert model.calls == 0 and events == [] and rec.stats.windows == 0


def test_debounce_threshold_and_confidence():
    # windows from t=0.2: STOP, STOP → the second one fires
    events, rec, _ = run([STOP, STOP, STOP], [0.0, 0.1, 0.2, 0.3, 0.4])
    assert [t for t, _ in events] == [0.3]
    event = events[0][1]
    assert isinstance(event, GestureEvent)
    assert event.gesture == GestureId.STOP and event.confidence == pytest.approx(0.98)
    assert event.stamp_s == 0.3 and event.area is None
    # below the threshold (0.75 < 0.8) nothing fires, however long it lasts
    events, _, _ = run([WEAK_STOP] * 10, [0.1 * k for k in range(12)])
    assert events == []
    events, _, _ = run([WEAK_STOP] * 10, [0.1 * k for k in range(12)], RecognizerSettings(confidence_threshold=0.7))
    assert len(events) == 1


def test_flicker_does_not_fire_and_other_class_breaks_streak():
    rows = [STOP, NO, STOP, PAUSE, STOP, NO]
    events, _, _ = run(rows, [0.1 * k for k in range(8)])
    assert events == []


def test_held_gesture_repeats_after_repeat_s_and_rearms_after_release():
    rows = [PAUSE] * 25 + [NO, NO] + [PAUSE] * 3
    stamps = [0.1 * k for k in range(2 + len(rows))]
    events, _, _ = run(rows, stamps, RecognizerSettings(repeat_s=0.95))
    times = [round(t, 2) for t, _ in events]
    # first at 0.3, again a repeat period later (1.3, 2.3); NO at 2.7 and 2.8 releases it; a fresh PAUSE
    # is a new event once it has been seen in two windows (3.0)
    assert times == [0.3, 1.3, 2.3, 3.0]
    assert {e.gesture for _, e in events} == {GestureId.PAUSE}


def test_one_flickering_window_in_a_hold_is_not_a_new_event():
    events, _, _ = run([STOP] * 5 + [NO] + [STOP] * 5, [0.1 * k for k in range(13)])
    assert [round(t, 2) for t, _ in events] == [0.3]


def test_point_at_carries_area_and_reemits_when_area_changes():
    pointat = PointAtSettings(AREAS, filter_frames=1)
    targets = {k: (0.75, 0.0) for k in range(6)} | {k: (0.6, 0.45) for k in range(6, 10)}
    events, _, _ = run([POINT] * 10, [float(k) * 0.1 for k in range(10)], pointat=pointat,
                       frame_fn=lambda t: pointing_frame(t, targets[round(t * 10)]))
    assert [(round(t, 1), e.area) for t, e in events] == [(0.3, "center"), (0.6, "left")]
    for _, e in events:
        assert e.gesture == GestureId.POINT_AT
        assert 0.0 < e.pointing_uncertainty_rad < 0.5


def test_gestures_outside_the_operator_zone_are_ignored():
    settings = RecognizerSettings(operator_zone_min_in_base_m=(1.0, -1.0, -1.0),
                                  operator_zone_max_in_base_m=(3.0, 1.0, 2.0))
    inside, _, _ = run([STOP] * 5, [0.1 * k for k in range(6)], settings)
    assert len(inside) == 1
    outside, rec, _ = run([STOP] * 5, [0.1 * k for k in range(6)], settings,
                          frame_fn=lambda t: pointing_frame(t, shoulder_x=0.5))
    assert outside == [] and rec.stats.outside_zone == 4


def test_gap_restarts_the_window_and_votes():
    stamps = [0.0, 0.1, 0.2, 0.3] + [2.0, 2.1, 2.2, 2.3]
    events, rec, model = run([STOP, STOP, STOP, STOP], stamps)
    # two windows before the gap (one event), then the window refills: two more windows, one more event
    assert model.calls == 4 and rec.stats.restarts == 1
    assert [t for t, _ in events] == [0.3, 2.3]


def test_slow_source_frames_fill_several_ticks():
    model = ScriptedModel([STOP] * 5, window_frames=3, rate_hz=30.0)
    rec = GestureRecognizer(model, IDENTITY, RecognizerSettings())
    rec.push(pointing_frame(0.0))
    rec.push(pointing_frame(0.1))  # 3 more ticks at 30 Hz: window full with one inference
    assert model.calls == 1
    np.testing.assert_array_equal(rec.last_window[1], rec.last_window[2])


def test_bad_input_is_refused_with_a_clear_error():
    rec = GestureRecognizer(ScriptedModel([NO]), IDENTITY)
    with pytest.raises(FrameError, match="expected a LandmarkFrame, got ndarray"):
        rec.push(np.zeros((33, 3)))


def test_run_source_hands_events_over_and_restamps():
    frames = [pointing_frame(0.1 * k) for k in range(6)]
    got: list[GestureEvent] = []
    rec = GestureRecognizer(ScriptedModel([STOP] * 10), IDENTITY)
    assert run_source(frames, rec, got.append) == 6
    assert len(got) == 1 and got[0].stamp_s == pytest.approx(0.3)
    got.clear()
    rec = GestureRecognizer(ScriptedModel([STOP] * 10, rate_hz=1e5), IDENTITY)
    run_source(frames, rec, got.append, restamp=True)
    assert got and got[0].stamp_s > 1.0  # monotonic clock, not the file's 0.x s
    stop_after = iter([False, False, True])
    assert run_source(frames, GestureRecognizer(ScriptedModel([NO]), IDENTITY), got.append,
                      should_stop=lambda: next(stop_after)) == 2
