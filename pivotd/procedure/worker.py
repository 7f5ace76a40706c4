"""The worker thread that runs image processing during a job.

The vision takes tens of milliseconds of CPU per image pair; run on the event loop it would
stall the PLC server, so jobs hand it to one dedicated worker thread. On a 2-core cell PC the
worker still competes with the event loop for CPU, and the PLC's poll answers queue behind it:
the worker therefore runs at a lower scheduling priority (a higher nice value, per thread on
Linux), so the event loop thread - the PLC server, the robot link - gets the CPU as soon as a
request arrives, and the vision takes the rest.

A pair measured while the robot moves on (seeing while moving) runs on a second such thread,
:func:`run_in_ahead_worker`: the move's own safety checks run on the first meanwhile and must
not queue behind the measurement.
"""

from __future__ import annotations

import asyncio
import functools
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

from pivotd.threads import WORKER_NICE_INCREMENT, background_executor

__all__ = ["WORKER_NICE_INCREMENT", "ahead_executor", "run_in_ahead_worker",
           "run_in_vision_worker", "vision_executor"]

T = TypeVar("T")

_executor: ThreadPoolExecutor | None = None
_ahead: ThreadPoolExecutor | None = None
_lock = threading.Lock()


def vision_executor() -> ThreadPoolExecutor:
    """The process-wide vision worker (one thread, created on first use)."""
    global _executor
    with _lock:
        if _executor is None:
            _executor = background_executor(1, "pivotd-vision")
        return _executor


def ahead_executor() -> ThreadPoolExecutor:
    """The process-wide worker of measurements behind a move (one thread, on first use)."""
    global _ahead
    with _lock:
        if _ahead is None:
            _ahead = background_executor(1, "pivotd-vision-ahead")
        return _ahead


async def run_in_ahead_worker(fn: Callable[..., T], *args: Any) -> T:
    """Run ``fn(*args)`` on the worker of measurements behind a move and await its result."""
    loop = asyncio.get_running_loop()
    return await loop.run_in_executor(ahead_executor(), functools.partial(fn, *args))


async def run_in_vision_worker(fn: Callable[..., T], *args: Any) -> T:
    """Run ``fn(*args)`` on the vision worker and await its result."""
    loop = asyncio.get_running_loop()
    return await loop.run_in_executor(vision_executor(), functools.partial(fn, *args))
