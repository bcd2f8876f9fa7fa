"""The JSON format of the human-tracking feed (version 1): parsing, validation, encoding.

One UDP datagram carries one complete observation of the people in the cell, as UTF-8 JSON::

    {
      "v": 1,                       # schema version (required, must be 1)
      "t": 1733980000.125,          # sender timestamp in seconds (required; see "Clock" below)
      "seq": 1234,                  # optional, non-negative integer counting datagrams of this sender
      "frame": "base",              # optional; only the robot base frame ("base") is accepted
      "units": "m",                 # optional; "m" (default) or "mm" (positions, radii and velocities)
      "capsules": [                 # body parts as capsules (segment a-b plus radius r)
        {"name": "torso", "a": [1.2, 0.0, 0.10], "b": [1.2, 0.0, 0.60], "r": 0.20, "v": [-0.5, 0.0, 0.0]}
      ],
      "keypoints": [                # body parts as spheres (a keypoint plus radius r)
        {"name": "right_wrist", "p": [0.9, -0.2, 0.3], "r": 0.08, "v": [0.0, 0.0, 0.0]}
      ]
    }

Rules (a datagram that breaks one is rejected whole, counted under the reason code in brackets):

- valid UTF-8 JSON object [``json``], at most :data:`MAX_DATAGRAM_BYTES` bytes [``size``];
- ``v`` equal to 1 [``version``]; ``t`` a finite number [``timestamp``]; unknown keys anywhere are
  errors, so that a misspelt ``"radius"`` never silently becomes the default radius [``schema``];
- at least one of ``capsules`` / ``keypoints``; both may be empty lists, which says explicitly
  "nobody is in the tracked space" [``schema``]; at most :data:`MAX_PARTS` parts in all [``shape``];
- every point a list of 3 finite numbers [``shape`` / ``nan``], inside the configured tracked-space
  box ``human.workspace_min_m .. workspace_max_m`` (base frame) [``workspace``]: a point outside the
  space the tracker can see is a tracker fault, not a person;
- ``r`` optional (default ``human.default_radius_m``), finite, 0 ≤ r ≤ :data:`MAX_RADIUS_M` [``range``];
- ``v`` (the part's velocity, m/s, base frame) optional, but given for every part or for none
  [``schema``], each component finite and its norm ≤ :data:`MAX_SPEED_M_S` [``range``];
- ``name`` optional (default ``capsule<i>`` / ``keypoint<i>``), a string of at most 32 characters.

Keypoints become zero-length capsules (``a == b``), so the output is one list of capsules:
capsules first, then keypoints, in datagram order.

Clock: ``t`` is the sender's clock in seconds (``time.time()`` on the tracker PC). The receiver
turns it into its own ``time.monotonic()`` scale by one of three conventions (``human.feed_clock``);
see :mod:`cellctl.tracking.udp`. The staleness rule of DESIGN.md §5 is then applied to that stamp.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

SCHEMA_VERSION = 1
MAX_DATAGRAM_BYTES = 16_384
MAX_PARTS = 64
MAX_RADIUS_M = 1.0
MAX_SPEED_M_S = 10.0
MAX_NAME_CHARS = 32
_UNIT_SCALE = {"m": 1.0, "mm": 1e-3}
_NUMBER_TYPES = (int, float)  # exact types: a JSON true/false is not a number
_TOP_KEYS = frozenset({"v", "t", "seq", "frame", "units", "capsules", "keypoints"})
_CAPSULE_KEYS = frozenset({"name", "a", "b", "r", "v"})
_KEYPOINT_KEYS = frozenset({"name", "p", "r", "v"})

# reason codes a datagram can be rejected for (the receiver counts them by code)
REASONS = (
    "size", "json", "schema", "version", "timestamp", "shape", "nan", "range", "workspace",
    "stale", "future", "order",
)  # fmt: skip


class FeedError(ValueError):
    """A datagram broke a rule of the feed format; ``reason`` is one of :data:`REASONS`."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason


@dataclass(frozen=True)
class FeedLimits:
    """What the validator checks against (from ``[human]`` of ``cellctl.toml``)."""

    workspace_min_m: tuple[float, float, float] = (-3.0, -3.0, -0.5)
    workspace_max_m: tuple[float, float, float] = (3.0, 3.0, 2.5)
    default_radius_m: float = 0.1

    @classmethod
    def from_config(cls, human_config: Any) -> FeedLimits:
        return cls(
            workspace_min_m=tuple(float(x) for x in human_config.workspace_min_m),
            workspace_max_m=tuple(float(x) for x in human_config.workspace_max_m),
            default_radius_m=float(human_config.default_radius_m),
        )


@dataclass(frozen=True)
class FeedSample:
    """One validated observation, in metres and m/s, base frame, stamped on the sender's clock."""

    t_sender_s: float
    seq: int | None
    names: tuple[str, ...]
    a_m: np.ndarray  # (K, 3)
    b_m: np.ndarray  # (K, 3)
    radius_m: np.ndarray  # (K,)
    velocity_m_s: np.ndarray | None  # (K, 3) or None when the sender gives no velocities


def parse_datagram(data: bytes, limits: FeedLimits) -> FeedSample:
    """Validate one datagram; raises :class:`FeedError` naming the first broken rule."""
    if len(data) > MAX_DATAGRAM_BYTES:
        raise FeedError("size", f"{len(data)} bytes, more than {MAX_DATAGRAM_BYTES}")
    try:
        doc = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FeedError("json", f"not UTF-8 JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise FeedError("json", f"expected a JSON object, got {type(doc).__name__}")
    _check_keys(doc, _TOP_KEYS, "datagram")
    if doc.get("v") != SCHEMA_VERSION or isinstance(doc.get("v"), bool):
        raise FeedError("version", f"'v' must be {SCHEMA_VERSION}, got {doc.get('v')!r}")
    t_s = _number(doc.get("t"), "t", "timestamp")
    seq = doc.get("seq")
    if seq is not None and (isinstance(seq, bool) or not isinstance(seq, int) or seq < 0):
        raise FeedError("schema", f"'seq' must be a non-negative integer, got {seq!r}")
    if doc.get("frame", "base") != "base":
        raise FeedError("schema", f"'frame' must be 'base' (the robot base frame), got {doc.get('frame')!r}")
    units = doc.get("units", "m")
    if units not in _UNIT_SCALE:
        raise FeedError("schema", f"'units' must be one of {sorted(_UNIT_SCALE)}, got {units!r}")
    scale = _UNIT_SCALE[units]
    capsules = _list(doc, "capsules")
    keypoints = _list(doc, "keypoints")
    if capsules is None and keypoints is None:
        raise FeedError("schema", "needs 'capsules' or 'keypoints' (an empty list means nobody is tracked)")
    parts = [(p, "capsule", i) for i, p in enumerate(capsules or [])]
    parts += [(p, "keypoint", i) for i, p in enumerate(keypoints or [])]
    if len(parts) > MAX_PARTS:
        raise FeedError("shape", f"{len(parts)} body parts, at most {MAX_PARTS}")
    return _build_sample(t_s, seq, parts, scale, limits)


def _build_sample(t_s: float, seq: int | None, parts: list, scale: float, limits: FeedLimits) -> FeedSample:
    k = len(parts)
    a_rows, b_rows, v_rows, radii, names, wheres = [], [], [], [], [], []
    for part, kind, index in parts:
        where = _Where(kind, index)
        if not isinstance(part, dict):
            raise FeedError("schema", f"{where} must be an object, got {type(part).__name__}")
        _check_keys(part, _CAPSULE_KEYS if kind == "capsule" else _KEYPOINT_KEYS, where)
        name = part.get("name")
        names.append(f"{kind}{index}" if name is None else _name(name, where))
        wheres.append(where)
        if kind == "capsule":
            a_rows.append(_vector(part, "a", where))
            b_rows.append(_vector(part, "b", where))
        else:
            a_rows.append(_vector(part, "p", where))
            b_rows.append(a_rows[-1])
        radius = part.get("r")
        radii.append(limits.default_radius_m / scale if radius is None else _number(radius, where, "range", ".r"))
        if "v" in part:
            v_rows.append(_vector(part, "v", where))
    if 0 < len(v_rows) < k:
        raise FeedError("schema", f"'v' given for {len(v_rows)} of {k} body parts: give it for all or none")
    a_m = np.array(a_rows, dtype=float).reshape(k, 3) * scale
    b_m = np.array(b_rows, dtype=float).reshape(k, 3) * scale
    radius_m = np.array(radii, dtype=float) * scale
    velocity = np.array(v_rows, dtype=float).reshape(k, 3) * scale if v_rows else None
    for key, values in (("a/p", a_m), ("b", b_m), ("r", radius_m), ("v", velocity)):
        if values is not None and not np.isfinite(values).all():
            row = int(np.argmin(np.isfinite(values).reshape(k, -1).all(axis=1)))
            raise FeedError("nan", f"{wheres[row]}.{key} is not finite")
    bad_radius = (radius_m < 0.0) | (radius_m > MAX_RADIUS_M)
    if bad_radius.any():
        row = int(np.argmax(bad_radius))
        raise FeedError("range", f"{wheres[row]}.r = {radius_m[row]:.3f} m, outside [0, {MAX_RADIUS_M}] m")
    if velocity is not None:
        speed = np.sqrt(np.einsum("ij,ij->i", velocity, velocity))
        if (speed > MAX_SPEED_M_S).any():
            row = int(np.argmax(speed))
            raise FeedError("range", f"{wheres[row]}.v = {speed[row]:.2f} m/s, faster than {MAX_SPEED_M_S} m/s")
    _check_workspace(a_m, b_m, names, limits)
    return FeedSample(t_s, seq, tuple(names), a_m, b_m, radius_m, velocity)


def _check_keys(obj: dict, allowed: frozenset[str], where: Any) -> None:
    unknown = sorted(set(obj) - allowed)
    if unknown:
        raise FeedError("schema", f"{where}: unknown key {unknown[0]!r} (allowed: {', '.join(sorted(allowed))})")


def _list(doc: dict, key: str) -> list | None:
    value = doc.get(key)
    if value is not None and not isinstance(value, list):
        raise FeedError("schema", f"'{key}' must be a list, got {type(value).__name__}")
    return value


class _Where:
    """Where a value sits in the datagram, formatted only for an error message."""

    __slots__ = ("kind", "index")

    def __init__(self, kind: str, index: int) -> None:
        self.kind, self.index = kind, index

    def __str__(self) -> str:
        return f"{self.kind}s[{self.index}]"


def _name(value: Any, where: _Where) -> str:
    if not isinstance(value, str) or not 0 < len(value) <= MAX_NAME_CHARS:
        raise FeedError("schema", f"{where}.name must be a string of 1..{MAX_NAME_CHARS} characters")
    return value


def _number(value: Any, where: Any, reason: str, suffix: str = "") -> float:
    if type(value) not in _NUMBER_TYPES:
        raise FeedError(reason, f"{where}{suffix} must be a number, got {value!r}"[:200])
    value = float(value)
    if not math.isfinite(value):
        raise FeedError("nan", f"{where}{suffix} is not finite ({value})")
    return value


def _vector(part: dict, key: str, where: _Where) -> list:
    value = part.get(key)
    if type(value) is not list or len(value) != 3 or not all(type(x) in _NUMBER_TYPES for x in value):
        raise FeedError("shape", f"{where}.{key} must be a list of 3 numbers, got {value!r}"[:200])
    return value


def _check_workspace(a_m: np.ndarray, b_m: np.ndarray, names: list[str], limits: FeedLimits) -> None:
    lo, hi = np.asarray(limits.workspace_min_m), np.asarray(limits.workspace_max_m)
    for points in (a_m, b_m):
        outside = np.any((points < lo) | (points > hi), axis=1)
        if outside.any():
            row = int(np.argmax(outside))
            raise FeedError(
                "workspace",
                f"{names[row]} at {np.round(points[row], 3).tolist()} m is outside the tracked space "
                f"{list(lo)}..{list(hi)} m (base frame)",
            )


def encode_sample(
    t_sender_s: float,
    names: tuple[str, ...] | list[str],
    a_m: np.ndarray,
    b_m: np.ndarray,
    radius_m: np.ndarray,
    velocity_m_s: np.ndarray | None = None,
    seq: int | None = None,
) -> bytes:
    """One datagram of capsules in metres (what a tracker, or the simulated operator, sends)."""
    capsules = []
    for k, name in enumerate(names):
        part: dict[str, Any] = {
            "name": name,
            "a": [round(float(x), 5) for x in a_m[k]],
            "b": [round(float(x), 5) for x in b_m[k]],
            "r": round(float(radius_m[k]), 5),
        }
        if velocity_m_s is not None:
            part["v"] = [round(float(x), 4) for x in velocity_m_s[k]]
        capsules.append(part)
    doc: dict[str, Any] = {"v": SCHEMA_VERSION, "t": float(t_sender_s), "frame": "base", "capsules": capsules}
    if seq is not None:
        doc["seq"] = int(seq)
    return json.dumps(doc, separators=(",", ":")).encode("utf-8")
