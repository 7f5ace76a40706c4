"""Helpers for the robot tests: run async bodies, a socat pty pair, and every robot backend
(sim in process, modbus-tcp over loopback, modbus-rtu through socat) on one fresh controller."""

from __future__ import annotations

import asyncio
import contextlib
import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import AsyncIterator, Awaitable, Iterator
from dataclasses import dataclass, field
from typing import Any, TypeVar

from pivotd.drivers.robot.modbus import ModbusRtuRobot, ModbusTcpRobot
from pivotd.drivers.robot.register_map import DEFAULT_REGISTER_MAP, RegisterMap
from pivotd.drivers.sim.clock import SimClock
from pivotd.drivers.sim.controller import ControllerSettings, RobotFaults, SimRobotController
from pivotd.drivers.sim.robot_driver import SimRobot
from pivotd.drivers.sim.robot_server import ServingEndpoint, start_rtu, start_tcp
from pivotd.registry import DriverContext

T = TypeVar("T")

BACKENDS = ("sim", "modbus-tcp", "modbus-rtu")
TIME_SCALE = 40.0  # simulated seconds per real second: a 1 s move takes 25 ms


def run(coro: Awaitable[T], timeout: float = 30.0) -> T:
    """Run one async test body with a hard timeout."""

    async def _bounded() -> T:
        return await asyncio.wait_for(coro, timeout)

    return asyncio.run(_bounded())


@dataclass
class PtyPair:
    """Two linked pseudo terminals made by socat; ``a`` for the client, ``b`` for the server."""

    a: str
    b: str
    process: subprocess.Popen[bytes]


@contextlib.contextmanager
def socat_pair() -> Iterator[PtyPair]:
    """``socat -d -d pty,raw,echo=0,link=A pty,raw,echo=0,link=B``; stopped on exit."""
    exe = shutil.which("socat")
    if exe is None:
        raise RuntimeError("socat is not installed (apt-get install -y socat; .ci/run does it)")
    folder = tempfile.mkdtemp(prefix="pivotd-pty-")
    a, b = os.path.join(folder, "A"), os.path.join(folder, "B")
    process = subprocess.Popen(
        [exe, "-d", "-d", f"pty,raw,echo=0,link={a}", f"pty,raw,echo=0,link={b}"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 5.0
        while not (os.path.exists(a) and os.path.exists(b)):
            if process.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("socat did not create the pty pair")
            time.sleep(0.01)
        yield PtyPair(a, b, process)
    finally:
        process.terminate()
        try:
            process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        shutil.rmtree(folder, ignore_errors=True)


@dataclass
class Rig:
    """One backend under test: the driver, the controller behind it, the server (if any)."""

    kind: str
    robot: Any
    controller: SimRobotController
    endpoint: ServingEndpoint | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def controller_settings(**changes: Any) -> ControllerSettings:
    """Fast, deterministic controller settings for tests (seed 7, short settle)."""
    base: dict[str, Any] = {"seed": 7, "settle_s": 0.1}
    base.update(changes)
    return ControllerSettings(**base)


@dataclass
class _SimCell:
    controller: SimRobotController


@contextlib.asynccontextmanager
async def rig(
    kind: str,
    settings: ControllerSettings | None = None,
    driver_settings: dict[str, Any] | None = None,
    register_map: RegisterMap = DEFAULT_REGISTER_MAP,
    time_scale: float = TIME_SCALE,
    connect: bool = True,
) -> AsyncIterator[Rig]:
    """A fresh controller served to the backend ``kind``; everything is stopped on exit."""
    controller = SimRobotController(settings or controller_settings(), SimClock(time_scale))
    extra = dict(driver_settings or {})
    with contextlib.ExitStack() as stack:
        endpoint: ServingEndpoint | None = None
        if kind == "sim":
            robot: Any = SimRobot.from_config(
                "robot", extra, DriverContext(key_path="robot", sim_cell=_SimCell(controller))
            )
        elif kind == "modbus-tcp":
            endpoint = await start_tcp(controller, "127.0.0.1", 0, register_map=register_map)
            robot = ModbusTcpRobot.from_config(
                "robot", {"host": "127.0.0.1", "port": endpoint.port, "timeout_s": 0.5, **extra},
                DriverContext(key_path="robot"),
            )
        elif kind == "modbus-rtu":
            pair = stack.enter_context(socat_pair())
            endpoint = await start_rtu(controller, pair.b, baudrate=115200, parity="N",
                                       register_map=register_map)
            robot = ModbusRtuRobot.from_config(
                "robot", {"port": pair.a, "baudrate": 115200, "parity": "N", "timeout_s": 0.5,
                          **extra},
                DriverContext(key_path="robot"),
            )
        else:
            raise ValueError(kind)
        try:
            if connect:
                await robot.connect()
            yield Rig(kind, robot, controller, endpoint)
        finally:
            await robot.close()
            if endpoint is not None:
                await endpoint.stop()


def arm(r: Rig, **faults: Any) -> None:
    """Arm faults on demand now (request counts start from the requests served so far)."""
    served = r.endpoint.requests_received if r.endpoint else 0
    for key in ("drop_connection_after_requests", "exception_after_requests",
                "slow_after_requests"):
        if key in faults:
            faults[key] += served
    r.controller.set_faults(RobotFaults(**faults))
