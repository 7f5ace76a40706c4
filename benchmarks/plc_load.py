"""Benchmark: PLC register server response time under load (target: p99 <= 5 ms).

A server process runs DaemonCore + PlcServer on a free loopback port with a fake job that loops
Start -> Complete -> Reset for the whole "during jobs" phase (each pose: numpy work in a worker
thread, as image processing is, plus a 50 ms sleep, as a robot move is). A second process runs
the PLCs: N Modbus TCP clients (default 20; asyncio streams, FC3 frames built by hand, so
the clients cost little CPU, as PLCs would), each polling at R Hz (default 20),
alternating the status block (0-15) and the result block (32-54), their polls spread evenly
over the period as independent PLCs are.

Two figures per request:
- round trip, client side (request written -> whole answer read): what a PLC sees, including
  the scheduling of two processes on this machine;
- server time, inside the server process (the frame taken from the connection's queue ->
  answer PDU built by pivotd.plc.pdu.handle_pdu; the write to the socket follows at once):
  what the daemon's request handling adds.

Baseline, same run: the same clients against the same server while it is idle (Stopped, no
job). Printed per round and over all rounds: p50/p95/p99/max, ratio p99(job)/p99(idle) and
p99(job)/target.

Run: .venv/bin/python benchmarks/plc_load.py [--clients 20] [--rate 20] [--seconds 5] [--rounds 3]
     [--no-image-work]
Exit status 1 when the round-trip p99 during jobs (all samples) misses the 5 ms target.
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import os
import statistics
import struct
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from pivotd.daemon.core import DaemonCore  # noqa: E402
from pivotd.plc import registers as reg  # noqa: E402
from pivotd.plc.server import PlcServer, ServerLimits  # noqa: E402
from pivotd.procedure.base import JobResult, Progress, ProgressCallback  # noqa: E402
from pivotd.procedure.worker import run_in_vision_worker  # noqa: E402

TARGET_P99_S = 0.005


class _Store:
    def __init__(self) -> None:
        self.records: list[dict[str, Any]] = []

    def append(self, record: dict[str, Any]) -> None:
        self.records.append(record)

    def last_results(self) -> dict[int, dict[str, Any]]:
        return {}


def _image_work() -> float:
    """Some 10-30 ms of numpy work on a 1-Mpixel frame (FFT, sort); numpy releases the GIL."""
    frame = np.random.default_rng(0).random((1024, 1024), dtype=np.float32)
    return float(np.abs(np.fft.rfft2(frame)).sum() + np.sort(frame, axis=None)[-1])


class _BenchJob:
    name = "pivot-calibration"

    def __init__(self, tool_id: int, poses: int = 12, image_work: bool = True) -> None:
        self.tool_id = tool_id
        self.poses = poses
        self.image_work = image_work

    async def run(self, progress: ProgressCallback) -> JobResult:
        for pose in range(1, self.poses + 1):
            if self.image_work:
                # "image processing", on the worker the real jobs use
                await run_in_vision_worker(_image_work)
            await asyncio.sleep(0.05)  # "robot move"
            progress(Progress(self.name, int(100 * pose / self.poses), pose, self.poses))
        return JobResult(self.name, self.tool_id, tcp_mm=(1.0, 2.0, 150.0),
                         pivot_mm=(400.0, 0.0, 300.0), rms_mm=0.01, max_mm=0.02,
                         poses_used=self.poses)


def _instrument(samples: list[float]) -> None:
    """Time each request inside the server: frame taken from the queue -> answer PDU built
    (pivotd.plc.server answers with pivotd.plc.pdu.handle_pdu; the write follows at once)."""
    from pivotd.plc import server as server_module

    handle = server_module.handle_pdu

    async def timed(*args: Any, **kwargs: Any) -> bytes:
        t0 = time.perf_counter()
        try:
            return await handle(*args, **kwargs)
        finally:
            samples.append(time.perf_counter() - t0)

    server_module.handle_pdu = timed  # type: ignore[assignment]


def serve(conn: Any, image_work: bool = True, switch_interval_s: float | None = None) -> None:
    """Server process. Messages: ("begin", with_jobs) clears the server-time samples and, with
    jobs, keeps jobs running; "end" stops them and answers (jobs run, server samples)."""
    if switch_interval_s is not None:
        sys.setswitchinterval(switch_interval_s)
    samples: list[float] = []
    _instrument(samples)

    async def main() -> None:
        core = DaemonCore(lambda job, tool: _BenchJob(tool, image_work=image_work),
                          tool_ids=[1], result_store=_Store(), simulated=True)
        await core.start()
        # N clients from one address: above the default caps (16 in all, 4 per address)
        server = PlcServer(core, host="127.0.0.1", port=0, limits=ServerLimits(1000, 1000))
        await server.start()
        conn.send(server.port)
        seq = 0
        running = False
        jobs = 0
        while True:
            if conn.poll():
                msg = conn.recv()
                if msg == "quit":
                    break
                if msg[0] == "begin":
                    samples.clear()
                    running, jobs = bool(msg[1]), 0
                elif msg == "end":
                    running = False
                    await core.wait_state(2, 4, 17, 9, timeout=30)
                    conn.send((jobs, list(samples)))
            if running and core.state in (2, 17):  # Stopped / Complete -> Reset
                seq = seq % 0xFFFF + 1
                core.command(1, seq)
            elif running and core.state == 4:  # Idle -> Start
                seq = seq % 0xFFFF + 1
                core.command(2, seq, 1, 1)
                jobs += 1
            await asyncio.sleep(0.01)
        await core.shutdown()
        await server.stop()

    asyncio.run(main())


async def _poll(
    port: int, rate_hz: float, phase: float, until: float, out: list[float]
) -> None:
    """One PLC: poll every 1/rate_hz s, first poll after ``phase`` (fraction of a period).

    A bare Modbus TCP client on asyncio streams (FC3 frames built with struct), so the
    measurement is not dominated by a Python Modbus library's own overhead, which a PLC does
    not have; tests/daemon_plc runs the same load with pymodbus clients."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.transport.set_write_buffer_limits(0)  # type: ignore[attr-defined]
    period = 1.0 / rate_hz
    next_at = time.monotonic() + phase * period
    await asyncio.sleep(phase * period)
    blocks = (reg.STATUS_BLOCK, reg.RESULT_BLOCK)
    tid = 0
    try:
        while time.monotonic() < until:
            address, count = blocks[tid % 2]
            tid = (tid + 1) & 0xFFFF
            request = struct.pack(">HHHBBHH", tid, 0, 6, 1, 3, address, count)
            t0 = time.perf_counter()
            writer.write(request)
            answer = await reader.readexactly(9 + 2 * count)
            out.append(time.perf_counter() - t0)
            r_tid, _proto, _length, _unit, fc, nbytes = struct.unpack(">HHHBBB", answer[:9])
            if r_tid != tid or fc != 3 or nbytes != 2 * count:
                raise RuntimeError(f"bad answer to FC3 {address}/{count}: {answer.hex()}")
            next_at += period
            await asyncio.sleep(max(0.0, next_at - time.monotonic()))
    finally:
        writer.close()


async def _clients(port: int, clients: int, rate_hz: float, seconds: float) -> list[float]:
    out: list[float] = []
    until = time.monotonic() + seconds
    await asyncio.gather(
        *(_poll(port, rate_hz, k / clients, until, out) for k in range(clients))
    )
    return out


def _stats(samples: list[float]) -> dict[str, float]:
    q = statistics.quantiles(samples, n=100)
    return {"n": len(samples), "p50": q[49] * 1e3, "p95": q[94] * 1e3, "p99": q[98] * 1e3,
            "max": max(samples) * 1e3}


def _line(name: str, s: dict[str, float]) -> str:
    return (f"  {name:30s} n={s['n']:5.0f}  p50 {s['p50']:6.2f}  p95 {s['p95']:6.2f}  "
            f"p99 {s['p99']:6.2f}  max {s['max']:6.2f} ms")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=20)
    parser.add_argument("--rate", type=float, default=20.0, help="polls per second per client")
    parser.add_argument("--seconds", type=float, default=5.0, help="per phase")
    parser.add_argument("--rounds", type=int, default=3, help="idle/job phase pairs")
    parser.add_argument("--no-image-work", action="store_true",
                        help="fake job without the numpy work (sleeps only)")
    parser.add_argument("--switch-interval", type=float, default=None,
                        help="sys.setswitchinterval() in the server process, s (Python's "
                        "default 0.005; 0.0005 made no measurable difference here)")
    args = parser.parse_args()

    ctx = mp.get_context("spawn")
    ours, theirs = ctx.Pipe()
    proc = ctx.Process(target=serve, args=(theirs, not args.no_image_work, args.switch_interval),
                       daemon=True)
    proc.start()
    load_before = os.getloadavg()[0]
    phases: dict[str, dict[str, list[float]]] = {
        "idle": {"rtt": [], "server": []}, "jobs": {"rtt": [], "server": []}}
    rounds: list[tuple[str, dict[str, float], dict[str, float], int]] = []
    try:
        port = ours.recv()
        for k in range(1, args.rounds + 1):
            for phase in ("idle", "jobs"):
                ours.send(("begin", phase == "jobs"))
                if phase == "jobs":
                    time.sleep(0.3)  # the first job is running
                rtt = asyncio.run(_clients(port, args.clients, args.rate, args.seconds))
                ours.send("end")
                jobs, server = ours.recv()
                phases[phase]["rtt"] += rtt
                phases[phase]["server"] += server
                label = f"round {k} {phase}" + (f" ({jobs} jobs)" if phase == "jobs" else "")
                rounds.append((label, _stats(rtt), _stats(server), jobs))
        ours.send("quit")
    finally:
        proc.join(10)
        if proc.is_alive():
            proc.terminate()
    load_after = os.getloadavg()[0]

    switch = f", GIL switch interval {args.switch_interval or sys.getswitchinterval()} s"
    print(f"PLC server load: {args.clients} clients x {args.rate:g} Hz, {args.rounds} rounds of "
          f"{args.seconds:g} s idle + {args.seconds:g} s during jobs"
          f"{'' if not args.no_image_work else ' (no image work)'}"
          f"{switch}"
          f"; status block (16 regs) "
          f"and result block (23 regs) alternately")
    print(f"  machine: {os.cpu_count()} CPUs, load average {load_before:.2f} before, "
          f"{load_after:.2f} after")
    print(" round trip (client side):")
    for label, rtt, _server, _jobs in rounds:
        print(_line(label, rtt))
    idle_rtt, jobs_rtt = _stats(phases["idle"]["rtt"]), _stats(phases["jobs"]["rtt"])
    print(_line("all idle (baseline)", idle_rtt))
    print(_line("all during jobs", jobs_rtt))
    print(" server time (frame dequeued -> answer PDU built, server process):")
    for label, _rtt, server, _jobs in rounds:
        print(_line(label, server))
    idle_srv, jobs_srv = _stats(phases["idle"]["server"]), _stats(phases["jobs"]["server"])
    print(_line("all idle (baseline)", idle_srv))
    print(_line("all during jobs", jobs_srv))
    median_p99 = statistics.median(r[1]["p99"] for r in rounds if r[0].split()[2] == "jobs")
    print(f"  median over rounds of the round-trip p99 during jobs: {median_p99:.2f} ms")
    print(f"  ratio round-trip p99 during jobs / idle: {jobs_rtt['p99'] / idle_rtt['p99']:.2f}")
    print(f"  ratio round-trip p99 during jobs / target {TARGET_P99_S * 1e3:.0f} ms: "
          f"{jobs_rtt['p99'] / (TARGET_P99_S * 1e3):.2f}")
    print(f"  ratio server-time p99 during jobs / target: "
          f"{jobs_srv['p99'] / (TARGET_P99_S * 1e3):.2f}")
    return 0 if jobs_rtt["p99"] <= TARGET_P99_S * 1e3 else 1


if __name__ == "__main__":
    raise SystemExit(main())
