"""Helpers of the tests that worker processes do not outlive their owner (the render
processes, drivers/sim/render_worker.py; the view and report workers,
pivotd/processes.py)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time


def alive(pid: int) -> bool:
    """True while process ``pid`` runs (a zombie, exited but not yet reaped, is gone)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def wait_gone(pids: list[int], timeout_s: float = 10.0) -> list[int]:
    """Wait up to ``timeout_s`` for ``pids`` to end; the ones still alive."""
    deadline = time.monotonic() + timeout_s
    while any(alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    return [p for p in pids if alive(p)]


def workers_outliving_a_killed_owner(script: str, count: int) -> list[int]:
    """Run ``script`` in a new Python (it starts ``count`` worker processes and prints their
    pids on one line), kill it with SIGKILL (nothing shuts its pools down) and return the
    workers still alive 10 s later ([] when they all ended)."""
    owner = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert owner.stdout is not None
        pids = [int(p) for p in owner.stdout.readline().split()]
        assert len(pids) == count and all(alive(p) for p in pids), pids
        owner.send_signal(signal.SIGKILL)
        owner.wait(10)
        return wait_gone(pids)
    finally:
        if owner.poll() is None:
            owner.kill()
