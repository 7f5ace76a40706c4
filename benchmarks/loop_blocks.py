"""Which work blocks the daemon's event loop during real calibrations.

Evidence that does not depend on the machine's load: the daemon (:class:`Service`, the
embedded simulated cell of ``--scene``) runs in this process; a heartbeat task on its event
loop stamps the time every millisecond and a watchdog thread, seeing the stamp older than
``--threshold-ms``, samples the loop thread's stack (``sys._current_frames``) until the loop
runs again. Per stall: its length and the stack seen most often, attributed to the innermost
pivotd frame (or "waiting for the GIL / CPU" when the loop thread sat in its selector, i.e. it
was ready but another thread or process had the CPU). With ``--debug`` the loop also runs in
asyncio debug mode with ``slow_callback_duration`` = the threshold, and asyncio's own
"Executing <Handle/Task ...> took X seconds" warnings are listed.

A client thread (its own event loop) drives ``--jobs`` back-to-back pivot calibrations of
tool 1 through pivotd.plc.client.PlcClient, as a PLC program does.

Run: .venv/bin/python benchmarks/loop_blocks.py [--jobs 3] [--threshold-ms 2]
     [--scene tests/e2e/scenes/small-frames.yaml] [--render-threads] [--debug]
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import logging
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pivotd.config import load_config  # noqa: E402
from pivotd.daemon.service import Service  # noqa: E402
from pivotd.plc import client as plc  # noqa: E402
from tests.e2e.e2e_support import write_daemon_config  # noqa: E402

DEFAULT_SCENE = REPO / "tests" / "e2e" / "scenes" / "small-frames.yaml"
#: the innermost function of a thread that waits (for a lock, a queue, a socket, a timer)
_WAITING = {"wait", "get", "select", "_worker", "_wait_for_tstate_lock", "run", "_poll", "poll",
            "accept", "recv_into"}
#: stack frames of these files are the loop's own machinery, not the work that blocked it
_MACHINERY = ("asyncio/", "selectors.py", "threading.py", "concurrent/futures")


class Stall:
    """One late heartbeat: its start (monotonic s), length (s) and the sampled stacks."""

    def __init__(self, start: float) -> None:
        self.start = start
        self.length = 0.0
        self.samples: collections.Counter[tuple[str, ...]] = collections.Counter()
        # while the loop thread sat in its selector: what the other threads were running
        self.others: collections.Counter[str] = collections.Counter()

    def where(self) -> str:
        """The innermost pivotd frame of the stack seen most often (or the innermost frame
        that is not asyncio's own machinery)."""
        if not self.samples:
            return "(no sample: the watchdog itself waited for the GIL)"
        stack, _ = self.samples.most_common(1)[0]
        where = attribute(stack)
        if where.startswith("in the selector") and self.others:
            where += "; others: " + ", ".join(
                f"{name} x{n}" for name, n in self.others.most_common(2))
        return where


def attribute(stack: tuple[str, ...]) -> str:
    if stack and "selectors.py" in stack[-1]:
        return "in the selector (ready, waiting for the GIL / CPU)"
    ours = [f for f in stack if "/pivotd/" in f]
    if ours:
        inner = [f for f in stack if not any(m in f for m in _MACHINERY)]
        tail = inner[-1] if inner and inner[-1] != ours[-1] else ""
        return ours[-1] + (f" -> {tail}" if tail else "")
    inner = [f for f in stack if not any(m in f for m in _MACHINERY)]
    return inner[-1] if inner else stack[-1]


class Watchdog(threading.Thread):
    """Samples the loop thread's stack while the loop's heartbeat is late."""

    def __init__(self, loop_thread_id: int, stamp: list[float], threshold_s: float) -> None:
        super().__init__(name="loop-watchdog", daemon=True)
        self.loop_thread_id = loop_thread_id
        self.stamp = stamp
        self.threshold_s = threshold_s
        self.stalls: list[Stall] = []
        self.running = True

    def run(self) -> None:
        current: Stall | None = None
        seen = self.stamp[0]
        while self.running:
            time.sleep(0.0005)
            now = time.perf_counter()
            stamp = self.stamp[0]
            if stamp != seen:  # the loop ran: a stall in progress is over
                if current is not None:
                    current.length = stamp - current.start
                    self.stalls.append(current)
                    current = None
                seen = stamp
            if now - stamp > self.threshold_s:
                if current is None:
                    current = Stall(stamp)
                frame = sys._current_frames().get(self.loop_thread_id)
                frames = sys._current_frames()
                frame = frames.get(self.loop_thread_id)
                if frame is not None:
                    summary = traceback.extract_stack(frame)
                    stack = tuple(f"{f.filename}:{f.lineno} {f.name}" for f in summary)
                    current.samples[stack] += 1
                    if "selectors.py" in stack[-1]:
                        self._note_others(current, frames)

    def _note_others(self, stall: Stall, frames: dict[int, Any]) -> None:
        names = {t.ident: t.name for t in threading.enumerate()}
        for ident, frame in frames.items():
            if ident in (self.loop_thread_id, threading.get_ident()):
                continue
            summary = traceback.extract_stack(frame)
            if not summary or summary[-1].name in _WAITING:
                continue
            stack = [f"{f.filename}:{f.lineno} {f.name}" for f in summary]
            stall.others[f"[{names.get(ident, ident)}] {attribute(tuple(stack))}"] += 1


class CallbackCpu:
    """Every event-loop callback that used more than ``threshold_s`` of the loop thread's own
    CPU time (time.thread_time): the loop's own work, whatever the machine's load (waiting
    for the CPU or the GIL uses none). Installed around asyncio.Handle._run."""

    def __init__(self, threshold_s: float) -> None:
        self.threshold_s = threshold_s
        self.slow: list[tuple[float, float, str]] = []  # (perf_counter s, CPU s, callback)
        self.total_s = 0.0
        self.enabled = False
        self.loop_thread = 0
        self._original = asyncio.events.Handle._run

    def install(self) -> None:
        original, probe = self._original, self

        def _run(handle: asyncio.events.Handle) -> None:
            # the daemon's loop only (the PLC driver's loop in its thread is not measured)
            if not probe.enabled or threading.get_ident() != probe.loop_thread:
                original(handle)
                return
            cpu0 = time.thread_time()
            try:
                original(handle)
            finally:
                used = time.thread_time() - cpu0
                probe.total_s += used
                if used > probe.threshold_s:
                    probe.slow.append((time.perf_counter(), used, _describe(handle)))

        asyncio.events.Handle._run = _run  # type: ignore[method-assign]

    def uninstall(self) -> None:
        asyncio.events.Handle._run = self._original  # type: ignore[method-assign]


def _describe(handle: asyncio.events.Handle) -> str:
    """The task's coroutine and where it is suspended now (the await after the slow step),
    or the callback's name."""
    callback = handle._callback  # type: ignore[attr-defined]
    task = getattr(callback, "__self__", None)
    if isinstance(task, asyncio.Task):
        where = []
        coro: Any = task.get_coro()
        while coro is not None and getattr(coro, "cr_frame", None) is not None:
            frame = coro.cr_frame
            where.append(f"{Path(frame.f_code.co_filename).name}:{frame.f_lineno} "
                         f"{frame.f_code.co_name}")
            coro = getattr(coro, "cr_await", None)
        return f"task {task.get_name()} now at " + " > ".join(where[-3:]) if where \
            else f"task {task.get_name()} (done)"
    return getattr(callback, "__qualname__", repr(callback))


class GcTimes:
    """Garbage collections longer than 1 ms: (start perf_counter s, length s, generation,
    thread). A collection holds the interpreter, whichever thread triggered it."""

    def __init__(self) -> None:
        self.long: list[tuple[float, float, int, str]] = []
        self._start: dict[int, float] = {}

    def __call__(self, phase: str, info: dict[str, Any]) -> None:
        ident = threading.get_ident()
        if phase == "start":
            self._start[ident] = time.perf_counter()
        elif ident in self._start:
            length = time.perf_counter() - self._start.pop(ident)
            if length > 0.001:
                self.long.append((time.perf_counter() - length, length, info["generation"],
                                  threading.current_thread().name))


async def heartbeat(stamp: list[float], lags: list[float]) -> None:
    """Stamp the time every ms; ``lags``: how much later than asked each beat came (s)."""
    while True:
        now = time.perf_counter()
        lags.append(now - stamp[0] - 0.001)
        stamp[0] = now
        await asyncio.sleep(0.001)


def drive(port: int, jobs: int, results: list[Any]) -> None:
    """The PLC: ``jobs`` pivot calibrations of tool 1, back to back (in its own loop)."""

    async def main() -> None:
        async with plc.PlcClient("127.0.0.1", port) as client:
            for _ in range(jobs):
                await client.reset()
                started = time.monotonic()
                seq = await client.start(plc.JOB_PIVOT, 1)
                result = await client.wait_done(seq, timeout_s=300, check=False)
                results.append((result, time.monotonic() - started))

    asyncio.run(main())


class SlowCallbacks(logging.Handler):
    """asyncio debug mode's "Executing ... took X seconds" warnings."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        message = record.getMessage()
        if message.startswith("Executing"):
            self.lines.append(message)


async def run(args: argparse.Namespace, folder: Path, cpu: CallbackCpu
              ) -> tuple[Watchdog, list[Any], list[float]]:
    import yaml

    path = write_daemon_config(folder, 0, frames_dir=None, sim_scene=args.scene.resolve())
    document = yaml.safe_load(path.read_text())
    document["robot"] = {"driver": "sim"}
    document["sim"] = {"scene": str(args.scene.resolve()),
                       "render_processes": not args.render_threads}
    document["worker_processes"] = not args.render_threads
    document["report_dir"] = str(folder / "reports")
    document["logging"] = {"level": "WARNING"}
    path.write_text(yaml.safe_dump(document, sort_keys=False))
    overrides = ["http=null"]
    config = load_config(path, overrides)
    loop = asyncio.get_running_loop()
    if args.debug:
        loop.set_debug(True)
        loop.slow_callback_duration = args.threshold_ms / 1000
    service = Service(config, overrides)
    stamp = [time.perf_counter()]
    lags: list[float] = []
    beat = loop.create_task(heartbeat(stamp, lags))
    watchdog = Watchdog(threading.get_ident(), stamp, args.threshold_ms / 1000)
    watchdog.start()
    try:
        await service.start()
        lags.clear()  # from READY on
        cpu.loop_thread = threading.get_ident()
        cpu.enabled = True
        assert service.plc is not None
        port = service.plc.port
        results: list[Any] = []
        await loop.run_in_executor(None, drive, port, args.jobs, results)
    finally:
        watchdog.running = False
        await service.stop()
        beat.cancel()
    return watchdog, results, lags


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=3)
    # above 2 ms: the heartbeat's 1 ms sleep itself may take 2 ms (epoll's 1 ms resolution)
    parser.add_argument("--threshold-ms", type=float, default=3.0)
    parser.add_argument("--scene", type=Path, default=DEFAULT_SCENE)
    parser.add_argument("--render-threads", action="store_true",
                        help="the daemon as one process: render, locate and report on threads "
                        "(sim.render_processes and worker_processes false)")
    parser.add_argument("--debug", action="store_true", help="asyncio debug mode as well")
    parser.add_argument("--switch-interval", type=float, default=0.0005,
                        help="GIL switch interval (s): short, so the watchdog samples in time")
    args = parser.parse_args()
    sys.setswitchinterval(args.switch_interval)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    slow = SlowCallbacks()
    logging.getLogger("asyncio").addHandler(slow)
    import gc

    gc_times = GcTimes()
    gc.callbacks.append(gc_times)
    with tempfile.TemporaryDirectory(prefix="loop-blocks-") as tmp:
        cpu = CallbackCpu(args.threshold_ms / 1000 * 2 / 3)
        cpu.install()
        try:
            watchdog, results, lags = asyncio.run(run(args, Path(tmp), cpu))
        finally:
            cpu.uninstall()
    t0 = watchdog.stalls[0].start if watchdog.stalls else 0.0
    import numpy as np

    lag_ms = 1000 * np.asarray(lags)
    print(f"loop lag after READY (heartbeat every 1 ms, {len(lag_ms)} beats): p50 "
          f"{np.percentile(lag_ms, 50):.2f} p99 {np.percentile(lag_ms, 99):.2f} p99.9 "
          f"{np.percentile(lag_ms, 99.9):.2f} max {lag_ms.max():.2f} ms; GIL switch interval "
          f"{sys.getswitchinterval() * 1000:g} ms")
    print(f"{len(results)} calibrations: " + ", ".join(
        f"{'ok' if r.ok else 'failed'} {s:.1f} s" for r, s in results))
    print(f"{len(watchdog.stalls)} stalls > {args.threshold_ms} ms (t from the first, ms, "
          "where):")
    by_place: dict[str, list[float]] = collections.defaultdict(list)
    for stall in watchdog.stalls:
        where = stall.where()
        by_place[where].append(stall.length * 1000)
        print(f"  t {1000 * (stall.start - t0):9.1f}  {1000 * stall.length:7.2f} ms  {where}")
    print("by place (count, total ms, max ms):")
    for where, lengths in sorted(by_place.items(), key=lambda kv: -sum(kv[1])):
        print(f"  {len(lengths):4d} {sum(lengths):9.1f} {max(lengths):8.2f}  {where}")
    print(f"loop callbacks using > {1000 * cpu.threshold_s:g} ms of the loop thread's CPU "
          f"after READY: {len(cpu.slow)} (all callbacks: {cpu.total_s:.2f} s CPU)")
    for at, used, what in cpu.slow:
        print(f"  t {1000 * (at - t0):9.1f}  {1000 * used:7.2f} ms CPU  {what}")
    print(f"garbage collections > 1 ms: {len(gc_times.long)}")
    for start, length, generation, thread in gc_times.long:
        print(f"  t {1000 * (start - t0):9.1f}  {1000 * length:7.2f} ms  generation "
              f"{generation} in {thread}")
    if slow.lines:
        print("asyncio slow callbacks:")
        for line in slow.lines:
            print("  " + line[:300])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
