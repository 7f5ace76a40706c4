"""Job 5, verify health: the tool-health figures at a few orientations, without a
calibration; passes or fails against the tool table's limits.
"""

from __future__ import annotations

import logging

import numpy as np

from pivotd.errors import DegenerateFit, ToolOutOfSpecification
from pivotd.kinematics import forward, pivot_position
from pivotd.procedure.base import JobResult
from pivotd.procedure.health import health_views, measure_health, verdict_for
from pivotd.procedure.jobs.base import CalibrationJob, _vec
from pivotd.procedure.motion_check import grab_following

log = logging.getLogger("pivotd.procedure")


class VerifyHealthJob(CalibrationJob):
    """Job 5: is the tool still the tool? A quick check between test runs.

    The reference pose (tilt 0) with the stored TCP (else the nominal) at the reference point,
    then each of ``verify.orientations_deg`` reoriented about it: one pair each, located (no
    servo, no difference, no TCP solve). The same tool-health figures as a pivot calibration
    (pivotd/calibration/tool_health.py) from these views, judged against the tool table's
    limits: out of specification fails with ToolOutOfSpecification (420), the figures and the
    verdict in the failure's details (and the record's ``health``); without limits the job
    passes with the figures only. The tool's TCP is not measured (``tcp_mm`` is None).
    """

    number = 5
    name = "verify-health"
    # nothing per pose to plot (the record has neither residuals nor fit points): the
    # report's Tool health section holds the figures
    report_series = "fit_residuals"
    measures_health = True

    async def _run(self) -> JobResult:
        cfg = self.config.verify
        tcp = self.tool.best_tcp_mm
        ref_point = np.asarray(self.cell.reference_point_mm, dtype=float)
        orientations = [(self.config.planner.reference_azimuth_deg, 0.0),
                        *cfg.orientations_deg]
        count = len(orientations)
        observations = []
        joints = await self.approach(tcp, ref_point, *orientations[0])
        pivot = pivot_position(joints, tcp, self.cell.geometry)
        poses = []
        for k, (az, tilt) in enumerate(orientations, start=1):
            if k > 1:
                joints = await self.move_to_pivot(tcp, pivot, az, tilt, "reorient")
            frames = await grab_following(self, k, az, tilt, f"health{k:02d}")
            circles = await self.locate_pair(frames, az, tilt)
            pose = forward(joints, self.cell.geometry)
            observations.append((pose, *circles))
            self.keep_overlay(f"health{k:02d}", frames, circles, (None, None))
            self.report(int(100 * k / count), k, count)
            poses.append({"pose": k, "azimuth_deg": az, "tilt_deg": tilt,
                          "joints": _vec(joints.as_array()),
                          "radius_px": [round(c.radius_px, 4) for c in circles]})
        mapping = self.cell.mapping
        ppmm = float(mapping.ppmm)
        health = measure_health(health_views(
            observations, ppmm, ppmm / float(self.cell.y_scale),
            int(getattr(mapping, "image_y_sign_x", 1)),
            int(getattr(mapping, "image_y_sign_y", 1))), self.name)
        if health is None:
            raise DegenerateFit(f"{self.name}: the {count} poses give no tool-health figures "
                                "(see the log); more orientations in verify.orientations_deg")
        verdict = verdict_for(health, self.tool.limits, self.name)
        details = {"passed": verdict is None or verdict.in_spec, "tcp_used_mm": _vec(tcp),
                   "pivot_mm": _vec(pivot), "poses": poses,
                   "health": {**health.to_json_dict(),
                              "verdict": None if verdict is None else verdict.to_json_dict()}}
        if verdict is not None and not verdict.in_spec:
            raise ToolOutOfSpecification(f"{self.name}: {verdict.message}", details=details)
        return JobResult(
            job=self.name, tool_id=self.tool.tool_id, poses_used=count,
            image_pairs=self.counters.image_pairs, robot_moves=self.robot.moves_sent,
            details=details, report_images=self.report_images, health=health,
            health_verdict=verdict)
