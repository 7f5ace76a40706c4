"""The one register table against docs/plc-register-map.md, and the raw words of the documented
map (numbers written out here from the docs, not taken from the table, so that a change of the
table that the docs do not follow fails)."""

from __future__ import annotations

import math
import re
import struct
from pathlib import Path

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
    "LAST_GOOD_U95_MM": 73, "LAST_GOOD_TIME": 75,
}


def test_addresses_and_blocks_are_the_documented_ones() -> None:
    assert reg.ADDRESS == DOCUMENTED
    assert reg.MAP_VERSION_VALUE == 3
    assert reg.REGISTER_COUNT == 77
    assert (reg.WRITABLE.start, reg.WRITABLE.stop) == (16, 21)
    assert reg.STATUS_BLOCK == (0, 16)
    assert reg.RESULT_BLOCK == (32, 31)
    assert reg.LAST_GOOD_BLOCK == (64, 13)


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


def test_docs_status_bits_are_the_code_table() -> None:
    """docs/plc-register-map.md's STATUS_BITS table row by row against STATUS_BIT_TABLE, and
    the documented bit numbers written out (b10 disk low: MAP_VERSION 3)."""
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
    assert (reg.Bit.RESULT_VALID, reg.Bit.DISK_LOW) == (9, 10)
