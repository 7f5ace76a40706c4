"""Register contents, exception codes, rejected commands and CMD_SEQ semantics over Modbus TCP."""

from __future__ import annotations

import asyncio
import math
import struct

from pivotd.plc import registers as reg

from .plc_support import FakeStore, cell, run

# STATUS bits of the test cell: simulated (b5), robot ok (b6), camera x NOT ok, camera y ok (b8)
BASE_BITS = (1 << 5) | (1 << 6) | (1 << 8)


def f32_words(value: float) -> list[int]:
    return list(struct.unpack(">HH", struct.pack(">f", value)))


STORED = {
    "seq": 41,
    "code": 0,
    "message": "ok",
    "job_id": 1,
    "job": "pivot-calibration",
    "tool_id": 2,
    "tcp_mm": [0.5, -1.0, 150.25],
    "pivot_mm": [410.0, -3.5, 290.0],
    "rms_mm": 0.02,
    "max_mm": 0.045,
    "poses_used": 24,
    "time": 1_765_000_000,
}


def test_every_register_at_start_up() -> None:
    async def body() -> None:
        older = dict(STORED, tool_id=1, seq=7, time=1_700_000_000, tcp_mm=[9.0, 9.0, 9.0])
        async with cell(store=FakeStore([older, STORED])) as c:
            words = await c.snapshot()
            assert len(words) == 77
            assert words[0] == 3  # MAP_VERSION
            assert words[2] == 2  # STATE Stopped
            assert words[3] == BASE_BITS | (1 << 9)  # + result valid (the stored result)
            assert words[4:11] == [0] * 7  # ACK, DONE, ERROR, PROGRESS, POSE, job, tool
            assert words[11:14] == [0, 0, 0]  # reserved
            assert words[14:16] == [0x47F1, 0x2000]  # TEST_FLOAT 123456.0 ABCD
            assert reg.words_to_float32(words[14:16]) == 123456.0
            assert words[16:21] == [0] * 5  # PLC-written block
            assert words[21:32] == [0] * 11  # reserved
            # result block: the newest stored record of any tool (tool 2, time 1765000000)
            assert words[32:36] == [41, 0, 2, 1]
            expected_floats = [0.5, -1.0, 150.25, 410.0, -3.5, 290.0, 0.02, 0.045]
            flat = sum((f32_words(v) for v in expected_floats), [])
            assert words[36:52] == flat
            assert words[52] == 24
            assert words[53:55] == [1_765_000_000 >> 16, 1_765_000_000 & 0xFFFF]
            # HEARTBEAT_OUT: +1 every 100 ms
            first = await c.reg(reg.HEARTBEAT_OUT)
            await asyncio.sleep(1.0)
            later = await c.reg(reg.HEARTBEAT_OUT)
            assert 8 <= later - first <= 12
            # FC4 sees the same image; past the end is 02; bit functions are 01
            rr = await c.client.read_input_registers(0, count=16, device_id=1)
            assert rr.registers[0] == 3 and rr.registers[14:16] == [0x47F1, 0x2000]
            rr = await c.client.read_holding_registers(72, count=6, device_id=1)
            assert rr.isError() and rr.exception_code == 2
            rr = await c.client.read_coils(0, count=8, device_id=1)
            assert rr.isError() and rr.exception_code == 1
            # any unit id reaches the registers over TCP
            rr = await c.client.read_holding_registers(0, count=1, device_id=255)
            assert rr.registers == [3]

    run(body())


def test_tool_id_write_selects_that_tools_last_result() -> None:
    async def body() -> None:
        tool1 = dict(STORED, tool_id=1, seq=7, time=1_700_000_000, tcp_mm=[9.0, 8.0, 7.0])
        async with cell(store=FakeStore([tool1, STORED])) as c:
            assert (await c.read(32, 4)) == [41, 0, 2, 1]
            assert await c.write(reg.TOOL_ID, [1]) == 0
            block = await c.read(32, 23)
            assert block[:4] == [7, 0, 1, 1]
            assert block[4:10] == f32_words(9.0) + f32_words(8.0) + f32_words(7.0)
            # tool 3 has no result: empty block, floats NaN, b9 off
            assert await c.write(reg.TOOL_ID, [3]) == 0
            block = await c.read(32, 23)
            assert block[:4] == [0, 0, 0, 0]
            assert math.isnan(reg.words_to_float32(block[4:6]))
            assert (await c.reg(reg.STATUS_BITS)) & (1 << 9) == 0

    run(body())


def test_bad_writes_answer_02_and_03_and_change_nothing() -> None:
    async def body() -> None:
        async with cell() as c:
            await c.send(1)  # Reset -> Idle, so a Start would be allowed
            await c.wait_state(4)
            before = await c.snapshot()
            cases_02 = [(0, [1]), (3, [0]), (15, [1, 1]), (20, [1, 1]), (21, [5]), (32, [1]),
                        (54, [1]), (10, list(range(11)))]
            cases_03 = [
                (17, [6, 9, 1, 1]),  # Suspend: not offered
                (17, [10, 9, 1, 1]),  # unknown command
                (17, [2, 9, 5, 1]),  # unknown job
                (17, [2, 9, 1, 4]),  # unknown tool
                (17, [2, 9, 0, 1]),  # Start without a job
                (17, [2, 9, 1, 0]),  # Start without a tool
                (19, [7]),  # unknown job, no command
                (20, [99]),  # unknown tool, no command
                (17, [0, 9, 1, 1]),  # a new CMD_SEQ with CMD_CODE 0
            ]
            for address, values in cases_02:
                assert await c.write(address, values) == 2, (address, values)
            for address, values in cases_03:
                assert await c.write(address, values) == 3, (address, values)
            rr = await c.client.write_register(17, 12, device_id=1)  # FC6 too
            assert rr.isError() and rr.exception_code == 3
            after = await c.snapshot()
            before[1] = after[1] = 0  # HEARTBEAT_OUT moves on its own
            assert after == before
            assert after[2] == 4 and after[4] == 1  # still Idle, ACK_SEQ of the Reset
            assert c.core.state == 4

    run(body())


def test_command_not_allowed_is_acknowledged_with_602() -> None:
    async def body() -> None:
        async with cell() as c:
            seq = await c.send(2, job=1, tool=1)  # Start in Stopped
            words = await c.read(0, 8)
            assert words[2] == 2  # still Stopped
            assert words[4] == seq  # acknowledged
            assert words[6] == 602
            assert words[3] == BASE_BITS | (1 << 3) | (1 << 4)  # error + cmd rejected
            seq = await c.send(1)  # Reset is allowed: clears the reject bit and 602
            await c.wait_state(4)
            words = await c.read(0, 8)
            assert words[4] == seq and words[6] == 0
            assert words[3] == BASE_BITS | (1 << 0)  # ready
            await c.send(1)  # Reset in Idle: rejected again
            assert (await c.reg(reg.ERROR_CODE)) == 602
            assert c.core.state == 4

    run(body())


def test_same_cmd_seq_is_a_no_op() -> None:
    async def body() -> None:
        states: list[tuple[int, int]] = []
        async with cell(on_state=lambda old, new: states.append((int(old), int(new)))) as c:
            await c.send(1, seq=5)
            await c.wait_state(4)
            assert states == [(2, 15), (15, 4)]
            # the same CMD_SEQ again: nothing happens, even with another command code
            assert await c.write(17, [1, 5, 0, 0]) == 0
            assert await c.write(17, [2, 5, 1, 1]) == 0
            rr = await c.client.write_register(18, 5, device_id=1)
            assert not rr.isError()
            await asyncio.sleep(0.2)
            assert states == [(2, 15), (15, 4)]
            words = await c.read(0, 8)
            assert words[2] == 4 and words[4] == 5 and words[6] == 0
            # a new value is a new command; a bare FC6 to CMD_SEQ uses the held CMD_CODE/JOB/TOOL
            assert await c.write(17, [3, 5, 0, 0]) == 0  # stage Stop, same seq: nothing yet
            assert c.core.state == 4
            rr = await c.client.write_register(18, 6, device_id=1)
            assert not rr.isError()
            await c.wait_state(2)
            assert (await c.reg(reg.ACK_SEQ)) == 6
            assert states[-2:] == [(4, 7), (7, 2)]

    run(body())


def test_heartbeat_in_is_writable_alone() -> None:
    async def body() -> None:
        async with cell() as c:
            assert await c.write(reg.HEARTBEAT_IN, [77]) == 0
            assert (await c.read(16, 5)) == [77, 0, 0, 0, 0]
            assert c.core.state == 2

    run(body())


def test_fc23_read_write_multiple_takes_a_command_and_reads_back() -> None:
    async def body() -> None:
        async with cell() as c:
            rr = await c.client.readwrite_registers(
                read_address=0, read_count=8, write_address=16, values=[9, 1, 1, 0, 0],
                device_id=1,
            )
            assert not rr.isError()
            # the read part sees the command already acknowledged: Resetting, ACK_SEQ 1
            assert rr.registers[2] == 15 and rr.registers[4] == 1
            await c.wait_state(4)
            assert (await c.read(16, 5)) == [9, 1, 1, 0, 0]
            rr = await c.client.readwrite_registers(
                read_address=0, read_count=1, write_address=14, values=[0], device_id=1
            )
            assert rr.isError() and rr.exception_code == 2

    run(body())
