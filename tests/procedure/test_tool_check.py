"""The tool table in the guard (every candidate's geometry until the tool is confirmed, the
cell floor) and the tool check's decisions at the approach's stops."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from pivotd.calibration.camera_transform import NominalCameraMapping
from pivotd.errors import KeepInViolation, KeepOutViolation, ToolMismatch, VisionError
from pivotd.joints import Joints
from pivotd.kinematics import RobotLimits
from pivotd.procedure.config import SIM_CELL_KEEP_OUT, SafetyLimits, ToolCheck
from pivotd.procedure.measure import ViewCircle
from pivotd.procedure.safety import SafetyGuard
from pivotd.procedure.tool_check import Sighting, dark_fraction, judge_stop, look
from pivotd.procedure.tool_table import ApproachStop, ToolGeometry, approach_stops

TABLE = (ToolGeometry(1, (0.0, 0.0, -120.0), 0.5), ToolGeometry(2, (0.0, 0.0, -60.0), 0.5),
         ToolGeometry(3, (0.0, 0.0, -90.0), 1.0), ToolGeometry(4, (0.0, 0.0, -91.0), 0.25))
TOOLS = {t.tool_id: t for t in TABLE}
CHECK = ToolCheck()


def _guard(named: int = 2, **limits: object) -> SafetyGuard:
    return SafetyGuard(SafetyLimits(keep_out=SIM_CELL_KEEP_OUT, **limits), RobotLimits(),
                       (0.0, 0.0, 0.0), TOOLS[named].nominal_tcp_mm, tools=TABLE,
                       tool_id=named)


def test_until_confirmed_every_tool_of_the_table_is_checked() -> None:
    guard = _guard(2)
    start, first_pose = Joints(0, 0, 140.0), Joints(0, 0, 61.0)  # tool 2's tip 1 mm above
    with pytest.raises(KeepInViolation, match=r"manual move refused as if tool 1 were mounted "
                                              r"\(the mounted tool is not confirmed yet\)"):
        guard.check_target(first_pose, start, "manual")  # tool 1's tip would be at z -59
    guard.rule_out([1])
    with pytest.raises(KeepInViolation, match="as if tool 3 were mounted"):
        guard.check_target(first_pose, start, "manual")  # tool 3 (90 mm): z -29
    guard.rule_out([3, 4])
    assert guard.candidates == (2,) and guard.confirmed
    guard.check_target(first_pose, start, "manual")
    guard.reset_tool()
    assert guard.candidates == (2, 1, 3, 4) and not guard.confirmed  # the named one first
    guard.confirm_tool()
    assert guard.check_target(first_pose, start, "manual").samples > 100


def test_the_cell_floor_is_a_keep_out_for_the_whole_tool() -> None:
    # a keep-in reaching far down: the floor (30 mm below the reference point, grown by the
    # clearance and the tip radius) still stops the tip
    from pivotd.procedure.config import KeepIn

    deep = KeepIn("box", (-44.0, -44.0, -200.0), (44.0, 44.0, 149.0))
    guard = _guard(1, keep_in=deep)
    guard.confirm_tool()
    guard.check_target(Joints(0, 0, 95.0), Joints(0, 0, 120.0), "manual")  # tip at -25
    with pytest.raises(KeepOutViolation, match="'cell floor'") as info:
        guard.check_target(Joints(0, 0, 94.0), Joints(0, 0, 120.0), "manual")  # -26 < -25.25
    assert info.value.code == 510
    assert _guard(1, floor_z_mm=-100.0, keep_in=deep).floor_z_mm == -100.0
    # found in the floor's keep-out (a long tool of the table, not confirmed, low): only up
    low = Joints(0, 0, 60.0)  # tool 1's tip at z -60
    guard = _guard(2, keep_in=deep)
    guard.check_target(Joints(0, 0, 100.0), low, "manual")
    with pytest.raises(KeepOutViolation, match="starts 34.75 mm into keep-out 'cell floor' "
                                               r"\(safety.floor_z_mm -30 mm, with 4 mm "
                                               r"clearance\) and would not come straight out"):
        guard.check_target(Joints(20, 0, 60.0), low, "manual")


def test_the_stops_of_an_approach_deepest_first_grouped_within_the_tolerance() -> None:
    first_pose = Joints(0.0, 0.0, 60.0)  # tool 2's first pose: its tip at the reference
    stops = approach_stops(first_pose, TOOLS, 2, (1, 2, 3, 4), CHECK.max_tip_error_mm)
    assert stops == [ApproachStop(60.0, (1,)), ApproachStop(31.0, (4, 3)),
                     ApproachStop(0.0, (2,))]
    # the longest tool named: straight to the first pose
    assert approach_stops(Joints(0, 0, 120.0), TOOLS, 1, (1, 2, 3, 4), 2.5) == [
        ApproachStop(0.0, (1,))]


def _seen(z: float, radius: float = 0.5) -> Sighting:
    return Sighting(np.array([0.0, 0.0, z]), radius, False)


def test_a_tip_seen_at_the_standoff_names_the_mounted_tool() -> None:
    standoff = Joints(0.0, 0.0, 120.0)
    with pytest.raises(ToolMismatch) as info:
        judge_stop(_seen(0.1), ApproachStop(60.0, (1,)), standoff, TOOLS, 2, CHECK)
    assert info.value.code == 511
    assert str(info.value) == (
        "the mounted tool is not tool 2: a tip seen with the flange 60.0 mm above its first "
        "pose at (0.00, 0.00, 0.10) mm, radius 0.50 mm, 59.9 mm lower than tool 2's TCP "
        "predicts (59.9 mm away): is tool 1 mounted?")
    # an empty view rules the stop's tools out; something dark but no tip proves nothing
    assert judge_stop(Sighting(None, None, True), ApproachStop(31.0, (4, 3)),
                      Joints(0, 0, 91.0), TOOLS, 2, CHECK) == (4, 3)
    with pytest.raises(ToolMismatch, match="something is in view but no tip can be measured"):
        judge_stop(Sighting(None, None, False, note="tip cut by the frame"),
                   ApproachStop(31.0, (4, 3)), Joints(0, 0, 91.0), TOOLS, 2, CHECK)


def test_at_the_first_pose_the_position_and_the_radius_confirm_the_tool() -> None:
    first = Joints(0.0, 0.0, 90.0)  # tool 3's first pose
    stop = ApproachStop(0.0, (3,))
    assert judge_stop(_seen(0.8, 1.05), stop, first, TOOLS, 3, CHECK) == ()
    # tools 3 and 4 are 1 mm apart: only the radius tells them apart
    with pytest.raises(ToolMismatch, match=r"its radius is 0.25 mm, not tool 3's tip_radius_mm "
                                           r"1 mm \(\+-20 %\): is tool 4 mounted\?"):
        judge_stop(_seen(-1.0, 0.25), stop, first, TOOLS, 3, CHECK)
    with pytest.raises(ToolMismatch, match="no tool of the table fits it"):
        judge_stop(_seen(8.0, 1.0), stop, first, TOOLS, 3, CHECK)
    # no tip at the first pose: the vision's own error, with the hint
    error = VisionError("no tip found")
    with pytest.raises(VisionError, match="no tip found .nothing in view: a shorter tool"):
        judge_stop(Sighting(None, None, True, error=error), stop, first, TOOLS, 3, CHECK)


def test_look_turns_a_pair_into_a_position_and_a_radius() -> None:
    ppmm = 360.0
    frames = tuple(SimpleNamespace(image=np.full((101, 201), 200, np.uint8)) for _ in "xy")

    class Measurer:
        def locate(self, *args: object) -> tuple[ViewCircle, ViewCircle]:
            # the tip 0.5 mm up (image x follows +z) and 0.25 mm along +x in the x view
            return (ViewCircle((100.0 + 180.0, 50.0 + 90.0), (0, 0), 180.0, "raw"),
                    ViewCircle((100.0 + 180.0, 50.0), (0, 0), 360.0, "raw"))

    s = look(frames, Measurer(), 0.0, 0.0, np.array([1.0, 2.0, 3.0]),
             NominalCameraMapping(ppmm), ppmm, 1.0, CHECK)
    assert s.position_mm == pytest.approx([1.25, 2.0, 3.5])
    assert s.radius_mm == pytest.approx(0.75)

    class Blind:
        def locate(self, *args: object) -> None:
            raise VisionError("no tip")

    assert look(frames, Blind(), 0.0, 0.0, np.zeros(3), NominalCameraMapping(ppmm), ppmm,
                1.0, CHECK).empty
    dark = np.full((160, 160), 200, np.uint8)
    dark[:, 70:90] = 20  # a stem crossing the view
    assert dark_fraction(dark) == pytest.approx(0.1, abs=0.03)  # 8x downscaled: edges blend
    assert dark_fraction(frames[0].image) == 0.0
