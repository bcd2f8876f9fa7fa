"""The telemetry ring: rows written by one process, read (with summaries) by another."""

from __future__ import annotations

import math
import multiprocessing

import numpy as np
import pytest

from cellctl.telemetry import TelemetryReader, TelemetryWriter, create_telemetry, timing_figures


def _write_rows(writer: TelemetryWriter, start: int, count: int) -> None:
    ix = writer.layout.index
    for k in range(start, start + count):
        writer.row[ix["tick"]] = k
        writer.row[ix["alpha"]] = (k % 10) / 10
        writer.row[ix["period_s"]] = 0.002 + (0.001 if k % 100 == 0 else 0.0)
        writer.row[ix["compute_s"]] = 0.0001 if k % 50 else 0.003  # every 50th tick overruns
        writer.row[ix["dt_s"]] = 0.002
        writer.row[ix["state"]] = 1
        writer.row[ix["limited_by"]] = writer.code("ssm" if k % 2 else "none")
        writer.row[writer.layout.slices["q"]] = k
        writer.push()


def _reader_child(handle, queue) -> None:
    reader = TelemetryReader(handle)
    rows = reader.read_new()
    queue.put((len(rows), rows.lost, rows.ticks[0], rows.ticks[-1], reader.summary(window_ticks=500),
               reader.string(rows.col("limited_by")[1])))


def test_another_process_reads_the_ring_and_its_summary():
    handle = create_telemetry(slots=1024, kmax=4)
    try:
        writer = TelemetryWriter(handle)
        _write_rows(writer, 0, 3000)
        ctx = multiprocessing.get_context("spawn")
        queue = ctx.Queue()
        child = ctx.Process(target=_reader_child, args=(handle, queue))
        child.start()
        n, lost, first, last, summary, code_name = queue.get(timeout=60)
        child.join(30)
        assert child.exitcode == 0
        assert (n, first, last) == (1024, 3000 - 1024, 2999)  # the ring keeps its last 1024 rows
        assert lost == 3000 - 1024  # older rows were overwritten before this reader came
        assert code_name in ("ssm", "none")
        timing = summary["timing"]
        assert timing["samples"] == 500
        assert timing["overruns"] == 10  # 500 rows, one in 50 over the 2 ms period
        assert timing["period_p50_us"] == pytest.approx(2000.0)
        assert timing["period_max_us"] == pytest.approx(3000.0)
        assert summary["latest"]["state"] == "moving" and summary["latest"]["tick"] == 2999
    finally:
        handle.block.unlink()


def test_a_reader_cursor_sees_every_row_once_and_counts_what_it_missed():
    handle = create_telemetry(slots=64, kmax=2)
    try:
        writer, reader = TelemetryWriter(handle), TelemetryReader(handle)
        _write_rows(writer, 0, 40)
        first = reader.read_new()
        _write_rows(writer, 40, 10)
        second = reader.read_new()
        assert list(first.ticks) == list(range(40)) and list(second.ticks) == list(range(40, 50))
        assert first.lost == second.lost == 0
        _write_rows(writer, 50, 200)
        third = reader.read_new()
        assert third.lost == 200 - 64 and third.ticks[-1] == 249
        np.testing.assert_array_equal(third.col("q")[:, 0], third.ticks)
    finally:
        handle.block.unlink()


def test_a_row_being_overwritten_is_not_returned():
    handle = create_telemetry(slots=16, kmax=1)
    try:
        writer, reader = TelemetryWriter(handle), TelemetryReader(handle)
        _write_rows(writer, 0, 10)
        reader._seq_start[5] = 21  # the writer has started slot 5 for tick 21 and not finished
        rows = reader.read_new()
        assert 5 not in rows.ticks and rows.lost == 1 and len(rows) == 9
    finally:
        handle.block.unlink()


def test_the_shutdown_word_and_string_table_cross_over():
    handle = create_telemetry(slots=16, kmax=1)
    try:
        writer, reader = TelemetryWriter(handle), TelemetryReader(handle)
        assert not writer.shutdown_requested
        reader.request_shutdown()
        assert writer.shutdown_requested
        code = writer.code("protective_stop")
        assert writer.code("protective_stop") == code and reader.string(code) == "protective_stop"
        assert reader.string(math.nan) == "" and reader.string(999) == ""
        assert reader.latest() is None
    finally:
        handle.block.unlink()


def test_timing_figures_of_an_empty_window_are_empty():
    figures = timing_figures(np.array([]), np.array([]), 0.002)
    assert figures == {"samples": 0}
