"""The server on the byte stream: pipelined, coalesced and fragmented frames, malformed headers,
function codes, unit ids, connection limits and timeouts (raw sockets, hand-built frames)."""

from __future__ import annotations

import asyncio
import logging
import time

import pytest

from pivotd.plc.server import MAX_PENDING_REQUESTS, PlcServer, ServerLimits

from .plc_support import FakeStore, JobFactory, cell, run
from .raw import RawClient, adu, fc3, fc4, fc6, fc16, fc23, read_words


def test_two_requests_in_one_segment_are_both_answered_in_order() -> None:
    async def body() -> None:
        async with cell() as c:
            raw = await RawClient.connect(c.server.port)
            for _ in range(50):
                await raw.send(adu(1, fc3(0, 1)) + adu(2, fc3(14, 2)))
                assert await raw.answer() == (1, 1, bytes([3, 2, 0, 3]))
                tid, _, pdu = await raw.answer()
                assert tid == 2 and read_words(pdu) == [0x47F1, 0x2000]
            raw.close()

    run(body())


def test_read_read_write_in_one_write_applies_the_write_once() -> None:
    async def body() -> None:
        async with cell() as c:
            raw = await RawClient.connect(c.server.port)
            for i in range(1, 101):
                await raw.send(adu(3 * i, fc3(0, 2)) + adu(3 * i + 1, fc3(16, 1))
                               + adu(3 * i + 2, fc6(16, i)))
                answers = [await raw.answer() for _ in range(3)]
                assert [a[0] for a in answers] == [3 * i, 3 * i + 1, 3 * i + 2]
                assert answers[2][2] == fc6(16, i)  # FC6 echoes the request
                assert c.core.image[16] == i
            raw.close()

    run(body())


def test_fragmented_byte_by_byte_and_coalesced_with_the_next() -> None:
    async def body() -> None:
        async with cell() as c:
            raw = await RawClient.connect(c.server.port)
            stream = adu(0xFFFF, fc3(0, 16)) + adu(0, fc16(16, [5])) + adu(77, fc4(14, 2))
            for byte in stream:
                await raw.send(bytes([byte]))
            tid, _, pdu = await raw.answer()
            assert tid == 0xFFFF and len(read_words(pdu)) == 16
            assert await raw.answer() == (0, 1, bytes([16, 0, 16, 0, 1]))
            tid, _, pdu = await raw.answer()
            assert tid == 77 and read_words(pdu) == [0x47F1, 0x2000]
            assert c.core.image[16] == 5
            raw.close()

    run(body())


def test_many_pipelined_requests_beyond_the_queue_depth() -> None:
    """More requests than MAX_PENDING_REQUESTS in one write: all answered (backpressure)."""

    async def body() -> None:
        async with cell() as c:
            raw = await RawClient.connect(c.server.port)
            n = MAX_PENDING_REQUESTS * 20
            await raw.send(b"".join(adu(i, fc3(0, 125 if i % 2 else 1)) for i in range(n)))
            tids = [(await raw.answer())[0] for _ in range(n)]
            assert tids == list(range(n))
            raw.close()

    run(body())


SERVED = {3, 4, 6, 16, 23}


def test_every_other_function_code_answers_exception_01_and_changes_nothing() -> None:
    async def body() -> None:
        async with cell() as c:
            raw = await RawClient.connect(c.server.port)
            before = c.core.image.read(2, 75)
            # FC22 mask write to 17-20 (and-mask 0, or-mask 2: CMD_CODE Start) and friends
            payloads = {fc: bytes([fc]) + bytes.fromhex("0011000000020000") for fc in range(256)
                        if fc not in SERVED}
            await raw.send(b"".join(adu(fc, p) for fc, p in payloads.items()))
            for fc in payloads:
                assert await raw.answer() == (fc, 1, bytes([fc | 0x80, 1])), fc
            # FC8 sub-function 4 (force listen-only) is refused too and the server still talks
            await raw.send(adu(500, bytes.fromhex("0800040000")) + adu(501, fc3(0, 1)))
            assert await raw.answer() == (500, 1, bytes([0x88, 1]))
            assert (await raw.answer())[0] == 501
            assert c.core.image.read(2, 75)[:1] == before[:1] == [2]  # still Stopped
            after = c.core.image.read(2, 75)
            assert after[2:] == before[2:]  # nothing but the heartbeat moved
            raw.close()

    run(body())


def test_request_checks_answer_03_or_02_with_their_own_id() -> None:
    async def body() -> None:
        async with cell() as c:
            raw = await RawClient.connect(c.server.port)
            cases = [
                (fc3(0, 0), bytes([0x83, 3])),  # quantity 0
                (fc3(0, 126), bytes([0x83, 3])),  # quantity above 125
                (fc3(70, 8), bytes([0x83, 2])),  # past 76
                (fc3(0, 1) + b"\x00", bytes([0x83, 3])),  # one byte too long
                (fc6(15, 1), bytes([0x86, 2])),  # read-only
                (fc16(20, [0, 0]), bytes([0x90, 2])),  # 20-21: past the writable block
                (bytes.fromhex("100011000204000100"), bytes([0x90, 3])),  # a data byte short
                (bytes.fromhex("1000110002030001"), bytes([0x90, 3])),  # byte count 3
                (fc23(0, 126, 16, [1]), bytes([0x97, 3])),
                (fc16(17, [77, 1, 0, 0]), bytes([0x90, 3])),  # unknown command code
            ]
            await raw.send(b"".join(adu(100 + i, pdu) for i, (pdu, _) in enumerate(cases)))
            for i, (_, expected) in enumerate(cases):
                assert await raw.answer() == (100 + i, 1, expected), i
            assert c.core.image.read(16, 5) == [0] * 5  # nothing written
            # FC23: write then read, in one transaction
            await raw.send(adu(9, fc23(16, 1, 16, [4321])))
            tid, _, pdu = await raw.answer()
            assert tid == 9 and read_words(pdu) == [4321]
            raw.close()

    run(body())


@pytest.mark.parametrize("header", [
    "0001 0001 0006 01",  # protocol id 1
    "0001 0000 0000 01",  # length 0
    "0001 0000 0001 01",  # length 1
    "0001 0000 00ff 01",  # length 255: a 261-byte frame
    "0001 0000 ffff 01",  # length 65535
])
def test_malformed_header_closes_after_answering_what_came_before(
        header: str, caplog: pytest.LogCaptureFixture) -> None:
    async def body() -> None:
        async with cell() as c:
            raw = await RawClient.connect(c.server.port)
            with caplog.at_level(logging.WARNING, logger="pivotd.plc.server"):
                await raw.send(adu(7, fc3(0, 1)) + bytes.fromhex(header.replace(" ", ""))
                               + b"\x03\x00\x00\x00\x01" * 3)
                assert (await raw.answer())[0] == 7
                assert await raw.closed()
            warnings = [r for r in caplog.records if "not Modbus TCP" in r.getMessage()]
            assert len(warnings) == 1 and "127.0.0.1" in warnings[0].getMessage()
            # the server still serves others
            other = await RawClient.connect(c.server.port)
            await other.send(adu(8, fc3(0, 1)))
            assert (await other.answer())[0] == 8
            other.close()

    run(body())


def test_largest_frames_260_bytes() -> None:
    async def body() -> None:
        async with cell() as c:
            raw = await RawClient.connect(c.server.port)
            big = fc16(16, [0] * 123)  # 252-byte PDU, 259-byte ADU: refused 02 (16-138)
            assert len(adu(1, big)) == 259
            padded = fc16(16, [1]) + bytes(253 - 8)  # 253-byte PDU, 260-byte ADU: 03
            assert len(adu(2, padded)) == 260
            await raw.send(adu(1, big) + adu(2, padded) + adu(3, fc3(0, 125)))
            assert await raw.answer() == (1, 1, bytes([0x90, 2]))
            assert await raw.answer() == (2, 1, bytes([0x90, 3]))
            tid, _, pdu = await raw.answer()
            assert tid == 3 and pdu == bytes([0x83, 2])  # 0-124 is past 76
            raw.close()

    run(body())


def test_unit_id_policy() -> None:
    async def body() -> None:
        core_store = FakeStore()
        from pivotd.daemon.core import DaemonCore

        core = DaemonCore(JobFactory(), tool_ids=[1], result_store=core_store)
        await core.start()
        server = PlcServer(core, port=0, unit_ids="device_id", device_id=7)
        await server.start()
        try:
            raw = await RawClient.connect(server.port)
            await raw.send(adu(1, fc3(0, 1), unit=7) + adu(2, fc6(16, 9), unit=1)
                           + adu(3, fc3(16, 1), unit=7))
            assert await raw.answer() == (1, 7, bytes([3, 2, 0, 3]))
            assert await raw.answer() == (2, 1, bytes([0x86, 0x0B]))
            assert await raw.answer() == (3, 7, bytes([3, 2, 0, 0]))  # the write was refused
            raw.close()
        finally:
            await server.stop()
            await core.shutdown()

    run(body())


def test_connection_caps_refuse_the_newest(caplog: pytest.LogCaptureFixture) -> None:
    async def body() -> None:
        async with cell(limits=ServerLimits(max_connections=6,
                                            max_connections_per_address=2)) as c:
            # the fixture's own client holds one slot of 127.0.0.1
            with caplog.at_level(logging.WARNING, logger="pivotd.plc.server"):
                ok = await RawClient.connect(c.server.port)
                refused = [await RawClient.connect(c.server.port) for _ in range(3)]
                for r in refused:
                    assert await r.closed()
            refusals = [r for r in caplog.records if "refused connection" in r.getMessage()]
            assert len(refusals) == 1  # once per address and minute
            assert "max_connections_per_address (2)" in refusals[0].getMessage()
            await ok.send(adu(1, fc3(0, 1)))
            assert (await ok.answer())[0] == 1
            # other loopback addresses have slots of their own, up to 6 in all
            others = [await RawClient.connect(c.server.port, source=f"127.0.0.{k}")
                      for k in (2, 3, 4, 5)]
            for o in others:
                assert not await o.closed(0.1)
            assert c.server.connection_count == 6
            late = await RawClient.connect(c.server.port, source="127.0.0.9")
            assert await late.closed()
            for o in [ok, late, *others, *refused]:
                o.close()

    run(body())


def test_idle_and_slow_frames_are_closed() -> None:
    async def body() -> None:
        limits = ServerLimits(idle_timeout_s=0.6, frame_timeout_s=0.3)
        async with cell(limits=limits) as c:
            idle = await RawClient.connect(c.server.port)
            slow = await RawClient.connect(c.server.port, source="127.0.0.2")
            await slow.send(adu(1, fc3(0, 1))[:5])  # half a header, then nothing
            t0 = time.monotonic()
            assert await slow.closed(2.0)
            assert 0.25 < time.monotonic() - t0 < 0.6
            # a client trickling one byte every 0.1 s never completes a frame in 0.3 s
            trickle = await RawClient.connect(c.server.port, source="127.0.0.3")
            t0 = time.monotonic()
            try:
                for byte in adu(2, fc3(0, 1))[:6]:
                    await trickle.send(bytes([byte]))
                    await asyncio.sleep(0.1)
                assert await trickle.closed(1.0)
            except ConnectionError:
                pass  # closed while it was still trickling
            assert time.monotonic() - t0 < 1.0
            assert await idle.closed(2.0)
            assert c.server.stats["timeouts"] >= 3
            for r in (idle, slow, trickle):
                r.close()

    run(body())


def test_a_client_that_never_reads_is_closed_and_others_are_served() -> None:
    async def body() -> None:
        async with cell(limits=ServerLimits(idle_timeout_s=0.5)) as c:
            hog = await RawClient.connect(c.server.port, source="127.0.0.3")
            request = adu(1, fc3(0, 76))
            hog.writer.write(request * 20000)  # ~240 kB of answers it never reads
            other = await RawClient.connect(c.server.port, source="127.0.0.2")
            for i in range(20):
                await other.send(adu(i, fc3(0, 1)))
                assert (await other.answer())[0] == i
            # the hog is closed (its answers back up past the idle timeout) while `other` is
            # still served (the fixture's own client may be idle-closed too: 0.5 s here)
            t0 = time.monotonic()
            tid = 100
            while c.server._per_address.get("127.0.0.3") and time.monotonic() - t0 < 5:
                tid += 1
                await other.send(adu(tid, fc3(0, 1)))  # served all along
                assert (await other.answer())[0] == tid
                await asyncio.sleep(0.05)
            assert not c.server._per_address.get("127.0.0.3")
            hog.writer.transport.abort()
            other.close()

    run(body())


def test_a_failure_behind_the_registers_answers_04() -> None:
    class Broken:
        def read_registers(self, address: int, count: int) -> list[int]:
            raise RuntimeError("bug")

        async def write_registers(self, address: int, values: list[int]) -> int:
            return 0

    async def body() -> None:
        server = PlcServer(Broken(), port=0)
        await server.start()
        try:
            raw = await RawClient.connect(server.port)
            await raw.send(adu(1, fc3(0, 1)) + adu(2, fc6(16, 1)))
            assert await raw.answer() == (1, 1, bytes([0x83, 4]))
            assert await raw.answer() == (2, 1, fc6(16, 1))
            raw.close()
        finally:
            await server.stop()

    run(body())
