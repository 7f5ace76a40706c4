"""Worker threads that yield the CPU to the event loop.

The daemon's event loop answers the PLC and drives the robot; image work (the vision, and in
the simulated cell the renderer standing in for the cameras' hardware) runs in worker threads.
On a 2-core cell PC those workers would otherwise compete with the loop on equal terms and the
PLC's poll answers would queue behind them, so they run at a lower scheduling priority (a
higher nice value; Linux applies it per thread). And the daemon shortens the interpreter's
switch interval, so that the loop thread gets the interpreter back from a worker running
Python code within half a millisecond rather than five.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
from concurrent.futures import ThreadPoolExecutor

log = logging.getLogger(__name__)

#: How much lower than the process's own the workers' priority is (nice increment, 0-19).
WORKER_NICE_INCREMENT = 10

#: The daemon's GIL switch interval (s; Python's default is 0.005). While a worker runs
#: Python code (the vision's scikit-learn fits, the motion guard's checks), the event loop
#: thread waiting for the interpreter gets it only after this long - per wake-up, so a PLC
#: request arriving then waits at least that, more when the two view threads take turns.
#: Measured with benchmarks/plc_load_real.py on the quiet 2-vCPU machine (docs/benchmarks.md):
#: PLC p99 during calibrations 13.6-16.0 ms at 5 ms, 7.1-9.6 at 1 ms,
#: 6.0-7.4 at 0.5 ms, 6.0 at 0.2 ms; the calibrations were no slower.
GIL_SWITCH_INTERVAL_S = 0.0005


def shorten_gil_switch_interval(interval_s: float = GIL_SWITCH_INTERVAL_S) -> None:
    """Set the process's GIL switch interval to ``interval_s`` (s) unless it is shorter
    already (see GIL_SWITCH_INTERVAL_S)."""
    if sys.getswitchinterval() > interval_s:
        sys.setswitchinterval(interval_s)


def name_os_thread(name: str | None = None) -> None:
    """Give the calling thread's OS thread ``name`` (default: its Python name; Linux keeps
    15 bytes), so `top -H`, `ps -L` and /proc/PID/task/*/comm tell the workers apart
    (Python 3.11 leaves every thread named after the process). Best effort."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        pr_set_name = 15
        raw = (name or threading.current_thread().name).encode("utf-8", "replace")[:15]
        libc.prctl(pr_set_name, ctypes.c_char_p(raw), 0, 0, 0)
    except (OSError, AttributeError) as exc:
        log.debug("worker thread keeps its OS name (%s)", exc)


def lower_thread_priority(increment: int = WORKER_NICE_INCREMENT) -> None:
    """Raise the calling thread's nice value by ``increment`` (best effort, Linux per thread)
    and name its OS thread after the Python one (see name_os_thread)."""
    name_os_thread()
    try:
        tid = threading.get_native_id()
        current = os.getpriority(os.PRIO_PROCESS, tid)
        os.setpriority(os.PRIO_PROCESS, tid, min(19, current + increment))
    except (AttributeError, OSError) as exc:  # not Linux, or not permitted: keep the default
        log.debug("worker thread keeps its priority (%s)", exc)


def background_executor(workers: int, name: str) -> ThreadPoolExecutor:
    """A thread pool whose threads run below the event loop's priority."""
    return ThreadPoolExecutor(
        max_workers=workers, thread_name_prefix=name, initializer=lower_thread_priority
    )
