"""The event loop serves the PLC: a real calibration's heavy work runs off its thread.

A real pivot calibration in the Service, in process, on the simulated cell with small frames.
Not a timing test (it would flake on a loaded machine): the named CPU-heavy functions are
wrapped to record the thread that runs them, and none may be the event loop's; the first-use
caches (the pose plan, the uncertainty bound's Monte-Carlo draws) must be filled at start-up,
before READY, so the first job computes none of them; and the objects alive after the
warm-up are exempt from garbage collection (a full collection walking them held the
interpreter for 0.2-0.3 s in the first job), and the GIL switch interval is shortened.
"""

from __future__ import annotations

import asyncio
import functools
import gc
import sys
import threading
from collections import defaultdict
from pathlib import Path
from typing import Any

import pytest

from pivotd.calibration import uncertainty
from pivotd.config import load_config
from pivotd.daemon import service as service_module
from pivotd.daemon.packml import Command, State
from pivotd.daemon.service import Service
from pivotd.procedure import motion, safety
from pivotd.procedure.jobs import pivot
from pivotd.threads import GIL_SWITCH_INTERVAL_S

REPO = Path(__file__).resolve().parents[2]
SMALL_FRAMES = REPO / "tests" / "e2e" / "scenes" / "small-frames.yaml"


def _recording(calls: dict[str, list[str]], name: str, fn: Any) -> Any:
    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        calls[name].append(threading.current_thread().name)
        return fn(*args, **kwargs)

    return wrapper


def test_calibration_work_runs_off_the_event_loop(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    calls: dict[str, list[str]] = defaultdict(list)
    for owner, attr in ((safety.SafetyGuard, "check_target"),
                        (motion.MotionGuard, "plan_about_pivot"),
                        (pivot, "solve_tcp"), (pivot, "estimate_with_uncertainty"),
                        (pivot, "check_solution"), (pivot, "pivot_plan"),
                        (service_module, "write_report")):
        monkeypatch.setattr(owner, attr, _recording(calls, attr, getattr(owner, attr)))
    # empty first-use caches, as in a fresh daemon
    for cache in (pivot._planned_orientations, uncertainty._draws, uncertainty._chi2_over_nu):
        cache.cache_clear()

    config = load_config(REPO / "config" / "pivotd.yaml", [
        f"sim.scene={SMALL_FRAMES}", "sim.render_processes=false", "http=null",
        # the threads this test follows (in processes: test_worker_processes.py)
        "worker_processes=false",
        f"state_dir={tmp_path / 'state'}", f"report_dir={tmp_path / 'reports'}",
        "plc.host=127.0.0.1", "plc.port=0"])
    service = Service(config)
    misses: dict[str, int] = {}
    frozen: list[int] = []
    switch: list[float] = []
    interval = sys.getswitchinterval()
    sys.setswitchinterval(0.005)  # Python's default

    async def scenario() -> str:
        loop_thread = threading.current_thread().name
        await service.start()
        frozen.append(gc.get_freeze_count())
        switch.append(sys.getswitchinterval())
        for cache in (pivot._planned_orientations, uncertainty._draws,
                      uncertainty._chi2_over_nu):
            misses[cache.__name__] = cache.cache_info().misses
        core = service.core
        assert core is not None
        try:
            core.command(Command.RESET, 1)
            await core.wait_state(State.IDLE, timeout=10)
            core.command(Command.START, 2, 1, 1)
            assert await core.wait_state(State.COMPLETE, State.ABORTED, timeout=120) == \
                State.COMPLETE, core.last_by_tool.get(1)
        finally:
            await service.stop()
        return loop_thread

    try:
        loop_thread = asyncio.run(scenario())
    finally:
        gc.unfreeze()  # the later tests in this process collect as usual
        sys.setswitchinterval(interval)
    assert frozen[0] > 100_000
    # the loop gets the interpreter back from the workers within 0.5 ms (pivotd/threads.py)
    assert switch[0] == pytest.approx(GIL_SWITCH_INTERVAL_S)
    # every one of them ran, and none on the event loop's thread
    assert set(calls) == {"check_target", "plan_about_pivot", "solve_tcp",
                          "estimate_with_uncertainty", "check_solution", "pivot_plan",
                          "write_report"}
    on_loop = {name: threads.count(loop_thread) for name, threads in calls.items()
               if loop_thread in threads}
    assert on_loop == {}
    # the first job filled no first-use cache: the warm-up did before READY
    for cache in (pivot._planned_orientations, uncertainty._draws, uncertainty._chi2_over_nu):
        assert cache.cache_info().misses == misses[cache.__name__], cache.__name__
    assert misses["_draws"] == 1 and misses["_planned_orientations"] == 1
