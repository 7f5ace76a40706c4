"""The Service in process: the RTU slave wiring, the camera-to-robot transform stored by job 3
and handed to later jobs, the calibrated TCP handed to verify, and the STATUS lines."""

from __future__ import annotations

import asyncio
import dataclasses
import socket
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymodbus.client import AsyncModbusSerialClient
from pymodbus.framer import FramerType

from pivotd.config import load_config
from pivotd.daemon.packml import Command, State
from pivotd.daemon.persistence import ResultStore
from pivotd.daemon.sdnotify import Notifier
from pivotd.daemon.service import Service
from pivotd.devices import open_devices
from tests.daemon_service import fake_jobs

REPO = Path(__file__).resolve().parents[2]
FAST = REPO / "config" / "scenes" / "fast.yaml"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_service_wiring(tmp_path: Path) -> None:
    rtu_port = _free_port()
    config = load_config(REPO / "config" / "pivotd.yaml", [
        f"sim.scene={FAST}", f"state_dir={tmp_path / 'state'}", "plc.port=0",
        "plc.device_id=3", f"plc.rtu={{port: 'socket://127.0.0.1:{rtu_port}'}}"])
    calls: list[dict[str, Any]] = []

    def maker(job_id: int, tool: Any, robot: Any, cameras: Any, cell: Any, cfg: Any,
              stored_transform: Any = None, vision_config: Any = None) -> Any:
        calls.append({"job": job_id, "tool": tool, "transform": stored_transform,
                      "cell": cell, "vision": vision_config})
        return fake_jobs.make_job(job_id, tool, robot, cameras, cell, cfg)

    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(str(tmp_path / "notify"))
    rx.setblocking(False)
    service = Service(config, job_maker=maker, notifier=Notifier(str(tmp_path / "notify")))
    messages: list[str] = []

    def drain() -> None:  # as systemd does: read every datagram as it comes
        while True:
            try:
                messages.append(rx.recv(4096).decode())
            except BlockingIOError:
                return

    async def scenario() -> None:
        asyncio.get_running_loop().add_reader(rx.fileno(), drain)
        await service.start()
        core = service.core
        assert core is not None
        client = AsyncModbusSerialClient(f"socket://127.0.0.1:{rtu_port}",
                                         framer=FramerType.RTU, timeout=2, retries=0)
        assert await client.connect()
        rr = await client.read_holding_registers(0, count=3, device_id=3)
        assert rr.registers[0] == 3 and rr.registers[2] == State.STOPPED
        client.close()

        async def run(seq: int, job: int, tool: int) -> None:
            core.command(Command.RESET, seq)
            await core.wait_state(State.IDLE, timeout=5)
            core.command(Command.START, seq + 1, job, tool)
            assert await core.wait_state(State.COMPLETE, State.ABORTED, timeout=20) == \
                State.COMPLETE

        await run(1, 1, 1)  # pivot calibration: tcp (0.1, 0.01, -120.5)
        await run(3, 3, 1)  # camera-to-robot: stores the transform
        await run(5, 2, 1)  # verify: gets the calibrated TCP and the transform
        await service.stop()
        await asyncio.sleep(0.05)
        asyncio.get_running_loop().remove_reader(rx.fileno())

    asyncio.run(scenario())
    assert [c["job"] for c in calls] == [1, 3, 2]
    assert calls[0]["transform"] is None and calls[0]["tool"].tcp_mm is None
    assert calls[2]["tool"].tcp_mm == pytest.approx((0.1, 0.01, -120.5))
    assert np.allclose(calls[2]["transform"].matrix[:, :3], np.eye(3) / 360.0)
    assert calls[0]["cell"].reference_point_mm == (0.0, 0.0, 0.0)
    # the vision config with the tool table's tip radius as the arc prior (issue 14)
    vision = calls[0]["vision"]
    assert vision.tip_radius_px == pytest.approx(
        config.tool(calls[0]["tool"].tool_id).tip_radius_mm * config.cell.cameras.x.ppmm)
    assert dataclasses.replace(vision, tip_radius_px=None) == config.vision

    document = ResultStore(tmp_path / "state").load_transform_document()
    assert document is not None
    assert np.allclose(np.array(document["transform"])[:, :3], np.eye(3) / 360.0)
    assert document["rms_mm"] == pytest.approx(0.0008) and document["seq"] == 4
    assert len(service.reports_written) == 3

    rx.close()
    assert messages[:2] == ["STATUS=loading the calibration code", "STATUS=connecting devices"]
    assert messages[2].startswith("READY=1\nSTATUS=Stopped; PLC 127.0.0.1:")
    assert any(m.startswith("STATUS=Execute: job 3 tool 1") for m in messages)
    assert messages[-1] == "STOPPING=1\nSTATUS=stopping"


def test_plc_allow_list_closes_other_clients(tmp_path: Path) -> None:
    config = load_config(REPO / "config" / "pivotd.yaml", [
        f"sim.scene={FAST}", f"state_dir={tmp_path}", "plc.port=0", "plc.allow=[10.9.9.9]"])
    opened: list[Any] = []

    def opener(cfg: Any) -> Any:  # the device_opener hook: called once, with the config
        opened.append(cfg)
        return open_devices(cfg)

    service = Service(config, job_maker=fake_jobs.make_job, notifier=Notifier(""),
                      device_opener=opener)

    async def scenario() -> None:
        from pymodbus.client import AsyncModbusTcpClient

        await service.start()
        assert service.plc is not None
        client = AsyncModbusTcpClient("127.0.0.1", port=service.plc.port, timeout=1, retries=0)
        await client.connect()
        from pymodbus.exceptions import ModbusException

        try:
            rr = await client.read_holding_registers(0, count=1)
            refused = rr.isError()
        except ModbusException:  # the server closed the connection: no answer
            refused = True
        assert refused
        client.close()
        await service.stop()

    asyncio.run(scenario())
    assert opened == [config]


def test_robot_is_polled_only_while_no_job_runs(tmp_path: Path, monkeypatch) -> None:
    from pivotd.daemon import service as service_module

    monkeypatch.setattr(service_module, "IDLE_TICK_S", 0.02)
    monkeypatch.setenv("PIVOTD_FAKE_JOB_S", "0.6")
    config = load_config(REPO / "config" / "pivotd.yaml", [
        f"sim.scene={FAST}", f"state_dir={tmp_path}", "plc.port=0"])
    polls: list[State] = []

    def opener(cfg: Any) -> Any:
        devices = open_devices(cfg)
        status = devices.robot.status

        async def counted_status() -> Any:
            polls.append(service.core.state if service.core else State.UNDEFINED)
            return await status()

        devices.robot.status = counted_status  # type: ignore[method-assign]
        return devices

    service = Service(config, job_maker=fake_jobs.make_job, notifier=Notifier(""),
                      device_opener=opener)

    async def scenario() -> None:
        loop_task = asyncio.ensure_future(service.run())
        while service.core is None or service.plc is None:
            await asyncio.sleep(0.02)
        core = service.core
        await asyncio.sleep(0.2)
        core.command(Command.RESET, 1)
        await core.wait_state(State.IDLE, timeout=5)
        core.command(Command.START, 2, 1, 1)
        await core.wait_state(State.EXECUTE, timeout=5)
        during = len(polls)
        await core.wait_state(State.COMPLETE, timeout=10)
        assert len(polls) - during <= 1  # at most one poll already under way
        await asyncio.sleep(0.2)
        service.request_stop()
        assert await loop_task == 0

    asyncio.run(scenario())
    assert polls.count(State.STOPPED) >= 3 and polls.count(State.COMPLETE) >= 3
    assert State.EXECUTE not in polls
