"""Who can talk to the server and how: the allow list, mbpoll as the PLC, the RTU slave, and
20 clients polling at 20 Hz during a job."""

from __future__ import annotations

import asyncio
import re
import shutil
import socket
import statistics
import time

import pytest
from pymodbus.client import AsyncModbusSerialClient, AsyncModbusTcpClient
from pymodbus.exceptions import ModbusException
from pymodbus.framer import FramerType

from pivotd.daemon.core import DaemonCore
from pivotd.errors import PlcServerError
from pivotd.plc import registers as reg
from pivotd.plc.server import PlcServer, SerialSettings, ServerLimits

from .plc_support import TCP_MM, FakeStore, JobFactory, cell, run

MBPOLL = shutil.which("mbpoll")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def refused(port: int) -> bool:
    """True if the server drops a fresh connection without answering a valid request."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    # MBAP: tid 1, proto 0, len 6, unit 1; FC3 address 0 count 1
    writer.write(bytes.fromhex("000100000006010300000001"))
    try:
        await writer.drain()
        data = await asyncio.wait_for(reader.read(64), 2.0)
    except (ConnectionResetError, BrokenPipeError):
        data = b""
    finally:
        writer.close()
    return data == b""


def test_allow_list_refuses_other_clients_at_accept() -> None:
    async def body() -> None:
        async with cell(allow=["10.11.12.13"]) as c:
            assert await refused(c.server.port)
            client = AsyncModbusTcpClient("127.0.0.1", port=c.server.port, timeout=1,
                                          retries=0, reconnect_delay=0)
            await client.connect()
            with pytest.raises(ModbusException):
                rr = await client.read_holding_registers(0, count=1, device_id=1)
                assert rr.isError()
            client.close()
            assert c.server.connection_count == 0  # nothing left registered
        for allow in (["127.0.0.1"], ["10.0.0.1", "127.0.0.0/8"]):
            async with cell(allow=allow) as c:  # the fixture's own client must get through
                assert not await refused(c.server.port)
                assert (await c.read(0, 1)) == [3]

    run(body())


def test_bind_error_names_the_address() -> None:
    async def body() -> None:
        core = DaemonCore(JobFactory(), tool_ids=[1], result_store=FakeStore())
        first = PlcServer(core, port=0)
        await first.start()
        second = PlcServer(core, port=first.port)
        no_port = PlcServer(core, port=0, serial=SerialSettings(port="/dev/ttyPIVOTD-NONE"))
        try:
            with pytest.raises(PlcServerError) as info:
                await second.start()
            assert info.value.code == 604
            assert f"127.0.0.1:{first.port}" in str(info.value)
            with pytest.raises(PlcServerError, match="/dev/ttyPIVOTD-NONE"):
                await no_port.start()  # the TCP side is closed again
            assert no_port._listeners == [] and no_port._rtu is None
        finally:
            await second.stop()
            await first.stop()

    run(body())


def test_rtu_slave_answers_only_its_unit_id() -> None:
    async def body() -> None:
        port = free_port()
        url = f"socket://127.0.0.1:{port}"
        core = DaemonCore(JobFactory(), tool_ids=[1], result_store=FakeStore())
        await core.start()
        server = PlcServer(core, port=0, serial=SerialSettings(port=url, device_id=3))
        await server.start()
        client = AsyncModbusSerialClient(url, framer=FramerType.RTU, timeout=0.5, retries=0)
        try:
            assert await client.connect()
            rr = await client.read_holding_registers(0, count=16, device_id=3)
            assert rr.registers[0] == 3 and rr.registers[14:16] == [0x47F1, 0x2000]
            rr = await client.write_registers(17, [1, 1, 0, 0], device_id=3)
            assert not rr.isError()
            assert await core.wait_state(4, timeout=2) == 4
            rr = await client.write_registers(0, [1], device_id=3)
            assert rr.isError() and rr.exception_code == 2
            with pytest.raises(ModbusException):  # another slave's address: silence
                await client.read_holding_registers(0, count=1, device_id=4)
        finally:
            client.close()
            await core.shutdown()
            await server.stop()

    run(body())


# --- mbpoll as the PLC ------------------------------------------------------------------------
async def mbpoll(*args: str) -> tuple[int, str, str]:
    proc = await asyncio.create_subprocess_exec(
        MBPOLL, *args, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE
    )
    out, err = await asyncio.wait_for(proc.communicate(), 10)
    return proc.returncode or 0, out.decode(), err.decode()


def parse(out: str) -> dict[int, float]:
    return {int(a): float(v) for a, v in re.findall(r"^\[(\d+)\]:\s+(\S+)", out, re.M)}


@pytest.mark.slow
def test_mbpoll_as_the_plc() -> None:
    assert MBPOLL, "mbpoll is required (apt-get install -y mbpoll; .ci/run installs it)"

    async def body() -> None:
        async with cell(factory=JobFactory(step_s=0.05)) as c:
            p = str(c.server.port)
            common = ["-m", "tcp", "-p", p, "-a", "1", "-0", "-1"]
            rc, out, _ = await mbpoll(*common, "-t", "4", "-r", "0", "-c", "16", "127.0.0.1")
            status = parse(out)
            assert rc == 0 and len(status) == 16
            assert (status[0], status[2], status[14], status[15]) == (3, 2, 18417, 8192)
            rc, out, _ = await mbpoll(*common, "-t", "4:float", "-B", "-r", "14", "-c", "1",
                                      "127.0.0.1")
            assert rc == 0 and parse(out) == {14: 123456.0}
            # Reset (seq 1), then Start pivot calibration of tool 1 (seq 2): 17-20 in one FC16
            rc, out, _ = await mbpoll(*common, "-t", "4", "-r", "17", "127.0.0.1",
                                      "1", "1", "0", "0")
            assert rc == 0 and "Written 4 references" in out
            await c.wait_state(4)
            rc, out, _ = await mbpoll(*common, "-t", "4", "-r", "17", "127.0.0.1",
                                      "2", "2", "1", "1")
            assert rc == 0
            for _ in range(100):
                rc, out, _ = await mbpoll(*common, "-t", "4", "-r", "0", "-c", "16",
                                          "127.0.0.1")
                if parse(out)[5] == 2:  # DONE_SEQ == our CMD_SEQ
                    break
                await asyncio.sleep(0.05)
            status = parse(out)
            assert (status[2], status[4], status[5], status[6], status[7]) == (17, 2, 2, 0, 100)
            rc, out, _ = await mbpoll(*common, "-t", "4:float", "-B", "-r", "36", "-c", "3",
                                      "127.0.0.1")
            assert parse(out) == {36: TCP_MM[0], 38: TCP_MM[1], 40: TCP_MM[2]}
            rc, out, _ = await mbpoll(*common, "-t", "4", "-r", "32", "-c", "4", "127.0.0.1")
            assert parse(out) == {32: 2, 33: 0, 34: 1, 35: 1}
            # refused writes as mbpoll reports them
            rc, _, err = await mbpoll(*common, "-t", "4", "-r", "3", "127.0.0.1", "5")
            assert rc != 0 and "Illegal data address" in err
            rc, _, err = await mbpoll(*common, "-t", "4", "-r", "17", "127.0.0.1",
                                      "2", "3", "9", "1")
            assert rc != 0 and "Illegal data value" in err
            assert c.core.state == 17

    run(body())


# --- load -------------------------------------------------------------------------------------
async def poll_client(port: int, phase: float, until: float, latencies: list[float]) -> None:
    """One PLC polling at 20 Hz, its first poll ``phase`` periods late (PLCs are not in step)."""
    client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0)
    assert await client.connect()
    period = 1 / 20
    next_at = time.monotonic() + phase * period
    await asyncio.sleep(phase * period)
    blocks = (reg.STATUS_BLOCK, reg.RESULT_BLOCK)
    i = 0
    try:
        while time.monotonic() < until:
            address, count = blocks[i % 2]
            t0 = time.perf_counter()
            rr = await client.read_holding_registers(address, count=count, device_id=1)
            latencies.append(time.perf_counter() - t0)
            assert not rr.isError()
            i += 1
            next_at += period
            await asyncio.sleep(max(0.0, next_at - time.monotonic()))
    finally:
        client.close()


@pytest.mark.slow
def test_twenty_clients_at_20_hz_during_a_job() -> None:
    """In-process (clients share the server's event loop, so this overstates the server's own
    latency); benchmarks/plc_load.py measures with the clients in another process."""

    async def body() -> None:
        factory = JobFactory(step_s=0.15, poses=20)
        # 21 clients from one address: above the default caps (16, 4 per address)
        async with cell(factory=factory, limits=ServerLimits(32, 32)) as c:
            await c.send(1)
            await c.wait_state(4)
            seq = await c.send(2, job=1, tool=1)
            latencies: list[float] = []
            until = time.monotonic() + 2.5
            await asyncio.gather(*(poll_client(c.server.port, k / 20, until, latencies)
                                   for k in range(20)))
            await c.wait_reg(reg.DONE_SEQ, lambda v: v == seq, timeout=10)
            block = await c.read(32, 23)
            assert block[0] == seq
            assert [reg.words_to_float32(block[i:i + 2]) for i in (4, 6, 8)] == [
                reg.words_to_float32(reg.float32_to_words(v)) for v in TCP_MM
            ]
            assert len(latencies) > 20 * 20 * 2  # ~20 Hz per client for 2.5 s
            p99 = statistics.quantiles(latencies, n=100)[98]
            print(f"in-process load: {len(latencies)} reads, p99 {p99 * 1e3:.2f} ms")
            assert p99 < 0.050

    run(body())

