"""Job 2, verify: how far the stored TCP is off at a few orientations, no servo.
"""

from __future__ import annotations

import logging

import numpy as np

from pivotd.errors import (
    VerifyFailed,
)
from pivotd.kinematics import (
    forward,
    pivot_position,
)
from pivotd.procedure.base import JobResult
from pivotd.procedure.jobs.base import (
    CalibrationJob,
    _vec,
)
from pivotd.procedure.jobs.pivot import _pairwise_update, _PoseRecord
from pivotd.procedure.motion_check import grab_following

log = logging.getLogger("pivotd.procedure")


class VerifyJob(CalibrationJob):
    """Job 2: measure how far the stored TCP is off, without a calibration.

    Reference pose (tilt 0) with the stored TCP at the reference point, the reference pair;
    then each configured orientation reoriented about the stored TCP, one pair each, no servo.
    The residual at orientation i is (R_i - R_ref)(c_true - c_stored); its length is the
    offset reported, and the offsets' least-squares solution gives the measured TCP.
    Fails with VerifyFailed (404) if any offset exceeds ``verify.max_offset_mm``.
    """

    number = 2
    name = "verify"
    report_series = "pose_residuals"

    async def _run(self) -> JobResult:
        cfg = self.config.verify
        stored = self.tool.best_tcp_mm
        ref_point = np.asarray(self.cell.reference_point_mm, dtype=float)
        count = len(cfg.orientations_deg) + 1
        ref_az = self.config.planner.reference_azimuth_deg
        j_ref = await self.approach(stored, ref_point, ref_az, 0.0)
        frames = await grab_following(self, 1, ref_az, 0.0, "verify01")
        ref_circles = await self.take_reference(frames, ref_az, 0.0)
        self.keep_overlay("verify01_reference", frames, ref_circles, (None, None))
        records = [_PoseRecord(1, ref_az, 0.0, j_ref, forward(j_ref, self.cell.geometry),
                               np.zeros(3), 0, 1, None, ref_circles)]
        pivot = pivot_position(j_ref, stored, self.cell.geometry)
        for k, (az, tilt) in enumerate(cfg.orientations_deg, start=2):
            joints = await self.move_to_pivot(stored, pivot, az, tilt, "reorient")
            self.expect_tip(joints, stored, self.config.tip_window.tcp_uncertainty_mm, az, tilt)
            frames = await grab_following(self, k, az, tilt, f"verify{k:02d}")
            shift = await self.measure_shift(frames, az, tilt)
            residual = self.residual_mm(shift)
            records.append(_PoseRecord(k, az, tilt, joints, forward(joints, self.cell.geometry),
                                       residual, 0, 1, shift))
            self.counters.poses_done = len(records)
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
