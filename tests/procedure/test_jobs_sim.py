"""The jobs end to end on the in-process simulated cell (SimRobot, SimCamera, real vision).

TCP errors are asserted in um against the scene's true TCP. The default scene's tip is 0.1 %
out of round (``tool.asymmetry: 0.001``, the benchmark's largest): any circle fitted to the
front arc of such a tip sits about 2 * 0.001 * r = 1 um (r = 0.5 mm) along the axis from the
sphere centre, at every orientation, so the calibration finds a pivot about 1 um along the axis
from the true one (measured: 1.2 um, almost all of it in z). The default scene's bound is
therefore 2 um (the 1 um bias + the 1 um robot repeatability's and the vision's share, as the
round-tip bound); with a round tip the bound is 1.5 um.

The off-nominal scenes (OFF_NOMINAL: the true TCP 0.5 mm across and 1 mm along off the
nominal, the issue's limits) run every job: pivot, verify, camera-to-robot, repeatability.
"""

from __future__ import annotations

import asyncio
import json
from dataclasses import replace

import numpy as np
import pytest

from pivotd.errors import VerifyFailed
from pivotd.procedure.base import Progress
from pivotd.procedure.config import (
    CameraToRobotSettings,
    ProcedureConfig,
    RepeatabilitySettings,
)
from pivotd.procedure.jobs import ToolSetup, baseline_config, make_job
from tests.procedure.simcell import NOMINAL_PPMM, NOMINAL_TCP_MM, make_rig

pytestmark = pytest.mark.slow


def _run_pivot(config: ProcedureConfig = ProcedureConfig(), **scene):  # noqa: ANN003, ANN202
    rig = make_rig(**scene)
    job = make_job(1, rig.tool, rig.robot, rig.cameras, rig.setup, config)
    progress: list[Progress] = []
    result = asyncio.run(job.run(progress.append))
    error_um = (np.asarray(result.tcp_mm) - rig.cell.true_tcp_mm) * 1000.0
    return rig, result, error_um, progress


#: true TCPs 0.5 mm across and 1 mm along off the nominal (0, 0, -120) (tip round)
OFF_NOMINAL = [
    (0.5, 0.0, -121.0),       # 0.5 mm across, 1 mm along (longer tool)
    (-0.3, 0.4, -119.0),      # 0.5 mm across, 1 mm along (shorter tool)
]


def _off_nominal_rig(true_tcp: tuple[float, float, float]):  # noqa: ANN202
    return make_rig(tool={"true_tcp_mm": list(true_tcp), "asymmetry": 0.0})


def test_pivot_default_scene() -> None:
    rig, result, error_um, progress = _run_pivot()
    # 0.1 % out of round: about 1 um bias along the axis (module docstring)
    assert np.linalg.norm(error_um) <= 2.0, error_um
    assert result.poses_used == 8
    # residual correction: at most 1.5 image pairs per pose
    assert result.image_pairs <= 12
    assert result.rms_mm is not None and result.rms_mm < 0.002
    # progress: pose k of K, rising to 100 %
    assert progress[-1].percent == 100
    assert {p.pose_count for p in progress} == {8}
    assert max(p.pose_index for p in progress) == 8
    assert any(p.residual_mm is not None for p in progress)
    # every pose after the reference records the winning method and every method's fit
    poses = result.details["poses"]
    assert len(poses) == 8
    assert len(poses[0]["vision"]["x"]["methods"]) == 6  # the reference pair's located circles
    for p in poses[1:]:
        for view in ("x", "y"):
            v = p["vision"][view]
            assert v["method"] in v["methods"]
            assert len(v["methods"]) == 6
    json.dumps(result.details)  # the history record must be JSON
    # the report records: a crop and every method's kept points (drawn by the report writer)
    assert "pose01_reference_x" in result.report_images
    # an overlay per grabbed image (servo iterations apart): 2 per pair
    assert len(result.report_images) == 2 * result.image_pairs
    last = result.report_images[f"pose08_it{poses[7]['servo_moves']}_y"]
    assert last.image.ndim == 2 and last.image.size < 600 * 600
    assert last.winner == poses[7]["vision"]["y"]["method"] and len(last.methods) == 6
    assert last.reference_px is not None and last.contour_px is not None
    assert rig.robot_is_stopped()


@pytest.mark.parametrize("true_tcp", OFF_NOMINAL)
def test_pivot_true_tcp_off_nominal(true_tcp: tuple[float, float, float]) -> None:
    _, result, error_um, _ = _run_pivot(tool={"true_tcp_mm": list(true_tcp), "asymmetry": 0.0})
    assert np.linalg.norm(error_um) <= 1.5, error_um
    assert result.image_pairs <= 12


def test_pivot_centre_mode_and_cone_tool() -> None:
    config = replace(ProcedureConfig(), difference_mode="centre")
    _, result, error_um, _ = _run_pivot(
        config, tool={"body": "cone", "true_tcp_mm": [0.2, 0.3, -120.5], "asymmetry": 0.0})
    assert result.details["mode"] == "centre"
    assert np.linalg.norm(error_um) <= 1.5, error_um


def test_thesis_baseline_servos_every_pose() -> None:
    _, result, error_um, _ = _run_pivot(baseline_config(ProcedureConfig()),
                                        tool={"asymmetry": 0.0})
    poses = result.details["poses"]
    # each pose off the reference orientation is servoed until every axis is within 10 um
    assert all(abs(v) <= 0.010 for p in poses for v in p["residual_mm"])
    assert result.image_pairs > 12
    assert np.linalg.norm(error_um) <= 15.0


def _expected_offsets_mm(stored: np.ndarray, true: np.ndarray) -> np.ndarray:
    """|(R_i - R_ref)(c_true - c_stored)| at the verify orientations (robot kinematics)."""
    from pivotd.kinematics import forward, reorient_about_point

    ref = forward(reorient_about_point(stored, np.zeros(3), 0.0, 0.0))[:3, :3]
    return np.array([
        np.linalg.norm((forward(reorient_about_point(stored, np.zeros(3), az, tilt))[:3, :3]
                        - ref) @ (true - stored))
        for az, tilt in ProcedureConfig().verify.orientations_deg])


@pytest.mark.parametrize("true_tcp", [None, *OFF_NOMINAL])  # None: the default scene's
def test_verify_stored_tcp_good_and_bad(true_tcp: tuple[float, float, float] | None) -> None:
    rig = make_rig(tool={"asymmetry": 0.0}) if true_tcp is None else _off_nominal_rig(true_tcp)
    true = np.asarray(rig.cell.true_tcp_mm, dtype=float)
    tool = ToolSetup(1, NOMINAL_TCP_MM, tcp_mm=tuple(float(v) for v in true))
    result = asyncio.run(make_job(2, tool, rig.robot, rig.cameras, rig.setup,
                                  ProcedureConfig()).run(lambda p: None))
    # no servo: the offsets are the robot's repeatability (1 um per axis) and the vision noise
    # (measured 2.8-3 um at most)
    assert result.max_mm is not None and result.max_mm < 0.005
    assert result.details["passed"] is True
    # lift, the pre-pose (the stored TCP is off the nominal: a small move at the pre-pose
    # height), slow descent, 3 orientations
    assert result.robot_moves == 6 and result.image_pairs == 4
    assert result.details["moves"] == {"retreat": 1, "approach": 2, "reorient": 3}
    assert np.linalg.norm(np.asarray(result.tcp_mm) - true) * 1000 < 2.0
    # the nominal TCP is 0.66-1.12 mm off: the verify job says so with its code, and its
    # figures: offsets of 0.16-1 mm, as the kinematics predict them from the true TCP, and
    # the measured TCP within a few um of the truth (measured 2-5 um: the nominal mapping
    # ignores the cameras' 0.2-0.45 deg misalignment, about 0.8 % of a 0.5-1 mm residual)
    with pytest.raises(VerifyFailed) as info:
        asyncio.run(make_job(2, ToolSetup(1, NOMINAL_TCP_MM), rig.robot, rig.cameras, rig.setup,
                             ProcedureConfig()).run(lambda p: None))
    exc = info.value
    assert exc.code == 404
    expected = _expected_offsets_mm(np.asarray(NOMINAL_TCP_MM), true)
    assert expected.min() > 0.15
    assert np.allclose(exc.details["offsets_mm"], expected, rtol=0.01, atol=0.002)
    assert exc.max_offset_mm == pytest.approx(expected.max(), rel=0.01)
    measured_error_um = (np.asarray(exc.measured_tcp_mm) - true) * 1000
    assert np.linalg.norm(measured_error_um) < 6.0, measured_error_um
    assert exc.details["passed"] is False and len(exc.details["poses"]) == 4
    json.dumps(exc.details, allow_nan=False)
    assert rig.robot_is_stopped()


def test_camera_to_robot_recovers_the_cameras() -> None:
    rig = make_rig(tool={"asymmetry": 0.0})
    config = replace(ProcedureConfig(),
                     camera_to_robot=CameraToRobotSettings(step_mm=0.4, points_per_axis=2))
    result = asyncio.run(make_job(3, rig.tool, rig.robot, rig.cameras, rig.setup,
                                  config).run(lambda p: None))
    transform = result.camera_to_robot
    assert result.poses_used == 8 and result.rms_mm is not None and result.rms_mm < 0.001
    # x camera at 359.95 px/mm, y camera 359.52: the PPMM step measures both from the grid's
    # moves, and the y image is expressed in x-image px (y_scale = 359.95 / 359.52)
    assert transform.ppmm == pytest.approx((359.95, 359.52), rel=3e-4)
    assert transform.y_scale == pytest.approx(359.95 / 359.52, rel=3e-4)
    assert result.details["ppmm"]["x"]["ppmm"] == pytest.approx(359.95, rel=3e-4)
    assert abs(result.details["ppmm"]["y"]["anisotropy"]) < 2e-3
    mm_per_px = transform.mm_per_px
    assert mm_per_px[0] == pytest.approx(1 / 359.95, rel=2e-3)
    assert mm_per_px[1] == pytest.approx(1 / 359.95, rel=2e-3)
    # the calibrated transform then drives a pivot calibration
    job = make_job(1, rig.tool, rig.robot, rig.cameras, rig.setup, ProcedureConfig(),
                   stored_transform=transform)
    pivot = asyncio.run(job.run(lambda p: None))
    assert pivot.details["mapping"] == "calibrated"
    assert np.linalg.norm(np.asarray(pivot.tcp_mm) - rig.cell.true_tcp_mm) * 1000 < 1.5


def test_repeatability_table() -> None:
    rig = make_rig()
    result = asyncio.run(make_job(4, rig.tool, rig.robot, rig.cameras, rig.setup,
                                  ProcedureConfig()).run(lambda p: None))
    d = result.details
    assert len(d["pairs"]) == 10 and result.image_pairs == 10 and result.robot_moves == 2
    cov = np.asarray(d["covariance_px2"])
    assert cov.shape == (6, 6) and np.allclose(cov, cov.T)
    # sub-pixel edges repeat to a few hundredths of a pixel (thesis: 0.5-0.78 px)
    assert max(d["std_px"]) < 0.1
    # both stored rounded to 1e-9 (px^2, um^2): at these tiny variances the rounding of the
    # px^2 value dominates the tolerance
    assert np.asarray(d["covariance_um2"])[0, 0] == pytest.approx(
        cov[0, 0] * (1000 / 359.774) ** 2, rel=1e-4, abs=1e-9 * (1000 / 359.774) ** 2)


@pytest.mark.parametrize("true_tcp", OFF_NOMINAL)
def test_camera_to_robot_true_tcp_off_nominal(true_tcp: tuple[float, float, float]) -> None:
    # the grid is run with the nominal TCP: the true tip is 1.1 mm from the reference point
    rig = _off_nominal_rig(true_tcp)
    config = replace(ProcedureConfig(),
                     camera_to_robot=CameraToRobotSettings(step_mm=0.4, points_per_axis=2))
    result = asyncio.run(make_job(3, rig.tool, rig.robot, rig.cameras, rig.setup,
                                  config).run(lambda p: None))
    transform = result.camera_to_robot
    # the affine fit's residual RMS and largest residual (measured 0.06-0.07 / 0.1 um)
    assert result.poses_used == 8 and result.rms_mm is not None
    assert result.rms_mm * 1000 < 0.5 and result.max_mm is not None and result.max_mm < 0.001
    assert result.details["rms_mm"] == pytest.approx(result.rms_mm, abs=1e-6)
    # the cameras' true scales, 359.95 and 359.52 px/mm, measured by the PPMM step; the
    # transform's y column is in x-image px (the measured y_scale)
    assert transform.ppmm == pytest.approx((359.95, 359.52), rel=5e-4)
    assert transform.mm_per_px[0] == pytest.approx(1 / 359.95, rel=5e-4)
    assert transform.mm_per_px[1] == pytest.approx(1 / 359.95, rel=5e-4)
    # one overlay per grabbed image: the reference and the 8 grid points (no centre point)
    assert result.image_pairs == 9 and len(result.report_images) == 18
    assert rig.robot_is_stopped()


@pytest.mark.parametrize("true_tcp", OFF_NOMINAL)
def test_repeatability_true_tcp_off_nominal(true_tcp: tuple[float, float, float]) -> None:
    rig = _off_nominal_rig(true_tcp)
    config = replace(ProcedureConfig(), repeatability=RepeatabilitySettings(pairs=6))
    result = asyncio.run(make_job(4, rig.tool, rig.robot, rig.cameras, rig.setup,
                                  config).run(lambda p: None))
    d = result.details
    assert len(d["pairs"]) == 6 and result.image_pairs == 6 and result.robot_moves == 2
    um_per_px = 1000 / NOMINAL_PPMM
    # the centres repeat to hundredths of a pixel (measured 0.001-0.004 px, 0.003-0.011 um)
    assert max(d["std_px"]) < 0.02
    assert np.allclose(d["std_um"], np.asarray(d["std_px"]) * um_per_px, atol=1e-5)
    centre_std_um = max(d["std_um"][i] for i in (0, 1, 3, 4))
    assert result.rms_mm is not None and result.rms_mm * 1000 == pytest.approx(
        centre_std_um, abs=1e-5)
    # the radius of the 1 mm ball at each camera's true scale (measured within 0.01 px)
    mean = d["mean_px"]
    assert mean[2] == pytest.approx(0.5 * 359.95, abs=0.05)
    assert mean[5] == pytest.approx(0.5 * 359.52, abs=0.05)
    # the tip where the true TCP puts it: the image centre + the pivot's offset from the
    # reference point (z along image x, robot x / y along image y), within the cameras'
    # misalignment (0.45 deg: 3 px over the 1 mm offset) and the tip's edge profile
    offset = np.subtract(true_tcp, NOMINAL_TCP_MM)
    centre = (2448 - 1) / 2, (2048 - 1) / 2
    expected = [centre[0] + offset[2] * 359.95, centre[1] + offset[0] * 359.95,
                centre[0] + offset[2] * 359.52, centre[1] + offset[1] * 359.52]
    assert np.allclose([mean[0], mean[1], mean[3], mean[4]], expected, atol=6.0)
    assert len(result.report_images) == 12  # one overlay per image


def test_pivot_over_loopback_modbus() -> None:
    # the same job through the Modbus TCP robot driver and the served simulated controller
    from pivotd.drivers.robot.modbus import ModbusTcpRobot, ModbusTcpSettings

    rig = make_rig(tool={"asymmetry": 0.0})

    async def main():  # noqa: ANN202
        endpoint = await rig.cell.start_robot_tcp()
        await rig.robot.close()  # the rig's in-process driver lets go of the ownership lease
        robot = ModbusTcpRobot("robot", ModbusTcpSettings(host=endpoint.host, port=endpoint.port))
        await robot.connect()
        try:
            return await make_job(1, rig.tool, robot, rig.cameras, rig.setup,
                                  ProcedureConfig()).run(lambda p: None)
        finally:
            await robot.close()
            await rig.cell.stop()

    result = asyncio.run(main())
    error_um = (np.asarray(result.tcp_mm) - rig.cell.true_tcp_mm) * 1000.0
    assert np.linalg.norm(error_um) <= 1.5, error_um
    assert result.robot_moves == rig.cell.controller.moves_accepted


def test_pivot_reports_the_tools_health() -> None:
    """A bent (0.3 deg), eccentric (12 um) tool in the default cell (cameras slightly off
    their axes, PPMM off nominal): the calibration passes and its health figures find both
    faults within their bounds, in the tool's frame."""
    rig, result, error_um, _ = _run_pivot(tool={
        "asymmetry": 0.0, "stem_angle_deg": 0.3, "stem_angle_azimuth_deg": 30.0,
        "ball_offset_mm": 0.012, "ball_offset_azimuth_deg": 120.0})
    assert np.linalg.norm(error_um) <= 2.0, error_um
    h = result.health
    assert h is not None and h.views == 16 and h.axis_views == 16
    assert abs(h.stem_angle_deg - 0.3) <= h.stem_angle_u95_deg, h
    assert np.degrees(np.arctan2(h.stem_tilt_deg_xy[1], h.stem_tilt_deg_xy[0])) == \
        pytest.approx(30.0, abs=10.0)
    assert abs(h.ball_offset_um - 12.0) <= max(h.ball_offset_u95_um, 0.3), h
    assert abs(h.tip_radius_um - 500.0) <= h.tip_radius_u95_um, h
    assert h.out_of_roundness_um < 1.0


def _health_job(limits, **tool):  # noqa: ANN001, ANN003, ANN202
    from pivotd.calibration.tool_limits import ToolLimits

    rig = make_rig(tool={"asymmetry": 0.0, **tool})
    setup = replace(rig.tool, limits=ToolLimits(0.5, **limits))
    job = make_job(5, setup, rig.robot, rig.cameras, rig.setup, ProcedureConfig())
    return rig, job


def test_verify_health_passes_a_good_tool_and_fails_a_bent_one() -> None:
    """Job 5: four orientations, no calibration: a good tool passes with its figures; a
    stem bent 0.4 deg fails with 420 against max_stem_angle_deg 0.2, the figures in the
    failure's details."""
    from pivotd.errors import ToolOutOfSpecification

    rig, job = _health_job({"max_stem_angle_deg": 0.2, "tip_radius_tolerance_mm": 0.005})
    result = asyncio.run(job.run(lambda p: None))
    assert result.tcp_mm is None and result.poses_used == 4
    assert result.health is not None and result.health_verdict.in_spec
    assert abs(result.health.tip_radius_um - 500.0) <= result.health.tip_radius_u95_um
    assert result.health.stem_angle_deg < 0.05
    assert result.image_pairs == 4 and rig.robot_is_stopped()
    rig, job = _health_job({"max_stem_angle_deg": 0.2}, stem_angle_deg=0.4,
                           stem_angle_azimuth_deg=200.0)
    with pytest.raises(ToolOutOfSpecification) as exc:
        asyncio.run(job.run(lambda p: None))
    assert exc.value.code == 420 and "stem angle" in str(exc.value)
    health = exc.value.details["health"]
    assert abs(health["stem_angle_deg"] - 0.4) <= max(health["stem_angle_u95_deg"], 0.03)
    assert health["verdict"]["out"][0]["figure"] == "stem_angle_deg"
    assert rig.robot_is_stopped()
