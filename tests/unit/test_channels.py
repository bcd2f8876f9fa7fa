"""The non-blocking bounded channel: order, drop-oldest with a count, size errors, processes."""

from __future__ import annotations

import multiprocessing
import pickle

import pytest

from cellctl.channels import Channel, ChannelError, SharedBlock
from cellctl.messages import LoopCommand


@pytest.fixture
def channel():
    ch = Channel.create("test", slots=4, slot_bytes=256)
    yield ch
    ch.unlink()


def test_messages_arrive_in_order_once(channel):
    for i in range(3):
        assert channel.put(("msg", i))
    assert channel.poll() == [("msg", 0), ("msg", 1), ("msg", 2)]
    assert channel.poll() == []
    stats = channel.stats()
    assert (stats.written, stats.read, stats.dropped, stats.pending) == (3, 3, 0, 0)


def test_a_full_channel_drops_the_oldest_and_counts_it(channel):
    results = [channel.put(i) for i in range(10)]
    assert results == [True] * 4 + [False] * 6  # the 5th put overwrote message 0, ...
    assert channel.dropped == 6
    assert channel.poll() == [6, 7, 8, 9]
    assert channel.stats().dropped == 6
    channel.put(10)
    assert channel.poll() == [10]
    assert channel.dropped == 6


def test_poll_limit_keeps_the_rest_for_later(channel):
    for i in range(4):
        channel.put(i)
    assert channel.poll(max_messages=3) == [0, 1, 2]
    assert channel.poll() == [3]


def test_poll_latest_returns_the_newest_and_skips_the_rest(channel):
    assert channel.poll_latest() is None
    for i in range(3):
        channel.put(i)
    assert channel.poll_latest() == 2
    assert channel.poll_latest() is None
    stats = channel.stats()
    assert stats.superseded == 2 and stats.dropped == 0


def test_a_message_larger_than_a_slot_is_refused_with_the_sizes(channel):
    with pytest.raises(ChannelError, match=r"exceeds the slot size of 256 bytes"):
        channel.put("x" * 1000)
    assert channel.stats().rejected == 1
    assert channel.poll() == []


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="writers must be"):
        Channel.create("x", writers="some")
    with pytest.raises(ValueError, match="slots >= 1"):
        Channel.create("x", slots=0)


def test_a_torn_slot_is_not_delivered(channel):
    """A slot whose sequence word was cleared (a writer mid-copy) is skipped, not decoded."""
    channel.put("a")
    channel.put("b")
    channel._words[channel._seq_base + 0] = -1  # simulate the writer overwriting slot 0 right now
    assert channel.poll() == ["b"]


def test_attaching_copy_sees_the_same_memory_and_does_not_unlink(channel):
    copy = pickle.loads(pickle.dumps(channel))
    copy.put(LoopCommand("stop", 1.0, source="copy"))
    (cmd,) = channel.poll()
    assert cmd.kind == "stop" and cmd.source == "copy"
    copy.unlink()  # not the owner: a no-op
    assert channel._block.path.exists()


def test_unlink_removes_the_name():
    block = SharedBlock.create(64)
    assert block.path.exists()
    block.unlink()
    assert not block.path.exists()
    with pytest.raises(ChannelError, match="does not exist"):
        SharedBlock.attach(str(block.path), 64)


def _producer(channel: Channel, count: int, tag: str) -> None:
    for i in range(count):
        channel.put((tag, i))


def test_messages_cross_a_spawned_process():
    ch = Channel.create("xproc", slots=512, slot_bytes=128, writers="many")
    try:
        ctx = multiprocessing.get_context("spawn")
        procs = [ctx.Process(target=_producer, args=(ch, 200, tag)) for tag in ("a", "b")]
        for p in procs:
            p.start()
        for p in procs:
            p.join(60)
            assert p.exitcode == 0
        got = ch.poll()
        assert len(got) == 400 and ch.dropped == 0
        for tag in ("a", "b"):
            assert [i for t, i in got if t == tag] == list(range(200))  # each writer's order is kept
    finally:
        ch.unlink()


def test_a_slow_reader_in_another_process_loses_only_the_oldest():
    ch = Channel.create("xproc-full", slots=16, slot_bytes=64)
    try:
        p = multiprocessing.get_context("spawn").Process(target=_producer, args=(ch, 100, "w"))
        p.start()
        p.join(60)
        assert p.exitcode == 0
        got = ch.poll()
        assert [i for _, i in got] == list(range(84, 100))
        assert ch.dropped == 84
    finally:
        ch.unlink()
