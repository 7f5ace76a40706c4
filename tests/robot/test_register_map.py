"""The register map as data: encodings (ABCD, CDAB, scaling), overrides, validation, the
read spans and write runs the driver uses."""

from __future__ import annotations

import pytest

from pivotd.drivers.robot.register_map import (
    COMMAND_REGISTERS,
    DEFAULT_REGISTER_MAP,
    MAP_VERSION,
    STATUS_REGISTERS,
    RegisterSpec,
    decode_value,
    encode_value,
    register_map_from_config,
)
from pivotd.errors import ConfigError


def test_float32_word_orders_match_the_libmodbus_vector() -> None:
    spec = RegisterSpec(address=0, datatype="float32")
    assert encode_value(spec, 123456.0, "big") == [0x47F1, 0x2000]  # ABCD
    assert encode_value(spec, 123456.0, "little") == [0x2000, 0x47F1]  # CDAB
    assert decode_value(spec, [0x47F1, 0x2000], "big") == 123456.0
    assert decode_value(spec, [0x2000, 0x47F1], "little") == 123456.0


def test_integer_types_and_scaling() -> None:
    um = RegisterSpec(address=0, datatype="int32", scale=0.001)
    regs = encode_value(um, -12.345)
    assert regs == [0xFFFF, 0xCFC7]  # -12345 as int32 ABCD
    assert decode_value(um, regs) == pytest.approx(-12.345)
    assert decode_value(RegisterSpec(datatype="int16"), [0xFFFE]) == -2
    assert decode_value(RegisterSpec(datatype="uint16"), [0xFFFE]) == 65534
    assert encode_value(RegisterSpec(datatype="uint32"), 70000) == [1, 4464]
    with pytest.raises(ValueError):
        encode_value(RegisterSpec(datatype="uint16"), 70000)
    with pytest.raises(ValueError):
        encode_value(RegisterSpec(datatype="float32"), float("nan"))


def test_default_map_matches_the_documented_layout() -> None:
    m = DEFAULT_REGISTER_MAP
    addresses = {n: m.spec(n).address for n in STATUS_REGISTERS + COMMAND_REGISTERS}
    assert addresses == {
        "map_version": 0, "heartbeat": 1, "status": 2, "ack_seq": 3, "done_seq": 4,
        "fault_code": 5, "reject_reason": 6, "moves_accepted": 7, "test_float": 8,
        "actual_x": 10, "actual_y": 12, "actual_z": 14, "actual_azimuth": 16, "actual_tilt": 18,
        "target_x": 32, "target_y": 34, "target_z": 36, "target_azimuth": 38, "target_tilt": 40,
        "speed": 42, "command": 44, "seq": 45, "heartbeat_in": 46,
        "limit_lower_x": 64, "limit_lower_y": 66, "limit_lower_z": 68,
        "limit_lower_azimuth": 70, "limit_lower_tilt": 72, "limit_upper_x": 74,
        "limit_upper_y": 76, "limit_upper_z": 78, "limit_upper_azimuth": 80,
        "limit_upper_tilt": 82, "max_speed_mm_s": 84, "max_speed_deg_s": 86,
        "comm_timeout_s": 88,
        "lease_owner": 20, "lease_age_s": 22, "lease_left_s": 24, "lease_token": 47,
        "lease_s": 49,
    }
    with open("docs/robot-register-map.md", encoding="utf-8") as fh:
        doc = fh.read()
    assert f"| 0 | MAP_VERSION | u16 | {MAP_VERSION:#06x} " in doc
    # every register of the map has its row (address range, name, type) in the doc; the
    # limits group is documented per group of five
    types = {"uint16": "u16", "int16": "i16", "uint32": "u32", "int32": "i32", "float32": "f32"}
    for name in STATUS_REGISTERS + COMMAND_REGISTERS:
        spec = m.spec(name)
        if name.startswith("limit_"):
            assert name.upper().rsplit("_", 1)[0] + "_X" in doc, name  # LIMIT_LOWER_X ..
            continue
        where = str(spec.address) if spec.count == 1 else \
            f"{spec.address}-{spec.address + spec.count - 1}"
        row = f"| {where} | {name.upper()} | {types[spec.datatype]} |"
        if name == "status":
            row = f"| {where} | STATUS | bits |"
        assert row in doc, row


def test_one_read_and_one_write_for_a_move_with_the_default_map() -> None:
    m = DEFAULT_REGISTER_MAP
    polled = ("heartbeat", "status", "ack_seq", "done_seq", "fault_code", "reject_reason",
              "actual_x", "actual_y", "actual_z", "actual_azimuth", "actual_tilt")
    assert m.read_spans(polled) == [(1, 19)]
    values = {f"target_{a}": 1.0 for a in ("x", "y", "z", "azimuth", "tilt")}
    values.update(speed=0.5, command=1, seq=7)
    runs = m.write_runs(values, last="seq")
    assert len(runs) == 1 and runs[0][0] == 32 and len(runs[0][1]) == 14
    assert runs[0][1][-2:] == [1, 7]


def test_sequence_number_run_is_written_last() -> None:
    m = register_map_from_config({"seq": {"address": 10}, "actual_x": {"address": 100},
                                  "max_read_gap": 0})
    runs = m.write_runs({"target_x": 1.0, "command": 1, "seq": 3}, last="seq")
    assert [r[0] for r in runs] == [32, 44, 10]
    assert m.read_spans(("heartbeat", "status", "actual_x")) == [(1, 2), (100, 2)]


def test_overrides_keep_unnamed_keys() -> None:
    m = register_map_from_config({"actual_x": {"address": 200}, "word_order": "little"})
    assert m.actual_x == RegisterSpec(address=200, datatype="float32")
    assert m.word_order_of("actual_x") == "little"
    assert m.target_x == DEFAULT_REGISTER_MAP.target_x
    assert register_map_from_config(None) is DEFAULT_REGISTER_MAP


@pytest.mark.parametrize(("overrides", "path"), [
    ({"bogus": 1}, "robot.register_map.bogus"),
    ({"actual_x": {"adress": 3}}, "robot.register_map.actual_x.adress"),
    ({"actual_x": {"datatype": "float64"}}, "robot.register_map.actual_x.datatype"),
    ({"actual_x": {"address": 70000}}, "robot.register_map.actual_x.address"),
    ({"word_order": "middle"}, "robot.register_map.word_order"),
    ({"actual_x": {"address": 3}}, "robot.register_map.actual_x.address"),  # overlaps ack_seq
    ({"bit_fault": 0}, "robot.register_map.bit_"),
    ({"cmd_stop": 1}, "robot.register_map.cmd_"),
    ({"status_function": 6}, "robot.register_map.status_function"),
    ({"speed": {"scale": 0}}, "robot.register_map.speed.scale"),
    ("nope", "robot.register_map"),
])
def test_bad_overrides_name_the_key_path(overrides: object, path: str) -> None:
    with pytest.raises(ConfigError) as info:
        register_map_from_config(overrides, "robot.register_map")
    assert str(info.value).startswith(path), str(info.value)
