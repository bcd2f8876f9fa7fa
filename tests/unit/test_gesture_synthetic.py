"""The synthetic generator: every class, realistic bodies, and each degradation it claims to model."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from cellctl.config import CellConfig
from cellctl.gestures.body import sample_person
from cellctl.gestures.synthetic import (
    IDLE_VARIANTS,
    Augment,
    Scene,
    make_clip,
    make_session,
    parse_schedule,
    rng_for,
)
from cellctl.messages import GestureId

SCENE = Scene.from_config(CellConfig())


def bone_lengths(clip, a: int, b: int) -> np.ndarray:
    return np.linalg.norm(clip.sequence.pose_xyz[:, a] - clip.sequence.pose_xyz[:, b], axis=1)


@pytest.mark.parametrize("gesture", list(GestureId))
def test_every_class_has_labelled_frames_and_rigid_bones(gesture):
    clip = make_clip(gesture, rng_for(1, "demo", int(gesture)), SCENE, Augment.clean())
    labels = clip.labels
    assert clip.gesture == gesture
    assert np.any(labels == int(gesture))
    if gesture != GestureId.NO_GESTURE:
        assert np.any(labels == 0) and np.any(labels == -1)  # rest before, transitions around the hold
        assert set(np.unique(labels)) <= {-1, 0, int(gesture)}
    # clean clips: 30 fps, nothing missing, bones keep their length
    assert np.allclose(np.diff(clip.sequence.stamps_s), 1 / 30.0)
    assert clip.sequence.hands_present.all()
    upper = bone_lengths(clip, 11, 13)
    np.testing.assert_allclose(upper, clip.person.upper_arm_m, rtol=1e-9)
    np.testing.assert_allclose(bone_lengths(clip, 14, 16), clip.person.forearm_m, rtol=1e-9)


def test_gesture_poses_are_what_they_claim():
    # STOP: the gesturing wrist is raised to about shoulder height or above; POINT_AT: below it, towards the table;
    # PAUSE: both wrists in front of the chest, close together.
    for k in range(6):
        for gesture in (GestureId.STOP, GestureId.POINT_AT, GestureId.PAUSE):
            clip = make_clip(gesture, rng_for(2, "demo", 10 * k + int(gesture)), SCENE, Augment.clean(),
                             left_handed=bool(k % 2))
            i = np.nonzero(clip.labels == int(gesture))[0][0]
            pose = clip.geometry.to_base(clip.sequence.pose_xyz[i])
            side = 0 if clip.left_handed else 1
            shoulder_z = pose[11 + side, 2]
            wrist = pose[15 + side]
            if gesture == GestureId.STOP:
                assert wrist[2] > shoulder_z - 0.25
            elif gesture == GestureId.POINT_AT:
                assert wrist[2] < shoulder_z - 0.1
                assert wrist[0] < pose[11 + side, 0]  # reaching towards the robot (−x)
            else:
                assert np.linalg.norm(pose[15] - pose[16]) < 0.35


def test_body_proportions_vary_within_human_ranges():
    people = [sample_person(np.random.default_rng(i)) for i in range(200)]
    heights = np.array([p.height_m for p in people])
    assert heights.min() >= 1.5 and heights.max() <= 1.95 and heights.std() > 0.1
    shoulders = np.array([2 * p.shoulder_half_width_m / p.height_m for p in people])
    assert 0.2 < shoulders.min() and shoulders.max() < 0.32
    arms = np.array([(p.upper_arm_m + p.forearm_m) / p.height_m for p in people])
    assert 0.28 < arms.min() and arms.max() < 0.39


def test_generation_is_deterministic_and_streams_are_separate():
    a = make_clip(GestureId.STOP, rng_for(4, "train", 1), SCENE)
    b = make_clip(GestureId.STOP, rng_for(4, "train", 1), SCENE)
    c = make_clip(GestureId.STOP, rng_for(4, "test", 1), SCENE)
    np.testing.assert_array_equal(a.sequence.pose_xyz, b.sequence.pose_xyz)
    assert len(a.sequence) != len(c.sequence) or not np.allclose(a.sequence.pose_xyz, c.sequence.pose_xyz)


def test_degradations_appear_when_enabled():
    clips = [make_clip(g, rng_for(6, "demo", 100 * int(g) + i), SCENE, replace(Augment(), swap_prob=0.5))
             for g in GestureId for i in range(10)]
    present = np.concatenate([c.sequence.hands_present for c in clips])
    assert 0.02 < 1.0 - present.mean() < 0.5  # some, not most, hand frames are missing
    runs = [np.diff(np.r_[0, (~c.sequence.hands_present[:, 1]).astype(int), 0]) for c in clips]
    assert max(int(np.sum(r == 1)) for r in runs) >= 2  # runs of missing-hand frames
    vis = np.concatenate([c.sequence.pose_visibility for c in clips])
    assert np.mean(vis[:, 25:] < 0.5) > 0.5  # legs mostly hidden behind the table
    assert 0.0 < np.mean(vis[:, 11:17] < 0.5) < 0.1  # arm points occasionally occluded
    fps = [1.0 / np.median(np.diff(c.sequence.stamps_s)) for c in clips]
    assert min(fps) < 20.0 < 25.0 < max(fps)
    assert any(c.left_handed for c in clips) and not all(c.left_handed for c in clips)
    # swapped hand slots: some frames have the "left" hand nearer the right pose wrist
    swapped = 0
    for c in clips:
        seq = c.sequence
        both = seq.hands_present.all(axis=1)
        d_ll = np.linalg.norm(seq.hands_xyz[:, 0, 0] - seq.pose_xyz[:, 15], axis=1)
        d_lr = np.linalg.norm(seq.hands_xyz[:, 0, 0] - seq.pose_xyz[:, 16], axis=1)
        swapped += int(np.sum(both & (d_lr < d_ll)))
    assert swapped > 10
    # noise: rigid bones are no longer rigid
    jitter = np.std(bone_lengths(clips[0], 11, 13))
    assert 0.002 < jitter < 0.1


def test_pointing_targets_and_idle_variants():
    clip = make_clip(GestureId.POINT_AT, rng_for(7, "demo"), SCENE, area="right")
    assert clip.area == "right"
    assert np.linalg.norm(clip.target_in_base_m[:2] - SCENE.areas["right"][:2]) < 0.2
    with pytest.raises(ValueError, match="unknown area 'nowhere'"):
        make_clip(GestureId.POINT_AT, rng_for(7, "demo"), SCENE, area="nowhere")
    for v in IDLE_VARIANTS:
        idle = make_clip(GestureId.NO_GESTURE, rng_for(8, "demo"), SCENE, variant=v)
        assert idle.variant == v and np.all(idle.labels == 0)
    with pytest.raises(ValueError, match="unknown idle variant"):
        make_clip(GestureId.NO_GESTURE, rng_for(8, "demo"), SCENE, variant="dance")


def test_session_joins_clips_of_one_person():
    seq, labels, clips = make_session(parse_schedule("NO_GESTURE,POINT_AT@left,STOP"), rng_for(9, "demo"), SCENE)
    assert len(seq) == len(labels) == sum(len(c.sequence) for c in clips)
    assert np.all(np.diff(seq.stamps_s) > 0)
    assert len({c.person for c in clips}) == 1
    assert [c.gesture for c in clips] == [GestureId.NO_GESTURE, GestureId.POINT_AT, GestureId.STOP]


def test_parse_schedule_errors():
    assert parse_schedule("point_at@left, stop") == [(GestureId.POINT_AT, "left"), (GestureId.STOP, None)]
    with pytest.raises(ValueError, match="unknown gesture 'WAVE'"):
        parse_schedule("WAVE")
    with pytest.raises(ValueError, match="only POINT_AT takes an @area"):
        parse_schedule("STOP@left")
    with pytest.raises(ValueError, match="empty"):
        parse_schedule(" , ")
