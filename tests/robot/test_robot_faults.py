"""Modbus faults on demand: each fires when asked, surfaces in the driver as its typed error
within the configured timeout, and the driver reconnects afterwards (TCP and RTU)."""

from __future__ import annotations

import asyncio
import socket
import time

import pytest

from pivotd.drivers.robot.modbus import ModbusTcpRobot
from pivotd.drivers.sim.controller import FAULT_CODE_COMM_LOST
from pivotd.errors import (
    RobotConnectionLost,
    RobotFault,
    RobotRefused,
    RobotTimeout,
)
from pivotd.joints import Joints

from .robot_support import arm, controller_settings, rig, run

MODBUS = ("modbus-tcp", "modbus-rtu")
TIMEOUT_S = 0.5  # the rig's per-request timeout
TARGET = Joints(5.0, 4.0, 3.0, 2.0, 1.0)


async def timed(coro: object) -> float:
    t0 = time.monotonic()
    await coro  # type: ignore[misc]
    return time.monotonic() - t0


@pytest.mark.parametrize("kind", MODBUS)
def test_dropped_connection_mid_move_surfaces_and_driver_reconnects(kind: str) -> None:
    """TCP: the server closes the socket -> RobotConnectionLost. RTU has no connection: the
    line goes silent -> RobotTimeout. Either way within the timeout, then it works again."""
    expected = RobotConnectionLost if kind == "modbus-tcp" else RobotTimeout

    async def body() -> None:
        async with rig(kind, controller_settings(time_per_move_s=60.0)) as r:
            # the first move after a connect watches the controller's HEARTBEAT change first
            # (wait_alive); done before arming, the requests counted are the move's own
            await r.robot.wait_alive()
            arm(r, drop_connection_after_requests=3, drop_silence_s=0.2)
            t0 = time.monotonic()
            with pytest.raises(expected):
                await r.robot.move_to(TARGET, timeout_s=10.0)
            assert time.monotonic() - t0 < TIMEOUT_S + 0.5
            assert r.endpoint is not None and r.endpoint.faults is not None
            assert r.endpoint.faults.dropped == 1
            assert r.controller.moves_accepted == 1  # the move itself went out once
            # the link is gone for longer than the controller's comm_timeout_s (0.5 s): it
            # halts the move by itself and latches fault 20 (HEARTBEAT_IN not changing)
            await asyncio.sleep(0.6)
            # reconnects on the next call
            status = await r.robot.status()
            assert status.connected
            assert status.fault and status.fault_code == FAULT_CODE_COMM_LOST
            assert r.controller.comm_trips == 1
            record = r.controller.move_log[-1]
            assert record.end_reason == "comm" and record.end_fraction < 1.0
            await r.robot.reset_fault()
            actual = await r.robot.move_to(TARGET, timeout_s=5.0)
            assert actual.x == pytest.approx(5.0, abs=0.006)
            assert r.robot.connections == 2
            assert r.controller.moves_accepted == 2

    run(body())


@pytest.mark.parametrize("kind", MODBUS)
def test_exception_answers_surface_as_refused_with_the_code(kind: str) -> None:
    async def body() -> None:
        async with rig(kind) as r:
            arm(r, exception_code=4, exception_function=3, exception_count=2)
            for _ in range(2):
                with pytest.raises(RobotRefused) as info:
                    await r.robot.read_joints()
                assert info.value.exception_code == 4
            await r.robot.read_joints()  # the third read is served
            arm(r, exception_code=6, exception_function=16)
            writes = r.controller.writes_received
            with pytest.raises(RobotRefused) as info:
                await r.robot.move_to(TARGET, timeout_s=5.0)
            assert info.value.exception_code == 6
            assert r.controller.writes_received == writes  # the exception replaced the write
            actual = await r.robot.move_to(TARGET, timeout_s=5.0)
            assert actual.y == pytest.approx(4.0, abs=0.006)
            assert r.robot.connections == 1  # exceptions do not cost the link

    run(body())


@pytest.mark.parametrize("kind", MODBUS)
def test_slow_answers_time_out_and_the_driver_recovers(kind: str) -> None:
    async def body() -> None:
        async with rig(kind) as r:
            arm(r, slow_response_s=1.0, slow_count=1)
            elapsed = 0.0
            with pytest.raises(RobotTimeout):
                t0 = time.monotonic()
                try:
                    await r.robot.read_joints()
                finally:
                    elapsed = time.monotonic() - t0
            assert TIMEOUT_S - 0.05 <= elapsed < TIMEOUT_S + 0.4
            await asyncio.sleep(0.6)  # let the slow answer arrive on the dropped link
            joints = await r.robot.read_joints()
            assert joints == await r.robot.read_joints()
            assert r.robot.connections == 2  # the link was reopened after the timeout

    run(body())


@pytest.mark.parametrize("kind", MODBUS)
def test_write_timeout_is_never_resent_blindly(kind: str) -> None:
    """The move write is answered too late: the controller did get it (ACK_SEQ), so the
    driver goes on waiting for it instead of sending it again; exactly one move runs."""

    async def body() -> None:
        async with rig(kind, controller_settings(time_per_move_s=0.5)) as r:
            # the move's write: after the lease renewal before it (a write and a read); the
            # heartbeat seen alive before arming (wait_alive), so no further status polls
            await r.robot.wait_alive()
            arm(r, slow_response_s=0.8, slow_count=1, slow_after_requests=2)
            actual = await r.robot.move_to(TARGET, timeout_s=5.0)
            assert actual.z == pytest.approx(3.0, abs=0.006)
            assert r.controller.moves_accepted == 1
            assert r.controller.writes_received == 1

    run(body())


def test_move_fault_code_is_reported() -> None:
    async def body() -> None:
        async with rig("modbus-tcp", controller_settings(time_per_move_s=0.5)) as r:
            arm(r, fault_during_move=1, fault_code=4711)
            with pytest.raises(RobotFault) as info:
                await r.robot.move_to(TARGET, timeout_s=5.0)
            assert info.value.fault_code == 4711 and "4711" in str(info.value)

    run(body())


def test_unreachable_controller_fails_within_the_timeout_with_bounded_backoff() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nothing listens there

    async def body() -> None:
        robot = ModbusTcpRobot.from_config("robot", {
            "host": "127.0.0.1", "port": port, "timeout_s": 0.3, "reconnect_min_s": 0.05,
            "reconnect_max_s": 0.2})
        t0 = time.monotonic()
        with pytest.raises(RobotConnectionLost) as info:
            await robot.connect()
        assert time.monotonic() - t0 < 0.3 + 0.3
        assert f"127.0.0.1:{port}" in str(info.value)
        assert robot._backoff <= 0.2  # bounded, never pymodbus' 300 s
        status = await robot.status()  # the link is down: reported, not raised
        assert not status.connected
        await robot.close()
        with pytest.raises(RobotConnectionLost):
            await robot.read_joints()

    run(body())


def test_wrong_unit_id_is_refused_with_code_4() -> None:
    async def body() -> None:
        async with rig("modbus-tcp", driver_settings={"device_id": 2}, connect=False) as r:
            with pytest.raises(RobotRefused) as info:
                await r.robot.connect()
            assert info.value.exception_code == 4
            assert r.controller.writes_received == 0
            assert str(info.value).endswith(
                "controller answered Modbus exception 4 (server device failure): is "
                "robot.device_id (2) the controller's unit id? A unit id nobody serves is often "
                "answered this way")

    run(body())


@pytest.mark.parametrize("kind", ["modbus-rtu"])
def test_wrong_rtu_unit_id_hints_at_device_id(kind: str) -> None:
    """On RS-485 a wrong unit id is answered with exception 4 by the simulated controller, or
    not at all by a real one: either way the line names robot.device_id."""
    async def body() -> None:
        async with rig(kind, driver_settings={"device_id": 9}, connect=False) as r:
            with pytest.raises((RobotRefused, RobotConnectionLost, RobotTimeout)) as info:
                await r.robot.connect()
            assert "robot.device_id (9)" in str(info.value)
            assert "lost" not in str(info.value)

    run(body())


def test_never_answered_versus_lost_after_answers() -> None:
    """"lost" only for a link that worked; a controller that never answered is a setup
    problem and the line says which keys to check."""
    robot = ModbusTcpRobot.from_config("robot", {"host": "10.1.2.3", "port": 1502,
                                                 "timeout_s": 0.3})
    assert str(robot._unreachable()) == (
        "robot 'robot': cannot connect to 10.1.2.3:1502: check that the controller is on and "
        "reachable and that robot.host and robot.port are right")
    assert robot._no_answer("read 1 registers at 45") == (
        "robot 'robot': read 1 registers at 45: no answer from 10.1.2.3:1502 within 0.3 s and "
        "none since the start: check robot.device_id (1)")
    robot.connections, robot.answers = 1, 5
    assert str(robot._unreachable()) == (
        "robot 'robot': connection to 10.1.2.3:1502 lost and not back yet; the driver "
        "reconnects by itself (every 2 s at most): check the cable and the controller")
    assert robot._no_answer("read") == "robot 'robot': read: no answer within 0.3 s"
