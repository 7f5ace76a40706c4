"""Register-level tests of the simulated controller's Modbus server (raw pymodbus client):
every register read and written, exception codes 02 and 03, the state unchanged on refused
writes, the sequence handshake, motion timing under time_scale, RTU through socat, mbpoll."""

from __future__ import annotations

import asyncio
import contextlib
import shutil
import struct
import subprocess
from collections.abc import AsyncIterator
from typing import Any

import pytest
from pymodbus.client import AsyncModbusSerialClient, AsyncModbusTcpClient

from pivotd.drivers.robot.modbus import ModbusTcpRobot
from pivotd.drivers.robot.register_map import (
    COMMAND_REGISTERS,
    DEFAULT_REGISTER_MAP,
    MAP_VERSION,
    STATUS_REGISTERS,
    register_map_from_config,
)
from pivotd.drivers.sim.clock import SimClock
from pivotd.drivers.sim.controller import SimRobotController
from pivotd.drivers.sim.robot_server import start_rtu, start_tcp
from pivotd.joints import Joints

from .robot_support import TIME_SCALE, controller_settings, run, socat_pair

M = DEFAULT_REGISTER_MAP


def f32(value: float) -> list[int]:
    """ABCD registers of a float32."""
    hi, lo = struct.unpack(">HH", struct.pack(">f", value))
    return [hi, lo]


def from_f32(regs: list[int]) -> float:
    return struct.unpack(">f", struct.pack(">HH", *regs))[0]


def move_block(target: Joints, speed: float, command: int, seq: int) -> list[int]:
    regs: list[int] = []
    for v in target.as_array():
        regs += f32(float(v))
    return regs + f32(speed) + [command, seq]


@contextlib.asynccontextmanager
async def served(time_scale: float = TIME_SCALE, **settings: Any
                 ) -> AsyncIterator[tuple[SimRobotController, AsyncModbusTcpClient, Any]]:
    # a client of the raw registers without the ownership lease (tested on its own below)
    settings.setdefault("lease_required", False)
    controller = SimRobotController(controller_settings(**settings), SimClock(time_scale))
    endpoint = await start_tcp(controller, "127.0.0.1", 0)
    client = AsyncModbusTcpClient("127.0.0.1", port=endpoint.port, timeout=1, retries=0)
    try:
        assert await client.connect()
        yield controller, client, endpoint
    finally:
        client.close()
        await endpoint.stop()


async def status_block(client: Any) -> list[int]:
    rr = await client.read_holding_registers(0, count=20, device_id=1)
    assert not rr.isError(), rr
    return list(rr.registers)


def test_port_zero_reports_the_bound_port_and_stop_frees_it() -> None:
    async def body() -> None:
        controller = SimRobotController(controller_settings(lease_required=False))
        endpoint = await start_tcp(controller, "127.0.0.1", 0)
        assert endpoint.port > 0 and endpoint.host == "127.0.0.1"
        assert f"127.0.0.1:{endpoint.port}" in endpoint.describe()
        await endpoint.stop()
        await endpoint.stop()  # twice is fine
        client = AsyncModbusTcpClient("127.0.0.1", port=endpoint.port, timeout=0.5, retries=0,
                                      reconnect_delay=0)
        assert not await client.connect()
        client.close()

    run(body())


def test_read_every_status_register() -> None:
    async def body() -> None:
        home = Joints(1.25, -2.5, 3.75, 45.0, 10.5)
        async with served(home=home) as (controller, client, _):
            regs = await status_block(client)
            assert regs[0] == MAP_VERSION == 0x0102
            assert regs[2] == 0b101  # ready, in position
            assert regs[3:8] == [0, 0, 0, 0, 0]  # ack, done, fault, reject, moves
            assert regs[8:10] == [0x47F1, 0x2000]  # TEST_FLOAT 123456.0 in ABCD
            actual = [from_f32(regs[i:i + 2]) for i in range(10, 20, 2)]
            assert actual == pytest.approx(list(home.as_array()), abs=1e-5)
            # heartbeat counts 10 per simulated second
            await asyncio.sleep(0.5 / TIME_SCALE * 4)
            later = await status_block(client)
            assert later[1] > regs[1]
            # function 04 reads the same table
            rr = await client.read_input_registers(0, count=20, device_id=1)
            assert rr.registers[0] == MAP_VERSION and rr.registers[8:10] == [0x47F1, 0x2000]
            # every register alone, at its own address
            for name in STATUS_REGISTERS + COMMAND_REGISTERS:
                spec = M.spec(name)
                rr = await client.read_holding_registers(spec.address, count=spec.count,
                                                         device_id=1)
                assert not rr.isError(), name

    run(body())


def test_write_and_read_back_every_command_register() -> None:
    async def body() -> None:
        async with served() as (controller, client, _):
            target = Joints(10.0, 20.0, -30.0, 90.0, 45.0)
            for axis, value in zip(("x", "y", "z", "azimuth", "tilt"), target.as_array(),
                                   strict=True):
                spec = M.spec(f"target_{axis}")
                rr = await client.write_registers(spec.address, f32(float(value)), device_id=1)
                assert not rr.isError()
            rr = await client.write_registers(42, f32(0.25), device_id=1)
            assert not rr.isError()
            for address, value in ((44, 2), (46, 777)):
                assert not (await client.write_register(address, value, device_id=1)).isError()
            rr = await client.read_holding_registers(32, count=15, device_id=1)
            regs = rr.registers
            assert [from_f32(regs[i:i + 2]) for i in range(0, 10, 2)] == list(target.as_array())
            assert from_f32(regs[10:12]) == 0.25
            assert regs[12:15] == [2, 0, 777]
            snap = controller.snapshot()
            assert snap.target == target and snap.speed == 0.25 and snap.heartbeat_in == 777
            assert controller.moves_accepted == 0  # no SEQ change: nothing ran

    run(body())


def test_exception_02_for_read_only_and_undefined_registers() -> None:
    async def body() -> None:
        async with served() as (controller, client, _):
            before = controller.snapshot()
            for address in range(0, 26):
                rr = await client.write_register(address, 1, device_id=1)
                assert rr.isError() and rr.exception_code == 2, address
            # a block write that overlaps the status group is refused whole
            rr = await client.write_registers(18, [0, 0] + f32(1.0), device_id=1)
            assert rr.isError() and rr.exception_code == 2
            for address, count in ((26, 1), (31, 1), (51, 1), (100, 2), (20, 10), (45, 10)):
                rr = await client.read_holding_registers(address, count=count, device_id=1)
                assert rr.isError() and rr.exception_code == 2, (address, count)
            rr = await client.write_register(51, 1, device_id=1)
            assert rr.isError() and rr.exception_code == 2
            assert controller.writes_received == 0  # refused before reaching the controller
            after = controller.snapshot()
            assert after.reported == before.reported and after.target == before.target

    run(body())


def test_exception_03_and_state_unchanged_on_refused_writes() -> None:
    async def body() -> None:
        async with served() as (controller, client, _):
            good = move_block(Joints(5, 5, 5, 5, 5), 0.5, 0, 0)
            assert not (await client.write_registers(32, good, device_id=1)).isError()
            before = controller.snapshot()
            image_before = (await client.read_holding_registers(32, count=15, device_id=1)
                            ).registers
            bad_writes = [
                (32, f32(200.5)),  # x above +200
                (40, f32(61.5)),  # tilt above 61
                (38, f32(-360.5)),  # azimuth below -360
                (34, f32(float("nan"))),
                (36, f32(float("inf"))),
                (42, f32(0.0)),  # speed must be > 0
                (42, f32(1.01)),
                (44, [9]),  # unknown command
                # the whole request is refused when one value is bad, even with a new SEQ
                (32, move_block(Joints(5, 5, 500, 5, 5), 1.0, 1, 1)),
            ]
            for address, regs in bad_writes:
                rr = await client.write_registers(address, regs, device_id=1)
                assert rr.isError() and rr.exception_code == 3, (address, regs)
            after = controller.snapshot()
            assert (after.target, after.speed, after.command, after.cmd_seq) == (
                before.target, before.speed, before.command, before.cmd_seq)
            assert after.reported == before.reported and after.ack_seq == 0
            assert controller.moves_accepted == 0
            assert controller.writes_refused == len(bad_writes)
            image_after = (await client.read_holding_registers(32, count=15, device_id=1)
                           ).registers
            assert image_after == image_before

    run(body())


def test_sequence_handshake_and_motion_timing() -> None:
    async def body() -> None:
        # x 20 mm at 50 mm/s, 200 mm/s^2: 0.65 s, then 0.2 s settle. Time scale 10: a poll
        # that comes 10 ms late (a busy CI core) is 0.1 s simulated.
        async with served(time_scale=10.0, settle_s=0.2) as (controller, client, _):
            clock = controller.clock
            # The server answers at some instant between before and after each request, so
            # each event is bracketed by the simulated times around the reads that saw it.
            w0 = clock.now()
            rr = await client.write_registers(32, move_block(Joints(20, 0, 0, 0, 0), 1.0, 1, 1),
                                              device_id=1)
            w1 = clock.now()
            assert not rr.isError()
            reads: list[tuple[float, float, list[int]]] = []
            while not reads or reads[-1][2][4] != 1:
                t0 = clock.now()
                regs = await status_block(client)
                reads.append((t0, clock.now(), regs))
                assert t0 - w0 < 5.0
                await asyncio.sleep(0.002)
            first = reads[0][2]
            assert first[3] == 1 and first[4] == 0  # acknowledged, not done
            assert first[2] & 0b10 and not first[2] & 0b100  # moving, not in position
            xs = [from_f32(r[2][10:12]) for r in reads]
            assert any(0.5 < x < 19.5 for x in xs)  # actual joints change during the move
            assert all(b >= a - 1e-4 for a, b in zip(xs, xs[1:], strict=False))  # monotone
            moving = [r for r in reads if r[2][2] & 0b10]
            still = [r for r in reads if not r[2][2] & 0b10]
            not_done = [r for r in reads if r[2][4] != 1]
            done = [r for r in reads if r[2][4] == 1]
            assert all(r[2][2] & 0b100 for r in done)  # in position together with DONE_SEQ
            assert not any(r[2][2] & 0b100 for r in not_done)
            # arrival 0.65 s after the write
            assert still[0][1] - w0 >= 0.65 and moving[-1][0] - w1 <= 0.65
            # in position only after the 0.2 s settle, and not much later
            assert done[0][1] >= moving[-1][0] + 0.2
            assert not_done[-1][0] <= still[0][1] + 0.2
            regs = reads[-1][2]
            assert from_f32(regs[10:12]) == pytest.approx(20.0, abs=0.006)
            # the same SEQ again (a re-sent write) does not start another move
            rr = await client.write_registers(32, move_block(Joints(-20, 0, 0, 0, 0), 1.0, 1, 1),
                                              device_id=1)
            assert not rr.isError()
            await asyncio.sleep(0.03)
            regs = await status_block(client)
            assert regs[7] == 1 and from_f32(regs[10:12]) == pytest.approx(20.0, abs=0.006)
            # a new SEQ does
            rr = await client.write_registers(44, [1, 2], device_id=1)
            assert not rr.isError()
            regs = await status_block(client)
            assert regs[3] == 2 and regs[7] == 2 and regs[2] & 0b10
            # STOP (new SEQ) halts; DONE_SEQ = its SEQ, the move never reports done
            assert not (await client.write_registers(44, [2, 3], device_id=1)).isError()
            regs = await status_block(client)
            assert regs[3] == 3 and regs[4] == 3 and not regs[2] & 0b110

    run(body())


def test_rejected_move_while_faulted_and_reset() -> None:
    async def body() -> None:
        async with served() as (controller, client, _):
            controller.trigger_fault(99)
            regs = await status_block(client)
            assert regs[2] & 0b1000 and not regs[2] & 0b1 and regs[5] == 99
            await client.write_registers(32, move_block(Joints(1, 0, 0, 0, 0), 1.0, 1, 1),
                                         device_id=1)
            regs = await status_block(client)
            assert regs[3] == 1 and regs[2] & 0b100000 and regs[6] == 1  # rejected: fault
            assert controller.moves_accepted == 0
            await client.write_registers(44, [3, 2], device_id=1)  # RESET_FAULT
            regs = await status_block(client)
            assert regs[4] == 2 and regs[5] == 0 and regs[2] & 0b1 and not regs[2] & 0b101000
            controller.trigger_estop()
            regs = await status_block(client)
            assert regs[2] & 0b10000 and regs[5] == 1  # e-stop reports fault code 1
            await client.write_registers(44, [1, 3], device_id=1)
            regs = await status_block(client)
            assert regs[6] == 2  # rejected: e-stop

    run(body())


def test_custom_register_map_served_and_driven() -> None:
    """Another controller's layout (CDAB, int32 encoder counts, moved command block) works
    end to end when server and driver share the overrides."""
    overrides = {
        "word_order": "little",
        "actual_x": {"address": 200, "datatype": "int32", "scale": 0.0001},
        "target_x": {"address": 300}, "target_y": {"address": 302}, "target_z": {"address": 304},
        "target_azimuth": {"address": 306}, "target_tilt": {"address": 308},
        "speed": {"address": 310}, "command": {"address": 312}, "seq": {"address": 313},
        "heartbeat_in": {"address": 314},
        "max_read_gap": 0, "cmd_move": 10, "bit_in_position": 7,
    }
    rmap = register_map_from_config(overrides)

    async def body() -> None:
        controller = SimRobotController(controller_settings(lease_required=False),
                                        SimClock(TIME_SCALE))
        endpoint = await start_tcp(controller, "127.0.0.1", 0, register_map=rmap)
        robot = ModbusTcpRobot.from_config(
            "robot", {"host": "127.0.0.1", "port": endpoint.port, "register_map": overrides})
        try:
            await robot.connect()  # verifies TEST_FLOAT in CDAB
            actual = await robot.move_to(Joints(12.3456, 1, 2, 3, 4), timeout_s=5.0)
            assert actual.x == pytest.approx(12.3456, abs=0.006)
            client = AsyncModbusTcpClient("127.0.0.1", port=endpoint.port, timeout=1, retries=0)
            await client.connect()
            rr = await client.read_holding_registers(8, count=2, device_id=1)
            assert rr.registers == [0x2000, 0x47F1]  # CDAB
            rr = await client.read_holding_registers(200, count=2, device_id=1)
            counts = struct.unpack(">i", struct.pack(">HH", rr.registers[1], rr.registers[0]))[0]
            assert counts == round(controller.reported_joints.x / 0.0001)
            rr = await client.read_holding_registers(32, count=2, device_id=1)
            assert rr.isError() and rr.exception_code == 2  # the default address is gone
            client.close()
        finally:
            await robot.close()
            await endpoint.stop()

    run(body())


def test_rtu_through_socat_pty_pair() -> None:
    async def body() -> None:
        with socat_pair() as pair:
            controller = SimRobotController(controller_settings(lease_required=False),
                                        SimClock(TIME_SCALE))
            endpoint = await start_rtu(controller, pair.b, baudrate=115200, parity="N")
            client = AsyncModbusSerialClient(pair.a, baudrate=115200, parity="N", timeout=1,
                                             retries=0)
            try:
                assert pair.b in endpoint.describe()
                assert await client.connect()
                regs = (await client.read_holding_registers(0, count=20, device_id=1)).registers
                assert regs[0] == MAP_VERSION and regs[8:10] == [0x47F1, 0x2000]
                rr = await client.write_register(2, 1, device_id=1)
                assert rr.isError() and rr.exception_code == 2
                rr = await client.write_registers(32, f32(500.0), device_id=1)
                assert rr.isError() and rr.exception_code == 3
                rr = await client.write_registers(
                    32, move_block(Joints(3, 0, 0, 0, 0), 1.0, 1, 1), device_id=1)
                assert not rr.isError()
                for _ in range(500):
                    regs = (await client.read_holding_registers(0, count=20, device_id=1)
                            ).registers
                    if regs[4] == 1:
                        break
                    await asyncio.sleep(0.005)
                assert regs[4] == 1 and from_f32(regs[10:12]) == pytest.approx(3.0, abs=0.006)
                assert controller.writes_received == 2 and controller.writes_refused == 1
            finally:
                client.close()
                await endpoint.stop()

    run(body())


def test_mbpoll_reads_the_test_float_in_abcd() -> None:
    """An independent Modbus master (mbpoll, -B = ABCD) sees 123456 and the actual x."""
    mbpoll = shutil.which("mbpoll")
    assert mbpoll, "mbpoll is not installed (apt-get install -y mbpoll; .ci/run does it)"

    async def body() -> str:
        controller = SimRobotController(controller_settings(home=Joints(12.5, 0, 0, 0, 0),
                                                             lease_required=False))
        endpoint = await start_tcp(controller, "127.0.0.1", 0)
        try:
            proc = await asyncio.create_subprocess_exec(
                mbpoll, "-m", "tcp", "-p", str(endpoint.port), "-a", "1", "-t", "4:float",
                "-B", "-0", "-r", "8", "-c", "2", "-1", "127.0.0.1",
                stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
            out, _ = await asyncio.wait_for(proc.communicate(), 10)
            assert proc.returncode == 0, out
            return out.decode()
        finally:
            await endpoint.stop()

    out = run(body())
    assert "[8]: \t123456" in out and "[10]: \t12.5" in out
