"""The paper's time manager (Algorithm 1): a recognition window that gathers gesture and voice inputs.

Time is event time: every input carries ``stamp_s`` (``time.monotonic()`` seconds) and the window
closes only when the caller's clock ``now_s`` says so (:meth:`TimeManager.poll`); there is no
hidden wall clock, so tests and virtual time drive it exactly.

Edge semantics (all tested):

- **Empty inputs** (``GestureId.NO_GESTURE``, ``VoiceId.NULL``; id 0 is also the padding value)
  neither open a window nor fill a slot. An empty window therefore never exists: polling with no
  inputs gives nothing, and a closed window is never all zeros.
- **Opening.** When no window is open, the earliest-stamped unassigned input opens one at
  ``open_s`` = its stamp; the window is the half-open interval ``[open_s, open_s + window_s)``.
- **Membership** is by stamp: an input belongs to the open window iff ``stamp_s < end_s``. One
  stamped exactly at ``end_s`` is *outside*: it waits and opens the next window. An input stamped
  before ``open_s`` but after the previous window's end (reordered across channels) still joins.
- **Late inputs** stamped before the end of an already closed window are not lost: they count as
  stamped at that end (so they open or join the next window) and are counted in ``late``.
- **Closing.** The window closes at the first ``poll(now_s)`` with ``now_s >= end_s + grace_s``.
  ``grace_s`` (default 0) lets inputs stamped inside the window but still in flight arrive.
- **Several inputs per channel** are all kept in the closed :class:`Window` (sorted by stamp).

Tensor layout (``2·k`` floats for ``k = slots_per_channel``, default 2, the paper's input size 4)::

    [G_1, …, G_k, V_1, …, V_k]

``G_i`` / ``V_i`` is the i-th *distinct* gesture / voice id of the window in stamp order, as a
float (``GestureId`` 0–3, ``VoiceId`` 0–11); unused slots are 0 (zero padding). A repeated input
means the same as one, so it does not take a second slot; more than ``k`` distinct ids on one
channel set ``overflow`` (such a window is undefined by the grammar anyway).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from cellctl.messages import GestureEvent, GestureId, VoiceId, VoiceInput

Input = GestureEvent | VoiceInput


@dataclass(frozen=True)
class Window:
    """One closed recognition window: its inputs, its tensor and its timing.

    ``index`` counts the time manager's windows from 0; the service uses -1 for the one-input
    windows of the STOP/PAUSE fast path and for an answer fused with its question's inputs.
    """

    index: int
    open_s: float
    end_s: float
    closed_s: float
    gestures: tuple[GestureEvent, ...]
    voices: tuple[VoiceInput, ...]
    tensor: tuple[float, ...]
    overflow: bool = False
    late: int = 0

    @property
    def gesture_ids(self) -> tuple[int, ...]:
        return tuple(int(g.gesture) for g in self.gestures)

    @property
    def voice_ids(self) -> tuple[int, ...]:
        return tuple(int(v.command) for v in self.voices)


def encode_tensor(
    gesture_ids: list[int] | tuple[int, ...], voice_ids: list[int] | tuple[int, ...], slots_per_channel: int = 2
) -> tuple[tuple[float, ...], bool]:
    """The zero-padded tensor of the module docstring and whether a channel overflowed.

    ``gesture_ids`` and ``voice_ids`` are in stamp order; zeros are ignored.
    """
    tensor: list[float] = []
    overflow = False
    for ids in (gesture_ids, voice_ids):
        distinct: list[int] = []
        for i in ids:
            if i != 0 and i not in distinct:
                distinct.append(int(i))
        overflow = overflow or len(distinct) > slots_per_channel
        slots = distinct[:slots_per_channel]
        tensor.extend(float(i) for i in slots + [0] * (slots_per_channel - len(slots)))
    return tuple(tensor), overflow


def is_empty_input(item: Input) -> bool:
    if isinstance(item, GestureEvent):
        return int(item.gesture) == GestureId.NO_GESTURE
    return int(item.command) == VoiceId.NULL


def check_input(item: object) -> Input:
    """``item`` if it is a well-formed input; otherwise a ``ValueError`` that says what is wrong."""
    if isinstance(item, GestureEvent):
        try:
            GestureId(item.gesture)
        except ValueError:
            raise ValueError(f"GestureEvent.gesture {item.gesture!r} is not a GestureId") from None
    elif isinstance(item, VoiceInput):
        try:
            VoiceId(item.command)
        except ValueError:
            raise ValueError(f"VoiceInput.command {item.command!r} is not a VoiceId") from None
    else:
        raise ValueError(f"expected a GestureEvent or a VoiceInput, got {type(item).__name__}")
    stamp = item.stamp_s
    if isinstance(stamp, bool) or not isinstance(stamp, (int, float)) or not math.isfinite(stamp):
        raise ValueError(f"{type(item).__name__}.stamp_s must be a finite number of seconds, got {stamp!r}")
    return item


@dataclass
class _Pending:
    item: Input
    stamp_s: float  # effective stamp: never before the end of the last closed window
    order: int
    late: bool


@dataclass
class _Open:
    open_s: float
    end_s: float
    members: list[_Pending] = field(default_factory=list)


class TimeManager:
    """Gathers inputs into recognition windows (see the module docstring for the exact rules)."""

    def __init__(self, window_s: float = 2.0, slots_per_channel: int = 2, grace_s: float = 0.0) -> None:
        if not (math.isfinite(window_s) and window_s > 0.0):
            raise ValueError(f"window_s must be a positive number of seconds, got {window_s!r}")
        if not (math.isfinite(grace_s) and grace_s >= 0.0):
            raise ValueError(f"grace_s must be >= 0 s, got {grace_s!r}")
        if slots_per_channel < 1:
            raise ValueError(f"slots_per_channel must be >= 1, got {slots_per_channel!r}")
        self.window_s = float(window_s)
        self.grace_s = float(grace_s)
        self.slots_per_channel = int(slots_per_channel)
        self._open: _Open | None = None
        self._waiting: list[_Pending] = []  # stamped at or after the open window's end
        self._boundary_s = -math.inf  # end of the last closed window
        self._order = 0
        self._index = 0
        self.ignored = 0  # empty inputs (id 0)
        self.late = 0

    # ------------------------------------------------------------------ inputs
    def add(self, item: Input) -> bool:
        """Take one input; ``False`` if it was empty and ignored. Raises ``ValueError`` if malformed."""
        check_input(item)
        if is_empty_input(item):
            self.ignored += 1
            return False
        late = item.stamp_s < self._boundary_s
        self.late += int(late)
        pending = _Pending(item, max(float(item.stamp_s), self._boundary_s), self._order, late)
        self._order += 1
        if self._open is None:
            self._open = self._new_window(pending.stamp_s)
        if pending.stamp_s < self._open.end_s:
            self._open.members.append(pending)
        else:
            self._waiting.append(pending)
        return True

    # ------------------------------------------------------------------ clock
    def poll(self, now_s: float) -> list[Window]:
        """Close every window whose decision time ``end_s + grace_s`` is at or before ``now_s``."""
        if not math.isfinite(now_s):
            raise ValueError(f"now_s must be finite, got {now_s!r}")
        closed: list[Window] = []
        while self._open is not None and now_s >= self._open.end_s + self.grace_s:
            closed.append(self._close(now_s))
        return closed

    def flush(self, now_s: float) -> list[Window]:
        """Close the open window and every waiting one at once (shutdown)."""
        closed: list[Window] = []
        while self._open is not None:
            closed.append(self._close(now_s))
        return closed

    @property
    def is_open(self) -> bool:
        return self._open is not None

    @property
    def deadline_s(self) -> float | None:
        """When the open window will close (``end_s + grace_s``), or ``None``."""
        return None if self._open is None else self._open.end_s + self.grace_s

    @property
    def open_since_s(self) -> float | None:
        return None if self._open is None else self._open.open_s

    # ------------------------------------------------------------------ internals
    def _new_window(self, open_s: float) -> _Open:
        return _Open(open_s=open_s, end_s=open_s + self.window_s)

    def _close(self, now_s: float) -> Window:
        assert self._open is not None
        current = self._open
        members = sorted(current.members, key=lambda p: (p.stamp_s, p.order))
        gestures = tuple(p.item for p in members if isinstance(p.item, GestureEvent))
        voices = tuple(p.item for p in members if isinstance(p.item, VoiceInput))
        tensor, overflow = encode_tensor(
            [int(g.gesture) for g in gestures], [int(v.command) for v in voices], self.slots_per_channel
        )
        window = Window(
            index=self._index,
            open_s=current.open_s,
            end_s=current.end_s,
            closed_s=float(now_s),
            gestures=gestures,
            voices=voices,
            tensor=tensor,
            overflow=overflow,
            late=sum(p.late for p in members),
        )
        self._index += 1
        self._boundary_s = current.end_s
        self._open = None
        self._promote_waiting()
        return window

    def _promote_waiting(self) -> None:
        if not self._waiting:
            return
        waiting = sorted(self._waiting, key=lambda p: (p.stamp_s, p.order))
        self._waiting = []
        self._open = self._new_window(waiting[0].stamp_s)
        for pending in waiting:
            (self._open.members if pending.stamp_s < self._open.end_s else self._waiting).append(pending)
