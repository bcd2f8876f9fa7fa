"""The landmark frame format: shapes, validation, absent hands, mirroring, resampling."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.gestures.frames import (
    FrameError,
    LandmarkFrame,
    LandmarkSequence,
    Resampler,
    mirror_frame,
    mirror_sequence,
    resample_runs,
)


def frame(stamp_s: float = 0.0, **overrides) -> LandmarkFrame:
    rng = np.random.default_rng(0)
    values = dict(
        pose_xyz=rng.normal(size=(33, 3)),
        pose_visibility=rng.uniform(size=33),
        hands_xyz=rng.normal(size=(2, 21, 3)),
        hands_present=np.array([True, False]),
    )
    values.update(overrides)
    return LandmarkFrame(stamp_s, **values)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("pose_xyz", np.zeros((25, 3)), r"pose_xyz: expected shape \(33, 3\), got \(25, 3\)"),
        ("pose_xyz", np.zeros((33, 2)), r"pose_xyz: expected shape \(33, 3\)"),
        ("pose_visibility", np.zeros(32), r"pose_visibility: expected shape \(33,\)"),
        ("hands_xyz", np.zeros((21, 3)), r"hands_xyz: expected shape \(2, 21, 3\)"),
        ("hands_present", np.array([True]), r"hands_present: expected shape \(2,\)"),
        ("pose_xyz", np.full((33, 3), np.nan), "NaN"),
        ("pose_visibility", np.full(33, 1.5), r"visibility must lie in \[0, 1\]"),
        ("pose_xyz", "garbage", "cannot be read"),
    ],
)
def test_wrong_frame_shape_or_values_raise_clear_errors(field, value, message):
    with pytest.raises(FrameError, match=message):
        frame(**{field: value})


def test_frame_is_read_only_and_absent_hand_is_zero():
    f = frame()
    assert not f.pose_xyz.flags.writeable
    with pytest.raises(ValueError):
        f.pose_xyz[0, 0] = 1.0
    assert np.all(f.hands_xyz[1] == 0.0)  # the absent right hand: zeros, whatever was passed
    assert np.any(f.hands_xyz[0] != 0.0)
    assert f.hands_visibility.shape == (2, 21)


def test_sequence_round_trips_frames_and_checks_stamps():
    frames = [frame(0.1 * k) for k in range(5)]
    seq = LandmarkSequence.from_frames(frames)
    assert len(seq) == 5
    assert seq.duration_s == pytest.approx(0.4)
    back = seq.frame(3)
    np.testing.assert_array_equal(back.pose_xyz, frames[3].pose_xyz)
    assert back.stamp_s == pytest.approx(0.3)
    with pytest.raises(FrameError, match="must increase strictly; frame 2"):
        LandmarkSequence.from_frames([frame(0.0), frame(0.1), frame(0.1)])
    with pytest.raises(FrameError, match="at least one frame"):
        LandmarkSequence.from_frames([])
    with pytest.raises(FrameError, match="mix metric"):
        LandmarkSequence.from_frames([frame(0.0), frame(0.1, metric=False)])


def test_sequence_shape_errors_name_the_field():
    seq = LandmarkSequence.from_frames([frame(0.0), frame(0.1)])
    with pytest.raises(FrameError, match=r"pose_xyz: expected shape \(2, 33, 3\)"):
        LandmarkSequence(seq.stamps_s, seq.pose_xyz[:, :20], seq.pose_visibility, seq.hands_xyz,
                         seq.hands_present, seq.hands_visibility)


def test_mirror_swaps_sides_negates_x_and_is_its_own_inverse():
    f = frame()
    m = mirror_frame(f)
    np.testing.assert_allclose(m.pose_xyz[12], f.pose_xyz[11] * [-1, 1, 1])  # left shoulder → right slot
    np.testing.assert_allclose(m.pose_xyz[0], f.pose_xyz[0] * [-1, 1, 1])  # nose stays
    assert list(m.hands_present) == [False, True]
    np.testing.assert_allclose(m.hands_xyz[1], f.hands_xyz[0] * [-1, 1, 1])
    seq = LandmarkSequence.from_frames([f, frame(0.1)])
    twice = mirror_sequence(mirror_sequence(seq))
    np.testing.assert_allclose(twice.pose_xyz, seq.pose_xyz)
    np.testing.assert_allclose(twice.hands_xyz, seq.hands_xyz)
    image = frame(metric=False, pose_xyz=np.full((33, 3), 0.2))
    assert mirror_frame(image).pose_xyz[0, 0] == pytest.approx(0.8)


def test_resampler_takes_first_frame_at_or_after_each_tick():
    # 30 fps into 15 Hz: every other frame fills one tick.
    stamps = np.arange(10) / 30.0
    (run,) = resample_runs(stamps, 15.0, 0.5)
    np.testing.assert_array_equal(run, [0, 2, 4, 6, 8])
    # 10 fps into 15 Hz: ticks at 0, 1/15, 2/15, 3/15, 4/15 s; frame 2 (0.2 s) is the first at or after
    # both 2/15 and 3/15, so it fills two ticks (the same frame twice, never a mix of frames).
    (run,) = resample_runs(np.arange(4) / 10.0, 15.0, 0.5)
    np.testing.assert_array_equal(run, [0, 1, 2, 2, 3])


def test_resampler_restarts_on_gap_and_backwards_stamp():
    r = Resampler(15.0, 0.5)
    assert r.push(10.0) == (True, 1)
    assert r.push(10.07) == (False, 1)
    assert r.push(11.0) == (True, 1)  # 0.93 s gap
    assert r.push(10.5) == (True, 1)  # backwards
    runs = resample_runs(np.array([0.0, 0.1, 0.9, 1.0]), 15.0, 0.5)
    assert [list(x) for x in runs] == [[0, 1], [2, 3]]


def test_frames_geometry_and_point_at_do_not_import_torch():
    import subprocess
    import sys

    code = ("import sys; import cellctl.gestures, cellctl.gestures.frames, cellctl.gestures.pointat, "
            "cellctl.gestures.features, cellctl.gestures.recording, cellctl.gestures.synthetic; "
            "sys.exit(1 if 'torch' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code], timeout=120).returncode == 0
