"""Job 3, the camera-to-robot calibration: the 3x4 camera-to-robot transform from a grid of
moves.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from pivotd.calibration.camera_transform import (
    camera_points,
    fit_camera_to_robot,
)
from pivotd.calibration.ppmm import measure_grid_ppmm
from pivotd.errors import (
    QualityGateFailed,
)
from pivotd.kinematics import (
    pivot_position,
)
from pivotd.procedure.base import JobResult
from pivotd.procedure.jobs.base import (
    CalibrationJob,
    _vec,
)
from pivotd.procedure.motion_check import grab_following

log = logging.getLogger("pivotd.procedure")


def grid_offsets(step_mm: float, points_per_axis: int) -> np.ndarray:
    """(points^3, 3) robot displacements (mm), a cube grid centred on 0, the centre first."""
    half = (points_per_axis - 1) / 2.0
    ticks = (np.arange(points_per_axis) - half) * step_mm
    g = np.array(np.meshgrid(ticks, ticks, ticks, indexing="ij")).reshape(3, -1).T
    order = np.argsort(np.linalg.norm(g, axis=1), kind="stable")
    return g[order]


class CameraToRobotJob(CalibrationJob):
    """Job 3: the camera-to-robot transform (thesis Eq. 50-54, 95).

    The tool at the reference point (tilt ``camera_to_robot.tilt_deg``), the reference pair,
    then a cube grid of linear moves (``step_mm`` apart, ``points_per_axis`` per axis). At each
    point one pair: its shift against the reference gives the camera coordinates
    (pivotd.calibration.camera_transform.camera_points, z averaged over both images), the
    reported joints give the robot displacement. The 3x4 affine fit, gated by
    ``camera_to_robot.max_rms_mm`` (403), is the result's ``camera_to_robot``.
    """

    number = 3
    name = "camera-to-robot-calibration"
    report_series = "fit_residuals"

    async def _run(self) -> JobResult:
        cfg = self.config.camera_to_robot
        tcp = self.tool.best_tcp_mm
        ref_point = np.asarray(self.cell.reference_point_mm, dtype=float)
        az = self.config.planner.reference_azimuth_deg
        offsets = grid_offsets(cfg.step_mm, cfg.points_per_axis)
        count = len(offsets)
        j_ref = await self.approach(tcp, ref_point, az, cfg.tilt_deg)
        frames = await grab_following(self, 1, az, cfg.tilt_deg, "grid_reference")
        ref_circles = await self.take_reference(frames, az, cfg.tilt_deg)
        self.keep_overlay("grid_reference", frames, ref_circles, (None, None))
        p_ref = pivot_position(j_ref, tcp, self.cell.geometry)
        cam_pts, robot_pts, points = [], [], []
        for i, d in enumerate(offsets, start=1):
            if i == 1 and not np.any(d):  # the centre: the reference pair itself
                joints, shift = j_ref, await self.measure_shift(frames, az, cfg.tilt_deg)
            else:
                joints = await self.robot.move(self.linear_move(j_ref, d), "grid")
                # the tip window: a linear move, the tool's orientation unchanged
                self.expect_tip(joints, tcp, self.config.tip_window.tcp_uncertainty_mm, az,
                                cfg.tilt_deg)
                frames = await grab_following(self, i, az, cfg.tilt_deg, f"grid{i:02d}")
                shift = await self.measure_shift(frames, az, cfg.tilt_deg)
                self.keep_overlay(f"grid{i:02d}", frames, (shift.x.circle, shift.y.circle),
                                  ref_circles)
            cam = camera_points(np.asarray(shift.x.shift_px), np.asarray(shift.y.shift_px),
                                0.5, self.cell.y_scale)
            rob = pivot_position(joints, tcp, self.cell.geometry) - p_ref
            cam_pts.append(cam)
            robot_pts.append(rob)
            points.append({"offset_mm": _vec(d), "robot_mm": _vec(rob), "camera_px": _vec(cam, 4),
                           "vision": shift.as_record(),
                           "shift_px": (tuple(shift.x.shift_px), tuple(shift.y.shift_px))})
            self.report(int(100 * i / count), i, count)
        # PPMM (thesis Eq. 94) measured from the grid's robot moves; the camera
        # points are rebuilt with the measured y_scale before the fit (pivotd.calibration.ppmm)
        ppmm, cam_pts = measure_grid_ppmm(points, robot_pts, self.tool.tip_radius_mm,
                                          ref_circles)
        transform = fit_camera_to_robot(np.array(cam_pts), np.array(robot_pts))
        transform = dataclasses.replace(transform, ppmm=ppmm.ppmm, y_scale=ppmm.y_scale)
        nominal = self.cell.mapping.matrix
        details = {"matrix": [_vec(row, 9) for row in transform.matrix],
                   "nominal_matrix": [_vec(row, 9) for row in nominal],
                   "mm_per_px": _vec(transform.mm_per_px, 9),
                   "rms_mm": round(transform.rms_mm, 6),
                   "max_residual_mm": round(transform.max_residual_mm, 6),
                   "ppmm": ppmm.as_dict(),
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
