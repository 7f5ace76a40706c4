"""Renderer: geometry against the analytic truth, exact coverage, speed, fixed dust."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pivotd.drivers.sim import render as R
from pivotd.drivers.sim.render import (
    CameraModel,
    ImagingConditions,
    ToolShape,
    project_point,
    render_view,
    tool_axis,
)

CLEAN = ImagingConditions(noise_sigma_grey=0.0, vignetting=0.0, dust_count=0, blur_sigma_px=0.0)


def test_project_point_conventions() -> None:
    cam_x = CameraModel("x")
    cam_y = CameraModel("y", image_y_sign=-1)
    cx, cy = (2448 - 1) / 2, (2048 - 1) / 2
    # robot +z -> image +x in both views; robot x -> image y in the x view
    assert project_point(cam_x, (0, 0, 1)) == pytest.approx((cx + 359.774, cy))
    assert project_point(cam_x, (1, 0, 0)) == pytest.approx((cx, cy + 359.774))
    assert project_point(cam_x, (0, 1, 0)) == pytest.approx((cx, cy))
    assert project_point(cam_y, (0, 1, 0)) == pytest.approx((cx, cy - 359.774))
    tilted = CameraModel("x", misalignment_deg=(0.0, 1.0, 0.0))  # 1 deg about robot y
    x, y = project_point(tilted, (0, 0, 1))
    assert x == pytest.approx(cx + 359.774 * np.cos(np.radians(1)))
    assert y == pytest.approx(cy - 359.774 * np.sin(np.radians(1)))


@pytest.mark.parametrize("body", ["stylus", "cone", "cylinder", "needle"])
def test_truth_and_silhouette(body: str) -> None:
    view = render_view(ToolShape(body=body), (0.02, -0.03, 0.01), tool_axis(40, 30),
                       CameraModel("x"), CLEAN)
    t = view.truth
    assert t.radius_px == pytest.approx(0.5 * 359.774)
    cx, cy = project_point(CameraModel("x"), (0.02, -0.03, 0.01))
    assert t.centre_px == pytest.approx((cx, cy))
    assert t.bottom_px == pytest.approx((cx - t.radius_px, cy))
    img = view.image.astype(float)
    # on the row through the centre the edge is locally vertical: the dark area left of a
    # pixel boundary gives the edge position (exact coverage, no blur)
    row_cov = (225.0 - img[int(round(cy))]) / (225.0 - 20.0)
    j_end = int(t.bottom_px[0]) + 5
    x_edge = (j_end - 0.5) - row_cov[:j_end].sum()
    assert abs(round(cy) - cy) < 0.5
    assert x_edge == pytest.approx(t.bottom_px[0], abs=0.01)
    # the body leaves the image to the right, nothing dark on the left of the tip
    assert img[:, : int(t.bottom_px[0]) - 3].min() > 200
    assert img[:, -1].min() < 60  # the body leaves through the right border


def test_coverage_matches_supersampling() -> None:
    cam = CameraModel("x", width_px=96, height_px=96, ppmm=100.0)
    scene = R._build_scene(ToolShape(body="cone"), np.zeros(3), tool_axis(0, 30), cam, CLEAN)
    cov = R._coverage_image(scene, 96, 96)
    s = 32
    o = (np.arange(s) + 0.5) / s - 0.5
    yy, xx = np.mgrid[0:96, 0:96]
    qx, qy = np.broadcast_arrays(xx[..., None, None] + o[None, None, None, :],
                                 yy[..., None, None] + o[None, None, :, None])
    d, _, _ = R._scene_sdf(scene, qx.reshape(-1).astype(float), qy.reshape(-1).astype(float))
    ss = (d < 0).reshape(96, 96, s, s).mean(axis=(2, 3))
    assert np.abs(ss - cov).max() < 0.01  # supersampling granularity is 1/32 per row
    assert 0.3 < cov.mean() < 0.95


def test_pixel_coverage_formula() -> None:
    # axis-aligned edge: linear; 45 deg edge through the centre: 0.5; corner cases
    assert R._pixel_coverage(np.array([0.25]), np.array([1.0]), np.array([0.0]))[0] == 0.25
    n = np.sqrt(0.5)
    assert R._pixel_coverage(np.array([0.0]), np.array([n]), np.array([n]))[0] == pytest.approx(0.5)
    # a corner triangle: d such that the line cuts off a right triangle of legs 0.5
    # the covered set n . p <= -d with -d = n * 0.5 is x + y <= 0.5: all but a corner of 1/8
    got = R._pixel_coverage(np.array([-n * 0.5]), np.array([n]), np.array([n]))[0]
    assert got == pytest.approx(1.0 - 0.125)


def test_dust_is_fixed_and_noise_is_not() -> None:
    cond = ImagingConditions(seed=1)
    args = (ToolShape(), (0, 0, 0), tool_axis(0, 0), CameraModel("y"))
    a = render_view(*args, cond, rng=np.random.default_rng(1)).image.astype(float)
    b = render_view(*args, cond, rng=np.random.default_rng(2)).image.astype(float)
    diff = a - b
    assert 2.0 < diff.std() < 3.5  # two independent noise draws of sigma ~2 at the background
    clean = render_view(*args, ImagingConditions(noise_sigma_grey=0.0), None).image.astype(float)
    nodust = render_view(*args, ImagingConditions(noise_sigma_grey=0.0, dust_count=0)).image
    assert (clean < nodust.astype(float) - 5).sum() > 20  # the dust darkens some pixels
    assert abs(a.mean() - clean.mean()) < 0.1


def test_second_object_and_vignetting() -> None:
    cond = ImagingConditions(noise_sigma_grey=0.0, dust_count=0, second_object=True)
    img = render_view(ToolShape(), (0, 0, 0), tool_axis(0, 0), CameraModel("x"), cond).image
    assert img[int(0.78 * 2048), int(0.08 * 2448)] < 40
    # 6 % darker in the corners than in the centre
    assert img[0, 0] == pytest.approx(225 * 0.94, abs=1.0)


def test_halo_brightens_just_outside_the_edge_and_decays() -> None:
    """The fringe: along the row through the tip centre, the background d px left of the
    tip (outside) is 225 (1 + a exp(-d / w)); inside the tool nothing changes."""
    cam = CameraModel("x", width_px=256, height_px=192, ppmm=180.0)
    cond = replace(CLEAN, halo_amplitude=0.4, halo_width_px=2.0)
    plain = render_view(ToolShape(body="cylinder"), (0, 0, 0), tool_axis(0, 0), cam, CLEAN)
    halo = render_view(ToolShape(body="cylinder"), (0, 0, 0), tool_axis(0, 0), cam, cond)
    cx, cy = plain.truth.centre_px
    row = int(round(cy))
    edge_x = cx - plain.truth.radius_px  # the tip's extreme point (image -x)
    for d in (2.0, 4.0, 8.0):
        x = int(round(edge_x - d))
        dist = edge_x - x
        expected = 225.0 * (1.0 + 0.4 * np.exp(-dist / 2.0))
        assert float(halo.image[row, x]) == pytest.approx(min(expected, 255.0), abs=1.0)
        assert float(plain.image[row, x]) == pytest.approx(225.0, abs=0.6)
    inside = int(round(cx))
    assert halo.image[row, inside] == plain.image[row, inside]
    assert halo.truth == plain.truth


def test_backlight_gradient_is_linear_across_the_frame() -> None:
    cam = CameraModel("x", width_px=200, height_px=100, ppmm=50.0, reference_mm=(50, 0, 0))
    cond = replace(CLEAN, backlight_gradient=0.1, backlight_gradient_deg=0.0,
                   background_grey=200.0)
    img = render_view(ToolShape(), (0, 0, 0), tool_axis(0, 0), cam, cond).image.astype(float)
    # the tool is out of the frame (reference 50 mm away): backlight only
    assert img[50, 0] == pytest.approx(180.0, abs=0.6)
    assert img[50, 199] == pytest.approx(220.0, abs=0.6)
    assert img[50, 100] == pytest.approx(200.0, abs=0.7)
    with pytest.raises(ValueError, match="backlight_gradient"):
        ImagingConditions(backlight_gradient=1.5)
    with pytest.raises(ValueError, match="halo_amplitude"):
        ImagingConditions(halo_amplitude=-0.1)
