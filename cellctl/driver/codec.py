"""RTDE wire codec (``reference/rtde.md`` §2–§7): pure functions, no sockets, both directions.

Every package is ``uint16 size`` (whole package, header included) + ``uint8 type`` + payload,
big-endian, no padding. Encoders return whole packages (header included); decoders take the
*payload* of one package (what :class:`FrameReader` yields) and check its exact length.
Anything malformed raises :class:`RtdeProtocolError` and nothing else.

Protocol v1 differs (§3.3) in SETUP_OUTPUTS (no frequency, no recipe id in the reply), in
controller → client DATA_PACKAGE (no recipe id) and in controller → client TEXT_MESSAGE
(``level`` + message). Functions that care take ``protocol`` (1 or 2, default 2).
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from operator import itemgetter
from typing import Any

from cellctl.driver.fields import ERROR_TOKENS, INPUT_FIELDS, OUTPUT_FIELDS, TYPE_STRUCT

HEADER = struct.Struct(">HB")
HEADER_SIZE = 3
MAX_PACKAGE_SIZE = 0xFFFF  # the size field is a uint16
MAX_NAME_LIST_BYTES = 2048  # GUIDE: a setup request's comma-separated name list
PROTOCOL_VERSIONS = (1, 2)


class RtdeProtocolError(ValueError):
    """A package violates the RTDE protocol. ``fatal``: the byte stream lost its framing (close it)."""

    def __init__(self, message: str, *, fatal: bool = False) -> None:
        super().__init__(message)
        self.fatal = fatal


class PackageType(IntEnum):
    REQUEST_PROTOCOL_VERSION = 86  # 'V'
    GET_URCONTROL_VERSION = 118  # 'v'
    TEXT_MESSAGE = 77  # 'M'
    DATA_PACKAGE = 85  # 'U'
    CONTROL_PACKAGE_SETUP_OUTPUTS = 79  # 'O'
    CONTROL_PACKAGE_SETUP_INPUTS = 73  # 'I'
    CONTROL_PACKAGE_START = 83  # 'S'
    CONTROL_PACKAGE_PAUSE = 80  # 'P'


_TYPE_BYTES = frozenset(int(t) for t in PackageType)


class MessageLevel(IntEnum):
    EXCEPTION = 0
    ERROR = 1
    WARNING = 2
    INFO = 3


@dataclass(frozen=True)
class Package:
    """One framed package: its type byte and payload (header stripped)."""

    type: PackageType
    payload: bytes


@dataclass(frozen=True)
class ControllerVersion:
    major: int
    minor: int
    bugfix: int
    build: int

    @property
    def is_cb3(self) -> bool:
        return self.major < 5

    @property
    def max_frequency_hz(self) -> float:
        """The controller's cycle rate: 125 Hz on CB3, 500 Hz on e-Series (rtde.md §6)."""
        return 125.0 if self.is_cb3 else 500.0

    def as_tuple(self) -> tuple[int, int, int, int]:
        return (self.major, self.minor, self.bugfix, self.build)

    def __str__(self) -> str:
        return f"{self.major}.{self.minor}.{self.bugfix}.{self.build}"


@dataclass(frozen=True)
class TextMessage:
    message: str
    source: str = ""
    level: MessageLevel | int = MessageLevel.INFO


@dataclass(frozen=True)
class SetupRequest:
    """A decoded SETUP_OUTPUTS / SETUP_INPUTS request. ``frequency_hz`` is None for inputs and v1 outputs."""

    names: tuple[str, ...]
    frequency_hz: float | None = None


@dataclass(frozen=True)
class SetupReply:
    """A decoded setup reply. ``recipe_id`` is None for a v1 SETUP_OUTPUTS reply (it carries none)."""

    recipe_id: int | None
    types: tuple[str, ...]

    @property
    def not_found(self) -> bool:
        return "NOT_FOUND" in self.types

    @property
    def in_use(self) -> bool:
        return "IN_USE" in self.types

    @property
    def accepted(self) -> bool:
        return self.recipe_id != 0 and not self.not_found and not self.in_use


# ------------------------------------------------------------------------------------ framing
def frame(package_type: int, payload: bytes = b"") -> bytes:
    """Header + payload. Raises RtdeProtocolError when the package would exceed 65535 bytes."""
    size = HEADER_SIZE + len(payload)
    if size > MAX_PACKAGE_SIZE:
        raise RtdeProtocolError(f"package of {size} bytes exceeds the 65535-byte RTDE limit")
    return HEADER.pack(size, package_type) + payload


def parse_package(data: bytes) -> Package:
    """Exactly one whole package (header included) → Package; checks the size field and type byte."""
    if len(data) < HEADER_SIZE:
        raise RtdeProtocolError(f"short package: {len(data)} bytes, the header alone is 3")
    size, type_byte = HEADER.unpack_from(data)
    if size != len(data):
        raise RtdeProtocolError(f"size field says {size} bytes but the package has {len(data)}")
    return Package(_package_type(type_byte, size), bytes(data[HEADER_SIZE:]))


def _package_type(type_byte: int, size: int) -> PackageType:
    if type_byte not in _TYPE_BYTES:
        shown = chr(type_byte) if 32 <= type_byte < 127 else "?"
        raise RtdeProtocolError(f"unknown package type byte 0x{type_byte:02x} ({shown!r}) in a {size}-byte package")
    return PackageType(type_byte)


class FrameReader:
    """Streaming splitter: ``feed(bytes)`` then iterate complete packages (either side of the wire).

    A package with an unknown type byte raises RtdeProtocolError (``fatal=False``) and is consumed,
    so the caller may log it and go on. A size field below 3 or above ``max_package_size`` means
    the framing is lost: RtdeProtocolError with ``fatal=True``, and every later call raises again.
    """

    def __init__(self, max_package_size: int = MAX_PACKAGE_SIZE) -> None:
        if not HEADER_SIZE <= max_package_size <= MAX_PACKAGE_SIZE:
            raise ValueError(f"max_package_size must be in [3, 65535], got {max_package_size}")
        self.max_package_size = max_package_size
        self._buf = bytearray()
        self._broken: str | None = None

    @property
    def buffered(self) -> int:
        """Bytes held that do not yet form a whole package."""
        return len(self._buf)

    def feed(self, data: bytes) -> None:
        if self._broken is not None:
            raise RtdeProtocolError(self._broken, fatal=True)
        self._buf += data

    def next_package(self) -> Package | None:
        """The next complete package, or None when more bytes are needed."""
        if self._broken is not None:
            raise RtdeProtocolError(self._broken, fatal=True)
        buf = self._buf
        if len(buf) < HEADER_SIZE:
            return None
        size, type_byte = HEADER.unpack_from(buf)
        if size < HEADER_SIZE or size > self.max_package_size:
            self._broken = (
                f"size field of {size} bytes (type byte 0x{type_byte:02x}) is outside [3, {self.max_package_size}]: "
                "the stream has lost its framing"
            )
            raise RtdeProtocolError(self._broken, fatal=True)
        if len(buf) < size:
            return None
        payload = bytes(buf[HEADER_SIZE:size])
        del buf[:size]
        return Package(_package_type(type_byte, size), payload)

    def __iter__(self) -> Iterator[Package]:
        while (package := self.next_package()) is not None:
            yield package

    def packages(self, data: bytes = b"") -> list[Package]:
        """Feed ``data`` and return every complete package (raises on the first bad one)."""
        self.feed(data)
        return list(self)


# --------------------------------------------------------------------------- small helpers
def _expect_len(payload: bytes, n: int, what: str) -> None:
    if len(payload) != n:
        kind = "short" if len(payload) < n else "oversized"
        raise RtdeProtocolError(f"{kind} {what}: payload of {len(payload)} bytes, expected {n}")


def _check_protocol(protocol: int) -> None:
    if protocol not in PROTOCOL_VERSIONS:
        raise ValueError(f"protocol must be 1 or 2, got {protocol}")


def _decode_ascii(raw: bytes, what: str) -> str:
    try:
        return raw.decode("ascii")
    except UnicodeDecodeError:
        raise RtdeProtocolError(f"{what} is not ASCII: {raw[:40]!r}") from None


def _split_names(raw: bytes, what: str) -> tuple[str, ...]:
    if len(raw) > MAX_NAME_LIST_BYTES:
        raise RtdeProtocolError(f"oversized {what}: {len(raw)} bytes, the limit is {MAX_NAME_LIST_BYTES}")
    text = _decode_ascii(raw, what)
    tokens = text.split(",")
    if tokens and tokens[-1] == "":  # ur_rtde sends a trailing comma (rtde.md §4 rule 3)
        tokens.pop()
    if not tokens:
        raise RtdeProtocolError(f"empty {what}")
    for token in tokens:
        if not token or token != token.strip():
            raise RtdeProtocolError(f"malformed {what}: {text[:80]!r}")
    return tuple(tokens)


def _join_names(names: Iterable[str], what: str) -> bytes:
    names = list(names)
    if not names:
        raise RtdeProtocolError(f"empty {what}")
    for name in names:
        if not name or "," in name:
            raise RtdeProtocolError(f"bad name {name!r} in {what}")
    raw = ",".join(names).encode("ascii")
    if len(raw) > MAX_NAME_LIST_BYTES:
        raise RtdeProtocolError(f"{what} of {len(raw)} bytes exceeds the {MAX_NAME_LIST_BYTES}-byte limit")
    return raw


def _bool_reply(payload: bytes, what: str) -> bool:
    _expect_len(payload, 1, f"{what} reply")
    return payload[0] != 0


# ------------------------------------------------------------------ V: REQUEST_PROTOCOL_VERSION
def encode_request_protocol_version(version: int) -> bytes:
    return frame(PackageType.REQUEST_PROTOCOL_VERSION, struct.pack(">H", version))


def decode_request_protocol_version(payload: bytes) -> int:
    _expect_len(payload, 2, "REQUEST_PROTOCOL_VERSION request")
    return struct.unpack(">H", payload)[0]


def encode_protocol_version_reply(accepted: bool) -> bytes:
    return frame(PackageType.REQUEST_PROTOCOL_VERSION, b"\x01" if accepted else b"\x00")


def decode_protocol_version_reply(payload: bytes) -> bool:
    return _bool_reply(payload, "REQUEST_PROTOCOL_VERSION")


# ------------------------------------------------------------------ v: GET_URCONTROL_VERSION
_VERSION = struct.Struct(">IIII")


def encode_get_urcontrol_version() -> bytes:
    return frame(PackageType.GET_URCONTROL_VERSION)


def decode_get_urcontrol_version(payload: bytes) -> None:
    _expect_len(payload, 0, "GET_URCONTROL_VERSION request")


def encode_urcontrol_version_reply(version: ControllerVersion) -> bytes:
    return frame(PackageType.GET_URCONTROL_VERSION, _VERSION.pack(*version.as_tuple()))


def decode_urcontrol_version_reply(payload: bytes) -> ControllerVersion:
    _expect_len(payload, 16, "GET_URCONTROL_VERSION reply")
    return ControllerVersion(*_VERSION.unpack(payload))


# ------------------------------------------------------------------ M: TEXT_MESSAGE
def _short_string(text: str) -> bytes:
    raw = text.encode("utf-8")
    if len(raw) > 255:
        raw = raw[:255]  # the length byte caps it; cut rather than fail on a long log line
    return bytes([len(raw)]) + raw


def encode_text_message(msg: TextMessage, *, v1_controller_layout: bool = False) -> bytes:
    """v2 layout (length-prefixed message and source, then level); the v1 controller → client
    layout (``level`` + message) when ``v1_controller_layout``."""
    level = int(msg.level)
    if not 0 <= level <= 255:
        raise RtdeProtocolError(f"text message level {level} does not fit a uint8")
    if v1_controller_layout:
        return frame(PackageType.TEXT_MESSAGE, bytes([level]) + msg.message.encode("utf-8"))
    payload = _short_string(msg.message) + _short_string(msg.source) + bytes([level])
    return frame(PackageType.TEXT_MESSAGE, payload)


def decode_text_message(payload: bytes, *, v1_controller_layout: bool = False) -> TextMessage:
    if v1_controller_layout:
        if len(payload) < 1:
            raise RtdeProtocolError("short TEXT_MESSAGE (v1): no level byte")
        return TextMessage(payload[1:].decode("utf-8", "replace"), "", _level(payload[0]))
    if len(payload) < 3:
        raise RtdeProtocolError(f"short TEXT_MESSAGE: payload of {len(payload)} bytes, at least 3 needed")
    n = payload[0]
    if 1 + n + 1 > len(payload):
        raise RtdeProtocolError(f"TEXT_MESSAGE message length {n} runs past the {len(payload)}-byte payload")
    message = payload[1 : 1 + n]
    m = payload[1 + n]
    end = 1 + n + 1 + m
    if end + 1 != len(payload):
        raise RtdeProtocolError(
            f"TEXT_MESSAGE lengths ({n}, {m}) do not match the {len(payload)}-byte payload (expected {end + 1})"
        )
    source = payload[2 + n : end]
    return TextMessage(message.decode("utf-8", "replace"), source.decode("utf-8", "replace"), _level(payload[end]))


def _level(value: int) -> MessageLevel | int:
    try:
        return MessageLevel(value)
    except ValueError:
        return value


# ------------------------------------------------------------------ O: SETUP_OUTPUTS
def encode_setup_outputs(names: Sequence[str], frequency_hz: float, *, protocol: int = 2) -> bytes:
    """Request; v1 carries no frequency (the controller's 125 Hz)."""
    _check_protocol(protocol)
    raw = _join_names(names, "output name list")
    prefix = struct.pack(">d", frequency_hz) if protocol == 2 else b""
    return frame(PackageType.CONTROL_PACKAGE_SETUP_OUTPUTS, prefix + raw)


def decode_setup_outputs_request(payload: bytes, *, protocol: int = 2) -> SetupRequest:
    _check_protocol(protocol)
    if protocol == 1:
        return SetupRequest(_split_names(payload, "output name list"))
    if len(payload) < 8:
        raise RtdeProtocolError(f"short SETUP_OUTPUTS request: payload of {len(payload)} bytes, no frequency")
    (frequency_hz,) = struct.unpack_from(">d", payload)
    return SetupRequest(_split_names(payload[8:], "output name list"), frequency_hz)


def encode_setup_outputs_reply(recipe_id: int | None, types: Sequence[str], *, protocol: int = 2) -> bytes:
    """Reply; v2 starts with the recipe id (0 = invalid), v1 carries only the types."""
    _check_protocol(protocol)
    raw = _join_names(types, "output type list")
    if protocol == 1:
        return frame(PackageType.CONTROL_PACKAGE_SETUP_OUTPUTS, raw)
    return frame(PackageType.CONTROL_PACKAGE_SETUP_OUTPUTS, bytes([_recipe_id(recipe_id)]) + raw)


def decode_setup_outputs_reply(payload: bytes, *, protocol: int = 2) -> SetupReply:
    _check_protocol(protocol)
    if protocol == 1:
        return SetupReply(None, _check_types(_split_names(payload, "output type list")))
    if len(payload) < 2:
        raise RtdeProtocolError(f"short SETUP_OUTPUTS reply: payload of {len(payload)} bytes")
    return SetupReply(payload[0], _check_types(_split_names(payload[1:], "output type list")))


# ------------------------------------------------------------------ I: SETUP_INPUTS
def encode_setup_inputs(names: Sequence[str]) -> bytes:
    return frame(PackageType.CONTROL_PACKAGE_SETUP_INPUTS, _join_names(names, "input name list"))


def decode_setup_inputs_request(payload: bytes) -> SetupRequest:
    return SetupRequest(_split_names(payload, "input name list"))


def encode_setup_inputs_reply(recipe_id: int, types: Sequence[str]) -> bytes:
    return frame(
        PackageType.CONTROL_PACKAGE_SETUP_INPUTS, bytes([_recipe_id(recipe_id)]) + _join_names(types, "input types")
    )


def decode_setup_inputs_reply(payload: bytes) -> SetupReply:
    if len(payload) < 2:
        raise RtdeProtocolError(f"short SETUP_INPUTS reply: payload of {len(payload)} bytes")
    return SetupReply(payload[0], _check_types(_split_names(payload[1:], "input type list")))


def _recipe_id(recipe_id: int | None) -> int:
    if recipe_id is None or not 0 <= recipe_id <= 255:
        raise RtdeProtocolError(f"recipe id {recipe_id!r} does not fit a uint8")
    return recipe_id


def _check_types(types: tuple[str, ...]) -> tuple[str, ...]:
    for t in types:
        if t not in TYPE_STRUCT and t not in ERROR_TOKENS:
            raise RtdeProtocolError(f"unknown RTDE type {t!r} in a setup reply")
    return types


# ------------------------------------------------------------------ S / P: START, PAUSE
def encode_start() -> bytes:
    return frame(PackageType.CONTROL_PACKAGE_START)


def encode_pause() -> bytes:
    return frame(PackageType.CONTROL_PACKAGE_PAUSE)


def decode_start_request(payload: bytes) -> None:
    _expect_len(payload, 0, "CONTROL_PACKAGE_START request")


def decode_pause_request(payload: bytes) -> None:
    _expect_len(payload, 0, "CONTROL_PACKAGE_PAUSE request")


def encode_start_reply(accepted: bool) -> bytes:
    return frame(PackageType.CONTROL_PACKAGE_START, b"\x01" if accepted else b"\x00")


def encode_pause_reply(accepted: bool) -> bytes:
    return frame(PackageType.CONTROL_PACKAGE_PAUSE, b"\x01" if accepted else b"\x00")


def decode_start_reply(payload: bytes) -> bool:
    return _bool_reply(payload, "CONTROL_PACKAGE_START")


def decode_pause_reply(payload: bytes) -> bool:
    return _bool_reply(payload, "CONTROL_PACKAGE_PAUSE")


# ------------------------------------------------------------------ U: DATA_PACKAGE and recipes
def peek_recipe_id(payload: bytes) -> int:
    """The recipe id of a v2 (or client → controller) DATA_PACKAGE payload."""
    if not payload:
        raise RtdeProtocolError("short DATA_PACKAGE: empty payload, no recipe id")
    return payload[0]


@dataclass(frozen=True)
class Recipe:
    """A compiled recipe: names, RTDE types and one ``struct.Struct`` for the whole payload.

    ``with_id`` is False only for controller → client data in protocol v1 (no recipe id byte).
    ``decode`` returns one value per field, vectors as tuples; ``encode`` builds a whole package.
    """

    recipe_id: int
    names: tuple[str, ...]
    types: tuple[str, ...]
    with_id: bool = True
    _struct: struct.Struct = field(init=False, repr=False, compare=False)
    _package: struct.Struct = field(init=False, repr=False, compare=False)
    _group: Any = field(init=False, repr=False, compare=False)
    _vector: tuple[bool, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if len(self.names) != len(self.types) or not self.names:
            raise RtdeProtocolError(f"recipe needs one type per name: {len(self.names)} names, {len(self.types)} types")
        if not 0 <= self.recipe_id <= 255:
            raise RtdeProtocolError(f"recipe id {self.recipe_id} does not fit a uint8")
        codes, keys, vector, offset = [], [], [], 0
        for name, t in zip(self.names, self.types, strict=True):
            if t not in TYPE_STRUCT:
                raise RtdeProtocolError(f"field {name!r} has type {t!r}, which cannot be packed")
            code, count, _size = TYPE_STRUCT[t]
            codes.append(code)
            keys.append(offset if count == 1 else slice(offset, offset + count))
            vector.append(count > 1)
            offset += count
        body = "".join(codes)
        id_code = "B" if self.with_id else ""
        payload = struct.Struct(">" + id_code + body)
        object.__setattr__(self, "_struct", payload)
        object.__setattr__(self, "_package", struct.Struct(">HB" + id_code + body))
        start = 1 if self.with_id else 0
        shifted = [k + start if isinstance(k, int) else slice(k.start + start, k.stop + start) for k in keys]
        getter = itemgetter(*shifted)
        if len(shifted) == 1:  # itemgetter with one key returns the item, not a 1-tuple
            getter = _single(getter)
        object.__setattr__(self, "_group", getter)
        object.__setattr__(self, "_vector", tuple(vector))

    @classmethod
    def for_outputs(cls, recipe_id: int, names: Sequence[str], *, protocol: int = 2) -> Recipe:
        """Compile from the output field table (raises for unknown names)."""
        _check_protocol(protocol)
        return cls(recipe_id, tuple(names), _types(names, OUTPUT_FIELDS, "output"), with_id=protocol == 2)

    @classmethod
    def for_inputs(cls, recipe_id: int, names: Sequence[str]) -> Recipe:
        """Compile from the input field table (raises for unknown names)."""
        return cls(recipe_id, tuple(names), _types(names, INPUT_FIELDS, "input"))

    @property
    def payload_size(self) -> int:
        """Bytes of a DATA_PACKAGE payload of this recipe (recipe id included when present)."""
        return self._struct.size

    @property
    def package_size(self) -> int:
        return self._struct.size + HEADER_SIZE

    def decode(self, payload: bytes) -> tuple:
        """DATA_PACKAGE payload → one value per field (vectors as tuples). Checks size and id."""
        if len(payload) != self._struct.size:
            kind = "short" if len(payload) < self._struct.size else "oversized"
            raise RtdeProtocolError(
                f"{kind} DATA_PACKAGE for recipe {self.recipe_id}: payload of {len(payload)} bytes, "
                f"expected {self._struct.size}"
            )
        flat = self._struct.unpack(payload)
        if self.with_id and flat[0] != self.recipe_id:
            raise RtdeProtocolError(f"DATA_PACKAGE carries recipe id {flat[0]}, expected {self.recipe_id}")
        return self._group(flat)

    def decode_dict(self, payload: bytes) -> dict[str, Any]:
        return dict(zip(self.names, self.decode(payload), strict=True))

    def encode(self, values: Sequence[Any]) -> bytes:
        """Values in recipe order (vectors as sequences) → a whole DATA_PACKAGE."""
        if len(values) != len(self.names):
            raise RtdeProtocolError(f"recipe {self.recipe_id} has {len(self.names)} fields, got {len(values)} values")
        flat: list[Any] = [self._package.size, PackageType.DATA_PACKAGE]
        if self.with_id:
            flat.append(self.recipe_id)
        for value, is_vector in zip(values, self._vector, strict=True):
            if is_vector:
                flat.extend(value)
            else:
                flat.append(value)
        try:
            return self._package.pack(*flat)
        except (struct.error, TypeError, OverflowError) as exc:
            fields = ", ".join(self.names)
            raise RtdeProtocolError(f"values do not fit recipe {self.recipe_id} ({fields}): {exc}") from None

    def encode_dict(self, values: dict[str, Any]) -> bytes:
        missing = [n for n in self.names if n not in values]
        if missing:
            raise RtdeProtocolError(f"recipe {self.recipe_id} needs values for {', '.join(missing)}")
        return self.encode([values[n] for n in self.names])


def _single(getter: itemgetter) -> Any:
    return lambda flat: (getter(flat),)


def _types(names: Sequence[str], table: dict[str, str], what: str) -> tuple[str, ...]:
    unknown = [n for n in names if n not in table]
    if unknown:
        raise RtdeProtocolError(f"unknown {what} field(s): {', '.join(unknown)}")
    return tuple(table[n] for n in names)
