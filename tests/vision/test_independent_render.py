"""The vision on images rendered independently of the project: a pencil-like tip,
a 0.74 mm sphere blending tangentially into a ~10 deg cone that reaches 1.3 mm radius 3 mm
behind the ball's centre, tilt 0 (tests/vision/independent_render.py: analytic profile,
supersampled coverage, its own blur, gradient and noise)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from pivotd.vision import VisionConfig, locate

sys.path.insert(0, str(Path(__file__).resolve().parent))
from independent_render import pencil_profile, render_side_on  # noqa: E402

PPMM = 359.774


def test_the_profile_is_the_issues_pencil() -> None:
    radius = pencil_profile(0.74, 10.0, 1.3)
    # tangent: continuous radius and slope at the tangent point s_t = -r sin a
    s_t = -0.74 * math.sin(math.radians(10.0))
    eps = 1e-6
    assert radius(np.array([s_t - eps]))[0] == pytest.approx(radius(np.array([s_t + eps]))[0],
                                                             abs=1e-5)
    slope_l = (radius(np.array([s_t - eps]))[0] - radius(np.array([s_t - 2 * eps]))[0]) / eps
    assert slope_l == pytest.approx(math.tan(math.radians(10.0)), rel=1e-3)
    assert radius(np.array([3.0]))[0] == pytest.approx(1.28, abs=0.01)  # ~1.3 mm at 3 mm


@pytest.mark.parametrize(("view", "centre", "seed"), [
    ("x", (700.37, 600.61), 0), ("y", (701.81, 599.12), 1), ("x", (699.55, 601.93), 2)])
def test_pencil_centre_within_0_05_px(view: str, centre: tuple[float, float], seed: int) -> None:
    img = render_side_on(pencil_profile(0.74, 10.0, 1.3), centre, seed=seed)
    m = locate(img, view, 0.0, 0.0)
    assert math.hypot(m.centre_px[0] - centre[0], m.centre_px[1] - centre[1]) <= 0.05
    assert m.radius_px == pytest.approx(0.74 * PPMM, abs=0.1)
    bottom = (centre[0] - 0.74 * PPMM, centre[1])
    assert math.hypot(m.bottom_px[0] - bottom[0], m.bottom_px[1] - bottom[1]) <= 0.05
    # the arc between the tangent points, at +-(90 - 10) deg from the tip direction
    assert m.arc_deg == pytest.approx((80.0, -80.0), abs=1.0)
    assert m.arc_ends == (("tangent", "tangent"),)


def test_pencil_with_the_tool_table_prior_and_a_wrong_prior() -> None:
    centre = (700.2, 600.4)
    img = render_side_on(pencil_profile(0.74, 10.0, 1.3), centre, seed=4)
    for prior in (0.74 * PPMM, 0.5 * PPMM):  # right; 32 % off (the prior is dropped)
        m = locate(img, "x", 0.0, 0.0, VisionConfig(tip_radius_px=prior))
        assert math.hypot(m.centre_px[0] - centre[0], m.centre_px[1] - centre[1]) <= 0.05


@pytest.mark.parametrize(("r_mm", "half_deg", "body_mm"), [
    (1.0, 12.0, 2.0), (0.5, 25.0, 1.5), (0.3, 4.0, 0.5)])
def test_other_independent_tips(r_mm: float, half_deg: float, body_mm: float) -> None:
    centre = (760.6, 580.3)
    img = render_side_on(pencil_profile(r_mm, half_deg, body_mm), centre, seed=5)
    m = locate(img, "x", 0.0, 0.0)
    assert math.hypot(m.centre_px[0] - centre[0], m.centre_px[1] - centre[1]) <= 0.05
    assert m.arc_deg == pytest.approx((90.0 - half_deg, half_deg - 90.0), abs=1.5)
