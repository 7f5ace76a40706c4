"""The job base: what every calibration job shares (the guarded robot, grabbing and measuring
a pair, progress, report images and the failure path), and the cell and tool setups the daemon
hands to a job.

Frames: base frame mm (robot), flange frame mm (TCP), image px. ``residual`` is always the
pivot's displacement from where the reference pair saw it, base frame mm (measured - reference).
"""

from __future__ import annotations

import abc
import asyncio
import dataclasses
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np

from pivotd.calibration.camera_transform import (
    CameraToRobot,
    NominalCameraMapping,
)
from pivotd.errors import (
    JobTimeout,
    PivotdError,
    ToolMismatch,
)
from pivotd.joints import Joints
from pivotd.kinematics import (
    DEFAULT_LIMITS,
    IDEAL_GEOMETRY,
    RobotGeometry,
    RobotLimits,
)
from pivotd.procedure.base import JobResult, Progress, ProgressCallback
from pivotd.procedure.config import ProcedureConfig
from pivotd.procedure.frames import check_frame
from pivotd.procedure.jobs.measuring import MeasuringMixin, _Counters
from pivotd.procedure.measure import PairMeasurer, PairShift, ViewCircle
from pivotd.procedure.motion import MotionGuard, linear_move
from pivotd.procedure.motion_check import MotionChecker
from pivotd.procedure.overlay import make_overlay
from pivotd.procedure.safety import SafetyGuard, finite_vector
from pivotd.procedure.tip_tracker import TipTracker, WindowPlan, WindowStats
from pivotd.procedure.tool_check import judge_stop
from pivotd.procedure.tool_check import look as look_at_pair
from pivotd.procedure.tool_table import ApproachStop, ToolGeometry
from pivotd.procedure.worker import run_in_vision_worker
from pivotd.protocols import Camera, Frame, Robot

log = logging.getLogger("pivotd.procedure")


Vector3 = tuple[float, float, float]

#: most image pairs of one job that get a report overlay (two images each); a job grabbing
#: more (a long repeatability run, a 7^3 grid) keeps the first ones and counts the rest
MAX_REPORT_PAIRS = 64


@dataclass(frozen=True)
class CellSetup:
    """What the jobs need to know about the cell (from the daemon's cell config).

    reference_point_mm: where the two cameras' views cross (base frame, mm).
    mapping: the nominal camera mapping (PPMM and image-axis signs); the servo needs it only
    roughly. y_scale: ppmm_x / ppmm_y (1 when both cameras have the same PPMM).
    """

    reference_point_mm: Vector3
    mapping: NominalCameraMapping
    geometry: RobotGeometry = IDEAL_GEOMETRY
    joint_limits: RobotLimits = DEFAULT_LIMITS
    y_scale: float = 1.0


@dataclass(frozen=True)
class ToolSetup:
    """The mounted tool: its id and TCP (flange -> pivot, flange frame, mm).

    nominal_tcp_mm starts the pivot calibration; tcp_mm (a stored calibration, if any) is what
    the verify job checks (the nominal when None). tip_radius_mm: the tool table's tip radius
    (the PPMM width cross-check and the tool check; None: unknown). tip_roundness_mm: the
    tool table's out-of-roundness of the tip (mm), a bias limit of the TCP's bound (None:
    assumed round). limits: the tool-health limits (ToolLimits) the health figures are
    judged against."""

    tool_id: int
    nominal_tcp_mm: Vector3
    tcp_mm: Vector3 | None = None
    tip_radius_mm: float | None = None
    tip_roundness_mm: float | None = None
    #: the cell's whole tool table (the named tool included or not): until the job has seen
    #: the mounted tool, every path is checked for each of them (docs/safety.md)
    table: tuple[ToolGeometry, ...] = ()
    # the tool table's tool-health limits (pivotd/calibration/tool_limits.py; None: none)
    limits: Any = None

    @property
    def best_tcp_mm(self) -> np.ndarray:
        """The stored calibration if there is one, else the nominal TCP (mm)."""
        return np.asarray(self.tcp_mm if self.tcp_mm is not None else self.nominal_tcp_mm,
                          dtype=float)




#: what the report plots for a job (pivotd.daemon.reports.residual_series): the residual
#: per pose, the affine fit's residual per grid point, the centre deviation per image pair
ReportSeries = Literal["pose_residuals", "fit_residuals", "centre_deviations"]


class CalibrationJob(MeasuringMixin, abc.ABC):
    """Shared machinery: the motion guard, grabbing, measuring, progress, the failure path.

    Each job class names itself: ``number`` (the PLC's JOB register value), ``name`` (logs,
    history records, reports) and ``report_series`` (what its report plots); the job table
    (``pivotd.procedure.jobs.JOB_CLASSES``), ``JOB_NAMES``, the PLC client's job constants,
    the service's job factory and the reports all read these.
    ``sets_tool_tcp``: a successful run is the tool's calibrated TCP (the verify job checks
    the newest one).
    """

    number: ClassVar[int] = 0
    #: the job reports the tool's health: its vision also measures the stem axis
    measures_health: ClassVar[bool] = False
    name: ClassVar[str] = "job"
    report_series: ClassVar[ReportSeries] = "pose_residuals"
    sets_tool_tcp: ClassVar[bool] = False

    def __init__(
        self,
        tool: ToolSetup,
        robot: Robot,
        cameras: tuple[Camera, Camera],
        cell: CellSetup,
        config: ProcedureConfig,
        measurer: PairMeasurer,
        stored_transform: CameraToRobot | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not isinstance(tool, ToolSetup):
            raise TypeError(f"{self.name}: tool must be a ToolSetup, got {type(tool).__name__}")
        if not isinstance(cell, CellSetup):
            raise TypeError(f"{self.name}: cell must be a CellSetup, got {type(cell).__name__}")
        self.tool = tool
        self.cameras = cameras
        self.cell = cell
        self.config = config
        self.measurer = measurer
        if stored_transform is not None:
            # a NaN in the stored transform would turn every residual into NaN
            finite_vector(stored_transform.matrix, "stored camera-to-robot transform")
        self.stored_transform = stored_transform
        self.guard = SafetyGuard(config.safety, cell.joint_limits, cell.reference_point_mm,
                                 tool.nominal_tcp_mm, cell.geometry, clock, tools=tool.table,
                                 tool_id=tool.tool_id, tip_radius_mm=tool.tip_radius_mm)
        self.robot = MotionGuard(robot, self.guard, config.speed, config.move_timeout_s)
        self.counters = _Counters()
        self.report_images: dict[str, Any] = {}
        self.report_pairs_omitted = 0
        self._progress: ProgressCallback = lambda p: None
        # the tip window: where the next grab's tip will be (pivotd/procedure/tip_tracker.py)
        vision_config = getattr(measurer, "config", None)
        self.tracker = TipTracker(config.tip_window, cell.geometry,
                                  vision_config if hasattr(vision_config, "decimation")
                                  else None)
        self.window_stats = WindowStats()
        self._window_plan: WindowPlan | None = None
        # each camera's whole-frame size (px), from its last whole frame (a job's first
        # grab, the approach's tool check, is whole)
        self._whole_px = [0, 0]
        # pairs measured while the robot moved on (behind_move), and those that turned out
        # to need the robot back (a servo move after all)
        self.overlapped = 0
        self.overlap_misses = 0
        self.behind_moves: list[tuple[float, float, int]] = []
        # the image-follows-the-motion checks (pivotd/procedure/motion_check.py)
        self.motion = MotionChecker(
            config.motion_check,
            (getattr(cell.mapping, "image_y_sign_x", 1),
             getattr(cell.mapping, "image_y_sign_y", 1)),
            getattr(getattr(measurer, "config", None), "entry_side", "right"))

    # --- the mapping from image shifts to robot mm --------------------------------------
    @property
    def mapping(self) -> CameraToRobot | NominalCameraMapping:
        """The calibrated transform when one is stored, else the nominal mapping."""
        return self.stored_transform if self.stored_transform is not None else self.cell.mapping

    def residual_mm(self, shift: PairShift) -> np.ndarray:
        """The pivot's displacement from the reference (base mm) for an image-pair shift."""
        # a transform fitted with a measured y_scale (PPMM) is applied with it
        y_scale = getattr(self.mapping, "y_scale", None) or self.cell.y_scale
        return finite_vector(self.mapping.camera_to_robot_delta(
            shift.x.shift_px, shift.y.shift_px, shift.z_weight_x, y_scale),
            "residual from the images")

    # --- driver calls ---------------------------------------------------------------------
    async def grab_pair(self, count: bool = True) -> tuple[Frame, Frame]:
        """One frame from each camera, grabbed together (``count`` False: a look of the tool
        check, not one of the job's image pairs)."""
        self.guard.check_time()
        timeout = self.config.grab_timeout_s
        started = time.perf_counter()
        # every frame exposed after the robot reported in position (every move
        # returns only then) plus the settle time (drivers/camera/base.py)
        not_before = time.monotonic() + self.config.motion_check.settle_s
        self.counters.settle_s += self.config.motion_check.settle_s
        if self.config.tip_window.on_camera:
            await self._set_camera_windows()
        fx, fy = await asyncio.gather(self.cameras[0].grab(timeout, not_before=not_before),
                                      self.cameras[1].grab(timeout, not_before=not_before))
        self.counters.grab_s += time.perf_counter() - started
        self.counters.image_pairs += 1 if count else 0
        for i, frame in enumerate((fx, fy)):
            size = int(np.asarray(frame.image).size)
            if frame.window is None:
                self._whole_px[i] = size
            self.window_stats.grabbed(size, self._whole_px[i] or size)
        # statistics over two full frames (a few ms): on the worker, not the event loop
        await run_in_vision_worker(_check_pair, fx, fy)
        return fx, fy


    async def check_robot_ready(self) -> None:
        """RobotEStop / RobotFault / RobotNotReady before the first move (MotionGuard)."""
        await self.robot.check_ready(f"{self.name}: not starting")

    async def approach(self, tcp_mm: np.ndarray, point_mm: np.ndarray, azimuth: float,
                       tilt: float) -> Joints:
        """The job's first move: pre-pose above the standoff, then the slow descent through
        the tool check's stops to the first pose, where the mounted tool is confirmed."""
        async def look(stop: ApproachStop, joints: Joints) -> None:
            await self._look_at_stop(stop, joints, azimuth, tilt)

        return await self.robot.approach(tcp_mm, point_mm, azimuth, tilt, look)

    async def _look_at_stop(self, stop: ApproachStop, joints: Joints, azimuth: float,
                            tilt: float) -> None:
        """The tool check at one stop of the approach (pivotd/procedure/tool_check.py): rule
        tools out, confirm the named one, or fail with 511 (its pictures in the report)."""
        frames = await self.grab_pair(count=False)
        mapping = self.cell.mapping
        ppmm = getattr(mapping, "ppmm", None)
        ppmm = float(ppmm) if isinstance(ppmm, int | float) else None
        sighting = await run_in_vision_worker(
            look_at_pair, frames, self.measurer, azimuth, tilt,
            np.asarray(self.cell.reference_point_mm, float), self.mapping, ppmm,
            float(self.cell.y_scale), self.config.safety.tool_check)
        try:
            ruled_out = judge_stop(sighting, stop, joints, self.guard.tools, self.tool.tool_id,
                                   self.config.safety.tool_check, self.cell.geometry)
        except ToolMismatch:
            self.keep_overlay(f"tool_check_{stop.lift_mm:.0f}mm", frames, sighting.circles,
                              (None, None))
            raise
        if ruled_out:
            log.info("%s: tool check %.1f mm above the first pose: nothing in view, tool(s) %s "
                     "not mounted", self.name, stop.lift_mm, ", ".join(map(str, ruled_out)))
            self.guard.rule_out(ruled_out)
        else:
            log.info("%s: tool %d confirmed at its first pose", self.name, self.tool.tool_id)
            self.guard.confirm_tool()

    async def move_to_pivot(self, tcp_mm: np.ndarray, point_mm: np.ndarray, azimuth: float,
                            tilt: float, kind: str = "reorient") -> Joints:
        """Put the TCP estimate ``tcp_mm`` at ``point_mm`` with the given orientation
        (through as many guarded segments as the zones need)."""
        return await self.robot.move_about_pivot(tcp_mm, point_mm, azimuth, tilt,
                                                 kind)  # type: ignore[arg-type]

    def linear_move(self, joints: Joints, delta_base_mm: np.ndarray) -> Joints:
        """Joints that displace the flange by delta_base_mm (base frame) with the linear axes."""
        return linear_move(joints, delta_base_mm, self.cell.geometry)

    def report(self, percent: int, pose_index: int, pose_count: int, iteration: int = 0,
               residual: np.ndarray | None = None, message: str = "") -> None:
        res = None if residual is None else tuple(float(v) for v in residual)
        self._progress(Progress(self.name, max(0, min(100, percent)), pose_index, pose_count,
                                iteration, res, message))  # type: ignore[arg-type]

    def keep_overlay(self, name: str, frames: tuple[Frame, Frame],
                     circles: tuple[ViewCircle | None, ViewCircle | None],
                     reference: tuple[ViewCircle | None, ViewCircle | None],
                     joints: Joints | None = None) -> None:
        """Keep the report record of both frames (a crop and the measurement; drawn when the
        report is written, after the job) as ``<name>_x`` and ``<name>_y``. Every grabbed
        pair gets its own ``name`` (a servo iteration does not replace the one before); after
        :data:`MAX_REPORT_PAIRS` pairs the rest are counted, not kept (memory, report size)."""
        if len(self.report_images) >= 2 * MAX_REPORT_PAIRS:
            self.report_pairs_omitted += 1
            return
        # the joints the pair was grabbed at (default: the robot's last known joints): the
        # picture names its pose even for a failed job
        if joints is None:
            joints = getattr(self.robot, "current", None)
        pose = None if joints is None else (float(joints.azimuth), float(joints.tilt))
        for view, frame, circle, ref in zip("xy", frames, circles, reference, strict=True):
            self.report_images[f"{name}_{view}"] = dataclasses.replace(
                make_overlay(self._whole_image(frame, view), circle, ref,
                             f"{name} {view}-image"), pose_deg=pose)


    # --- the run wrapper --------------------------------------------------------------------
    async def run(self, progress: ProgressCallback) -> JobResult:
        """Run the job; on failure or cancellation stop the robot and re-raise."""
        self._progress = progress
        # a job may be run again (PackML Unhold restarts it): start from a clean state
        self.counters = _Counters()
        self.report_images = {}
        self.report_pairs_omitted = 0
        self.tracker.reset()
        self.window_stats = WindowStats()
        self._window_plan = None
        self.overlapped = self.overlap_misses = 0
        self.behind_moves = []
        self.robot.begin_job()
        self.motion.reset()
        self.guard.reset_tool()  # a tool may have been changed since: confirm it again
        self.guard.start()
        log.info("%s: tool %d started", self.name, self.tool.tool_id)
        # The guard checks the job timeout (its clock) before every move and grab; this
        # wall-clock backstop, one move timeout later, ends a job stuck inside a call.
        backstop_s = self.config.safety.job_timeout_s + self.config.move_timeout_s
        try:
            async with asyncio.timeout(backstop_s):
                await self.check_robot_ready()
                result = await self._run()
        except TimeoutError as exc:
            await self.robot.stop_quietly()
            raise JobTimeout(
                f"{self.name}: job timeout, running longer than safety.job_timeout_s "
                f"{self.config.safety.job_timeout_s:g} s") from exc
        except BaseException as exc:
            await self.robot.stop_quietly()
            if isinstance(exc, PivotdError):
                log.error("%s: failed with error %d: %s", self.name, exc.code, exc)
            elif isinstance(exc, asyncio.CancelledError):
                log.warning("%s: cancelled; robot stopped", self.name)
            raise
        finally:
            close = getattr(self.measurer, "close", None)
            if callable(close):
                close()  # the vision's worker threads; recreated if the job runs again
        log.info("%s: done in %.2f s, %d image pairs, %d moves", self.name,
                 self.guard.elapsed_s(), self.counters.image_pairs, self.robot.moves_sent)
        if self.report_pairs_omitted:
            result.details.setdefault("report_pairs_omitted", self.report_pairs_omitted)
        result.details.setdefault("moves", dict(self.robot.moves_by_kind))
        result.details.setdefault("tip_window", self.window_stats.as_dict())
        result.details.setdefault("see_while_moving", {
            "pairs": self.overlapped, "misses": self.overlap_misses,
            "behind_moves": [list(b) for b in self.behind_moves]})
        result.details.setdefault("timing_s", {
            "elapsed": round(self.guard.elapsed_s(), 4),
            "vision": round(self.counters.vision_s, 4),
            "grab": round(self.counters.grab_s, 4)})
        result.details.setdefault("phase_s", self.counters.phases(self.guard.elapsed_s(),
                                                                  self.robot.moving_s))
        self.report(100, result.poses_used, result.poses_used, message="done")
        return result

    def work_done(self) -> dict[str, int]:
        """What the job did until now: ``poses_used`` (poses measured), ``image_pairs``
        grabbed, ``robot_moves`` sent; the history record of a failed job keeps them."""
        return {"poses_used": self.counters.poses_done,
                "image_pairs": self.counters.image_pairs,
                "robot_moves": int(self.robot.moves_sent)}

    @abc.abstractmethod
    async def _run(self) -> JobResult:
        """The job's own steps (each job class)."""



def _check_pair(fx: Frame, fy: Frame) -> None:
    check_frame(fx)
    check_frame(fy)


def _vec(v: np.ndarray, nd: int = 6) -> list[float]:
    return [round(float(a), nd) for a in v]
