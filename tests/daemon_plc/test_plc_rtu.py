"""The RTU slave's own framing with the shared PDU handling: raw RTU frames over the
``socket://`` line (CRC computed here by the textbook bit loop, not pivotd's)."""

from __future__ import annotations

import asyncio
import socket
import struct

from pivotd.daemon.core import DaemonCore
from pivotd.plc.server import PlcServer, SerialSettings

from .plc_support import FakeStore, JobFactory, run


def crc(data: bytes) -> bytes:
    value = 0xFFFF
    for byte in data:
        value ^= byte
        for _ in range(8):
            value = (value >> 1) ^ 0xA001 if value & 1 else value >> 1
    return struct.pack("<H", value)


def frame(unit: int, pdu: bytes) -> bytes:
    body = bytes([unit]) + pdu
    return body + crc(body)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_rtu_frames_function_codes_and_noise() -> None:
    async def body() -> None:
        port = free_port()
        core = DaemonCore(JobFactory(), tool_ids=[1], result_store=FakeStore())
        await core.start()
        server = PlcServer(core, port=0,
                           serial=SerialSettings(port=f"socket://127.0.0.1:{port}", device_id=5))
        await server.start()
        try:
            reader, writer = await asyncio.open_connection("127.0.0.1", port)

            async def ask(data: bytes, expect: int) -> bytes:
                writer.write(data)
                await writer.drain()
                return await asyncio.wait_for(reader.readexactly(expect), 2.0)

            # FC3 of TEST_FLOAT: 5 03 04 47F1 2000 crc
            answer = await ask(frame(5, struct.pack(">BHH", 3, 14, 2)), 9)
            assert answer == frame(5, bytes.fromhex("03 04 47F1 2000".replace(" ", "")))
            # FC22 (mask write) and FC8 answer exception 01; nothing written
            answer = await ask(frame(5, bytes.fromhex("16001100000002")), 5)
            assert answer == frame(5, bytes([0x96, 1]))
            answer = await ask(frame(5, bytes.fromhex("0800000000")), 5)
            assert answer == frame(5, bytes([0x88, 1]))
            # two requests in one write (length from the function code), FC16 then FC3
            both = frame(5, struct.pack(">BHHBH", 16, 16, 1, 2, 4242)) + \
                frame(5, struct.pack(">BHH", 3, 16, 1))
            answer = await ask(both, 8 + 7)
            assert answer[:8] == frame(5, struct.pack(">BHH", 16, 16, 1))
            assert answer[8:] == frame(5, bytes([3, 2]) + struct.pack(">H", 4242))
            assert core.image[16] == 4242
            # another slave's request and a broadcast: silence; a bad CRC: dropped, then the
            # line is in step again after the silence
            writer.write(frame(6, struct.pack(">BHH", 3, 0, 1)))
            writer.write(frame(0, struct.pack(">BHH", 6, 16, 1)))
            bad = bytearray(frame(5, struct.pack(">BHH", 6, 16, 99)))
            bad[-1] ^= 0xFF
            writer.write(bytes(bad))
            await writer.drain()
            await asyncio.sleep(0.3)
            assert core.image[16] == 4242
            answer = await ask(frame(5, struct.pack(">BHH", 3, 0, 1)), 7)
            assert answer == frame(5, bytes([3, 2, 0, 3]))
            writer.close()
        finally:
            await server.stop()
            await core.shutdown()

    run(body())


def test_rtu_slave_on_a_pty_with_mbpoll_and_pymodbus() -> None:
    """The serial-device path (pyserial + the event loop's reader) through a socat pty pair:
    pymodbus' RTU client and mbpoll as the PLC."""
    import shutil
    import subprocess

    from pymodbus.client import AsyncModbusSerialClient
    from pymodbus.framer import FramerType

    from tests.robot.robot_support import socat_pair

    async def body(pty_a: str, pty_b: str) -> None:
        core = DaemonCore(JobFactory(), tool_ids=[1], result_store=FakeStore())
        await core.start()
        server = PlcServer(core, port=0, serial=SerialSettings(port=pty_b, device_id=2,
                                                                baudrate=115200))
        await server.start()
        client = AsyncModbusSerialClient(pty_a, framer=FramerType.RTU, baudrate=115200,
                                         timeout=1, retries=0)
        try:
            assert await client.connect()
            rr = await client.read_holding_registers(0, count=16, device_id=2)
            assert rr.registers[0] == 3 and rr.registers[14:16] == [0x47F1, 0x2000]
            rr = await client.write_registers(17, [1, 1, 0, 0], device_id=2)
            assert not rr.isError()
            assert await core.wait_state(4, timeout=2) == 4
            rr = await client.write_register(3, 1, device_id=2)
            assert rr.isError() and rr.exception_code == 2
            client.close()
            mbpoll = shutil.which("mbpoll")
            assert mbpoll, "mbpoll is required (apt-get install -y mbpoll)"
            done = await asyncio.to_thread(
                subprocess.run, [mbpoll, "-m", "rtu", "-b", "115200", "-P", "none", "-a", "2",
                                 "-t", "4:float", "-B", "-0", "-r", "14", "-c", "1", "-1",
                                 pty_a], capture_output=True, text=True, timeout=10)
            assert done.returncode == 0, done.stdout + done.stderr
            assert "[14]: \t123456" in done.stdout
        finally:
            client.close()
            await server.stop()
            await core.shutdown()

    with socat_pair() as pair:
        run(body(pair.a, pair.b))
