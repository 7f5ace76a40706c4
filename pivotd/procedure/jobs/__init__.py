"""The calibration jobs, over the Robot and Camera protocols only; one module per job
(base.py holds what they share).

* :class:`PivotCalibrationJob` (job 1): the thesis procedure (7.2, Fig. 11) with residual
  correction and an early TCP re-estimate; ``ProcedureConfig.thesis_baseline()`` gives the
  plain thesis procedure with the same code.
* :class:`VerifyJob` (job 2): how far the stored TCP is off at a few orientations, no servo.
* :class:`CameraToRobotJob` (job 3): the 3x4 camera-to-robot transform from a grid of moves.
* :class:`RepeatabilityJob` (job 4): N pairs at one pose, covariance of centres and radii.
* :class:`VerifyHealthJob` (job 5): the tool-health figures at a few orientations, pass/fail
  against the tool table's limits, no calibration.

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

from pivotd.calibration.camera_transform import CameraToRobot
from pivotd.errors import CalibrationError
from pivotd.procedure.config import ProcedureConfig
from pivotd.procedure.jobs.base import (
    MAX_REPORT_PAIRS,
    CalibrationJob,
    CellSetup,
    ReportSeries,
    ToolSetup,
)
from pivotd.procedure.jobs.camera_to_robot import CameraToRobotJob, grid_offsets
from pivotd.procedure.jobs.pivot import PivotCalibrationJob
from pivotd.procedure.jobs.repeatability import RepeatabilityJob
from pivotd.procedure.jobs.verify import VerifyJob
from pivotd.procedure.jobs.verify_health import VerifyHealthJob
from pivotd.procedure.measure import PairMeasurer
from pivotd.protocols import Camera, Robot

__all__ = [
    "JOB_CLASSES", "JOB_NAMES", "MAX_REPORT_PAIRS", "CalibrationJob", "CameraToRobotJob",
    "CellSetup", "PivotCalibrationJob", "RepeatabilityJob", "ReportSeries", "ToolSetup",
    "VerifyHealthJob", "VerifyJob",
    "baseline_config", "cameras_pair", "grid_offsets", "job_class", "make_job",
]


# --- the job table: each class names its PLC job number ------------------------------------
def _table(*classes: type[CalibrationJob]) -> dict[int, type[CalibrationJob]]:
    table: dict[int, type[CalibrationJob]] = {}
    for cls in classes:
        if cls.number in table or cls.number <= 0:
            raise RuntimeError(f"job number {cls.number} of {cls.__name__} is not unique/positive")
        table[cls.number] = cls
    return table


#: PLC JOB register value -> job class (the one table; JOB_NAMES derives from it)
JOB_CLASSES: dict[int, type[CalibrationJob]] = _table(
    PivotCalibrationJob, VerifyJob, CameraToRobotJob, RepeatabilityJob, VerifyHealthJob)

#: PLC JOB register value -> job name (the PLC client, the status page and the logs use it)
JOB_NAMES: dict[int, str] = {number: cls.name for number, cls in JOB_CLASSES.items()}


def job_class(job_id: int) -> type[CalibrationJob]:
    """The job class for a PLC JOB value; ValueError for an unknown one."""
    try:
        return JOB_CLASSES[int(job_id)]
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"unknown job {job_id} (known: {sorted(JOB_CLASSES)})") from None


def cameras_pair(cameras: Any) -> tuple[Camera, Camera]:
    """(x-camera, y-camera) from a mapping with keys "x" and "y" or a sequence of two."""
    if isinstance(cameras, Mapping):
        return cameras["x"], cameras["y"]
    cams = tuple(cameras)
    if len(cams) != 2:
        raise CalibrationError(f"two cameras (x, y) are needed, got {len(cams)}")
    return cams[0], cams[1]


def make_job(job_id: int, tool: ToolSetup, robot: Robot, cameras: Any, cell: CellSetup,
             config: ProcedureConfig, stored_transform: CameraToRobot | None = None,
             measurer: PairMeasurer | None = None, vision_config: Any = None,
             clock: Callable[[], float] = time.monotonic) -> CalibrationJob:
    """The job for the PLC's JOB register value (JOB_CLASSES: 1 pivot calibration, 2 verify,
    3 camera-to-robot calibration, 4 repeatability, 5 verify health).

    ``tool`` a ToolSetup, ``cell`` a CellSetup (TypeError otherwise); ``cameras`` a mapping
    with keys "x" and "y" or a pair. measurer defaults to the real image pipeline
    (VisionMeasurer with ``vision_config`` and the config's difference mode). Raises
    ValueError for an unknown job id.
    """
    cls = job_class(job_id)
    if measurer is None:
        from pivotd.procedure.vision_measurer import VisionMeasurer
        from pivotd.vision import VisionConfig

        if cls.measures_health:  # the tool-health figures need the stem axis
            vision_config = replace(vision_config or VisionConfig(), stem_axis=True)
        measurer = VisionMeasurer(vision_config, config.difference_mode)
    return cls(tool, robot, cameras_pair(cameras), cell, config, measurer, stored_transform,
               clock)


def baseline_config(config: ProcedureConfig) -> ProcedureConfig:
    """The thesis procedure (plain servo to tolerance) with ``config``'s limits; its gate
    is relaxed to the servo tolerance, the accuracy the plain procedure can reach."""
    b = config.thesis_baseline()
    tol = config.servo_tolerance_mm
    q = b.quality  # the optional RMS limits (off by default) relaxed if set
    return replace(b, quality=replace(
        q, max_rms_mm=None if q.max_rms_mm is None else max(q.max_rms_mm, 2 * tol),
        max_distance_mm=None if q.max_distance_mm is None else max(q.max_distance_mm, 4 * tol)))
