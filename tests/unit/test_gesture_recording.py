"""Recorded sequence files: round trip and validation with clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.config import CellConfig
from cellctl.gestures.recording import RecordingError, load_recording, save_recording
from cellctl.gestures.synthetic import Augment, Scene, make_clip, rng_for
from cellctl.messages import GestureId


@pytest.fixture(scope="module")
def clip():
    return make_clip(GestureId.POINT_AT, rng_for(3, "demo"), Scene.from_config(CellConfig()), Augment())


def _arrays(path):
    with np.load(path) as npz:
        return {k: npz[k] for k in npz.files}


def _rewrite(path, **changes):
    data = _arrays(path)
    for key, value in changes.items():
        if value is None:
            data.pop(key)
        else:
            data[key] = value
    np.savez(path, **data)


def test_round_trip_keeps_frames_labels_and_camera(clip, tmp_path):
    path = save_recording(tmp_path / "rec.npz", clip.sequence, clip.labels, clip.geometry, note="hello")
    rec = load_recording(path)
    seq = rec.sequence
    assert len(seq) == len(clip.sequence) and seq.metric
    np.testing.assert_array_equal(seq.stamps_s, clip.sequence.stamps_s)
    np.testing.assert_allclose(seq.pose_xyz, clip.sequence.pose_xyz, atol=1e-6)  # stored as float32
    np.testing.assert_array_equal(seq.hands_present, clip.sequence.hands_present)
    np.testing.assert_array_equal(rec.labels, clip.labels)
    np.testing.assert_allclose(rec.geometry.rotation_base_from_sensor, clip.geometry.rotation_base_from_sensor)
    np.testing.assert_allclose(rec.geometry.sensor_in_base_m, clip.geometry.sensor_in_base_m)
    assert rec.note == "hello"
    # absent hands stay zeros on disk
    data = _arrays(path)
    assert np.all(data["hands_xyz"][~data["hands_present"]] == 0.0)


def test_optional_parts_may_be_left_out(clip, tmp_path):
    rec = load_recording(save_recording(tmp_path / "plain.npz", clip.sequence))
    assert rec.labels is None and rec.geometry is None


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"pose_xyz": None}, r"missing keys \['pose_xyz'\]"),
        ({"format": np.array("something-else")}, "format is"),
        ({"version": np.array(7)}, "format version 7 is not supported"),
        ({"pose_xyz": np.zeros((3, 33, 3))}, r"pose_xyz: expected shape \(\d+, 33, 3\)"),
        ({"hands_present": np.zeros((3, 2))}, "hands_present must be bool"),
        ({"labels": np.full(5, 1, np.int8)}, r"labels must have shape"),
        ({"labels": "bad"}, "labels must"),
        ({"extra": np.zeros(3)}, r"unknown keys \['extra'\]"),
        ({"sensor_to_base": np.eye(3)}, r"sensor_to_base: expected shape \(4, 4\)"),
        ({"sensor_to_base": np.diag([1.0, 1.0, -1.0, 1.0])}, "sensor_to_base: .*not a proper rotation"),
    ],
)
def test_invalid_files_give_clear_errors(clip, tmp_path, changes, message):
    path = save_recording(tmp_path / "rec.npz", clip.sequence, clip.labels, clip.geometry)
    _rewrite(path, **changes)
    with pytest.raises(RecordingError, match=message):
        load_recording(path)


def test_bad_label_values_and_stamps(clip, tmp_path):
    path = save_recording(tmp_path / "rec.npz", clip.sequence, clip.labels)
    labels = clip.labels.copy()
    labels[0] = 9
    _rewrite(path, labels=labels)
    with pytest.raises(RecordingError, match=r"unknown label values \[9\]"):
        load_recording(path)
    stamps = clip.sequence.stamps_s.copy()
    stamps[4] = stamps[3]
    _rewrite(path, labels=clip.labels, stamps_s=stamps)
    with pytest.raises(RecordingError, match="must increase strictly; frame 4"):
        load_recording(path)
    pose = clip.sequence.pose_xyz.copy()
    pose[2, 0, 0] = np.nan
    _rewrite(path, stamps_s=clip.sequence.stamps_s, pose_xyz=pose)
    with pytest.raises(RecordingError, match="NaN"):
        load_recording(path)


def test_not_a_recording_at_all(tmp_path):
    with pytest.raises(RecordingError, match="not found"):
        load_recording(tmp_path / "missing.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"this is not a zip archive")
    with pytest.raises(RecordingError, match="not a readable .npz"):
        load_recording(junk)
    with pytest.raises(RecordingError, match="labels must have shape"):
        save_recording(tmp_path / "x.npz", make_clip(0, rng_for(0, "demo"), Scene.from_config(CellConfig())).sequence,
                       np.zeros(3, np.int8))
