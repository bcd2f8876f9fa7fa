"""Evaluation of a gesture model: window accuracy and confusion matrix, live-event behaviour, point-at, latency."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cellctl.config import CellConfig
from cellctl.gestures.dataset import Windows, WindowSpec, clip_windows, recorded_windows, synthetic_clips
from cellctl.gestures.geometry import SensorGeometry
from cellctl.gestures.model import GestureModel
from cellctl.gestures.pointat import PointAtSettings
from cellctl.gestures.recognizer import GestureRecognizer, RecognizerSettings
from cellctl.gestures.synthetic import Augment, Clip, Scene
from cellctl.messages import GestureId

N_CLASSES = len(GestureId)


@dataclass(frozen=True)
class WindowScore:
    accuracy: float
    confusion: np.ndarray  # (true, predicted) counts
    n: int

    @property
    def recall(self) -> np.ndarray:
        return np.diag(self.confusion) / np.maximum(self.confusion.sum(axis=1), 1)


@dataclass
class EventScore:
    """Live behaviour over whole clips: right events, wrong events, false alarms at rest."""

    gesture_clips: int = 0
    gesture_clips_detected: int = 0  # an event of the clip's class and none of another class
    wrong_class_clips: int = 0
    idle_clips: int = 0
    idle_clips_with_event: int = 0
    idle_seconds: float = 0.0
    idle_false_events: int = 0
    point_clips_with_area: int = 0
    point_area_correct: int = 0
    per_class_detected: dict[str, list[int]] = field(default_factory=dict)  # name -> [detected, clips]

    @property
    def false_events_per_min(self) -> float:
        return 60.0 * self.idle_false_events / max(self.idle_seconds, 1e-9)


def score_windows(model: GestureModel, windows: Windows) -> WindowScore:
    confusion = np.zeros((N_CLASSES, N_CLASSES), dtype=np.int64)
    if len(windows) == 0:
        return WindowScore(float("nan"), confusion, 0)
    pred = np.argmax(model.predict_proba(windows.x), axis=1)
    np.add.at(confusion, (windows.y, pred), 1)
    return WindowScore(float(np.mean(pred == windows.y)), confusion, len(windows))


def window_spec(model: GestureModel) -> WindowSpec:
    return WindowSpec(window_frames=model.spec.window_frames, rate_hz=model.spec.rate_hz,
                      visibility_threshold=model.spec.visibility_threshold)


def heldout_clips(clips_per_class: int, seed: int, scene: Scene, augment: Augment | None = None) -> list[Clip]:
    """Clips from the "test" streams: never the same as any training or validation clip."""
    return list(synthetic_clips(clips_per_class, seed, "test", scene, augment))


def clips_windows(model: GestureModel, clips: Sequence[Clip]) -> Windows:
    spec = window_spec(model)
    parts = []
    for k, clip in enumerate(clips):
        x, y = clip_windows(clip, spec)
        parts.append(Windows(x, y, np.full(len(y), k, np.int64)))
    return Windows.concat(parts) if parts else Windows.empty(spec)


def score_events(model: GestureModel, clips: Sequence[Clip], config: CellConfig) -> EventScore:
    """Run the live recogniser over each clip (fresh state per clip) and score its events."""
    score = EventScore()
    settings = RecognizerSettings.from_config(config)
    pointat = PointAtSettings.from_config(config)
    for clip in clips:
        rec = GestureRecognizer(model, clip.geometry, settings, pointat)
        events = [e for e in (rec.push(f) for f in clip.sequence) if e is not None]
        kinds = {e.gesture for e in events}
        name = clip.gesture.name
        hits = score.per_class_detected.setdefault(name, [0, 0])
        hits[1] += 1
        if clip.gesture == GestureId.NO_GESTURE:
            score.idle_clips += 1
            score.idle_seconds += clip.sequence.duration_s
            score.idle_false_events += len(events)
            score.idle_clips_with_event += bool(events)
            hits[0] += not events
            continue
        score.gesture_clips += 1
        ok = clip.gesture in kinds and kinds <= {clip.gesture}
        score.gesture_clips_detected += ok
        score.wrong_class_clips += bool(kinds - {clip.gesture})
        hits[0] += ok
        if clip.gesture == GestureId.POINT_AT and clip.area is not None:
            score.point_clips_with_area += 1
            areas = [e.area for e in events if e.gesture == GestureId.POINT_AT and e.area is not None]
            score.point_area_correct += bool(areas) and areas[-1] == clip.area
    return score


@dataclass(frozen=True)
class Latency:
    name: str
    median_ms: float
    p99_ms: float
    n: int


def _stats(name: str, samples_s: list[float]) -> Latency:
    arr = np.array(samples_s) * 1e3
    return Latency(name, float(np.median(arr)), float(np.percentile(arr, 99)), len(arr))


def measure_latency(model: GestureModel, clips: Sequence[Clip], config: CellConfig, repeats: int = 300
                    ) -> list[Latency]:
    """Per-window inference, per-frame encoding and per-frame recogniser latency (batch 1)."""
    windows = clips_windows(model, clips[: max(1, len(clips))])
    x = windows.x if len(windows) else np.zeros((1, model.spec.window_frames, model.spec.feature_size), np.float32)
    for i in range(20):
        model.predict_proba(x[i % len(x)][None])
    infer = []
    for i in range(repeats):
        t = time.perf_counter()
        model.predict_proba(x[i % len(x)][None])
        infer.append(time.perf_counter() - t)
    rec = GestureRecognizer(model, clips[0].geometry if clips else SensorGeometry.from_config(config),
                            RecognizerSettings.from_config(config), PointAtSettings.from_config(config))
    encode, push = [], []
    for clip in clips:
        rec.reset()
        for frame in clip.sequence:
            t = time.perf_counter()
            rec.encode(frame)
            encode.append(time.perf_counter() - t)
            t = time.perf_counter()
            rec.push(frame)
            push.append(time.perf_counter() - t)
    return [_stats("gesture LSTM inference per window (batch 1)", infer),
            _stats("landmark encoding per frame", encode),
            _stats("recogniser push per frame (encode + point-at + LSTM on ticks)", push)]


def format_confusion(confusion: np.ndarray) -> str:
    names = [g.name for g in GestureId]
    width = max(len(n) for n in names) + 2
    lines = ["true \\ predicted".ljust(width) + "".join(n.rjust(width) for n in names) + "   recall"]
    for i, name in enumerate(names):
        row = confusion[i]
        recall = row[i] / max(row.sum(), 1)
        lines.append(name.ljust(width) + "".join(str(v).rjust(width) for v in row) + f"   {100 * recall:5.1f}%")
    return "\n".join(lines)


def report(model: GestureModel, config: CellConfig, clips_per_class: int, seed: int,
           recorded: Sequence[str | Path] = (), events: bool = True) -> tuple[str, dict[str, object]]:
    """The text report of ``cellctl gestures eval`` and its numbers."""
    scene = Scene.from_config(config)
    clips = heldout_clips(clips_per_class, seed, scene)
    win = score_windows(model, clips_windows(model, clips))
    out = [f"model: {model.path}",
           f"held-out synthetic set: {clips_per_class} clips per class (seed {seed}, test streams), {win.n} windows",
           f"window accuracy: {100 * win.accuracy:.2f}%", format_confusion(win.confusion)]
    numbers: dict[str, object] = {"synthetic_accuracy": win.accuracy, "synthetic_confusion": win.confusion.tolist()}
    if events:
        ev = score_events(model, clips, config)
        out += ["", f"live recogniser (threshold {config.gestures.confidence_threshold}, "
                f"debounce {config.gestures.debounce_windows} windows) over whole clips:",
                f"  gesture clips recognised: {ev.gesture_clips_detected}/{ev.gesture_clips}; clips with a wrong-class "
                f"event: {ev.wrong_class_clips}",
                f"  idle clips with a false event: {ev.idle_clips_with_event}/{ev.idle_clips}; "
                f"{ev.false_events_per_min:.2f} false events per minute of idle motion",
                f"  point-at area correct: {ev.point_area_correct}/{ev.point_clips_with_area}",
                "  per class: " + ", ".join(f"{k} {v[0]}/{v[1]}" for k, v in ev.per_class_detected.items())]
        numbers.update(gesture_clips_detected=ev.gesture_clips_detected, gesture_clips=ev.gesture_clips,
                       idle_false_events_per_min=ev.false_events_per_min,
                       point_area_correct=ev.point_area_correct, point_clips_with_area=ev.point_clips_with_area)
    for path in recorded:
        rec = recorded_windows([path], scene.geometry.up_in_sensor, window_spec(model))
        score = score_windows(model, rec)
        if score.n == 0:
            out += ["", f"recorded {path}: no labelled windows"]
            continue
        out += ["", f"recorded {path}: {score.n} windows, accuracy {100 * score.accuracy:.2f}%",
                format_confusion(score.confusion)]
        numbers[f"recorded:{path}"] = score.accuracy
    lat = measure_latency(model, clips[:8], config)
    out += ["", "latency (this machine, batch 1):"]
    out += [f"  {item.name}: median {item.median_ms:.3f} ms, p99 {item.p99_ms:.3f} ms (n={item.n})" for item in lat]
    numbers["latency"] = [(item.name, item.median_ms, item.p99_ms) for item in lat]
    return "\n".join(out), numbers
