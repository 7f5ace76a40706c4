"""The motion guard: one choke point, NaN-proof checks, the whole path, speed caps, readiness."""

from __future__ import annotations

import asyncio
import math
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from pivotd.errors import (
    JointLimitExceeded,
    KeepInViolation,
    KeepOutViolation,
    MoveTooLong,
    NonFiniteValue,
    RobotNotReady,
    StepLimitExceeded,
)
from pivotd.joints import Joints
from pivotd.kinematics import RobotLimits, pivot_position, reorient_about_point
from pivotd.procedure.config import (
    SIM_CELL_KEEP_OUT,
    KeepIn,
    MoveLength,
    MoveLengths,
    SafetyLimits,
)
from pivotd.procedure.motion import MotionGuard
from pivotd.procedure.path import sample_path, segments_hit_box
from pivotd.procedure.safety import SafetyGuard
from pivotd.protocols import ControllerLimits, RobotStatus
from tests.procedure.fakes import FakeRobot

ROOT = Path(__file__).resolve().parents[2]
NOMINAL = np.array([0.0, 0.0, -120.0])
HOME = Joints(0.0, 0.0, 120.0)
SIM_SAFETY = SafetyLimits(keep_out=SIM_CELL_KEEP_OUT)


def _guard(limits: SafetyLimits = SIM_SAFETY, joint_limits: RobotLimits = RobotLimits()
           ) -> SafetyGuard:
    return SafetyGuard(limits, joint_limits, (0.0, 0.0, 0.0), NOMINAL)


def _motion(robot: FakeRobot, limits: SafetyLimits = SIM_SAFETY) -> MotionGuard:
    return MotionGuard(robot, _guard(limits), speed=1.0)


def _about(az: float, tilt: float, point=(0.0, 0.0, 0.0)) -> Joints:  # noqa: ANN001
    return reorient_about_point(NOMINAL, point, az, tilt)


# --- one choke point -----------------------------------------------------------------------
#: where a driver's move_to may be called: the guard, the driver layer (a driver's own
#: implementation and the Robot protocol) and the driver link benchmark (drives the
#: simulated controller's Modbus link, no tool mounted, no job)
ALLOWED = {"pivotd/procedure/motion.py", "pivotd/protocols.py", "benchmarks/robot_link.py"}


def test_nothing_but_the_guard_calls_a_drivers_move_to() -> None:
    offenders = []
    for base in ("pivotd", "benchmarks"):
        for path in sorted((ROOT / base).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            if rel in ALLOWED or rel.startswith("drivers/"):
                continue
            for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
                if re.search(r"\.move_to\(", line):
                    offenders.append(f"{rel}:{n}: {line.strip()}")
    assert offenders == []
    # and the guard really is the caller (a renamed call would make the test vacuous)
    assert ".move_to(" in (ROOT / "pivotd/procedure/motion.py").read_text(encoding="utf-8")


# --- NaN and infinity never pass ----------------------------------------------------------
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("axis", ["x", "z", "azimuth", "tilt"])
def test_a_non_finite_target_is_refused_and_nothing_sent(bad: float, axis: str) -> None:
    robot = FakeRobot(joints=HOME)
    guarded = _motion(robot)
    with pytest.raises(NonFiniteValue) as info:
        asyncio.run(guarded.move(HOME.replace(**{axis: bad}), "servo"))
    assert info.value.code == 507 and robot.moves == []


def test_non_finite_reported_joints_stop_everything() -> None:
    robot = FakeRobot(joints=HOME.replace(y=math.nan))
    guarded = _motion(robot)
    with pytest.raises(NonFiniteValue, match="reported joints"):
        asyncio.run(guarded.move(HOME, "approach"))
    assert robot.moves == []


def test_nan_limits_and_tcp_estimates_fail_the_comparisons() -> None:
    # a NaN step (a NaN residual turned into a servo target) fails `not (step <= limit)`
    guard = _guard()
    with pytest.raises(NonFiniteValue):
        guard.check_target(HOME.replace(x=math.nan), HOME, "servo")
    robot = FakeRobot(joints=HOME)
    guarded = _motion(robot)
    with pytest.raises(NonFiniteValue, match="TCP estimate"):
        asyncio.run(guarded.move_about_pivot(np.array([0, math.nan, -120.0]), np.zeros(3),
                                             0.0, 10.0, "reorient"))
    with pytest.raises(NonFiniteValue, match="pivot point"):
        asyncio.run(guarded.move_about_pivot(NOMINAL, np.array([math.inf, 0, 0]), 0.0, 10.0,
                                             "reorient"))
    assert robot.moves == []


# --- lengths per move kind ------------------------------------------------------------------
def test_every_move_kind_has_a_length_limit() -> None:
    guard = _guard(replace(SIM_SAFETY, max_move=MoveLengths(reorient=MoveLength(500.0, 40.0))))
    with pytest.raises(MoveTooLong, match="reorient move refused: 135.000 deg"):
        guard.check_target(_about(90.0, 45.0), _about(0.0, 0.0), "reorient")
    with pytest.raises(MoveTooLong, match="grid"):  # the default grid limit: 10 mm
        guard.check_target(HOME.replace(x=1.0, y=1.0, z=119.0 - 12.0), HOME, "grid")
    with pytest.raises(MoveTooLong, match="deg of rotation"):  # servo and grid never rotate
        guard.check_target(HOME.replace(azimuth=0.5), HOME, "servo")
    with pytest.raises(StepLimitExceeded):
        guard.check_target(HOME.replace(x=2.6), HOME, "servo")


# --- the path, not just the end -------------------------------------------------------------
def test_the_path_is_sampled_finer_than_half_a_millimetre() -> None:
    start, end = _about(0.0, 0.0), _about(170.0, 45.0)
    path = sample_path(start, end, NOMINAL)
    assert path.step_mm <= 0.5
    assert np.linalg.norm(np.diff(path.tip, axis=0), axis=1).max() <= 0.5
    assert np.linalg.norm(np.diff(path.flange, axis=0), axis=1).max() <= 0.5
    # the samples are the real chain's
    mid = len(path.s) // 2
    q = Joints.from_array(path.joints[mid])
    assert np.allclose(path.tip[mid], pivot_position(q, NOMINAL))


def test_a_swing_through_the_backlight_is_refused_though_both_ends_are_clear() -> None:
    guard = _guard()
    start, end = _about(80.0, 45.0), _about(100.0, 45.0)  # both tilted over backlight x (+y)
    # each end alone is clear (a zero-length path) ...
    guard.check_target(start, start, "reorient")
    guard.check_target(end, end, "reorient")
    # ... but a joint-space line between two tilted poses far apart swings the tool out
    far = _about(-90.0, 45.0)
    with pytest.raises((KeepOutViolation, KeepInViolation)) as info:
        guard.check_target(far, start, "reorient")
    assert info.value.code in (509, 510)


def test_the_tool_segment_is_checked_not_only_its_ends() -> None:
    # flange and tip outside the box, the segment between them through it
    lo, hi = np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 1.0])
    a, b = np.array([[-5.0, 0.0, 0.0]]), np.array([[5.0, 0.0, 0.0]])
    assert segments_hit_box(a, b, lo, hi).tolist() == [True]
    assert segments_hit_box(a + [0, 3, 0], b + [0, 3, 0], lo, hi).tolist() == [False]
    assert segments_hit_box(a * np.nan, b, lo, hi).tolist() == [True]  # NaN: not shown clear


def test_a_tilt_towards_the_backlight_beyond_the_imaging_range_is_a_keep_out_hit() -> None:
    guard = _guard(replace(SIM_SAFETY, max_tilt_deg=61.0))
    target = _about(90.0, 60.0)  # tool leaning over backlight x at 60 deg: the body hits it
    with pytest.raises(KeepOutViolation, match="backlight x"):
        guard.check_target(target, target, "reorient")


def test_keep_in_box_and_sphere() -> None:
    sphere = replace(SIM_SAFETY, keep_in=KeepIn("sphere", radius_mm=5.0))
    guard = _guard(sphere)
    guard.check_target(HOME.replace(z=123.0), HOME, "approach")
    with pytest.raises(KeepInViolation) as info:
        guard.check_target(HOME.replace(z=126.0), HOME, "approach")
    assert info.value.code == 509
    # a robot found outside may come back, never go farther out
    outside = HOME.replace(z=140.0)
    guard.check_target(HOME.replace(z=130.0), outside, "manual")
    with pytest.raises(KeepInViolation, match="would go farther from it"):
        guard.check_target(HOME.replace(z=145.0), outside, "manual")


#: the default keep-in about the reference point (0, 0, 0): x and y -44 .. 44 mm, z -19 ..
#: 149 mm; the guard shrinks it by a quarter millimetre (half a sample step)
def _tip_at(x: float, y: float, z: float) -> Joints:
    return Joints(x, y, z + 120.0)  # tilt 0, nominal TCP (0, 0, -120): the tip 120 mm below


def test_from_outside_the_keep_in_only_a_way_back_passes() -> None:
    guard = _guard()
    start = _tip_at(-59.9, -40.0, 60.0)  # 16.15 mm outside the shrunk keep-in's x face
    # a slide along the outside at a constant distance, 80 mm: never farther out, never closer
    with pytest.raises(KeepInViolation, match="end 16.15 mm outside, not inside and not "
                                              "closer") as info:
        guard.check_target(_tip_at(-59.9, 40.0, 60.0), start, "manual")
    assert info.value.code == 509
    # the slide of the field: from the corner region 265 mm along the outside to the far
    # corner region, no sample farther out than the start: closer first, then farther again
    corner = _tip_at(-59.9, -130.0, 60.0)
    with pytest.raises(KeepInViolation, match="would go farther from it"):
        guard.check_target(_tip_at(-59.9, 135.0, 60.0), corner, "manual")
    with pytest.raises(KeepInViolation, match="would go farther from it"):
        guard.check_target(_tip_at(-59.9, 129.0, 60.0), corner, "manual")  # same distance
    # ways back: straight in, diagonally in, and part of the way (ending closer)
    assert guard.check_target(_tip_at(0.0, 0.0, 60.0), start, "manual").samples > 100
    guard.check_target(_tip_at(-30.0, 20.0, 70.0), start, "manual")
    guard.check_target(_tip_at(-50.0, -40.0, 60.0), start, "manual")
    guard.check_target(_tip_at(-59.9, -60.0, 60.0), corner, "manual")
    # a rotation about the tip from outside: the tip does not come closer
    with pytest.raises(KeepInViolation, match="not inside and not closer"):
        guard.check_target(start.replace(azimuth=20.0), start, "manual")


def test_a_long_reorientation_is_split_until_every_segment_passes() -> None:
    # half a turn at 45 deg: the straight joint-space line would swing the tip ~85 mm out
    robot = FakeRobot(joints=_about(0.0, 45.0))
    guarded = _motion(robot)
    with pytest.raises(KeepInViolation):
        _guard().check_target(_about(180.0, 45.0), _about(0.0, 45.0), "reorient")
    reached = asyncio.run(guarded.move_about_pivot(NOMINAL, np.zeros(3), 180.0, 45.0,
                                                   "reorient"))
    assert len(robot.moves) > 1
    assert np.allclose(pivot_position(reached, NOMINAL), 0.0, atol=1e-9)
    guard = _guard()
    previous = _about(0.0, 45.0)
    for target in robot.moves:  # each segment passes the guard on its own
        guard.check_target(target, previous, "reorient")
        previous = target


# --- joint limits: the config's and the controller's ----------------------------------------
class _ReportingRobot(FakeRobot):
    def __init__(self, limits: ControllerLimits, **kwargs: object) -> None:
        super().__init__(**kwargs)  # type: ignore[arg-type]
        self.controller_limits = limits


def test_the_guard_uses_the_intersection_with_the_controllers_limits() -> None:
    reported = ControllerLimits(Joints(-200, -200, -200, -360, -1), Joints(200, 200, 121, 360, 61),
                                50.0, 30.0, 0.5)
    robot = _ReportingRobot(reported, joints=HOME)
    guarded = _motion(robot)
    asyncio.run(guarded.move(HOME.replace(z=120.5), "approach"))
    with pytest.raises(JointLimitExceeded, match="z 121.5000 mm is above the upper limit 121"):
        asyncio.run(guarded.move(HOME.replace(z=121.5), "approach"))
    assert len(robot.moves) == 1


# --- speed caps -----------------------------------------------------------------------------
def test_speed_caps_in_physical_units() -> None:
    reported = ControllerLimits(Joints(-200, -200, -200, -360, -1), Joints(200, 200, 200, 360, 61),
                                100.0, 60.0, 0.5)
    robot = _ReportingRobot(reported, joints=HOME)
    limits = replace(SIM_SAFETY, max_speed_mm_s=40.0, max_speed_deg_s=30.0,
                     near_reference_mm=5.0, near_speed_mm_s=10.0, near_speed_deg_s=6.0)
    guarded = _motion(robot, limits)
    far = HOME.replace(z=140.0)  # tip 20 mm above the reference: not near
    robot.joints = HOME.replace(z=150.0)
    asyncio.run(guarded.move(far, "approach"))
    assert guarded.last_speed == pytest.approx(min(40 / 100, 30 / 60))  # 0.4
    asyncio.run(guarded.move(HOME, "approach"))  # ends at the reference: near
    assert guarded.last_speed == pytest.approx(min(10 / 100, 6 / 60))  # 0.1
    asyncio.run(guarded.move(HOME.replace(z=121.0), "approach", cap_mm_s=5.0))
    assert guarded.last_speed == pytest.approx(0.05)
    # a robot that does not report its speeds: the envelope's (slower, never faster)
    plain = FakeRobot(joints=HOME.replace(z=150.0))
    g2 = _motion(plain, limits)
    asyncio.run(g2.move(far, "approach"))
    assert g2.last_speed == pytest.approx(min(40 / 250, 30 / 180))


def test_an_approach_goes_through_a_pre_pose_above_and_descends_slowly() -> None:
    reported = ControllerLimits(Joints(-200, -200, -200, -360, -1), Joints(200, 200, 200, 360, 61),
                                50.0, 30.0, 0.5)
    robot = _ReportingRobot(reported, joints=HOME)
    guarded = _motion(robot)
    speeds: list[float] = []
    original = robot.move_to

    async def spy(target: Joints, speed: float = 1.0, timeout_s: float = 30.0) -> Joints:
        speeds.append(speed)
        return await original(target, speed, timeout_s)

    robot.move_to = spy  # type: ignore[method-assign]
    reached = asyncio.run(guarded.approach(NOMINAL, np.zeros(3), 0.0, 0.0))
    tips = [pivot_position(j, NOMINAL) for j in robot.moves]
    # lift to the pre-pose (straight above: no reorientation to send), descent
    assert [round(t[2], 6) for t in tips] == [10.0, 0.0]
    # from a tilted pose: lift, reorient at the pre-pose height, descent
    robot.moves.clear()
    robot.joints = _about(90.0, 30.0)
    asyncio.run(guarded.approach(NOMINAL, np.zeros(3), 0.0, 0.0))
    tips = [pivot_position(j, NOMINAL) for j in robot.moves]
    assert [round(t[2], 6) for t in tips[:-1]] == [10.0] * (len(tips) - 1) and len(tips) >= 3
    assert np.allclose(tips[-1], 0.0)
    assert speeds[-1] == pytest.approx(5.0 / 50.0)  # descent_speed_mm_s over the axis speed
    assert np.allclose(pivot_position(reached, NOMINAL), 0.0)


# --- readiness before every move ------------------------------------------------------------
@pytest.mark.parametrize("status, text", [
    (RobotStatus(False, False, False, False, False, 0, False), "not connected"),
    (RobotStatus(True, False, False, True, False, 0, False), "not READY"),
    (RobotStatus(True, True, True, False, False, 0, False), "still moving"),
])
def test_no_move_unless_connected_ready_and_still(status: RobotStatus, text: str) -> None:
    robot = FakeRobot(joints=HOME)

    async def fixed() -> RobotStatus:
        return status

    robot.status = fixed  # type: ignore[method-assign]
    with pytest.raises(RobotNotReady, match=text) as info:
        asyncio.run(_motion(robot).move(HOME.replace(z=121.0), "approach"))
    assert info.value.code == 208 and robot.moves == []


@pytest.mark.parametrize("z_top, pre_pose_tip_z", [(205.0, 4.99), (200.0, None)])
def test_a_long_tools_approach_stays_below_the_z_joint_limit(
        z_top: float, pre_pose_tip_z: float | None) -> None:
    """A 200 mm stylus at the reference puts the flange at z 200 mm: the pre-pose is as high
    as the z limit allows (5 mm, less the margin, instead of 10), or none at all, and no move
    is sent above the limit (it used to be refused with 501 before the job began)."""
    long_tcp = np.array([0.0, 0.0, -200.0])
    reported = ControllerLimits(Joints(-200, -200, -200, -360, -1),
                                Joints(200, 200, z_top, 360, 61), 50.0, 30.0, 0.5)
    robot = _ReportingRobot(reported, joints=Joints(0.0, 0.0, 195.0))  # tip 5 mm below
    config_limits = RobotLimits(upper=Joints(200.0, 200.0, 210.0, 360.0, 61.0))
    guard = SafetyGuard(SIM_SAFETY, config_limits, (0.0, 0.0, 0.0), long_tcp)
    guarded = MotionGuard(robot, guard, speed=1.0)
    reached = asyncio.run(guarded.approach(long_tcp, np.zeros(3), 0.0, 0.0))
    assert all(j.z <= z_top for j in robot.moves)
    tips = [round(float(pivot_position(j, long_tcp)[2]), 6) for j in robot.moves]
    expected = [0.0] if pre_pose_tip_z is None else [pre_pose_tip_z, 0.0]
    assert tips == expected
    assert np.allclose(pivot_position(reached, long_tcp), 0.0)
