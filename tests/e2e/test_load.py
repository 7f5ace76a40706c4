"""Load: 20 Modbus TCP clients polling the status and result blocks at 20 Hz each while the
daemon runs a real pivot calibration; response times and an unchanged result.

The daemon is `pivotd run` with the embedded config: the simulated cell in its own process
(sim robot, sim cameras), whose calibration is deterministic for a given scene. It runs twice
from a fresh start: once alone, once under load; the two results must be the same and the
99th percentile of the response times (request sent -> answer decoded, in the clients'
process) must stay low. The target is 5 ms; this machine also runs the clients' 800 requests
per second and the daemon's image processing on 2 vCPUs, so the assertion is generous and the
figures are printed (benchmarks/plc_load.py measures the server side precisely).
"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import pytest
from pymodbus.client import AsyncModbusTcpClient

from pivotd.config import default_config_path
from pivotd.plc import client as plc

from .e2e_support import SCENES, DaemonProc, error_um, run, true_tcp_mm

pytestmark = pytest.mark.slow

SCENE = SCENES / "small-frames.yaml"
CLIENTS = 20
RATE_HZ = 20.0
#: Generous bound for the p99 round trip (s); the design target is 0.005. Measured here
#: (2 vCPU, shared): p50 ~5 ms, p99 ~45 ms, max ~0.5 s: the first Start stalls the daemon's
#: event loop while the job's modules load, and the first pose once more (~0.2 s).
P99_LIMIT_S = 0.100
MAX_ERROR_UM = 10.0


def _daemon(folder: Path, name: str) -> DaemonProc:
    return DaemonProc(folder, default_config_path(), [
        "plc.port=0", f"sim.scene={SCENE}", f"state_dir={folder / name}",
        "logging.level=INFO",
        # 21 clients from 127.0.0.1: above the default caps (16 in all, 4 per address)
        "plc.max_connections=32", "plc.max_connections_per_address=32"], name=name)


async def _poller(port: int, index: int, stop: asyncio.Event, samples: list[float],
                  errors: list[str]) -> None:
    client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0)
    assert await client.connect()
    period = 1.0 / RATE_HZ
    # independent PLCs: their polls spread evenly over the period
    await asyncio.sleep(period * index / CLIENTS)
    next_tick = time.perf_counter()
    try:
        while not stop.is_set():
            for address, count in (plc.STATUS_BLOCK, plc.RESULT_BLOCK):
                sent = time.perf_counter()
                try:
                    rr = await client.read_holding_registers(address, count=count, device_id=1)
                except Exception as exc:  # counted, the test fails on any
                    errors.append(f"client {index}: {exc!r}")
                    continue
                samples.append(time.perf_counter() - sent)
                if rr.isError() or len(rr.registers) != count:
                    errors.append(f"client {index}: {rr}")
            next_tick += period
            await asyncio.sleep(max(0.0, next_tick - time.perf_counter()))
    finally:
        client.close()


async def _calibration(daemon: DaemonProc, load: bool) -> tuple[plc.PlcResult, list[float],
                                                                list[str], float]:
    samples: list[float] = []
    errors: list[str] = []
    stop = asyncio.Event()
    async with daemon.client() as client:
        await client.reset()
        tasks = []
        if load:
            tasks = [asyncio.create_task(_poller(daemon.plc_port, i, stop, samples, errors))
                     for i in range(CLIENTS)]
            await asyncio.sleep(0.5)
            samples.clear()  # only what was measured during the calibration
        started = time.perf_counter()
        seq = await client.start(plc.JOB_PIVOT, 1)
        result = await client.wait_done(seq, timeout_s=90, check=False)
        seconds = time.perf_counter() - started
        stop.set()
        await asyncio.gather(*tasks)
    return result, samples, errors, seconds


def test_twenty_polling_clients_during_a_calibration(tmp_path: Path) -> None:
    truth = true_tcp_mm(SCENE)
    results = {}
    for name, load in (("alone", False), ("loaded", True)):
        daemon = _daemon(tmp_path, name)
        try:
            daemon.start()
            results[name] = run(_calibration(daemon, load), timeout=120)
        finally:
            daemon.stop()
    alone, _, _, seconds_alone = results["alone"]
    loaded, samples, errors, seconds_loaded = results["loaded"]
    assert alone.code == 0 and loaded.code == 0, (alone, loaded)
    assert not errors, errors[:5]
    # 20 clients x 2 blocks x 20 Hz for the whole calibration (some slack for start and end)
    assert len(samples) >= 0.8 * CLIENTS * 2 * RATE_HZ * seconds_loaded, len(samples)
    samples.sort()
    p50 = samples[len(samples) // 2]
    p99 = samples[int(0.99 * (len(samples) - 1))]
    print(f"\n{len(samples)} reads during {seconds_loaded:.1f} s (alone {seconds_alone:.1f} s):"
          f" p50 {p50 * 1000:.2f} ms, p99 {p99 * 1000:.2f} ms, max {samples[-1] * 1000:.2f} ms")
    assert p99 <= P99_LIMIT_S, f"p99 {p99 * 1000:.2f} ms"
    # the load changes nothing in the calibration: the same poses, the same result
    assert loaded.poses_used == alone.poses_used
    assert error_um(loaded.tcp_mm, alone.tcp_mm) <= 0.05, (loaded.tcp_mm, alone.tcp_mm)
    assert error_um(loaded.pivot_mm, alone.pivot_mm) <= 0.05
    assert abs(loaded.rms_mm - alone.rms_mm) <= 5e-5
    assert error_um(loaded.tcp_mm, truth) <= MAX_ERROR_UM
