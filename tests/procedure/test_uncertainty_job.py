"""The pivot job on cells worse than their encoders: an honest uncertainty on
every result, the gate on its 95 % bound, and no success from frames that do not follow the
robot. In-process simulated cell (SimRobot, SimCamera, real vision)."""

from __future__ import annotations

import asyncio
import dataclasses

import numpy as np
import pytest

from pivotd.calibration.tcp import solve_tcp
from pivotd.configtools import load_yaml
from pivotd.errors import ImplausibleResiduals, PivotdError, QualityGateFailed
from pivotd.joints import Joints
from pivotd.kinematics import forward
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


def run(config: ProcedureConfig = ProcedureConfig(), seed: int | None = None,  # noqa: ANN201
        changes: dict | None = None, time_scale: float = 1.0, **scene):  # noqa: ANN003
    extra = dict(changes or {})
    if seed is not None:
        extra["seed"] = seed
    # 2448 x 1024 frames as benchmarks/uncertainty.py: the same tip (360 px across) and
    # optics at half the pixels to render and search. ``time_scale`` 1: the wall clock, as a
    # drifting robot needs (the vision's time is the cell's time too)
    cameras = {view: {"height_px": 1024} for view in ("x", "y")}
    rig = make_rig(time_scale=time_scale,
                   robot={"time_per_move_s": 0.3, "settle_s": 0.0, **scene},
                   cameras=cameras, **extra)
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
    rig, job = run(time_scale=20.0)  # the default robot: no drift, no unobserved error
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


def test_without_residual_correction_the_bound_is_that_of_the_procedure() -> None:
    """residual_correction false on the realistic robot: the poses land off the reference by
    what the TCP estimate is off, a pattern any TCP fits, so the residuals of the
    uncorrected solve are blind to it (this run: 14 um of error, the correction's model said
    9.8 um). The bound is that of the corrected poses plus the known shift of leaving the
    measured residuals out, and the gate says which model it is."""
    config = dataclasses.replace(ProcedureConfig(), residual_correction=False)
    rig, job = run(config, seed=1, **robot_of("realistic"))
    result = asyncio.run(job.run(lambda p: None))
    error = float(np.linalg.norm(np.asarray(result.tcp_mm) - rig.cell.true_tcp_mm))
    assert error <= result.tcp_u95_mm, (error, result.tcp_u95_mm)
    gate = result.details["quality_gate"]
    assert gate["bound_model"].startswith("no residual correction")
    budget = {t["term"]: t for t in result.details["uncertainty"]["budget"]}
    shift = budget["measured residuals not corrected (known bias)"]
    # the shift is the corrected solve's TCP minus the reported one (same poses, LSQ)
    poses = [p for p in result.details["poses"]]
    P = np.stack([forward(Joints.from_array(np.asarray(p["joints"]))) for p in poses])
    r = np.stack([np.asarray(p["residual_mm"]) for p in poses])
    corrected = solve_tcp(P, r).tcp_mm
    assert shift["u95_um"] == pytest.approx(
        np.linalg.norm(corrected - np.asarray(result.tcp_mm)) * 1e3, abs=0.05)
    assert shift["combined"] == "linear" and shift["u95_um"] > 1.0


def test_a_robot_scale_off_by_a_tenth_of_a_percent_is_inside_its_configured_bound() -> None:
    """The true linear axes move 0.1 % more than reported (scene robot.geometry.linear_axes):
    the TCP scales with the robot by ~100 um and no residual shows it (the bound without
    the term: ~14 um, a confident wrong TCP). With the scale's standard uncertainty
    configured (1000 ppm per axis) the bound carries it."""
    budget = dataclasses.replace(
        ProcedureConfig().uncertainty.budget, robot_linear_scale_ppm=(1000.0, 1000.0, 1000.0))
    config = dataclasses.replace(
        ProcedureConfig(), quality=dataclasses.replace(ProcedureConfig().quality,
                                                       max_u95_mm=1.0),
        uncertainty=dataclasses.replace(ProcedureConfig().uncertainty, budget=budget))
    scaled = {"geometry": {"linear_axes": [[1.001, 0.0, 0.0], [0.0, 1.001, 0.0],
                                           [0.0, 0.0, 1.001]]}}
    rig, job = run(config, seed=3, **robot_of("realistic"), **scaled)
    result = asyncio.run(job.run(lambda p: None))
    error = float(np.linalg.norm(np.asarray(result.tcp_mm) - rig.cell.true_tcp_mm))
    u = result.details["uncertainty"]
    scale = [t for t in u["budget"] if t["term"].startswith("robot linear scale")]
    assert error > 0.06  # the scale's effect, far beyond the residuals' ~5 um
    assert error <= result.tcp_u95_mm, (error, result.tcp_u95_mm)
    assert sum(t["u95_um"] for t in scale) > 100.0
    assert "robot_linear_scale_ppm" not in u["assumptions"]
    assert "robot_tilt_zero_deg" in u["assumptions"]


@pytest.mark.parametrize("max_u95_mm", [ProcedureConfig().quality.max_u95_mm, 1.0])
def test_an_out_of_round_tip_is_inside_its_bound_or_refused(max_u95_mm: float) -> None:
    """A tip 3 % out of round (radius r (1 + 0.03 cos 2 (phi - 45 deg)), r = 0.5 mm: 30 um
    largest minus smallest radius) biases the TCP along the axis by ~30 um, which the
    residuals do not show (without the term: 30 um of error, a bound of 24 um). With the
    tool table's tip_roundness_mm the bound carries the bias: the default gate refuses it
    (403, naming the term), a wide gate passes a TCP inside its bound."""
    config = dataclasses.replace(
        ProcedureConfig(), quality=dataclasses.replace(ProcedureConfig().quality,
                                                       max_u95_mm=max_u95_mm))
    # the default robot (no drift, no unobserved error): 20x faster than the wall clock
    rig, job = run(config, seed=2, time_scale=20.0,
                   changes={"tool": {"asymmetry": 0.03, "asymmetry_angle_deg": 45.0}})
    job.tool = dataclasses.replace(job.tool, tip_roundness_mm=0.03)
    try:
        result = asyncio.run(job.run(lambda p: None))
    except QualityGateFailed as exc:
        assert max_u95_mm < 0.1
        assert exc.code == 403 and "tip out-of-roundness" in str(exc)
        budget = exc.details["uncertainty"]["budget"]
        tip = next(t for t in budget if t["term"] == "tip out-of-roundness")
        assert tip["key"] == "tools.1.tip_roundness_mm" and tip["u95_um"] >= 60.0
        return
    assert max_u95_mm >= 0.1, "a bound the default gate passes despite a 60+ um tip term"
    error = float(np.linalg.norm(np.asarray(result.tcp_mm) - rig.cell.true_tcp_mm))
    assert error > 0.015  # the tip's bias is there
    assert error <= result.tcp_u95_mm, (error, result.tcp_u95_mm)


def test_backlash_bias_of_the_plan_is_corrected_once_the_play_is_given() -> None:
    """The realistic robot's 3 um backlash alone (no random error, no drift): every run's
    plan approaches each pose from the same sides, so the play biases every TCP alike
    (~4.4 um, mostly along the axis, +0.5 um in y: the bias the benchmark runs share). With
    the play given the poses are corrected against the side their axes rest from."""
    robot = {**robot_of("realistic"), "unobserved_repeatability_mm": 0.0,
             "unobserved_repeatability_deg": 0.0, "thermal_drift_um_per_min": 0.0}
    budget = dataclasses.replace(ProcedureConfig().uncertainty.budget,
                                 robot_backlash_mm=(0.003, 0.003, 0.003))
    errors = {}
    for name, config in (("bare", ProcedureConfig()), ("corrected", dataclasses.replace(
            ProcedureConfig(), uncertainty=dataclasses.replace(ProcedureConfig().uncertainty,
                                                               budget=budget)))):
        # no drift and no per-move random error: the simulated time the vision takes does
        # not change the cell, which may run 20x faster than the wall clock
        rig, job = run(config, seed=1, time_scale=20.0, **robot)
        result = asyncio.run(job.run(lambda p: None))
        errors[name] = np.asarray(result.tcp_mm) - rig.cell.true_tcp_mm
        approach = [p["rest_side"][:3] for p in result.details["poses"]]
        assert all(set(a) <= {-1, 0, 1} for a in approach) and any(0 not in a for a in approach)
    assert np.linalg.norm(errors["bare"]) > 0.003
    assert np.linalg.norm(errors["corrected"]) < 0.3 * np.linalg.norm(errors["bare"])
    assert abs(errors["corrected"][1]) < 0.5 * abs(errors["bare"][1])
