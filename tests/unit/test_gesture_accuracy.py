"""The shipped model on held-out synthetic gestures, under each failure mode of reference/fusion.md §11,
and the live recogniser end to end ("place it there" + pointing → POINT_AT with the right area).

Held-out clips come from the generator's "test" streams, which never produce a training or
validation clip (``synthetic.rng_for``).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from cellctl.config import CellConfig
from cellctl.gestures.dataset import Windows
from cellctl.gestures.evaluate import clips_windows, heldout_clips, score_events, score_windows
from cellctl.gestures.frames import LandmarkSequence, mirror_sequence
from cellctl.gestures.model import GestureModel
from cellctl.gestures.recognizer import GestureRecognizer, RecognizerSettings
from cellctl.gestures.synthetic import (
    IDLE_VARIANTS,
    Augment,
    Clip,
    Scene,
    make_clip,
    make_session,
    parse_schedule,
    rng_for,
)
from cellctl.messages import GestureId

CONFIG = CellConfig()
SCENE = Scene.from_config(CONFIG)


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    """Batch-1 inference runs best on one thread (as the gesture process does); restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def model() -> GestureModel:
    return GestureModel.load()


def _with_sequence(clip: Clip, seq: LandmarkSequence) -> Clip:
    return replace(clip, sequence=seq)


def _no_hands(clip: Clip) -> Clip:
    s = clip.sequence
    return _with_sequence(clip, LandmarkSequence(s.stamps_s, s.pose_xyz, s.pose_visibility, s.hands_xyz,
                                                 np.zeros_like(s.hands_present), s.hands_visibility))


def test_shipped_model_reaches_95_percent_on_held_out_synthetic_gestures(model):
    clips = heldout_clips(25, seed=7, scene=SCENE)
    score = score_windows(model, clips_windows(model, clips))
    assert score.n > 1000
    assert score.accuracy >= 0.95, score.confusion
    assert np.all(score.recall >= 0.9), score.confusion


FAILURE_MODES = {
    # name: (augment, transform of each clip, minimum window accuracy)
    "R1 double jitter and noise": (replace(Augment(), noise=2.0), None, 0.95),
    "R2 long runs of missing hands": (replace(Augment(), hand_dropout=4.0), None, 0.92),
    "R2 hands never detected": (Augment(), _no_hands, 0.9),
    "R4 left/right hand swaps": (replace(Augment(), swap_prob=1.0), None, 0.97),
    "R4 mirrored camera": (Augment(), lambda c: _with_sequence(c, mirror_sequence(c.sequence)), 0.97),
    "R5 heavy occlusion": (replace(Augment(), occlusion=2.5), None, 0.95),
    "R7 15 fps source": (replace(Augment(), fps_range=(15.0, 15.0)), None, 0.95),
    "R7 30 fps source": (replace(Augment(), fps_range=(30.0, 30.0)), None, 0.95),
    "R12 left-handed": (replace(Augment(), left_handed_prob=1.0), None, 0.95),
}


@pytest.mark.parametrize("mode", list(FAILURE_MODES))
def test_failure_modes(model, mode):
    augment, transform, minimum = FAILURE_MODES[mode]
    clips = heldout_clips(10, seed=11, scene=SCENE, augment=augment)
    if transform is not None:
        clips = [transform(c) for c in clips]
    windows = clips_windows(model, clips)
    score = score_windows(model, windows)
    assert score.accuracy >= minimum, f"{mode}: {score.accuracy:.3f}\n{score.confusion}"


def test_missing_hands_are_encoded_as_absent_in_the_failure_mode_data(model):
    clips = heldout_clips(3, seed=11, scene=SCENE)
    w = clips_windows(model, [_no_hands(c) for c in clips])
    assert isinstance(w, Windows) and len(w) > 0
    assert np.all(w.x[:, :, 60] == 0.0) and np.all(w.x[:, :, 124] == 0.0)  # both presence flags off


def test_live_recogniser_events_for_every_class(model):
    clips = heldout_clips(8, seed=13, scene=SCENE)
    score = score_events(model, clips, CONFIG)
    for name, (ok, total) in score.per_class_detected.items():
        assert ok >= total - 1, f"{name}: {ok}/{total}"
    assert score.wrong_class_clips <= 1
    assert score.point_area_correct >= score.point_clips_with_area - 1


def test_idle_motion_false_positive_rate_is_bounded(model):
    """R8: idle and "doing something else" motion: every idle activity, four times."""
    clips = [make_clip(GestureId.NO_GESTURE, rng_for(17, "test", i), SCENE, variant=v)
             for i, v in enumerate(IDLE_VARIANTS * 4)]
    score = score_events(model, clips, CONFIG)
    assert score.idle_clips_with_event <= 2
    assert score.false_events_per_min <= 1.0


def test_stop_is_recognised_soon_after_the_hand_is_up(model):
    delays = []
    for i in range(8):
        clip = make_clip(GestureId.STOP, rng_for(19, "test", i), SCENE, end_in_hold=False)
        rec = GestureRecognizer(model, clip.geometry, RecognizerSettings.from_config(CONFIG))
        hold_start = clip.sequence.stamps_s[np.argmax(clip.labels == int(GestureId.STOP))]
        events = [e for e in (rec.push(f) for f in clip.sequence) if e is not None]
        assert events and events[0].gesture == GestureId.STOP
        delays.append(events[0].stamp_s - hold_start)
    assert np.median(delays) <= 0.6  # stream seconds (not wall-clock): window + debounce, not the fusion window


@pytest.mark.parametrize(("area", "left_handed"), [("left", False), ("right", True), ("center", False)])
def test_place_it_there_with_a_point_at_gives_the_area(model, area, left_handed):
    seq, labels, clips = make_session(parse_schedule(f"NO_GESTURE,POINT_AT@{area}"), rng_for(23, "test"), SCENE,
                                      left_handed=left_handed)
    rec = GestureRecognizer.from_config(CONFIG, model)
    events = [e for e in (rec.push(f) for f in seq) if e is not None]
    assert events, "no gesture recognised"
    assert {e.gesture for e in events} == {GestureId.POINT_AT}
    with_area = [e for e in events if e.area is not None]
    assert with_area and with_area[-1].area == area
    assert 0.0 < with_area[-1].pointing_uncertainty_rad < 0.35
    point_start = clips[1].sequence.stamps_s[0]
    assert all(e.stamp_s >= point_start for e in events)  # nothing fired during the idle clip
