"""Done-when of issue 7: a generated "place it there" with a point-at gesture → the right command and area.

The whole chain with the shipped models: a synthetic point-at clip (cellctl.gestures.synthetic) →
the gesture recogniser (LSTM + point-at) → GestureEvents; "put it there" → the voice API's intent
grammar → a VoiceInput; both → FusionService on the clip's virtual time.
"""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.config import CellConfig
from cellctl.fusion import grammar
from cellctl.fusion.service import FusionService
from cellctl.messages import FusedCommand, FusedId, GestureEvent, GestureId, VoiceInput


@pytest.mark.parametrize(("area", "seed"), [("left", 3), ("right", 5)])
def test_generated_place_it_there_with_a_point_at_becomes_place_object_point_at(area: str, seed: int) -> None:
    from cellctl.gestures.recognizer import GestureRecognizer
    from cellctl.gestures.synthetic import Augment, Scene, make_clip
    from cellctl.voice_api.intents import interpret, known_areas, parse_text

    config = CellConfig()
    clip = make_clip(
        GestureId.POINT_AT, np.random.default_rng(seed), Scene.from_config(config), Augment.clean(),
        area=area, t0_s=1000.0, end_in_hold=False,
    )  # fmt: skip
    recognizer = GestureRecognizer.from_config(config)
    fused: list[FusedCommand] = []
    prompts: list[dict] = []
    service = FusionService.from_config(config, on_fused=fused.append, on_prompt=prompts.append)
    areas = known_areas(list(config.task.areas))
    meaning = interpret(parse_text("put it there", areas), areas)
    events: list[GestureEvent] = []
    spoken = False
    for frame in clip.sequence:
        event = recognizer.push(frame)
        if event is not None:
            events.append(event)
            service.submit(event)
            if event.gesture == GestureId.POINT_AT and not spoken:  # the operator speaks while pointing
                voice = VoiceInput(meaning.voice, frame.stamp_s + 0.3, meaning.area, "put it there", "alexa")
                service.submit(voice)
                spoken = True
        service.step(frame.stamp_s)
    service.step(float(clip.sequence.stamps_s[-1]) + 10.0)
    assert spoken, f"the recogniser saw no point-at: {events}"
    assert fused, f"no fused command; prompts: {prompts}"
    first = fused[0]
    assert first.command == FusedId.PLACE_OBJECT_POINT_AT and first.area == area
    assert any(g.gesture == GestureId.POINT_AT for g in first.gestures) and first.voices[0].text == "put it there"
    assert all(c.command not in grammar.MOTION_COMMANDS for c in fused[1:])  # at most a repeated bare point-at
