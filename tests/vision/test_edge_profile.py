"""The geometric edge under a halo, a backlight gradient, low contrast and blur.

The mid-level iso-contour places the edge halfway between tool and background, which is the
geometric edge only for a symmetric step: a bright fringe outside the silhouette pulls it
inwards (the radius 0.3 px too small for a 30 % / 1.5 px fringe). The fitted edge model must
find the geometric edge within 0.05 px of radius and leave the centre where it was.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from pivotd.drivers.sim.render import (
    CameraModel,
    ImagingConditions,
    ToolShape,
    render_view,
    tool_axis,
)
from pivotd.errors import VisionError
from pivotd.vision import VisionConfig, locate
from pivotd.vision.edgeprofile import (
    EdgeProfile,
    fit_edge_profile,
    profile_jacobian,
    profile_model,
)

CAMERA = CameraModel("x", width_px=640, height_px=512, ppmm=180.0)
MID = VisionConfig(edge_position="mid-level")
PROFILE = VisionConfig()


def _view(cond: ImagingConditions, body: str = "cone", tilt: float = 20.0, seed: int = 3):
    rng = np.random.default_rng(seed)
    pivot = rng.uniform(-0.02, 0.02, 3)
    rv = render_view(ToolShape(body=body), pivot, tool_axis(30.0, tilt), CAMERA, cond, rng)
    return rv


CASES = {
    "halo": ImagingConditions(halo_amplitude=0.3, halo_width_px=1.5),
    "faint narrow halo": ImagingConditions(halo_amplitude=0.15, halo_width_px=0.8),
    "wide halo, blur 2": ImagingConditions(halo_amplitude=0.5, halo_width_px=3.0,
                                           blur_sigma_px=2.0),
    "halo, low contrast": ImagingConditions(halo_amplitude=0.2, background_grey=150.0,
                                            tool_grey=70.0),
    "halo, gradient, blur 3": ImagingConditions(halo_amplitude=0.3, halo_width_px=2.0,
                                                backlight_gradient=0.15,
                                                backlight_gradient_deg=120.0,
                                                blur_sigma_px=3.0),
}


@pytest.mark.parametrize("name", list(CASES))
def test_radius_is_the_geometric_one_under_a_halo(name: str) -> None:
    rv = _view(CASES[name])
    mid = locate(rv.image, "x", 30.0, 20.0, MID)
    fitted = locate(rv.image, "x", 30.0, 20.0, PROFILE)
    # the mid-level edge is pulled inwards by the fringe (what this replaces) ...
    assert mid.radius_px - rv.truth.radius_px < -0.08
    # ... the edge model is not
    assert abs(fitted.radius_px - rv.truth.radius_px) <= 0.05
    assert fitted.edge_profile.halo_amplitude > 0.05
    # the centre does not move (a uniform shift along the normals)
    assert math.dist(fitted.centre_px, rv.truth.centre_px) <= 0.03
    assert math.dist(fitted.centre_px, mid.centre_px) <= 0.02


@pytest.mark.parametrize("cond", [
    ImagingConditions(),
    ImagingConditions(background_grey=150.0, tool_grey=70.0),
    ImagingConditions(backlight_gradient=0.15, backlight_gradient_deg=40.0),
    ImagingConditions(blur_sigma_px=3.0),
], ids=["plain", "low contrast", "gradient", "blur 3"])
def test_radius_without_a_halo_gets_no_spurious_fringe(cond: ImagingConditions) -> None:
    rv = _view(cond, body="stylus", tilt=0.0)
    m = locate(rv.image, "x", 30.0, 0.0, PROFILE)
    assert abs(m.radius_px - rv.truth.radius_px) <= 0.03
    assert m.edge_profile.halo_amplitude == 0.0
    assert abs(m.edge_profile.offset_px) < 0.05


def test_curvature_correction_closes_the_small_tip_gap() -> None:
    """A small tip under a 3 px blur: the iso-contour of the blurred disc lies sigma^2 / 2R
    inside the circle (0.06 px here); the correction adds it back."""
    cam = CameraModel("x", width_px=400, height_px=320, ppmm=180.0)
    shape = ToolShape(tip_radius_mm=0.3, body="stylus", body_radius_mm=0.12)
    rv = render_view(shape, (0.0, 0.0, 0.0), tool_axis(0.0, 0.0), cam,
                     ImagingConditions(blur_sigma_px=3.0, noise_sigma_grey=0.5),
                     np.random.default_rng(1))
    m = locate(rv.image, "x", 0.0, 0.0, VisionConfig(min_tool_area_px=4000.0))
    p = m.edge_profile
    correction = p.curvature_correction_px(m.radius_px)
    assert correction == pytest.approx(p.blur_px ** 2 / (2 * m.radius_px))
    assert correction > 0.05
    assert abs(m.radius_px - rv.truth.radius_px) <= 0.03
    assert abs(m.radius_px - correction - rv.truth.radius_px) > 0.03


def test_the_fit_recovers_a_known_profile() -> None:
    s = np.arange(-12.0, 12.01, 0.25)
    truth = np.array([0.31, 1.7, 0.1, 1.0, 0.25, 0.0, 1.8])
    rng = np.random.default_rng(0)
    counts = np.full(s.size, 300)
    medians = profile_model(truth, s) + rng.normal(0.0, 0.01 / math.sqrt(300), s.size)
    p = fit_edge_profile(s, medians, counts, 0.01, 0.12, 1.5)
    assert isinstance(p, EdgeProfile)
    # the fringe trades a little against the offset: within 3 of its stated sigmas
    assert p.offset_sigma_px < 0.04
    assert p.offset_px == pytest.approx(0.31, abs=3 * p.offset_sigma_px)
    assert p.blur_px == pytest.approx(1.7, abs=0.05)
    assert p.halo_amplitude == pytest.approx(0.25, abs=0.05)
    assert p.halo_width_px == pytest.approx(1.8, abs=0.5)
    assert p.fringe_likelihood_ratio > 500
    # a plain step: no fringe, the offset where the step is
    step = np.array([-0.2, 1.4, 0.1, 1.0, 0.0, 0.0, 1.0])
    medians = profile_model(step, s) + rng.normal(0.0, 0.01 / math.sqrt(300), s.size)
    p = fit_edge_profile(s, medians, counts, 0.01, 0.1, 1.5)
    assert p.halo_amplitude == 0.0 and p.halo_width_px == 0.0
    assert p.offset_px == pytest.approx(-0.2, abs=0.005)


def test_the_analytic_jacobian_matches_the_model() -> None:
    p = np.array([0.2, 1.5, 0.1, 1.0, 0.3, 0.2, 1.2])
    s = np.linspace(-8.0, 10.0, 60)
    jac = profile_jacobian(p, s)
    for i in range(p.size):
        d = np.zeros(p.size)
        d[i] = 1e-6
        numeric = (profile_model(p + d, s) - profile_model(p - d, s)) / 2e-6
        assert np.abs(numeric - jac[:, i]).max() < 1e-7


def test_too_few_samples_is_a_vision_error() -> None:
    s = np.arange(-3.0, 3.0, 0.5)
    with pytest.raises(VisionError, match="edge profile"):
        fit_edge_profile(s, np.ones(s.size), np.ones(s.size, int), 0.01, 0.1, 1.0)


def test_edge_position_is_validated_and_in_the_json() -> None:
    with pytest.raises(ValueError, match="edge_position"):
        VisionConfig(edge_position="gradient")
    rv = _view(ImagingConditions(halo_amplitude=0.3))
    d = locate(rv.image, "x", 30.0, 20.0, PROFILE).as_dict()
    assert d["edge_profile"]["offset_px"] > 0.2
    assert locate(rv.image, "x", 30.0, 20.0, MID).as_dict()["edge_profile"] is None


def test_a_fringe_peaking_away_from_the_edge_takes_the_rising_term() -> None:
    """A fringe that rises from the edge to its peak 2 px out (the model's rising term, 60 %)
    under a 1.2 px blur: the edge-attached fringe cannot follow it, the rising term is taken
    and the edge found; the same profile fitted with the attached fringe alone would put the
    edge far off (what the mid level does: -0.5 px)."""
    s = np.arange(-12.0, 12.01, 0.25)
    truth = np.array([0.0, 1.2, 0.1, 1.0, 0.0, 0.6, 2.0])
    rng = np.random.default_rng(2)
    medians = profile_model(truth, s) + rng.normal(0.0, 0.01 / math.sqrt(300), s.size)
    p = fit_edge_profile(s, medians, np.full(s.size, 300), 0.01, 0.1, 1.5)
    assert p.halo_rise > 0.3 and p.halo_amplitude == 0.0
    assert abs(p.offset_px) <= max(3 * p.offset_sigma_px, 0.03)


def test_step_jacobian_is_the_fringe_free_profile_jacobian() -> None:
    """The step fit's Jacobian (no fringe terms) equals the full one's first four columns."""
    from pivotd.vision.edgeprofile import step_jacobian

    s = np.arange(-12.0, 12.0 + 1e-9, 0.25)
    p = np.array([0.13, 1.4, 0.08, 1.02, 0.0, 0.0, 2.0])
    np.testing.assert_allclose(step_jacobian(p, s), profile_jacobian(p, s)[:, :4],
                               rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(profile_model(p, s),
                               profile_model(p + np.array([0, 0, 0, 0, 1e-300, 0, 0]), s),
                               rtol=1e-12)


def test_a_wide_blur_with_a_fringe_is_sampled_out_to_the_flat_background(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """3 px of blur and a 2 px halo: the first fit (12 px each side) needs ~19 px, the profile
    is sampled again that far; with the reach held at 12 px the fringe trades against the
    edge offset and the radius errs ~1.5x more."""
    from pivotd.drivers.sim.render import CameraModel, ImagingConditions, ToolShape, render_pair
    from pivotd.vision import subpixel
    from pivotd.vision.edgeprofile import EdgeProfile

    assert subpixel.reach_needed_px(EdgeProfile(0.0, 1.6, 0.1, 1.0, 0.0, 0.0, 0.0, 0.01, 1)) \
        == pytest.approx(7.8)  # the common case: no second sampling
    assert subpixel.reach_needed_px(EdgeProfile(0.5, 3.2, 0.1, 1.0, 0.3, 0.0, 2.0, 0.01, 1)) \
        == pytest.approx(18.6)
    cams = (CameraModel("x", misalignment_deg=(0.3, -0.2, 0.4)),
            CameraModel("y", misalignment_deg=(-0.25, 0.35, -0.3)))
    cond = ImagingConditions(halo_amplitude=0.3, halo_width_px=2.0, backlight_gradient=0.15,
                             backlight_gradient_deg=120.0, blur_sigma_px=3.0)
    pairs = [render_pair(ToolShape(body="stylus"), (0.01, -0.02, 0.0), az, tilt, cond,
                         cameras=cams, rng=np.random.default_rng(seed))
             for seed, (tilt, az) in enumerate([(0, 30), (20, 100), (40, 200), (50, 300)])]
    poses = [(0, 30), (20, 100), (40, 200), (50, 300)]

    def radius_rms() -> float:
        err = [locate(rv.image, v, az, tilt).radius_px - rv.truth.radius_px
               for pair, (tilt, az) in zip(pairs, poses, strict=True)
               for v, rv in zip("xy", pair, strict=True)]
        return float(np.sqrt(np.mean(np.square(err))))

    wide = radius_rms()
    monkeypatch.setattr(subpixel, "PROFILE_MAX_REACH_PX", subpixel.PROFILE_REACH_PX)
    narrow = radius_rms()
    assert wide < 0.03 and wide < 0.8 * narrow, (wide, narrow)
