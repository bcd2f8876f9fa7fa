"""Fusion latency after the window closes (target ≤ 1 ms); ``benchmarks/perception.py`` prints it.

Everything runs on virtual time (explicit ``now_s``), so only compute is measured: the step that
closes a window, encodes its tensor, runs the MLP, applies the grammar rule and calls
``on_fused``; and the parts of it on their own.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from cellctl.config import FusionConfig
from cellctl.fusion.decision import decide
from cellctl.fusion.model import FusionClassifier
from cellctl.fusion.service import FusionService
from cellctl.fusion.time_manager import TimeManager
from cellctl.messages import FusedCommand, GestureEvent, GestureId, VoiceId, VoiceInput

_SCENES: tuple[tuple[tuple[GestureId, str | None] | None, tuple[VoiceId, str | None] | None], ...] = (
    ((GestureId.POINT_AT, "left"), (VoiceId.PUT_OBJECT_IN_AREA_GESTURE, None)),
    (None, (VoiceId.PUT_OBJECT_IN_GIVEN_AREA, "right")),
    (None, (VoiceId.WAIT_TIME, "30 seconds")),
    ((GestureId.POINT_AT, "center"), (VoiceId.CAN_GO, None)),  # undefined: a clarification
    (None, (VoiceId.REPLAN_TRAJECTORY, None)),
)


def _inputs(i: int, t_s: float) -> list[GestureEvent | VoiceInput]:
    gesture, voice = _SCENES[i % len(_SCENES)]
    out: list[GestureEvent | VoiceInput] = []
    if gesture:
        out.append(GestureEvent(gesture[0], 0.95, t_s, area=gesture[1]))
    if voice:
        out.append(VoiceInput(voice[0], t_s + 0.3, area=voice[1], text="bench"))
    return out


def _stats_ms(samples_ns: list[int]) -> tuple[float, float]:
    a = np.asarray(samples_ns, dtype=float) / 1e6
    return float(np.median(a)), float(np.percentile(a, 99))


def _time(fn: Callable[[int], object], n: int, warmup: int = 50) -> tuple[float, float]:
    for i in range(warmup):
        fn(i)
    samples = []
    for i in range(n):
        t0 = time.perf_counter_ns()
        fn(i)
        samples.append(time.perf_counter_ns() - t0)
    return _stats_ms(samples)


def measure_latency(windows: int = 2000, model_path: str | Path | None = None) -> list[tuple[str, float, float]]:
    """(name, median_ms, p99_ms) for the fusion stages after a window closes."""
    classifier = FusionClassifier.load(model_path)
    config = FusionConfig()
    fused: list[FusedCommand] = []
    service = FusionService(classifier, config, on_fused=fused.append, known_areas=("left", "center", "right"))
    period_s = config.window_s + config.grace_s + 2.0
    close_at_s = config.window_s + config.grace_s + 0.5  # every scene's inputs lie within its first 0.3 s

    samples: list[int] = []
    for i in range(windows + 50):
        t = 100.0 + i * period_s
        for item in _inputs(i, t):
            service.submit(item)
        if service.step(t + 0.5):  # inputs enter the open window; nothing may close here
            raise RuntimeError("fusion bench: a window closed before its time")
        t0 = time.perf_counter_ns()
        decided = service.step(t + close_at_s)  # the window closes: encode, MLP, grammar, on_fused
        elapsed_ns = time.perf_counter_ns() - t0
        if len(decided) != 1:
            raise RuntimeError(f"fusion bench: expected one decided window, got {len(decided)}")
        if i >= 50:
            samples.append(elapsed_ns)
    results = [("window close -> FusedCommand (FusionService.step)", *_stats_ms(samples))]

    windows_list = []
    tm = TimeManager(config.window_s, classifier.slots_per_channel)
    for i in range(len(_SCENES)):
        for item in _inputs(i, i * period_s):
            tm.add(item)
        windows_list.extend(tm.poll(i * period_s + close_at_s))
    tensors = [w.tensor for w in windows_list]
    results.append(("MLP forward + softmax (1 window)", *_time(lambda i: classifier.predict_proba(
        tensors[i % len(tensors)]), windows)))  # fmt: skip
    probs = [classifier.predict_proba(t) for t in tensors]
    results.append(("grammar check + arguments (decide)", *_time(lambda i: decide(
        windows_list[i % len(windows_list)], probs[i % len(probs)], service.rules), windows)))  # fmt: skip

    def close_one(i: int) -> None:
        manager = TimeManager(config.window_s, classifier.slots_per_channel)
        for item in _inputs(i, 0.0):
            manager.add(item)
        if len(manager.poll(close_at_s)) != 1:
            raise RuntimeError("fusion bench: the time manager did not close the window")

    results.append(("time manager add + close + encode", *_time(close_one, windows)))
    return results
