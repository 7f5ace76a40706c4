"""Fakes and helpers for the PLC-side daemon tests: an in-memory result store, a fake job, a
core + Modbus server on a free loopback port, and a small PLC client."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, TypeVar

from pymodbus.client import AsyncModbusTcpClient

from pivotd.daemon.core import DaemonCore
from pivotd.plc import registers as reg
from pivotd.plc.server import PlcServer, ServerLimits
from pivotd.procedure.base import JobResult, Progress, ProgressCallback
from pivotd.procedure.jobs import JOB_NAMES

T = TypeVar("T")

TCP_MM = (1.5, -2.25, 180.125)
PIVOT_MM = (400.0, 12.5, 301.75)
RMS_MM = 0.0125
MAX_MM = 0.03125
POSES = 4


def run(coro: Awaitable[T], timeout: float = 30.0) -> T:
    """Run one async test body with a hard timeout."""

    async def _bounded() -> T:
        return await asyncio.wait_for(coro, timeout)

    return asyncio.run(_bounded())


class FakeStore:
    """In-memory result store with the ResultStore interface of pivotd.daemon.persistence."""

    def __init__(self, records: list[dict[str, Any]] | None = None) -> None:
        self.records: list[dict[str, Any]] = list(records or [])

    def append(self, record: dict[str, Any]) -> dict[str, Any]:
        self.records.append(dict(record))
        return record

    def last_results(self) -> dict[int, dict[str, Any]]:
        last: dict[int, dict[str, Any]] = {}
        for record in self.records:
            last[int(record["tool_id"])] = record
        return last


class FakeJob:
    """A job of ``POSES`` poses, ``step_s`` seconds each; fails with ``error`` at pose
    ``fail_at`` if given. Records whether it was cancelled (a real job stops the robot then)."""

    def __init__(
        self,
        job_id: int,
        tool_id: int,
        *,
        step_s: float = 0.05,
        error: Exception | None = None,
        fail_at: int = 2,
        poses: int = POSES,
    ) -> None:
        self.name = JOB_NAMES[job_id]
        self.tool_id = tool_id
        self.step_s = step_s
        self.error = error
        self.fail_at = fail_at
        self.poses = poses
        self.cancelled = False
        self.finished = False

    async def run(self, progress: ProgressCallback) -> JobResult:
        try:
            for pose in range(1, self.poses + 1):
                await asyncio.sleep(self.step_s)
                if self.error is not None and pose == self.fail_at:
                    raise self.error
                progress(
                    Progress(
                        job=self.name,
                        percent=int(100 * pose / (self.poses + 1)),
                        pose_index=pose,
                        pose_count=self.poses,
                    )
                )
        except asyncio.CancelledError:
            self.cancelled = True
            raise
        self.finished = True
        return JobResult(
            job=self.name,
            tool_id=self.tool_id,
            tcp_mm=TCP_MM,
            pivot_mm=PIVOT_MM,
            rms_mm=RMS_MM,
            max_mm=MAX_MM,
            poses_used=self.poses,
            image_pairs=self.poses,
            robot_moves=self.poses * 2,
            details={"poses": [{"index": i} for i in range(self.poses)]},
        )


class JobFactory:
    """Builds FakeJobs and keeps them, so tests can look at the last one."""

    def __init__(self, **job_kwargs: Any) -> None:
        self.job_kwargs = job_kwargs
        self.jobs: list[FakeJob] = []

    def __call__(self, job_id: int, tool_id: int) -> FakeJob:
        job = FakeJob(job_id, tool_id, **self.job_kwargs)
        self.jobs.append(job)
        return job


class Cell:
    """A running core + server and one PLC client connected to it."""

    def __init__(self, core: DaemonCore, server: PlcServer, client: AsyncModbusTcpClient):
        self.core = core
        self.server = server
        self.client = client
        self.seq = 0

    async def read(self, address: int, count: int) -> list[int]:
        rr = await self.client.read_holding_registers(address, count=count, device_id=1)
        assert not rr.isError(), rr
        return list(rr.registers)

    async def snapshot(self) -> list[int]:
        return await self.read(0, reg.REGISTER_COUNT)

    async def reg(self, address: int) -> int:
        return (await self.read(address, 1))[0]

    async def write(self, address: int, values: list[int]) -> int:
        """FC16; returns 0 or the exception code."""
        rr = await self.client.write_registers(address, values, device_id=1)
        return rr.exception_code if rr.isError() else 0

    async def send(self, command: int, job: int = 0, tool: int = 0, seq: int | None = None) -> int:
        """A command as a PLC sends it: 17-20 in one FC16 with the next CMD_SEQ."""
        if seq is None:
            self.seq += 1
            seq = self.seq
        code = await self.write(reg.CMD_CODE, [command, seq, job, tool])
        assert code == 0, f"command {command} answered exception {code}"
        return seq

    async def wait_reg(
        self, address: int, predicate: Callable[[int], bool], timeout: float = 5.0
    ) -> int:
        deadline = time.monotonic() + timeout
        while True:
            value = await self.reg(address)
            if predicate(value):
                return value
            if time.monotonic() > deadline:
                raise AssertionError(f"register {address} stuck at {value}")
            await asyncio.sleep(0.01)

    async def wait_state(self, state: int, timeout: float = 5.0) -> None:
        await self.wait_reg(reg.STATE, lambda v: v == state, timeout)


@contextlib.asynccontextmanager
async def cell(
    *,
    factory: JobFactory | None = None,
    store: FakeStore | None = None,
    allow: list[str] | None = None,
    limits: ServerLimits | None = None,
    **core_kwargs: Any,
) -> AsyncIterator[Cell]:
    """Core (tools 1, 2, 3; simulated; camera x not ok) + server on a free port + a client."""
    core_kwargs.setdefault("simulated", True)
    core_kwargs.setdefault("camera_x_ok", lambda: False)
    core = DaemonCore(
        factory or JobFactory(),
        tool_ids=[1, 2, 3],
        result_store=store if store is not None else FakeStore(),
        **core_kwargs,
    )
    await core.start()
    server = PlcServer(core, host="127.0.0.1", port=0, allow=allow, limits=limits)
    await server.start()
    client = AsyncModbusTcpClient("127.0.0.1", port=server.port, timeout=3, retries=0)
    assert await client.connect()
    the_cell = Cell(core, server, client)
    try:
        yield the_cell
    finally:
        client.close()
        await core.shutdown()
        await server.stop()
