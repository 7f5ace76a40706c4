"""Job 4, repeatability: N pairs at one pose, covariance of centres and radii.
"""

from __future__ import annotations

import logging

import numpy as np

from pivotd.procedure.base import JobResult
from pivotd.procedure.jobs.base import (
    CalibrationJob,
    _vec,
)
from pivotd.procedure.motion_check import grab_following

log = logging.getLogger("pivotd.procedure")


class RepeatabilityJob(CalibrationJob):
    """Job 4: N image pairs at one pose, no motion in between (thesis 8.1.2, Tables 1-2).

    Reports per camera the circle centres and radii of every pair, their means, and the 6x6
    covariance of (x-image cx, cy, r, y-image cx, cy, r) in px^2 and um^2; ``rms_mm`` is the
    largest centre standard deviation in mm, ``max_mm`` the largest centre excursion from the
    mean in mm.
    """

    number = 4
    name = "repeatability"
    report_series = "centre_deviations"

    async def _run(self) -> JobResult:
        cfg = self.config.repeatability
        tcp = self.tool.best_tcp_mm
        ref_point = np.asarray(self.cell.reference_point_mm, dtype=float)
        joints = await self.approach(tcp, ref_point, cfg.azimuth_deg, cfg.tilt_deg)
        rows = []
        methods: list[dict[str, str]] = []
        for i in range(1, cfg.pairs + 1):
            # the tip window: the same pose, the tip where the last pair saw it
            self.expect_tip(joints, tcp, 0.0, cfg.azimuth_deg, cfg.tilt_deg)
            frames = await grab_following(self, i, cfg.azimuth_deg, cfg.tilt_deg,
                                          f"repeatability{i:02d}")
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
