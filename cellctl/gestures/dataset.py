"""Training and evaluation windows from synthetic clips and recorded sequences (numpy only).

A window is ``window_frames`` feature rows at the model rate, taken exactly as the live recogniser
takes them: every source frame is encoded by :mod:`cellctl.gestures.features`, then
:func:`cellctl.gestures.frames.resample_runs` picks the frame of each tick. A window's label comes
from the per-frame labels of its last ticks (:func:`window_label`): the gesture if the last
``min_hold_ticks`` ticks all show it held, NO_GESTURE if the last ``min_rest_ticks`` are all at rest,
otherwise the window is not used (the arm is moving into or out of a gesture).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cellctl.gestures.features import FEATURE_SIZE, encode_sequence
from cellctl.gestures.frames import LandmarkSequence, resample_runs
from cellctl.gestures.geometry import IMAGE_UP
from cellctl.gestures.synthetic import Augment, Clip, Scene, make_clip, rng_for
from cellctl.messages import GestureId


@dataclass(frozen=True)
class WindowSpec:
    window_frames: int = 20
    rate_hz: float = 15.0
    max_gap_s: float = 0.5
    visibility_threshold: float = 0.5
    min_hold_ticks: int = 3
    min_rest_ticks: int = 6


@dataclass(frozen=True, eq=False)
class Windows:
    x: np.ndarray  # (B, window_frames, FEATURE_SIZE) float32
    y: np.ndarray  # (B,) int64
    source: np.ndarray  # (B,) int64: index of the clip / recording each window came from

    def __len__(self) -> int:
        return len(self.y)

    @classmethod
    def empty(cls, spec: WindowSpec) -> Windows:
        return cls(np.zeros((0, spec.window_frames, FEATURE_SIZE), np.float32), np.zeros(0, np.int64),
                   np.zeros(0, np.int64))

    @classmethod
    def concat(cls, parts: Sequence[Windows]) -> Windows:
        return cls(np.concatenate([p.x for p in parts]), np.concatenate([p.y for p in parts]),
                   np.concatenate([p.source for p in parts]))

    def counts(self) -> dict[str, int]:
        return {g.name: int(np.sum(self.y == g)) for g in GestureId}


def window_label(labels: np.ndarray, spec: WindowSpec) -> int:
    """The label of a window from its per-tick labels; -1 if the window is not used."""
    last = int(labels[-1])
    if last < 0:
        return -1
    need = spec.min_rest_ticks if last == GestureId.NO_GESTURE else spec.min_hold_ticks
    return last if len(labels) >= need and np.all(labels[-need:] == last) else -1


def sequence_windows(
    seq: LandmarkSequence, labels: np.ndarray, up: np.ndarray, spec: WindowSpec
) -> tuple[np.ndarray, np.ndarray]:
    """All labelled windows of a sequence: (x (k, W, F), y (k,)), in time order."""
    feats = encode_sequence(seq, up, spec.visibility_threshold)
    xs, ys = [], []
    w = spec.window_frames
    for run in resample_runs(seq.stamps_s, spec.rate_hz, spec.max_gap_s):
        if len(run) < w:
            continue
        tick_labels = np.asarray(labels)[run]
        rows = feats[run]
        for end in range(w, len(run) + 1):
            y = window_label(tick_labels[:end], spec)
            if y >= 0:
                xs.append(rows[end - w: end])
                ys.append(y)
    if not xs:
        return np.zeros((0, w, FEATURE_SIZE), np.float32), np.zeros(0, np.int64)
    return np.stack(xs), np.array(ys, dtype=np.int64)


def clip_windows(clip: Clip, spec: WindowSpec) -> tuple[np.ndarray, np.ndarray]:
    return sequence_windows(clip.sequence, clip.labels, clip.geometry.up_in_sensor, spec)


def _subsample(x: np.ndarray, y: np.ndarray, gesture: int, per_clip: int, rng: np.random.Generator
               ) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``per_clip`` windows of the clip's own class and one rest window (for gesture clips)."""
    keep = []
    own = np.nonzero(y == gesture)[0]
    keep += list(rng.choice(own, size=min(per_clip, len(own)), replace=False)) if len(own) else []
    if gesture != GestureId.NO_GESTURE:
        rest = np.nonzero(y == GestureId.NO_GESTURE)[0]
        keep += list(rng.choice(rest, size=min(1, len(rest)), replace=False)) if len(rest) else []
    keep = np.array(sorted(keep), dtype=np.int64)
    return x[keep], y[keep]


def synthetic_clips(
    clips_per_class: int, seed: int, purpose: str, scene: Scene, augment: Augment | None = None,
    idle_factor: int = 1,
) -> Iterable[Clip]:
    """``clips_per_class`` clips of every gesture class (``idle_factor`` times as many idle clips)."""
    for g in GestureId:
        n = clips_per_class * (idle_factor if g == GestureId.NO_GESTURE else 1)
        for i in range(n):
            yield make_clip(g, rng_for(seed, purpose, int(g) * 1_000_000 + i), scene, augment)


def synthetic_windows(
    clips_per_class: int,
    seed: int,
    purpose: str,
    scene: Scene,
    spec: WindowSpec,
    *,
    augment: Augment | None = None,
    windows_per_clip: int = 4,
    idle_factor: int = 1,
) -> Windows:
    """A window set from freshly generated clips; idle clips give 1.5x ``windows_per_clip`` each.

    Idle motion is far more varied than any gesture, so training uses ``idle_factor`` = 2.
    """
    rng = rng_for(seed, purpose, 999_999_999)
    parts = []
    clips = synthetic_clips(clips_per_class, seed, purpose, scene, augment, idle_factor)
    for k, clip in enumerate(clips):
        x, y = clip_windows(clip, spec)
        per_clip = windows_per_clip + (windows_per_clip // 2 if clip.gesture == GestureId.NO_GESTURE else 0)
        x, y = _subsample(x, y, int(clip.gesture), per_clip, rng)
        parts.append(Windows(x, y, np.full(len(y), k, np.int64)))
    return Windows.concat(parts) if parts else Windows.empty(spec)


def recorded_windows(paths: Sequence[str | Path], up_metric: np.ndarray, spec: WindowSpec) -> Windows:
    """All labelled windows of recorded ``.npz`` files (frames labelled -1 are never used)."""
    from cellctl.gestures.recording import load_recording

    parts = []
    for k, path in enumerate(paths):
        rec = load_recording(path)
        if rec.labels is None:
            continue
        if not rec.sequence.metric:
            up = IMAGE_UP
        else:
            up = rec.geometry.up_in_sensor if rec.geometry is not None else up_metric
        x, y = sequence_windows(rec.sequence, rec.labels, up, spec)
        parts.append(Windows(x, y, np.full(len(y), k, np.int64)))
    return Windows.concat(parts) if parts else Windows.empty(spec)
