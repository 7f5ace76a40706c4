"""Tool-health figures: against exact projections of a known tool (an oracle that shares
nothing with the linearised least squares), their stated 95 % bounds, and against the
renderer through the real vision."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pivotd.calibration.tool_health import (
    HealthView,
    ToolHealth,
    change_since,
    range_quantile_95,
    tool_health,
    view_axes,
)
from pivotd.errors import DegenerateFit
from pivotd.joints import Joints
from pivotd.kinematics import forward

PPMM = 359.774
ORIENTATIONS = [(0.0, 0.0)] + [(a, t) for a, t in zip(np.linspace(0, 315, 8),
                                                      (15, 30, 45, 20, 35, 50, 25, 40),
                                                      strict=True)]


def _exact_views(bend_xy_deg: tuple[float, float], offset_um_xy: tuple[float, float],
                 radius_mm: float, rng: np.random.Generator, camera_roll_deg=(0.0, 0.0),
                 noise=(0.01, 0.0005, 0.005)) -> list[HealthView]:
    """Views of a tool whose body axis is flange z tilted by ``bend_xy_deg`` (small rotations
    about flange y and -x, i.e. the axis moves towards +x / +y) and whose ball sits
    ``offset_um_xy`` off it, seen by cameras rolled about their viewing axes: the exact image
    direction and the exact signed distance, plus noise (radius px, angle deg, offset px)."""
    bx, by = (math.tan(math.radians(v)) for v in bend_xy_deg)
    stem_flange = np.array([bx, by, 1.0])
    stem_flange /= np.linalg.norm(stem_flange)
    offset = np.array([*offset_um_xy, 0.0]) / 1000.0
    offset -= (offset @ stem_flange) * stem_flange
    views = []
    for az, tilt in ORIENTATIONS:
        rot = forward(Joints(0.0, 0.0, 120.0, az, tilt))[:3, :3]
        for view, roll in zip("xy", camera_roll_deg, strict=True):
            e_u, e_v = view_axes(view, 1)
            # the camera's true axes, rolled about its viewing direction
            c, s = math.cos(math.radians(roll)), math.sin(math.radians(roll))
            t_u, t_v = c * e_u + s * e_v, -s * e_u + c * e_v
            stem = rot @ stem_flange
            p = np.array([stem @ t_u, stem @ t_v])
            angle = math.degrees(math.atan2(p[1], p[0]))
            # the centre (the pivot, at the origin) against the axis through -R o along stem
            foot = -(rot @ offset)
            q = -np.array([foot @ t_u, foot @ t_v]) * PPMM
            normal = np.array([-p[1], p[0]]) / np.hypot(*p)
            views.append(HealthView(
                rotation=rot, view=view, image_u=e_u, image_v=e_v, ppmm=PPMM,
                radius_px=radius_mm * PPMM + rng.normal(0, noise[0]),
                radius_sigma_px=noise[0], flat_px=rng.normal(0, 0.02),
                stem_angle_deg=angle + rng.normal(0, noise[1]),
                stem_angle_sigma_deg=noise[1],
                stem_offset_px=float(q @ normal) + rng.normal(0, noise[2]),
                stem_offset_sigma_px=noise[2]))
    return views


def test_a_good_tool_reads_good() -> None:
    h = tool_health(_exact_views((0.0, 0.0), (0.0, 0.0), 0.5, np.random.default_rng(1)))
    assert h.tip_radius_um == pytest.approx(500.0, abs=h.tip_radius_u95_um)
    assert h.tip_radius_u95_um < 1.0
    assert h.ball_offset_um < h.ball_offset_u95_um < 0.2
    assert h.stem_angle_deg < 0.005 and h.stem_angle_u95_deg < 0.035
    assert h.views == 18 and h.axis_views == 18


def test_bend_and_offset_are_found_in_the_tool_frame() -> None:
    h = tool_health(_exact_views((0.15, -0.12), (8.0, 6.0), 0.5, np.random.default_rng(2),
                                 camera_roll_deg=(0.3, -0.4)))
    # the cameras' own roll (0.3 / -0.4 deg) is not a bent stem
    assert h.stem_angle_deg == pytest.approx(math.hypot(0.15, 0.12), abs=h.stem_angle_u95_deg)
    assert h.stem_tilt_deg_xy == pytest.approx((0.15, -0.12), abs=0.005)
    assert h.ball_offset_um == pytest.approx(10.0, abs=h.ball_offset_u95_um)
    assert h.ball_offset_um_xy == pytest.approx((8.0, 6.0), abs=0.2)


def test_the_stated_bounds_cover_the_truth() -> None:
    """Over 60 random tools (bends to 0.5 deg, offsets to 20 um, rolled cameras), each
    figure's error is within its stated 95 % bound in at least 90 % of the runs."""
    rng = np.random.default_rng(7)
    inside = {"radius": 0, "offset": 0, "angle": 0}
    runs = 60
    for _ in range(runs):
        bend = tuple(rng.uniform(-0.35, 0.35, 2))
        off = tuple(rng.uniform(-14.0, 14.0, 2))
        r = float(rng.uniform(0.2, 1.0))
        h = tool_health(_exact_views(bend, off, r, rng, tuple(rng.uniform(-0.5, 0.5, 2))))
        inside["radius"] += abs(h.tip_radius_um - 1000 * r) <= h.tip_radius_u95_um
        inside["offset"] += abs(h.ball_offset_um - math.hypot(*off)) <= h.ball_offset_u95_um
        true_angle = math.degrees(math.atan(math.hypot(*(math.tan(math.radians(b))
                                                         for b in bend))))
        inside["angle"] += abs(h.stem_angle_deg - true_angle) <= h.stem_angle_u95_deg
    for name, count in inside.items():
        assert count >= 0.9 * runs, (name, count)


def test_a_round_tips_out_of_roundness_is_within_its_bound() -> None:
    """A perfect sphere seen with per-view radius noise at the floor (0.02 px): the spread of
    18 noisy radii is the out-of-roundness measured, and its stated bound covers it (the
    range of 18 values, ~5 sigma at 95 %, not the 2.8 sigma of two)."""
    rng = np.random.default_rng(5)
    runs = 100
    inside = 0
    for _ in range(runs):
        views = _exact_views((0.0, 0.0), (0.0, 0.0), float(rng.uniform(0.2, 1.0)), rng,
                             noise=(0.02, 0.0005, 0.005))
        views = [HealthView(**{**v.__dict__, "flat_px": None}) for v in views]
        h = tool_health(views)
        inside += h.out_of_roundness_um <= h.out_of_roundness_u95_um  # the truth is 0
    assert inside >= 0.93 * runs, inside


def test_the_range_quantile_against_sampled_ranges() -> None:
    """The out-of-roundness bound: the 95 % quantile of the range of n normal values, against
    the ranges of 400 000 drawn samples (an independent oracle)."""
    rng = np.random.default_rng(11)
    for n in (2, 5, 18):
        draws = rng.standard_normal((400_000, n))
        sampled = float(np.quantile(draws.max(axis=1) - draws.min(axis=1), 0.95))
        assert range_quantile_95(n) == pytest.approx(sampled, rel=0.01), n
    assert range_quantile_95(2) == pytest.approx(math.sqrt(2.0) * 1.959964, rel=1e-4)
    assert range_quantile_95(1) == 0.0


def test_out_of_roundness_is_the_larger_of_spread_and_flat() -> None:
    rng = np.random.default_rng(3)
    views = _exact_views((0.0, 0.0), (0.0, 0.0), 0.5, rng)
    # the radius differs by 3 um between the views: the spread
    spread = [HealthView(**{**v.__dict__, "radius_px": v.radius_px + (k % 2) * 3e-3 * PPMM})
              for k, v in enumerate(views)]
    h = tool_health(spread)
    assert h.radius_spread_um == pytest.approx(3.0, abs=0.2)
    assert h.out_of_roundness_um == h.radius_spread_um
    # a 10 um flat: every tip point 10 um inside its circle
    flat = [HealthView(**{**v.__dict__, "flat_px": 0.01 * PPMM}) for v in views]
    h = tool_health(flat)
    assert h.flat_um == pytest.approx(10.0, abs=0.01)
    assert h.out_of_roundness_um == h.flat_um


def test_change_since_the_first_calibration() -> None:
    rng = np.random.default_rng(4)
    first = tool_health(_exact_views((0.0, 0.0), (0.0, 0.0), 0.5, rng))
    now = tool_health(_exact_views((0.2, 0.0), (0.0, 5.0), 0.497, rng))
    change = change_since(first, now)
    assert change["tip_radius_um"]["change"] == pytest.approx(-3.0, abs=0.5)
    assert change["tip_radius_um"]["u95"] == pytest.approx(
        math.hypot(first.tip_radius_u95_um, now.tip_radius_u95_um))
    assert change["stem_angle_deg"]["moved"] == pytest.approx(0.2, abs=0.005)
    assert change["ball_offset_um"]["moved"] == pytest.approx(5.0, abs=0.2)
    again = ToolHealth.from_json_dict(now.to_json_dict())
    assert again.stem_angle_deg == pytest.approx(now.stem_angle_deg, abs=1e-6)


def test_too_few_views_is_degenerate() -> None:
    views = _exact_views((0.0, 0.0), (0.0, 0.0), 0.5, np.random.default_rng(5))
    with pytest.raises(DegenerateFit, match="at least 4 views"):
        tool_health(views[:3])
    # one orientation only: the axis is not constrained
    with pytest.raises(DegenerateFit):
        tool_health(views[:2] * 3)


@pytest.mark.slow
@pytest.mark.parametrize(("shape", "figure", "truth"), [
    ({}, None, None),
    ({"stem_angle_deg": 0.2, "stem_angle_azimuth_deg": 40.0}, "stem_angle_deg", 0.2),
    ({"ball_offset_mm": 0.01, "ball_offset_azimuth_deg": -70.0}, "ball_offset_um", 10.0),
    ({"wear_flat_mm": 0.01}, "out_of_roundness_um", 10.0),
    ({"tip_radius_mm": 0.49}, "tip_radius_um", 490.0),
])
def test_rendered_tools_through_the_vision(shape, figure, truth) -> None:  # noqa: ANN001
    """The renderer's faulty tools (drivers/sim/render.py ToolShape) located by the real
    vision at a calibration's orientations: each fault in its own figure, the others
    good."""
    from pivotd.drivers.sim.render import CameraModel, ImagingConditions, ToolShape, render_view
    from pivotd.procedure.health import health_views
    from pivotd.procedure.vision_measurer import _circle
    from pivotd.vision import VisionConfig, locate

    tool = ToolShape(**shape)
    cams = {v: CameraModel(v, width_px=1024, height_px=768, ppmm=200.0) for v in "xy"}
    cfg = VisionConfig(min_tool_area_px=5000.0, stem_axis=True)
    rng = np.random.default_rng(11)
    observations = []
    for az, tilt in ORIENTATIONS:
        pose = forward(Joints(0.0, 0.0, 120.0, az, tilt))
        rot = pose[:3, :3]
        circles = []
        for v in "xy":
            rv = render_view(tool, (0.0, 0.0, 0.0), rot[:, 2], cams[v],
                             ImagingConditions(halo_amplitude=0.2), rng, frame_x=rot[:, 0])
            circles.append(_circle(locate(rv.image, v, az, tilt, cfg)))
        observations.append((pose, *circles))
    h = tool_health(health_views(observations, 200.0, 200.0))
    good = {"tip_radius_um": (500.0, "tip_radius_u95_um"),
            "out_of_roundness_um": (0.0, "out_of_roundness_u95_um"),
            "ball_offset_um": (0.0, "ball_offset_u95_um"),
            "stem_angle_deg": (0.0, "stem_angle_u95_deg")}
    for name, (value, u_name) in good.items():
        expected = truth if name == figure else value
        got, u95 = getattr(h, name), getattr(h, u_name)
        # within the stated bound, and the bound small against the fault sizes
        assert abs(got - expected) <= max(u95, 0.1 if name.endswith("um") else 0.003), (
            name, got, expected, u95)
