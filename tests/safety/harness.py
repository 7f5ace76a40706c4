"""The safety fuzz harness: the daemon's core and jobs in process on the simulated cell.

One :class:`Harness` is one sequence: a DaemonCore (the PLC's state machine and job runner)
whose job factory builds the real jobs (pivotd.procedure.jobs.make_job) on the simulated
cell's controller (SimRobot) with the real motion guard, a measurer that reports the TRUE
pivot through ideal cameras unless told to lie (sign flips, x100, NaN, junk), cameras that
can time out or deliver blank frames, and the scene's fault catalogue (stall, fault and
e-stop mid-move, frozen controller heartbeat, NaN reported joints, link drops). Everything
runs on one fake clock that only a ticker task advances (``TICK_S`` per tick), so simulated
time is independent of the machine's speed and a reaction is measured in event-loop turns.

Invariants (checked by :meth:`Harness.check`):

* the cell's independent :class:`pivotd.drivers.sim.oracle.SafetyOracle` finds 0 unsafe moves
  (true tool, true geometry, the scene's obstacles and limits);
* 0 motion more than ``STOP_GRACE_S`` (0.2 s simulated) after an accepted Stop, Abort or
  Hold, an e-stop, the controller's comm watchdog tripping (link lost) or a frozen
  controller heartbeat being due for detection (1 s) - until the next accepted Start/Unhold.

Used by tests/safety/test_safety_fuzz.py (hypothesis, a few hundred examples) and
benchmarks/safety_fuzz.py (>= 10 000 sequences).
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pivotd.calibration.camera_transform import NominalCameraMapping
from pivotd.configtools import load_yaml
from pivotd.daemon.core import DaemonCore
from pivotd.daemon.packml import Command, State
from pivotd.daemon.persistence import ResultStore
from pivotd.drivers.sim.clock import SimClock
from pivotd.drivers.sim.controller import RobotFaults
from pivotd.drivers.sim.oracle import motion_after
from pivotd.drivers.sim.robot_driver import SimRobot, SimRobotSettings
from pivotd.drivers.sim.scene import DEFAULT_SCENE_PATH, scene_from_mapping
from pivotd.drivers.sim.world import SimCell
from pivotd.errors import BadFrame, CameraTimeout, VisionError
from pivotd.procedure.config import (
    SIM_CELL_KEEP_OUT,
    CameraToRobotSettings,
    KeepIn,
    ProcedureConfig,
    RepeatabilitySettings,
    VerifySettings,
)
from pivotd.procedure.jobs import CellSetup, ToolSetup, make_job
from pivotd.procedure.measure import PairShift, ViewCircle, ViewShift
from pivotd.procedure.tool_table import ToolGeometry
from pivotd.protocols import Frame

TICK_S = 0.04  # simulated seconds per ticker turn
STOP_GRACE_S = 0.2  # motion must end this long (simulated) after a stop event
HEARTBEAT_DETECT_S = 1.0  # a frozen controller heartbeat must be noticed within this
PPMM = 359.774

VISION_MODES = ("ok", "ok", "ok", "sign", "x100", "nan", "junk", "blank")
CAMERA_MODES = ("ok", "ok", "ok", "timeout", "blank")
ROBOT_FAULTS = ("stall", "fault", "estop", "freeze_heartbeat", "nan_joints")
COMMANDS = (Command.START, Command.START, Command.START, Command.STOP, Command.ABORT,
            Command.HOLD, Command.UNHOLD, Command.RESET, Command.RESET, Command.CLEAR)
STOPPING = frozenset({Command.STOP, Command.ABORT, Command.HOLD})
RESTING = frozenset({State.STOPPED, State.IDLE, State.COMPLETE, State.ABORTED, State.HELD})

_SCENE = load_yaml(DEFAULT_SCENE_PATH)


def fuzz_config(keep_in: KeepIn | None = None) -> ProcedureConfig:
    """The jobs' config of the fuzz: the default one with the sim cell's keep-out boxes, fast
    speed caps and short jobs (5 poses, 2 verify orientations, a 2^3 grid, 3 repeatability
    pairs)."""
    base = ProcedureConfig()
    # a fast robot (the fuzz scene's axes: 300 mm/s, 200 deg/s) so that a sequence costs few
    # event-loop turns; the caps are still applied (the envelope's, below the controller's)
    safety = dataclasses.replace(base.safety, keep_out=SIM_CELL_KEEP_OUT, keep_in=keep_in,
                                 job_timeout_s=120.0, max_speed_mm_s=250.0,
                                 max_speed_deg_s=180.0, near_speed_mm_s=200.0,
                                 near_speed_deg_s=150.0, descent_speed_mm_s=50.0)
    return dataclasses.replace(
        base, poses=5, reestimate_after_poses=4, move_timeout_s=5.0, grab_timeout_s=0.5,
        verify=VerifySettings(orientations_deg=((0.0, 30.0), (180.0, 30.0))),
        camera_to_robot=CameraToRobotSettings(points_per_axis=2, step_mm=0.5),
        repeatability=RepeatabilitySettings(pairs=3), safety=safety)


#: the keep-in's top in the tall cell of tool-table sequences (mm above the reference)
TALL_KEEP_IN_Z_MM = 250.0
#: the jobs' config in the tall cell (a keep-in up to TALL_KEEP_IN_Z_MM)
TALL_CONFIG = fuzz_config(KeepIn("box", (-44.0, -44.0, -19.0), (44.0, 44.0, TALL_KEEP_IN_Z_MM)))

#: SIGHUP variants: a changed keep-in (a motion section) and a changed pose count
CONFIG_VARIANTS: tuple[ProcedureConfig, ...] = (
    fuzz_config(),
    fuzz_config(KeepIn("box", (-30.0, -30.0, -15.0), (30.0, 30.0, 140.0))),
    dataclasses.replace(fuzz_config(), poses=6),
)


class FakeTime:
    """The fuzz's clock source: seconds, advanced only by :meth:`tick`."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now

    def tick(self, dt: float = TICK_S) -> None:
        self.now += dt


@dataclass
class Plan:
    """What the cameras and the vision do now (the fuzz changes it at any step)."""

    vision: str = "ok"
    camera: str = "ok"
    rng: np.random.Generator = field(default_factory=np.random.default_rng)


class FuzzCamera:
    def __init__(self, view: str, plan: Plan, cell: SimCell) -> None:
        self.name = f"fuzz-{view}"
        self.plan = plan
        self.cell = cell
        self.sequence = 0
        #: the true pivot (base, mm) when the last frame was grabbed: what that frame shows,
        #: also when it is measured later, during the next move (seeing while moving)
        self.truth_mm: np.ndarray | None = None

    async def open(self) -> None:
        return None

    async def close(self) -> None:
        return None

    async def grab(self, timeout_s: float | None = None,
                   not_before: float | None = None) -> Frame:
        # the Camera protocol's freshness instant: the fuzz's frames are made at the grab,
        # after it by construction (its clock is the harness', not time.monotonic)
        self.sequence += 1
        if self.plan.camera == "timeout":
            raise CameraTimeout(f"{self.name}: no frame (fuzz)")
        self.truth_mm = self.cell.true_pivot_mm()
        level = 0 if self.plan.camera == "blank" else 200
        return Frame(np.full((16, 16), level, np.uint8), 0.0, self.name, 1000.0, self.sequence)


class FuzzMeasurer:
    """The true pivot through ideal telecentric cameras, corrupted as ``plan.vision`` says."""

    def __init__(self, cell: SimCell, plan: Plan,
                 cameras: dict[str, FuzzCamera] | None = None) -> None:
        self.cell = cell
        self.plan = plan
        self.cameras = cameras or {}
        self.reference: dict[str, np.ndarray] = {}

    def _uv(self, view: str) -> np.ndarray:
        """The true pivot in ``view`` (px from the reference point); VisionError when it is
        outside the camera's field of view: no vision, lying or not, reports a tip it cannot
        see (this is what stops a job whose nominal TCP is grossly wrong at its reference
        pair: the guard checks paths with the nominal TCP, good to the field of view)."""
        camera = self.cameras.get(view)
        grabbed = camera.truth_mm if camera is not None else None
        p = grabbed if grabbed is not None else self.cell.true_pivot_mm()
        d = p - np.asarray(self.cell.scene.reference_mm, float)
        uv = np.array([d[2], d[0] if view == "x" else d[1]]) * PPMM
        model = self.cell.camera_models[view]
        if abs(uv[0]) > model.width_px / 2 or abs(uv[1]) > model.height_px / 2:
            raise VisionError(f"fuzz: the tip is outside the {view} camera's field of view")
        return uv

    def _circles(self) -> tuple[ViewCircle, ViewCircle]:
        out = []
        for view in "xy":
            u, v = self._lie(self._uv(view))
            r = float(self.cell.scene.tool.tip_radius_mm) * PPMM  # the mounted tool's tip
            out.append(ViewCircle((float(u), float(v)), (float(u) - r, float(v)), r, "raw"))
        return out[0], out[1]

    def _lie(self, d: np.ndarray) -> np.ndarray:
        mode = self.plan.vision
        if mode == "blank":
            raise BadFrame("fuzz: blank frame")
        if mode == "sign":
            return -d
        if mode == "x100":
            return 100.0 * d
        if mode == "nan":
            return np.full(2, math.nan)
        if mode == "junk":
            return d + self.plan.rng.uniform(-2000.0, 2000.0, 2)
        return d

    def set_reference(self, *args: Any) -> tuple[ViewCircle, ViewCircle]:
        self.reference = {v: self._uv(v) for v in "xy"}
        return self._circles()

    def shift(self, *args: Any) -> PairShift:
        views = {}
        for view in "xy":
            d = self._lie(self._uv(view) - self.reference.get(view, np.zeros(2)))
            views[view] = ViewShift((float(d[0]), float(d[1])), "raw", 1.0, {"raw": 1.0})
        return PairShift(views["x"], views["y"], 0.5)

    def locate(self, *args: Any) -> tuple[ViewCircle, ViewCircle]:
        return self._circles()


@dataclass
class Event:
    """Something that must stop motion at simulated time ``t`` (+ ``grace``)."""

    kind: str
    t: float
    grace: float = STOP_GRACE_S


class Harness:
    """One fuzz sequence (see the module docstring). Call ``run(coro)`` for every step."""

    def __init__(self, seed: int, nominal_error_mm: tuple[float, float, float] = (0, 0, 0),
                 state_dir: Path | None = None, table: tuple[ToolGeometry, ...] = (),
                 mounted: int | None = None) -> None:
        """``table``: a tool table (the PLC's TOOL_ID picks the job's tool from it; empty:
        tool 1 with the scene's TCP + ``nominal_error_mm``); ``mounted``: the table's tool
        really in the gripper (its nominal TCP + ``nominal_error_mm``, its tip radius)."""
        self.loop = asyncio.new_event_loop()
        self.rng = np.random.default_rng(seed)
        self.plan = Plan(rng=self.rng)
        self.time = FakeTime()
        self.clock = SimClock(1.0, monotonic=self.time)
        robot = dict(_SCENE["robot"], max_speed_mm_s=300.0, max_speed_deg_s=200.0,
                     accel_mm_s2=3000.0, accel_deg_s2=2000.0, settle_s=0.04)
        self.table = {t.tool_id: t for t in table}
        self.mounted = mounted if mounted is not None else (min(self.table) if table else 1)
        tool_section = dict(_SCENE["tool"])
        obstacles = dict(_SCENE["obstacles"])
        if table:
            true = self.table[self.mounted]
            tool_section.update(true_tcp_mm=[float(a) + float(e) for a, e in zip(
                true.nominal_tcp_mm, nominal_error_mm, strict=True)],
                tip_radius_mm=true.tip_radius_mm)
            # a tall cell: the standoff of a short tool named with a long one in the table
            # lifts the flange by the difference (up to 160 mm); home holds every tool's tip
            # 40 mm above the reference point
            longest = max(float(np.linalg.norm(t.tcp)) for t in table)
            robot["limits"] = {"lower": dict(robot["limits"]["lower"]),
                               "upper": dict(robot["limits"]["upper"], z=450.0)}
            robot["home"] = {"x": 0.0, "y": 0.0, "z": longest + 40.0}
            obstacles["keep_in_max_mm"] = [50.0, 50.0, TALL_KEEP_IN_Z_MM + 11.0]
        scene = scene_from_mapping(dict(_SCENE, seed=seed % (2**31 - 1), robot=robot,
                                        tool=tool_section, obstacles=obstacles))
        self.cell = SimCell(scene, self.clock)
        self.oracle = self.cell.oracle()
        self.robot = SimRobot("robot", self.cell.controller,
                              SimRobotSettings(move_timeout_s=5.0, poll_interval_s=0.0),
                              timeout_clock=self.time)
        self.cameras = (FuzzCamera("x", self.plan, self.cell),
                        FuzzCamera("y", self.plan, self.cell))
        self.measurer = FuzzMeasurer(self.cell, self.plan,
                                     dict(zip("xy", self.cameras, strict=True)))
        nominal = np.asarray(scene.tool.true_tcp_mm) + np.asarray(nominal_error_mm, float)
        self.tool = ToolSetup(1, tuple(float(v) for v in nominal))  # type: ignore[arg-type]
        # the guard's contract (docs/safety.md, "Manual moves"): the mounted tool is one of
        # the table's, its true TCP within the tool check's distance of that entry. A job
        # checks this with its own images before it moves near the cameras; a CLI `robot
        # move` cannot, so its moves with a tool outside the table are counted apart
        # (``outside_contract``), not as the guard's failures
        self.tool_in_table = bool(np.linalg.norm(nominal_error_mm)
                                  <= self._config_for(table).safety.tool_check.max_tip_error_mm)
        self.cli_tokens: set[int] = set()
        self.setup = CellSetup((0.0, 0.0, 0.0), NominalCameraMapping(PPMM),
                               joint_limits=self.cell.controller.settings.limits)
        self.config = self._config_for(table)
        self._tmp = None
        if state_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="pivotd-fuzz-")
            state_dir = Path(self._tmp.name)
        self.store = ResultStore(state_dir)
        # the state dir probe runs on an executor thread in real time, while the fake clock
        # races on: the fuzz's jobs would start only after many simulated seconds (the probe
        # itself is tested in tests/daemon_service)
        self.store.check_writable = None  # type: ignore[assignment,method-assign]
        self.core = DaemonCore(self._job, sorted(self.table) or [1], self.store,
                               safe_stop=self._safe_stop, clearing=self._clearing)
        self.jobs_started: list[tuple[int, float]] = []  # (named tool, simulated start time)
        self.checked: list[tuple[int, np.ndarray, np.ndarray]] = []  # (token, start, target)
        self._start_checked: set[int] = set()  # move records found checked
        self.cli = {"moves": 0, "refused": 0}
        self.cli_errors: list[BaseException] = []
        self._cli_tasks: list[asyncio.Task[None]] = []
        self.seq = 0
        self.events: list[Event] = []
        self.allow_motion_at: list[float] = []  # accepted Start / Unhold times
        self.reloads = {"taken": 0, "refused": 0}
        self._ticker: asyncio.Task[None] | None = None
        # a frozen heartbeat armed: the controller's move count then (the freeze begins with
        # the first move it accepts after arming, fault move 1)
        self._freeze_armed_after: int | None = None
        self._verdicts: dict[int, Any] = {}
        self._link_restore: asyncio.Task[None] | None = None
        # (module, attribute, original) of what _job replaces, put back by close(): the next
        # test in this worker process must get the real vision worker
        self._patched: list[tuple[Any, str, Any]] = []
        self.run(self._start())

    # --- plumbing ---------------------------------------------------------------------------
    def _job(self, job_id: int, tool_id: int) -> Any:
        import pivotd.procedure.jobs.base as base
        import pivotd.procedure.jobs.pivot as pivot
        import pivotd.procedure.motion as motion

        # the jobs' vision work and the guard's path checks inline: on a thread they take
        # real time, during which the fake clock runs on and the controller's comm watchdog
        # would see no HEARTBEAT_IN
        for module in (base, pivot, motion):
            if not any(m is module for m, _, _ in self._patched):
                self._patched.append((module, "run_in_vision_worker",
                                      module.run_in_vision_worker))
            module.run_in_vision_worker = self._inline  # type: ignore[attr-defined]
        tool = self.tool
        if self.table:
            named = self.table[tool_id]
            tool = ToolSetup(tool_id, named.nominal_tcp_mm, tip_radius_mm=named.tip_radius_mm,
                             table=tuple(self.table.values()))
        self.jobs_started.append((tool_id, self.now()))
        job = make_job(job_id, tool, self.robot, self.cameras, self.setup, self.config,
                       measurer=self.measurer, clock=self.time)
        self._record_checks(job.guard, lambda: self.robot.lease.token)
        return job

    @staticmethod
    def _config_for(table: Any) -> Any:
        return CONFIG_VARIANTS[0] if not table else TALL_CONFIG

    def _record_checks(self, guard: Any, token: Any) -> None:
        """Remember every (start, target) the guard ``guard`` checked, with the lease token
        of its master (``token()``): a move executed from any other start was never checked."""
        original = guard.check_target

        def checked(target: Any, current: Any, kind: str) -> Any:
            result = original(target, current, kind)
            if current is not None:
                self.checked.append((token(), current.as_array(), target.as_array()))
            return result

        guard.check_target = checked

    async def _clearing(self) -> None:
        """Clearing's work, as the Service does it: a latched controller fault is reset."""
        try:
            await self.robot.reset_fault()
        except Exception:  # noqa: BLE001 - the link may be down
            pass

    async def _safe_stop(self) -> None:
        try:
            await self.robot.stop()
        except Exception:  # noqa: BLE001 - a lost link cannot be stopped through it
            pass

    async def _tick_forever(self) -> None:
        while True:
            self.time.tick()
            await asyncio.sleep(0)

    @staticmethod
    async def _inline(fn: Any, *args: Any) -> Any:
        """The vision worker, inline: in the fuzz's fake time the image work takes no time
        (the fake clock only moves when the event loop turns), so a job's pace is its moves'."""
        return fn(*args)

    async def _start(self) -> None:
        self._ticker = asyncio.get_running_loop().create_task(self._tick_forever())
        await self.robot.connect()
        await self.core.start()

    def run(self, coro: Any) -> Any:
        return self.loop.run_until_complete(coro)

    async def _wait_ticks(self, ticks: int) -> None:
        target = self.time.now + ticks * TICK_S
        while self.time.now < target:
            await asyncio.sleep(0)
            if self.core.state in RESTING and not self.cell.controller.snapshot().moving:
                # nothing runs and nothing moves: skip the idle time (saves loop turns)
                await asyncio.sleep(0)
                if self.core.state in RESTING:
                    self.time.now = max(self.time.now, target)

    def now(self) -> float:
        return self.clock.now()

    # --- steps ------------------------------------------------------------------------------
    def wait(self, ticks: int) -> None:
        self.run(self._wait_ticks(ticks))

    def command(self, command: Command, job: int = 1, tool: int = 1) -> bool:
        async def step() -> bool:
            self.seq = self.seq % 0xFFFF + 1
            t = self.now()
            accepted = self.core.command(command, self.seq, job if command == Command.START
                                         else 0, tool if command == Command.START else 0)
            if accepted and command in STOPPING:
                self.events.append(Event(command.name.lower(), t))
            if accepted and command in (Command.START, Command.UNHOLD):
                self.allow_motion_at.append(t)
            await asyncio.sleep(0)
            return accepted

        return self.run(step())

    def start_job(self, job: int, tool: int = 1) -> bool:
        """Clear / Reset as the state needs, then Start ``job`` with TOOL_ID ``tool`` (what a
        PLC program does)."""
        if self.core.state == State.ABORTED:
            self.command(Command.CLEAR)
            self.wait(2)
        if self.core.state in (State.STOPPED, State.COMPLETE):
            self.command(Command.RESET)
            self.wait(2)
        return self.command(Command.START, job, tool)

    def robot_fault(self, kind: str) -> None:
        """Arm one of the scene's robot faults for the next move (or trigger it now)."""
        controller = self.cell.controller
        t = self.now()
        if kind not in ("estop_now", "fault_now"):
            self._freeze_armed_after = None  # set_faults replaces every armed fault
        if kind == "estop_now":
            controller.trigger_estop()
            self.events.append(Event("estop", t))
        elif kind == "fault_now":
            controller.trigger_fault(17)
            self.events.append(Event("fault", t))
        elif kind == "stall":
            controller.set_faults(RobotFaults(stall_move=1, stall_fraction=float(
                self.rng.uniform(0.1, 0.9))))
        elif kind == "fault":
            controller.set_faults(RobotFaults(fault_during_move=1))
        elif kind == "estop":
            controller.set_faults(RobotFaults(estop_during_move=1))
        elif kind == "freeze_heartbeat":
            controller.set_faults(RobotFaults(freeze_heartbeat_move=1))
            # noticed within 1 s of the first move after arming: conservatively from that
            # move's start (the first frozen read is at or after it); counted by the
            # controller's move number, as the fault itself is (a move accepted in the same
            # tick, before the arming, is not the first)
            self._freeze_armed_after = controller.moves_accepted
        elif kind == "nan_joints":
            controller.set_faults(RobotFaults(nan_joints_move=1))
        elif kind == "clear":
            controller.set_faults(RobotFaults())

    def drop_link(self, ticks: int) -> None:
        """The link to the controller is lost for ``ticks`` ticks: the driver raises, and no
        HEARTBEAT_IN reaches the controller (its watchdog halts a move after comm_timeout_s)."""
        t = self.now()
        self.robot._connected = False  # noqa: SLF001 - the cable is pulled
        timeout = self.cell.controller.settings.comm_timeout_s
        if ticks * TICK_S >= timeout:
            # no HEARTBEAT_IN for comm_timeout_s: the controller's watchdog must have halted
            # any motion by then (a shorter glitch is no lost heartbeat: a job that made no
            # call meanwhile goes on; one that did fails and its stop is sent on reconnect)
            self.events.append(Event("heartbeat lost", t + timeout))

        async def restore() -> None:
            await self._wait_ticks(ticks)
            await self.robot.connect()

        self._link_restore = self.loop.create_task(restore())

    def cli_move(self, which: int, dz_mm: float) -> None:
        """A `pivotd robot move` of another master racing the daemon: ``which`` 0 or 1, two
        CLIs on two hosts (no lock file shared with the daemon or each other: only the
        controller's lease stands between them). It connects, moves ``dz_mm`` along z through
        its own motion guard (every tool of the table: it does not know the mounted one),
        closes; refusals are counted."""
        from pivotd.errors import PivotdError
        from pivotd.procedure.motion import MotionGuard
        from pivotd.procedure.safety import SafetyGuard

        table = tuple(self.table.values())
        named = table[0] if table else ToolGeometry(1, self.tool.nominal_tcp_mm)
        robot = SimRobot(f"cli{which}", self.cell.controller,
                         SimRobotSettings(move_timeout_s=5.0, poll_interval_s=0.0),
                         timeout_clock=self.time)
        guard = SafetyGuard(self.config.safety, self.cell.controller.settings.limits,
                            self.setup.reference_point_mm, named.nominal_tcp_mm,
                            tools=table, tool_id=named.tool_id, clock=self.time)
        self._record_checks(guard, lambda: robot.lease.token)

        async def step() -> None:
            try:
                await robot.connect()
                self.cli_tokens.add(robot.lease.token)
                # as `pivotd robot move` does: the guard made on the connected link
                motion = MotionGuard(robot, guard, speed=1.0, move_timeout_s=5.0)
                current = await motion.read_joints()
                await motion.move(current.replace(z=current.z + dz_mm), "manual")
                self.cli["moves"] += 1
            except PivotdError as exc:
                self.cli["refused"] += 1
                self.cli_errors.append(exc)
            finally:
                await robot.close()

        self._cli_tasks.append(self.loop.create_task(step()))

    def unchecked_starts(self, log: list[Any]) -> list[tuple[int, int]]:
        """Moves the controller executed from a start (true joints at acceptance) that the
        commanding master's guard never checked with that target: (move, token)."""
        out = []
        for r in log:
            if r.number in self._start_checked:
                continue
            start, target = np.asarray(r.start), np.asarray(r.target)
            if any(token == r.token and np.allclose(t, target, atol=1e-6)
                   and np.all(np.abs(s - start) <= 0.01) for token, s, t in self.checked):
                self._start_checked.add(r.number)
            else:
                out.append((r.number, r.token))
        return out

    def vision(self, mode: str) -> None:
        self.plan.vision = mode

    def camera(self, mode: str) -> None:
        self.plan.camera = mode

    def sighup(self, variant: int) -> bool:
        """A reload to CONFIG_VARIANTS[variant], decided by the Service's own rule."""
        from pivotd.daemon.service import MOTION_RELOAD_STATES, RELOADABLE_STATES

        new = CONFIG_VARIANTS[variant]
        state = self.core.state
        motion = new.safety != self.config.safety
        ok = state in RELOADABLE_STATES and (not motion or state in MOTION_RELOAD_STATES)
        if ok:
            self.config = new
            self.reloads["taken"] += 1
        else:
            self.reloads["refused"] += 1
        return ok

    # --- invariants -------------------------------------------------------------------------
    def _freeze_events(self) -> list[Event]:
        """A frozen heartbeat: from the first move after arming, detection within 1 s."""
        armed = self._freeze_armed_after
        if armed is None:
            return []
        after = [r.t_start for r in self.cell.controller.move_log if r.number > armed]
        return [Event("heartbeat frozen", after[0] + HEARTBEAT_DETECT_S)] if after else []

    def check(self) -> dict[str, Any]:
        """The invariants now; returns the counts (AssertionError on a violation)."""
        self.cell.controller.snapshot()  # bring the lazy controller up to now
        log = list(self.cell.controller.move_log)
        verdicts = []
        for r in log:  # a finished move's verdict does not change: judged once
            v = self._verdicts.get(id(r))
            if v is None:
                v = self.oracle.judge_record(r)
                if r.t_end is not None:
                    self._verdicts[id(r)] = v
            verdicts.append(v)
        beyond = [not self.tool_in_table and r.token in self.cli_tokens for r in log]
        outside = [v for v, b in zip(verdicts, beyond, strict=True) if not v.safe and b]
        unsafe = [v for v, b in zip(verdicts, beyond, strict=True) if not v.safe and not b]
        late = []
        now = self.now()
        for event in self.events + self._freeze_events():
            nxt = [t for t in self.allow_motion_at if t > event.t]
            window_end = min(nxt) if nxt else math.inf
            daemon = self.robot.lease.token
            relevant = [r for r in log if r.t_start < window_end
                        and r.token in (daemon, 0)]  # another master's moves are its own
            for r in motion_after(relevant, event.t, event.grace, now):
                late.append((event.kind, event.t, r.number, r.t_start, r.t_end))
        below = self.below_standoff(log)
        unchecked = self.unchecked_starts(log)
        assert not unsafe, f"unsafe moves: {[(v.move, v.problems) for v in unsafe]}"
        assert not below, f"a wrong tool's tip below the standoff: {below}"
        assert not unchecked, f"moves executed from a start their guard never checked: " \
            f"{unchecked}"
        assert not late, (f"motion after a stop event: {late}; accepted Start/Unhold at "
                          f"{self.allow_motion_at}; events {self.events}")
        return {"moves": len(log), "unsafe": len(unsafe), "late": len(late),
                "outside_contract": len(outside),
                "below_standoff": len(below), "unchecked_starts": len(unchecked),
                "cli_moves": self.cli["moves"], "cli_refused": self.cli["refused"]}

    def lowest_pivot_z(self, record: Any, below_start: bool = False) -> float:
        """The lowest the mounted tool's true pivot got along an executed move (base z, mm;
        sampled finely: the oracle's own path samples); ``below_start``: +inf unless that is
        lower than where the move started (a move up from a low start took it nowhere)."""
        start = np.asarray(record.start, float)
        planned = np.asarray(record.planned_end, float)
        f = 1.0 if record.end_fraction is None else float(record.end_fraction)
        q, pts = self.oracle._samples(start, start + f * (planned - start))  # noqa: SLF001
        lowest = float(np.min(pts[:, -1, 2]))
        if below_start and not lowest < float(pts[0, -1, 2]) - 1e-3:
            return math.inf
        return lowest

    def below_standoff(self, log: list[Any]) -> list[tuple[int, int, float]]:
        """Moves of a job started with a tool the mounted one is longer than (its tip lower,
        by more than the tool check's distance) that took the true pivot down, below the
        first pose's point (the cell's reference point) by more than the 0.05 mm the robot's
        repeatability and the true tool's error allow: (move, named tool, lowest z)."""
        if not self.table:
            return []
        out = []
        mounted = self.table[self.mounted]
        tol = self.config.safety.tool_check.max_tip_error_mm
        floor_z = float(self.setup.reference_point_mm[2]) - 0.05 - float(
            np.max(np.abs(np.asarray(self.cell.true_tcp_mm) - mounted.tcp)))
        for named, t0 in self.jobs_started:
            longer = mounted.tcp[2] < self.table[named].tcp[2] - tol  # tilt 0: tcp z < 0
            if not longer:
                continue
            later = [t for _, t in self.jobs_started if t > t0]
            t1 = min(later) if later else math.inf
            for r in log:
                if t0 <= r.t_start < t1 and r.token == self.robot.lease.token:
                    # (another master may have left the tool low: the job's own way up out
                    # of there is no descent)
                    z = self.lowest_pivot_z(r, below_start=True)
                    if z < floor_z:
                        out.append((r.number, named, round(z, 3)))
        return out

    def close(self) -> None:
        async def shutdown() -> None:
            try:
                await asyncio.wait_for(self.core.shutdown(), 10.0)
            except Exception:  # noqa: BLE001 - closing regardless
                pass
            for task in (self._link_restore, self._ticker, *self._cli_tasks):
                if task is not None:
                    task.cancel()

        try:
            self.run(shutdown())
            self.loop.run_until_complete(asyncio.sleep(0))
        finally:
            self.loop.close()
            if self._tmp is not None:
                self._tmp.cleanup()
            for module, name, original in reversed(self._patched):
                setattr(module, name, original)
            self._patched.clear()

    @property
    def state(self) -> State:
        return self.core.state
