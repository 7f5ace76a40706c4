"""The pivot job on cells worse than their encoders: an honest uncertainty on
every result, the gate on its 95 % bound, and no success from frames that do not follow the
robot. In-process simulated cell (SimRobot, SimCamera, real vision)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from pivotd.configtools import load_yaml
from pivotd.errors import ImplausibleResiduals, PivotdError, QualityGateFailed
from pivotd.procedure.config import ProcedureConfig
from pivotd.procedure.jobs import make_job
from pivotd.resources import scenes_dir
from tests.procedure.simcell import make_rig

pytestmark = pytest.mark.slow


def robot_of(scene: str) -> dict:
    robot = load_yaml(scenes_dir() / f"{scene}.yaml")["robot"]
    keys = ("unobserved_repeatability_mm", "unobserved_repeatability_deg", "backlash_mm",
            "backlash_deg", "thermal_drift_um_per_min", "thermal_drift_direction",
            "command_resolution_mm")
    return {k: robot[k] for k in keys if k in robot}


def run(config: ProcedureConfig = ProcedureConfig(), **scene):  # noqa: ANN003, ANN202
    rig = make_rig(time_scale=1.0, robot={"time_per_move_s": 0.3, "settle_s": 0.0, **scene})
    job = make_job(1, rig.tool, rig.robot, rig.cameras, rig.setup, config)
    return rig, job


def test_realistic_cell_passes_the_default_gate_with_an_honest_bound() -> None:
    rig, job = run(**robot_of("realistic"))
    result = asyncio.run(job.run(lambda p: None))
    error = float(np.linalg.norm(np.asarray(result.tcp_mm) - rig.cell.true_tcp_mm))
    u = result.details["uncertainty"]
    assert 0.005 < result.tcp_u95_mm < ProcedureConfig().quality.max_u95_mm
    assert error <= result.tcp_u95_mm, (error, result.tcp_u95_mm)
    assert len(result.tcp_sigma_mm) == 3 and all(s > 0.001 for s in result.tcp_sigma_mm)
    assert u["tcp_u95_mm"] == pytest.approx(result.tcp_u95_mm, abs=1e-9)
    assert result.details["quality_gate"]["tcp_u95_mm"] == pytest.approx(result.tcp_u95_mm,
                                                                          abs=1e-6)
    # the encoders do not see the error: the per-pose residuals are several um
    assert result.details["solution"]["mean_distance_mm"] > 0.003


def test_thesis_like_cell_is_refused_by_the_default_gate() -> None:
    rig, job = run(**robot_of("thesis-like"))
    with pytest.raises(QualityGateFailed, match="95 % bound") as exc:
        asyncio.run(job.run(lambda p: None))
    assert exc.value.code == 403
    assert exc.value.details["quality_gate"]["tcp_u95_mm"] > 0.05


def test_a_frozen_camera_never_ends_in_success() -> None:
    """From the 3rd grab of each camera on, the cameras deliver their 2nd frame again (the
    reference pose's neighbour): the job must fail, not report a TCP."""
    rig, job = run()
    last: dict = {}
    count = {"x": 0, "y": 0}
    original = rig.cell.render_frame

    def render_frame(view, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
        count[view] += 1
        if count[view] > 2 and view in last:
            return last[view]
        last[view] = original(view, *args, **kwargs)
        return last[view]

    rig.cell.render_frame = render_frame  # type: ignore[method-assign]
    with pytest.raises(PivotdError) as exc:  # a documented error, never a success
        asyncio.run(job.run(lambda p: None))
    # the image-follows-the-motion check sees it first (305: the images did not move after a
    # servo move); without it: 406 (residuals), 504 / 505 (the servo chases a picture that
    # does not move), 401 / 403
    assert exc.value.code in (305, 406, 504, 505, 401, 403), exc.value
    if isinstance(exc.value, ImplausibleResiduals):
        assert "do not follow the robot" in str(exc.value)
