"""The one register table against docs/plc-register-map.md, and the raw words of the documented
map (numbers written out here from the docs, not taken from the table, so that a change of the
table that the docs do not follow fails)."""

from __future__ import annotations

import math
import re
import struct
from pathlib import Path

import pytest

from pivotd.plc import registers as reg
from pivotd.plc.client import LastGood, PlcResult

from .plc_support import FakeStore, cell, run

DOC = Path(__file__).resolve().parents[2] / "docs" / "plc-register-map.md"


def _doc_rows() -> list[str]:
    text = DOC.read_text(encoding="utf-8")
    start = text.index("| addr | name | PLC | type | unit | meaning |")
    rows = []
    for line in text[start:].splitlines():
        if not line.startswith("|"):
            break
        rows.append(line)
    return rows


def test_docs_table_is_the_code_table() -> None:
    assert "\n".join(_doc_rows()) == reg.markdown_table(), (
        "docs/plc-register-map.md differs from pivotd/plc/registers.py: paste the output of "
        "`python -m pivotd.plc.registers`")


def test_docs_table_parsed_matches_every_row() -> None:
    """Field by field, so a failure names the register."""
    parsed = {}
    for line in _doc_rows()[2:]:
        addr, name, access, typ, unit, _meaning = [c.strip() for c in line.strip("|").split("|")]
        if name == "-":
            continue
        first, _, last = addr.partition("-")
        parsed[name] = (int(first), int(last or first), access, typ, unit)
    assert set(parsed) == set(reg.BY_NAME)
    for r in reg.TABLE:
        access = "read" if r.access == "ro" else "write"
        assert parsed[r.name] == (r.address, r.end - 1, access, r.type_text, r.unit), r.name


# The documented map, written out (MAP_VERSION 3).
DOCUMENTED = {
    "MAP_VERSION": 0, "HEARTBEAT_OUT": 1, "STATE": 2, "STATUS_BITS": 3, "ACK_SEQ": 4,
    "DONE_SEQ": 5, "ERROR_CODE": 6, "PROGRESS": 7, "POSE_INDEX": 8, "ACTIVE_JOB": 9,
    "ACTIVE_TOOL": 10, "TEST_FLOAT": 14, "HEARTBEAT_IN": 16, "CMD_CODE": 17, "CMD_SEQ": 18,
    "JOB": 19, "TOOL_ID": 20, "RESULT_SEQ": 32, "RESULT_CODE": 33, "RESULT_TOOL": 34,
    "RESULT_JOB": 35, "TCP_MM": 36, "PIVOT_MM": 42, "RMS_MM": 48, "MAX_MM": 50,
    "POSES_USED": 52, "RESULT_TIME": 53, "TCP_SIGMA_MM": 55, "TCP_U95_MM": 61,
    "LAST_GOOD_SEQ": 64, "LAST_GOOD_TOOL": 65, "LAST_GOOD_JOB": 66, "LAST_GOOD_TCP_MM": 67,
    "LAST_GOOD_U95_MM": 73, "LAST_GOOD_TIME": 75, "HEALTH_CODE": 80, "HEALTH_OUT": 81,
    "TIP_RADIUS_MM": 82, "TIP_RADIUS_U95_MM": 84, "ROUNDNESS_MM": 86, "ROUNDNESS_U95_MM": 88,
    "BALL_OFFSET_MM": 90, "BALL_OFFSET_U95_MM": 92, "STEM_ANGLE_DEG": 94,
    "STEM_ANGLE_U95_DEG": 96, "TIP_RADIUS_CHANGE_MM": 98,
}


def test_addresses_and_blocks_are_the_documented_ones() -> None:
    assert reg.ADDRESS == DOCUMENTED
    assert reg.MAP_VERSION_VALUE == 3
    assert reg.REGISTER_COUNT == 100
    assert (reg.WRITABLE.start, reg.WRITABLE.stop) == (16, 21)
    assert reg.STATUS_BLOCK == (0, 16)
    assert reg.RESULT_BLOCK == (32, 31)
    assert reg.LAST_GOOD_BLOCK == (64, 13)
    assert reg.HEALTH_BLOCK == (80, 20)


def test_health_block_raw_words_in_mm_and_missing_as_nan() -> None:
    """The record's health figures (um) served in mm (deg as they are), the verdict's code
    and bits; a record without figures: 0 and NaN."""
    image = reg.RegisterImage()
    record = dict(GOOD, health={
        "tip_radius_um": 497.5, "tip_radius_u95_um": 0.5, "out_of_roundness_um": 12.0,
        "out_of_roundness_u95_um": 0.25, "ball_offset_um": 3.0, "ball_offset_u95_um": 0.125,
        "stem_angle_deg": 0.25, "stem_angle_u95_deg": 0.03125,
        "change_since_first": {"tip_radius_um": {"change": -2.5, "u95": 0.7}},
        "verdict": {"code": 420, "out_bits": 2}})
    image.show_record("health", record)
    words = image.read(80, 20)
    assert words[:2] == [420, 2]
    assert words[2:4] == f32(0.4975) and words[4:6] == f32(0.0005)
    assert words[6:8] == f32(0.012) and words[8:10] == f32(0.00025)
    assert words[10:12] == f32(0.003) and words[12:14] == f32(0.000125)
    assert words[14:16] == f32(0.25) and words[16:18] == f32(0.03125)
    assert words[18:20] == f32(-0.0025)
    decoded = reg.decode_block("health", words, 80)
    assert decoded["health.tip_radius_um"] == pytest.approx(497.5, rel=1e-6)
    assert decoded["health.verdict.code"] == 420
    image.show_record("health", GOOD)
    assert image.read(80, 2) == [0, 0] and image.read(82, 18) == NAN * 9


def f32(value: float) -> list[int]:
    return list(struct.unpack(">HH", struct.pack(">f", value)))


NAN = [0x7FC0, 0x0000]

GOOD = {"seq": 5, "code": 0, "job_id": 1, "tool_id": 2, "tcp_mm": [1.0, 2.0, -150.0],
        "pivot_mm": [400.0, 0.0, 300.0], "rms_mm": 0.002, "max_mm": 0.004, "poses_used": 12,
        "time": 1_765_000_000, "tcp_sigma_mm": [0.001, 0.002, 0.003], "tcp_u95_mm": 0.0125}
FAILED = {"seq": 6, "code": 403, "job_id": 1, "tool_id": 2, "tcp_mm": None, "pivot_mm": None,
          "rms_mm": None, "max_mm": None, "poses_used": 0, "time": 1_765_000_100}


def test_record_packing_raw_words_and_missing_keys_as_nan() -> None:
    image = reg.RegisterImage()
    image.show_record("result", GOOD, last="seq")
    words = image.read(32, 31)
    assert words[:4] == [5, 0, 2, 1]
    assert words[4:10] == f32(1.0) + f32(2.0) + f32(-150.0)
    assert words[20] == 12 and words[21:23] == [1_765_000_000 >> 16, 1_765_000_000 & 0xFFFF]
    assert words[23:29] == f32(0.001) + f32(0.002) + f32(0.003)
    assert words[29:31] == f32(0.0125)
    # an older record without the uncertainty keys: NaN in 55-62, the rest as before
    old = {k: v for k, v in GOOD.items() if not k.startswith("tcp_sigma") and k != "tcp_u95_mm"}
    image.show_record("result", old, last="seq")
    assert image.read(55, 8) == NAN * 4
    image.show_record("result", dict(GOOD, tcp_sigma_mm=None, tcp_u95_mm=None), last="seq")
    assert image.read(55, 8) == NAN * 4
    image.show_record("result", None, last="seq")
    assert image.read(32, 4) == [0, 0, 0, 0] and image.read(36, 2) == NAN


def test_last_good_block_survives_a_failed_job_and_a_restart() -> None:
    async def body() -> None:
        store = FakeStore([GOOD, FAILED])
        async with cell(store=store) as c:  # a restart: the history is all the core has
            words = await c.snapshot()
            assert words[32:36] == [6, 403, 2, 1]  # the newest record: the failure
            assert words[36:38] == NAN
            assert words[64:67] == [5, 2, 1]  # last good: tool 2's seq 5
            assert words[67:73] == f32(1.0) + f32(2.0) + f32(-150.0)
            assert words[73:75] == f32(0.0125)
            assert words[75:77] == [1_765_000_000 >> 16, 1_765_000_000 & 0xFFFF]
            assert words[3] & (1 << 9) == 0  # b9: the shown result is not valid
            # the client decodes the same words
            result = PlcResult.from_words(words[32:63])
            assert result.code == 403 and math.isnan(result.tcp_u95_mm)
            good = LastGood.from_words(words[64:77])
            assert (good.seq, good.tool_id, good.tcp_mm[2], good.present) == (5, 2, -150.0, True)
            # selecting a tool without any success: an empty last-good block for tool 1
            assert await c.write(20, [1]) == 0
            words = await c.snapshot()
            assert words[64:67] == [0, 1, 0] and words[67:69] == NAN
            assert words[75:77] == [0, 0]

    run(body())


def test_every_register_name_in_the_docs_prose_exists() -> None:
    """Names the docs mention in backticks or capitals exist in the table (no stale names)."""
    text = DOC.read_text(encoding="utf-8")
    mentioned = set(re.findall(r"\b(?:RESULT|LAST_GOOD|TCP)_[A-Z0-9_]+\b", text))
    assert mentioned <= set(reg.BY_NAME) | {"TCP_MM", "RESULT_BLOCK"}, \
        mentioned - set(reg.BY_NAME)


def test_a_worn_tools_good_result_sets_the_out_of_spec_bit_and_block() -> None:
    """RESULT_CODE 0 (the TCP is good) with HEALTH_CODE 420 and STATUS_BITS b10; selecting a
    tool whose result has no figures clears both."""
    worn = dict(GOOD, seq=8, time=1_765_000_200, health={
        "tip_radius_um": 500.0, "out_of_roundness_um": 12.0,
        "verdict": {"code": 420, "out_bits": 2}})
    other = dict(GOOD, seq=9, tool_id=3, time=1_765_000_100)

    async def body() -> None:
        async with cell(store=FakeStore([other, worn])) as c:
            words = await c.snapshot()
            assert words[32:34] == [8, 0]
            assert words[80:82] == [420, 2]
            assert words[86:88] == f32(0.012)
            assert words[3] & (1 << 10) and words[3] & (1 << 9)
            from pivotd.plc.client import HealthBlock

            block = HealthBlock.from_words(words[80:100])
            assert (block.code, block.out_bits, block.present) == (420, 2, True)
            assert block.roundness_mm == pytest.approx(0.012) and math.isnan(
                block.ball_offset_mm)
            assert await c.write(20, [3]) == 0  # tool 3: a result without figures
            words = await c.snapshot()
            assert words[32] == 9 and words[80:82] == [0, 0] and words[82:84] == NAN
            assert not words[3] & (1 << 10)

    run(body())


def test_a_failed_health_check_keeps_its_figures_on_the_plc() -> None:
    """Job 5 failing with 420: the record keeps the figures (``health``) from the failure's
    details, so the tool-health block and b10 show them beside RESULT_CODE 420."""
    from pivotd.errors import ToolOutOfSpecification

    from .plc_support import JobFactory

    health = {"tip_radius_um": 500.0, "stem_angle_deg": 0.3,
              "verdict": {"in_spec": False, "code": 420, "out_bits": 4}}
    error = ToolOutOfSpecification("verify-health: tool out of specification: stem angle",
                                   details={"passed": False, "health": health})
    store = FakeStore()

    async def body() -> None:
        async with cell(factory=JobFactory(error=error), store=store) as c:
            await c.send(1)  # Reset
            await c.wait_state(4)
            await c.send(2, job=5, tool=1)
            await c.wait_state(9)  # Aborted
            words = await c.snapshot()
            assert words[33] == 420 and words[80:82] == [420, 4]
            assert words[94:96] == f32(0.3)
            assert words[3] & (1 << 10)
            assert store.records[-1]["health"]["change_since_first"] is None

    run(body())


def test_docs_status_bits_are_the_code_table() -> None:
    """docs/plc-register-map.md's STATUS_BITS table row by row against STATUS_BIT_TABLE, and
    the documented bit numbers written out (b10 tool out of spec, b11 disk low: MAP_VERSION
    3)."""
    text = DOC.read_text(encoding="utf-8")
    start = text.index("| bit | value | name | set while |")
    rows = []
    for line in text[start:].splitlines()[2:]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip("|").split("|")])
    expected = [[f"b{bit}", str(1 << bit), name, meaning]
                for bit, name, meaning in reg.STATUS_BIT_TABLE]
    assert rows == expected
    assert (reg.Bit.RESULT_VALID, reg.Bit.TOOL_OUT_OF_SPEC, reg.Bit.DISK_LOW) == (9, 10, 11)
