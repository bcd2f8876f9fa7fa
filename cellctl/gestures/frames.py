"""The landmark frame: the one format every landmark source produces and every consumer reads.

A :class:`LandmarkFrame` is one time step of one person; a :class:`LandmarkSequence` is the same
data for N steps as stacked arrays (what recordings and the synthetic generator hold).

Layout (MediaPipe Holistic numbering, so a Holistic result maps one to one):

===================  =================  ===================================================================
field                shape / type       meaning
===================  =================  ===================================================================
``stamp_s``          float              seconds; ``time.monotonic()`` for live sources; strictly
                                        increasing within a sequence
``pose_xyz``         (33, 3) float64    pose landmarks 0..32 (0 nose, 11/12 shoulders, 13/14 elbows,
                                        15/16 wrists, 17..22 pinky/index/thumb, 23/24 hips, 25..32 legs)
``pose_visibility``  (33,) float64      0..1; landmarks below the consumer's threshold are treated as
                                        missing (the pose model invents points for hidden parts)
``hands_xyz``        (2, 21, 3)         hand landmarks 0..20 (0 wrist, 4 thumb tip, 5 index MCP, 8 index
                                        tip, 9 middle MCP, ...); slot 0 = LEFT, slot 1 = RIGHT as the
                                        source labelled them; consumers re-assign a hand to the side by the
                                        distance of its wrist to the pose wrists (15/16), not by the label
``hands_present``    (2,) bool          hand detected *in this frame*; an absent hand is all zeros, never
                                        the last hand seen
``hands_visibility`` (2, 21) float64    informational only (MediaPipe gives no meaningful value); unused
``metric``           bool               True: metres in the **sensor frame** (OpenCV camera axes: x right,
                                        y down, z along the optical axis), whose pose in the robot base is
                                        ``gestures.camera_position_in_base_m`` / ``camera_target_in_base_m``;
                                        False: normalised image coordinates (x, y in 0..1, z relative) --
                                        the classifier accepts them, point-at refuses them
===================  =================  ===================================================================

Sides are the person's anatomical sides. A mirrored camera is un-mirrored once, at the source
(:func:`mirror_sequence`). All arrays are finite and read-only; a wrong shape raises :class:`FrameError`.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

N_POSE = 33
N_HAND = 21
LEFT, RIGHT = 0, 1

# Pose landmark indices (MediaPipe Pose).
NOSE = 0
L_SHOULDER, R_SHOULDER = 11, 12
L_ELBOW, R_ELBOW = 13, 14
L_WRIST, R_WRIST = 15, 16
L_HIP, R_HIP = 23, 24
SHOULDER = (L_SHOULDER, R_SHOULDER)
ELBOW = (L_ELBOW, R_ELBOW)
WRIST = (L_WRIST, R_WRIST)

# Hand landmark indices (MediaPipe Hands).
H_WRIST, H_THUMB_TIP, H_INDEX_MCP, H_INDEX_PIP, H_INDEX_DIP, H_INDEX_TIP, H_MIDDLE_MCP = 0, 4, 5, 6, 7, 8, 9

# Pose indices that swap when left and right swap (a mirror image).
_POSE_MIRROR = np.array([0, 4, 5, 6, 1, 2, 3, 8, 7, 10, 9] + [i + 1 if i % 2 else i - 1 for i in range(11, 33)])


class FrameError(ValueError):
    """A landmark frame or sequence has the wrong shape, type or values."""


def _array(name: str, value: object, shape: tuple[int, ...], dtype: type = np.float64) -> np.ndarray:
    try:
        arr = np.array(value, dtype=dtype, copy=True)
    except (TypeError, ValueError) as exc:
        raise FrameError(f"{name}: cannot be read as {np.dtype(dtype).name} array ({exc})") from None
    if arr.shape != shape:
        raise FrameError(f"{name}: expected shape {shape}, got {arr.shape}")
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise FrameError(f"{name}: contains NaN or infinite values")
    return arr


def _check_unit_range(name: str, arr: np.ndarray) -> None:
    if arr.size and (arr.min() < 0.0 or arr.max() > 1.0):
        raise FrameError(f"{name}: visibility must lie in [0, 1], got range [{arr.min():.3g}, {arr.max():.3g}]")


@dataclass(frozen=True, eq=False)
class LandmarkFrame:
    """One time step of one person's landmarks (see the module docstring for the layout)."""

    stamp_s: float
    pose_xyz: np.ndarray
    pose_visibility: np.ndarray
    hands_xyz: np.ndarray
    hands_present: np.ndarray
    hands_visibility: np.ndarray | None = None
    metric: bool = True

    def __post_init__(self) -> None:
        stamp = float(self.stamp_s)
        if not math.isfinite(stamp):
            raise FrameError(f"stamp_s: must be finite, got {self.stamp_s!r}")
        present = _array("hands_present", self.hands_present, (2,), bool)
        hands = _array("hands_xyz", self.hands_xyz, (2, N_HAND, 3))
        hands[~present] = 0.0
        hvis = np.zeros((2, N_HAND)) if self.hands_visibility is None else _array(
            "hands_visibility", self.hands_visibility, (2, N_HAND)
        )
        hvis[~present] = 0.0
        values = {
            "stamp_s": stamp,
            "pose_xyz": _array("pose_xyz", self.pose_xyz, (N_POSE, 3)),
            "pose_visibility": _array("pose_visibility", self.pose_visibility, (N_POSE,)),
            "hands_xyz": hands,
            "hands_present": present,
            "hands_visibility": hvis,
            "metric": bool(self.metric),
        }
        _check_unit_range("pose_visibility", values["pose_visibility"])
        _check_unit_range("hands_visibility", hvis)
        for name, value in values.items():
            if isinstance(value, np.ndarray):
                value.flags.writeable = False
            object.__setattr__(self, name, value)

    @classmethod
    def empty(cls, stamp_s: float, metric: bool = True) -> LandmarkFrame:
        """A frame in which nothing was detected."""
        return cls(stamp_s, np.zeros((N_POSE, 3)), np.zeros(N_POSE), np.zeros((2, N_HAND, 3)), np.zeros(2, bool),
                   metric=metric)


@dataclass(frozen=True, eq=False)
class LandmarkSequence:
    """N landmark frames as stacked arrays: ``stamps_s (N,)``, ``pose_xyz (N,33,3)``, ... (one person)."""

    stamps_s: np.ndarray
    pose_xyz: np.ndarray
    pose_visibility: np.ndarray
    hands_xyz: np.ndarray
    hands_present: np.ndarray
    hands_visibility: np.ndarray
    metric: bool = True

    def __post_init__(self) -> None:
        stamps = np.array(self.stamps_s, dtype=np.float64, copy=True)
        if stamps.ndim != 1:
            raise FrameError(f"stamps_s: expected shape (N,), got {stamps.shape}")
        n = stamps.shape[0]
        if not np.all(np.isfinite(stamps)):
            raise FrameError("stamps_s: contains NaN or infinite values")
        if n > 1 and np.any(np.diff(stamps) <= 0.0):
            bad = int(np.argmax(np.diff(stamps) <= 0.0)) + 1
            raise FrameError(f"stamps_s: must increase strictly; frame {bad} ({stamps[bad]}) follows {stamps[bad - 1]}")
        present = _array("hands_present", self.hands_present, (n, 2), bool)
        hands = _array("hands_xyz", self.hands_xyz, (n, 2, N_HAND, 3))
        hands[~present] = 0.0
        hvis = _array("hands_visibility", self.hands_visibility, (n, 2, N_HAND))
        hvis[~present] = 0.0
        values = {
            "stamps_s": stamps,
            "pose_xyz": _array("pose_xyz", self.pose_xyz, (n, N_POSE, 3)),
            "pose_visibility": _array("pose_visibility", self.pose_visibility, (n, N_POSE)),
            "hands_xyz": hands,
            "hands_present": present,
            "hands_visibility": hvis,
            "metric": bool(self.metric),
        }
        _check_unit_range("pose_visibility", values["pose_visibility"])
        _check_unit_range("hands_visibility", hvis)
        for name, value in values.items():
            if isinstance(value, np.ndarray):
                value.flags.writeable = False
            object.__setattr__(self, name, value)

    def __len__(self) -> int:
        return int(self.stamps_s.shape[0])

    def frame(self, i: int) -> LandmarkFrame:
        return LandmarkFrame(float(self.stamps_s[i]), self.pose_xyz[i], self.pose_visibility[i], self.hands_xyz[i],
                             self.hands_present[i], self.hands_visibility[i], self.metric)

    def __iter__(self) -> Iterator[LandmarkFrame]:
        return (self.frame(i) for i in range(len(self)))

    @property
    def duration_s(self) -> float:
        return float(self.stamps_s[-1] - self.stamps_s[0]) if len(self) else 0.0

    def take(self, indices: np.ndarray | slice) -> LandmarkSequence:
        """The frames at ``indices`` (which must keep the stamps increasing)."""
        return LandmarkSequence(self.stamps_s[indices], self.pose_xyz[indices], self.pose_visibility[indices],
                                self.hands_xyz[indices], self.hands_present[indices], self.hands_visibility[indices],
                                self.metric)

    def shifted(self, dt_s: float) -> LandmarkSequence:
        """The same frames with every stamp moved by ``dt_s``."""
        return LandmarkSequence(self.stamps_s + dt_s, self.pose_xyz, self.pose_visibility, self.hands_xyz,
                                self.hands_present, self.hands_visibility, self.metric)

    @classmethod
    def from_frames(cls, frames: Sequence[LandmarkFrame]) -> LandmarkSequence:
        if not frames:
            raise FrameError("a sequence needs at least one frame")
        metric = {f.metric for f in frames}
        if len(metric) != 1:
            raise FrameError("frames mix metric and normalised image coordinates")
        return cls(
            np.array([f.stamp_s for f in frames]),
            np.stack([f.pose_xyz for f in frames]),
            np.stack([f.pose_visibility for f in frames]),
            np.stack([f.hands_xyz for f in frames]),
            np.stack([f.hands_present for f in frames]),
            np.stack([f.hands_visibility for f in frames]),
            metric.pop(),
        )

    @classmethod
    def concat(cls, parts: Sequence[LandmarkSequence]) -> LandmarkSequence:
        if not parts:
            raise FrameError("nothing to concatenate")
        if len({p.metric for p in parts}) != 1:
            raise FrameError("sequences mix metric and normalised image coordinates")
        return cls(*(np.concatenate([getattr(p, k) for p in parts]) for k in _ARRAY_FIELDS), parts[0].metric)


_ARRAY_FIELDS = ("stamps_s", "pose_xyz", "pose_visibility", "hands_xyz", "hands_present", "hands_visibility")


def mirror_sequence(seq: LandmarkSequence) -> LandmarkSequence:
    """What a mirrored camera shows: x negated (or 1 - x in image coordinates) and left/right swapped.

    The operation is its own inverse, so a source whose camera is mirrored applies it once to undo it.
    """
    pose = seq.pose_xyz[:, _POSE_MIRROR].copy()
    hands = seq.hands_xyz[:, ::-1].copy()
    present = seq.hands_present[:, ::-1]
    if seq.metric:
        pose[..., 0] *= -1.0
        hands[..., 0] *= -1.0
    else:
        pose[..., 0] = 1.0 - pose[..., 0]
        hands[..., 0] = np.where(present[..., None], 1.0 - hands[..., 0], 0.0)
    return LandmarkSequence(seq.stamps_s, pose, seq.pose_visibility[:, _POSE_MIRROR], hands, present,
                            seq.hands_visibility[:, ::-1], seq.metric)


def mirror_frame(frame: LandmarkFrame) -> LandmarkFrame:
    """:func:`mirror_sequence` for one frame."""
    return mirror_sequence(LandmarkSequence.from_frames([frame])).frame(0)


class Resampler:
    """Maps frames at any rate onto the model's fixed rate (R7), the same way live and offline.

    Tick ``k`` of a run is at ``t0 + k / rate_hz``, where ``t0`` is the run's first stamp; it takes the
    first frame stamped at or after it. :meth:`push` returns how many ticks a new frame fills and whether
    a new run started (first frame, a gap longer than ``max_gap_s``, or a stamp that went backwards).
    """

    def __init__(self, rate_hz: float, max_gap_s: float) -> None:
        if rate_hz <= 0.0 or max_gap_s <= 0.0:
            raise ValueError("rate_hz and max_gap_s must be positive")
        self.rate_hz = float(rate_hz)
        self.max_gap_s = float(max_gap_s)
        self.reset()

    def reset(self) -> None:
        self._t0: float | None = None
        self._last = -math.inf
        self._ticks = 0

    def push(self, stamp_s: float) -> tuple[bool, int]:
        restarted = False
        if self._t0 is None or stamp_s <= self._last or stamp_s - self._last > self.max_gap_s:
            self._t0, self._ticks, restarted = stamp_s, 0, True
        self._last = stamp_s
        total = math.floor((stamp_s - self._t0) * self.rate_hz + 1e-9) + 1
        n, self._ticks = total - self._ticks, total
        return restarted, n


def resample_runs(stamps_s: np.ndarray, rate_hz: float, max_gap_s: float) -> list[np.ndarray]:
    """Frame indices of each tick, per run, exactly as a live :class:`Resampler` would take them."""
    resampler = Resampler(rate_hz, max_gap_s)
    runs: list[list[int]] = []
    for i, stamp in enumerate(np.asarray(stamps_s, dtype=np.float64)):
        restarted, n = resampler.push(float(stamp))
        if restarted:
            runs.append([])
        runs[-1].extend([i] * n)
    return [np.array(r, dtype=np.int64) for r in runs]
