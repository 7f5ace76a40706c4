"""Out of file descriptors: a server process at RLIMIT_NOFILE 64 with caps above it. accept()
meets EMFILE; the existing connection keeps being answered and the log stays at a line or two
(pymodbus 3.16.1 logged a traceback per accept attempt: 623 MB in 3.5 minutes)."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import time
from pathlib import Path

import pytest

from .plc_support import run
from .raw import RawClient, adu, fc3

REPO = Path(__file__).resolve().parents[2]

CHILD = r"""
import asyncio, logging, resource, sys
resource.setrlimit(resource.RLIMIT_NOFILE, (64, 64))
logging.basicConfig(level=logging.INFO, stream=sys.stderr)
from tests.daemon_plc.plc_support import FakeStore, JobFactory
from pivotd.daemon.core import DaemonCore
from pivotd.plc.server import PlcServer, ServerLimits

async def main():
    core = DaemonCore(JobFactory(), tool_ids=[1], result_store=FakeStore())
    await core.start()
    server = PlcServer(core, port=0, limits=ServerLimits(1000, 1000))
    await server.start()
    print(server.port, flush=True)
    await asyncio.get_running_loop().run_in_executor(None, sys.stdin.read)
    await server.stop()
    await core.shutdown()

asyncio.run(main())
"""


@pytest.mark.slow
def test_emfile_keeps_serving_and_does_not_flood_the_log(tmp_path: Path) -> None:
    err_path = tmp_path / "server.err"
    with open(err_path, "wb") as err:
        proc = subprocess.Popen([sys.executable, "-c", CHILD], cwd=REPO, stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, stderr=err)
    try:
        assert proc.stdout is not None
        port = int(proc.stdout.readline())

        async def body() -> tuple[int, int]:
            existing = await RawClient.connect(port, source="127.0.0.3")
            flood = []
            for _ in range(120):
                try:
                    flood.append(await asyncio.wait_for(
                        RawClient.connect(port, source="127.0.0.2"), 1.0))
                except (OSError, TimeoutError):
                    pass
            answered = 0
            t_end = time.monotonic() + 3.0
            tid = 0
            while time.monotonic() < t_end:
                tid += 1
                await existing.send(adu(tid, fc3(0, 1)))
                got = await existing.answer(timeout=2.0)
                assert got == (tid, 1, bytes([3, 2, 0, 3]))
                answered += 1
                await asyncio.sleep(0.02)
            for f in flood:
                f.writer.transport.abort()
            existing.close()
            return answered, len(flood)

        answered, opened = run(body(), timeout=60)
        assert answered > 50 and opened >= 100
        proc.stdin.close()  # type: ignore[union-attr]
        proc.wait(10)
        log = err_path.read_text()
        accept_lines = [line for line in log.splitlines() if "accept failed" in line]
        assert 1 <= len(accept_lines) <= 2, log[-2000:]
        assert "Too many open files" in accept_lines[0]
        assert "LimitNOFILE" in accept_lines[0]
        assert len(log.splitlines()) < 20, log[-2000:]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
