"""The safety guard: each limit trips before the move is sent (fake robot counts moves)."""

from __future__ import annotations

import asyncio
from dataclasses import replace

import pytest

from pivotd.calibration.camera_transform import NominalCameraMapping
from pivotd.errors import (
    DeviationLimitExceeded,
    JobTimeout,
    JointLimitExceeded,
    ServoIterationsExceeded,
    StepLimitExceeded,
    TiltLimitExceeded,
)
from pivotd.joints import Joints
from pivotd.kinematics import RobotLimits
from pivotd.procedure.config import ProcedureConfig, SafetyLimits, VerifySettings
from pivotd.procedure.jobs import CellSetup, ToolSetup, make_job
from pivotd.procedure.motion import MotionGuard
from pivotd.procedure.safety import SafetyGuard
from tests.procedure.fakes import FakeCell, FakeRobot, TruthMeasurer
from tests.procedure.simcell import Rig, make_rig

NOMINAL = (0.0, 0.0, -120.0)
TRUE = (0.4, -0.3, -119.2)


def _guard(limits: SafetyLimits = SafetyLimits(), clock=None) -> SafetyGuard:  # noqa: ANN001
    kwargs = {} if clock is None else {"clock": clock}
    return SafetyGuard(limits, RobotLimits(), (0.0, 0.0, 0.0), NOMINAL, **kwargs)


def test_guard_passes_a_move_inside_every_limit() -> None:
    check = _guard().check_target(Joints(0.1, 0.0, 120.0, 0.0, 0.0), Joints(0, 0, 120), "servo")
    assert check.step_mm == pytest.approx(0.1)
    # the nominal pivot: flange (0.1, 0, 120) + (0, 0, -120)
    assert check.deviation_mm == pytest.approx(0.1)


@pytest.mark.parametrize("target, limits, error, code", [
    (Joints(0, 0, 120.0, 0, 62.0), SafetyLimits(max_tilt_deg=61.0), JointLimitExceeded, 501),
    (Joints(0, 0, 120.0, 0, 50.5), SafetyLimits(), TiltLimitExceeded, 502),
    (Joints(0.3, 0.3, 120.0, 0, 0), SafetyLimits(max_step_mm=0.4), StepLimitExceeded, 503),
    (Joints(0.3, 0.3, 120.0, 0, 0), SafetyLimits(max_deviation_mm=0.4), DeviationLimitExceeded,
     504),
])
def test_each_limit_trips_before_the_move_is_sent(target: Joints, limits: SafetyLimits,
                                                  error: type, code: int) -> None:
    robot = FakeRobot(joints=Joints(0, 0, 120.0))
    guarded = MotionGuard(robot, _guard(limits))
    with pytest.raises(error) as info:
        asyncio.run(guarded.move(target, "servo"))
    assert info.value.code == code
    assert robot.moves == []
    assert guarded.moves_sent == 0


def test_step_limit_applies_to_servo_moves_only() -> None:
    robot = FakeRobot(joints=Joints(0, 0, 120.0))
    guarded = MotionGuard(robot, _guard(SafetyLimits(max_step_mm=0.01)))
    asyncio.run(guarded.move(Joints(0.3, 0.0, 120.0), "reorient"))
    assert len(robot.moves) == 1


def test_iterations_and_timeout() -> None:
    now = [0.0]
    guard = _guard(SafetyLimits(max_servo_iterations=2, job_timeout_s=10.0), lambda: now[0])
    guard.start()
    guard.check_iterations(3, 2)
    with pytest.raises(ServoIterationsExceeded) as info:
        guard.check_iterations(3, 3)
    assert info.value.code == 505
    now[0] = 10.5
    with pytest.raises(JobTimeout) as t:
        guard.check_target(Joints(0, 0, 120.0), None, "approach")
    assert t.value.code == 506


# --- the same limits inside a running job on the simulated cell ----------------------------
def _run_sim(config: ProcedureConfig, job_id: int = 1, setup_changes: dict | None = None,
             clock=None) -> tuple[Rig, BaseException]:  # noqa: ANN001
    rig = make_rig(tool={"asymmetry": 0.0})
    setup = replace(rig.setup, **(setup_changes or {}))
    kwargs = {} if clock is None else {"clock": clock(rig)}
    job = make_job(job_id, rig.tool, rig.robot, rig.cameras, setup, config, **kwargs)
    with pytest.raises(Exception) as info:
        asyncio.run(job.run(lambda p: None))
    assert rig.robot_is_stopped()
    return rig, info.value


@pytest.mark.slow
def test_job_joint_limit_refuses_the_approach() -> None:
    limits = RobotLimits(upper=Joints(200, 200, 100, 360, 61))  # z 120 is out of reach
    rig, exc = _run_sim(ProcedureConfig(), setup_changes={"joint_limits": limits})
    assert exc.code == 501
    assert rig.cell.controller.moves_accepted == 0
    # nothing but the stop command was written
    assert rig.cell.controller.writes_received <= 1


@pytest.mark.slow
def test_job_tilt_limit() -> None:
    config = replace(ProcedureConfig(), verify=VerifySettings(orientations_deg=((0.0, 55.0),)))
    rig, exc = _run_sim(config, job_id=2)
    # the approach only: lift to the pre-pose, descent
    assert exc.code == 502 and rig.cell.controller.moves_accepted == 2


@pytest.mark.slow
def test_job_step_limit() -> None:
    config = replace(ProcedureConfig(), safety=SafetyLimits(max_step_mm=0.05))
    rig, exc = _run_sim(config)
    # the approach (lift, descent), pose 2 (its reorientation lands 34 um off: one servo
    # step of 0.04 mm) and the reorientation to pose 3 were sent; pose 3's 0.53 mm servo
    # step was not
    assert exc.code == 503 and rig.cell.controller.moves_accepted == 5


@pytest.mark.slow
def test_job_deviation_limit() -> None:
    config = replace(ProcedureConfig(), safety=SafetyLimits(max_deviation_mm=0.2))
    rig, exc = _run_sim(config)
    # as above: pose 3's servo move would put the nominal pivot 0.5 mm off the reference
    assert exc.code == 504 and rig.cell.controller.moves_accepted == 5


@pytest.mark.slow
def test_job_servo_iterations() -> None:
    # a nominal PPMM 17 % off: each servo step leaves 17 % of the residual, so a second step
    # is needed and refused
    config = replace(ProcedureConfig(), safety=SafetyLimits(max_servo_iterations=1))
    rig, exc = _run_sim(config, setup_changes={"mapping": NominalCameraMapping(300.0)})
    # approach 2, pose 2: reorientation + 1 servo, pose 3: reorientation + 1 servo; its
    # second servo move is refused
    assert exc.code == 505 and rig.cell.controller.moves_accepted == 6


@pytest.mark.slow
def test_job_timeout_before_a_move() -> None:
    config = replace(ProcedureConfig(), safety=SafetyLimits(job_timeout_s=1.0))

    def clock(rig: Rig):  # noqa: ANN202 - 0.3 s per accepted move
        return lambda: 0.3 * rig.cell.controller.moves_accepted

    rig, exc = _run_sim(config, clock=clock)
    assert exc.code == 506 and rig.cell.controller.moves_accepted == 4


def test_job_timeout_interrupts_a_hung_move() -> None:
    config = replace(ProcedureConfig(), safety=SafetyLimits(job_timeout_s=1.0),
                     move_timeout_s=0.5)
    cell = FakeCell(TRUE)
    cell.robot.move_delay_s = 30.0
    setup = CellSetup((0.0, 0.0, 0.0), NominalCameraMapping(359.774))
    job = make_job(1, ToolSetup(1, NOMINAL), cell.robot, cell.cameras, setup, config,
                   measurer=TruthMeasurer(cell))
    with pytest.raises(JobTimeout) as info:
        asyncio.run(job.run(lambda p: None))
    assert info.value.code == 506 and cell.robot.stops >= 1
