"""The human-tracking feed: JSON validation, the UDP receiver's rules, the clock conventions."""

from __future__ import annotations

import json
import socket
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellctl.config import CellConfig, parse_config
from cellctl.safety.human import HumanRules, check_human
from cellctl.tracking.schema import (
    MAX_DATAGRAM_BYTES,
    MAX_PARTS,
    FeedError,
    FeedLimits,
    encode_sample,
    parse_datagram,
)
from cellctl.tracking.source import create_source
from cellctl.tracking.udp import UdpHumanFeed

LIMITS = FeedLimits()


def doc(**overrides) -> dict:
    base = {
        "v": 1,
        "t": 100.0,
        "seq": 1,
        "capsules": [{"name": "torso", "a": [1.2, 0.0, 0.1], "b": [1.2, 0.0, 0.6], "r": 0.2, "v": [0.5, 0.0, 0.0]}],
        "keypoints": [{"name": "wrist", "p": [0.9, -0.2, 0.3], "r": 0.08, "v": [0.0, 0.1, 0.0]}],
    }
    base.update(overrides)
    return base


def raw(d: dict) -> bytes:
    return json.dumps(d).encode()


def reason_of(data: bytes) -> str:
    with pytest.raises(FeedError) as info:
        parse_datagram(data, LIMITS)
    return info.value.reason


# ------------------------------------------------------------------------------ schema
def test_valid_capsules_and_keypoints():
    sample = parse_datagram(raw(doc()), LIMITS)
    assert sample.names == ("torso", "wrist")
    np.testing.assert_allclose(sample.a_m, [[1.2, 0.0, 0.1], [0.9, -0.2, 0.3]])
    np.testing.assert_allclose(sample.b_m, [[1.2, 0.0, 0.6], [0.9, -0.2, 0.3]])  # keypoint: a == b
    np.testing.assert_allclose(sample.radius_m, [0.2, 0.08])
    np.testing.assert_allclose(sample.velocity_m_s, [[0.5, 0.0, 0.0], [0.0, 0.1, 0.0]])
    assert sample.t_sender_s == 100.0 and sample.seq == 1


def test_millimetres_are_converted_and_defaults_apply():
    d = {"v": 1, "t": 5, "units": "mm", "keypoints": [{"p": [900, -200, 300]}]}
    sample = parse_datagram(raw(d), FeedLimits(default_radius_m=0.12))
    np.testing.assert_allclose(sample.a_m, [[0.9, -0.2, 0.3]])
    assert sample.radius_m[0] == pytest.approx(0.12)  # default radius is in metres, not scaled
    assert sample.names == ("keypoint0",) and sample.velocity_m_s is None


def test_empty_scene_is_explicit_and_valid():
    sample = parse_datagram(raw({"v": 1, "t": 1.0, "capsules": []}), LIMITS)
    assert sample.a_m.shape == (0, 3) and sample.radius_m.shape == (0,)


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b"{not json", "json"),
        (b"\xff\xfe\x00", "json"),
        (b"[1, 2, 3]", "json"),
        (raw(doc(v=2)), "version"),
        (raw(doc(v=True)), "version"),
        (raw({k: v for k, v in doc().items() if k != "t"}), "timestamp"),
        (raw(doc(t="now")), "timestamp"),
        (raw(doc(extra=1)), "schema"),
        (raw(doc(frame="camera")), "schema"),
        (raw(doc(units="inch")), "schema"),
        (raw(doc(seq=-1)), "schema"),
        (raw({"v": 1, "t": 1.0}), "schema"),
        (raw(doc(capsules={"a": 1})), "schema"),
        (raw(doc(capsules=[[1, 2, 3]])), "schema"),
        (raw(doc(capsules=[{"a": [0, 0, 0], "b": [0, 0, 0], "radius": 0.2}])), "schema"),  # misspelt key
        (raw(doc(capsules=[{"a": [0, 0, 0], "b": [0, 0, 0], "name": ""}])), "schema"),
        (raw(doc(capsules=[{"a": [0, 0], "b": [0, 0, 0]}])), "shape"),
        (raw(doc(capsules=[{"a": [0, 0, 0, 0], "b": [0, 0, 0]}])), "shape"),
        (raw(doc(capsules=[{"a": [[0, 0, 0]], "b": [0, 0, 0]}])), "shape"),
        (raw(doc(capsules=[{"b": [0, 0, 0]}])), "shape"),
        (raw(doc(keypoints=[{"p": [0, "x", 0]}])), "shape"),
        (raw(doc(keypoints=[{"p": [0, True, 0]}])), "shape"),
        (raw(doc(keypoints=[{"p": [0, 0, 0]}] * (MAX_PARTS + 1))), "shape"),
        (raw(doc(keypoints=[{"p": [0, 0, 0], "r": -0.1, "v": [0, 0, 0]}])), "range"),
        (raw(doc(keypoints=[{"p": [0, 0, 0], "r": 5.0, "v": [0, 0, 0]}])), "range"),
        (raw(doc(keypoints=[{"p": [0, 0, 0], "v": [20.0, 0, 0]}])), "range"),
        (raw(doc(keypoints=[{"p": [0, 0, 0]}])), "schema"),  # v for the capsule but not the keypoint
        (raw(doc(keypoints=[{"p": [9.0, 0, 0], "v": [0, 0, 0]}])), "workspace"),
        (raw(doc(capsules=[{"a": [0, 0, 0], "b": [0, 0, -2.0]}], keypoints=[])), "workspace"),
        (b" " * (MAX_DATAGRAM_BYTES + 1), "size"),
    ],
)
def test_rejected_with_reason(data, reason):
    assert reason_of(data) == reason


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity"])
def test_non_finite_numbers_are_rejected(literal):
    text = json.dumps(doc())
    assert reason_of(text.replace('"r": 0.2', f'"r": {literal}').encode()) == "nan"
    assert reason_of(text.replace('"t": 100.0', f'"t": {literal}').encode()) == "nan"
    assert reason_of(text.replace("[0.9, -0.2, 0.3]", f"[0.9, {literal}, 0.3]").encode()) == "nan"


def test_encode_round_trip():
    a = np.array([[1.0, 0.5, 0.1], [0.8, 0.2, 0.3]])
    b = a + [0.0, 0.0, 0.2]
    v = np.array([[0.1, 0.0, 0.0], [0.0, -0.2, 0.0]])
    data = encode_sample(12.5, ("torso", "arm"), a, b, np.array([0.2, 0.07]), v, seq=7)
    sample = parse_datagram(data, LIMITS)
    np.testing.assert_allclose(sample.a_m, a)
    np.testing.assert_allclose(sample.b_m, b)
    np.testing.assert_allclose(sample.velocity_m_s, v)
    assert sample.seq == 7 and sample.t_sender_s == 12.5


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=512))
def test_arbitrary_bytes_never_raise_anything_but_feed_error(data):
    try:
        parse_datagram(data, LIMITS)
    except FeedError:
        pass


@settings(max_examples=100, deadline=None)
@given(
    st.recursive(
        st.none() | st.booleans() | st.floats(allow_nan=True) | st.integers() | st.text(max_size=5),
        lambda children: st.lists(children, max_size=4) | st.dictionaries(st.sampled_from(list("vtabpr")), children),
        max_leaves=12,
    )
)
def test_arbitrary_json_never_raises_anything_but_feed_error(value):
    try:
        parse_datagram(json.dumps(value).encode(), LIMITS)
    except FeedError:
        pass


# ------------------------------------------------------------------------------ receiver
class Clocks:
    """Monotonic and wall clocks the test moves by hand (wall = monotonic + 1000 s)."""

    def __init__(self) -> None:
        self.mono = 50.0

    def monotonic(self) -> float:
        return self.mono

    def wall(self) -> float:
        return self.mono + 1000.0


@pytest.fixture
def clocks() -> Clocks:
    return Clocks()


@pytest.fixture
def feed(clocks):
    f = UdpHumanFeed(LIMITS, max_age_s=0.1, port=0, monotonic=clocks.monotonic, wall=clocks.wall)
    yield f
    f.close()


@pytest.fixture
def sender():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield s
    s.close()


def send_and_poll(feed: UdpHumanFeed, sender: socket.socket, *datagrams: bytes):
    """Send datagrams, then poll until the receiver has seen all of them (loopback, generous timeout)."""
    expected = feed.stats()["received"] + len(datagrams)
    for data in datagrams:
        sender.sendto(data, ("127.0.0.1", feed.port))
    deadline = time.monotonic() + 5.0
    state = feed.latest()
    while feed.stats()["received"] < expected and time.monotonic() < deadline:
        state = feed.poll()
        time.sleep(0.001)
    return state


def test_poll_without_data_returns_none_without_blocking(feed):
    start = time.monotonic()
    for _ in range(100):
        assert feed.poll() is None
    assert time.monotonic() - start < 5.0  # generous: a blocking recv would hang the test instead


def test_good_datagram_gives_a_human_state_on_the_monotonic_scale(feed, sender, clocks):
    state = send_and_poll(feed, sender, raw(doc(t=clocks.wall() - 0.03)))
    assert state is not None and state.names == ("torso", "wrist")
    assert state.stamp_s == pytest.approx(clocks.mono - 0.03)
    assert check_human(state, clocks.mono, HumanRules()) is None
    assert feed.stats()["accepted"] == 1


@pytest.mark.parametrize(
    ("bad", "reason"),
    [
        (b"garbage", "json"),
        (raw(doc(keypoints=[{"p": [0.0, float("nan"), 0.0], "v": [0, 0, 0]}])), "nan"),
        (raw(doc(capsules=[{"a": [0, 0], "b": [0, 0, 0]}], keypoints=[])), "shape"),
        (raw(doc(keypoints=[{"p": [0, 0, 9.0], "v": [0, 0, 0]}])), "workspace"),
    ],
)
def test_bad_datagram_is_counted_and_never_replaces_good_data(feed, sender, clocks, bad, reason):
    good = send_and_poll(feed, sender, raw(doc(t=clocks.wall())))
    clocks.mono += 0.01
    if reason != "json":
        bad = bad.replace(b'"t": 100.0', f'"t": {clocks.wall()}'.encode())
    after = send_and_poll(feed, sender, bad)
    assert after is good
    stats = feed.stats()
    assert stats["rejected_by_reason"] == {reason: 1} and stats["accepted"] == 1
    assert reason in stats["last_error"]


def test_stale_on_arrival_is_rejected_and_the_last_good_one_ages(feed, sender, clocks):
    good = send_and_poll(feed, sender, raw(doc(t=clocks.wall())))
    clocks.mono += 0.5
    after = send_and_poll(feed, sender, raw(doc(t=clocks.wall() - 0.2)))
    assert after is good
    assert feed.stats()["rejected_by_reason"] == {"stale": 1}
    assert check_human(after, clocks.mono, HumanRules(max_age_s=0.1)).startswith("stale")


def test_future_and_out_of_order_stamps_are_rejected(feed, sender, clocks):
    send_and_poll(feed, sender, raw(doc(t=clocks.wall())))
    send_and_poll(feed, sender, raw(doc(t=clocks.wall() + 1.0)))  # clocks disagree by a second
    send_and_poll(feed, sender, raw(doc(t=clocks.wall() - 0.01)))  # older than the accepted one
    send_and_poll(feed, sender, raw(doc(t=clocks.wall())))  # duplicate stamp
    assert feed.stats()["rejected_by_reason"] == {"future": 1, "order": 2}


def test_newest_datagram_of_a_batch_wins_and_older_are_superseded(feed, sender, clocks):
    t = clocks.wall()
    batch = [raw(doc(t=t - 0.03 + 0.01 * i, seq=i + 1, keypoints=[{"p": [0.9, 0.1 * i, 0.3], "v": [0, 0, 0]}]))
             for i in range(3)]  # fmt: skip
    for data in batch:
        sender.sendto(data, ("127.0.0.1", feed.port))
    time.sleep(0.05)
    state = feed.poll()
    if feed.stats()["received"] == 3:  # all arrived before the poll (the usual case on loopback)
        assert state.a_m[1, 1] == pytest.approx(0.2)
        assert feed.stats()["superseded"] == 2
    assert state.a_m[1, 1] == pytest.approx(feed.stats()["received"] * 0.1 - 0.1)


def test_bad_newest_falls_back_to_the_newest_good_in_the_batch(feed, sender, clocks):
    sender.sendto(raw(doc(t=clocks.wall())), ("127.0.0.1", feed.port))
    sender.sendto(b"{oops", ("127.0.0.1", feed.port))
    time.sleep(0.05)
    state = feed.poll()
    deadline = time.monotonic() + 5.0
    while feed.stats()["received"] < 2 and time.monotonic() < deadline:
        state = feed.poll()
    assert state is not None and feed.stats()["rejected_by_reason"] == {"json": 1}


def test_lost_datagrams_are_counted_from_seq_gaps(feed, sender, clocks):
    send_and_poll(feed, sender, raw(doc(t=clocks.wall(), seq=1)))
    clocks.mono += 0.01
    send_and_poll(feed, sender, raw(doc(t=clocks.wall(), seq=5)))
    assert feed.stats()["lost"] == 3


def test_drain_is_bounded_per_poll(clocks, sender):
    feed = UdpHumanFeed(LIMITS, 0.1, port=0, max_drain=4, monotonic=clocks.monotonic, wall=clocks.wall)
    try:
        for _ in range(10):
            sender.sendto(b"x", ("127.0.0.1", feed.port))
        time.sleep(0.05)
        feed.poll()
        assert feed.stats()["received"] == 4
    finally:
        feed.close()


def test_estimated_clock_uses_the_lower_envelope_of_the_offset(clocks, sender):
    feed = UdpHumanFeed(LIMITS, 0.1, port=0, clock="estimated", monotonic=clocks.monotonic, wall=clocks.wall)
    try:
        sender_clock = -7000.0  # unrelated to ours
        first = send_and_poll(feed, sender, raw(doc(t=sender_clock)))  # defines the offset: age 0
        assert first.stamp_s == pytest.approx(clocks.mono)
        clocks.mono += 0.1
        second = send_and_poll(feed, sender, raw(doc(t=sender_clock + 0.08)))  # arrived 20 ms late
        assert second.stamp_s == pytest.approx(clocks.mono - 0.02)
    finally:
        feed.close()


def test_receive_clock_stamps_at_arrival_minus_latency(clocks, sender):
    feed = UdpHumanFeed(LIMITS, 0.1, port=0, clock="receive", latency_s=0.04, monotonic=clocks.monotonic,
                        wall=clocks.wall)  # fmt: skip
    try:
        state = send_and_poll(feed, sender, raw(doc(t=123.0)))
        assert state.stamp_s == pytest.approx(clocks.mono - 0.04)
    finally:
        feed.close()


def test_from_config_and_registry():
    config = parse_config({"human": {"source": "udp", "feed_port": 30400, "max_age_s": 0.2}})
    feed = create_source("udp", config, port=0)
    try:
        assert feed.max_age_s == 0.2 and feed.port != 0 and feed.address[0] == "127.0.0.1"
    finally:
        feed.close()
    with pytest.raises(ValueError, match="known sources: sim, udp"):
        create_source("kinect", CellConfig())


def test_bind_failure_says_where():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        with pytest.raises(OSError, match="cannot bind the human feed to 127.0.0.1"):
            UdpHumanFeed(LIMITS, 0.1, port=taken.getsockname()[1])


def test_real_clock_end_to_end_with_the_default_convention(sender):
    feed = UdpHumanFeed(LIMITS, 0.1, port=0)
    try:
        a = np.array([[1.2, 0.0, 0.1]])
        state = send_and_poll(feed, sender, encode_sample(time.time(), ("torso",), a, a + [0, 0, 0.5], np.array([0.2])))
        assert state is not None and check_human(state, time.monotonic(), HumanRules(max_age_s=5.0)) is None
    finally:
        feed.close()
