"""The vision and the report in worker processes (pivotd/processes.py).

The pool itself: work runs in another process at a lower priority, a dead process fails its
call with WorkerProcessDied and the next call gets a new one, a pool that cannot start falls
back to threads; pivotd's errors keep their code and details across the process boundary.
Then a real pivot calibration in the Service (sim cell, small frames) with
``worker_processes`` on: every locate and the report went to the worker processes, none
ran in the daemon's process, and the result and the report are those of a normal job.
"""

from __future__ import annotations

import asyncio
import logging
import os
import signal
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pivotd import processes
from pivotd.config import load_config
from pivotd.daemon.packml import Command, State
from pivotd.daemon.service import Service
from pivotd.errors import VisionError
from pivotd.procedure import vision_measurer
from pivotd.processes import WorkerProcessDied, WorkerProcesses
from pivotd.vision import locate
from tests.orphans import workers_outliving_a_killed_owner

REPO = Path(__file__).resolve().parents[2]
SMALL_FRAMES = REPO / "tests" / "e2e" / "scenes" / "small-frames.yaml"


def _where() -> tuple[int, int]:
    return os.getpid(), os.getpriority(os.PRIO_PROCESS, 0)


def _slow_pid() -> int:
    time.sleep(0.2)
    return os.getpid()


def _fail_vision() -> None:
    raise VisionError("no tool found in the tip region", details={"view": "x"})


def _log_warning(text: str) -> int:
    logging.getLogger("pivotd.daemon.reports").warning("from the worker: %s", text)
    logging.getLogger("pivotd.daemon.reports").debug("below the level: not sent")
    return os.getpid()


def _die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def test_work_runs_in_another_process_below_our_priority() -> None:
    workers = WorkerProcesses("test", 2)
    try:
        pids = workers.pids()
        assert len(set(pids)) == 2 and os.getpid() not in pids
        pid, nice = workers.call(_where)
        assert pid in pids
        # two calls submitted together go to the two processes (the views of a pair)
        for _ in range(3):
            both = [workers.submit(_slow_pid), workers.submit(_slow_pid)]
            assert sorted(f.result() for f in both) == sorted(pids)
        assert nice == min(19, os.getpriority(os.PRIO_PROCESS, 0)
                           + processes.PROCESS_NICE_INCREMENT)
        assert workers.in_processes
    finally:
        workers.stop()


def test_errors_keep_their_code_and_details() -> None:
    workers = WorkerProcesses("test", 1)
    try:
        with pytest.raises(VisionError) as caught:
            workers.call(_fail_vision)
        assert str(caught.value) == "no tool found in the tip region"
        assert caught.value.code == VisionError.code and caught.value.details == {"view": "x"}
    finally:
        workers.stop()


def test_worker_log_records_reach_the_daemons_loggers(
        caplog: pytest.LogCaptureFixture) -> None:
    workers = WorkerProcesses("test", 1)
    try:
        with caplog.at_level(logging.INFO, "pivotd"):
            pid = workers.call(_log_warning, "image x not written")
            for _ in range(100):  # the forwarding thread writes it shortly after
                if "from the worker" in caplog.text:
                    break
                time.sleep(0.05)
    finally:
        workers.stop()
    records = [r for r in caplog.records if r.name == "pivotd.daemon.reports"]
    assert [(r.levelno, r.getMessage()) for r in records] == [
        (logging.WARNING, "from the worker: image x not written")]
    assert records[0].process == pid != os.getpid()


def test_a_dead_process_fails_its_call_and_the_next_call_gets_a_new_one(
        caplog: pytest.LogCaptureFixture) -> None:
    workers = WorkerProcesses("test", 1)
    try:
        first = workers.pids()[0]
        with caplog.at_level(logging.ERROR, "pivotd.processes"), \
                pytest.raises(WorkerProcessDied, match="test worker process died"):
            workers.call(_die)
        assert "a test worker process died" in caplog.text
        pid, _ = workers.call(_where)
        assert pid not in (first, os.getpid())

        async def awaited() -> None:
            with pytest.raises(WorkerProcessDied):
                await workers.run(_die)
            assert (await workers.run(_where))[0] != os.getpid()

        asyncio.run(awaited())
    finally:
        workers.stop()
    with pytest.raises(RuntimeError, match="stopped"):
        workers.call(_where)


_OWNER_SCRIPT = """
import time
from pivotd.processes import WorkerProcesses
workers = WorkerProcesses("test", 2)
print(" ".join(str(p) for p in workers.pids()), flush=True)
time.sleep(600)
"""


def test_workers_end_when_the_daemon_is_killed() -> None:
    """kill -9 of the daemon (nothing shuts the pools down): its workers notice they were
    re-parented and exit within about a second."""
    assert workers_outliving_a_killed_owner(_OWNER_SCRIPT, 2) == []


def test_no_processes_falls_back_to_threads(monkeypatch: pytest.MonkeyPatch,
                                            caplog: pytest.LogCaptureFixture) -> None:
    def refuse(*args: Any, **kwargs: Any) -> Any:
        raise OSError(38, "Function not implemented: sem_open")

    monkeypatch.setattr(processes, "spawn_pool", refuse)
    workers = WorkerProcesses("test", 1)
    try:
        with caplog.at_level(logging.WARNING, "pivotd.processes"):
            assert workers.call(_where)[0] == os.getpid()
            assert workers.call(_where)[0] == os.getpid()
        assert not workers.in_processes and workers.pids() == []
        warnings = [r for r in caplog.records if "not started" in r.getMessage()]
        assert len(warnings) == 1 and "sem_open" in warnings[0].getMessage()
    finally:
        workers.stop()


def test_a_located_view_is_the_same_in_a_worker_process() -> None:
    """locate in a process returns what it returns here (pure function of the frame)."""
    from pivotd.drivers.sim.world import SimCell
    from pivotd.vision import VisionConfig

    image = np.asarray(SimCell.from_file(SMALL_FRAMES).render("x"))
    here = locate(image, "x", 0.0, 0.0, VisionConfig())
    workers = WorkerProcesses("test", 1)
    try:
        there = workers.call(locate, image, "x", 0.0, 0.0, VisionConfig())
    finally:
        workers.stop()
    assert there.method == here.method
    assert there.centre_px == pytest.approx(here.centre_px, abs=1e-9)


def test_calibration_with_worker_processes(tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    submitted: Counter[str] = Counter()
    submit = WorkerProcesses.submit

    def recording(self: WorkerProcesses, fn: Any, *args: Any) -> Any:
        name = getattr(fn, "func", fn).__name__  # the report is a functools.partial
        submitted[f"{self.name}:{name}"] += 1
        return submit(self, fn, *args)

    monkeypatch.setattr(WorkerProcesses, "submit", recording)
    in_daemon: list[str] = []

    class NoThreads:  # the thread path's view pool: refuses, so no view is located here
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            in_daemon.append("view thread pool")
            raise AssertionError("a view located in the daemon's process")

    monkeypatch.setattr(vision_measurer, "ThreadPoolExecutor", NoThreads)
    config = load_config(REPO / "config" / "pivotd.yaml", [
        f"sim.scene={SMALL_FRAMES}", "sim.render_processes=false", "http=null",
        f"state_dir={tmp_path / 'state'}", f"report_dir={tmp_path / 'reports'}",
        "plc.host=127.0.0.1", "plc.port=0"])
    assert config.worker_processes
    service = Service(config)
    seen: dict[str, Any] = {}

    async def scenario() -> None:
        await service.start()
        seen["pids"] = (service.view_workers.pids(), service.report_workers.pids())
        core = service.core
        assert core is not None
        try:
            core.command(Command.RESET, 1)
            await core.wait_state(State.IDLE, timeout=10)
            core.command(Command.START, 2, 1, 1)
            seen["state"] = await core.wait_state(State.COMPLETE, State.ABORTED, timeout=120)
            seen["record"] = core.last_by_tool.get(1)
            # a view process killed between jobs: the next job gets a new one and succeeds
            os.kill(seen["pids"][0][0], signal.SIGKILL)
            await asyncio.sleep(0.5)
            core.command(Command.RESET, 3)
            await core.wait_state(State.IDLE, timeout=10)
            core.command(Command.START, 4, 1, 1)
            seen["second"] = await core.wait_state(State.COMPLETE, State.ABORTED, timeout=120)
            seen["second_record"] = core.last_by_tool.get(1)
            seen["new_pids"] = service.view_workers.pids()
        finally:
            await service.stop()

    asyncio.run(scenario())
    assert seen["state"] == State.COMPLETE, seen.get("record")
    assert seen["second"] == State.COMPLETE, seen.get("second_record")
    # only the killed one was replaced
    killed, survivor = seen["pids"][0]
    assert killed not in seen["new_pids"] and survivor in seen["new_pids"]
    assert len(set(seen["new_pids"])) == 2
    view_pids, report_pids = seen["pids"]
    assert len(view_pids) == 2 and len(report_pids) == 1
    assert os.getpid() not in (*view_pids, *report_pids)
    # no view was located here; two per grabbed pair went to the view processes (in the tip
    # window, with the full frame to fall back on, once a pair was measured)
    assert in_daemon == []
    views = submitted["view:locate"] + submitted["view:locate_with_fallback"]
    assert views >= 2 * 2 * 8 and views % 2 == 0
    assert submitted["view:locate_with_fallback"] >= 2
    assert submitted["report:write_report"] == 2
    assert vision_measurer._view_workers is None  # stopped with the service
    # the report the process wrote: pictures, plot, summary
    folder = service.reports_written[0]
    assert len(service.reports_written) == 2
    files = {p.name for p in folder.iterdir()}
    assert {"residuals.png", "summary.json", "index.html"} <= files
    assert sum(name.endswith(".png") for name in files) >= 3
