"""The way back into the keep-in as a property: every move the guard passes from outside the
keep-in is one the independent oracle judges a way back (never farther out, ending closer),
on random straight and rotating paths about a box keep-in."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pivotd.drivers.sim.oracle import ObstaclesSection, SafetyOracle
from pivotd.errors import KeepInViolation
from pivotd.joints import Joints
from pivotd.kinematics import IDEAL_GEOMETRY, RobotLimits
from pivotd.procedure.config import KeepIn, SafetyLimits
from pivotd.procedure.safety import SafetyGuard

TCP = (0.0, 0.0, -120.0)
KEEP_IN = KeepIn("box", min_mm=(-44.0, -44.0, -19.0), max_mm=(44.0, 44.0, 149.0))
GUARD = SafetyGuard(SafetyLimits(keep_in=KEEP_IN, keep_out=()),
                    RobotLimits(Joints(-400, -400, -400, -360, -1), Joints(400, 400, 400, 360, 61)),
                    (0.0, 0.0, 0.0), TCP)
#: the oracle judges the same keep-in, no obstacles, the same (true = nominal) tool
ORACLE = SafetyOracle(
    ObstaclesSection(boxes=(), keep_in_min_mm=KEEP_IN.min_mm, keep_in_max_mm=KEEP_IN.max_mm,
                     max_tilt_deg=61.0),
    RobotLimits(Joints(-400, -400, -400, -360, -1), Joints(400, 400, 400, 360, 61)),
    IDEAL_GEOMETRY, TCP)

coordinate = st.floats(-120.0, 120.0)
joints = st.builds(lambda x, y, z, a, t: Joints(x, y, z + 120.0, a, t), coordinate,
                   coordinate, st.floats(-60.0, 230.0), st.floats(-90.0, 90.0),
                   st.floats(0.0, 45.0))


inside = st.tuples(st.floats(-40.0, 40.0), st.floats(-40.0, 40.0), st.floats(-15.0, 145.0))


def _toward(start: Joints, point: tuple[float, float, float], fraction: float,
            slip: tuple[float, float, float]) -> Joints:
    """A target part of the way from ``start``'s tip towards ``point`` (tilt 0 line), off by
    ``slip`` (mm): near-misses of a way back, sliding and overshooting ones."""
    tip = np.array([start.x, start.y, start.z - 120.0])
    goal = tip + fraction * (np.asarray(point) - tip) + np.asarray(slip)
    return Joints(goal[0], goal[1], goal[2] + 120.0, start.azimuth, start.tilt)


@pytest.mark.slow
@settings(max_examples=400, deadline=None)
@given(start=joints, end=joints, point=inside, fraction=st.floats(0.0, 1.2),
       slip=st.tuples(*[st.floats(-30.0, 30.0)] * 3), kind=st.sampled_from(
           ["random", "translate", "toward", "toward-rotating"]))
def test_every_move_the_guard_passes_is_one_the_oracle_judges_safe(
        start: Joints, end: Joints, point: tuple[float, float, float], fraction: float,
        slip: tuple[float, float, float], kind: str) -> None:
    if kind == "translate":
        end = end.replace(azimuth=start.azimuth, tilt=start.tilt)
    elif kind.startswith("toward"):
        target = _toward(start, point, fraction, slip)
        end = target if kind == "toward" else target.replace(azimuth=end.azimuth)
    try:
        GUARD.check_target(end, start, "manual")
    except KeepInViolation:
        return
    except Exception:  # noqa: BLE001 - other limits (length) are not the property here
        return
    verdict = ORACLE.judge(1, start.as_array(), end.as_array())
    assert verdict.safe, verdict.problems
