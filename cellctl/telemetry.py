"""The loop's telemetry: a bounded ring of per-tick rows in shared memory.

The control loop is the only writer (:class:`TelemetryWriter`, one ``push`` per tick: a copy of a
preallocated float64 row, no allocation, no I/O). Any number of readers in other processes
(:class:`TelemetryReader`) copy rows out, keep their own cursor and compute summary figures for
``/v1/status``; the trace writer drains it too. The block also carries a small control header
(shutdown request, loop status, real-time flags) and a string table for the codes in the rows
(state names, what limited α, robot and human part names).

Torn rows are detected with two sequence words per slot: the writer sets ``seq_start`` before and
``seq_done`` after the row; a reader reads ``seq_done``, then the row, then ``seq_start`` and keeps
the row only when both equal its tick number (x86-64 store/load ordering; see channels.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from cellctl.channels import SharedBlock

# Scalar columns, in row order. Units in the names; codes are string-table indices.
SCALAR_COLUMNS: tuple[str, ...] = (
    "tick",  # tick counter since the loop started
    "t_wall",  # time.monotonic() right after the command was sent (s)
    "t_read",  # time.monotonic() when the robot state arrived (s)
    "t_robot",  # controller timestamp (s)
    "t_loop",  # the loop's clock used for human staleness (robot time in virtual time, else monotonic)
    "period_s",  # wall time between this state's arrival and the previous one
    "compute_s",  # wall time from the state's arrival to the command sent
    "dt_s",  # robot time this tick advances the path by (period × (1 + skipped))
    "state",  # LoopState value
    "alpha",  # applied path-speed scaling
    "alpha_safety",  # what the safety scaler returned (before pause/recheck gating)
    "limited_by",  # code: what limited alpha
    "feasible",
    "accel_overridden",
    "ssm_protective_stop",
    "min_separation_m",
    "v_approach_m_s",
    "v_lim_m_s",
    "robot_part",  # code
    "human_part",  # code
    "s",
    "s_end",
    "trajectory_id",
    "accel_cmd_rad_s2",
    "correction_norm_rad_s",
    "human_valid",
    "human_stamp_s",
    "human_age_s",
    "human_count",
    "human_reason",  # code: why the human data were rejected ("" when valid)
    "can_move",
    "robot_protective_stop",
    "robot_emergency_stop",
    "robot_mode",
    "safety_status",
    "program_running",
    "speed_scaling",
    "skipped_packages",
    "gate_active",  # 1 while a resume/recheck waits for a fresh human sample
    "overruns",  # cumulative: ticks whose compute time exceeded the robot period
    "missed_cycles",  # cumulative: robot cycles skipped (state packages dropped)
    "mailbox_dropped",  # cumulative: commands lost because the mailbox was full
    "commands",  # cumulative: commands handled
    "commands_rejected",  # cumulative
    "human_updates",  # cumulative: human states received
    "warnings",  # cumulative: predictor warnings received
    "last_warning_trajectory_id",
    "last_warning_seconds_lost",
    "last_warning_min_alpha",
    "last_warning_slowdown_in_s",
    "transitions",  # cumulative: state changes
)
VECTOR_COLUMNS: tuple[tuple[str, int], ...] = (
    ("q", 6),  # measured joint positions (rad)
    ("qd", 6),  # measured joint velocities (rad/s)
    ("qd_cmd", 6),  # commanded joint velocities (rad/s)
    ("tcp_pose", 6),  # robot-reported TCP (x, y, z, rx, ry, rz), NaN if not reported
)
# Human capsule columns (kmax each): ends a and b (base frame, m), radii (m) and measured velocities
# (m/s, NaN when the tracker gives none); NaN-padded beyond the parts present.
HUMAN_COLUMNS: tuple[tuple[str, int], ...] = (("human_a", 3), ("human_b", 3), ("human_r", 1), ("human_v", 3))

_H_HEAD, _H_SLOTS, _H_NCOLS, _H_KMAX, _H_CONTROL, _H_PID, _H_STATUS, _H_RTFLAGS, _H_NSTRINGS = range(9)
_H_PRIORITY, _H_CPU, _H_EXIT = 9, 10, 11
_HEADER_WORDS = 32
_STRING_SLOTS = 256
_STRING_BYTES = 64

# Loop status in the header.
STATUS_STARTING, STATUS_READY, STATUS_EXITED, STATUS_FAILED = 0, 1, 2, 3
STATUS_NAMES = {STATUS_STARTING: "starting", STATUS_READY: "ready", STATUS_EXITED: "exited", STATUS_FAILED: "failed"}
# Real-time flags in the header.
RT_FIFO, RT_AFFINITY, RT_GC_FROZEN = 1, 2, 4


class Layout:
    """Column positions of a telemetry row: ``layout.col["alpha"]`` is an index, vectors a slice."""

    def __init__(self, kmax: int) -> None:
        self.kmax = kmax
        self.index: dict[str, int] = {}
        self.slices: dict[str, slice] = {}
        pos = 0
        for name in SCALAR_COLUMNS:
            self.index[name] = pos
            pos += 1
        for name, width in VECTOR_COLUMNS:
            self.slices[name] = slice(pos, pos + width)
            pos += width
        for name, width in HUMAN_COLUMNS:
            self.slices[name] = slice(pos, pos + width * kmax)
            pos += width * kmax
        self.ncols = pos

    def human_shape(self, name: str) -> tuple[int, ...]:
        return (self.kmax,) if name == "human_r" else (self.kmax, 3)


@dataclass(frozen=True)
class TelemetryHandle:
    """What a process needs to open the ring (picklable)."""

    block: SharedBlock
    slots: int
    kmax: int


def _views(handle: TelemetryHandle) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, Layout]:
    layout = Layout(handle.kmax)
    buf = handle.block.mmap
    n = handle.slots
    off = 0
    header = np.frombuffer(buf, dtype=np.int64, count=_HEADER_WORDS, offset=off)
    off += 8 * _HEADER_WORDS
    seq_start = np.frombuffer(buf, dtype=np.int64, count=n, offset=off)
    off += 8 * n
    seq_done = np.frombuffer(buf, dtype=np.int64, count=n, offset=off)
    off += 8 * n
    rows = np.frombuffer(buf, dtype=np.float64, count=n * layout.ncols, offset=off).reshape(n, layout.ncols)
    off += 8 * n * layout.ncols
    strings = np.frombuffer(buf, dtype=np.uint8, count=_STRING_SLOTS * _STRING_BYTES, offset=off)
    return header, seq_start, seq_done, rows, strings.reshape(_STRING_SLOTS, _STRING_BYTES), layout


def create_telemetry(slots: int = 4096, kmax: int = 16) -> TelemetryHandle:
    """Allocate a telemetry ring of ``slots`` rows with room for ``kmax`` human capsules."""
    if slots < 16:
        raise ValueError(f"telemetry needs at least 16 slots, got {slots}")
    if kmax < 1:
        raise ValueError(f"telemetry needs room for at least one human capsule, got kmax={kmax}")
    ncols = Layout(kmax).ncols
    size = 8 * (_HEADER_WORDS + 2 * slots + slots * ncols) + _STRING_SLOTS * _STRING_BYTES
    handle = TelemetryHandle(SharedBlock.create(size, prefix="cellctl-telemetry"), slots, kmax)
    header, seq_start, seq_done, _rows, _strings, layout = _views(handle)
    header[_H_SLOTS], header[_H_NCOLS], header[_H_KMAX] = slots, layout.ncols, kmax
    header[_H_NSTRINGS] = 1  # code 0 is ""
    seq_start[:] = -1
    seq_done[:] = -1
    return handle


class _Control:
    """Header access shared by writer and readers."""

    def __init__(self, handle: TelemetryHandle) -> None:
        self.handle = handle
        (self._header, self._seq_start, self._seq_done, self._rows, self._strings, self.layout) = _views(handle)

    # control word: other processes ask the loop to shut down
    def request_shutdown(self) -> None:
        self._header[_H_CONTROL] = 1

    @property
    def shutdown_requested(self) -> bool:
        return bool(self._header[_H_CONTROL])

    @property
    def status(self) -> int:
        return int(self._header[_H_STATUS])

    @property
    def head(self) -> int:
        """Number of rows ever written."""
        return int(self._header[_H_HEAD])

    def realtime(self) -> dict[str, Any]:
        flags = int(self._header[_H_RTFLAGS])
        return {
            "sched_fifo": bool(flags & RT_FIFO),
            "priority": int(self._header[_H_PRIORITY]),
            "pinned_cpu": int(self._header[_H_CPU]) if flags & RT_AFFINITY else None,
            "gc_frozen": bool(flags & RT_GC_FROZEN),
        }

    def string(self, code: float) -> str:
        if not math.isfinite(code):
            return ""
        code = int(code)
        if code <= 0 or code >= min(int(self._header[_H_NSTRINGS]), _STRING_SLOTS):
            return ""
        raw = bytes(self._strings[code])
        return raw.split(b"\0", 1)[0].decode("utf-8", "replace")


class TelemetryWriter(_Control):
    """The loop's side: fill :attr:`row` (a float64 buffer) then :meth:`push` it."""

    def __init__(self, handle: TelemetryHandle) -> None:
        super().__init__(handle)
        self.row = np.full(self.layout.ncols, np.nan)
        self._codes: dict[str, int] = {"": 0}
        for code in range(1, int(self._header[_H_NSTRINGS])):
            self._codes[self.string(code)] = code

    def code(self, text: str) -> int:
        """The string-table code of ``text`` (registered on first use; 0 when the table is full)."""
        code = self._codes.get(text)
        if code is not None:
            return code
        count = int(self._header[_H_NSTRINGS])
        if count >= _STRING_SLOTS:
            return 0
        raw = text.encode("utf-8")[: _STRING_BYTES - 1]
        self._strings[count, :] = 0
        self._strings[count, : len(raw)] = np.frombuffer(raw, dtype=np.uint8)
        self._header[_H_NSTRINGS] = count + 1
        self._codes[text] = count
        return count

    def push(self) -> int:
        """Publish :attr:`row` as the next tick; returns its index."""
        header = self._header
        k = int(header[_H_HEAD])
        slot = k % self.handle.slots
        self._seq_start[slot] = k
        self._rows[slot] = self.row
        self._seq_done[slot] = k
        header[_H_HEAD] = k + 1
        return k

    def set_status(self, status: int, pid: int | None = None, exit_code: int | None = None) -> None:
        if pid is not None:
            self._header[_H_PID] = pid
        if exit_code is not None:
            self._header[_H_EXIT] = exit_code
        self._header[_H_STATUS] = status

    def set_realtime(self, fifo_priority: int | None, cpu: int | None, gc_frozen: bool) -> None:
        flags = (RT_FIFO if fifo_priority else 0) | (RT_AFFINITY if cpu is not None else 0)
        flags |= RT_GC_FROZEN if gc_frozen else 0
        self._header[_H_PRIORITY] = fifo_priority or 0
        self._header[_H_CPU] = -1 if cpu is None else cpu
        self._header[_H_RTFLAGS] = flags


@dataclass(frozen=True)
class TelemetryRows:
    """A batch of consecutive-or-gapped rows: ``data`` (n, ncols), ``ticks`` (n,)."""

    data: np.ndarray
    ticks: np.ndarray
    layout: Layout
    lost: int  # rows that were overwritten before this reader copied them

    def __len__(self) -> int:
        return len(self.ticks)

    def col(self, name: str) -> np.ndarray:
        """One column: scalars (n,), vectors (n, w), human columns (n, kmax[, 3])."""
        if name in self.layout.index:
            return self.data[:, self.layout.index[name]]
        block = self.data[:, self.layout.slices[name]]
        return block.reshape((len(block), *self.layout.human_shape(name))) if name.startswith("human_") else block


class TelemetryReader(_Control):
    """Another process's side: copy rows out, compute summary figures."""

    def __init__(self, handle: TelemetryHandle) -> None:
        super().__init__(handle)
        self.cursor = 0

    def _copy(self, start: int, stop: int) -> TelemetryRows:
        n = self.handle.slots
        ticks = np.arange(start, stop, dtype=np.int64)
        slots = ticks % n
        done = self._seq_done[slots].copy()
        data = self._rows[slots].copy()
        started = self._seq_start[slots].copy()
        ok = (done == ticks) & (started == ticks)
        return TelemetryRows(data[ok], ticks[ok], self.layout, int((~ok).sum()))

    def read_new(self, max_rows: int | None = None) -> TelemetryRows:
        """Rows written since the last call (this reader's cursor), oldest first."""
        head = self.head
        start = max(self.cursor, head - self.handle.slots)
        lost = start - self.cursor
        stop = head if max_rows is None else min(head, start + max_rows)
        rows = self._copy(start, stop)
        self.cursor = stop
        return TelemetryRows(rows.data, rows.ticks, rows.layout, rows.lost + lost)

    def last(self, count: int) -> TelemetryRows:
        """The newest ``count`` rows still in the ring (does not move the cursor)."""
        head = self.head
        start = max(0, head - min(count, self.handle.slots - 1))
        return self._copy(start, head)

    def latest(self) -> dict[str, Any] | None:
        """The newest row as a dict of named values (codes decoded), or None before the first tick."""
        rows = self.last(2)
        if len(rows) == 0:
            return None
        return self.decode_row(rows.data[-1])

    def decode_row(self, row: np.ndarray) -> dict[str, Any]:
        from cellctl.control.state_machine import LoopState  # light, no cycle at import time

        out: dict[str, Any] = {name: _json_float(row[i]) for name, i in self.layout.index.items()}
        for name in ("limited_by", "robot_part", "human_part", "human_reason"):
            out[name] = self.string(row[self.layout.index[name]])
        state = row[self.layout.index["state"]]
        out["state"] = LoopState(int(state)).name.lower() if math.isfinite(state) else "unknown"
        for name, _w in VECTOR_COLUMNS:
            out[name] = [_json_float(v) for v in row[self.layout.slices[name]]]
        return out

    def summary(self, window_ticks: int = 2500) -> dict[str, Any]:
        """Figures for /v1/status: latest values plus period/compute statistics over a window."""
        rows = self.last(window_ticks)
        latest = self.decode_row(rows.data[-1]) if len(rows) else None
        return {
            "loop_status": STATUS_NAMES.get(self.status, "unknown"),
            "ticks": self.head,
            "realtime": self.realtime(),
            "timing": timing_figures(rows.col("period_s"), rows.col("compute_s"), rows.col("dt_s"))
            if len(rows)
            else {},
            "latest": latest,
        }


def timing_figures(period_s: np.ndarray, compute_s: np.ndarray, nominal_s: np.ndarray | float) -> dict[str, Any]:
    """Period percentiles and compute-time figures (µs), overruns = compute > nominal period."""
    period = period_s[np.isfinite(period_s)]
    compute = compute_s[np.isfinite(compute_s)]
    nominal = float(np.nanmedian(nominal_s)) if np.size(nominal_s) else float("nan")
    fig: dict[str, Any] = {"samples": int(len(period_s))}
    if len(period):
        p50, p99, p999 = np.percentile(period, [50, 99, 99.9])
        fig.update(
            period_p50_us=float(p50 * 1e6),
            period_p99_us=float(p99 * 1e6),
            period_p999_us=float(p999 * 1e6),
            period_max_us=float(period.max() * 1e6),
        )
    if len(compute):
        c50, c99 = np.percentile(compute, [50, 99])
        fig.update(
            compute_p50_us=float(c50 * 1e6),
            compute_p99_us=float(c99 * 1e6),
            compute_max_us=float(compute.max() * 1e6),
        )
        if math.isfinite(nominal):
            fig["overruns"] = int((compute > nominal).sum())
    return fig


def _json_float(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None
