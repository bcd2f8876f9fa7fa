"""Recorded landmark sequences: a documented ``.npz`` format, written and read with validation.

Format ``cellctl-landmarks`` version 1 (``numpy.savez_compressed``; N frames):

======================  ================  ===============================================================
key                     shape, dtype      meaning
======================  ================  ===============================================================
``format``              (), str           ``"cellctl-landmarks"``
``version``             (), int           1
``metric``              (), bool          True: metres in the sensor frame; False: normalised image coords
``stamps_s``            (N,), float64     strictly increasing seconds
``pose_xyz``            (N, 33, 3), f32   see :mod:`cellctl.gestures.frames`
``pose_visibility``     (N, 33), f32      0..1
``hands_xyz``           (N, 2, 21, 3)     slot 0 left, 1 right (as labelled by the source); zeros if absent
``hands_present``       (N, 2), bool
``hands_visibility``    (N, 2, 21), f32   informational
``labels``              (N,), int8        optional: GestureId per frame, -1 = not labelled
``sensor_to_base``      (4, 4), f64       optional: the camera pose when recorded (else the config's)
``note``                (), str           optional free text
======================  ================  ===============================================================

:func:`load_recording` raises :class:`RecordingError` naming the file and what is wrong.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cellctl.gestures.frames import FrameError, LandmarkSequence
from cellctl.gestures.geometry import SensorGeometry
from cellctl.messages import GestureId

RECORDING_FORMAT = "cellctl-landmarks"
RECORDING_VERSION = 1
_REQUIRED = ("format", "version", "metric", "stamps_s", "pose_xyz", "pose_visibility", "hands_xyz",
             "hands_present", "hands_visibility")
_OPTIONAL = ("labels", "sensor_to_base", "note")


class RecordingError(ValueError):
    """A recorded landmark file is missing, unreadable or not in the documented format."""


@dataclass(frozen=True, eq=False)
class Recording:
    sequence: LandmarkSequence
    labels: np.ndarray | None = None  # (N,) int8
    geometry: SensorGeometry | None = None
    note: str = ""


def save_recording(path: str | Path, sequence: LandmarkSequence, labels: np.ndarray | None = None,
                   geometry: SensorGeometry | None = None, note: str = "") -> Path:
    """Write a recording; ``labels`` are per-frame GestureId values (-1 = unlabelled)."""
    path = Path(path)
    data: dict[str, np.ndarray] = {
        "format": np.array(RECORDING_FORMAT),
        "version": np.array(RECORDING_VERSION),
        "metric": np.array(sequence.metric),
        "stamps_s": sequence.stamps_s,
        "pose_xyz": sequence.pose_xyz.astype(np.float32),
        "pose_visibility": sequence.pose_visibility.astype(np.float32),
        "hands_xyz": sequence.hands_xyz.astype(np.float32),
        "hands_present": sequence.hands_present,
        "hands_visibility": sequence.hands_visibility.astype(np.float32),
        "note": np.array(note),
    }
    if labels is not None:
        data["labels"] = _check_labels(np.asarray(labels), len(sequence), str(path))
    if geometry is not None:
        t = np.eye(4)
        t[:3, :3], t[:3, 3] = geometry.rotation_base_from_sensor, geometry.sensor_in_base_m
        data["sensor_to_base"] = t
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as fh:
        np.savez_compressed(fh, **data)
    return path


def _check_labels(labels: np.ndarray, n: int, where: str) -> np.ndarray:
    if labels.shape != (n,):
        raise RecordingError(f"{where}: labels must have shape ({n},), got {labels.shape}")
    if labels.dtype.kind not in "iu":
        raise RecordingError(f"{where}: labels must be integers, got {labels.dtype}")
    valid = {-1} | {int(g) for g in GestureId}
    bad = sorted(set(np.unique(labels).tolist()) - valid)
    if bad:
        raise RecordingError(f"{where}: unknown label values {bad} (use -1 or a GestureId: "
                             f"{', '.join(f'{g.value}={g.name}' for g in GestureId)})")
    return labels.astype(np.int8)


def load_recording(path: str | Path) -> Recording:
    """Read and validate a recording."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: recording not found")
    try:
        with np.load(path, allow_pickle=False) as npz:
            data = {k: npz[k] for k in npz.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
        raise RecordingError(f"{path}: not a readable .npz file ({exc})") from None
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise RecordingError(f"{path}: missing keys {missing} (a {RECORDING_FORMAT} file has {list(_REQUIRED)})")
    unknown = sorted(set(data) - set(_REQUIRED) - set(_OPTIONAL))
    if unknown:
        raise RecordingError(f"{path}: unknown keys {unknown}")
    if data["format"].shape != () or str(data["format"]) != RECORDING_FORMAT:
        raise RecordingError(f"{path}: format is {data['format']!r}, expected {RECORDING_FORMAT!r}")
    if data["version"].shape != () or int(data["version"]) != RECORDING_VERSION:
        raise RecordingError(f"{path}: format version {data['version']} is not supported (this code reads "
                             f"{RECORDING_VERSION})")
    if data["hands_present"].dtype != np.bool_:
        raise RecordingError(f"{path}: hands_present must be bool, got {data['hands_present'].dtype}")
    try:
        seq = LandmarkSequence(data["stamps_s"], data["pose_xyz"], data["pose_visibility"], data["hands_xyz"],
                               data["hands_present"], data["hands_visibility"], bool(data["metric"]))
    except FrameError as exc:
        raise RecordingError(f"{path}: {exc}") from None
    if len(seq) == 0:
        raise RecordingError(f"{path}: recording has no frames")
    labels = _check_labels(data["labels"], len(seq), str(path)) if "labels" in data else None
    geometry = None
    if "sensor_to_base" in data:
        t = data["sensor_to_base"]
        try:
            if t.shape != (4, 4):
                raise ValueError(f"expected shape (4, 4), got {t.shape}")
            geometry = SensorGeometry(t[:3, :3], t[:3, 3])
        except ValueError as exc:
            raise RecordingError(f"{path}: sensor_to_base: {exc}") from None
    return Recording(seq, labels, geometry, str(data.get("note", "")))
