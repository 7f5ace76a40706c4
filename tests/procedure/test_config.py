"""ProcedureConfig: defaults, bounds and cross-field checks, through configtools."""

from __future__ import annotations

import pytest

from pivotd.configtools import from_mapping
from pivotd.errors import ConfigError
from pivotd.procedure.config import ProcedureConfig


def test_defaults_match_the_issue() -> None:
    c = from_mapping(ProcedureConfig, None, "calibration")
    assert c.poses == 8
    assert c.servo_tolerance_mm == pytest.approx(0.010)
    assert c.difference_mode == "bottom"
    assert c.reestimate_after_poses == 4
    assert c.safety.max_tilt_deg == pytest.approx(50.0)


def test_nested_values_are_read() -> None:
    c = from_mapping(ProcedureConfig, {
        "poses": 10, "safety": {"max_step_mm": 0.8},
        "verify": {"orientations_deg": [[0, 20], [90, 25]]},
    }, "calibration")
    assert c.poses == 10
    assert c.safety.max_step_mm == pytest.approx(0.8)
    assert c.verify.orientations_deg == ((0.0, 20.0), (90.0, 25.0))


@pytest.mark.parametrize("data, message", [
    ({"safety": {"max_tilt_deg": 70}}, "calibration.safety.max_tilt_deg: 70.0 deg is above"),
    ({"poses": 3}, "calibration.poses: 3 is below the minimum 4"),
    ({"difference_mode": "middle"}, "calibration.difference_mode"),
    ({"planner": {"tilt_range_deg": [40, 20]}}, "calibration.planner.tilt_range_deg"),
    ({"safety": {"max_tilt_deg": 40}}, "above safety.max_tilt_deg 40.0"),
    ({"correct_within_mm": 0.005}, "correct_within_mm: 0.005 is below servo_tolerance_mm"),
    ({"verify": {"orientations_deg": [[0, 55]]}}, "verify.orientations_deg[0]"),
    ({"unknown": 1}, "calibration.unknown: unknown key"),
    ({"uncertainty": {"budget": {"robot_linear_scale_ppm": [100, 100]}}},
     "calibration.uncertainty.budget.robot_linear_scale_ppm"),
    ({"uncertainty": {"budget": {"camera_scale_ppm": -3}}},
     "calibration.uncertainty.budget.camera_scale_ppm: -3.0 is below the minimum 0.0"),
    ({"uncertainty": {"budget": {"robot_linear_scale_ppm": 5}}},
     "calibration.uncertainty.budget.robot_linear_scale_ppm"),
])
def test_bad_values_name_the_key(data: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        from_mapping(ProcedureConfig, data, "calibration")


def test_thesis_baseline_is_plain_servo() -> None:
    b = ProcedureConfig().thesis_baseline()
    assert b.correct_within_mm == b.servo_tolerance_mm
    assert not b.residual_correction
    assert b.reestimate_after_poses == 0
    assert b.safety == ProcedureConfig().safety


def test_the_budget_keys_default_to_not_given_and_are_read() -> None:
    """Every Type B input is null (not given: the bound names it) until a cell states it."""
    budget = from_mapping(ProcedureConfig, None, "calibration").uncertainty.budget
    assert budget.robot_linear_scale_ppm is None and budget.robot_backlash_mm is None
    assert budget.robot_azimuth_zero_deg is None and budget.robot_tilt_zero_deg is None
    assert budget.camera_scale_ppm is None
    c = from_mapping(ProcedureConfig, {"uncertainty": {"budget": {
        "robot_linear_scale_ppm": [100, 100, 200], "robot_tilt_zero_deg": 0.01,
        "robot_backlash_mm": [0.003, 0.003, 0.002]}}}, "calibration")
    assert c.uncertainty.budget.robot_linear_scale_ppm == (100.0, 100.0, 200.0)
    assert c.uncertainty.budget.robot_tilt_zero_deg == pytest.approx(0.01)
    assert c.uncertainty.budget.robot_backlash_mm == (0.003, 0.003, 0.002)
