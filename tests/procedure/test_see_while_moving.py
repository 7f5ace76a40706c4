"""Seeing while moving in the pivot calibration: the next move starts once a pair is grabbed
where the next pose does not depend on its images, with the same results in the same order,
the robot brought back where a pose needs a servo move after all, and a failed measurement
stopping the job before the move after next."""

from __future__ import annotations

import asyncio
from dataclasses import replace

import numpy as np
import pytest

from pivotd.errors import VisionError
from pivotd.procedure import motion_check
from pivotd.procedure.config import ProcedureConfig, TipWindowSettings
from pivotd.procedure.jobs import make_job
from pivotd.procedure.jobs.pivot import PivotCalibrationJob, pivot_plan
from pivotd.procedure.motion_check import MotionCheckConfig, MotionChecker
from pivotd.procedure.tip_tracker import TipTracker
from tests.procedure.simcell import make_rig

pytestmark = pytest.mark.slow


def _run(config: ProcedureConfig, **scene):  # noqa: ANN003, ANN202
    rig = make_rig(**scene)
    job = make_job(1, rig.tool, rig.robot, rig.cameras, rig.setup, config)
    result = asyncio.run(job.run(lambda p: None))
    return rig, job, result


def _poses(result) -> list[tuple[int, int, int]]:  # noqa: ANN001
    return [(p["pose"], p["servo_moves"], p["image_pairs"]) for p in result.details["poses"]]


def test_the_same_results_in_the_same_order_with_the_vision_behind_the_moves() -> None:
    rig0, _, plain = _run(replace(ProcedureConfig(), see_while_moving=False))
    rig1, _, ahead = _run(ProcedureConfig())
    assert plain.details["see_while_moving"] == {"pairs": 0, "misses": 0, "behind_moves": []}
    behind = ahead.details["see_while_moving"]["behind_moves"]
    assert len(behind) == ahead.details["see_while_moving"]["pairs"]
    assert all(measure_s > 0 and waited_s <= measure_s + 0.01 and moves >= 1
               for measure_s, waited_s, moves in behind)
    # the reference pair and the poses after the first ones that needed no servo move
    assert ahead.details["see_while_moving"]["pairs"] >= 3
    assert ahead.details["see_while_moving"]["misses"] == 0
    assert _poses(ahead) == _poses(plain)
    assert ahead.robot_moves == plain.robot_moves and ahead.image_pairs == plain.image_pairs
    res0 = np.array([p["residual_mm"] for p in plain.details["poses"]])
    res1 = np.array([p["residual_mm"] for p in ahead.details["poses"]])
    assert np.abs(res1 - res0).max() < 0.002  # mm: the later moves used the estimate before
    err0 = (np.asarray(plain.tcp_mm) - rig0.cell.true_tcp_mm) * 1000.0
    err1 = (np.asarray(ahead.tcp_mm) - rig1.cell.true_tcp_mm) * 1000.0
    assert np.linalg.norm(err1 - err0) < 0.05 and np.linalg.norm(err1) <= 2.0
    # the measurements behind the moves are computing the job did not wait for
    phases = ahead.details["phase_s"]
    assert phases["waiting"] < phases["computing"]
    assert plain.details["phase_s"]["waiting"] >= plain.details["phase_s"]["computing"] - 0.01


def test_a_pose_that_needs_a_servo_move_after_all_brings_the_robot_back(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # every pose measured behind the next move, the first ones too (which need a servo move:
    # the nominal TCP is 0.2-0.5 mm off): each such pose costs a move there and back
    monkeypatch.setattr(PivotCalibrationJob, "_sees_while_moving",
                        lambda self, last=None: self.config.see_while_moving)
    rig0, _, plain = _run(replace(ProcedureConfig(), see_while_moving=False))
    rig1, _, ahead = _run(ProcedureConfig())
    misses = ahead.details["see_while_moving"]["misses"]
    servoed = sum(1 for p in plain.details["poses"] if p["servo_moves"])
    assert misses == servoed >= 1
    assert ahead.robot_moves == plain.robot_moves + 2 * misses
    assert _poses(ahead) == _poses(plain)
    # the poses after a miss were reached with an older estimate (other joints, other
    # images): a different calibration of the same accuracy
    err0 = (np.asarray(plain.tcp_mm) - rig0.cell.true_tcp_mm) * 1000.0
    err1 = (np.asarray(ahead.tcp_mm) - rig1.cell.true_tcp_mm) * 1000.0
    assert np.linalg.norm(err0) <= 2.0 and np.linalg.norm(err1) <= 2.0


@pytest.mark.parametrize("see_while_moving", [False, True])
def test_a_failed_measurement_stops_the_job_before_the_move_after_next(
        see_while_moving: bool) -> None:
    # the tool out of the x camera's view at pose 5's grab (grab 8: the tool check's look at
    # the first pose, the reference, two poses with a servo move each, pose 4): the vision
    # refuses it (401); the motion check, which would refuse it at the grab already, is off
    config = replace(ProcedureConfig(), see_while_moving=see_while_moving,
                     motion_check=MotionCheckConfig(enabled=False))
    rig = make_rig(camera_faults=[{"kind": "out_of_view", "camera": "x", "from_grab": 8,
                                   "grabs": 1}])
    job = make_job(1, rig.tool, rig.robot, rig.cameras, rig.setup, config)
    with pytest.raises(VisionError) as info:
        asyncio.run(job.run(lambda p: None))
    assert info.value.code == 401
    plan = pivot_plan(config, rig.setup.geometry)
    at = rig.cell.controller.snapshot().reported
    # measured during the move to pose 6, the failure ends the job standing at pose 6;
    # without seeing while moving at pose 5. Never at pose 7.
    want = plan[5] if see_while_moving else plan[4]
    assert (at.azimuth, at.tilt) == pytest.approx(want, abs=0.01)
    assert rig.robot_is_stopped()


def test_a_camera_window_missing_behind_a_move_brings_the_robot_back(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # the cameras deliver the tip windows; pose 6 is measured while the robot moves to pose
    # 7, and its x window is planned 400 px off (the tip region leaves it): the robot comes
    # back to pose 6 for whole frames, which the motion check judges like every pair
    config = replace(ProcedureConfig(), tip_window=TipWindowSettings(on_camera=True))
    rig0, _, windows = _run(config)
    plan = pivot_plan(config, rig0.setup.geometry)
    planned = TipTracker.plan
    off: list[int] = []

    def misplanned(self: TipTracker, joints, tcp_mm, tcp_uncertainty_mm, mapping,  # noqa: ANN001, ANN202
                   azimuth_deg, tilt_deg, y_scale=1.0):
        got = planned(self, joints, tcp_mm, tcp_uncertainty_mm, mapping, azimuth_deg,
                      tilt_deg, y_scale)
        if got is None or (azimuth_deg, tilt_deg) != tuple(plan[5]) or got.windows[0] is None:
            return got
        x = got.windows[0]
        off.append(1)
        moved = replace(x, x0=max(x.x0 - 400, 0))
        return replace(got, windows=(moved, got.windows[1]))

    checked: list[tuple[bool, bool]] = []
    check_pair = MotionChecker.check_pair

    def counted(self: MotionChecker, frames, azimuth_deg: float, tilt_deg: float):  # noqa: ANN001, ANN202
        checked.append((azimuth_deg, tilt_deg))
        return check_pair(self, frames, azimuth_deg, tilt_deg)

    looks: list[tuple] = []
    following = motion_check.grab_following

    async def named(job, pose, azimuth_deg, tilt_deg, pose_name=None, accept=True):  # noqa: ANN001, ANN202
        looks.append((pose, pose_name, accept))
        return await following(job, pose, azimuth_deg, tilt_deg, pose_name, accept)

    monkeypatch.setattr(TipTracker, "plan", misplanned)
    monkeypatch.setattr(MotionChecker, "check_pair", counted)
    monkeypatch.setattr(motion_check, "grab_following", named)
    rig1, _, missed = _run(config)
    monkeypatch.undo()
    assert off == [1]
    # the second look at pose 6 is checked and named as pose 6, and does not replace its
    # first pair as the one pose 7 is compared with
    assert [look for look in looks if not look[2]] == [(6, "pose06", False)]
    assert windows.details["see_while_moving"]["misses"] == 0
    swm = missed.details["see_while_moving"]
    assert swm["misses"] == 1 and swm["pairs"] == windows.details["see_while_moving"]["pairs"]
    # there and back: two moves more, the whole pair one more (motion-checked at pose 6)
    assert missed.robot_moves == windows.robot_moves + 2
    assert missed.image_pairs == windows.image_pairs + 1 == len(checked)
    assert checked.count(tuple(plan[5])) == 2
    stats = missed.details["tip_window"]
    # (both cameras' windows are grabbed again whole: two views' fallbacks)
    assert stats["fallbacks"] == windows.details["tip_window"]["fallbacks"] + 2
    assert "window" in stats["fallback_reasons"][-1]
    # the same poses, pose 6 with its whole pair; that pair is a new exposure after a move
    # there and back (fresh noise, the robot's own error of that move): a calibration of
    # the same accuracy, not the same to the nanometre
    assert _poses(missed) == [(p, s, n + (p == 6)) for p, s, n in _poses(windows)]
    err0 = (np.asarray(windows.tcp_mm) - rig0.cell.true_tcp_mm) * 1000.0
    err1 = (np.asarray(missed.tcp_mm) - rig1.cell.true_tcp_mm) * 1000.0
    assert np.linalg.norm(err1 - err0) < 0.5 and np.linalg.norm(err1) <= 2.0
