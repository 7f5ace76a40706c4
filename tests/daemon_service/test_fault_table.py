"""Every fault class we can inject, through the daemon, with the PackML state and error code it
ends in and the measured time to get there: the table of docs/faults.md is GENERATED here.

    .venv/bin/python -m tests.daemon_service.test_fault_table   # regenerates docs/faults.md

Under pytest every case is its own test (they spread over the suite's workers): it checks the
case's end (state, code) and that docs/faults.md lists the case with that end. Each case runs a
real pivot calibration (the in-process daemon, pivotd.daemon.service.Service, on a small-frame
copy of config/scenes/fast.yaml) and injects its fault when the job is moving the robot for the
3rd time (or before the Start, for the state dir), or arms a camera fault that strikes the next
grab. "Observable" is the first moment the daemon could know of the fault: the injection for a
robot or disk fault, the faulty grab for a camera fault, the end of the configured time-out for
a fault that is only seen by a time-out (a stalled move: move_timeout_s after the move began;
PLC heartbeat: watchdog_s after its last change). The time is from then to the end state, wall
clock. Target <= 2 s.

To add a fault: append a FaultCase to CASES (its inject coroutine gets the Ctx: service,
cell, controller, robot endpoint; set ``ctx.observable`` when the fault becomes observable,
or leave it to the injection time). New faults are added the same way.
"""

from __future__ import annotations

import asyncio
import copy
import errno
import os
import signal
import socket
import sys
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from pivotd.config import load_config
from pivotd.daemon.packml import Command, State
from pivotd.daemon.service import Service
from pivotd.devices import Devices, HealthTrackedCamera, open_cameras, open_robot
from pivotd.drivers.sim.controller import RobotFaults
from pivotd.drivers.sim.scene import CameraFault, load_scene
from pivotd.drivers.sim.world import SimCell
from pivotd.errors import StateDirNotWritable
from pivotd.procedure.motion import MotionGuard
from tests.lean import ONE_PROCESS_SETS

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
DOC = REPO / "docs" / "faults.md"
TARGET_S = 2.0


@dataclass
class Ctx:
    service: Service
    cell: SimCell
    endpoint: Any = None  # the robot's Modbus server (modbus cases)
    observable: float | None = None
    deferred: bool = False  # the inject sets ``observable`` later, when the fault shows
    observe: Callable[[], float] | None = None  # or gives it once the case has ended
    cleanups: list[Callable[[], None]] = field(default_factory=list)

    @property
    def controller(self) -> Any:
        return self.cell.controller


Inject = Callable[[Ctx], Awaitable[None]]


@dataclass(frozen=True)
class FaultCase:
    name: str
    group: str
    how: str
    inject: Inject
    state: State
    code: int
    when: str = "mid-move"  # "mid-move" (3rd move) | "before-start"
    overrides: tuple[str, ...] = ()
    modbus: bool = False
    note: str = ""


# --- injections -------------------------------------------------------------------------------
async def estop(ctx: Ctx) -> None:
    ctx.controller.trigger_estop()


async def robot_fault(ctx: Ctx) -> None:
    ctx.controller.trigger_fault(31)


def _at_next_move(ctx: Ctx, then: Callable[[], None], delay_s: float = 0.0) -> None:
    """Run ``then`` (and mark the fault observable delay_s later) when the next move starts."""
    fired = []

    def observer(number: int, start: np.ndarray, goal: np.ndarray) -> None:
        if not fired:
            fired.append(number)
            ctx.observable = time.monotonic() + delay_s
            then()

    ctx.controller.move_observers.append(observer)


async def stall(ctx: Ctx) -> None:
    """Only a time-out can tell: observable when the stalled move's in-position time-out ends
    (the motion guard's: move_timeout_s, or twice the move's duration + 2 s when longer)."""
    timeouts: list[float] = []
    guard_timeout = MotionGuard.move_timeout

    def recorded(self: MotionGuard, delta: np.ndarray, fraction: float) -> float:
        timeouts.append(guard_timeout(self, delta, fraction))
        return timeouts[-1]

    MotionGuard.move_timeout = recorded  # type: ignore[method-assign]
    ctx.cleanups.append(lambda: setattr(MotionGuard, "move_timeout", guard_timeout))
    ctx.controller.set_faults(RobotFaults(stall_move=1))
    started: list[float] = []
    _at_next_move(ctx, lambda: started.append(time.monotonic()))
    ctx.observe = lambda: started[0] + timeouts[-1]
    ctx.deferred = True


async def frozen_controller(ctx: Ctx) -> None:
    """The controller stops updating: every read returns the same snapshot (heartbeat
    frozen, still 'moving')."""
    frozen = ctx.controller.snapshot()
    ctx.controller.snapshot = lambda: frozen  # type: ignore[method-assign]


def _drop_next_request(ctx: Ctx) -> None:
    ctx.controller.set_faults(RobotFaults(
        drop_connection_after_requests=ctx.endpoint.requests_received))


async def link_lost_at_command(ctx: Ctx) -> None:
    """The connection closes right after the controller took the move command (the ACK read
    never gets an answer)."""
    _at_next_move(ctx, lambda: _drop_next_request(ctx))
    ctx.deferred = True


async def link_lost_mid_move(ctx: Ctx) -> None:
    """Closed while the daemon waits for DONE_SEQ (the move acknowledged, running)."""
    _drop_next_request(ctx)


async def link_lost_at_rest(ctx: Ctx) -> None:
    """Closed after the move is done, while the daemon grabs and measures."""
    c = ctx.controller
    while c.snapshot().moving or not c.snapshot().in_position:
        await asyncio.sleep(0.002)
    _drop_next_request(ctx)


async def slow_answers(ctx: Ctx) -> None:
    ctx.controller.set_faults(RobotFaults(slow_response_s=3.0, slow_count=3))


def camera(kind: str, view: str = "x", **extra: Any) -> Inject:
    async def inject(ctx: Ctx) -> None:
        timeout = ctx.service.config.cameras[view].get("grab_timeout_s", 2.0)
        original = ctx.cell.next_grab

        def next_grab(v: str) -> tuple[int, tuple[CameraFault, ...]]:
            number, active = original(v)
            if active and ctx.observable is None:
                # a time-out is observable when it expires (simulated s at the scene's scale)
                late = timeout / ctx.cell.clock.time_scale if kind in ("timeout", "slow") else 0
                ctx.observable = time.monotonic() + late
            return number, active

        ctx.cell.next_grab = next_grab  # type: ignore[method-assign]
        ctx.deferred = True
        ctx.cell.set_camera_faults([CameraFault(kind=kind, camera=view, from_grab=1, grabs=1,
                                                **extra)])
    return inject


async def stale_frames(ctx: Ctx) -> None:
    """A frozen camera: from now on both cameras deliver the last frame again (what a
    free-running camera or a queued stream buffer gives)."""
    last: dict[str, Any] = {}
    original = ctx.cell.render_frame

    def render_frame(view: str, *args: Any, **kwargs: Any) -> Any:
        if view in last:
            if ctx.observable is None:
                ctx.observable = time.monotonic()
            return last[view]
        frame = original(view, *args, **kwargs)
        last[view] = frame
        return frame

    # the frame of the pose in progress is the last fresh one
    ctx.cell.render_frame = render_frame  # type: ignore[method-assign]
    ctx.deferred = True


async def heartbeat_lost(ctx: Ctx) -> None:
    """The PLC stops writing HEARTBEAT_IN (it was written every 0.1 s until now)."""
    task = ctx.service.__dict__.pop("_test_heartbeat", None)
    if task is not None:
        task.cancel()
    ctx.observable = time.monotonic() + ctx.service.config.plc.watchdog_s


async def disk_full(ctx: Ctx) -> None:
    store = ctx.service.store

    def write(fd: int, data: bytes) -> int:
        ctx.observable = time.monotonic()
        raise OSError(errno.ENOSPC, "No space left on device")

    store._write = write  # type: ignore[method-assign]
    ctx.deferred = True


async def state_dir_read_only(ctx: Ctx) -> None:
    store = ctx.service.store

    def check() -> None:
        ctx.observable = ctx.observable or time.monotonic()
        raise StateDirNotWritable(f"state_dir {store.state_dir}: not writable (Read-only file "
                                  "system)")

    store.check_writable = check  # type: ignore[method-assign]


CASES: list[FaultCase] = [
    FaultCase("robot e-stop", "robot", "e-stop pressed during the 3rd move", estop,
              State.ABORTED, 204),
    FaultCase("robot fault", "robot", "controller fault 31 during the 3rd move", robot_fault,
              State.ABORTED, 203),
    FaultCase("robot stall", "robot", "the next move stops half way, never in position "
              "(move_timeout_s 1 s)", stall, State.ABORTED, 202,
              overrides=("calibration.move_timeout_s=1",)),
    FaultCase("frozen controller", "robot", "every status read returns the same snapshot "
              "(heartbeat frozen, 'moving')", frozen_controller, State.ABORTED, 207,
              overrides=("calibration.move_timeout_s=1",),
              note="the driver sees the controller's HEARTBEAT stand still (within 1 s), "
                   "before the move time-out"),
    FaultCase("robot link lost: at the command", "robot", "Modbus TCP closed right after the "
              "controller took the move command", link_lost_at_command, State.ABORTED, 201,
              modbus=True),
    FaultCase("robot link lost: waiting for done", "robot", "Modbus TCP closed during the "
              "move (acknowledged, not done)", link_lost_mid_move, State.ABORTED, 201,
              modbus=True),
    FaultCase("robot link lost: at rest", "robot", "Modbus TCP closed after the move, while "
              "the daemon grabs", link_lost_at_rest, State.ABORTED, 201, modbus=True),
    FaultCase("robot slow answers", "robot", "3 answers delayed by 3 s (Modbus TCP)",
              slow_answers, State.ABORTED, 202, modbus=True,
              note="time from the injection: a slow answer is only known when the driver's "
                   "request time-out and its retry have run out"),
    FaultCase("camera lost", "camera", "x camera disconnects at the next grab",
              camera("disconnect"), State.ABORTED, 301),
    FaultCase("camera timeout", "camera", "y camera: no frame at the next grab",
              camera("timeout", "y"), State.ABORTED, 302),
    FaultCase("camera blank", "camera", "x camera: a black frame", camera("blank"),
              State.ABORTED, 303),
    FaultCase("camera saturated", "camera", "y camera: a grossly over-exposed frame",
              camera("saturated", "y"), State.ABORTED, 303),
    FaultCase("tool out of view", "camera", "y camera: the tool not in the frame",
              camera("out_of_view", "y"), State.ABORTED, 401),
    FaultCase("camera stale / frozen", "camera", "both cameras repeat their last frame from "
              "the 3rd move on", stale_frames, State.ABORTED, 305,
              note="found at the pose by the image-follows-the-motion check (305); the "
                   "residual plausibility check (406) at the solve is the second line"),
    FaultCase("PLC heartbeat lost", "plc", "the PLC stops writing HEARTBEAT_IN "
              "(plc.watchdog_s 1 s)", heartbeat_lost, State.HELD, 601,
              overrides=("plc.watchdog_s=1",)),
    FaultCase("disk full", "disk", "every write of results.jsonl fails with ENOSPC",
              disk_full, State.ABORTED, 104),
    FaultCase("state dir read-only", "disk", "the state dir probe fails (EROFS) at the Start",
              state_dir_read_only, State.ABORTED, 103, when="before-start",
              note="before any move: the robot did not move"),
]


# --- the runner -------------------------------------------------------------------------------
def _scene(folder: Path) -> Path:
    data = yaml.safe_load((REPO / "config" / "scenes" / "fast.yaml").read_text())
    data = copy.deepcopy(data)
    for view in ("x", "y"):
        data.setdefault("cameras", {}).setdefault(view, {}).update(width_px=1024,
                                                                   height_px=1024)
    path = folder / "scene.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def run_case(case: FaultCase, folder: Path) -> dict[str, Any]:
    scene = _scene(folder)
    cell = SimCell.from_scene(load_scene(scene))
    endpoint = None
    overrides = [f"sim.scene={scene}", f"state_dir={folder / 'state'}",
                 f"report_dir={folder / 'reports'}", "plc.port=0", "logging.level=WARNING",
                 *ONE_PROCESS_SETS, *case.overrides]
    if case.modbus:
        endpoint = await cell.start_robot_tcp("127.0.0.1", _free_port())
        overrides += ["robot.driver=modbus-tcp", "robot.host=127.0.0.1",
                      f"robot.port={endpoint.port}"]
    config = load_config(REPO / "config" / "pivotd.yaml", overrides)

    def opener(cfg: Any) -> Devices:
        robot = open_robot(cfg, cell)
        cameras = open_cameras(cfg, cell)
        flags = {n: False for n in cameras}
        return Devices(robot=robot, cameras={n: HealthTrackedCamera(c, flags)
                                             for n, c in cameras.items()},
                       sim_cell=cell, camera_ok=flags)

    service = Service(config, device_opener=opener)
    await service.start()
    ctx = Ctx(service, cell, endpoint)
    core = service.core
    assert core is not None
    heartbeat = None
    if config.plc.watchdog_s:
        async def beat() -> None:
            while True:
                core._heartbeat_in_changed()  # as a PLC write of HEARTBEAT_IN does
                await asyncio.sleep(0.1)
        heartbeat = asyncio.get_running_loop().create_task(beat())
        service.__dict__["_test_heartbeat"] = heartbeat
    moves_before = cell.controller.moves_accepted
    try:
        core.command(Command.RESET, 1)
        await core.wait_state(State.IDLE, timeout=10)
        if case.when == "before-start":
            await case.inject(ctx)
        core.command(Command.START, 2, 1, 1)
        if case.when == "mid-move":
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                s = cell.controller.snapshot()
                if cell.controller.moves_accepted - moves_before >= 3 and s.moving:
                    break
                await asyncio.sleep(0.002)
            injected = time.monotonic()
            await case.inject(ctx)
            if ctx.observable is None and not ctx.deferred:
                ctx.observable = injected
        end = await core.wait_state(State.ABORTED, State.HELD, State.COMPLETE, State.STOPPED,
                                    timeout=120)
        t_end = time.monotonic()
        if ctx.observe is not None:
            ctx.observable = ctx.observe()
        observable = ctx.observable if ctx.observable is not None else t_end
        return {"case": case, "state": end, "code": core.error_code,
                "seconds": max(t_end - observable, 0.0),
                "moves": cell.controller.moves_accepted - moves_before}
    finally:
        for cleanup in ctx.cleanups:
            cleanup()
        if heartbeat is not None:
            heartbeat.cancel()
        await service.stop()
        await cell.stop()


# --- SIGTERM / SIGKILL mid-move: the daemon as a process ----------------------------------------
def _process_rows(folder: Path, signals: tuple[signal.Signals, ...]) -> list[dict[str, Any]]:
    """`pivotd run` with the embedded simulated cell, killed by a signal during its 3rd move
    (found from the PLC's POSE_INDEX); SIGTERM: the time to a stopped robot and an exited
    daemon; SIGKILL: the time to a restarted daemon that shows the last result again."""
    sys.path.insert(0, str(REPO / "benchmarks"))
    import crash  # benchmarks/crash.py: the process helpers

    from pivotd.plc import client as plc

    rows = []
    for sig in signals:
        work = folder / sig.name
        work.mkdir()
        port = crash.free_port()
        config = crash.write_config(work, port)
        scene = _scene(work)
        text = config.read_text().replace(str(REPO / "config" / "scenes" / "fast.yaml"),
                                          str(scene))
        config.write_text(text)
        proc = crash.start_daemon(config, work, 0)
        crash.wait_ready(work, 0, proc)

        async def until_pose(n: int, port: int = port) -> None:
            async with plc.PlcClient("127.0.0.1", port) as client:
                await client.reset()
                await client.start(plc.JOB_PIVOT, 1)
                while (await client.read_status()).pose_index < n:
                    await asyncio.sleep(0.01)

        asyncio.run(until_pose(3))
        t0 = time.monotonic()
        os.killpg(proc.pid, sig)
        code = proc.wait(timeout=60)
        t_exit = time.monotonic() - t0
        if sig == signal.SIGTERM:
            rows.append({"name": "SIGTERM mid-move", "group": "process",
                         "how": "SIGTERM to the daemon at pose 3",
                         "state": f"process exited ({code}) after Stopping", "code": "-",
                         "seconds": t_exit, "expected": True,
                         "note": "the job is cancelled, the robot stopped, the PLC server "
                                 "closed; systemd restarts it"})
        else:
            proc = crash.start_daemon(config, work, 1)
            crash.wait_ready(work, 1, proc)
            t_ready = time.monotonic() - t0

            async def view(port: int = port) -> Any:
                async with plc.PlcClient("127.0.0.1", port) as client:
                    return await client.read_status()

            status = asyncio.run(view())
            crash.kill9(proc)
            rows.append({"name": "SIGKILL mid-move", "group": "process",
                         "how": "SIGKILL to the daemon at pose 3, then restarted",
                         "state": f"{status.state_name} after the restart", "code":
                         status.error_code, "seconds": t_ready,
                         "expected": status.state == plc.STOPPED,
                         "note": "no result for the killed job; the history and reports are "
                                 "intact (benchmarks/crash.py); time = kill to READY again"})
        if proc.poll() is None:
            crash.kill9(proc)
    return rows


def _table(rows: list[dict[str, Any]]) -> str:
    lines = [
        "# Faults: what each one ends in",
        "",
        "Generated by `.venv/bin/python -m tests.daemon_service.test_fault_table` (do not "
        "edit by hand; add a case to `CASES` there). Each row is one real pivot calibration "
        "of the in-process daemon on a small-frame copy of `config/scenes/fast.yaml`, with "
        "the fault injected during the job's 3rd robot move (or at the Start). *Time* is "
        "wall-clock seconds from the moment the fault is observable (the injection; the "
        "faulty grab; the end of the configured time-out for a fault only a time-out can "
        f"show) to the end state (target <= {TARGET_S:g} s). Error codes: "
        "[error-codes.md](error-codes.md).",
        "",
        "| fault | class | injected | end state | error code | time (s) | <= 2 s | notes |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ok = "yes" if r["seconds"] <= TARGET_S else "**no**"
        lines.append(f"| {r['name']} | {r['group']} | {r['how']} | {r['state']} | "
                     f"{r['code']} | {r['seconds']:.2f} | {ok} | {r.get('note', '')} |")
    lines += ["", "Machine: 2 shared cores; times include the job's own cancellation and "
              "safe stop (and, for SIGKILL, the restart to READY)."]
    return "\n".join(lines) + "\n"


def _case_row(case: FaultCase, folder: Path) -> dict[str, Any]:
    r = asyncio.run(asyncio.wait_for(run_case(case, folder), timeout=180))
    return {"name": case.name, "group": case.group, "how": case.how,
            "state": State(r["state"]).name.capitalize(), "code": r["code"],
            "seconds": r["seconds"], "moves": r["moves"],
            "note": case.note + (f"; robot moves: {r['moves']}"
                                 if case.when == "before-start" else "")}


def _doc_row(name: str) -> list[str]:
    """The cells of docs/faults.md's row for the fault ``name`` (empty if it has none)."""
    for line in DOC.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells and cells[0] == name:
            return cells
    return []


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_fault_case(case: FaultCase, tmp_path: Path) -> None:
    row = _case_row(case, tmp_path)
    assert (row["state"], row["code"]) == (case.state.name.capitalize(), case.code), (
        f"{case.name}: ended {row['state']} {row['code']}, expected "
        f"{case.state.name} {case.code}")
    if case.when == "before-start":
        assert row["moves"] == 0, "the robot moved with an unwritable state dir"
    cells = _doc_row(case.name)
    assert cells[:2] == [case.name, case.group] and cells[3:5] == [
        case.state.name.capitalize(), str(case.code)], (
        f"docs/faults.md: the row of {case.name!r} is {cells}; regenerate it "
        "(python -m tests.daemon_service.test_fault_table)")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_process_fault(sig: signal.Signals, tmp_path: Path) -> None:
    (row,) = _process_rows(tmp_path, (sig,))
    assert row["expected"], row
    assert _doc_row(row["name"])[:2] == [row["name"], row["group"]], (
        f"docs/faults.md lacks {row['name']!r}")


def main() -> None:
    """Run every case and write docs/faults.md."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        rows = []
        for i, case in enumerate(CASES):
            folder = Path(tmp) / f"case{i:02d}"
            folder.mkdir()
            rows.append(_case_row(case, folder))
            print(f"{case.name}: {rows[-1]['state']} {rows[-1]['code']} "
                  f"{rows[-1]['seconds']:.2f} s", flush=True)
        rows += _process_rows(Path(tmp), (signal.SIGTERM, signal.SIGKILL))
    DOC.write_text(_table(rows))
    print(f"wrote {DOC}")


if __name__ == "__main__":
    main()
