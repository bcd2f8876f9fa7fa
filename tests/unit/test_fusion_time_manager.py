"""The recognition window's edges: just inside / outside, several inputs per channel, empty windows."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellctl.fusion.time_manager import TimeManager, encode_tensor
from cellctl.messages import GestureEvent, GestureId, VoiceId, VoiceInput

W = 2.0
G, V = GestureId, VoiceId


def gesture(g: GestureId, t: float, area: str | None = None) -> GestureEvent:
    return GestureEvent(gesture=g, confidence=0.9, stamp_s=t, area=area)


def voice(v: VoiceId, t: float, area: str | None = None) -> VoiceInput:
    return VoiceInput(command=v, stamp_s=t, area=area)


def test_window_opens_on_the_first_input_and_closes_at_its_end_exactly() -> None:
    tm = TimeManager(window_s=W)
    assert tm.poll(1e6) == []  # nothing before any input
    tm.add(voice(V.CAN_GO, 10.0))
    assert tm.is_open and tm.open_since_s == 10.0 and tm.deadline_s == 12.0
    assert tm.poll(11.999) == []
    (window,) = tm.poll(12.0)  # now == end: closes
    assert (window.open_s, window.end_s, window.closed_s) == (10.0, 12.0, 12.0)
    assert window.tensor == (0.0, 0.0, float(V.CAN_GO), 0.0)
    assert not tm.is_open and tm.poll(100.0) == []


def test_first_input_can_be_a_gesture() -> None:
    tm = TimeManager(window_s=W)
    tm.add(gesture(G.POINT_AT, 5.0, "left"))
    (window,) = tm.poll(7.0)
    assert window.open_s == 5.0 and window.tensor == (2.0, 0.0, 0.0, 0.0)


def test_input_just_inside_joins_and_input_exactly_at_the_end_opens_the_next_window() -> None:
    tm = TimeManager(window_s=W)
    tm.add(gesture(G.POINT_AT, 10.0, "left"))
    tm.add(voice(V.PUT_OBJECT_IN_AREA_GESTURE, 12.0 - 1e-6))  # just inside
    tm.add(voice(V.CAN_GO, 12.0))  # exactly at the end: outside
    first, second = tm.poll(20.0)
    assert first.voice_ids == (V.PUT_OBJECT_IN_AREA_GESTURE,)
    assert first.tensor == (2.0, 0.0, 5.0, 0.0)
    assert second.open_s == 12.0 and second.end_s == 14.0
    assert second.voice_ids == (V.CAN_GO,) and second.gestures == ()


def test_input_just_outside_waits_until_the_first_window_closes() -> None:
    tm = TimeManager(window_s=W)
    tm.add(voice(V.REPLAN_TRAJECTORY, 0.0))
    tm.add(gesture(G.STOP, 2.001))  # arrives while the first window is still open
    (first,) = tm.poll(2.0)
    assert first.gestures == () and first.voice_ids == (V.REPLAN_TRAJECTORY,)
    assert tm.is_open and tm.open_since_s == 2.001  # the waiting input opened the next window
    assert tm.poll(4.0) == []
    (second,) = tm.poll(4.001)
    assert second.gesture_ids == (G.STOP,)


def test_several_inputs_per_channel_are_kept_and_the_tensor_holds_distinct_ids_in_stamp_order() -> None:
    tm = TimeManager(window_s=W)
    tm.add(gesture(G.POINT_AT, 1.0, "left"))
    tm.add(gesture(G.POINT_AT, 1.5, "right"))  # a repeat: same slot
    tm.add(voice(V.MOVED_OBJECT, 1.2))
    tm.add(voice(V.CAN_GO, 1.1))  # earlier stamp, later arrival: it comes first
    (window,) = tm.poll(3.0)
    assert window.gesture_ids == (G.POINT_AT, G.POINT_AT)
    assert [g.area for g in window.gestures] == ["left", "right"]
    assert window.voice_ids == (V.CAN_GO, V.MOVED_OBJECT)
    assert window.tensor == (2.0, 0.0, float(V.CAN_GO), float(V.MOVED_OBJECT))
    assert not window.overflow


def test_more_distinct_ids_than_slots_set_overflow_and_keep_every_input() -> None:
    tm = TimeManager(window_s=W)
    for i, v in enumerate((V.CAN_GO, V.USER_MOVED, V.WAIT_FOR_COMMAND)):
        tm.add(voice(v, 1.0 + 0.1 * i))
    (window,) = tm.poll(3.0)
    assert window.overflow and len(window.voices) == 3
    assert window.tensor == (0.0, 0.0, float(V.CAN_GO), float(V.USER_MOVED))


def test_empty_inputs_neither_open_nor_fill_a_window() -> None:
    tm = TimeManager(window_s=W)
    assert tm.add(gesture(G.NO_GESTURE, 1.0)) is False
    assert tm.add(voice(V.NULL, 1.0)) is False
    assert not tm.is_open and tm.poll(10.0) == [] and tm.ignored == 2
    tm.add(voice(V.CAN_GO, 20.0))
    tm.add(gesture(G.NO_GESTURE, 20.5))
    (window,) = tm.poll(22.0)
    assert window.gestures == () and window.tensor == (0.0, 0.0, 10.0, 0.0)


def test_an_input_stamped_before_the_opening_one_but_after_the_last_window_joins() -> None:
    tm = TimeManager(window_s=W)
    tm.add(voice(V.PUT_OBJECT_IN_AREA_GESTURE, 10.3))
    tm.add(gesture(G.POINT_AT, 10.0, "left"))  # the gesture process was slower to deliver
    (window,) = tm.poll(12.3)
    assert window.open_s == 10.3 and window.gestures[0].stamp_s == 10.0
    assert window.tensor == (2.0, 0.0, 5.0, 0.0)


def test_late_input_of_a_closed_window_goes_to_the_next_one_and_is_counted() -> None:
    tm = TimeManager(window_s=W)
    tm.add(voice(V.CAN_GO, 0.0))
    tm.poll(2.0)
    tm.add(gesture(G.PAUSE, 1.5))  # belongs to the decided window: too late for it
    assert tm.late == 1 and tm.open_since_s == 2.0  # counts as stamped at the boundary
    (window,) = tm.poll(4.0)
    assert window.gesture_ids == (G.PAUSE,) and window.late == 1


def test_grace_delays_the_decision_but_not_the_membership() -> None:
    tm = TimeManager(window_s=W, grace_s=0.1)
    tm.add(voice(V.PUT_OBJECT_IN_AREA_GESTURE, 0.0))
    assert tm.poll(2.05) == []
    tm.add(gesture(G.POINT_AT, 1.99, "left"))  # in flight at the end: still counts
    tm.add(gesture(G.STOP, 2.0))  # at the end: next window even within the grace
    (window,) = tm.poll(2.1)
    assert window.tensor == (2.0, 0.0, 5.0, 0.0)
    assert tm.open_since_s == 2.0


def test_one_poll_closes_every_due_window_in_order() -> None:
    tm = TimeManager(window_s=W)
    for t in (0.0, 3.0, 6.0):
        tm.add(voice(V.CAN_GO, t))
    windows = tm.poll(100.0)
    assert [w.open_s for w in windows] == [0.0, 3.0, 6.0]
    assert [w.index for w in windows] == [0, 1, 2]


def test_flush_closes_the_open_window_at_once() -> None:
    tm = TimeManager(window_s=W)
    tm.add(voice(V.CAN_GO, 0.0))
    (window,) = tm.flush(0.5)
    assert window.closed_s == 0.5 and not tm.is_open


@pytest.mark.parametrize(
    "bad",
    [
        "not an input",
        GestureEvent(gesture=7, confidence=1.0, stamp_s=0.0),  # type: ignore[arg-type]
        VoiceInput(command=99, stamp_s=0.0),  # type: ignore[arg-type]
        VoiceInput(command=VoiceId.CAN_GO, stamp_s=math.nan),
        GestureEvent(gesture=GestureId.STOP, confidence=1.0, stamp_s=math.inf),
        VoiceInput(command=VoiceId.CAN_GO, stamp_s="1.0"),  # type: ignore[arg-type]
    ],
)
def test_malformed_inputs_raise_a_clear_error_and_leave_the_window_alone(bad: object) -> None:
    tm = TimeManager(window_s=W)
    with pytest.raises(ValueError, match="GestureEvent|VoiceInput|stamp_s"):
        tm.add(bad)  # type: ignore[arg-type]
    assert not tm.is_open


def test_bad_settings_are_refused() -> None:
    for kwargs in ({"window_s": 0.0}, {"window_s": math.nan}, {"grace_s": -1.0}, {"slots_per_channel": 0}):
        with pytest.raises(ValueError):
            TimeManager(**kwargs)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="now_s"):
        TimeManager().poll(math.nan)


def test_encode_tensor_pads_with_zeros_and_ignores_empty_ids() -> None:
    assert encode_tensor([], []) == ((0.0, 0.0, 0.0, 0.0), False)
    assert encode_tensor([0, 2, 2, 0], [5, 0, 5]) == ((2.0, 0.0, 5.0, 0.0), False)
    assert encode_tensor([1, 2, 3], [], slots_per_channel=2) == ((1.0, 2.0, 0.0, 0.0), True)
    assert encode_tensor([3], [4, 6], slots_per_channel=3) == ((3.0, 0.0, 0.0, 4.0, 6.0, 0.0), False)


@settings(max_examples=150, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.booleans(),  # gesture or voice
            st.integers(min_value=0, max_value=11),
            st.floats(min_value=0.0, max_value=20.0, allow_nan=False),  # stamp
            st.floats(min_value=0.0, max_value=0.5, allow_nan=False),  # delivery delay
        ),
        max_size=25,
    ),
    st.floats(min_value=0.0, max_value=0.3, allow_nan=False),
)
def test_every_input_lands_in_exactly_one_ordered_window(raw: list, grace_s: float) -> None:
    tm = TimeManager(window_s=W, grace_s=grace_s)
    items = []
    for is_gesture, ident, stamp, delay in raw:
        item = gesture(GestureId(ident % 4), stamp) if is_gesture else voice(VoiceId(ident), stamp)
        items.append((stamp + delay, item))
    windows = []
    for arrival, item in sorted(items, key=lambda a: a[0]):  # delivered in arrival order, polled as time passes
        windows += tm.poll(arrival)
        tm.add(item)
    windows += tm.poll(100.0) + tm.flush(100.0)
    assert not tm.is_open
    kept = [id(i) for _a, i in items if not ((isinstance(i, GestureEvent) and i.gesture == 0)
                                              or (isinstance(i, VoiceInput) and i.command == 0))]  # fmt: skip
    seen = [id(i) for w in windows for i in (*w.gestures, *w.voices)]
    assert sorted(seen) == sorted(kept)  # none lost, none twice, no empty input
    for before, after in zip(windows, windows[1:], strict=False):
        assert after.open_s >= before.end_s and after.index == before.index + 1
    for w in windows:
        assert w.end_s == pytest.approx(w.open_s + W)
        assert w.closed_s >= w.end_s + grace_s or w.closed_s == 100.0
        members = (*w.gestures, *w.voices)
        assert members and all(m.stamp_s < w.end_s for m in members)
        assert w.tensor == encode_tensor(list(w.gesture_ids), list(w.voice_ids))[0]
        assert any(w.tensor)
