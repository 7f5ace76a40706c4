"""Tool-health limits: the verdict against the tool table, and the table's validation."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pivotd.calibration.tool_health import ToolHealth
from pivotd.calibration.tool_limits import OUT_BITS, ToolLimits, judge
from pivotd.config import ToolConfig
from pivotd.configtools import from_mapping
from pivotd.errors import ConfigError


def _health(radius=500.0, roundness=1.0, offset=2.0, angle=0.05) -> ToolHealth:
    return ToolHealth(tip_radius_um=radius, tip_radius_u95_um=0.5,
                      out_of_roundness_um=roundness, out_of_roundness_u95_um=0.2,
                      radius_spread_um=roundness, flat_um=0.0, ball_offset_um=offset,
                      ball_offset_u95_um=0.1, stem_angle_deg=angle, stem_angle_u95_deg=0.03,
                      ball_offset_um_xy=(offset, 0.0), stem_tilt_deg_xy=(angle, 0.0), views=16,
                      axis_views=16)


LIMITS = ToolLimits(0.5, tip_radius_tolerance_mm=0.005, max_roundness_mm=0.005,
                    max_stem_angle_deg=0.2, max_ball_offset_mm=0.01)


def test_no_limits_no_verdict() -> None:
    assert judge(_health(), ToolLimits(0.5)) is None


def test_a_good_tool_is_in_specification() -> None:
    v = judge(_health(), LIMITS)
    assert v.in_spec and v.code == 0 and v.out == () and v.out_bits == 0 and v.message == ""
    assert v.limits == {"tip_radius_um": [495.0, 505.0], "out_of_roundness_um": 5.0,
                        "stem_angle_deg": 0.2, "ball_offset_um": 10.0}


def test_each_figure_out_names_itself_and_its_limit() -> None:
    v = judge(_health(radius=493.0, roundness=12.0, offset=15.0, angle=0.3), LIMITS)
    assert not v.in_spec and v.code == 420 and v.out_bits == 15
    by = {o.figure: o for o in v.out}
    assert by["tip_radius_um"].limit == 495.0 and by["tip_radius_um"].value == 493.0
    assert by["out_of_roundness_um"].limit == 5.0
    assert by["stem_angle_deg"].limit == 0.2
    assert by["ball_offset_um"].limit == 10.0
    assert "tip radius 493.0 um outside 500.0 +- 5 um" in v.message
    assert "stem angle 0.300 deg > 0.2 deg" in v.message
    assert v.to_json_dict()["out"][0]["figure"] == "tip_radius_um"


@settings(max_examples=200, deadline=None)
@given(radius=st.floats(480, 520), roundness=st.floats(0, 20), offset=st.floats(0, 20),
       angle=st.floats(0, 0.5))
def test_verdict_against_an_independent_oracle(radius, roundness, offset, angle) -> None:
    v = judge(_health(radius, roundness, offset, angle), LIMITS)
    # the oracle: each figure against its limit, written out
    out = {"tip_radius_um": abs(radius - 500.0) > 5.0, "out_of_roundness_um": roundness > 5.0,
           "ball_offset_um": offset > 10.0, "stem_angle_deg": angle > 0.2}
    assert v.in_spec == (not any(out.values()))
    assert {o.figure for o in v.out} == {k for k, bad in out.items() if bad}
    assert v.out_bits == sum(OUT_BITS[k] for k, bad in out.items() if bad)
    assert v.code == (420 if any(out.values()) else 0)


def test_nan_figure_is_not_out() -> None:
    v = judge(_health(offset=math.nan, angle=math.nan), LIMITS)
    assert v.in_spec


@pytest.mark.parametrize(("entry", "message"), [
    ({"tip_radius_mm": 0.5, "tip_radius_tolerance_mm": 0.6},
     "tools.1.tip_radius_tolerance_mm: 0.6 must be below tip_radius_mm 0.5"),
    ({"tip_radius_mm": 0.5, "max_roundness_mm": -0.1},
     "tools.1.max_roundness_mm: -0.1 mm is below the minimum 0.0 mm"),
    ({"tip_radius_mm": 0.5, "max_stem_angle_deg": 12},
     "tools.1.max_stem_angle_deg: 12.0 deg is above the maximum 10.0 deg"),
    ({"tip_radius_mm": 0.5, "max_ball_offset_mm": 0.5},
     "tools.1.max_ball_offset_mm: 0.5 must be below tip_radius_mm 0.5"),
    ({"tip_radius_mm": 0.5, "max_roundnes_mm": 0.1}, "tools.1.max_roundnes_mm: unknown key"),
])
def test_bad_limits_name_the_key(entry, message) -> None:
    with pytest.raises(ConfigError) as exc:
        from_mapping(ToolConfig, entry, "tools.1")
    assert str(exc.value).startswith(message)


def test_limits_from_the_table() -> None:
    tool = from_mapping(ToolConfig, {"tip_radius_mm": 0.5, "max_stem_angle_deg": 0.2},
                        "tools.1")
    limits = tool.limits()
    assert limits.max_stem_angle_deg == 0.2 and limits.tip_radius_mm == 0.5
    assert limits.max_roundness_mm is None and limits.any
