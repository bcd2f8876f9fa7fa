"""The fusion training set, generated from the command grammar (reference/fusion.md §3.1).

The input space is finite: a window's tensor holds the distinct ids per channel in stamp order
(see :mod:`cellctl.fusion.time_manager`), so with two slots there are 10 gesture × 122 voice =
1,220 *combinations*. Each is labelled by the grammar: its table row's command when defined,
EMPTY_COMMAND (0, "no command") when not. The defined rows always go into training; a seeded
fraction of the undefined combinations is held out to measure how the network alone treats
combinations it never saw.

Samples are not written down as tensors: each is a timed *sequence* of GestureEvents and
VoiceInputs (order and timing variations, repeated inputs, a dropped input, empty ids, inputs
just inside or beyond the window end, reordered arrival) that goes through the real
:class:`~cellctl.fusion.time_manager.TimeManager`, so training and live use share one encoder.
Every closed window becomes a sample, labelled by the grammar applied to that window.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from cellctl.fusion import grammar
from cellctl.fusion.time_manager import TimeManager, encode_tensor
from cellctl.messages import FusedId, GestureEvent, GestureId, VoiceId, VoiceInput

Combination = tuple[int, ...]  # a canonical tensor as ints: (G_1, …, G_k, V_1, …, V_k)
AREAS = ("left", "right", "front", "back", "box", "center")
DURATIONS = ("30 seconds", "10 s", "a minute", "PT45S", "twenty seconds", "two minutes")


def label_of(combo: Combination, slots_per_channel: int = 2) -> FusedId:
    """The grammar's command for a combination; EMPTY_COMMAND where the grammar is silent."""
    k = slots_per_channel
    command = grammar.interpret(combo[:k], combo[k:])
    return FusedId.EMPTY_COMMAND if command is None else command


def is_defined_combo(combo: Combination, slots_per_channel: int = 2) -> bool:
    k = slots_per_channel
    return grammar.interpret(combo[:k], combo[k:]) is not None


def _channel_slots(ids: range, k: int) -> list[tuple[int, ...]]:
    out: list[tuple[int, ...]] = []
    for n in range(k + 1):
        for perm in itertools.permutations(ids, n):
            out.append(perm + (0,) * (k - n))
    return out


def all_combinations(slots_per_channel: int = 2) -> list[Combination]:
    """Every canonical tensor the time manager can produce (as ints), the all-zero one included."""
    k = slots_per_channel
    gestures = _channel_slots(range(1, len(GestureId)), k)
    voices = _channel_slots(range(1, len(VoiceId)), k)
    return [g + v for g in gestures for v in voices]


def defined_combinations(slots_per_channel: int = 2) -> list[Combination]:
    """The tensor of each of the 15 table rows, in table order."""
    k = slots_per_channel
    out = []
    for g, v in grammar.GRAMMAR:
        tensor, _ = encode_tensor([int(g)], [int(v)], k)
        out.append(tuple(int(x) for x in tensor))
    return out


@dataclass(frozen=True)
class Split:
    train: tuple[Combination, ...]  # all defined rows + the undefined ones not held out
    held_out: tuple[Combination, ...]  # undefined combinations never trained on


def split_combinations(seed: int, holdout_fraction: float, slots_per_channel: int = 2) -> Split:
    if not 0.0 <= holdout_fraction < 1.0:
        raise ValueError(f"holdout_fraction must be in [0, 1), got {holdout_fraction}")
    combos = all_combinations(slots_per_channel)
    undefined = [c for c in combos if not is_defined_combo(c, slots_per_channel)]
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(undefined))
    n_out = int(round(holdout_fraction * len(undefined)))
    held = sorted(undefined[i] for i in order[:n_out])
    held_set = set(held)
    train = [c for c in combos if c not in held_set]
    return Split(tuple(train), tuple(held))


# ---------------------------------------------------------------------------------- sequences
@dataclass(frozen=True)
class SequenceStyle:
    """How varied the generated sequences are (probabilities per sample or per input)."""

    p_repeat: float = 0.3  # each input repeated (geometric, at most 3 copies)
    p_empty_input: float = 0.15  # an extra NO_GESTURE / NULL input somewhere
    p_edge: float = 0.15  # one input placed just before the window end
    p_outside: float = 0.15  # an extra input at or beyond the window end (next window)
    p_reorder: float = 0.2  # arrival order differs from stamp order
    p_drop: float = 0.15  # one input of a defined row goes missing


def _make_input(kind: str, ident: int, stamp_s: float, rng: np.random.Generator) -> GestureEvent | VoiceInput:
    if kind == "g":
        gesture = GestureId(ident)
        area = str(rng.choice(AREAS)) if gesture == GestureId.POINT_AT and rng.random() < 0.9 else None
        return GestureEvent(gesture=gesture, confidence=float(rng.uniform(0.8, 1.0)), stamp_s=stamp_s, area=area)
    voice = VoiceId(ident)
    area = None
    if voice == VoiceId.PUT_OBJECT_IN_GIVEN_AREA:
        area = str(rng.choice(AREAS))
    elif voice == VoiceId.WAIT_TIME:
        area = str(rng.choice(DURATIONS))
    return VoiceInput(command=voice, stamp_s=stamp_s, area=area, text="", source="synthetic")


def sequence_for(
    combo: Combination,
    rng: np.random.Generator,
    window_s: float = 2.0,
    slots_per_channel: int = 2,
    style: SequenceStyle = SequenceStyle(),  # noqa: B008 - frozen, never mutated
) -> tuple[list[GestureEvent | VoiceInput], float]:
    """One timed, arrival-ordered input sequence aiming at ``combo``, and the time to poll at.

    Stamps are in ``[t0, t0 + window_s)`` with distinct ids first appearing in the combo's order;
    extra inputs (empty, outside the window) and a dropped input make the realised window differ,
    which is why labels come from the window the time manager actually closes.
    """
    k = slots_per_channel
    ids = [("g", i) for i in combo[:k] if i] + [("v", i) for i in combo[k:] if i]
    if ids and is_defined_combo(combo, k) and len(ids) > 1 and rng.random() < style.p_drop:
        ids.pop(int(rng.integers(len(ids))))
    t0 = float(rng.uniform(0.0, 1000.0))
    span = window_s * 0.999
    # first appearances: sorted stamps, the combo's order within each channel, channels interleaved
    firsts = sorted(rng.uniform(0.0, span, size=len(ids)))
    if firsts:
        firsts[0] = 0.0
    kinds = [ids[i][0] for i in rng.permutation(len(ids))]  # which channel comes when
    per_channel = {c: [ident for kind, ident in ids if kind == c] for c in ("g", "v")}
    placed: list[tuple[float, str, int]] = []
    for first_s, kind in zip(firsts, kinds, strict=True):
        placed.append((t0 + float(first_s), kind, per_channel[kind].pop(0)))
    events = list(placed)
    for stamp, kind, ident in placed:
        while rng.random() < style.p_repeat and sum(1 for e in events if e[1:] == (kind, ident)) < 3:
            events.append((float(rng.uniform(stamp, t0 + span)), kind, ident))
    if rng.random() < style.p_empty_input:
        events.append((t0 + float(rng.uniform(0.0, span)), str(rng.choice(["g", "v"])), 0))
    if placed and rng.random() < style.p_edge:
        stamp, kind, ident = placed[int(rng.integers(len(placed)))]
        events.append((t0 + window_s - float(rng.uniform(1e-6, 1e-3)), kind, ident))
    if rng.random() < style.p_outside:
        kind = str(rng.choice(["g", "v"]))
        ident = int(rng.integers(1, len(GestureId) if kind == "g" else len(VoiceId)))
        events.append((t0 + window_s + float(rng.choice([0.0, rng.uniform(0.0, window_s)])), kind, ident))
    if not events:
        return [], t0 + 2 * window_s
    events.sort(key=lambda e: e[0])
    inputs = [_make_input(kind, ident, stamp, rng) for stamp, kind, ident in events]
    if rng.random() < style.p_reorder and len(inputs) > 1:
        i = int(rng.integers(len(inputs) - 1))
        inputs[i], inputs[i + 1] = inputs[i + 1], inputs[i]
    return inputs, t0 + 3 * window_s


@dataclass(frozen=True)
class Samples:
    x: np.ndarray  # (n, 2k) float32 tensors
    y: np.ndarray  # (n,) int64 FusedId labels
    defined: np.ndarray  # (n,) bool: the grammar defines the window


def generate(
    n: int,
    seed: int,
    combos: tuple[Combination, ...] | list[Combination],
    exclude: set[Combination] | frozenset[Combination] = frozenset(),
    window_s: float = 2.0,
    slots_per_channel: int = 2,
    p_defined: float = 0.6,
    style: SequenceStyle = SequenceStyle(),  # noqa: B008 - frozen, never mutated
) -> Samples:
    """At least ``n`` windows from generated sequences; windows whose tensor is in ``exclude`` are dropped.

    A fraction ``p_defined`` of the sequences aims at a (non-empty) table row, the rest at a
    combination drawn uniformly from ``combos``.
    """
    rng = np.random.default_rng(seed)
    k = slots_per_channel
    rows = [c for c in defined_combinations(k) if any(c)]
    pool = list(combos)
    xs: list[tuple[float, ...]] = []
    ys: list[int] = []
    defined: list[bool] = []
    while len(xs) < n:
        combo = rows[int(rng.integers(len(rows)))] if rng.random() < p_defined else pool[int(rng.integers(len(pool)))]
        inputs, poll_s = sequence_for(combo, rng, window_s, k, style)
        tm = TimeManager(window_s=window_s, slots_per_channel=k)
        for item in inputs:
            tm.add(item)
        for window in tm.poll(poll_s) + tm.flush(poll_s):
            key = tuple(int(v) for v in window.tensor)
            if key in exclude:
                continue
            command = grammar.interpret(window.gesture_ids, window.voice_ids)
            xs.append(window.tensor)
            ys.append(int(FusedId.EMPTY_COMMAND if command is None else command))
            defined.append(command is not None)
    return Samples(
        x=np.asarray(xs[:n], dtype=np.float32),
        y=np.asarray(ys[:n], dtype=np.int64),
        defined=np.asarray(defined[:n], dtype=bool),
    )


def combination_samples(combos: list[Combination] | tuple[Combination, ...], slots_per_channel: int = 2) -> Samples:
    """One sample per combination (for exhaustive checks)."""
    x = np.asarray(combos, dtype=np.float32).reshape(len(combos), 2 * slots_per_channel)
    y = np.asarray([int(label_of(c, slots_per_channel)) for c in combos], dtype=np.int64)
    d = np.asarray([is_defined_combo(c, slots_per_channel) for c in combos], dtype=bool)
    return Samples(x, y, d)
