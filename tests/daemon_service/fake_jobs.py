"""A stand-in job maker for `pivotd run --job-factory tests.daemon_service.fake_jobs:make_job`.

Same signature as pivotd.procedure.jobs.make_job. The job reads the robot's joints, grabs one
pair from the cameras (the real drivers of the config), reports progress over
``FAKE_POSES`` poses spread over ``$PIVOTD_FAKE_JOB<N>_S`` (job N) or ``$PIVOTD_FAKE_JOB_S``
seconds (default 0.4 s) and
returns a TCP that encodes the tool id and the job id, so a test can tell results apart:
tcp_mm = (0.1 * tool, 0.01 * job, nominal z - 0.5).
Job 3 returns a camera-to-robot transform (the identity-like 3x4 matrix / 360).
``$PIVOTD_FAKE_JOB<N>_FAIL`` = an error code: job N fails with it at its 3rd pose, with the
message ``fake job <N>: failed at pose 3 (x-image 0.00 % changed)``, after 2 poses, 1 pair and
3 moves (its ``work_done``).
"""

from __future__ import annotations

import asyncio
import os
from typing import Any

import numpy as np

from pivotd.errors import PivotdError
from pivotd.procedure.base import JobResult, Progress, ProgressCallback
from pivotd.procedure.jobs import JOB_NAMES
from pivotd.procedure.measure import ViewCircle
from pivotd.procedure.overlay import make_overlay

FAKE_POSES = 4


class FakeTransform:
    def __init__(self) -> None:
        self.matrix = np.hstack([np.eye(3) / 360.0, np.zeros((3, 1))])
        self.residuals_mm = np.full((8, 3), 0.0005)
        self.rms_mm = 0.0008
        self.max_residual_mm = 0.0009


class FakeJob:
    def __init__(self, job_id: int, tool: Any, robot: Any, cameras: Any) -> None:
        self.job_id = job_id
        self.name = JOB_NAMES[job_id]
        self.tool = tool
        self.robot = robot
        self.cameras = cameras

    def work_done(self) -> dict[str, int]:
        return {"poses_used": 2, "image_pairs": 1, "robot_moves": 3}

    async def run(self, progress: ProgressCallback) -> JobResult:
        duration = float(os.environ.get(f"PIVOTD_FAKE_JOB{self.job_id}_S",
                                        os.environ.get("PIVOTD_FAKE_JOB_S", "0.4")))
        joints = await self.robot.read_joints()
        frame_x = await self.cameras["x"].grab(5.0)
        frame_y = await self.cameras["y"].grab(5.0)
        poses = []
        try:
            for k in range(1, FAKE_POSES + 1):
                progress(Progress(self.name, int(100 * k / FAKE_POSES), k, FAKE_POSES))
                fail = os.environ.get(f"PIVOTD_FAKE_JOB{self.job_id}_FAIL")
                if fail and k == 3:
                    raise PivotdError(f"fake job {self.job_id}: failed at pose 3 (x-image "
                                      "0.00 % changed)", code=int(fail))
                poses.append({"pose": k, "residual_mm": [0.001 * k, -0.0005 * k, 0.0002]})
                await asyncio.sleep(duration / FAKE_POSES)
        except asyncio.CancelledError:
            await self.robot.stop()
            raise
        nominal = self.tool.nominal_tcp_mm
        tcp = (0.1 * self.tool.tool_id, 0.01 * self.job_id, nominal[2] - 0.5)
        # quarter-size images: the report code is the same, the PNGs four times smaller
        small_x, small_y = frame_x.image[::4, ::4], frame_y.image[::4, ::4]
        h, w = small_x.shape
        circle = ViewCircle((w / 2, h / 2), (w / 2 - 45.0, h / 2), 45.0, "poly", {"poly": 0.9})
        reference = ViewCircle((w / 2 + 3, h / 2), (w / 2 - 42.0, h / 2), 45.0, "poly")
        return JobResult(
            job=self.name, tool_id=self.tool.tool_id, tcp_mm=tcp,
            pivot_mm=(joints.x, joints.y, joints.z - 120.0), rms_mm=0.0011, max_mm=0.0021,
            poses_used=FAKE_POSES, image_pairs=1, robot_moves=0,
            details={"poses": poses,
                     "solution": {"distances_mm": [0.001, 0.002, 0.0015, 0.0005]}},
            camera_to_robot=FakeTransform() if self.job_id == 3 else None,
            report_images={"pose01_x": make_overlay(small_x, circle, reference, "pose01 x"),
                           "pose01_y": small_y},
        )


def make_job(job_id: int, tool: Any, robot: Any, cameras: Any, cell: Any, config: Any,
             stored_transform: Any = None, vision_config: Any = None, **_: Any) -> FakeJob:
    return FakeJob(job_id, tool, robot, cameras)
