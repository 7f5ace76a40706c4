"""Worker processes for the daemon's CPU work that holds the interpreter (issue 12 part 6).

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


#: how long the first call in each new worker waits for the pool's other workers (s)
START_TIMEOUT_S = 120.0

_start_barrier: Any = None  # in a worker: the pool's start barrier until its first call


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
                 initargs: tuple[Any, ...], barrier: Any, logs: Any, level: int) -> None:
    global _start_barrier
    exit_with_parent()
    lower_process_priority(nice)
    if logs is not None:
        _forward_logs(logs, level)
    _start_barrier = barrier
    if initializer is not None:
        initializer(*initargs)


def started_pid() -> int:
    """This worker's pid, once every worker of the pool has started (the start barrier: a
    pool spawns its processes on demand and an idle one may take every call, so one such
    call per worker is what makes them all start and tells their ids)."""
    global _start_barrier
    barrier, _start_barrier = _start_barrier, None
    if barrier is not None:
        barrier.wait(START_TIMEOUT_S)
    return os.getpid()


def spawn_pool(workers: int = 1, initializer: Callable[..., Any] | None = None,
               initargs: tuple[Any, ...] = (), nice: int = PROCESS_NICE_INCREMENT,
               logs: Any = None) -> ProcessPoolExecutor:
    """A process pool of ``workers`` spawned processes at nice +``nice`` that exit with their
    parent; each runs ``initializer(*initargs)`` (module-level, picklable) first. Submit
    ``workers`` calls of :func:`started_pid` to start them all. ``logs``: a queue (of the
    spawn context) the workers send their log records to (None: their own stderr)."""
    context = multiprocessing.get_context("spawn")
    level = logging.getLogger("pivotd").getEffectiveLevel()
    return ProcessPoolExecutor(max_workers=workers, mp_context=context,
                               initializer=_init_worker,
                               initargs=(nice, initializer, initargs,
                                         context.Barrier(workers), logs, level))


class WorkerProcesses:
    """``workers`` worker processes named ``name`` (see the module docstring).

    ``warm_up``: a module-level function run once in every process as it starts (imports,
    first-use caches); ``fallback``: the executor used when no process can be started (default:
    a low-priority thread pool of the same size)."""

    def __init__(self, name: str, workers: int = 1,
                 warm_up: Callable[[], Any] | None = None,
                 nice: int = PROCESS_NICE_INCREMENT) -> None:
        self.name = name
        self.workers = workers
        self._warm_up = warm_up
        self._nice = nice
        self._lock = threading.Lock()
        self._pool: ProcessPoolExecutor | None = None
        self._fallback: Executor | None = None
        self._started: list[Future[int]] = []
        self._logs: _LogForwarder | None = None
        self._closed = False

    def start(self) -> None:
        """Start the processes now (spawn and the warm-up take ~1 s; idempotent)."""
        with self._lock:
            self._ensure()

    def _ensure(self) -> Executor:
        if self._closed:
            raise RuntimeError(f"{self.name} worker processes stopped")
        if self._pool is not None:
            return self._pool
        if self._fallback is not None:
            return self._fallback
        try:
            if self._logs is None:
                self._logs = _LogForwarder(multiprocessing.get_context("spawn"))
            self._pool = spawn_pool(self.workers, self._warm_up, (), self._nice,
                                    self._logs.queue)
            # one submission per worker starts them all (a pool starts its processes lazily)
            self._started = [self._pool.submit(started_pid) for _ in range(self.workers)]
            return self._pool
        except (OSError, ValueError, ImportError) as exc:
            from pivotd.threads import background_executor

            log.warning("%s worker processes not started (%s): the work runs in threads of "
                        "the daemon, which slows its PLC answers during jobs", self.name, exc)
            self._fallback = background_executor(self.workers, f"pivotd-{self.name}")
            return self._fallback

    def pids(self, timeout_s: float = 60.0) -> list[int]:
        """The worker processes' ids (waits for their start-up); [] when on threads."""
        with self._lock:
            self._ensure()
            started = list(self._started)
        return [f.result(timeout_s) for f in started]

    @property
    def in_processes(self) -> bool:
        """True when the work runs in processes (False: the thread fallback)."""
        with self._lock:
            return isinstance(self._ensure(), ProcessPoolExecutor)

    def submit(self, fn: Callable[..., T], *args: Any) -> Future[T]:
        """``fn(*args)`` in a worker (``fn`` module-level, arguments and result picklable)."""
        with self._lock:
            executor = self._ensure()
            try:
                return executor.submit(fn, *args)
            except BrokenProcessPool:  # died between two calls: a new process, once
                log.error("a %s worker process died; starting a new one", self.name)
                self._pool = None
                return self._ensure().submit(fn, *args)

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
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            log.error("a %s worker process died; the next call starts a new one", self.name)
            pool.shutdown(wait=False, cancel_futures=True)

    def stop(self) -> None:
        """Stop the workers (idempotent; does not wait for a call in progress)."""
        with self._lock:
            self._closed = True
            pool, self._pool = self._pool, None
            fallback, self._fallback = self._fallback, None
            logs, self._logs = self._logs, None
        for executor in (pool, fallback):
            if executor is not None:
                executor.shutdown(wait=False, cancel_futures=True)
        if logs is not None:
            logs.stop()

