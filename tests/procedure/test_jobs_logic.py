"""Job logic with the fake cell (perfect vision of known behaviour): fast and exact."""

from __future__ import annotations

import asyncio
import json
from dataclasses import replace

import numpy as np
import pytest

from pivotd.calibration.camera_transform import NominalCameraMapping
from pivotd.errors import CalibrationError, QualityGateFailed, VerifyFailed
from pivotd.procedure.config import ProcedureConfig, QualityGate, RepeatabilitySettings
from pivotd.procedure.jobs import (
    JOB_CLASSES,
    CellSetup,
    ToolSetup,
    baseline_config,
    grid_offsets,
    make_job,
)
from tests.procedure.fakes import FakeCell, TruthMeasurer

NOMINAL = (0.0, 0.0, -120.0)
TRUE = (0.35, -0.35, -121.0)  # 0.49 mm across, 1 mm along
SETUP = CellSetup((0.0, 0.0, 0.0), NominalCameraMapping(359.774))


def _pivot(config: ProcedureConfig, **cell_kwargs):  # noqa: ANN003, ANN202
    cell = FakeCell(TRUE, **cell_kwargs)
    job = make_job(1, ToolSetup(1, NOMINAL), cell.robot, cell.cameras, SETUP, config,
                   measurer=TruthMeasurer(cell))
    progress = []
    result = asyncio.run(job.run(progress.append))
    return cell, result, progress


def test_exact_vision_gives_the_exact_tcp_with_few_pairs() -> None:
    # cameras 1 deg off the nominal axes and 0.5 % off in scale: the residual correction
    # leaves well under a micrometre
    cell, result, progress = _pivot(ProcedureConfig(), misalignment_deg=1.0, ppmm=361.5)
    error_um = (np.asarray(result.tcp_mm) - TRUE) * 1000
    assert np.linalg.norm(error_um) < 0.3
    # lift to the pre-pose straight above (no reorientation needed: it is not sent), slow
    # descent, 7 reorientations (the plan alternates the tilt: none of their straight
    # joint-space lines leaves the keep-in, so none is split), 2 servo moves
    assert result.image_pairs == 10 and result.robot_moves == 11
    assert result.details["moves"] == {"retreat": 1, "approach": 1, "reorient": 7, "servo": 2}
    assert [p["servo_moves"] for p in result.details["poses"]] == [0, 1, 1, 0, 0, 0, 0, 0]
    # a report overlay per grabbed image: 10 pairs, 20 overlays, the servo iterations apart
    assert len(result.report_images) == 20
    assert {"pose01_reference_x", "pose02_it0_x", "pose02_it1_y", "pose03_it1_x",
            "pose08_it0_y"} <= set(result.report_images)
    pose2 = result.details["poses"][1]
    # the first pair at pose 2 (before its servo move) is in the history too
    assert [it["iteration"] for it in pose2["servo_iterations"]] == [0]
    assert np.abs(pose2["servo_iterations"][0]["residual_mm"]).max() > 0.030
    assert np.abs(pose2["residual_mm"]).max() <= 0.010
    percents = [p.percent for p in progress]
    assert percents == sorted(percents) and percents[-1] == 100
    json.dumps(result.details)


def test_thesis_baseline_servos_to_tolerance_and_is_less_accurate() -> None:
    _, result, _ = _pivot(baseline_config(ProcedureConfig()), misalignment_deg=1.0, ppmm=361.5)
    residuals = np.array([p["residual_mm"] for p in result.details["poses"]])
    assert np.all(np.abs(residuals) <= 0.010)
    assert result.image_pairs > 12
    assert result.details["residual_correction"] is False


def test_without_the_early_estimate_every_pose_servos() -> None:
    config = replace(ProcedureConfig(), reestimate_after_poses=0, update_before_reestimate=False)
    # a camera's noise (0.05 px): exact-zero residuals at every pose are refused as frames
    # that do not follow the robot (error 406, pivotd/calibration/plausibility.py)
    _, result, _ = _pivot(config, noise_px=0.05)
    moves = [p["servo_moves"] for p in result.details["poses"]]
    assert sum(moves) >= 5


def test_quality_gate_refuses_with_its_code() -> None:
    config = replace(ProcedureConfig(), quality=QualityGate(max_rms_mm=1e-7))
    with pytest.raises(QualityGateFailed) as info:
        _pivot(config, noise_px=0.2)
    assert info.value.code == 403


def test_make_job_takes_the_real_types_only() -> None:
    with pytest.raises(ValueError):
        make_job(9, ToolSetup(1, NOMINAL), None, (None, None), SETUP, ProcedureConfig(),
                 measurer=object())  # type: ignore[arg-type]
    cell = FakeCell(TRUE)
    # the alias shims are gone: a mapping is not a tool or a cell
    with pytest.raises(TypeError, match="ToolSetup"):
        make_job(1, {"id": 3, "nominal_tcp_mm": [0, 0, -100]}, cell.robot,  # type: ignore
                 cell.cameras, SETUP, ProcedureConfig(), measurer=TruthMeasurer(cell))
    with pytest.raises(TypeError, match="CellSetup"):
        make_job(1, ToolSetup(1, NOMINAL), cell.robot, cell.cameras,
                 {"reference_point_mm": [1, 2, 3], "ppmm": 300.0},  # type: ignore[arg-type]
                 ProcedureConfig(), measurer=TruthMeasurer(cell))
    with pytest.raises(CalibrationError):
        make_job(1, ToolSetup(1, NOMINAL), cell.robot, cell.cameras[:1], SETUP,
                 ProcedureConfig(), measurer=TruthMeasurer(cell))


def test_each_job_class_carries_its_plc_number_name_and_series() -> None:
    from pivotd.plc import client as plc_client
    from pivotd.procedure.jobs import JOB_NAMES

    assert {n: c.name for n, c in JOB_CLASSES.items()} == JOB_NAMES == {
        1: "pivot-calibration", 2: "verify", 3: "camera-to-robot-calibration",
        4: "repeatability", 5: "verify-health"}
    assert [JOB_CLASSES[n].report_series for n in (1, 2, 3, 4, 5)] == [
        "pose_residuals", "pose_residuals", "fit_residuals", "centre_deviations",
        "fit_residuals"]
    assert (plc_client.JOB_PIVOT, plc_client.JOB_VERIFY, plc_client.JOB_CAMERA_TO_ROBOT,
            plc_client.JOB_REPEATABILITY, plc_client.JOB_VERIFY_HEALTH) == (1, 2, 3, 4, 5)
    assert [n for n, c in JOB_CLASSES.items() if c.sets_tool_tcp] == [1]


def test_grid_offsets() -> None:
    g = grid_offsets(0.5, 3)
    assert g.shape == (27, 3) and not np.any(g[0])
    assert np.allclose(np.unique(g), [-0.5, 0.0, 0.5])


def test_a_job_can_run_again_from_a_clean_state() -> None:
    # PackML Unhold runs the held job again from its start
    cell = FakeCell(TRUE, noise_px=0.05)  # a camera's noise (see above)
    job = make_job(1, ToolSetup(1, NOMINAL), cell.robot, cell.cameras, SETUP, ProcedureConfig(),
                   measurer=TruthMeasurer(cell))
    first = asyncio.run(job.run(lambda p: None))
    second = asyncio.run(job.run(lambda p: None))
    assert second.image_pairs <= first.image_pairs == 10
    assert first.robot_moves == 11
    # the second run starts at the last (tilted) pose: its approach lifts, reorients at the
    # pre-pose height and descends; every move counted
    assert second.robot_moves == sum(second.details["moves"].values())
    assert second.details["moves"]["retreat"] == 1
    assert np.allclose(first.tcp_mm, second.tcp_mm, atol=1e-3)  # the same within the noise


def test_the_minimum_norm_update_leaves_unseen_directions_alone() -> None:
    from pivotd.joints import Joints
    from pivotd.kinematics import forward, pivot_position
    from pivotd.procedure.jobs.pivot import _pairwise_update, _PoseRecord

    true = np.array(TRUE)
    nominal = np.array(NOMINAL)
    ref = Joints(0, 0, 120.0, 0, 0)
    p0 = pivot_position(ref, nominal)

    def record(index: int, az: float, tilt: float) -> _PoseRecord:
        from pivotd.kinematics import reorient_about_point

        j = reorient_about_point(nominal, p0, az, tilt)
        # what the cameras would see: the true pivot's displacement since the reference
        residual = pivot_position(j, true) - pivot_position(ref, true)
        return _PoseRecord(index, az, tilt, j, forward(j), residual, 0, 1, None)

    records = [_PoseRecord(1, 0, 0, ref, forward(ref), np.zeros(3), 0, 1, None),
               record(2, 180.0, 0.0)]
    # a half turn about z sees the across components exactly, not the along one
    updated = _pairwise_update(records, nominal, use_residuals=True)
    assert np.allclose(updated[:2], true[:2], atol=1e-9)
    assert updated[2] == pytest.approx(nominal[2])
    # a 1 deg turn is ignored (its singular values are 0.017)
    tiny = _pairwise_update(records[:1] + [record(2, 1.0, 0.0)], nominal, use_residuals=True)
    assert np.allclose(tiny, nominal)
    # with a tilted pose as well, everything is seen
    full = _pairwise_update(records + [record(3, 90.0, 40.0)], nominal, use_residuals=True)
    assert np.allclose(full, true, atol=1e-9)


def _verify(stored: tuple[float, float, float], **cell_kwargs):  # noqa: ANN003, ANN202
    cell = FakeCell(TRUE, **cell_kwargs)
    job = make_job(2, ToolSetup(1, NOMINAL, stored), cell.robot, cell.cameras, SETUP,
                   ProcedureConfig(), measurer=TruthMeasurer(cell))
    return asyncio.run(job.run(lambda p: None))


def _expected_offsets_mm(stored: tuple[float, float, float]) -> np.ndarray:
    """|(R_i - R_ref)(c_true - c_stored)| at the verify orientations (the kinematics)."""
    from pivotd.kinematics import forward, reorient_about_point

    ref = forward(reorient_about_point(np.array(stored), np.zeros(3), 0.0, 0.0))[:3, :3]
    out = []
    for az, tilt in ProcedureConfig().verify.orientations_deg:
        rot = forward(reorient_about_point(np.array(stored), np.zeros(3), az, tilt))[:3, :3]
        out.append(np.linalg.norm((rot - ref) @ (np.array(TRUE) - np.array(stored))))
    return np.array(out)


def test_verify_failure_carries_its_figures() -> None:
    # the nominal TCP is 1.1 mm off the true one: 404, with the figures on the error
    with pytest.raises(VerifyFailed) as info:
        _verify(NOMINAL)
    exc = info.value
    assert exc.code == 404
    expected = _expected_offsets_mm(NOMINAL)  # about 0.55-0.6 mm at 30 deg tilt
    d = exc.details
    assert d["passed"] is False and d["max_offset_limit_mm"] == 0.020
    assert np.allclose(d["offsets_mm"], expected, atol=1e-6)
    assert exc.max_offset_mm == pytest.approx(expected.max(), abs=1e-6)
    assert exc.rms_offset_mm == pytest.approx(np.sqrt(np.mean(expected ** 2)), abs=1e-6)
    assert exc.stored_tcp_mm == list(NOMINAL)
    # exact vision: the measured TCP is the true one to well under a micrometre
    assert np.linalg.norm(np.asarray(exc.measured_tcp_mm) - TRUE) * 1000 < 0.1
    assert np.allclose(d["tcp_error_mm"], np.subtract(TRUE, NOMINAL), atol=1e-6)
    assert len(d["poses"]) == 4 and d["poses"][1]["vision"]["x"]["method"] == "raw"
    json.dumps(d, allow_nan=False)  # ready for the history record
    assert f"{expected.max() * 1000:.1f} um" in str(exc)
    # a stored TCP 10 um off passes, with the same figures in the result's details
    stored = (TRUE[0] + 0.006, TRUE[1] - 0.008, TRUE[2])
    result = _verify(stored)
    expected = _expected_offsets_mm(stored)
    assert result.details["passed"] is True
    assert result.max_mm == pytest.approx(expected.max(), abs=1e-9)
    assert result.details["max_offset_mm"] == pytest.approx(expected.max(), abs=1e-6)
    assert np.linalg.norm(np.asarray(result.tcp_mm) - TRUE) * 1000 < 0.01


def test_report_overlays_are_bounded_per_job() -> None:
    from pivotd.procedure.jobs import MAX_REPORT_PAIRS

    cell = FakeCell(TRUE)
    pairs = MAX_REPORT_PAIRS + 6
    config = replace(ProcedureConfig(), repeatability=RepeatabilitySettings(pairs=pairs))
    job = make_job(4, ToolSetup(1, NOMINAL), cell.robot, cell.cameras, SETUP, config,
                   measurer=TruthMeasurer(cell))
    result = asyncio.run(job.run(lambda p: None))
    assert result.image_pairs == pairs
    assert len(result.report_images) == 2 * MAX_REPORT_PAIRS == 128
    assert "repeatability01_x" in result.report_images
    assert f"repeatability{MAX_REPORT_PAIRS}_y" in result.report_images
    assert result.details["report_pairs_omitted"] == 6
