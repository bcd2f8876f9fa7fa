"""Fuzz of the RTDE codec: random and mutated packages never raise anything but RtdeProtocolError."""

from __future__ import annotations

import struct

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cellctl.driver import codec as C
from cellctl.driver import fields as F
from cellctl.driver import registers as R

_STATE_RECIPE = C.Recipe.for_outputs(1, ["timestamp", "actual_q", "robot_mode", "runtime_state", "joint_mode"])
_COMMAND_RECIPE = C.Recipe.for_inputs(1, R.COMMAND_RECIPE)
_V1_RECIPE = C.Recipe.for_outputs(1, ["timestamp", "speed_scaling"], protocol=1)

_VALID = [
    C.encode_request_protocol_version(2),
    C.encode_protocol_version_reply(True),
    C.encode_get_urcontrol_version(),
    C.encode_urcontrol_version_reply(C.ControllerVersion(5, 15, 0, 1)),
    C.encode_text_message(C.TextMessage("hello", "src", C.MessageLevel.ERROR)),
    C.encode_setup_outputs(["timestamp", "actual_q"], 500.0),
    C.encode_setup_outputs_reply(1, ["DOUBLE", "VECTOR6D"]),
    C.encode_setup_inputs(list(R.COMMAND_RECIPE)),
    C.encode_setup_inputs_reply(1, ["INT32", "DOUBLE"]),
    C.encode_start(),
    C.encode_start_reply(True),
    C.encode_pause_reply(True),
    _STATE_RECIPE.encode([41.0, (0.0,) * 6, 7, 2, (253,) * 6]),
    _COMMAND_RECIPE.encode([1, 5, 9, *([0.0] * 6), 5.0, 0.002, 4.0]),
]


def _decode_every_way(payload: bytes) -> None:
    """Run every decoder on one payload; each may only raise RtdeProtocolError."""
    decoders = [
        C.decode_request_protocol_version,
        C.decode_protocol_version_reply,
        C.decode_get_urcontrol_version,
        C.decode_urcontrol_version_reply,
        C.decode_text_message,
        lambda p: C.decode_text_message(p, v1_controller_layout=True),
        C.decode_setup_outputs_request,
        lambda p: C.decode_setup_outputs_request(p, protocol=1),
        C.decode_setup_outputs_reply,
        lambda p: C.decode_setup_outputs_reply(p, protocol=1),
        C.decode_setup_inputs_request,
        C.decode_setup_inputs_reply,
        C.decode_start_request,
        C.decode_pause_request,
        C.decode_start_reply,
        C.decode_pause_reply,
        C.peek_recipe_id,
        _STATE_RECIPE.decode,
        _COMMAND_RECIPE.decode,
        _V1_RECIPE.decode,
    ]
    for decode in decoders:
        try:
            decode(payload)
        except C.RtdeProtocolError:
            pass


def _feed_everything(stream: bytes, chunk: int) -> None:
    reader = C.FrameReader(max_package_size=4096)
    for i in range(0, len(stream), chunk):
        try:
            reader.feed(stream[i : i + chunk])
            while True:
                try:
                    package = reader.next_package()
                except C.RtdeProtocolError as exc:
                    if exc.fatal:
                        return
                    continue
                if package is None:
                    break
                _decode_every_way(package.payload)
        except C.RtdeProtocolError as exc:
            assert exc.fatal
            return


@settings(max_examples=300, database=None, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=600), st.integers(min_value=1, max_value=64))
def test_random_bytes(stream: bytes, chunk: int) -> None:
    _feed_everything(stream, chunk)
    try:
        C.parse_package(stream)
    except C.RtdeProtocolError:
        pass


@st.composite
def mutated_packages(draw: st.DrawFn) -> bytes:
    package = bytearray(draw(st.sampled_from(_VALID)))
    for _ in range(draw(st.integers(min_value=1, max_value=4))):
        op = draw(st.sampled_from(["flip", "truncate", "extend", "size", "type"]))
        if op == "flip" and package:
            i = draw(st.integers(min_value=0, max_value=len(package) - 1))
            package[i] ^= draw(st.integers(min_value=1, max_value=255))
        elif op == "truncate":
            del package[draw(st.integers(min_value=0, max_value=len(package))) :]
        elif op == "extend":
            package += draw(st.binary(min_size=1, max_size=40))
        elif op == "size" and len(package) >= 2:
            package[0:2] = struct.pack(">H", draw(st.integers(min_value=0, max_value=0xFFFF)))
        elif op == "type" and len(package) >= 3:
            package[2] = draw(st.integers(min_value=0, max_value=255))
    return bytes(package)


@settings(max_examples=400, database=None, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(mutated_packages(), min_size=1, max_size=5), st.integers(min_value=1, max_value=200))
def test_mutated_packages(packages: list[bytes], chunk: int) -> None:
    stream = b"".join(packages)
    _feed_everything(stream, chunk)
    for package in packages:
        try:
            _decode_every_way(C.parse_package(package).payload)
        except C.RtdeProtocolError:
            pass
        _decode_every_way(package[3:])


@settings(max_examples=100, database=None, deadline=None)
@given(
    st.lists(st.sampled_from(sorted(F.OUTPUT_FIELDS)), min_size=1, max_size=12, unique=True),
    st.data(),
)
def test_any_output_recipe_round_trips(names: list[str], data: st.DataObject) -> None:
    recipe = C.Recipe.for_outputs(1, names)
    scalar = {
        "BOOL": st.booleans(),
        "UINT8": st.integers(0, 255),
        "UINT32": st.integers(0, 2**32 - 1),
        "UINT64": st.integers(0, 2**64 - 1),
        "INT32": st.integers(-(2**31), 2**31 - 1),
        "DOUBLE": st.floats(allow_nan=False),
    }
    values = []
    for t in recipe.types:
        if t in scalar:
            values.append(data.draw(scalar[t]))
        else:
            elem = st.floats(allow_nan=False) if t.endswith("D") else st.integers(-(2**31), 2**31 - 1)
            if t == "VECTOR6UINT32":
                elem = st.integers(0, 2**32 - 1)
            count = F.TYPE_STRUCT[t][1]
            values.append(tuple(data.draw(st.lists(elem, min_size=count, max_size=count))))
    package = recipe.encode(values)
    assert len(package) == recipe.package_size
    assert recipe.decode(C.parse_package(package).payload) == tuple(values)
