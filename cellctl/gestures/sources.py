"""Landmark sources behind one small interface, and a factory from a short text spec.

Specs: ``camera`` or ``camera:N`` (OpenCV camera N through MediaPipe Holistic, see
:mod:`cellctl.gestures.camera`); ``file:PATH.npz`` or just ``PATH.npz`` (a recording, see
:mod:`cellctl.gestures.recording`); ``synthetic:POINT_AT@left,STOP,NO_GESTURE`` (a generated session,
see :mod:`cellctl.gestures.synthetic`).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Protocol

import numpy as np

from cellctl.config import CellConfig
from cellctl.gestures.frames import LandmarkFrame, LandmarkSequence
from cellctl.gestures.geometry import SensorGeometry
from cellctl.gestures.recording import load_recording
from cellctl.gestures.synthetic import Augment, Scene, make_session, parse_schedule, rng_for


class LandmarkSource(Protocol):
    def frames(self) -> Iterator[LandmarkFrame]: ...

    def close(self) -> None: ...


class SequenceSource:
    """Frames of a stored sequence; ``realtime`` paces them by their stamps (for a live-like replay)."""

    def __init__(self, sequence: LandmarkSequence, realtime: bool = False, labels: np.ndarray | None = None,
                 geometry: SensorGeometry | None = None) -> None:
        self.sequence = sequence
        self.labels = labels
        self.realtime = realtime
        self.geometry = geometry  # the camera pose of a recording, when it stored one

    def frames(self) -> Iterator[LandmarkFrame]:
        start_wall, start_stamp = time.monotonic(), float(self.sequence.stamps_s[0]) if len(self.sequence) else 0.0
        for frame in self.sequence:
            if self.realtime:
                delay = (frame.stamp_s - start_stamp) - (time.monotonic() - start_wall)
                if delay > 0.0:
                    time.sleep(delay)
            yield frame

    def close(self) -> None:
        pass


def open_source(spec: str, config: CellConfig, *, realtime: bool = False, seed: int = 0) -> LandmarkSource:
    """A landmark source from a spec (see the module docstring); errors say what was wrong."""
    kind, _, arg = spec.partition(":")
    if kind == "camera":
        from cellctl.gestures.camera import CameraSource

        return CameraSource.from_config(config, int(arg) if arg else None)
    if kind == "synthetic":
        seq, labels, _ = make_session(parse_schedule(arg or "POINT_AT,STOP,PAUSE,NO_GESTURE"),
                                      rng_for(seed, "demo"), Scene.from_config(config), Augment())
        return SequenceSource(seq, realtime, labels)
    path = arg if kind == "file" else spec
    if kind == "file" or Path(spec).suffix == ".npz":
        rec = load_recording(path)
        return SequenceSource(rec.sequence, realtime, rec.labels, rec.geometry)
    raise ValueError(f"unknown landmark source {spec!r}: use camera[:N], file:PATH.npz or "
                     "synthetic:GESTURE[@area],...")
