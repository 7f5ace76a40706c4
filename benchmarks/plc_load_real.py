"""Benchmark: PLC response time during REAL pivot calibrations, daemon work only.

Three kinds of process on 127.0.0.1, each started in its own process group on free ports:

- `pivotd sim-cell --scene S --robot-port 0 --frames-dir D --frame-interval 0` under
  ``nice -n 10``: the robot controller on Modbus TCP and both cameras' frames rendered into
  D/x and D/y. It stands in for the cell's hardware: on a real cell the robot controller and
  the cameras have their own CPUs, so it runs at a lower priority than the daemon here;
- `pivotd run` with the ``modbus-tcp`` robot on the sim-cell's port and ``folder`` cameras on
  D/x, D/y (``settle_s: 0, wait_for_new: true, only_after_grab: true``): the real daemon,
  doing only its own work (drivers, vision, solve, PLC server, persistence, reports);
- the PLCs: N Modbus TCP clients (default 20, raw-socket FC3 frames as in plc_load.py) in one
  process, each polling at R Hz (default 20), alternating the status block (0-15) and the
  result block (32-54), their polls spread evenly over the period.

This process drives the jobs with pivotd.plc.client.PlcClient, as a PLC program does: Reset,
Start job 1 tool 1, wait for DONE_SEQ, again, back to back.

Per round: an idle phase (daemon ready, no job) then a phase of the same length during
calibrations (the clients start once the first calibration is in Execute). Round trip = request
written -> whole answer read, in the clients' process. Printed per round and over all rounds:
p50/p95/p99/max, ratio p99(jobs)/p99(idle) and p99(jobs)/target, the load average and the CPU
time each process used per phase.

With ``--embedded`` there is no sim-cell: `pivotd run` holds the whole
simulated cell (``sim`` robot and cameras on ``--scene``), as with the default config;
``--embedded processes`` is the default config: the cameras' frames rendered in the cell's
render worker processes (``sim.render_processes: true``), the per-view vision and the report
in the daemon's worker processes (``worker_processes: true``); ``--embedded threads`` is the
daemon as one process (both ``false``: render, vision and report on threads);
``--embedded both`` measures threads (the baseline) then processes in the same
run and prints the ratios of the two. The child processes' CPU is shown as ``workers``, the
daemon's own per thread (the loop is the main thread; "python": unnamed threads).

Run: .venv/bin/python benchmarks/plc_load_real.py [--clients 20] [--rate 20] [--seconds 20]
     [--rounds 3] [--scene tests/e2e/scenes/small-frames.yaml] [--sim-cpus 1]
     [--embedded {processes,threads,both}] [--http off|on|watched]
``--http off|on|watched``: the status page off (``http: null``), on with nobody
looking, or on and watched: one browser-like client holding the SSE stream open (fetching the
results and both overlay PNGs as the page does on every event) and a Prometheus-like scraper
reading /metrics and /api/status every second, in their own process at nice 19 (on a cell
the browser and Prometheus run on other machines).

Exit status 1 when the round-trip p99 during calibrations (all samples; with --embedded both:
of the render processes) misses 5 ms.
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from plc_load import TARGET_P99_S, _clients, _line, _stats  # noqa: E402

from pivotd.plc import client as plc  # noqa: E402
from tests.e2e.e2e_support import (  # noqa: E402
    DaemonProc,
    SimCellProc,
    error_um,
    true_tcp_mm,
    write_daemon_config,
)

DEFAULT_SCENE = REPO / "tests" / "e2e" / "scenes" / "small-frames.yaml"
CLK_TCK = os.sysconf("SC_CLK_TCK")


def clients_process(conn: Any) -> None:
    """The PLCs' process. ("run", port, clients, rate, seconds) -> the round trips (s)."""
    while True:
        msg = conn.recv()
        if msg == "quit":
            return
        _, port, clients, rate, seconds = msg
        conn.send(asyncio.run(_clients(port, clients, rate, seconds)))


def watcher_process(url: str, stop: Any, counts: Any) -> None:
    """The page and Prometheus (``--http watched``): an SSE reader that fetches what the page
    fetches on each event, and a 1 s scrape of /metrics and /api/status."""
    import json

    import aiohttp

    # the browser and Prometheus run on other machines, not on the cell PC: keep this stand-in
    # for them from taking CPU from the daemon and the PLC clients here
    os.nice(19)

    async def page(session: aiohttp.ClientSession) -> None:
        image_key = None
        async with session.get(url + "api/events") as r:
            kind = None
            async for raw in r.content:
                line = raw.decode().rstrip("\n")
                if line.startswith("event: "):
                    kind = line[7:]
                elif line.startswith("data: "):
                    counts[0] += 1
                    data = json.loads(line[6:])
                    if kind == "result":
                        async with session.get(url + f"api/results?tool={data['tool_id']}") \
                                as rr:
                            await rr.read()
                    elif kind == "status" and data.get("image") and \
                            data["image"]["key"] != image_key:
                        image_key = data["image"]["key"]
                        for view in ("x", "y"):
                            async with session.get(url + data["image"][view].lstrip("/")) \
                                    as ri:
                                await ri.read()
                if stop.is_set():
                    return

    async def scrape(session: aiohttp.ClientSession) -> None:
        while not stop.is_set():
            for path in ("metrics", "api/status"):
                async with session.get(url + path) as r:
                    await r.read()
                counts[1] += 1
            await asyncio.sleep(1.0)

    async def main() -> None:
        async with aiohttp.ClientSession() as session:
            tasks = [asyncio.ensure_future(page(session)), asyncio.ensure_future(scrape(session))]
            while not stop.is_set():
                await asyncio.sleep(0.2)
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    asyncio.run(main())


def cpu_s(pid: int) -> float:
    """utime + stime of ``pid`` (s), from /proc (0 once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def children_cpu_s(pid: int) -> float:
    """utime + stime (s) of the live child processes of ``pid`` (the render workers)."""
    total = 0.0
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            total += (int(fields[11]) + int(fields[12])) / CLK_TCK
    return total


class ThreadCpu:
    """CPU time (s) of the threads of process ``pid`` grouped by OS thread name (the daemon
    names its workers; a pool's index stripped), sampled every ``period_s`` by a thread of
    this process so that short-lived threads (a job's view workers) are counted too (up to
    their last sample). The main thread (tid == pid: the event loop) is "loop"."""

    def __init__(self, pid: int, period_s: float = 0.1) -> None:
        import threading

        self.pid, self.period_s = pid, period_s
        self._last: dict[int, float] = {}
        self.totals: dict[str, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._sample()
        self.first = dict(self.totals)  # the threads' CPU before the phase
        self._thread.start()

    def _sample(self) -> None:
        for stat in Path(f"/proc/{self.pid}/task").glob("*/stat"):
            try:
                head, tail = stat.read_text().rsplit(")", 1)
            except OSError:
                continue
            tid = int(head.split(" ", 1)[0])
            name = ("loop" if tid == self.pid else
                    head.split("(", 1)[1].rstrip("_0123456789-") or "?")
            fields = tail.split()
            now = (int(fields[11]) + int(fields[12])) / CLK_TCK
            self.totals[name] = self.totals.get(name, 0.0) + now - self._last.get(tid, 0.0)
            self._last[tid] = now

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self._sample()

    def stop(self) -> dict[str, float]:
        self._stop.set()
        self._thread.join()
        self._sample()
        return self.totals


class _Renderers:
    """The daemon's child processes (render, view and report workers), for the CPU line."""

    name = "workers"

    def __init__(self, daemon: DaemonProc) -> None:
        self.daemon = daemon

    @property
    def pid(self) -> int:
        return -1


def _cpu(proc: Any) -> float:
    if isinstance(proc, _Renderers):
        return children_cpu_s(proc.daemon.pid)
    return cpu_s(proc.pid)


def embedded_config(folder: Path, scene: Path, render_processes: bool) -> Path:
    """The default config's cell (sim robot, sim cameras on ``scene``) in `pivotd run`."""
    import yaml

    path = write_daemon_config(folder, 0, frames_dir=None, sim_scene=scene.resolve(),
                               name=f"pivotd-{'processes' if render_processes else 'threads'}"
                               ".yaml")
    config = yaml.safe_load(path.read_text())
    config["robot"] = {"driver": "sim"}
    config["sim"] = {"scene": str(scene.resolve()), "render_processes": render_processes}
    # the baseline ("threads") is the daemon as one process: the vision and the report on
    # threads too; "processes" is the default (worker processes for both)
    config["worker_processes"] = render_processes
    config["state_dir"] = str(folder / ("state-processes" if render_processes
                                        else "state-threads"))
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path


class Calibrations:
    """Back-to-back pivot calibrations of tool 1 through PlcClient, until stopped."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.results: list[tuple[plc.PlcResult, float]] = []
        self.stop = asyncio.Event()
        self.executing = asyncio.Event()

    async def run(self) -> None:
        async with plc.PlcClient("127.0.0.1", self.port) as client:
            while not self.stop.is_set():
                status = await client.read_status()
                if status.state == plc.ABORTED:  # a failed calibration: Clear first
                    await client.clear()
                await client.reset()
                started = time.monotonic()
                seq = await client.start(plc.JOB_PIVOT, 1)
                await client.wait_state(plc.EXECUTE, plc.COMPLETE, timeout_s=30)
                self.executing.set()
                result = await client.wait_done(seq, timeout_s=300, check=False)
                self.results.append((result, time.monotonic() - started))


async def jobs_phase(port: int, conn: Any, request: tuple) -> tuple[list[float], Calibrations]:
    jobs = Calibrations(port)
    task = asyncio.create_task(jobs.run())
    try:
        await asyncio.wait_for(jobs.executing.wait(), 60)
        conn.send(request)
        rtt = await asyncio.get_running_loop().run_in_executor(None, conn.recv)
        jobs.stop.set()
        await asyncio.wait_for(task, 300)  # the calibration under way finishes
    finally:
        if not task.done():
            task.cancel()
    return rtt, jobs


def measure(args: argparse.Namespace, folder: Path, ours: Any, mode: str) -> dict[str, Any]:
    """One cell (``mode``: "sim-cell", "processes" or "threads"), ``args.rounds`` rounds of
    an idle and a calibrations phase; the round trips and figures."""
    procs: list[Any] = []
    phases: dict[str, list[float]] = {"idle": [], "jobs": []}
    rounds: list[tuple[str, dict[str, float], str]] = []
    calibrations: list[tuple[plc.PlcResult, float]] = []
    try:
        if mode == "sim-cell":
            sim = SimCellProc(folder, args.scene)
            sim.args = ["nice", "-n", "10", *sim.args]
            if args.sim_cpus is not None:
                sim.args = ["taskset", "-c", args.sim_cpus, *sim.args]
            procs.append(sim)
            sim.start()
            assert sim.frames_dir is not None
            config = write_daemon_config(folder, sim.robot_port, frames_dir=sim.frames_dir)
        else:
            config = embedded_config(folder, args.scene, mode == "processes")
        http = ["http=null"] if args.http == "off" else ["http.port=0"]
        # the clients all come from 127.0.0.1: above the default per-address cap (4)
        caps = [f"plc.max_connections={args.clients + 8}",
                f"plc.max_connections_per_address={args.clients + 8}"]
        daemon = DaemonProc(folder, config, overrides=[*http, *caps], name=f"daemon-{mode}")
        procs.append(daemon)
        daemon.start()
        if args.http == "watched":
            import re

            match = re.search(r"status page on (http://\S+/)", daemon.log())
            assert match, "the daemon did not log its status page"
            ctx = mp.get_context("spawn")
            watch_stop = ctx.Event()
            watch_counts = ctx.Array("l", 2)
            watcher = ctx.Process(target=watcher_process,
                                  args=(match.group(1), watch_stop, watch_counts), daemon=True)
            watcher.start()
        if mode != "threads":  # the daemon's worker processes (and render processes)
            procs.append(_Renderers(daemon))
        time.sleep(1.0)
        for k in range(1, args.rounds + 1):
            for phase in ("idle", "jobs"):
                request = ("run", daemon.plc_port, args.clients, args.rate, args.seconds)
                cpu0 = {p.name: _cpu(p) for p in procs}
                threads = ThreadCpu(daemon.pid)
                t0 = time.monotonic()
                if phase == "idle":
                    ours.send(request)
                    rtt = ours.recv()
                    extra = ""
                else:
                    rtt, jobs = asyncio.run(jobs_phase(daemon.plc_port, ours, request))
                    calibrations += jobs.results
                    failed = sum(1 for r, _ in jobs.results if not r.ok)
                    extra = f" ({len(jobs.results)} calibrations, {failed} failed)"
                wall = time.monotonic() - t0
                cpu = ", ".join(f"{p.name} {100 * (_cpu(p) - cpu0[p.name]) / wall:.0f} %"
                                for p in procs)
                phases[phase] += rtt
                busy = sorted(((100 * (v - threads.first.get(k, 0.0)) / wall, k)
                               for k, v in threads.stop().items()), reverse=True)
                cpu += "; daemon threads " + ", ".join(f"{k} {v:.0f} %" for v, k in busy
                                                       if v >= 1.0)
                rounds.append((f"{mode} round {k} {phase}{extra}", _stats(rtt),
                               f"CPU {cpu}, load avg {os.getloadavg()[0]:.2f}"))
                print(f"{rounds[-1][0]}: p99 {rounds[-1][1]['p99']:.2f} ms; {rounds[-1][2]}",
                      flush=True)
    finally:
        if args.http == "watched" and "watcher" in locals():
            watch_stop.set()
            watcher.join(5)
            if watcher.is_alive():
                watcher.terminate()
            print(f"  watcher: {watch_counts[0]} SSE events read, {watch_counts[1]} "
                  "scrapes of /metrics and /api/status")
        for proc in reversed(procs):
            if not isinstance(proc, _Renderers):
                proc.stop()
    return {"phases": phases, "rounds": rounds, "calibrations": calibrations}


def report(args: argparse.Namespace, mode: str, figures: dict[str, Any]) -> dict[str, float]:
    """Print one cell's figures; the all-samples stats during calibrations."""
    truth = true_tcp_mm(args.scene)
    calibrations = figures["calibrations"]
    good = [(r, s) for r, s in calibrations if r.ok]
    print(f" {mode}:")
    if calibrations:
        walls = [s for _, s in calibrations]
        codes = [str(r.code) for r, _ in calibrations if not r.ok]
        print(f"  calibrations: {len(calibrations)}, {len(codes)} failed"
              + (f" (codes {', '.join(codes)})" if codes else "")
              + f"; {statistics.median(walls):.1f} s each (median)"
              + (f"; TCP error vs truth max "
                 f"{max(error_um(r.tcp_mm, truth) for r, _ in good):.1f} um" if good else ""))
    print("  round trip (client side):")
    for label, stats, cpu in figures["rounds"]:
        print(_line(label.split(" (")[0], stats) + f"  [{cpu}]")
    idle, during = _stats(figures["phases"]["idle"]), _stats(figures["phases"]["jobs"])
    print(_line("all idle (baseline)", idle))
    print(_line("all during calibrations", during))
    median_p99 = statistics.median(s["p99"] for label, s, _ in figures["rounds"]
                                   if " jobs" in label)
    print(f"  median over rounds of the p99 during calibrations: {median_p99:.2f} ms")
    print(f"  ratio p99 during calibrations / idle: {during['p99'] / idle['p99']:.2f}")
    print(f"  ratio p99 during calibrations / target {TARGET_P99_S * 1e3:.0f} ms: "
          f"{during['p99'] / (TARGET_P99_S * 1e3):.2f}")
    walls = [s for _, s in calibrations]
    return {**during, "cycle_s": statistics.median(walls) if walls else float("nan")}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=20)
    parser.add_argument("--rate", type=float, default=20.0, help="polls per second per client")
    parser.add_argument("--seconds", type=float, default=20.0, help="per phase")
    parser.add_argument("--rounds", type=int, default=3, help="idle/calibration phase pairs")
    parser.add_argument("--scene", type=Path, default=DEFAULT_SCENE)
    parser.add_argument("--sim-cpus", default=None, metavar="LIST",
                        help="also pin the sim-cell to these CPUs (taskset -c LIST, e.g. 1): "
                        "its renderer then cannot take the daemon's CPUs, as the cell's "
                        "hardware does not")
    parser.add_argument("--embedded", choices=("processes", "threads", "both"), default=None,
                        help="the simulated cell inside `pivotd run` (default config's cell) "
                        "instead of a sim-cell process; its cameras render in worker "
                        "processes, in threads, or both one after the other")
    parser.add_argument("--http", choices=("off", "on", "watched"), default="off",
                        help="status page off / on / on with a page and a 1 s scraper open")
    parser.add_argument("--keep", action="store_true", help="keep the work folder")
    args = parser.parse_args()
    modes = (["sim-cell"] if args.embedded is None else
             ["threads", "processes"] if args.embedded == "both" else [args.embedded])

    folder = Path(tempfile.mkdtemp(prefix="pivotd-plc-load-real-"))
    ctx = mp.get_context("spawn")
    ours, theirs = ctx.Pipe()
    clients = ctx.Process(target=clients_process, args=(theirs,), daemon=True)
    load_before = os.getloadavg()
    results: dict[str, dict[str, Any]] = {}
    try:
        clients.start()
        for mode in modes:
            results[mode] = measure(args, folder, ours, mode)
        ours.send("quit")
        clients.join(10)
    finally:
        if clients.is_alive():
            clients.terminate()
        if not args.keep:
            shutil.rmtree(folder, ignore_errors=True)
    load_after = os.getloadavg()

    print(f"PLC server load during real pivot calibrations: {args.clients} clients x "
          f"{args.rate:g} Hz, {args.rounds} rounds of {args.seconds:g} s idle + "
          f"{args.seconds:g} s during calibrations; status block (16 regs) and result block "
          f"(23 regs) alternately; scene {args.scene.name}"
          + (f"; sim-cell pinned to CPU {args.sim_cpus}" if args.sim_cpus else "")
          + f"; status page {args.http}")
    if args.embedded is None:
        print("  processes: `pivotd run` (modbus-tcp robot, folder cameras: the daemon's own "
              "work only); `pivotd sim-cell` at nice +10 (robot controller + frame renderer: "
              "on a real cell the robot controller and the cameras have their own CPUs); the "
              "PLC clients; this driver (PlcClient handshake)")
    else:
        print("  processes: `pivotd run` holding the simulated cell (sim robot and cameras; "
              "threads: frames rendered, views located and the report drawn on threads of "
              "the daemon's process; processes: in one render process per camera, two view "
              "processes and a report process, at nice +10); the PLC clients; this driver")
    print(f"  machine: {os.cpu_count()} CPUs, load average (1/5/15 min) "
          f"{'/'.join(f'{v:.2f}' for v in load_before)} before, "
          f"{'/'.join(f'{v:.2f}' for v in load_after)} after")
    during = {mode: report(args, mode, figures) for mode, figures in results.items()}
    if len(during) == 2:
        t, p = during["threads"], during["processes"]
        print(f"  worker processes / threads (baseline, same run): p99 "
              f"{p['p99'] / t['p99']:.2f}, p95 {p['p95'] / t['p95']:.2f}, calibration wall "
              f"time {p['cycle_s'] / t['cycle_s']:.2f}")
    final = during[modes[-1]]
    return 0 if final["p99"] <= TARGET_P99_S * 1e3 else 1


if __name__ == "__main__":
    raise SystemExit(main())
