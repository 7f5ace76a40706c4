"""The calibration jobs, over the Robot and Camera protocols only.

* :class:`PivotCalibrationJob` (job 1): the thesis procedure (7.2, Fig. 11) with residual
  correction and an early TCP re-estimate; ``ProcedureConfig.thesis_baseline()`` gives the
  plain thesis procedure with the same code.
* :class:`VerifyJob` (job 2): how far the stored TCP is off at a few orientations, no servo.
* :class:`CameraToRobotJob` (job 3): the 3x4 camera-to-robot transform from a grid of moves.
* :class:`RepeatabilityJob` (job 4): N pairs at one pose, covariance of centres and radii.

Every job: checks the robot's status, runs under the safety guard (a move outside the limits is
never sent), the job timeout and cancellation; on any failure or cancellation it stops the
robot and re-raises (a typed PivotdError with its code, or CancelledError).

Frames: base frame mm (robot), flange frame mm (TCP), image px. ``residual`` is always the
pivot's displacement from where the reference pair saw it, base frame mm (measured - reference).
"""

from __future__ import annotations

import abc
import asyncio
import dataclasses
import functools
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from pivotd.calibration.camera_transform import (
    CameraToRobot,
    NominalCameraMapping,
    camera_points,
    fit_camera_to_robot,
)
from pivotd.calibration.planner import plan_orientations
from pivotd.calibration.tcp import TcpOptions, TcpSolution, solve_tcp
from pivotd.errors import (
    CalibrationError,
    DegenerateFit,
    JobTimeout,
    JointLimitExceeded,
    PivotdError,
    QualityGateFailed,
    RobotEStop,
    RobotFault,
    RobotLimitError,
    VerifyFailed,
)
from pivotd.joints import Joints
from pivotd.kinematics import (
    DEFAULT_LIMITS,
    IDEAL_GEOMETRY,
    RobotGeometry,
    RobotLimits,
    forward,
    pivot_position,
    reorient_about_point,
)
from pivotd.procedure.base import JobResult, Progress, ProgressCallback
from pivotd.procedure.config import ProcedureConfig
from pivotd.procedure.frames import check_frame
from pivotd.procedure.measure import PairMeasurer, PairShift, ViewCircle, finite_or_none
from pivotd.procedure.overlay import make_overlay
from pivotd.procedure.safety import GuardedRobot, SafetyGuard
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
    the verify job checks (the nominal when None)."""

    tool_id: int
    nominal_tcp_mm: Vector3
    tcp_mm: Vector3 | None = None

    @property
    def best_tcp_mm(self) -> np.ndarray:
        """The stored calibration if there is one, else the nominal TCP (mm)."""
        return np.asarray(self.tcp_mm if self.tcp_mm is not None else self.nominal_tcp_mm,
                          dtype=float)


@dataclass
class _Counters:
    """image_pairs grabbed; vision_s and grab_s: wall-clock seconds spent in the image
    pipeline and waiting for frames (for the cycle-time figures)."""

    image_pairs: int = 0
    vision_s: float = 0.0
    grab_s: float = 0.0


class _JobBase(abc.ABC):
    """Shared machinery: guard, grabbing, measuring, progress and the failure path."""

    name = "job"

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
        self.tool = tool
        self.cameras = cameras
        self.cell = cell
        self.config = config
        self.measurer = measurer
        self.stored_transform = stored_transform
        self.guard = SafetyGuard(config.safety, cell.joint_limits, cell.reference_point_mm,
                                 tool.nominal_tcp_mm, cell.geometry, clock)
        self.robot = GuardedRobot(robot, self.guard, config.speed, config.move_timeout_s)
        self.counters = _Counters()
        self.report_images: dict[str, Any] = {}
        self.report_pairs_omitted = 0
        self._progress: ProgressCallback = lambda p: None

    # --- the mapping from image shifts to robot mm --------------------------------------
    @property
    def mapping(self) -> CameraToRobot | NominalCameraMapping:
        """The calibrated transform when one is stored, else the nominal mapping."""
        return self.stored_transform if self.stored_transform is not None else self.cell.mapping

    def residual_mm(self, shift: PairShift) -> np.ndarray:
        """The pivot's displacement from the reference (base mm) for an image-pair shift."""
        return np.asarray(self.mapping.camera_to_robot_delta(
            shift.x.shift_px, shift.y.shift_px, shift.z_weight_x, self.cell.y_scale), float)

    # --- driver calls ---------------------------------------------------------------------
    async def grab_pair(self) -> tuple[Frame, Frame]:
        """One frame from each camera, grabbed together."""
        self.guard.check_time()
        timeout = self.config.grab_timeout_s
        started = time.perf_counter()
        fx, fy = await asyncio.gather(self.cameras[0].grab(timeout), self.cameras[1].grab(timeout))
        self.counters.grab_s += time.perf_counter() - started
        self.counters.image_pairs += 1
        # statistics over two full frames (a few ms): on the worker, not the event loop
        await run_in_vision_worker(_check_pair, fx, fy)
        return fx, fy

    # --- vision, in a worker thread: the event loop (PLC server) must stay responsive --------
    async def _vision(self, fn: Callable[..., Any], frames: tuple[Frame, Frame],
                      azimuth: float, tilt: float) -> Any:
        started = time.perf_counter()
        try:
            return await run_in_vision_worker(
                fn, frames[0].image, frames[1].image, azimuth, tilt
            )
        finally:
            self.counters.vision_s += time.perf_counter() - started

    async def take_reference(self, frames: tuple[Frame, Frame], azimuth: float, tilt: float
                             ) -> tuple[ViewCircle, ViewCircle]:
        return await self._vision(self.measurer.set_reference, frames, azimuth, tilt)

    async def measure_shift(self, frames: tuple[Frame, Frame], azimuth: float, tilt: float
                            ) -> PairShift:
        return await self._vision(self.measurer.shift, frames, azimuth, tilt)

    async def locate_pair(self, frames: tuple[Frame, Frame], azimuth: float, tilt: float
                          ) -> tuple[ViewCircle, ViewCircle]:
        return await self._vision(self.measurer.locate, frames, azimuth, tilt)

    async def check_robot_ready(self) -> None:
        """RobotEStop / RobotFault before the first move if the controller reports one."""
        status = await self.robot.robot.status()
        if status.estop:
            raise RobotEStop(f"{self.name}: the robot's e-stop is active; not starting")
        if status.fault:
            raise RobotFault(f"{self.name}: the robot reports fault {status.fault_code}; "
                             "not starting")

    async def move_to_pivot(self, tcp_mm: np.ndarray, point_mm: np.ndarray, azimuth: float,
                            tilt: float, kind: str) -> Joints:
        """Put the TCP estimate ``tcp_mm`` at ``point_mm`` with the given orientation."""
        try:
            target = reorient_about_point(tcp_mm, point_mm, azimuth, tilt, self.cell.geometry)
        except RobotLimitError as exc:  # pragma: no cover - reorient without limits never raises
            raise JointLimitExceeded(str(exc)) from exc
        return await self.robot.move(target, kind)  # type: ignore[arg-type]

    def linear_move(self, joints: Joints, delta_base_mm: np.ndarray) -> Joints:
        """Joints that displace the flange by delta_base_mm (base frame) with the linear axes."""
        dq = np.linalg.solve(self.cell.geometry.linear_matrix(), delta_base_mm)
        return joints.replace(x=joints.x + dq[0], y=joints.y + dq[1], z=joints.z + dq[2])

    def report(self, percent: int, pose_index: int, pose_count: int, iteration: int = 0,
               residual: np.ndarray | None = None, message: str = "") -> None:
        res = None if residual is None else tuple(float(v) for v in residual)
        self._progress(Progress(self.name, max(0, min(100, percent)), pose_index, pose_count,
                                iteration, res, message))  # type: ignore[arg-type]

    def keep_overlay(self, name: str, frames: tuple[Frame, Frame],
                     circles: tuple[ViewCircle | None, ViewCircle | None],
                     reference: tuple[ViewCircle | None, ViewCircle | None]) -> None:
        """Keep the report record of both frames (a crop and the measurement; drawn when the
        report is written, after the job) as ``<name>_x`` and ``<name>_y``. Every grabbed
        pair gets its own ``name`` (a servo iteration does not replace the one before); after
        :data:`MAX_REPORT_PAIRS` pairs the rest are counted, not kept (memory, report size)."""
        if len(self.report_images) >= 2 * MAX_REPORT_PAIRS:
            self.report_pairs_omitted += 1
            return
        # the robot's last known joints: the picture names its pose even for a failed job
        joints = getattr(self.robot, "current", None)
        pose = None if joints is None else (float(joints.azimuth), float(joints.tilt))
        for view, frame, circle, ref in zip("xy", frames, circles, reference, strict=True):
            self.report_images[f"{name}_{view}"] = dataclasses.replace(
                make_overlay(frame.image, circle, ref, f"{name} {view}-image"), pose_deg=pose)

    # --- the run wrapper --------------------------------------------------------------------
    async def run(self, progress: ProgressCallback) -> JobResult:
        """Run the job; on failure or cancellation stop the robot and re-raise."""
        self._progress = progress
        # a job may be run again (PackML Unhold restarts it): start from a clean state
        self.counters = _Counters()
        self.report_images = {}
        self.report_pairs_omitted = 0
        self.robot.moves_sent = 0
        self.robot.current = None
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
        result.details.setdefault("timing_s", {
            "elapsed": round(self.guard.elapsed_s(), 4),
            "vision": round(self.counters.vision_s, 4),
            "grab": round(self.counters.grab_s, 4)})
        self.report(100, result.poses_used, result.poses_used, message="done")
        return result

    @abc.abstractmethod
    async def _run(self) -> JobResult:
        """The job's own steps (each job class)."""


@functools.lru_cache(maxsize=8)
def _planned_orientations(k: int, azimuth_range_deg: tuple[float, float],
                          tilt_range_deg: tuple[float, float], max_tilt_deg: float,
                          reference_azimuth_deg: float, geometry: RobotGeometry
                          ) -> tuple[tuple[float, float], ...]:
    """plan_orientations for a pivot calibration, cached: it depends on the config only."""
    return plan_orientations(k, azimuth_range_deg, tilt_limits_deg=tilt_range_deg,
                             imaging_tilt_max_deg=max_tilt_deg,
                             reference=(reference_azimuth_deg, 0.0), geometry=geometry)


def _check_pair(fx: Frame, fy: Frame) -> None:
    check_frame(fx)
    check_frame(fy)


def _vec(v: np.ndarray, nd: int = 6) -> list[float]:
    return [round(float(a), nd) for a in v]


@dataclass
class _PoseRecord:
    index: int
    azimuth_deg: float
    tilt_deg: float
    joints: Joints
    pose: np.ndarray
    residual_mm: np.ndarray
    servo_moves: int
    image_pairs: int
    shift: PairShift | None
    reference: tuple[ViewCircle, ViewCircle] | None = None
    # the pairs grabbed before the accepted one (servo iterations 0 .. servo_moves - 1)
    earlier: list[dict[str, Any]] = field(default_factory=list)

    def as_record(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "pose": self.index, "azimuth_deg": self.azimuth_deg, "tilt_deg": self.tilt_deg,
            "joints": _vec(self.joints.as_array()), "residual_mm": _vec(self.residual_mm),
            "servo_moves": self.servo_moves, "image_pairs": self.image_pairs,
        }
        if self.earlier:
            d["servo_iterations"] = self.earlier
        if self.shift is not None:
            d["vision"] = self.shift.as_record()
        elif self.reference is not None:  # the reference pose: the located circles
            d["vision"] = {
                view: {"method": c.method, "radius_px": round(c.radius_px, 4),
                       "methods": {k: finite_or_none(f) for k, f in sorted(c.methods.items())}}
                for view, c in zip("xy", self.reference, strict=True)}
        return d


#: smallest singular value (of the stacked R_i - R_ref) the minimum-norm TCP update uses
MIN_UPDATE_SINGULAR_VALUE = 0.05


def _pairwise_update(poses: Sequence[_PoseRecord], tcp_mm: np.ndarray,
                     use_residuals: bool) -> np.ndarray:
    """Minimum-norm update of the TCP estimate from the poses so far (fewer than a full solve
    needs): (R_i - R_0) c = -(t_i - r_i - t_0) for every pose i against the reference pose 0.
    The components the poses do not constrain stay at the current estimate."""
    R0, t0 = poses[0].pose[:3, :3], poses[0].pose[:3, 3]
    rows, rhs = [], []
    for p in poses[1:]:
        r = p.residual_mm if use_residuals else np.zeros(3)
        A = p.pose[:3, :3] - R0
        rows.append(A)
        rhs.append(-(p.pose[:3, 3] - r - t0) - A @ tcp_mm)
    A = np.vstack(rows)
    b = np.concatenate(rhs)
    # Directions with a singular value below 0.05 (rotations under about 3 deg) are left
    # alone: there the measurement noise would be amplified twentyfold or more.
    u, sv, vt = np.linalg.svd(A, full_matrices=False)
    keep = sv >= MIN_UPDATE_SINGULAR_VALUE
    dc = vt[keep].T @ ((u[:, keep].T @ b) / sv[keep])
    return tcp_mm + dc


class PivotCalibrationJob(_JobBase):
    """Job 1: the pivot (TCP) calibration.

    1. Reference pose: tilt 0 at the planner's reference azimuth with the tool's nominal TCP at
       the cell's reference point; the reference pair (pose 1 of K, residual 0 by definition).
    2. For each further planned orientation: reorient about the current TCP estimate; grab;
       the shift against the reference -> residual (base mm) through the camera-to-robot
       mapping. While any axis is beyond ``correct_within_mm``, move the linear axes by
       -residual and grab again (at most ``safety.max_servo_iterations`` moves). Record the
       flange pose from the REPORTED joints and the remaining residual.
    3. TCP estimate: minimum-norm update after every pose until ``reestimate_after_poses``
       poses are recorded, then a full solve after each pose; later poses land closer, so
       they need no servo move at all.
    4. Final solve of the residual-corrected poses; quality gate (rank and rotation spread in
       the solver: 402; RMS and max distance: 403).

    Why most poses need no move: the pose is reoriented about the current TCP estimate, which
    after the first poses is good to well under 10 um, so the pivot usually lands within the
    servo tolerance (``correct_within_mm``, 10 um by default, as the thesis) at once; the
    remaining residual, measured to about a micrometre, then corrects the pose in the solve,
    so accuracy is not limited by the tolerance. A larger residual is servoed, because the
    nominal mapping's scale and axis errors (about 1-2 %) make large residuals less
    trustworthy as corrections.
    """

    name = "pivot-calibration"

    async def _run(self) -> JobResult:
        cfg = self.config
        k_total = cfg.poses
        # ~0.2 s of scipy (L-BFGS-B) per plan: off the event loop, which serves the PLC,
        # and computed once per configuration (the plan is deterministic)
        plan = await run_in_vision_worker(
            _planned_orientations, k_total,
            tuple(float(v) for v in cfg.planner.azimuth_range_deg),
            tuple(float(v) for v in cfg.planner.tilt_range_deg),
            float(cfg.safety.max_tilt_deg), float(cfg.planner.reference_azimuth_deg),
            self.cell.geometry)
        tcp = np.asarray(self.tool.nominal_tcp_mm, dtype=float)
        ref_point = np.asarray(self.cell.reference_point_mm, dtype=float)
        accept = cfg.correct_within_mm
        use_residuals = cfg.residual_correction
        log.info("%s: %d poses %s, accept residual <= %.4f mm per axis, residual correction "
                 "%s", self.name, k_total, [tuple(o) for o in plan], accept,
                 "on" if use_residuals else "off")

        # 1. reference pose and pair
        ref_az, ref_tilt = plan[0]
        self.report(2, 1, k_total, message="moving to the reference pose")
        j_ref = await self.move_to_pivot(tcp, ref_point, ref_az, ref_tilt, "approach")
        frames = await self.grab_pair()
        ref_circles = await self.take_reference(frames, ref_az, ref_tilt)
        self.keep_overlay("pose01_reference", frames, ref_circles, (None, None))
        records = [_PoseRecord(1, ref_az, ref_tilt, j_ref, forward(j_ref, self.cell.geometry),
                               np.zeros(3), 0, 1, None, ref_circles)]
        # the pivot's base position at the reference pose, by the current estimate
        pivot = pivot_position(j_ref, tcp, self.cell.geometry)
        estimates: list[dict[str, Any]] = [{"after_pose": 1, "tcp_mm": _vec(tcp)}]
        self.report(100 // k_total, 1, k_total, message="reference pair taken")

        # 2. the other orientations
        for k, (az, tilt) in enumerate(plan[1:], start=2):
            pairs_before = self.counters.image_pairs
            joints = await self.move_to_pivot(tcp, pivot, az, tilt, "reorient")
            servo_moves = 0
            earlier: list[dict[str, Any]] = []
            while True:
                frames = await self.grab_pair()
                shift = await self.measure_shift(frames, az, tilt)
                residual = self.residual_mm(shift)
                # every pair's overlay: pose02_it0_x, pose02_it1_x, ...
                self.keep_overlay(f"pose{k:02d}_it{servo_moves}", frames,
                                  (shift.x.circle, shift.y.circle), ref_circles)
                self.report(int(100 * (k - 1) / k_total), k, k_total, servo_moves, residual)
                log.info("%s: pose %d/%d (az %.2f, tilt %.2f) iteration %d residual "
                         "(%.4f, %.4f, %.4f) mm; methods x %s, y %s", self.name, k, k_total,
                         az, tilt, servo_moves, *residual, shift.x.method, shift.y.method)
                if np.all(np.abs(residual) <= accept):
                    break
                earlier.append({"iteration": servo_moves, "residual_mm": _vec(residual),
                                "vision": shift.as_record()})
                servo_moves += 1
                self.guard.check_iterations(k, servo_moves)
                joints = await self.robot.move(self.linear_move(joints, -residual), "servo")
            rec = _PoseRecord(k, az, tilt, joints, forward(joints, self.cell.geometry),
                              residual, servo_moves, self.counters.image_pairs - pairs_before,
                              shift, earlier=earlier)
            records.append(rec)
            # 3. a better estimate: later poses then land closer to the reference
            tcp, pivot, how = self._update_estimate(records, tcp, pivot, use_residuals)
            if how:
                estimates.append({"after_pose": k, "how": how, "tcp_mm": _vec(tcp)})
                log.info("%s: TCP estimate after pose %d (%s): (%.4f, %.4f, %.4f) mm",
                         self.name, k, how, *tcp)

        # 4. final solve and quality gate
        solution = self._solve(records, use_residuals)
        gate = self._quality_gate(solution)
        details = {
            "mode": cfg.difference_mode,
            "residual_correction": use_residuals,
            "correct_within_mm": accept,
            "orientations_deg": [list(o) for o in plan],
            "poses": [r.as_record() for r in records],
            "estimates": estimates,
            "solution": solution.to_json_dict(),
            "quality_gate": gate,
            "mapping": "calibrated" if self.stored_transform is not None else "nominal",
        }
        return JobResult(
            job=self.name, tool_id=self.tool.tool_id,
            tcp_mm=tuple(float(v) for v in solution.tcp_mm),  # type: ignore[arg-type]
            pivot_mm=tuple(float(v) for v in solution.pivot_mm),  # type: ignore[arg-type]
            rms_mm=float(solution.rms_3d_mm), max_mm=float(solution.max_distance_mm),
            poses_used=solution.poses_used, image_pairs=self.counters.image_pairs,
            robot_moves=self.robot.moves_sent, details=details,
            report_images=self.report_images)

    def _options(self) -> TcpOptions:
        q = self.config.quality
        return TcpOptions(singular_value_threshold=q.singular_value_threshold,
                          min_rotation_spread_deg=q.min_rotation_spread_deg)

    def _solve(self, records: Sequence[_PoseRecord], use_residuals: bool,
               reject: str | None = None) -> TcpSolution:
        poses = np.stack([r.pose for r in records])
        residuals = np.stack([r.residual_mm for r in records]) if use_residuals else None
        return solve_tcp(poses, residuals, method=self.config.tcp_method,
                         reject=reject or self.config.outlier_rejection, options=self._options())

    def _update_estimate(self, records: Sequence[_PoseRecord], tcp: np.ndarray,
                         pivot: np.ndarray, use_residuals: bool
                         ) -> tuple[np.ndarray, np.ndarray, str]:
        cfg = self.config
        n = len(records)
        if cfg.reestimate_after_poses and n >= cfg.reestimate_after_poses:
            try:
                sol = self._solve(records, use_residuals, reject="none")
                return sol.tcp_mm, sol.pivot_mm, "solve"
            except DegenerateFit as exc:
                log.info("%s: no re-estimate after %d poses yet (%s)", self.name, n, exc)
        if cfg.update_before_reestimate and n >= 2:
            new_tcp = _pairwise_update(records, tcp, use_residuals)
            ref = records[0]
            new_pivot = ref.pose[:3, :3] @ new_tcp + ref.pose[:3, 3]
            return new_tcp, new_pivot, "update"
        return tcp, pivot, ""

    def _quality_gate(self, sol: TcpSolution) -> dict[str, Any]:
        q = self.config.quality
        gate = {"rms_3d_mm": round(sol.rms_3d_mm, 6), "max_rms_mm": q.max_rms_mm,
                "max_distance_mm": round(sol.max_distance_mm, 6),
                "max_distance_limit_mm": q.max_distance_mm,
                "rotation_spread_deg": round(sol.rotation_spread_deg, 4),
                "min_rotation_spread_deg": q.min_rotation_spread_deg,
                "smallest_singular_value": round(float(sol.singular_values[-1]), 6),
                "singular_value_threshold": q.singular_value_threshold}
        if sol.rms_3d_mm > q.max_rms_mm:
            raise QualityGateFailed(
                f"quality gate: RMS {sol.rms_3d_mm * 1000:.2f} um is above quality.max_rms_mm "
                f"{q.max_rms_mm * 1000:g} um")
        if sol.max_distance_mm > q.max_distance_mm:
            raise QualityGateFailed(
                f"quality gate: largest pose distance {sol.max_distance_mm * 1000:.2f} um is "
                f"above quality.max_distance_mm {q.max_distance_mm * 1000:g} um")
        return gate


class VerifyJob(_JobBase):
    """Job 2: measure how far the stored TCP is off, without a calibration.

    Reference pose (tilt 0) with the stored TCP at the reference point, the reference pair;
    then each configured orientation reoriented about the stored TCP, one pair each, no servo.
    The residual at orientation i is (R_i - R_ref)(c_true - c_stored); its length is the
    offset reported, and the offsets' least-squares solution gives the measured TCP.
    Fails with VerifyFailed (404) if any offset exceeds ``verify.max_offset_mm``.
    """

    name = "verify"

    async def _run(self) -> JobResult:
        cfg = self.config.verify
        stored = self.tool.best_tcp_mm
        ref_point = np.asarray(self.cell.reference_point_mm, dtype=float)
        count = len(cfg.orientations_deg) + 1
        ref_az = self.config.planner.reference_azimuth_deg
        j_ref = await self.move_to_pivot(stored, ref_point, ref_az, 0.0, "approach")
        frames = await self.grab_pair()
        ref_circles = await self.take_reference(frames, ref_az, 0.0)
        self.keep_overlay("verify01_reference", frames, ref_circles, (None, None))
        records = [_PoseRecord(1, ref_az, 0.0, j_ref, forward(j_ref, self.cell.geometry),
                               np.zeros(3), 0, 1, None, ref_circles)]
        pivot = pivot_position(j_ref, stored, self.cell.geometry)
        for k, (az, tilt) in enumerate(cfg.orientations_deg, start=2):
            joints = await self.move_to_pivot(stored, pivot, az, tilt, "reorient")
            frames = await self.grab_pair()
            shift = await self.measure_shift(frames, az, tilt)
            residual = self.residual_mm(shift)
            records.append(_PoseRecord(k, az, tilt, joints, forward(joints, self.cell.geometry),
                                       residual, 0, 1, shift))
            self.keep_overlay(f"verify{k:02d}", frames, (shift.x.circle, shift.y.circle),
                              ref_circles)
            self.report(int(100 * k / count), k, count, 0, residual)
            log.info("%s: orientation %d/%d (az %.2f, tilt %.2f): offset %.4f mm", self.name,
                     k, count, az, tilt, float(np.linalg.norm(residual)))
        offsets = np.array([np.linalg.norm(r.residual_mm) for r in records[1:]])
        measured = _pairwise_update(records, stored, use_residuals=True)
        max_offset = float(offsets.max())
        rms_offset = float(np.sqrt(np.mean(offsets ** 2)))
        passed = max_offset <= cfg.max_offset_mm
        details = {"passed": passed, "stored_tcp_mm": _vec(stored),
                   "measured_tcp_mm": _vec(measured), "tcp_error_mm": _vec(measured - stored),
                   "max_offset_mm": round(max_offset, 6), "rms_offset_mm": round(rms_offset, 6),
                   "offsets_mm": _vec(offsets), "max_offset_limit_mm": cfg.max_offset_mm,
                   "pivot_mm": _vec(pivot), "poses": [r.as_record() for r in records]}
        if not passed:
            # the figures travel with the error (VerifyFailed.details) for the history/report
            raise VerifyFailed(
                f"verify: the stored TCP is off by up to {max_offset * 1000:.1f} um (RMS "
                f"{rms_offset * 1000:.1f} um; limit verify.max_offset_mm "
                f"{cfg.max_offset_mm * 1000:g} um); measured TCP "
                f"({measured[0]:.4f}, {measured[1]:.4f}, {measured[2]:.4f}) mm",
                details=details)
        return JobResult(
            job=self.name, tool_id=self.tool.tool_id,
            tcp_mm=tuple(float(v) for v in measured),  # type: ignore[arg-type]
            pivot_mm=tuple(float(v) for v in pivot),  # type: ignore[arg-type]
            rms_mm=rms_offset, max_mm=max_offset,
            poses_used=len(records), image_pairs=self.counters.image_pairs,
            robot_moves=self.robot.moves_sent, details=details,
            report_images=self.report_images)


def grid_offsets(step_mm: float, points_per_axis: int) -> np.ndarray:
    """(points^3, 3) robot displacements (mm), a cube grid centred on 0, the centre first."""
    half = (points_per_axis - 1) / 2.0
    ticks = (np.arange(points_per_axis) - half) * step_mm
    g = np.array(np.meshgrid(ticks, ticks, ticks, indexing="ij")).reshape(3, -1).T
    order = np.argsort(np.linalg.norm(g, axis=1), kind="stable")
    return g[order]


class CameraToRobotJob(_JobBase):
    """Job 3: the camera-to-robot transform (thesis Eq. 50-54, 95).

    The tool at the reference point (tilt ``camera_to_robot.tilt_deg``), the reference pair,
    then a cube grid of linear moves (``step_mm`` apart, ``points_per_axis`` per axis). At each
    point one pair: its shift against the reference gives the camera coordinates
    (pivotd.calibration.camera_transform.camera_points, z averaged over both images), the
    reported joints give the robot displacement. The 3x4 affine fit, gated by
    ``camera_to_robot.max_rms_mm`` (403), is the result's ``camera_to_robot``.
    """

    name = "camera-to-robot-calibration"

    async def _run(self) -> JobResult:
        cfg = self.config.camera_to_robot
        tcp = self.tool.best_tcp_mm
        ref_point = np.asarray(self.cell.reference_point_mm, dtype=float)
        az = self.config.planner.reference_azimuth_deg
        offsets = grid_offsets(cfg.step_mm, cfg.points_per_axis)
        count = len(offsets)
        j_ref = await self.move_to_pivot(tcp, ref_point, az, cfg.tilt_deg, "approach")
        frames = await self.grab_pair()
        ref_circles = await self.take_reference(frames, az, cfg.tilt_deg)
        self.keep_overlay("grid_reference", frames, ref_circles, (None, None))
        p_ref = pivot_position(j_ref, tcp, self.cell.geometry)
        cam_pts, robot_pts, points = [], [], []
        for i, d in enumerate(offsets, start=1):
            if i == 1 and not np.any(d):  # the centre: the reference pair itself
                joints, shift = j_ref, await self.measure_shift(frames, az, cfg.tilt_deg)
            else:
                joints = await self.robot.move(self.linear_move(j_ref, d), "grid")
                frames = await self.grab_pair()
                shift = await self.measure_shift(frames, az, cfg.tilt_deg)
                self.keep_overlay(f"grid{i:02d}", frames, (shift.x.circle, shift.y.circle),
                                  ref_circles)
            cam = camera_points(np.asarray(shift.x.shift_px), np.asarray(shift.y.shift_px),
                                0.5, self.cell.y_scale)
            rob = pivot_position(joints, tcp, self.cell.geometry) - p_ref
            cam_pts.append(cam)
            robot_pts.append(rob)
            points.append({"offset_mm": _vec(d), "robot_mm": _vec(rob), "camera_px": _vec(cam, 4),
                           "vision": shift.as_record()})
            self.report(int(100 * i / count), i, count)
        transform = fit_camera_to_robot(np.array(cam_pts), np.array(robot_pts))
        nominal = self.cell.mapping.matrix
        details = {"matrix": [_vec(row, 9) for row in transform.matrix],
                   "nominal_matrix": [_vec(row, 9) for row in nominal],
                   "mm_per_px": _vec(transform.mm_per_px, 9),
                   "rms_mm": round(transform.rms_mm, 6),
                   "max_residual_mm": round(transform.max_residual_mm, 6),
                   "points": points}
        if transform.rms_mm > cfg.max_rms_mm:
            raise QualityGateFailed(
                f"camera-to-robot fit RMS {transform.rms_mm * 1000:.2f} um is above "
                f"camera_to_robot.max_rms_mm {cfg.max_rms_mm * 1000:g} um")
        # back to the reference point: the cell is left where it started
        await self.robot.move(j_ref, "grid")
        return JobResult(
            job=self.name, tool_id=self.tool.tool_id, rms_mm=transform.rms_mm,
            max_mm=transform.max_residual_mm, poses_used=count,
            image_pairs=self.counters.image_pairs, robot_moves=self.robot.moves_sent,
            details=details, camera_to_robot=transform, report_images=self.report_images)


class RepeatabilityJob(_JobBase):
    """Job 4: N image pairs at one pose, no motion in between (thesis 8.1.2, Tables 1-2).

    Reports per camera the circle centres and radii of every pair, their means, and the 6x6
    covariance of (x-image cx, cy, r, y-image cx, cy, r) in px^2 and um^2; ``rms_mm`` is the
    largest centre standard deviation in mm, ``max_mm`` the largest centre excursion from the
    mean in mm.
    """

    name = "repeatability"

    async def _run(self) -> JobResult:
        cfg = self.config.repeatability
        tcp = self.tool.best_tcp_mm
        ref_point = np.asarray(self.cell.reference_point_mm, dtype=float)
        await self.move_to_pivot(tcp, ref_point, cfg.azimuth_deg, cfg.tilt_deg, "approach")
        rows = []
        methods: list[dict[str, str]] = []
        for i in range(1, cfg.pairs + 1):
            frames = await self.grab_pair()
            cx, cy = await self.locate_pair(frames, cfg.azimuth_deg, cfg.tilt_deg)
            rows.append([*cx.centre_px, cx.radius_px, *cy.centre_px, cy.radius_px])
            methods.append({"x": cx.method, "y": cy.method})
            self.keep_overlay(f"repeatability{i:02d}", frames, (cx, cy), (None, None))
            self.report(int(100 * i / cfg.pairs), i, cfg.pairs)
        data = np.array(rows)
        cov_px = np.cov(data, rowvar=False)
        um_per_px = 1000.0 / self.cell.mapping.ppmm
        cov_um = cov_px * um_per_px ** 2
        std_px = np.sqrt(np.diag(cov_px))
        centre_std_mm = float(std_px[[0, 1, 3, 4]].max()) * um_per_px / 1000.0
        excursion_px = np.abs(data - data.mean(axis=0))[:, [0, 1, 3, 4]].max()
        labels = ["x_image_cx", "x_image_cy", "x_image_r", "y_image_cx", "y_image_cy",
                  "y_image_r"]
        details = {"labels": labels, "pairs": [_vec(r, 4) for r in data],
                   "mean_px": _vec(data.mean(axis=0), 4),
                   "covariance_px2": [_vec(r, 9) for r in cov_px],
                   "covariance_um2": [_vec(r, 9) for r in cov_um],
                   "std_px": _vec(std_px, 6), "std_um": _vec(std_px * um_per_px, 6),
                   "methods": methods}
        log.info("%s: %d pairs, centre std x-image (%.4f, %.4f) px, y-image (%.4f, %.4f) px",
                 self.name, cfg.pairs, std_px[0], std_px[1], std_px[3], std_px[4])
        return JobResult(
            job=self.name, tool_id=self.tool.tool_id, rms_mm=centre_std_mm,
            max_mm=float(excursion_px) * um_per_px / 1000.0, poses_used=cfg.pairs,
            image_pairs=self.counters.image_pairs, robot_moves=self.robot.moves_sent,
            details=details, report_images=self.report_images)


# --- the daemon's entry point -------------------------------------------------------------
JOB_CLASSES: dict[int, type[_JobBase]] = {
    1: PivotCalibrationJob, 2: VerifyJob, 3: CameraToRobotJob, 4: RepeatabilityJob,
}


def _attr(obj: Any, *names: str, default: Any = None) -> Any:
    for n in names:
        if isinstance(obj, Mapping) and n in obj:
            return obj[n]
        if hasattr(obj, n):
            return getattr(obj, n)
    return default


def tool_setup(tool: Any) -> ToolSetup:
    """A ToolSetup from the daemon's tool entry (a ToolSetup, or any object / mapping with
    ``id`` or ``tool_id``, ``nominal_tcp_mm`` and optionally ``tcp_mm``)."""
    if isinstance(tool, ToolSetup):
        return tool
    tool_id = _attr(tool, "tool_id", "id")
    nominal = _attr(tool, "nominal_tcp_mm")
    if tool_id is None or nominal is None:
        raise CalibrationError(f"tool entry {tool!r} has no id or nominal_tcp_mm")
    stored = _attr(tool, "tcp_mm")
    return ToolSetup(int(tool_id), tuple(float(v) for v in nominal),  # type: ignore[arg-type]
                     None if stored is None else tuple(float(v) for v in stored))


def cell_setup(cell: Any) -> CellSetup:
    """A CellSetup from the daemon's cell config (a CellSetup, or any object / mapping with
    ``reference_point_mm`` and either ``mapping`` / ``nominal_mapping`` (a
    NominalCameraMapping) or ``ppmm`` with optional ``image_y_sign_x`` / ``image_y_sign_y``;
    optional ``geometry``, ``joint_limits`` / ``limits``, ``y_scale``)."""
    if isinstance(cell, CellSetup):
        return cell
    ref = _attr(cell, "reference_point_mm")
    if ref is None:
        raise CalibrationError("cell config has no reference_point_mm")
    mapping = _attr(cell, "mapping", "nominal_mapping")
    if mapping is None:
        ppmm = _attr(cell, "ppmm")
        if ppmm is None:
            raise CalibrationError("cell config has neither a nominal mapping nor ppmm")
        mapping = NominalCameraMapping(float(ppmm), int(_attr(cell, "image_y_sign_x", default=1)),
                                       int(_attr(cell, "image_y_sign_y", default=1)))
    return CellSetup(
        tuple(float(v) for v in ref), mapping,  # type: ignore[arg-type]
        _attr(cell, "geometry", default=IDEAL_GEOMETRY),
        _attr(cell, "joint_limits", "limits", default=DEFAULT_LIMITS),
        float(_attr(cell, "y_scale", default=1.0)))


def cameras_pair(cameras: Any) -> tuple[Camera, Camera]:
    """(x-camera, y-camera) from a mapping with keys "x" and "y" or a sequence of two."""
    if isinstance(cameras, Mapping):
        return cameras["x"], cameras["y"]
    cams = tuple(cameras)
    if len(cams) != 2:
        raise CalibrationError(f"two cameras (x, y) are needed, got {len(cams)}")
    return cams[0], cams[1]


def make_job(job_id: int, tool: Any, robot: Robot, cameras: Any, cell: Any,
             config: ProcedureConfig, stored_transform: CameraToRobot | None = None,
             measurer: PairMeasurer | None = None, vision_config: Any = None,
             clock: Callable[[], float] = time.monotonic) -> _JobBase:
    """The job for the PLC's JOB register value (base.JOB_NAMES): 1 pivot calibration,
    2 verify, 3 camera-to-robot calibration, 4 repeatability.

    measurer defaults to the real image pipeline (VisionMeasurer with ``vision_config`` and the
    config's difference mode). Raises ValueError for an unknown job id.
    """
    if job_id not in JOB_CLASSES:
        raise ValueError(f"unknown job {job_id} (known: {sorted(JOB_CLASSES)})")
    if measurer is None:
        from pivotd.procedure.vision_measurer import VisionMeasurer

        measurer = VisionMeasurer(vision_config, config.difference_mode)
    return JOB_CLASSES[job_id](tool_setup(tool), robot, cameras_pair(cameras),
                               cell_setup(cell), config, measurer, stored_transform, clock)


def baseline_config(config: ProcedureConfig) -> ProcedureConfig:
    """The thesis procedure (plain servo to tolerance) with ``config``'s limits; its gate
    is relaxed to the servo tolerance, the accuracy the plain procedure can reach."""
    b = config.thesis_baseline()
    tol = config.servo_tolerance_mm
    return replace(b, quality=replace(b.quality, max_rms_mm=max(b.quality.max_rms_mm, 2 * tol),
                                      max_distance_mm=max(b.quality.max_distance_mm, 4 * tol)))
