"""The one landmark encoder: invariances, explicit absence, side assignment, live == offline (R2-R5)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cellctl.config import CellConfig
from cellctl.gestures.dataset import WindowSpec, sequence_windows, window_label
from cellctl.gestures.features import FEATURE_LAYOUT, FEATURE_SIZE, encode_frame, encode_sequence
from cellctl.gestures.frames import LandmarkSequence, resample_runs
from cellctl.gestures.geometry import SensorGeometry
from cellctl.gestures.model import GestureModel, ModelSpec
from cellctl.gestures.recognizer import GestureRecognizer, RecognizerSettings
from cellctl.gestures.recording import load_recording, save_recording
from cellctl.gestures.synthetic import Augment, Scene, make_clip, rng_for
from cellctl.messages import GestureId

SCENE = Scene.from_config(CellConfig())
BLOCK = {name: slice(a, b) for name, a, b in FEATURE_LAYOUT}


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    """Batch-1 inference runs best on one thread (as the gesture process does); restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def clean_clip(gesture=GestureId.POINT_AT, seed=0, **kw):
    return make_clip(gesture, rng_for(seed, "demo"), SCENE, Augment.clean(), **kw)


def replace_seq(seq: LandmarkSequence, **kw) -> LandmarkSequence:
    fields = dict(stamps_s=seq.stamps_s, pose_xyz=seq.pose_xyz, pose_visibility=seq.pose_visibility,
                  hands_xyz=seq.hands_xyz, hands_present=seq.hands_present, hands_visibility=seq.hands_visibility,
                  metric=seq.metric)
    fields.update(kw)
    return LandmarkSequence(**fields)


def test_layout_is_contiguous_and_complete():
    assert FEATURE_LAYOUT[0][1] == 0 and FEATURE_LAYOUT[-1][2] == FEATURE_SIZE
    for (_, _, stop), (_, start, _) in zip(FEATURE_LAYOUT, FEATURE_LAYOUT[1:], strict=False):
        assert stop == start


def test_features_do_not_depend_on_where_the_camera_is():
    clip = clean_clip()
    seq = clip.sequence
    other = SensorGeometry.look_at(np.array([0.4, -1.2, 1.6]), np.array([1.4, 0.2, 0.4]))
    to_other = lambda p: other.to_sensor(clip.geometry.to_base(p))  # noqa: E731
    moved = replace_seq(seq, pose_xyz=to_other(seq.pose_xyz), hands_xyz=to_other(seq.hands_xyz))
    a = encode_sequence(seq, clip.geometry.up_in_sensor, 0.5)
    b = encode_sequence(moved, other.up_in_sensor, 0.5)
    np.testing.assert_allclose(a, b, atol=2e-5)


def test_absent_hand_is_zeros_with_flag_and_never_carried_over():
    clip = clean_clip()
    seq = clip.sequence
    present = seq.hands_present.copy()
    present[10:20, 1] = False
    dropped = replace_seq(seq, hands_present=present)
    up = clip.geometry.up_in_sensor
    feats = encode_sequence(dropped, up, 0.5)
    assert np.all(feats[10:20, BLOCK["right_present"]] == 0.0)
    assert np.all(feats[10:20, BLOCK["right_shape"]] == 0.0)
    assert np.all(feats[10:20, BLOCK["right_wrist_body"]] == 0.0)
    assert np.all(feats[9, BLOCK["right_present"]] == 1.0)
    # what the source had stored for the hidden hand is irrelevant
    noisy = seq.hands_xyz.copy()
    noisy[10:20, 1] += 5.0
    np.testing.assert_array_equal(feats, encode_sequence(replace_seq(dropped, hands_xyz=noisy), up, 0.5))


def test_invisible_pose_landmark_is_zero_with_flag():
    clip = clean_clip()
    vis = clip.sequence.pose_visibility.copy()
    vis[:, 15] = 0.1  # left wrist hidden: the pose model still gives (invented) coordinates
    feats = encode_sequence(replace_seq(clip.sequence, pose_visibility=vis), clip.geometry.up_in_sensor, 0.5)
    k = 5  # left wrist is the 6th selected pose landmark
    assert np.all(feats[:, 3 * k: 3 * k + 3] == 0.0)
    assert np.all(feats[:, BLOCK["pose_visible"]][:, k] == 0.0)
    # without both shoulders there is no body frame: every coordinate is zero
    vis[:, 11] = 0.0
    feats = encode_sequence(replace_seq(clip.sequence, pose_visibility=vis), clip.geometry.up_in_sensor, 0.5)
    assert np.all(feats == 0.0)


def test_swapped_hand_labels_are_reassigned_by_wrist_distance():
    clip = clean_clip(GestureId.PAUSE)
    seq = clip.sequence
    swapped = replace_seq(seq, hands_xyz=seq.hands_xyz[:, ::-1], hands_present=seq.hands_present[:, ::-1])
    up = clip.geometry.up_in_sensor
    np.testing.assert_array_equal(encode_sequence(seq, up, 0.5), encode_sequence(swapped, up, 0.5))
    # one hand only, in the wrong slot
    present = np.zeros_like(seq.hands_present)
    present[:, 1] = True
    only_right = replace_seq(seq, hands_present=present)
    wrong = replace_seq(seq, hands_xyz=seq.hands_xyz[:, ::-1], hands_present=present[:, ::-1])
    np.testing.assert_array_equal(encode_sequence(only_right, up, 0.5), encode_sequence(wrong, up, 0.5))


def test_live_and_offline_paths_give_identical_windows(tmp_path):
    """R3: the same recorded stream through dataset creation and through the live recogniser."""
    clip = make_clip(GestureId.STOP, rng_for(5, "demo"), SCENE, Augment())
    path = save_recording(tmp_path / "stream.npz", clip.sequence, clip.labels, clip.geometry)
    rec = load_recording(path)
    spec = ModelSpec()
    model = GestureModel.new(spec, seed=1)
    recognizer = GestureRecognizer(model, rec.geometry, RecognizerSettings())
    live = []
    for f in rec.sequence:
        recognizer.push(f)
        if recognizer.last_window is not None and (not live or recognizer.last_window is not live[-1]):
            live.append(recognizer.last_window)
    up = rec.geometry.up_in_sensor
    feats = encode_sequence(rec.sequence, up, spec.visibility_threshold)
    (run,) = resample_runs(rec.sequence.stamps_s, spec.rate_hz, 0.5)
    # a frame that fills two ticks yields one live inference on its last tick
    ends = [end for end in range(spec.window_frames, len(run) + 1) if end == len(run) or run[end] != run[end - 1]]
    offline = [feats[run[end - spec.window_frames: end]] for end in ends]
    assert len(live) == len(offline) > 10
    for a, b in zip(live, offline, strict=True):
        np.testing.assert_array_equal(a, b)
    # and the dataset builder takes its labelled windows from the same rows, at every tick
    x, y = sequence_windows(rec.sequence, rec.labels, up, WindowSpec())
    tick_labels = rec.labels[run]
    labelled = [end for end in range(spec.window_frames, len(run) + 1)
                if window_label(tick_labels[:end], WindowSpec()) >= 0]
    assert len(labelled) == len(x) > 0
    np.testing.assert_array_equal(x, np.stack([feats[run[end - spec.window_frames: end]] for end in labelled]))
    assert set(y) == {int(GestureId.NO_GESTURE), int(GestureId.STOP)}
    single = encode_frame(rec.sequence.frame(7), up, spec.visibility_threshold)
    np.testing.assert_array_equal(single, feats[7])


@pytest.mark.parametrize("gesture", list(GestureId))
def test_features_are_bounded_and_finite(gesture):
    clip = make_clip(gesture, rng_for(11, "demo"), SCENE, Augment())
    feats = encode_sequence(clip.sequence, clip.geometry.up_in_sensor, 0.5)
    assert feats.shape == (len(clip.sequence), FEATURE_SIZE) and feats.dtype == np.float32
    assert np.all(np.isfinite(feats)) and np.abs(feats).max() <= 6.0
