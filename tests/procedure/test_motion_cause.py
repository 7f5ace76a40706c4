"""Which side is wrong when the images disagree with the commanded motion
(pivotd/procedure/motion_cause.py): the judgment on each check's evidence, and a robot far off
its model ending in 210 "the robot does not follow its command", not in a camera's 305."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pivotd.configtools import load_yaml
from pivotd.errors import RobotDoesNotFollowCommand, RobotError
from pivotd.procedure.config import ProcedureConfig
from pivotd.procedure.jobs import make_job
from pivotd.procedure.motion_cause import judge_servo, judge_stem, judge_unchanged
from pivotd.resources import scenes_dir
from tests.procedure.simcell import make_rig

C = np.array([0.004, -0.039, -0.130])  # a commanded servo correction (mm)


def test_servo_both_cameras_agree_and_follow_the_orientation_is_the_robot() -> None:
    measured = np.array([0.0355, -0.021, -0.232])  # 100 um off, in all three axes
    cause = judge_servo(C, measured, (-0.2325, -0.2314), (True, True), (True, True))
    assert cause.side == "robot"
    assert "(35.5, -21.0, -232.0) um" in cause.reason


def test_servo_cameras_disagreeing_on_z_name_the_camera_that_is_off() -> None:
    # the y-camera measures a z jump the x-camera does not see
    measured = np.array([0.004, -0.039, -0.180])
    cause = judge_servo(C, measured, (-0.131, -0.229), (True, True), (True, True),
                        methods_changed=(False, True))
    assert cause.side == "camera y" and "switched method" in cause.reason
    cause = judge_servo(C, measured, (-0.229, -0.131), (True, True), (True, True))
    assert cause.side == "camera x" and "switched" not in cause.reason
    # agreement within the vision's noise (5 um) is agreement
    cause = judge_servo(C, measured, (-0.180, -0.176), (True, True), (True, True))
    assert cause.side == "robot"


def test_servo_a_frame_that_did_not_change_is_that_camera() -> None:
    measured = np.array([0.0, -0.039, -0.065])
    cause = judge_servo(C, measured, (0.0, -0.130), (True, True), (False, True))
    assert cause.side == "camera x" and "did not change" in cause.reason
    # a move too small for the camera to see is no evidence: the z disagreement decides
    tiny = np.array([0.001, -0.004, 0.0])
    cause = judge_servo(tiny, np.array([0.02, -0.004, 0.0]), (0.0, 0.0), (True, True),
                        (False, True))
    assert cause.side == "robot"


def test_servo_without_the_orientation_evidence_is_undecided() -> None:
    measured = np.array([0.0355, -0.021, -0.232])
    assert judge_servo(C, measured, (-0.232, -0.232), (True, None), (True, True)).side == \
        "undecided"
    assert judge_servo(C, measured, None, (True, True), (True, True)).side == "undecided"


def test_stem_and_unchanged_judgments() -> None:
    assert judge_stem((14.0, -12.0), (10.0, 10.0)).side == "robot"
    assert judge_stem((14.0, -12.0), (10.0, 10.0), (30.0, 25.0)).side == "robot"
    # both show the previous pose: old frames from both, or a robot that did not move
    assert judge_stem((14.0, -12.0), (10.0, 10.0), (0.5, -1.0)).side == "undecided"
    assert judge_stem((14.0, 0.5), (10.0, 10.0)).side == "camera x"
    assert judge_stem((0.3, 25.0), (10.0, 20.0)).side == "camera y"
    assert judge_stem((14.0, None), (10.0, 10.0)).side == "undecided"
    assert judge_unchanged((False, True)).side == "camera y"
    assert judge_unchanged((True, True)).side == "undecided"


@pytest.mark.slow
def test_a_robot_ten_times_off_its_model_is_named_not_the_cameras() -> None:
    """The realistic robot with 10x its unobserved error and backlash: the servo moves land
    ~100 um off their command; both cameras see the same tool move. The job ends in 210
    naming the robot (a 2xx: the PLC reads a robot fault), never 305."""
    robot = load_yaml(scenes_dir() / "realistic.yaml")["robot"]
    scene = {k: robot[k] * 10 for k in ("unobserved_repeatability_mm",
                                          "unobserved_repeatability_deg", "backlash_mm")}
    rig = make_rig(time_scale=1.0, seed=1,
                   robot={"time_per_move_s": 0.3, "settle_s": 0.0, **scene})
    job = make_job(1, rig.tool, rig.robot, rig.cameras, rig.setup, ProcedureConfig())
    with pytest.raises(RobotError) as info:
        asyncio.run(job.run(lambda p: None))
    exc = info.value
    assert isinstance(exc, RobotDoesNotFollowCommand) and exc.code == 210
    assert exc.details["likely_cause"] == "robot"
    assert exc.details["check"] == "servo_shift"
    assert "the robot does not follow its command" in str(exc)
    assert rig.robot_is_stopped()


_MM = st.floats(-0.3, 0.3, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(c=st.tuples(_MM, _MM, _MM), m=st.tuples(_MM, _MM, _MM), zx=_MM, zy=_MM,
       stems=st.tuples(st.sampled_from([True, False, None]),
                       st.sampled_from([True, False, None])),
       view=st.sampled_from([0, 1]))
def test_a_camera_whose_frame_did_not_change_is_never_the_robot(c, m, zx, zy, stems,
                                                                 view) -> None:
    """Oracle: a frame unchanged over a move its camera sees (>= 10 um in its plane) while
    the other changed is that camera's fault, whatever the other figures say; and the robot
    is named only when both stems follow the command."""
    c = np.asarray(c)
    seen = np.hypot(c[view], c[2])
    changed = (False, True) if view == 0 else (True, False)
    cause = judge_servo(c, np.asarray(m), (zx, zy), stems, changed)
    if seen >= 0.010:
        assert cause.side == f"camera {'xy'[view]}"
    if cause.side == "robot":
        assert stems == (True, True)
