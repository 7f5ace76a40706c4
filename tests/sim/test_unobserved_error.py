"""The robot's error its encoders do not see (drivers/sim/unobserved.py)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from pivotd.drivers.sim.scene import load_scene, scene_from_mapping
from pivotd.drivers.sim.unobserved import (
    DRIFT_STEP_MM,
    UnobservedErrorModel,
    UnobservedRobotError,
)
from pivotd.drivers.sim.world import SimCell
from pivotd.errors import ConfigError
from pivotd.joints import Joints
from pivotd.kinematics import RobotGeometry
from pivotd.resources import scenes_dir


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def model(clock: Clock | None = None, **settings: float) -> UnobservedErrorModel:
    return UnobservedErrorModel(UnobservedRobotError(**settings), RobotGeometry(),
                                clock or Clock(), 5)


def test_zero_settings_change_nothing() -> None:
    m = model()
    m.on_move(1, np.zeros(5), np.ones(5))
    assert np.all(m.offset() == 0.0)
    j = Joints(1.0, 2.0, 3.0, 4.0, 5.0)
    assert m.apply(j) == j


def test_per_move_error_has_the_configured_sigma_and_is_redrawn_per_move() -> None:
    m = model(unobserved_repeatability_mm=0.005, unobserved_repeatability_deg=0.01)
    draws = []
    goal = np.zeros(5)
    for k in range(4000):
        goal = goal + np.array([1.0, -1.0, 0.5, 2.0, 1.0]) * (1 if k % 2 else -1)
        m.on_move(k + 1, goal, goal)
        draws.append(m.offset())
    d = np.array(draws)
    assert d[:, :3].std(axis=0) == pytest.approx([0.005] * 3, rel=0.06)
    assert d[:, 3:].std(axis=0) == pytest.approx([0.01] * 2, rel=0.06)
    # consecutive moves are independent draws
    assert abs(np.corrcoef(d[:-1, 0], d[1:, 0])[0, 1]) < 0.05


def test_an_axis_that_does_not_move_keeps_its_error() -> None:
    m = model(unobserved_repeatability_mm=0.005, unobserved_repeatability_deg=0.01)
    m.on_move(1, np.zeros(5), np.array([1.0, 1.0, 1.0, 30.0, 20.0]))
    before = m.offset()
    # a servo move: linear axes move, the rotary goal is re-commanded 0.004 deg off (the
    # encoders' reading): the rotary error stays, the linear error is redrawn
    m.on_move(2, np.zeros(5), np.array([1.01, 0.99, 1.0 + 1e-3, 30.004, 19.996]))
    after = m.offset()
    assert np.all(after[3:] == before[3:])
    assert np.all(after[:3] != before[:3])


def test_backlash_depends_on_the_approach_direction() -> None:
    m = model(backlash_mm=0.004, backlash_deg=0.02)
    m.on_move(1, np.zeros(5), np.array([1.0, 1.0, 1.0, 10.0, 10.0]))  # every axis +
    plus = m.offset()
    assert plus == pytest.approx([-0.002] * 3 + [-0.01] * 2)
    m.on_move(2, np.zeros(5), np.array([0.0, 1.0, 0.0, 5.0, 10.0]))  # x, z, az -; y, tilt stay
    minus = m.offset()
    assert minus == pytest.approx([0.002, -0.002, 0.002, 0.01, -0.01])
    # the same goal approached from the other side differs by the full backlash
    assert (minus - plus)[0] == pytest.approx(0.004)


def test_thermal_drift_grows_with_time_along_its_direction() -> None:
    clock = Clock()
    m = model(clock, thermal_drift_um_per_min=2.0, thermal_drift_direction=(0.0, 0.0, 2.0))
    assert np.all(m.offset() == 0.0)
    clock.t = 300.0  # 5 minutes: 10 um
    assert m.offset()[:3] == pytest.approx([0.0, 0.0, 0.010], abs=DRIFT_STEP_MM)
    assert m.drift_mm()[2] == pytest.approx(0.010, abs=DRIFT_STEP_MM)
    clock.t = 300.5  # in steps: a robot at rest shows the same image between steps
    assert m.drift_mm()[2] == pytest.approx(0.010, abs=DRIFT_STEP_MM)


def test_scene_keys_are_checked_with_their_path() -> None:
    with pytest.raises(ConfigError, match="robot.unobserved_repeatability_mm: 2.0 mm is above"):
        scene_from_mapping({"robot": {"unobserved_repeatability_mm": 2.0}})
    with pytest.raises(ConfigError, match="thermal_drift_direction"):
        scene_from_mapping({"robot": {"thermal_drift_um_per_min": 1.0,
                                      "thermal_drift_direction": [0, 0, 0]}})


def test_shipped_realistic_and_thesis_like_scenes() -> None:
    realistic = load_scene(scenes_dir() / "realistic.yaml").robot
    assert (realistic.unobserved_repeatability_mm, realistic.unobserved_repeatability_deg,
            realistic.backlash_mm, realistic.thermal_drift_um_per_min) == (0.005, 0.005,
                                                                           0.003, 2.0)
    thesis = load_scene(scenes_dir() / "thesis-like.yaml").robot
    assert thesis.unobserved_repeatability_deg > realistic.unobserved_repeatability_deg


def test_the_cameras_see_the_unobserved_error_the_encoders_do_not() -> None:
    scene = scene_from_mapping({
        "seed": 3, "time_scale": 1000.0,
        "robot": {"unobserved_repeatability_mm": 0.05, "time_per_move_s": 0.01,
                  "settle_s": 0.0}})
    cell = SimCell.from_scene(scene)
    c = cell.controller
    c.write(lease_token=7, lease_s=60.0)  # the ownership lease first
    c.write(target=Joints(1.0, 0.0, 120.0, 0.0, 0.0), speed=1.0, command=1, seq=1, lease_token=7)
    deadline = time.monotonic() + 5.0
    while not c.snapshot().in_position and time.monotonic() < deadline:
        time.sleep(0.001)
    assert c.snapshot().done_seq == 1
    seen = cell.flange_joints.as_array()
    reported = c.reported_joints.as_array()
    true = c.true_joints.as_array()
    # the encoders report the controller's truth; the flange is elsewhere by the error
    assert np.abs(reported - true).max() <= 1e-4
    assert np.abs(seen[:3] - true[:3]).max() > 1e-3
    pose = cell.true_pose()
    assert pose[:3, 3] == pytest.approx(seen[:3], abs=1e-9)
