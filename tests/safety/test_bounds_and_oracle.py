"""Bounded configuration (fails at load, with its key), reloads only at rest, the oracle."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pivotd.config import config_from_mapping, default_config_path
from pivotd.configtools import load_yaml
from pivotd.daemon.packml import State
from pivotd.daemon.service import reload_refusal
from pivotd.drivers.sim.oracle import DEFAULT_OBSTACLES, ObstaclesSection, SafetyOracle
from pivotd.errors import ConfigError
from pivotd.joints import Joints
from pivotd.kinematics import IDEAL_GEOMETRY, RobotLimits, reorient_about_point
from pivotd.procedure.bounds import report_controller_limits
from pivotd.protocols import ControllerLimits

BASE = load_yaml(default_config_path())


def _config(changes: dict) -> object:
    data = json.loads(json.dumps(BASE))
    for path, value in changes.items():
        node = data
        keys = path.split(".")
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = value
    return config_from_mapping(data, Path(default_config_path()))


def test_the_shipped_config_is_inside_every_bound() -> None:
    config = _config({})
    assert len(config.calibration.safety.keep_out) == 4  # the sim cell's obstacles


@pytest.mark.parametrize("changes, message", [
    ({"robot.limits": {"lower": {"x": -5000, "y": -200, "z": -200, "azimuth": -360, "tilt": -1},
                       "upper": {"x": 200, "y": 200, "z": 200, "azimuth": 360, "tilt": 61}}},
     "robot.limits.lower.x: -5000 mm is outside the hard envelope -1000 .. 1000 mm"),
    ({"robot.limits": {"lower": {"x": -200, "y": -200, "z": -200, "azimuth": -360, "tilt": -1},
                       "upper": {"x": 200, "y": 200, "z": 200, "azimuth": 360, "tilt": 180}}},
     "robot.limits.upper.tilt: 180 deg is outside the hard envelope -5 .. 90 deg"),
    ({"cell.reference_point_mm": [43.0, 0.0, 0.0]},
     "cell.reference_point_mm: [43.0, 0.0, 0.0] is not inside calibration.safety.keep_in"),
    ({"tools.1.nominal_tcp_mm": [0.0, 0.0, -2.0]},
     "tools.1.nominal_tcp_mm: [0.0, 0.0, -2.0] is 2.0 mm from the flange; a rod tool is 5 .. "
     "500 mm"),
    ({"tools.1.nominal_tcp_mm": [0.0, 0.0, -350.0]},
     "tools.1.nominal_tcp_mm: with this TCP at cell.reference_point_mm (azimuth 0, tilt 0 deg) "
     "the robot is outside its joint limits: z 350.0000 mm is above the upper limit"),
    ({"calibration.camera_to_robot": {"points_per_axis": 7, "step_mm": 2.0}},
     "camera_to_robot: the grid (7 points x 2.0 mm) reaches 10.392 mm from the reference "
     "point, beyond safety.max_deviation_mm 3.0"),
    ({"calibration.safety.keep_out": [{"name": "fixture", "min_mm": [-1, -1, -1],
                                       "max_mm": [1, 1, 1]}]},
     "calibration.safety.keep_out[0]: box 'fixture' holds the reference point"),
    ({"calibration.safety.keep_in": {"shape": "box", "min_mm": [10, 0, 0],
                                     "max_mm": [0, 10, 10]}},
     "calibration.safety.keep_in.min_mm: x 10.0 must be below max_mm x 0.0"),
    ({"calibration.safety.near_speed_mm_s": 80.0},
     "calibration.safety.near_speed_mm_s: 80.0 is above max_speed_mm_s 50.0"),
    ({"calibration.safety.max_speed_mm_s": 400.0},
     "calibration.safety.max_speed_mm_s: 400.0 mm/s is above the maximum 250.0 mm/s"),
])
def test_a_config_outside_the_bounds_fails_at_load_naming_the_key(changes: dict,
                                                                  message: str) -> None:
    with pytest.raises(ConfigError) as info:
        _config(changes)
    assert message in str(info.value)


def test_a_config_wider_than_the_controller_is_reported() -> None:
    configured = RobotLimits(Joints(-200, -200, -200, -360, -1), Joints(200, 200, 200, 360, 61))
    reported = ControllerLimits(Joints(-150, -200, -200, -360, -1),
                                Joints(200, 200, 180, 360, 61), 50.0, 30.0, 0.5)
    assert report_controller_limits(configured, reported) == [
        "robot.limits.lower.x: -200 mm is wider than the controller's -150 mm",
        "robot.limits.upper.z: 200 mm is wider than the controller's 180 mm"]
    assert report_controller_limits(configured, None) == []


def test_a_reload_changing_motion_sections_is_taken_only_in_stopped_or_idle() -> None:
    old = _config({})
    new_safety = _config({"calibration.safety.clearance_mm": 6.0})
    new_tool = _config({"tools.1.nominal_tcp_mm": [0.0, 0.0, -121.0]})
    new_vision_only = _config({"calibration.poses": 9})
    for new in (new_safety, new_tool):
        assert reload_refusal(old, new, State.STOPPED) == ""
        assert reload_refusal(old, new, State.IDLE) == ""
        for state in (State.COMPLETE, State.ABORTED):
            assert "taken only in Stopped or Idle" in reload_refusal(old, new, state)
        assert "a job is active (EXECUTE)" == reload_refusal(old, new, State.EXECUTE)
        assert "a job is active (HELD)" == reload_refusal(old, new, State.HELD)
    assert reload_refusal(old, new_vision_only, State.COMPLETE) == ""


# --- the oracle -----------------------------------------------------------------------------
TRUE_TCP = (0.0, 0.0, -120.0)


def _oracle() -> SafetyOracle:
    return SafetyOracle(ObstaclesSection(), RobotLimits(), IDEAL_GEOMETRY, TRUE_TCP)


def _about(az: float, tilt: float) -> np.ndarray:
    return reorient_about_point(TRUE_TCP, (0.0, 0.0, 0.0), az, tilt).as_array()


def test_the_oracle_passes_the_calibration_poses_and_flags_real_collisions() -> None:
    oracle = _oracle()
    assert oracle.judge(1, _about(0, 0), _about(30, 45)).safe
    # tilted 61 deg over backlight x (+y): the tool's body passes through the backlight
    hit = oracle.judge(2, _about(90, 0), _about(90, 61))
    assert not hit.safe and any("backlight x" in p for p in hit.problems)
    # a half turn at 45 deg along the straight joint line swings the tip ~85 mm out
    swing = oracle.judge(3, _about(0, 45), _about(180, 45))
    assert any("keep-in" in p for p in swing.problems)
    # joint limits and non-finite joints
    assert not oracle.judge(4, _about(0, 0), _about(0, 0) + [0, 0, 300, 0, 0]).safe
    assert oracle.judge(5, _about(0, 0), np.full(5, np.nan)).problems == (
        "non-finite joints executed",)


def test_the_oracle_flags_a_slide_along_the_outside_of_the_keep_in() -> None:
    oracle = _oracle()  # the cell's keep-in: x, y -50 .. 50 mm, z -30 .. 160 mm

    def tip(x: float, y: float, z: float) -> np.ndarray:
        return np.array([x, y, z + 120.0, 0.0, 0.0])  # tilt 0, true TCP (0, 0, -120)

    # 15.9 mm outside, 265 mm along the outside: never farther out than the start
    slide = oracle.judge(1, tip(-65.9, -136.0, 60.0), tip(-65.9, 129.0, 60.0))
    assert any("going farther out" in p for p in slide.problems)
    constant = oracle.judge(2, tip(-65.9, -40.0, 60.0), tip(-65.9, 40.0, 60.0))
    assert constant.problems == (
        "tip outside the cell's keep-in moved without coming back: started 15.900 mm out, "
        "ended 15.900 mm out at [-65.9, 40.0, 60.0]",)
    assert oracle.judge(3, tip(-65.9, -40.0, 60.0), tip(0.0, 0.0, 60.0)).safe
    assert oracle.judge(4, tip(-65.9, -40.0, 60.0), tip(-55.0, -30.0, 70.0)).safe
    leave = oracle.judge(5, tip(0.0, 0.0, 60.0), tip(-60.0, 0.0, 60.0))
    assert any(p.startswith("tip outside the cell's keep-in at") for p in leave.problems)


def test_the_oracle_samples_finely_enough_to_catch_a_thin_obstacle() -> None:
    thin = ObstaclesSection(boxes=(*DEFAULT_OBSTACLES,))
    from pivotd.drivers.sim.oracle import ObstacleBox

    wall = ObstacleBox("wire", (-0.2, 20.0, -50.0), (0.2, 20.4, 200.0))  # 0.4 mm thin
    oracle = SafetyOracle(ObstaclesSection(boxes=(*thin.boxes, wall)), RobotLimits(),
                          IDEAL_GEOMETRY, TRUE_TCP)
    # a straight 10 mm pass of the tool across x = 0 at y ~ 20.2 (the tool's x crosses 0)
    start = np.array([-5.0, 20.2, 120.0, 0.0, 0.0])
    end = np.array([5.0, 20.2, 120.0, 0.0, 0.0])
    verdict = oracle.judge(1, start, end)
    assert any("wire" in p for p in verdict.problems)


def test_the_oracle_log_of_the_sim_cell(tmp_path: Path) -> None:
    import asyncio

    from pivotd.commands.sim_cell import _OracleLog
    from pivotd.drivers.sim.robot_driver import SimRobot
    from pivotd.drivers.sim.scene import DEFAULT_SCENE_PATH
    from pivotd.drivers.sim.world import SimCell

    cell = SimCell.from_file(DEFAULT_SCENE_PATH)
    robot = SimRobot("robot", cell.controller)

    async def moves() -> None:
        await robot.connect()
        await robot.move_to(Joints(0, 0, 121, 0, 0), timeout_s=10.0)
        await robot.move_to(Joints(0, 0, 120, 0, 0), timeout_s=10.0)

    asyncio.run(moves())
    log = _OracleLog(cell, tmp_path / "oracle.jsonl")
    log.flush(final=True)
    lines = [json.loads(line) for line in (tmp_path / "oracle.jsonl").read_text().splitlines()]
    assert [(r["move"], r["end_reason"], r["safe"]) for r in lines] == [
        (1, "arrived", True), (2, "arrived", True)]
    assert lines[0]["target"] == [0.0, 0.0, 121.0, 0.0, 0.0] and lines[0]["samples"] >= 17
    assert log.moves == 2 and log.unsafe == 0
