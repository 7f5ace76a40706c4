"""Worker processes for the daemon's CPU work that holds the interpreter.

A worker *thread* below the event loop's priority still takes the GIL from it: while the
vision's Python (scikit-learn fits, numpy on small arrays) or the report's matplotlib runs, the
loop thread waits for the interpreter for a switch interval per wake-up and the PLC's answers
queue. Measured with py-spy during real calibrations (benchmarks/plc_load_real.py,
docs/benchmarks.md): the report thread held the GIL 43 % of the samples, the two view
threads 16 %, the vision worker 8 %. Work that is a pure function of picklable inputs runs in
a separate process instead, where it takes CPU but never the loop's interpreter.

:class:`WorkerProcesses` is a small pool of such processes: spawned (not forked: the daemon has
threads and an event loop), at a lower priority (nice +10), each exiting when the daemon that
started it is gone (a daemon killed with SIGKILL never shuts the pool down), started eagerly
with an optional warm-up (imports, caches) so the first job does not wait for a Python start-
up, sending its log records to the daemon's loggers. A process that dies fails its call with
:class:`WorkerProcessDied` and the next call gets a new process; a pool that cannot be started
at all (no /dev/shm, a sandbox without semaphores) falls back to running the work in low-
priority threads of the daemon, logged once at WARNING.
"""

from __future__ import annotations

import asyncio
import logging
import multiprocessing
import os
import threading
from collections.abc import Callable
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, TypeVar

log = logging.getLogger("pivotd.processes")

T = TypeVar("T")

#: nice increment of the worker processes (below the event loop, like the worker threads)
PROCESS_NICE_INCREMENT = 10

#: how often a worker process checks that the daemon that started it is still alive (s)
PARENT_CHECK_S = 1.0


class WorkerProcessDied(RuntimeError):
    """The worker process running a call died (killed, out of memory); the next call starts
    a new one."""


def exit_with_parent(period_s: float = PARENT_CHECK_S) -> None:
    """End this (worker) process when its parent is gone: a pool worker blocked on its call
    queue would never see EOF (it holds the queue's write end itself)."""
    import time

    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(period_s)
            if os.getppid() != parent:  # re-parented: the daemon died
                os._exit(0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def lower_process_priority(increment: int = PROCESS_NICE_INCREMENT) -> None:
    """Raise this process's nice value by ``increment`` (best effort)."""
    try:
        os.nice(increment)
    except OSError:  # not permitted: keep the priority
        pass


def _forward_logs(queue: Any, level: int) -> None:
    """In a worker: send every log record at ``level`` or above (pivotd's loggers; other
    libraries' warnings) to the daemon through ``queue`` (the logging cookbook's
    QueueHandler), where the daemon's own handlers write it (journald, tests' capture)."""
    from logging.handlers import QueueHandler

    root = logging.getLogger()
    for handler in list(root.handlers):
        root.removeHandler(handler)
    root.addHandler(QueueHandler(queue))
    root.setLevel(logging.WARNING)
    for name in ("pivotd", "drivers"):
        logging.getLogger(name).setLevel(level)


class _LogForwarder:
    """In the daemon: a thread writing the workers' log records through the daemon's
    loggers (their current level and handlers)."""

    def __init__(self, context: Any) -> None:
        self.queue = context.Queue()
        self._thread = threading.Thread(target=self._run, name="pivotd-worker-logs",
                                        daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            try:
                record = self.queue.get()
            except (EOFError, OSError):
                return
            if record is None:
                return
            logger = logging.getLogger(record.name)
            if logger.isEnabledFor(record.levelno):
                logger.handle(record)

    def stop(self) -> None:
        try:
            self.queue.put(None)
        except (OSError, ValueError):
            pass


def _init_worker(nice: int, initializer: Callable[..., Any] | None,
                 initargs: tuple[Any, ...], logs: Any, level: int) -> None:
    exit_with_parent()
    lower_process_priority(nice)
    if logs is not None:
        _forward_logs(logs, level)
    if initializer is not None:
        initializer(*initargs)


def started_pid() -> int:
    """The worker's pid: submitted once to a new pool, it starts the pool's process (a pool
    spawns its processes only on demand) and tells its id."""
    return os.getpid()


def spawn_pool(workers: int = 1, initializer: Callable[..., Any] | None = None,
               initargs: tuple[Any, ...] = (), nice: int = PROCESS_NICE_INCREMENT,
               logs: Any = None) -> ProcessPoolExecutor:
    """A process pool of ``workers`` spawned processes at nice +``nice`` that exit with their
    parent; each runs ``initializer(*initargs)`` (module-level, picklable) first. ``logs``: a
    queue (of the spawn context) the workers send their log records to (None: their own
    stderr)."""
    context = multiprocessing.get_context("spawn")
    level = logging.getLogger("pivotd").getEffectiveLevel()
    return ProcessPoolExecutor(max_workers=workers, mp_context=context,
                               initializer=_init_worker,
                               initargs=(nice, initializer, initargs, logs, level))


class _Slot:
    """One worker process: a single-process pool, its start-up call, the calls it has
    pending (a pool of several processes starts them only on demand and lets an idle one take
    every call: one pool per process makes each start at once and spreads the calls)."""

    def __init__(self, pool: ProcessPoolExecutor) -> None:
        self.pool = pool
        self.started: Future[int] = pool.submit(started_pid)
        self.pending = 0
        # the count changes in the submitting thread and in the pool's result thread
        self._count_lock = threading.Lock()

    def add(self) -> None:
        with self._count_lock:
            self.pending += 1

    def done(self, _future: Future[Any]) -> None:
        with self._count_lock:
            self.pending -= 1


class WorkerProcesses:
    """``workers`` worker processes named ``name`` (see the module docstring); a call goes to
    the process with the fewest calls pending (two views submitted together: one each).

    ``warm_up``: a module-level function run once in every process as it starts (imports,
    first-use caches). When no process can be started, a low-priority thread pool of the same
    size does the work."""

    def __init__(self, name: str, workers: int = 1,
                 warm_up: Callable[[], Any] | None = None,
                 nice: int = PROCESS_NICE_INCREMENT) -> None:
        self.name = name
        self.workers = workers
        self._warm_up = warm_up
        self._nice = nice
        self._lock = threading.Lock()
        self._slots: list[_Slot | None] = [None] * workers
        self._fallback: Executor | None = None
        self._logs: _LogForwarder | None = None
        self._closed = False

    def start(self) -> None:
        """Start the processes now (spawn and the warm-up take ~1 s; idempotent)."""
        with self._lock:
            for index in range(self.workers):
                if self._slot(index) is None:
                    break

    def _slot(self, index: int) -> _Slot | None:
        """Slot ``index``, its process started if it was not; None: the thread fallback."""
        if self._closed:
            raise RuntimeError(f"{self.name} worker processes stopped")
        if self._fallback is not None:
            return None
        slot = self._slots[index]
        if slot is not None:
            return slot
        try:
            if self._logs is None:
                self._logs = _LogForwarder(multiprocessing.get_context("spawn"))
            slot = _Slot(spawn_pool(1, self._warm_up, (), self._nice, self._logs.queue))
        except (OSError, ValueError, ImportError) as exc:
            from pivotd.threads import background_executor

            log.warning("%s worker processes not started (%s): the work runs in threads of "
                        "the daemon, which slows its PLC answers during jobs", self.name, exc)
            self._fallback = background_executor(self.workers, f"pivotd-{self.name}")
            return None
        self._slots[index] = slot
        return slot

    def pids(self, timeout_s: float = 60.0) -> list[int]:
        """The worker processes' ids (waits for their start-up); [] when on threads."""
        with self._lock:
            slots = [self._slot(i) for i in range(self.workers)]
        return [slot.started.result(timeout_s) for slot in slots if slot is not None]

    @property
    def closed(self) -> bool:
        """True once stopped."""
        return self._closed

    @property
    def in_processes(self) -> bool:
        """True when the work runs in processes (False: the thread fallback)."""
        with self._lock:
            return self._slot(0) is not None

    def submit(self, fn: Callable[..., T], *args: Any) -> Future[T]:
        """``fn(*args)`` in a worker (``fn`` module-level, arguments and result picklable)."""
        with self._lock:
            slots = [self._slot(i) for i in range(self.workers)]
            if self._fallback is not None:
                return self._fallback.submit(fn, *args)
            index = min(range(self.workers), key=lambda i: slots[i].pending)  # type: ignore
            slot = slots[index]
            assert slot is not None
            try:
                future = slot.pool.submit(fn, *args)
            except BrokenProcessPool:  # died between two calls: a new process
                log.error("a %s worker process died; starting a new one", self.name)
                self._slots[index] = None
                slot = self._slot(index)
                if slot is None:  # could not start one: the threads
                    assert self._fallback is not None
                    return self._fallback.submit(fn, *args)
                future = slot.pool.submit(fn, *args)
            slot.add()
            future.add_done_callback(slot.done)
            return future

    def call(self, fn: Callable[..., T], *args: Any) -> T:
        """``fn(*args)`` in a worker, blocking until it is done (from any thread)."""
        return self.result(self.submit(fn, *args))

    async def run(self, fn: Callable[..., T], *args: Any) -> T:
        """``fn(*args)`` in a worker, awaited (from the event loop)."""
        future = self.submit(fn, *args)
        try:
            return await asyncio.wrap_future(future)
        except BrokenProcessPool as exc:
            self._broken()
            raise WorkerProcessDied(f"the {self.name} worker process died") from exc

    def result(self, future: Future[T]) -> T:
        """The result of a :meth:`submit` (blocking); WorkerProcessDied if its process died."""
        try:
            return future.result()
        except BrokenProcessPool as exc:
            self._broken()
            raise WorkerProcessDied(f"the {self.name} worker process died") from exc

    def _broken(self) -> None:
        """Drop the slots whose process died (their next call starts a new one)."""
        dead: list[ProcessPoolExecutor] = []
        with self._lock:
            for index, slot in enumerate(self._slots):
                if slot is not None and getattr(slot.pool, "_broken", False):
                    dead.append(slot.pool)
                    self._slots[index] = None
        for pool in dead:
            log.error("a %s worker process died; the next call starts a new one", self.name)
            pool.shutdown(wait=False, cancel_futures=True)

    def stop(self, timeout_s: float = 0.0) -> None:
        """Stop the workers (idempotent): calls not started are cancelled; with ``timeout_s``
        wait up to that long (s) for the processes to end (a call in progress, a process
        still starting up: a daemon exiting under it would leave it half started)."""
        with self._lock:
            self._closed = True
            pools = [slot.pool for slot in self._slots if slot is not None]
            self._slots = [None] * self.workers
            fallback, self._fallback = self._fallback, None
            logs, self._logs = self._logs, None
        for executor in (*pools, fallback):
            if executor is not None:
                executor.shutdown(wait=False, cancel_futures=True)
        if timeout_s > 0 and pools:
            def join() -> None:
                for pool in pools:
                    pool.shutdown(wait=True)

            joiner = threading.Thread(target=join, name="pivotd-worker-stop", daemon=True)
            joiner.start()
            joiner.join(timeout_s)
            if joiner.is_alive():
                log.warning("%s worker processes still busy after %.0f s; leaving them (they "
                            "end with the daemon)", self.name, timeout_s)
        if logs is not None:
            logs.stop()
