"""Byte-exact fixtures of the RTDE codec (reference/rtde.md §3, vectors from URCL's tests and the GUIDE)."""

from __future__ import annotations

import struct

import pytest

from cellctl.driver import codec as C
from cellctl.driver import fields as F
from cellctl.driver.codec import PackageType as T
from cellctl.driver.codec import RtdeProtocolError


def h(text: str) -> bytes:
    return bytes.fromhex(text.replace(" ", ""))


def payload_of(package: bytes) -> bytes:
    return C.parse_package(package).payload


# ------------------------------------------------------------------------------------ V
def test_request_protocol_version_bytes() -> None:
    assert C.encode_request_protocol_version(2) == h("00 05 56 00 02")
    assert C.decode_request_protocol_version(h("00 02")) == 2
    assert C.encode_protocol_version_reply(True) == h("00 04 56 01")
    assert C.encode_protocol_version_reply(False) == h("00 04 56 00")
    assert C.decode_protocol_version_reply(b"\x01") is True
    assert C.decode_protocol_version_reply(b"\x00") is False


def test_protocol_version_reply_must_be_one_byte() -> None:
    with pytest.raises(RtdeProtocolError, match="short"):
        C.decode_protocol_version_reply(b"")
    with pytest.raises(RtdeProtocolError, match="oversized"):
        C.decode_protocol_version_reply(b"\x01\x00")
    with pytest.raises(RtdeProtocolError):
        C.decode_request_protocol_version(b"\x02")


# ------------------------------------------------------------------------------------ v
def test_urcontrol_version_bytes() -> None:
    assert C.encode_get_urcontrol_version() == h("00 03 76")
    C.decode_get_urcontrol_version(b"")
    version = C.ControllerVersion(5, 15, 2, 123456)
    package = C.encode_urcontrol_version_reply(version)
    assert package == h("00 13 76") + struct.pack(">IIII", 5, 15, 2, 123456)
    assert len(package) == 19
    assert C.decode_urcontrol_version_reply(payload_of(package)) == version
    assert version.max_frequency_hz == 500.0 and not version.is_cb3
    assert C.ControllerVersion(3, 15, 0, 0).max_frequency_hz == 125.0
    assert str(version) == "5.15.2.123456"


def test_urcontrol_version_reply_must_be_16_bytes() -> None:
    with pytest.raises(RtdeProtocolError, match="expected 16"):
        C.decode_urcontrol_version_reply(b"\x00" * 12)
    with pytest.raises(RtdeProtocolError):
        C.decode_get_urcontrol_version(b"\x00")


# ------------------------------------------------------------------------------------ M
def test_text_message_v2_bytes() -> None:
    msg = C.TextMessage("hello", "cellctl", C.MessageLevel.WARNING)
    package = C.encode_text_message(msg)
    assert package == h("00 12 4d") + b"\x05hello" + b"\x07cellctl" + b"\x02"
    assert C.decode_text_message(payload_of(package)) == msg


def test_text_message_v1_controller_layout() -> None:
    package = C.encode_text_message(C.TextMessage("boot", "", C.MessageLevel.INFO), v1_controller_layout=True)
    assert package == h("00 08 4d 03") + b"boot"
    decoded = C.decode_text_message(payload_of(package), v1_controller_layout=True)
    assert decoded.message == "boot" and decoded.level == C.MessageLevel.INFO


@pytest.mark.parametrize(
    "payload",
    [b"", b"\x05hi", b"\x02hi\x09src\x01", b"\x02hi\x00\x01\x00", b"\x02hi\x00"],
    ids=["empty", "message-runs-past", "source-runs-past", "trailing-byte", "no-level"],
)
def test_text_message_lying_lengths(payload: bytes) -> None:
    with pytest.raises(RtdeProtocolError):
        C.decode_text_message(payload)


# ------------------------------------------------------------------------------------ O
def test_setup_outputs_v2_bytes() -> None:
    package = C.encode_setup_outputs(["actual_q", "actual_qd"], 500.0)
    assert package == h("00 1d 4f 40 7f 40 00 00 00 00 00") + b"actual_q,actual_qd"
    assert len(package) == 29
    request = C.decode_setup_outputs_request(payload_of(package))
    assert request == C.SetupRequest(("actual_q", "actual_qd"), 500.0)


def test_setup_outputs_v1_has_no_frequency_and_no_id() -> None:
    package = C.encode_setup_outputs(["timestamp"], 125.0, protocol=1)
    assert package == h("00 0c 4f") + b"timestamp"
    assert C.decode_setup_outputs_request(payload_of(package), protocol=1) == C.SetupRequest(("timestamp",), None)
    reply = C.encode_setup_outputs_reply(None, ["DOUBLE"], protocol=1)
    assert reply == h("00 09 4f") + b"DOUBLE"
    assert C.decode_setup_outputs_reply(payload_of(reply), protocol=1) == C.SetupReply(None, ("DOUBLE",))


def test_setup_outputs_reply_bytes() -> None:
    reply = C.encode_setup_outputs_reply(1, ["DOUBLE", "VECTOR6D"])
    assert reply == h("00 13 4f 01") + b"DOUBLE,VECTOR6D"
    decoded = C.decode_setup_outputs_reply(payload_of(reply))
    assert decoded == C.SetupReply(1, ("DOUBLE", "VECTOR6D")) and decoded.accepted
    bad = C.decode_setup_outputs_reply(b"\x00NOT_FOUND,VECTOR6D")
    assert bad.recipe_id == 0 and bad.not_found and not bad.accepted


def test_trailing_comma_is_tolerated() -> None:
    payload = struct.pack(">d", 500.0) + b"timestamp,actual_q,"
    assert C.decode_setup_outputs_request(payload).names == ("timestamp", "actual_q")


@pytest.mark.parametrize("names", [b"", b",", b"a,,b", b" timestamp", b"\xff\xfe"])
def test_malformed_name_lists(names: bytes) -> None:
    with pytest.raises(RtdeProtocolError):
        C.decode_setup_inputs_request(names)


def test_name_list_over_2048_bytes_is_refused() -> None:
    names = ",".join(f"input_double_register_{i % 48}" for i in range(100)).encode()
    assert len(names) > 2048
    with pytest.raises(RtdeProtocolError, match="2048"):
        C.decode_setup_inputs_request(names)
    with pytest.raises(RtdeProtocolError, match="2048"):
        C.encode_setup_inputs(names.decode().split(","))


def test_setup_outputs_short_and_unknown_type() -> None:
    with pytest.raises(RtdeProtocolError, match="no frequency"):
        C.decode_setup_outputs_request(b"\x40\x7f")
    with pytest.raises(RtdeProtocolError, match="unknown RTDE type"):
        C.decode_setup_outputs_reply(b"\x01DOUBLE,FLOAT")


# ------------------------------------------------------------------------------------ I
def test_setup_inputs_bytes() -> None:
    package = C.encode_setup_inputs(["speed_slider_mask", "speed_slider_fraction"])
    assert package[:3] == h("00 2a 49") and len(package) == 42
    assert C.decode_setup_inputs_request(payload_of(package)).names == ("speed_slider_mask", "speed_slider_fraction")
    reply = C.encode_setup_inputs_reply(1, ["UINT32", "DOUBLE"])
    assert reply == h("00 11 49 01") + b"UINT32,DOUBLE"
    in_use = C.decode_setup_inputs_reply(b"\x00IN_USE,IN_USE")
    assert in_use.in_use and in_use.recipe_id == 0 and not in_use.accepted


# ------------------------------------------------------------------------------------ S, P
def test_start_pause_bytes() -> None:
    assert C.encode_start() == h("00 03 53")
    assert C.encode_pause() == h("00 03 50")
    assert C.encode_start_reply(True) == h("00 04 53 01")
    assert C.encode_pause_reply(True) == h("00 04 50 01")
    assert C.encode_start_reply(False) == h("00 04 53 00")
    assert C.decode_start_reply(b"\x01") and not C.decode_start_reply(b"\x00")
    assert C.decode_pause_reply(b"\x01")
    C.decode_start_request(b"")
    C.decode_pause_request(b"")
    with pytest.raises(RtdeProtocolError):
        C.decode_start_request(b"\x00")
    with pytest.raises(RtdeProtocolError):
        C.decode_pause_reply(b"")


# ------------------------------------------------------------------------------------ U
def test_data_package_example_from_the_guide() -> None:
    recipe = C.Recipe.for_outputs(1, ["timestamp", "actual_q"])
    q = (0.1, -1.2, 1.3, -0.4, 0.5, 0.6)
    package = recipe.encode([42.5, q])
    assert package == h("00 3c 55 01") + struct.pack(">d", 42.5) + struct.pack(">6d", *q)
    assert recipe.package_size == 60
    assert recipe.decode(payload_of(package)) == (42.5, q)
    assert recipe.decode_dict(payload_of(package)) == {"timestamp": 42.5, "actual_q": q}


def test_data_package_v1_output_has_no_recipe_id() -> None:
    recipe = C.Recipe.for_outputs(1, ["timestamp", "robot_mode"], protocol=1)
    package = recipe.encode([1.0, 7])
    assert package == h("00 0f 55") + struct.pack(">di", 1.0, 7)
    assert recipe.decode(payload_of(package)) == (1.0, 7)


def test_every_data_type_round_trips_bytes_exactly() -> None:
    names = [
        "output_bit_register_64",  # BOOL
        "tool_output_mode",  # UINT8
        "runtime_state",  # UINT32
        "actual_digital_input_bits",  # UINT64
        "robot_mode",  # INT32
        "timestamp",  # DOUBLE
        "elbow_position",  # VECTOR3D
        "actual_q",  # VECTOR6D
        "joint_mode",  # VECTOR6INT32
    ]
    recipe = C.Recipe.for_outputs(7, names)
    expected_types = ("BOOL", "UINT8", "UINT32", "UINT64", "INT32", "DOUBLE", "VECTOR3D", "VECTOR6D", "VECTOR6INT32")
    assert recipe.types == expected_types
    values = [True, 255, 2**32 - 1, 2**64 - 1, -1, -0.5, (1.0, 2.0, 3.0), (0.0,) * 6, (253, 253, 253, 255, 255, -1)]
    package = recipe.encode(values)
    expected = (
        struct.pack(">HBB", 3 + 1 + 1 + 1 + 4 + 8 + 4 + 8 + 24 + 48 + 24, 0x55, 7)
        + b"\x01\xff"
        + struct.pack(">IQid3d6d6i", 2**32 - 1, 2**64 - 1, -1, -0.5, 1, 2, 3, *([0.0] * 6), 253, 253, 253, 255, 255, -1)
    )
    assert package == expected
    assert recipe.decode(payload_of(package)) == tuple(values)


def test_vector6uint32_type_packs() -> None:
    recipe = C.Recipe(3, ("x",), ("VECTOR6UINT32",))
    package = recipe.encode([(1, 2, 3, 4, 5, 6)])
    assert package == h("00 1c 55 03") + struct.pack(">6I", 1, 2, 3, 4, 5, 6)
    assert recipe.decode(payload_of(package)) == ((1, 2, 3, 4, 5, 6),)


def test_input_recipe_package() -> None:
    recipe = C.Recipe.for_inputs(2, ["input_int_register_24", "input_double_register_24"])
    package = recipe.encode([1, 0.25])
    assert package == h("00 10 55 02") + struct.pack(">id", 1, 0.25)
    assert C.peek_recipe_id(payload_of(package)) == 2


def test_data_package_wrong_size_or_id() -> None:
    recipe = C.Recipe.for_outputs(1, ["timestamp", "actual_q"])
    payload = payload_of(recipe.encode([1.0, (0.0,) * 6]))
    with pytest.raises(RtdeProtocolError, match="short DATA_PACKAGE"):
        recipe.decode(payload[:-1])
    with pytest.raises(RtdeProtocolError, match="oversized DATA_PACKAGE"):
        recipe.decode(payload + b"\x00")
    with pytest.raises(RtdeProtocolError, match="recipe id 2"):
        recipe.decode(b"\x02" + payload[1:])
    with pytest.raises(RtdeProtocolError, match="no recipe id"):
        C.peek_recipe_id(b"")


def test_encode_rejects_values_that_do_not_fit() -> None:
    recipe = C.Recipe.for_inputs(1, ["input_int_register_24", "input_double_register_24"])
    with pytest.raises(RtdeProtocolError):
        recipe.encode([2**31, 0.0])
    with pytest.raises(RtdeProtocolError):
        recipe.encode([1])
    with pytest.raises(RtdeProtocolError):
        C.Recipe.for_outputs(1, ["actual_q"]).encode([(0.0,) * 5])


def test_recipe_from_unknown_names_or_error_types() -> None:
    with pytest.raises(RtdeProtocolError, match="no_such_field"):
        C.Recipe.for_outputs(1, ["timestamp", "no_such_field"])
    with pytest.raises(RtdeProtocolError, match="NOT_FOUND"):
        C.Recipe(1, ("x",), ("NOT_FOUND",))
    with pytest.raises(RtdeProtocolError):
        C.Recipe(1, ("x", "y"), ("DOUBLE",))


def test_single_field_recipe_returns_a_one_tuple() -> None:
    recipe = C.Recipe.for_outputs(1, ["timestamp"])
    assert recipe.decode(payload_of(recipe.encode([3.0]))) == (3.0,)


# ------------------------------------------------------------------------------------ framing
def test_parse_package_checks_size_field() -> None:
    with pytest.raises(RtdeProtocolError, match="short package"):
        C.parse_package(b"\x00\x03")
    with pytest.raises(RtdeProtocolError, match="size field says 5"):
        C.parse_package(h("00 05 56 00"))
    with pytest.raises(RtdeProtocolError, match="unknown package type byte 0x41"):
        C.parse_package(h("00 03 41"))
    with pytest.raises(RtdeProtocolError, match="65535"):
        C.frame(T.TEXT_MESSAGE, b"\x00" * 65533)


def test_frame_reader_splits_a_stream_fed_byte_by_byte() -> None:
    stream = C.encode_protocol_version_reply(True) + C.encode_urcontrol_version_reply(C.ControllerVersion(5, 9, 0, 1))
    stream += C.encode_text_message(C.TextMessage("hi", "ctrl", C.MessageLevel.INFO))
    reader = C.FrameReader()
    packages = []
    for byte in stream:
        packages.extend(reader.packages(bytes([byte])))
    assert [p.type for p in packages] == [T.REQUEST_PROTOCOL_VERSION, T.GET_URCONTROL_VERSION, T.TEXT_MESSAGE]
    assert packages[0].payload == b"\x01" and reader.buffered == 0


def test_frame_reader_unknown_type_is_skippable() -> None:
    reader = C.FrameReader()
    reader.feed(h("00 04 41 00") + C.encode_start_reply(True))
    with pytest.raises(RtdeProtocolError) as info:
        reader.next_package()
    assert not info.value.fatal
    assert reader.next_package() == C.Package(T.CONTROL_PACKAGE_START, b"\x01")


@pytest.mark.parametrize("header", [h("00 00 55"), h("00 02 55"), h("ff ff 55")])
def test_frame_reader_lost_framing_is_fatal_and_sticky(header: bytes) -> None:
    reader = C.FrameReader(max_package_size=4096)
    reader.feed(header)
    with pytest.raises(RtdeProtocolError) as info:
        reader.next_package()
    assert info.value.fatal
    with pytest.raises(RtdeProtocolError):
        reader.feed(C.encode_start())


def test_frame_reader_waits_for_a_whole_package() -> None:
    reader = C.FrameReader()
    package = C.encode_setup_outputs(["timestamp"], 500.0)
    assert reader.packages(package[:-1]) == []
    assert reader.buffered == len(package) - 1
    assert reader.packages(package[-1:]) == [C.parse_package(package)]


# ------------------------------------------------------------------------------------ fields
def test_field_table_types_and_versions() -> None:
    assert F.output_type("actual_q") == "VECTOR6D"
    assert F.output_type("actual_tool_accelerometer") == "VECTOR3D"
    assert F.output_type("joint_mode") == "VECTOR6INT32"
    assert F.output_type("safety_status") == "INT32"
    assert F.output_type("tool_output_mode") == "UINT8"
    assert F.input_type("speed_slider_mask") == "UINT32"
    assert F.input_type("input_bit_register_64") == "BOOL"
    assert F.input_type("input_bit_register_63") is None
    assert F.output_type("output_int_register_47") == "INT32"
    assert F.output_type("output_int_register_48") is None
    assert len(F.UR_RTDE_DEFAULT_OUTPUTS) == 58
    assert all(F.output_type(n) for n in F.UR_RTDE_DEFAULT_OUTPUTS)
    assert F.available("payload_inertia", (5, 11, 0))
    assert not F.available("payload_inertia", (5, 10, 3))
    assert not F.available("ft_raw_wrench", (3, 15, 0))
    assert F.available("payload", (5, 5, 1)) and not F.available("payload", (5, 5, 0))
    assert F.available("output_int_register_24", (5, 3)) and not F.available("output_int_register_24", (5, 2))
    assert F.available("tcp_offset", (5, 0))  # version not recorded: assumed available
    assert not F.available("nonsense", (5, 20))
    assert F.minimum_version("safety_status", 5) == (5, 4)
    assert "PolyScope ≥ 5.11" in F.describe_missing("payload_inertia", (5, 10, 0, 0))
    assert "check the spelling" in F.describe_missing("actual_qq", (5, 10, 0, 0))
