"""The calibration jobs, over the Robot and Camera protocols only; one module per job
(base.py holds what they share).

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

import time
from collections.abc import Callable, Mapping
from dataclasses import replace
from typing import Any

from pivotd.calibration.camera_transform import CameraToRobot, NominalCameraMapping
from pivotd.errors import CalibrationError
from pivotd.kinematics import DEFAULT_LIMITS, IDEAL_GEOMETRY
from pivotd.procedure.config import ProcedureConfig
from pivotd.procedure.jobs.base import MAX_REPORT_PAIRS, CellSetup, ToolSetup, _JobBase
from pivotd.procedure.jobs.camera_to_robot import CameraToRobotJob, grid_offsets
from pivotd.procedure.jobs.pivot import PivotCalibrationJob
from pivotd.procedure.jobs.repeatability import RepeatabilityJob
from pivotd.procedure.jobs.verify import VerifyJob
from pivotd.procedure.measure import PairMeasurer
from pivotd.protocols import Camera, Robot

__all__ = [
    "JOB_CLASSES", "MAX_REPORT_PAIRS", "CameraToRobotJob", "CellSetup", "PivotCalibrationJob",
    "RepeatabilityJob", "ToolSetup", "VerifyJob", "baseline_config", "cameras_pair",
    "cell_setup", "grid_offsets", "make_job", "tool_setup",
]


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
    q = b.quality  # the optional RMS limits (off by default) relaxed if set
    return replace(b, quality=replace(
        q, max_rms_mm=None if q.max_rms_mm is None else max(q.max_rms_mm, 2 * tol),
        max_distance_mm=None if q.max_distance_mm is None else max(q.max_distance_mm, 4 * tol)))
